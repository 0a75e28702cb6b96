"""The sidebar (3D View > N > Capture) that walks through the stages, one panel per stage.

Import -> Silhouettes -> Initial Mesh -> Track (with its Settings, Forces and Diagnostics
sub-panels) -> Export. A stage's button is disabled while its inputs are missing, with the
reason shown under it; the reasons are plain functions (:func:`import_reason` here, the others
in :mod:`.operators.stages`) so tests check them without a window. ``bl_order`` keeps the
panels in pipeline order.
"""
from __future__ import annotations

from pathlib import Path

import bpy

from .operators import stages
from .operators.export_cameras import export_reason
from .shape_keys import load_diagnostics, tracked_frames

#: Rows of the diagnostics list (the frames nearest the current frame).
DIAGNOSTIC_ROWS = 12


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


class _Stage:
    bl_space_type = 'VIEW_3D'
    bl_region_type = 'UI'
    bl_category = "Capture"


class EMC_PT_import(_Stage, bpy.types.Panel):
    """Import a calibrated capture and export cameras"""

    bl_idname = "EMC_PT_import"
    bl_label = "Import"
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


def _button(layout, reason, idname, icon, text=None, context=None):
    """An operator button, disabled with ``reason`` shown under it when ``reason`` is set."""
    row = layout.row()
    row.enabled = not reason
    if context is not None:
        row.operator_context = context
    op = row.operator(idname, icon=icon) if text is None else row.operator(idname, text=text, icon=icon)
    if reason:
        _reason(layout, reason)
    return op


class EMC_PT_silhouettes(_Stage, bpy.types.Panel):
    """How silhouettes are obtained, and a preview over the camera's footage"""

    bl_idname = "EMC_PT_silhouettes"
    bl_label = "Silhouettes"
    bl_order = 1

    def draw(self, context):
        layout = self.layout
        s = context.scene.emc.silhouette
        layout.prop(s, "method")
        col = layout.column(align=True)
        if s.method in ('AUTO', 'MASKS'):
            col.prop(s, "threshold")
        if s.method == 'CHROMA':
            col.prop(s, "key")
            col.prop(s, "key_threshold")
        layout.prop(s, "preview_alpha", slider=True)
        reason = stages.silhouette_reason(context)
        _button(layout, reason, "emc.preview_silhouettes", 'IMAGE_ALPHA',
                text=f"Preview Frame {context.scene.frame_current}")
        row = layout.row(align=True)
        row.enabled = not stages.capture_reason(context.scene)
        op = row.operator("emc.preview_silhouettes", text="All Cameras", icon='OUTLINER_OB_CAMERA')
        op.all_cameras = True
        row.operator("emc.clear_silhouette_preview", text="Clear", icon='X')
        for cam in stages.preview_cameras(context)[:1]:
            img = next((i for i in bpy.data.images
                        if i.get("emc_silhouette_preview") == cam.name), None)
            if img is not None:
                layout.label(text=f"{cam.name}: frame {img.get('emc_frame')}, "
                                  f"{100 * img.get('emc_coverage', 0.0):.1f}% foreground",
                             icon='INFO')


class EMC_PT_initial_mesh(_Stage, bpy.types.Panel):
    """The mesh tracking starts from: visual hull, template object or file, with texture"""

    bl_idname = "EMC_PT_initial_mesh"
    bl_label = "Initial Mesh"
    bl_order = 2

    def draw(self, context):
        layout = self.layout
        i = context.scene.emc.initial
        layout.prop(i, "source")
        col = layout.column(align=True)
        if i.source == 'TEMPLATE':
            col.prop(i, "template")
        elif i.source == 'FILE':
            col.prop(i, "template_path")
        else:
            col.prop(i, "vertices")
        col = layout.column(align=True)
        if i.source == 'HULL':
            col.prop(i, "hull_resolution")
            col.prop(i, "hull_tolerance")
            col.prop(i, "volume")
        col.prop(i, "iterations")
        col.prop(i, "normal_search")
        sub = col.column(align=True)
        sub.active = i.normal_search > 0
        sub.prop(i, "normal_search_steps")
        col.prop(i, "photometric_every")
        col.prop(i, "texture_size")
        reason = stages.initial_mesh_reason(context)
        op = _button(layout, reason, "emc.build_initial_mesh", 'MESH_ICOSPHERE',
                     text=f"Build at Frame {context.scene.frame_current}")
        op.rebuild = False
        obj = stages.result_object(context)
        if obj is not None:
            rb = stages.rebuild_reason(context)
            op = _button(layout, rb, "emc.build_initial_mesh", 'FILE_REFRESH',
                         text=f"Re-build {obj.name}")
            op.rebuild = True
            base = stages.base_frame(obj)
            box = layout.box()
            box.label(text=f"{obj.name}: {len(obj.data.vertices)} vertices", icon='MESH_DATA')
            if base is not None:
                box.label(text=f"Initial frame {base}, {len(tracked_frames(obj))} frame(s) tracked")


class EMC_PT_track(_Stage, bpy.types.Panel):
    """Track a frame range: one shape key per frame"""

    bl_idname = "EMC_PT_track"
    bl_label = "Track"
    bl_order = 3

    def draw(self, context):
        from .operators.track import running_job

        layout = self.layout
        t = context.scene.emc.tracking
        layout.prop(t, "use_scene_range")
        row = layout.row(align=True)
        row.enabled = not t.use_scene_range
        row.prop(t, "frame_start")
        row.prop(t, "frame_end")
        job = running_job()
        if job is not None and job.progress is not None:
            p = job.progress
            layout.progress(factor=p.fraction, text=p.status_text())
            layout.label(text="ESC cancels (finished frames are kept)", icon='CANCEL')
            return
        from .properties import track_frames

        a, b = track_frames(context.scene)
        _button(layout, stages.track_reason(context), "emc.track", 'PLAY',
                text=f"Track Frames {a}-{b}")
        layout.operator("emc.load_track", icon='IMPORT')


class EMC_PT_track_settings(_Stage, bpy.types.Panel):
    """Tracking parameters"""

    bl_idname = "EMC_PT_track_settings"
    bl_label = "Settings"
    bl_parent_id = "EMC_PT_track"
    bl_options = {'DEFAULT_CLOSED'}

    def draw(self, context):
        layout = self.layout
        t = context.scene.emc.tracking
        col = layout.column(align=True)
        col.prop(t, "max_iterations")
        col.prop(t, "visibility_scale")
        col.prop(t, "flow_hull_resolution")
        col.prop(t, "flow_support")
        col.prop(t, "flow_support_next")
        col.prop(t, "visibility_erode")
        col.prop(t, "drift_normal")
        col.prop(t, "warm_start")
        col.prop(t, "anchor_weight")
        col.prop(t, "inertia_rotation")
        col.prop(t, "photometric_every")
        col.prop(t, "photometric_move")
        col = layout.column(align=True)
        col.prop(t, "texture_propagation")
        sub = col.column(align=True)
        sub.active = t.texture_propagation
        sub.prop(t, "texture_threshold")
        sub.prop(t, "propagation_radius")
        col = layout.column(align=True)
        col.prop(t, "classify_motion")
        sub = col.column(align=True)
        sub.active = t.classify_motion
        sub.prop(t, "stiffen")


class EMC_PT_forces(_Stage, bpy.types.Panel):
    """The weights of Eq. (1)"""

    bl_idname = "EMC_PT_forces"
    bl_label = "Force Weights"
    bl_parent_id = "EMC_PT_track"
    bl_options = {'DEFAULT_CLOSED'}

    def draw(self, context):
        col = self.layout.column(align=True)
        w = context.scene.emc.forces
        for name in ("alpha", "beta", "gamma", "delta", "epsilon", "zeta"):
            col.prop(w, name)


def diagnostic_rows(diagnostics: dict) -> list:
    """Per-frame summary rows of stored diagnostics, sorted by frame.

    Parameters
    ----------
    diagnostics : dict
        ``{frame: {"silhouette_iou": {camera: iou}, "iterations": int, ...}}`` as stored by
        :func:`.shape_keys.store_diagnostics` (``"iou"`` is accepted for the IoU mapping).

    Returns
    -------
    list of (frame, min_iou or None, worst camera or "", iterations or None)
    """
    rows = []
    for f in sorted(diagnostics):
        d = diagnostics[f] or {}
        iou = d.get("silhouette_iou", d.get("iou")) or {}
        if iou:
            cam = min(iou, key=iou.get)
            rows.append((int(f), float(iou[cam]), cam, d.get("iterations")))
        else:
            rows.append((int(f), None, "", d.get("iterations")))
    return rows


def _nearest(rows, frame, n):
    if len(rows) <= n:
        return rows
    i = min(range(len(rows)), key=lambda k: abs(rows[k][0] - frame))
    lo = max(0, min(i - n // 2, len(rows) - n))
    return rows[lo:lo + n]


class EMC_PT_diagnostics(_Stage, bpy.types.Panel):
    """Per-frame silhouette IoU (worst camera) and iterations of the result object"""

    bl_idname = "EMC_PT_diagnostics"
    bl_label = "Diagnostics"
    bl_parent_id = "EMC_PT_track"

    def draw(self, context):
        layout = self.layout
        obj = stages.result_object(context)
        if obj is None:
            layout.label(text="Nothing tracked yet")
            return
        try:
            rows = diagnostic_rows(load_diagnostics(obj))
        except ValueError as e:
            _reason(layout, str(e))
            return
        if not rows:
            layout.label(text=f"{obj.name}: no diagnostics stored")
            return
        ious = [r[1] for r in rows if r[1] is not None]
        its = [r[3] for r in rows if r[3] is not None]
        cap = max([context.scene.emc.tracking.max_iterations] + its)
        if ious:
            worst = min(rows, key=lambda r: 2.0 if r[1] is None else r[1])
            layout.label(text=f"{len(rows)} frames, IoU min {worst[1]:.3f} (frame {worst[0]}, "
                              f"{worst[2]})", icon='INFO')
        col = layout.column(align=True)
        head = col.split(factor=0.18, align=True)
        head.label(text="Frame")
        rest = head.split(factor=0.62, align=True)
        rest.label(text="IoU (worst camera)")
        rest.label(text="Iterations")
        for f, iou, cam, it in _nearest(rows, context.scene.frame_current, DIAGNOSTIC_ROWS):
            row = col.split(factor=0.18, align=True)
            row.alert = f == context.scene.frame_current
            row.label(text=str(f))
            rest = row.split(factor=0.62, align=True)
            if iou is None:
                rest.label(text="-")
            else:
                rest.progress(factor=max(0.0, min(1.0, iou)), text=f"{iou:.3f} {cam}")
            if it is None:
                rest.label(text="-")
            else:
                rest.progress(factor=min(1.0, it / cap) if cap else 0.0, text=str(it))


class EMC_PT_export(_Stage, bpy.types.Panel):
    """Export the tracked mesh: glTF (morph targets) and Alembic"""

    bl_idname = "EMC_PT_export"
    bl_label = "Export"
    bl_order = 4

    def draw(self, context):
        layout = self.layout
        e = context.scene.emc.export
        for prop, idname, suffixes, what, icon in (
                ("gltf_path", "emc.export_gltf", (".glb", ".gltf"), "glTF", 'EXPORT'),
                ("abc_path", "emc.export_alembic", (".abc",), "Alembic", 'EXPORT')):
            layout.prop(e, prop)
            path = getattr(e, prop)
            reason = stages.export_result_reason(context, path, suffixes, what)
            op = _button(layout, reason, idname, icon, context='EXEC_DEFAULT')
            op.filepath = bpy.path.abspath(path) if path else ""


classes = (EMC_PT_import, EMC_PT_silhouettes, EMC_PT_initial_mesh, EMC_PT_track,
           EMC_PT_track_settings, EMC_PT_forces, EMC_PT_diagnostics, EMC_PT_export)


register, unregister = bpy.utils.register_classes_factory(classes)
