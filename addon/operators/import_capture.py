"""``emc.import_capture``: a calibrated multi-view capture -> cameras with their footage.

Reached from File > Import > Multi-view Capture (.json) and from the sidebar (3D View > N >
Capture). Loading and checking are core's; building is :mod:`..scene`'s, all or nothing.
"""
from __future__ import annotations

import bpy
from bpy.props import FloatProperty, IntProperty, StringProperty
from bpy_extras.io_utils import ImportHelper

from .. import scene as emc_scene

#: Errors that mean bad input (reported, nothing created) rather than a bug.
INPUT_ERRORS = (ValueError, OSError, KeyError)


class EMC_OT_import_capture(bpy.types.Operator, ImportHelper):
    """Import a calibrated multi-view capture: one camera per rig camera, its footage as the camera's background, and the scene's frame range"""

    bl_idname = "emc.import_capture"
    bl_label = "Import Multi-view Capture"
    bl_options = {'REGISTER', 'UNDO'}

    filename_ext = ".json"
    filter_glob: StringProperty(default="*.json;*.yaml;*.yml;*.xml;*.txt;*.bin", options={'HIDDEN'})
    images: StringProperty(name="Images", default="",
                           description="Footage pattern ({camera}, {frame}) when a calibration "
                                       "file is chosen; ignored for capture.json")
    masks: StringProperty(name="Masks", default="",
                          description="Optional mask pattern when a calibration file is chosen")
    camera_offset: IntProperty(name="Camera Offset", default=0,
                               description="Added to integer camera names in the patterns")
    mask_camera_offset: IntProperty(name="Mask Offset", default=0,
                                    description="Added to integer camera names in the masks pattern")
    frames: StringProperty(name="Frames", default="",
                           description="Frame range A-B; empty for the capture's own")
    fps: FloatProperty(name="FPS", default=0.0, min=0.0,
                       description="Frame rate; 0 keeps the capture's")

    def invoke(self, context, event):
        s = context.scene.emc
        for name in ("images", "masks", "camera_offset", "mask_camera_offset", "frames", "fps"):
            if not self.properties.is_property_set(name):
                setattr(self, name, getattr(s, name))
        return ImportHelper.invoke(self, context, event)

    def execute(self, context):
        path = bpy.path.abspath(self.filepath)
        try:
            capture = emc_scene.load_capture_input(path, self.images, self.masks,
                                                   self.camera_offset, self.frames, self.fps,
                                                   self.mask_camera_offset)
            result = emc_scene.import_capture(context.scene, capture)
        except INPUT_ERRORS as e:
            self.report({'ERROR'}, f"Import failed: {e}")
            return {'CANCELLED'}
        s = context.scene.emc
        s.capture_path = self.filepath
        s.collection = result.collection
        for w in result.warnings:
            print(f"emc.import_capture: warning: {w}")
        if result.warnings:
            self.report({'WARNING'}, emc_scene.summarize(result.warnings))
        self.report({'INFO'}, f"Imported {len(result.cameras)} cameras into collection "
                              f"{result.collection.name!r}")
        return {'FINISHED'}


def menu_import(self, context):
    self.layout.operator(EMC_OT_import_capture.bl_idname, text="Multi-view Capture (.json)")


classes = (EMC_OT_import_capture,)


def register():
    for cls in classes:
        bpy.utils.register_class(cls)
    bpy.types.TOPBAR_MT_file_import.append(menu_import)


def unregister():
    bpy.types.TOPBAR_MT_file_import.remove(menu_import)
    for cls in reversed(classes):
        bpy.utils.unregister_class(cls)
