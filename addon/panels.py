"""The sidebar (3D View > N > Capture) that walks through the stages, one panel per stage.

A stage's button is disabled when its inputs are missing, with the reason shown under it.
Later stages add their panels here (``bl_order`` keeps them in pipeline order).
"""
from __future__ import annotations

from pathlib import Path

import bpy

from .operators.export_cameras import export_reason


def import_reason(settings) -> str:
    """Why Import can't run with these settings ("" when it can)."""
    if not settings.capture_path:
        return "Choose a capture folder, capture.json or calibration file"
    p = Path(bpy.path.abspath(settings.capture_path))
    if not p.exists():
        return f"{p} does not exist"
    is_capture = (p.is_dir() and (p / "capture.json").exists()) or p.suffix.lower() == ".json"
    if not is_capture and not settings.images:
        return "A calibration file needs an Images pattern"
    return ""


def _reason(layout, text):
    row = layout.row()
    row.alert = True
    row.label(text=text, icon='INFO')


class EMC_PT_import(bpy.types.Panel):
    """Import a calibrated capture and export cameras"""

    bl_idname = "EMC_PT_import"
    bl_label = "Import"
    bl_space_type = 'VIEW_3D'
    bl_region_type = 'UI'
    bl_category = "Capture"
    bl_order = 0

    def draw(self, context):
        layout = self.layout
        s = context.scene.emc
        layout.prop(s, "capture_path")
        col = layout.column(align=True)
        col.prop(s, "images")
        col.prop(s, "masks")
        col.prop(s, "camera_offset")
        col.prop(s, "mask_camera_offset")
        row = layout.row(align=True)
        row.prop(s, "frames")
        row.prop(s, "fps")

        reason = import_reason(s)
        row = layout.row()
        row.enabled = not reason
        row.operator_context = 'EXEC_DEFAULT'
        op = row.operator("emc.import_capture", icon='IMPORT')
        op.filepath = s.capture_path
        op.images, op.masks = s.images, s.masks
        op.camera_offset, op.frames, op.fps = s.camera_offset, s.frames, s.fps
        op.mask_camera_offset = s.mask_camera_offset
        if reason:
            _reason(layout, reason)

        layout.separator()
        layout.prop(s, "collection")
        row = layout.row(align=True)
        row.operator("emc.look_through", icon='VIEW_CAMERA')
        reason = export_reason(context)
        row = layout.row()
        row.enabled = not reason
        row.operator("emc.export_cameras", icon='EXPORT')
        if reason:
            _reason(layout, reason)


classes = (EMC_PT_import,)


def register():
    for cls in classes:
        bpy.utils.register_class(cls)


def unregister():
    for cls in reversed(classes):
        bpy.utils.unregister_class(cls)
