"""OpenCV camera <-> Blender camera, as plain numbers (no bpy here, so it is testable alone).

Blender's camera (``BKE_camera_params_compute_viewplane``) with ``sensor_fit='HORIZONTAL'``,
focal length ``lens`` (mm), sensor width ``sw`` (mm), render size ``W x H`` and render pixel
aspect ``ax : ay`` maps a point in Blender camera axes (x right, y up, looking down -z) at
depth ``z`` to pixel-corner coordinates (origin at the image's top-left corner)::

    fx = lens / sw * W                 fy = fx * ax / ay
    u  = fx * x / z + W / 2 - shift_x * W
    v  = fy * (-y) / z + H / 2 + shift_y * W * ay / ax      (rows counted from the top)

OpenCV puts the *centre* of the top-left pixel at (0, 0), half a pixel from Blender's corner
origin, so ``cx = W/2 - 0.5 - shift_x W`` and ``cy = H/2 - 0.5 + shift_y W ay/ax``. With
``sensor_fit='VERTICAL'`` the shifts are in units of ``H * ay/ax`` instead of ``W``, and ``fx``
is ``lens / sensor_height * H * ay / ax``. ``'AUTO'`` picks horizontal when ``W ax >= H ay``.

What Blender cannot represent: skew (``K[0,1]``) and lens distortion. :func:`opencv_to_blender`
drops both and says so in ``CameraParams.dropped``; the exact values are kept on the camera
object as custom properties by ``addon/scene.py`` so nothing is lost.

Axes: OpenCV's camera has +y down and +z forward; Blender's has +y up and -z forward, so a
camera-space point maps by ``diag(1, -1, -1)``. ``matrix_world`` (camera to world) is
``[[R^T diag(1,-1,-1), C], [0, 1]]`` with ``C = -R^T t``.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

CV_TO_BLENDER_CAM = np.diag([1.0, -1.0, -1.0])
DEFAULT_SENSOR_WIDTH = 36.0


@dataclass
class CameraParams:
    """The Blender-side numbers for one camera: camera data, render settings and pose."""

    lens: float
    sensor_width: float
    sensor_height: float
    sensor_fit: str
    shift_x: float
    shift_y: float
    resolution_x: int
    resolution_y: int
    pixel_aspect_x: float
    pixel_aspect_y: float
    matrix_world: np.ndarray  # (4, 4) camera to world, Blender camera axes
    dropped: list = field(default_factory=list)  # human-readable notes on what was not representable


def pose_to_matrix_world(R, t) -> np.ndarray:
    """World-to-camera OpenCV pose (R, t) to a Blender camera's 4x4 ``matrix_world``."""
    R = np.asarray(R, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64).reshape(3)
    M = np.eye(4)
    M[:3, :3] = R.T @ CV_TO_BLENDER_CAM
    M[:3, 3] = -R.T @ t
    return M


def matrix_world_to_pose(M):
    """A Blender camera's ``matrix_world`` (any scale is removed) to OpenCV (R, t)."""
    M = np.asarray(M, dtype=np.float64)
    A = M[:3, :3]
    # Remove object scale: Blender normalises the camera matrix before using it.
    A = A / np.linalg.norm(A, axis=0, keepdims=True)
    Rcw = A @ CV_TO_BLENDER_CAM  # camera(OpenCV) -> world
    R = Rcw.T
    t = -R @ M[:3, 3]
    return R, t


def pixel_aspect(fx: float, fy: float):
    """Render pixel aspect (ax, ay), both >= 1 as Blender requires, with ``fy / fx = ax / ay``."""
    r = fy / fx
    return (r, 1.0) if r >= 1.0 else (1.0, 1.0 / r)


def opencv_to_blender(camera, sensor_width: float = DEFAULT_SENSOR_WIDTH) -> CameraParams:
    """Blender camera settings that reproduce an OpenCV :class:`~core.capture.Camera`.

    Parameters
    ----------
    camera : core.capture.Camera
    sensor_width : float
        Sensor width in mm (any value works; the focal length in mm is scaled to match).

    Returns
    -------
    CameraParams
        ``sensor_fit`` is always ``'HORIZONTAL'``. ``dropped`` lists skew and distortion when
        they are non-zero.
    """
    W, H = int(camera.width), int(camera.height)
    fx, fy, cx, cy = camera.fx, camera.fy, camera.cx, camera.cy
    ax, ay = pixel_aspect(fx, fy)
    lens = fx * sensor_width / W
    shift_x = (W / 2.0 - 0.5 - cx) / W
    shift_y = (cy + 0.5 - H / 2.0) * (ay / ax) / W
    dropped = []
    if camera.skew != 0.0:
        dropped.append(f"skew K[0,1] = {camera.skew:g} px (Blender cameras have none)")
    if camera.has_distortion:
        dropped.append("lens distortion " + " ".join(f"{d:g}" for d in camera.dist_coeffs())
                       + " (not applied by Blender cameras; kept as a custom property)")
    return CameraParams(
        lens=lens, sensor_width=sensor_width, sensor_height=sensor_width * H / W,
        sensor_fit="HORIZONTAL", shift_x=shift_x, shift_y=shift_y,
        resolution_x=W, resolution_y=H, pixel_aspect_x=ax, pixel_aspect_y=ay,
        matrix_world=pose_to_matrix_world(camera.R, camera.t), dropped=dropped)


def blender_to_intrinsics(lens, sensor_width, sensor_height, sensor_fit, shift_x, shift_y,
                          resolution_x, resolution_y, pixel_aspect_x=1.0, pixel_aspect_y=1.0,
                          resolution_percentage=100):
    """Blender camera and render settings to the OpenCV K (3, 3) and image size (W, H)."""
    s = resolution_percentage / 100.0
    W = int(round(resolution_x * s))
    H = int(round(resolution_y * s))
    ax, ay = float(pixel_aspect_x), float(pixel_aspect_y)
    ycor = ay / ax
    fit = sensor_fit
    if fit == "AUTO":
        fit = "HORIZONTAL" if W * ax >= H * ay else "VERTICAL"
        sensor = sensor_width
    else:
        sensor = sensor_width if fit == "HORIZONTAL" else sensor_height
    viewfac = W if fit == "HORIZONTAL" else ycor * H
    fx = lens * viewfac / sensor
    fy = fx / ycor
    cx = W / 2.0 - 0.5 - shift_x * viewfac
    cy = H / 2.0 - 0.5 + shift_y * viewfac / ycor
    K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    return K, (W, H)
