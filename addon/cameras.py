"""Rig <-> Blender camera objects.

The capture's world (the calibration's units and axes) lives under one Empty, the *capture
root*. The root carries a rotation that makes the rig's average "up" (the cameras' image-up
direction) Blender's +Z, so footage looks upright in the viewport, while everything parented
to it (cameras, the tracked mesh) keeps calibration coordinates as its local coordinates.
``matrix_parent_inverse`` of every child is the identity, so ``obj.matrix_basis`` *is* the pose
in calibration coordinates.

Blender's render resolution and pixel aspect are scene-wide. Each camera stores its own
(custom properties ``emc_*``); :func:`apply_camera_render_settings` puts one camera's values on
the scene, which the "Look Through" operator does when switching cameras.

Exactness. Blender stores lens, shift and transforms as 32-bit floats, and a Blender object
holds a pure rotation, while calibration files carry 64-bit values and rotations that are
orthonormal only to the file's printed precision (the dome listing's R deviate by ~1e-5).
So :func:`camera_to_blender` gives Blender the *nearest rotation* (SVD) and keeps the exact
calibration on the object (``emc_K``, ``emc_dist``, ``emc_R``, ``emc_t``), together with a
snapshot of the Blender values it set (``emc_snapshot``). :func:`camera_from_blender` returns
the exact calibration while the camera is untouched (its Blender values still equal the
snapshot) and Blender's values once it has been edited, so an unedited rig exports
bit-for-bit and an edited one exports what Blender shows.
"""
from __future__ import annotations

import bpy
import numpy as np
from mathutils import Matrix, Vector

from ..core.capture import Camera, Rig
from .camera_math import blender_to_intrinsics, matrix_world_to_pose, opencv_to_blender

ROOT_PROP = "emc_capture_root"
CAMERA_PROP = "emc_camera"
SNAPSHOT_PROP = "emc_snapshot"
#: Deviation of R from a rotation (max |R R^T - I|) above which import warns.
ROTATION_WARN = 1e-9


def nearest_rotation(R) -> np.ndarray:
    """The rotation closest to ``R`` (3, 3) in the Frobenius norm (SVD polar factor)."""
    U, _, Vt = np.linalg.svd(np.asarray(R, dtype=np.float64))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    return U @ D @ Vt


def rotation_deviation(R) -> float:
    """``max |R R^T - I|``: how far ``R`` is from a rotation."""
    R = np.asarray(R, dtype=np.float64)
    return float(np.abs(R @ R.T - np.eye(3)).max())


def rig_up_vector(rig: Rig) -> np.ndarray:
    """Mean image-up direction of the cameras, in world coordinates (unit)."""
    ups = np.array([-c.R[1] for c in rig])
    u = ups.sum(axis=0)
    n = np.linalg.norm(u)
    return u / n if n > 1e-9 else np.array([0.0, 0.0, 1.0])


def up_rotation(up) -> Matrix:
    """The smallest rotation taking ``up`` to +Z, as a 4x4 Matrix."""
    q = Vector(tuple(up)).rotation_difference(Vector((0.0, 0.0, 1.0)))
    return q.to_matrix().to_4x4()


def _new_object(name, data, collection):
    obj = bpy.data.objects.new(name, data)
    collection.objects.link(obj)
    return obj


def create_capture_root(collection, name: str, up=None) -> bpy.types.Object:
    root = _new_object(name, None, collection)
    root.empty_display_type = "ARROWS"
    root[ROOT_PROP] = True
    if up is not None:
        root.matrix_world = up_rotation(up)
    return root


def blender_pose(camera: Camera) -> np.ndarray:
    """The 4x4 ``matrix_basis`` (relative to the capture root) Blender gets for ``camera``.

    ``pose_to_matrix_world`` of the nearest rotation to ``camera.R`` (see module docstring).
    """
    from .camera_math import pose_to_matrix_world

    return pose_to_matrix_world(nearest_rotation(camera.R), camera.t)


def camera_to_blender(camera: Camera, collection, root=None, name_prefix: str = "") -> bpy.types.Object:
    """Create one Blender camera object for ``camera`` (parented to ``root`` if given).

    Parameters
    ----------
    camera : core.capture.Camera
    collection : bpy.types.Collection
        Where the new object is linked.
    root : bpy.types.Object, optional
        The capture root; the camera's local transform is then its calibration pose.
    name_prefix : str
        Prepended to the object's and camera data's names (Blender adds ``.001`` on clashes).

    Returns
    -------
    bpy.types.Object
        ``obj["emc_dropped"]`` says what Blender could not represent (skew, distortion, a
        non-orthonormal R), all of which stay exact in the ``emc_*`` custom properties.
    """
    data = bpy.data.cameras.new(name_prefix + camera.name)
    obj = _new_object(name_prefix + camera.name, data, collection)
    write_camera(obj, camera)
    if root is not None:
        obj.parent = root
        obj.matrix_parent_inverse = Matrix.Identity(4)
    obj.matrix_basis = Matrix(blender_pose(camera).tolist())
    obj["emc_R"] = [float(v) for v in camera.R.ravel()]
    obj["emc_t"] = [float(v) for v in camera.t]
    dev = rotation_deviation(camera.R)
    if dev > ROTATION_WARN:
        note = (f"R is a rotation only to {dev:.1e} (max |R R^T - I|); Blender holds the "
                "nearest rotation, the exact R is kept as a custom property")
        obj["emc_dropped"] = "; ".join(filter(None, [obj["emc_dropped"], note]))
    obj[SNAPSHOT_PROP] = _snapshot(obj)
    return obj


def _snapshot(obj) -> list:
    """The Blender-side values that define the camera (float32 as Blender holds them)."""
    cam = obj.data
    vals = [cam.lens, cam.sensor_width, cam.sensor_height, cam.shift_x, cam.shift_y,
            float(cam.type == "PERSP"), float(["AUTO", "HORIZONTAL", "VERTICAL"].index(cam.sensor_fit))]
    vals += [float(v) for row in obj.matrix_basis for v in row]
    vals += [float(v) for row in obj.matrix_parent_inverse for v in row]
    return [float(v) for v in vals]


def is_unedited(obj) -> bool:
    """True when ``obj``'s lens, sensor, shift and local transform are as import set them."""
    snap = obj.get(SNAPSHOT_PROP)
    return (snap is not None and capture_root_of(obj) is not None
            and list(snap) == _snapshot(obj))


def write_camera(obj, camera: Camera):
    """Set an existing camera object's lens, sensor, shift and stored intrinsics to ``camera``."""
    p = opencv_to_blender(camera)
    obj.pop(SNAPSHOT_PROP, None)  # Blender values change: the exact calibration no longer applies
    cam = obj.data
    cam.type = "PERSP"
    cam.sensor_fit = p.sensor_fit
    cam.sensor_width = p.sensor_width
    cam.sensor_height = p.sensor_height
    cam.lens_unit = "MILLIMETERS"
    cam.lens = p.lens
    cam.shift_x = p.shift_x
    cam.shift_y = p.shift_y
    obj[CAMERA_PROP] = camera.name
    obj["emc_K"] = [float(v) for v in camera.K.ravel()]
    obj["emc_dist"] = [float(v) for v in camera.dist]
    obj["emc_size"] = [camera.width, camera.height]
    obj["emc_pixel_aspect"] = [p.pixel_aspect_x, p.pixel_aspect_y]
    obj["emc_dropped"] = "; ".join(p.dropped)
    return p


def apply_camera_render_settings(scene, obj):
    """Make ``obj`` the scene camera and set the scene's resolution and pixel aspect to its own."""
    size = obj.get("emc_size")
    aspect = obj.get("emc_pixel_aspect")
    if size is not None:
        scene.render.resolution_x, scene.render.resolution_y = int(size[0]), int(size[1])
        scene.render.resolution_percentage = 100
    if aspect is not None:
        scene.render.pixel_aspect_x, scene.render.pixel_aspect_y = float(aspect[0]), float(aspect[1])
    scene.camera = obj


def capture_root_of(obj):
    p = obj.parent
    while p is not None:
        if p.get(ROOT_PROP):
            return p
        p = p.parent
    return None


def camera_from_blender(obj, scene, use_own_settings: bool = True) -> Camera:
    """Read a Blender camera back as an OpenCV :class:`Camera` in calibration coordinates.

    Pose is taken relative to the capture root when the camera has one (else Blender world).
    Intrinsics come from Blender's current lens, sensor and shift; the resolution and pixel
    aspect are the camera's own (``emc_size``/``emc_pixel_aspect``) when stored and
    ``use_own_settings``, else the scene's. Skew and distortion, which Blender cannot hold,
    come from the stored ``emc_K``/``emc_dist`` when present. A camera that is unedited since
    import (:func:`is_unedited`) returns its exact stored calibration instead.
    """
    if use_own_settings and is_unedited(obj) and "emc_R" in obj and "emc_size" in obj:
        size = obj["emc_size"]
        return Camera(obj.get(CAMERA_PROP, obj.name), int(size[0]), int(size[1]),
                      np.reshape(list(obj["emc_K"]), (3, 3)), list(obj.get("emc_dist", [])),
                      np.reshape(list(obj["emc_R"]), (3, 3)), list(obj["emc_t"]))
    if obj.type != "CAMERA":
        raise ValueError(f"object {obj.name!r} is not a camera")
    cam = obj.data
    if cam.type != "PERSP":
        raise ValueError(f"camera {obj.name!r} is {cam.type.lower()}, only perspective cameras "
                         "can be exported as OpenCV cameras")
    r = scene.render
    size = obj.get("emc_size") if use_own_settings else None
    aspect = obj.get("emc_pixel_aspect") if use_own_settings else None
    W, H = (int(size[0]), int(size[1])) if size is not None else (r.resolution_x, r.resolution_y)
    ax, ay = (float(aspect[0]), float(aspect[1])) if aspect is not None else (r.pixel_aspect_x, r.pixel_aspect_y)
    pct = 100 if size is not None else r.resolution_percentage
    K, (W, H) = blender_to_intrinsics(cam.lens, cam.sensor_width, cam.sensor_height, cam.sensor_fit,
                                      cam.shift_x, cam.shift_y, W, H, ax, ay, pct)
    stored = obj.get("emc_K")
    if stored is not None:
        K[0, 1] = float(list(stored)[1])
    dist = list(obj.get("emc_dist", []))
    M = np.array(obj.matrix_world)
    root = capture_root_of(obj)
    if root is not None:
        M = np.array(root.matrix_world.inverted()) @ M
    R, t = matrix_world_to_pose(M)
    return Camera(obj.get(CAMERA_PROP, obj.name), W, H, K, dist, R, t)


def rig_from_objects(objects, scene) -> Rig:
    """A Rig from Blender camera objects (sorted by name)."""
    cams = [camera_from_blender(o, scene) for o in sorted(objects, key=lambda o: o.name) if o.type == "CAMERA"]
    return Rig(cams, source=f"Blender scene {scene.name!r}")
