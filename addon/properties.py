"""Settings saved in the .blend: ``scene.emc`` (:class:`EMC_PG_settings`).

The sidebar edits these; operators read them (the import operator copies them into its own
properties so it can also run from File > Import or a script with explicit arguments).
Later stages add their own fields here.
"""
from __future__ import annotations

import bpy
from bpy.props import FloatProperty, IntProperty, PointerProperty, StringProperty


class EMC_PG_settings(bpy.types.PropertyGroup):
    """Elastic Mesh Capture settings of one scene."""

    capture_path: StringProperty(
        name="Capture",
        description="A capture folder holding capture.json, a capture.json file, or a "
                    "calibration file (OpenCV YAML/XML, COLMAP, Middlebury *_par.txt, "
                    "transforms.json, dome listing); a calibration file also needs an "
                    "Images pattern",
        subtype="FILE_PATH", default="")
    images: StringProperty(
        name="Images",
        description="Footage pattern per camera, relative to the calibration file's folder, "
                    "with {camera} and {frame} fields and Python format specs, e.g. "
                    "images/{camera}/{frame:04d}.png or videos/{camera}.mp4. "
                    "Ignored when a capture.json is given (it names its own)",
        default="")
    masks: StringProperty(
        name="Masks",
        description="Optional silhouette pattern, like Images; shown as a second, hidden "
                    "camera background. Ignored with a capture.json",
        default="")
    camera_offset: IntProperty(
        name="Camera Offset",
        description="Added to integer camera names before they fill {camera} (dome-lkB "
                    "numbers cameras from 0 and images from 1: offset 1). Ignored with a "
                    "capture.json",
        default=0)
    mask_camera_offset: IntProperty(
        name="Mask Offset",
        description="Camera Offset for the Masks pattern (dome-lkB: 0, its masks are numbered "
                    "like its cameras). Ignored with a capture.json",
        default=0)
    frames: StringProperty(
        name="Frames",
        description="Frame range to import as A-B (inclusive); empty means the capture's "
                    "own range, or every frame found on disk",
        default="")
    fps: FloatProperty(
        name="FPS",
        description="Frame rate of the footage; 0 keeps the capture's (25 if it gives none)",
        default=0.0, min=0.0, soft_max=240.0)
    collection: PointerProperty(
        name="Capture Collection",
        description="The imported capture whose cameras Export Cameras writes when no camera "
                    "is selected (set by Import)",
        type=bpy.types.Collection)


classes = (EMC_PG_settings,)


def register():
    for cls in classes:
        bpy.utils.register_class(cls)
    bpy.types.Scene.emc = PointerProperty(type=EMC_PG_settings,
                                          description="Elastic Mesh Capture settings")


def unregister():
    del bpy.types.Scene.emc
    for cls in reversed(classes):
        bpy.utils.unregister_class(cls)
