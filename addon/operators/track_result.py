"""Operators over the tracked result: load a track file as shape keys, export glTF and Alembic.

``emc.load_track`` changes the scene and is undoable (``bl_options = {'REGISTER', 'UNDO'}``:
Blender pushes the undo step after ``execute``). Background Blender has no window, so
``bpy.ops.ed.undo`` cannot run there and undo itself is not tested headless; the tests check the
flag. The export operators only write files (selection is restored), so they have no undo step.
"""
from __future__ import annotations

from pathlib import Path

import bpy
from bpy.props import BoolProperty, IntProperty, StringProperty
from bpy_extras.io_utils import ExportHelper, ImportHelper

from .. import export, shape_keys
from ..cameras import ROOT_PROP


def result_objects(context) -> list:
    """The result objects an export acts on: selected results, else the active one, else all."""
    objs = [o for o in context.selected_objects if o.get(shape_keys.RESULT_PROP)]
    if not objs and context.active_object is not None and context.active_object.get(shape_keys.RESULT_PROP):
        objs = [context.active_object]
    if not objs:
        objs = [o for o in context.scene.objects if o.get(shape_keys.RESULT_PROP)]
    return objs


def capture_root(context):
    """The capture root of the active object, else the scene's first one, else None."""
    from ..cameras import capture_root_of

    a = context.active_object
    if a is not None:
        if a.get(ROOT_PROP):
            return a
        r = capture_root_of(a)
        if r is not None:
            return r
    return next((o for o in context.scene.objects if o.get(ROOT_PROP)), None)


class EMC_OT_load_track(bpy.types.Operator, ImportHelper):
    """Load a track file (track.npz) as one shape key per frame on the result mesh"""

    bl_idname = "emc.load_track"
    bl_label = "Load Track"
    bl_options = {'REGISTER', 'UNDO'}

    filename_ext = ".npz"
    filter_glob: StringProperty(default="*.npz", options={'HIDDEN'})
    frame_start: IntProperty(name="First Frame", default=0,
                             description="First capture frame to load (with Last Frame; both 0 = all)")
    frame_end: IntProperty(name="Last Frame", default=0,
                           description="Last capture frame to load (with First Frame; both 0 = all)")
    new_object: BoolProperty(name="New Object", default=False,
                             description="Create a new result object instead of writing onto the active one")

    def execute(self, context):
        from ...core.track_io import load_track

        path = Path(bpy.path.abspath(self.filepath))
        try:
            track = load_track(path)
        except (OSError, ValueError, KeyError) as ex:
            self.report({'ERROR'}, f"cannot load track {path}: {ex}")
            return {'CANCELLED'}
        frames = None
        if self.frame_start or self.frame_end:
            frames = [f for f in track.frames.tolist() if self.frame_start <= f <= self.frame_end]
            if not frames:
                self.report({'ERROR'}, f"{path}: no frames in {self.frame_start}-{self.frame_end} "
                            f"(the track has {int(track.frames.min())}-{int(track.frames.max())})")
                return {'CANCELLED'}
        a = context.active_object
        target = None if self.new_object or a is None or not a.get(shape_keys.RESULT_PROP) else a
        try:
            obj = shape_keys.write_track(target, track, context.scene.collection,
                                         root=capture_root(context), frames=frames)
        except shape_keys.TrackWriteError as ex:
            self.report({'ERROR'}, f"{path}: {ex}")
            return {'CANCELLED'}
        n = len(frames) if frames is not None else len(track.frames)
        self.report({'INFO'}, f"Loaded {n} frames from {path} onto {obj.name!r}")
        return {'FINISHED'}


class _ExportResult(ExportHelper):
    @classmethod
    def poll(cls, context):
        if not result_objects(context):
            cls.poll_message_set("No tracked result in the scene (track a frame range first)")
            return False
        return True


class EMC_OT_export_gltf(bpy.types.Operator, _ExportResult):
    """Export the tracked result as glTF 2.0 (morph targets with their weights animation)"""

    bl_idname = "emc.export_gltf"
    bl_label = "Export glTF"
    bl_options = {'REGISTER'}

    filename_ext = ".glb"
    filter_glob: StringProperty(default="*.glb;*.gltf", options={'HIDDEN'})
    morph_normals: BoolProperty(name="Shape Key Normals", default=True,
                                description="Export per-frame normals with each morph target")

    def execute(self, context):
        try:
            p = export.export_gltf(bpy.path.abspath(self.filepath), result_objects(context),
                                   morph_normals=self.morph_normals)
        except export.ExportError as ex:
            self.report({'ERROR'}, str(ex))
            return {'CANCELLED'}
        self.report({'INFO'}, f"Wrote {p}")
        return {'FINISHED'}


class EMC_OT_export_alembic(bpy.types.Operator, _ExportResult):
    """Export the tracked result's per-frame meshes as Alembic"""

    bl_idname = "emc.export_alembic"
    bl_label = "Export Alembic"
    bl_options = {'REGISTER'}

    filename_ext = ".abc"
    filter_glob: StringProperty(default="*.abc", options={'HIDDEN'})
    flatten: BoolProperty(name="Flatten Hierarchy", default=False,
                          description="Write world transforms without the capture root as parent")

    def execute(self, context):
        try:
            p = export.export_alembic(bpy.path.abspath(self.filepath), result_objects(context),
                                      flatten=self.flatten)
        except export.ExportError as ex:
            self.report({'ERROR'}, str(ex))
            return {'CANCELLED'}
        self.report({'INFO'}, f"Wrote {p}")
        return {'FINISHED'}


classes = (EMC_OT_load_track, EMC_OT_export_gltf, EMC_OT_export_alembic)


register, unregister = bpy.utils.register_classes_factory(classes)
