"""``emc.export_cameras``: Blender cameras -> an OpenCV FileStorage YAML calibration.

Exports the selected cameras, or, when none is selected, every camera of the capture
collection (``scene.emc.collection``, set by Import). Poses are taken relative to each
camera's capture root, so the file is in calibration coordinates again. Cameras unedited
since import export their exact calibration (see :mod:`..cameras`); edited ones what Blender
shows, with skew and distortion kept from the stored values.
"""
from __future__ import annotations

import bpy
from bpy_extras.io_utils import ExportHelper
from bpy.props import StringProperty

from .. import cameras
from ...core.calibration.opencv import write_opencv


def cameras_to_export(context) -> list:
    """The selected camera objects, else the cameras in ``scene.emc.collection``."""
    sel = [o for o in context.selected_objects if o.type == 'CAMERA']
    if sel:
        return sel
    col = context.scene.emc.collection
    if col is None:
        return []
    return [o for o in col.all_objects if o.type == 'CAMERA']


def export_reason(context) -> str:
    """Why there is nothing to export ("" when there is something)."""
    if cameras_to_export(context):
        return ""
    if context.scene.emc.collection is None:
        return "Select cameras or import a capture first"
    return f"Collection {context.scene.emc.collection.name!r} holds no cameras"


class EMC_OT_export_cameras(bpy.types.Operator, ExportHelper):
    """Export the selected cameras (or all cameras of the imported capture) as an OpenCV YAML calibration"""

    bl_idname = "emc.export_cameras"
    bl_label = "Export Cameras (OpenCV YAML)"
    bl_options = {'REGISTER'}

    filename_ext = ".yaml"
    filter_glob: StringProperty(default="*.yaml;*.yml", options={'HIDDEN'})

    @classmethod
    def poll(cls, context):
        reason = export_reason(context)
        if reason:
            cls.poll_message_set(reason)
        return not reason

    def execute(self, context):
        objs = cameras_to_export(context)
        path = bpy.path.abspath(self.filepath)
        try:
            rig = cameras.rig_from_objects(objs, context.scene)
            write_opencv(rig, path)
        except (ValueError, OSError) as e:
            self.report({'ERROR'}, f"Export failed: {e}")
            return {'CANCELLED'}
        self.report({'INFO'}, f"Wrote {len(rig)} cameras to {path}")
        return {'FINISHED'}


def menu_export(self, context):
    self.layout.operator(EMC_OT_export_cameras.bl_idname, text="Capture Cameras (OpenCV .yaml)")


classes = (EMC_OT_export_cameras,)


def register():
    for cls in classes:
        bpy.utils.register_class(cls)
    bpy.types.TOPBAR_MT_file_export.append(menu_export)


def unregister():
    bpy.types.TOPBAR_MT_file_export.remove(menu_export)
    for cls in reversed(classes):
        bpy.utils.unregister_class(cls)
