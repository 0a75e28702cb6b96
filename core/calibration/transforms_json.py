"""Reader for ``transforms.json`` camera files (nerfstudio and instant-ngp / original NeRF).

Layout: a JSON object with a ``frames`` list; each frame has ``file_path`` and
``transform_matrix`` (4x4, or its top 3x4 rows). Intrinsics may be given at the top level
(shared) or per frame (a frame's value wins):

* size ``w``, ``h`` (pixels). If absent, the size is read from the frame's image header
  (``file_path`` relative to the JSON file's folder; without an extension, ``.png``,
  ``.jpg``, ``.jpeg`` are tried, as instant-ngp does); if that fails too, CalibrationError.
* focal length ``fl_x``, ``fl_y`` (pixels); else ``camera_angle_x`` / ``camera_angle_y``
  (full field of view, radians: ``f = 0.5 * w / tan(0.5 * angle)``); else ``x_fov`` /
  ``y_fov`` (degrees, instant-ngp). One axis given means the same focal length on both
  (instant-ngp's rule).
* principal point ``cx``, ``cy`` (pixels), default ``w / 2``, ``h / 2``.
* distortion ``k1 k2 k3 k4 p1 p2`` (missing = 0). nerfstudio's perspective model is
  ``1 + k1 r^2 + k2 r^4 + k3 r^6 + k4 r^8`` plus OpenCV's tangential terms, so k1, k2, k3,
  p1, p2 map to OpenCV's and a non-zero ``k4`` (an r^8 term OpenCV lacks) is an error.
* ``camera_model`` (nerfstudio): ``OPENCV``, ``PINHOLE`` (or absent) are read; fisheye,
  equirectangular etc. are errors, as is instant-ngp's ``"is_fisheye": true``.

Poses: ``transform_matrix`` is camera-to-world with OpenGL / Blender camera axes (+x right,
+y up, looking down -z). OpenCV axes are ``diag(1, -1, -1)`` of those, so
``R = (C2W[:3, :3] diag(1, -1, -1))^T`` and ``t = -R C2W[:3, 3]``. The world frame is the
file's own; instant-ngp's ``scale``/``offset``/``aabb_scale`` and nerfstudio's
``applied_transform`` (already baked into the matrices) are not applied.

Pixel centres: both tools generate the ray of pixel (i, j) through (i + 0.5, j + 0.5)
(nerfstudio ``Cameras.get_image_coords(pixel_offset=0.5)``; instant-ngp
``uv = (pixel + 0.5) / resolution`` with the principal point stored as ``cx / w``), i.e. the
top-left pixel's centre is (0.5, 0.5). Reading subtracts 0.5 from cx and cy.

Camera names are the ``file_path`` stems (``./images/frame_00001.png`` -> ``frame_00001``).
"""
from __future__ import annotations

import json
import math
from pathlib import Path, PurePosixPath

import numpy as np

from ..capture import Rig
from ._common import CalibrationError, image_size, line_of, make_camera, make_rig, read_text

__all__ = ["read_transforms_json", "PIXEL_OFFSET"]

#: x_file = x_opencv + 0.5 (nerfstudio and instant-ngp pixel centres).
PIXEL_OFFSET = 0.5

#: OpenGL camera axes -> OpenCV camera axes.
_GL_TO_CV = np.diag([1.0, -1.0, -1.0])

_INTRINSIC_KEYS = ("w", "h", "fl_x", "fl_y", "cx", "cy", "camera_angle_x", "camera_angle_y",
                   "x_fov", "y_fov", "k1", "k2", "k3", "k4", "p1", "p2", "camera_model",
                   "is_fisheye")
_SUPPORTED_MODELS = ("OPENCV", "PINHOLE", "SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL", "PERSPECTIVE")


def read_transforms_json(path) -> Rig:
    """Read a nerfstudio or instant-ngp ``transforms.json`` (layout: module docstring).

    Parameters
    ----------
    path : str or Path
        The JSON file.

    Returns
    -------
    Rig
        One camera per frame, in file order, named by the ``file_path`` stem, converted to
        OpenCV axes, world->camera R, t and the project's pixel-centre convention.

    Raises
    ------
    CalibrationError
        For invalid JSON (with the line), a frame missing its pose or intrinsics, an
        unsupported camera model or an invalid rotation (with the frame's line when found).
    """
    path = Path(path)
    text = read_text(path)
    try:
        meta = json.loads(text)
    except json.JSONDecodeError as e:
        raise CalibrationError(path, f"invalid JSON: {e.msg} (column {e.colno})", e.lineno) from None
    if not isinstance(meta, dict) or not isinstance(meta.get("frames"), list):
        raise CalibrationError(path, "expected a JSON object with a 'frames' list")
    if not meta["frames"]:
        raise CalibrationError(path, "'frames' is empty")
    shared = {k: meta[k] for k in _INTRINSIC_KEYS if k in meta}
    cameras = []
    last_line = 1
    for i, frame in enumerate(meta["frames"]):
        if not isinstance(frame, dict):
            raise CalibrationError(path, f"frames[{i}] is not an object")
        fp = frame.get("file_path")
        if not isinstance(fp, str) or not fp:
            raise CalibrationError(path, f"frames[{i}] has no 'file_path'")
        line = line_of(text, json.dumps(fp)[1:-1], last_line) or line_of(text, fp)
        if line:
            last_line = line
        name = PurePosixPath(fp.replace("\\", "/")).stem
        cameras.append(_frame_camera(path, frame, {**shared, **{k: frame[k] for k in
                                                               _INTRINSIC_KEYS if k in frame}},
                                     name, fp, line, i))
    return make_rig(cameras, path)


def _num(path, d: dict, key: str, name, line, default=None) -> float | None:
    v = d.get(key, default)
    if v is None:
        return None
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise CalibrationError(path, f"{key!r} must be a finite number, got {v!r}", line, name)
    return float(v)


def _frame_camera(path: Path, frame: dict, intr: dict, name: str, fp: str, line, index: int):
    model = intr.get("camera_model")
    if model is not None and str(model).upper() not in _SUPPORTED_MODELS:
        raise CalibrationError(path, f"camera_model {model!r} is not supported (only perspective "
                               "models: OPENCV, PINHOLE)", line, name)
    if intr.get("is_fisheye"):
        raise CalibrationError(path, "fisheye cameras (is_fisheye) are not supported", line, name)

    w, h = _num(path, intr, "w", name, line), _num(path, intr, "h", name, line)
    if w is None or h is None:
        size = _find_image_size(path.parent, fp)
        if size is None:
            raise CalibrationError(path, f"no image size: 'w'/'h' are missing and the image "
                                   f"{fp!r} was not found to read it from", line, name)
        w = w if w is not None else float(size[0])
        h = h if h is not None else float(size[1])
    if w != round(w) or h != round(h) or w <= 0 or h <= 0:
        raise CalibrationError(path, f"image size must be positive integers, got {w:g} x {h:g}",
                               line, name)

    fx = _num(path, intr, "fl_x", name, line)
    fy = _num(path, intr, "fl_y", name, line)
    if fx is None and "camera_angle_x" in intr:
        fx = 0.5 * w / math.tan(0.5 * _num(path, intr, "camera_angle_x", name, line))
    if fy is None and "camera_angle_y" in intr:
        fy = 0.5 * h / math.tan(0.5 * _num(path, intr, "camera_angle_y", name, line))
    if fx is None and "x_fov" in intr:
        fx = 0.5 * w / math.tan(0.5 * math.radians(_num(path, intr, "x_fov", name, line)))
    if fy is None and "y_fov" in intr:
        fy = 0.5 * h / math.tan(0.5 * math.radians(_num(path, intr, "y_fov", name, line)))
    if fx is None and fy is None:
        raise CalibrationError(path, "no focal length: expected fl_x/fl_y, camera_angle_x/y or "
                               "x_fov/y_fov", line, name)
    fx = fy if fx is None else fx
    fy = fx if fy is None else fy
    cx = _num(path, intr, "cx", name, line, w / 2.0)
    cy = _num(path, intr, "cy", name, line, h / 2.0)
    k1, k2, k3, k4, p1, p2 = (_num(path, intr, k, name, line, 0.0)
                              for k in ("k1", "k2", "k3", "k4", "p1", "p2"))
    if k4 != 0:
        raise CalibrationError(path, f"k4 = {k4:g}: nerfstudio's r^8 radial term has no OpenCV "
                               "equivalent", line, name)
    K = np.array([[fx, 0.0, cx - PIXEL_OFFSET], [0.0, fy, cy - PIXEL_OFFSET], [0.0, 0.0, 1.0]])
    dist = [k1, k2, p1, p2, k3]

    M = frame.get("transform_matrix")
    try:
        M = np.asarray(M, dtype=np.float64)
    except (TypeError, ValueError):
        raise CalibrationError(path, f"frames[{index}]: transform_matrix is not a numeric matrix",
                               line, name) from None
    if M.shape not in ((4, 4), (3, 4)) or not np.all(np.isfinite(M)):
        raise CalibrationError(path, f"frames[{index}]: transform_matrix must be a finite 4x4 "
                               f"(or 3x4) matrix, got shape {M.shape}", line, name)
    if M.shape == (4, 4) and np.abs(M[3] - [0, 0, 0, 1]).max() > 1e-9:
        raise CalibrationError(path, f"frames[{index}]: transform_matrix's last row must be "
                               f"0 0 0 1, got {M[3].tolist()}", line, name)
    R_c2w = M[:3, :3] @ _GL_TO_CV
    R = R_c2w.T
    t = -R @ M[:3, 3]
    return make_camera(path, name, int(w), int(h), K, dist, R, t, line=line)


def _find_image_size(folder: Path, file_path: str):
    p = folder / file_path
    size = image_size(p)
    if size is None and not p.suffix:
        for ext in (".png", ".jpg", ".jpeg"):
            size = image_size(p.with_name(p.name + ext))
            if size:
                break
    return size
