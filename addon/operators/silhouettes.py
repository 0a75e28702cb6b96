"""``emc.preview_silhouettes``: a camera's silhouette drawn over its background footage.

For each chosen capture camera (the selected ones, else the active one) and the current frame,
core computes the silhouette exactly as the tracker will (``FrameLoader.silhouette`` with the
sidebar's method and thresholds, clean-up included). It is written into one generated image
per camera, ``"EMC Silhouette <camera>"``, coloured where the performer is and transparent
elsewhere, and that image is shown as an extra background entry of the camera at the chosen
opacity. Running it again (another frame, other settings) rewrites the same image and updates
the same entry: nothing is duplicated. The image is packed into the .blend, so a saved file
shows the last preview. ``emc.clear_silhouette_preview`` removes the entries and images.

Pixel rows: core's masks have row 0 at the top, Blender's image buffer at the bottom; rows are
flipped when written.
"""
from __future__ import annotations

import bpy
import numpy as np
from bpy.props import BoolProperty

from ..cameras import CAMERA_PROP
from . import stages

#: Custom property of a preview image: the camera object it belongs to.
PREVIEW_PROP = "emc_silhouette_preview"
#: Foreground colour of the preview (RGB, 0..1): a magenta that stands out from skin and green.
COLOUR = (1.0, 0.1, 0.7)


def preview_image_name(cam_obj) -> str:
    return f"EMC Silhouette {cam_obj.name}"


def _preview_image(cam_obj, width: int, height: int):
    """The camera's preview image (created, or resized when the camera's size changed)."""
    img = next((i for i in bpy.data.images if i.get(PREVIEW_PROP) == cam_obj.name), None)
    if img is not None and tuple(img.size) != (width, height):
        bpy.data.images.remove(img)
        img = None
    if img is None:
        img = bpy.data.images.new(preview_image_name(cam_obj), width, height, alpha=True)
        img[PREVIEW_PROP] = cam_obj.name
    return img


def _background_entry(cam_data, img):
    """The background entry showing ``img`` on ``cam_data`` (added if missing)."""
    for bg in cam_data.background_images:
        if bg.source == 'IMAGE' and bg.image is not None and bg.image.get(PREVIEW_PROP):
            return bg
    bg = cam_data.background_images.new()
    bg.source = 'IMAGE'
    bg.frame_method = 'STRETCH'   # spans the camera frame exactly, like the footage
    bg.display_depth = 'BACK'
    return bg


def mask_to_rgba(mask: np.ndarray, colour=COLOUR) -> np.ndarray:
    """(H, W) bool mask -> (H * W * 4,) float32 RGBA in Blender's bottom-up row order.

    Foreground pixels get ``colour`` with alpha 1, background pixels alpha 0.
    """
    m = np.asarray(mask, bool)[::-1]
    rgba = np.zeros(m.shape + (4,), np.float32)
    rgba[m] = (*colour, 1.0)
    return rgba.ravel()


def show_silhouette(cam_obj, mask: np.ndarray, frame: int, alpha: float = 0.5):
    """Write ``mask`` into the camera's preview image and show it over its background.

    Returns
    -------
    (bpy.types.Image, CameraBackgroundImage)
    """
    H, W = mask.shape
    img = _preview_image(cam_obj, W, H)
    img.pixels.foreach_set(mask_to_rgba(mask))
    img["emc_frame"] = int(frame)
    img["emc_coverage"] = float(np.count_nonzero(mask)) / mask.size
    img.update()
    try:
        img.pack()  # a generated image is lost on save unless packed
    except RuntimeError:
        pass
    cam = cam_obj.data
    cam.show_background_images = True
    bg = _background_entry(cam, img)
    bg.image = img
    bg.alpha = float(alpha)
    bg.show_background_image = True
    return img, bg


def compute_silhouette(scene, cam_obj, frame: int) -> np.ndarray:
    """The cleaned silhouette (H, W) bool of capture camera ``cam_obj`` at ``frame`` (core)."""
    from ...core.frames import FootageError
    from ...core.observations import FrameLoader
    from ..properties import silhouette_settings

    cap = stages.scene_capture(scene)
    name = cam_obj.get(CAMERA_PROP, cam_obj.name)
    try:
        cam = cap.rig.by_name(name)
    except (KeyError, ValueError) as e:
        raise FootageError(f"camera object {cam_obj.name!r}: camera {name!r} is not in the "
                           f"capture ({e})") from None
    loader = FrameLoader(cap, silhouette_settings(scene.emc))
    key = cap.frame_key(frame)
    if not cap.images.has(cam.name, key):
        raise FootageError(f"camera {cam.name!r}: no image for frame {frame}")
    img = cap.images.read(cam.name, key, rgb=True)
    return loader.silhouette(cam, frame, img)


class EMC_OT_preview_silhouettes(bpy.types.Operator):
    """Compute the selected capture cameras' silhouettes at the current frame (with the Silhouettes settings) and show them over the cameras' footage"""

    bl_idname = "emc.preview_silhouettes"
    bl_label = "Preview Silhouettes"
    bl_options = {'REGISTER', 'UNDO'}

    all_cameras: BoolProperty(name="All Cameras", default=False,
                              description="Preview every capture camera, not only the "
                                          "selected ones")

    @classmethod
    def poll(cls, context):
        return stages.poll_reason(cls, stages.capture_reason(context.scene))

    def execute(self, context):
        scene = context.scene
        if self.all_cameras:
            r = stages.capture_reason(scene)
            cams = stages.capture_cameras(scene)
        else:
            r = stages.silhouette_reason(context)
            cams = stages.preview_cameras(context)
        if r:
            self.report({'ERROR'}, r)
            return {'CANCELLED'}
        frame = scene.frame_current
        done, failed = [], []
        for obj in cams:
            try:
                mask = compute_silhouette(scene, obj, frame)
            except (ValueError, OSError) as e:
                failed.append(f"{obj.name}: {e}")
                continue
            show_silhouette(obj, mask, frame, scene.emc.silhouette.preview_alpha)
            done.append(obj.name)
        for f in failed:
            print(f"emc.preview_silhouettes: {f}")
        if not done:
            self.report({'ERROR'}, "No silhouette: " + "; ".join(failed[:3]))
            return {'CANCELLED'}
        if failed:
            self.report({'WARNING'}, f"{len(failed)} camera(s) failed: " + "; ".join(failed[:2]))
        self.report({'INFO'}, f"Silhouettes of frame {frame} shown on {len(done)} camera(s)")
        return {'FINISHED'}


class EMC_OT_clear_silhouette_preview(bpy.types.Operator):
    """Remove the silhouette previews from every capture camera"""

    bl_idname = "emc.clear_silhouette_preview"
    bl_label = "Clear Previews"
    bl_options = {'REGISTER', 'UNDO'}

    def execute(self, context):
        n = 0
        for obj in [o for o in context.scene.objects if o.type == 'CAMERA']:
            bgs = obj.data.background_images
            for bg in [b for b in bgs if b.image is not None and b.image.get(PREVIEW_PROP)]:
                bgs.remove(bg)
                n += 1
        for img in [i for i in bpy.data.images if i.get(PREVIEW_PROP)]:
            bpy.data.images.remove(img)
        self.report({'INFO'}, f"Removed {n} preview(s)")
        return {'FINISHED'}


classes = (EMC_OT_preview_silhouettes, EMC_OT_clear_silhouette_preview)


register, unregister = bpy.utils.register_classes_factory(classes)
