"""Reader and writers for COLMAP sparse models (text and binary).

A model is a folder with ``cameras.txt`` + ``images.txt`` (text) or ``cameras.bin`` +
``images.bin`` (binary); ``points3D`` is not needed and not read. :func:`read_colmap`
accepts the folder or either file (the other one is looked up beside it under its COLMAP
name, same kind first).

Text layout (COLMAP's documented output format; ``#`` starts a comment line)::

    cameras.txt:  CAMERA_ID MODEL WIDTH HEIGHT PARAMS[]
    images.txt:   IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME
                  POINTS2D[] as (X Y POINT3D_ID)     <- always the line after, may be empty

Binary layout (little endian, as COLMAP's ``Reconstruction::WriteCamerasBinary`` /
``WriteImagesBinary``)::

    cameras.bin:  uint64 num_cameras, then per camera:
                  uint32 camera_id, int32 model_id, uint64 width, uint64 height,
                  double params[num_params(model)]
    images.bin:   uint64 num_images, then per image:
                  uint32 image_id, double qw qx qy qz, double tx ty tz, uint32 camera_id,
                  name as bytes + NUL, uint64 num_points2D, then per point
                  double x, double y, int64 point3D_id

Camera models read: SIMPLE_PINHOLE (f cx cy), PINHOLE (fx fy cx cy), SIMPLE_RADIAL
(f cx cy k), RADIAL (f cx cy k1 k2), OPENCV (fx fy cx cy k1 k2 p1 p2) and FULL_OPENCV
(fx fy cx cy k1 k2 p1 p2 k3 k4 k5 k6); their distortion equals OpenCV's with the same
coefficients. Other models (fisheye, FOV, ...) raise :class:`CalibrationError`.

Poses: the quaternion ``(qw, qx, qy, qz)`` (Hamilton, normalised on reading as COLMAP does)
and ``t`` map world to camera, in OpenCV camera axes, so they are used unchanged.

Pixel centres: COLMAP puts the centre of the top-left pixel at (0.5, 0.5); the project
puts it at (0, 0). Reading subtracts 0.5 from cx and cy; writing adds it back.

One COLMAP *image* becomes one rig camera named by the image name exactly as stored
(extension and sub-folders kept, e.g. ``"cam03/frame0001.png"``).
"""
from __future__ import annotations

import struct
from pathlib import Path

import numpy as np

from ..capture import Camera, Rig
from ._common import CalibrationError, is_int, make_camera, make_rig, numbered_lines, \
    parse_numbers, read_text

__all__ = ["read_colmap", "write_colmap_text", "write_colmap_binary", "CAMERA_MODELS",
           "quaternion_to_rotation", "rotation_to_quaternion"]

#: COLMAP camera models: name -> (model_id, number of params). Only those with a reader below
#: are accepted; the ids are COLMAP's.
CAMERA_MODELS = {
    "SIMPLE_PINHOLE": (0, 3),
    "PINHOLE": (1, 4),
    "SIMPLE_RADIAL": (2, 4),
    "RADIAL": (3, 5),
    "OPENCV": (4, 8),
    "OPENCV_FISHEYE": (5, 8),
    "FULL_OPENCV": (6, 12),
    "FOV": (7, 5),
    "SIMPLE_RADIAL_FISHEYE": (8, 4),
    "RADIAL_FISHEYE": (9, 5),
    "THIN_PRISM_FISHEYE": (10, 12),
}
_MODEL_NAMES = {mid: name for name, (mid, _) in CAMERA_MODELS.items()}
_SUPPORTED = ("SIMPLE_PINHOLE", "PINHOLE", "SIMPLE_RADIAL", "RADIAL", "OPENCV", "FULL_OPENCV")

#: Offset between COLMAP's pixel coordinates and the project's: x_colmap = x_opencv + 0.5.
PIXEL_OFFSET = 0.5

_TEXT_NAMES = ("cameras.txt", "images.txt")
_BIN_NAMES = ("cameras.bin", "images.bin")


# -- quaternions ---------------------------------------------------------------------------

def quaternion_to_rotation(q) -> np.ndarray:
    """Unit quaternion ``(w, x, y, z)`` (normalised here) to a (3, 3) rotation matrix."""
    q = np.asarray(q, dtype=np.float64).reshape(4)
    w, x, y, z = q / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def rotation_to_quaternion(R) -> np.ndarray:
    """(3, 3) rotation matrix to the unit quaternion ``(w, x, y, z)`` with ``w >= 0``.

    Shepperd's method: divide by the largest of the four candidate components, so every
    rotation (including 180-degree turns) is converted accurately.
    """
    R = np.asarray(R, dtype=np.float64).reshape(3, 3)
    (r11, r12, r13), (r21, r22, r23), (r31, r32, r33) = R
    tr = r11 + r22 + r33
    if tr > 0:
        s = 2.0 * np.sqrt(tr + 1.0)
        q = [0.25 * s, (r32 - r23) / s, (r13 - r31) / s, (r21 - r12) / s]
    elif r11 > r22 and r11 > r33:
        s = 2.0 * np.sqrt(1.0 + r11 - r22 - r33)
        q = [(r32 - r23) / s, 0.25 * s, (r12 + r21) / s, (r13 + r31) / s]
    elif r22 > r33:
        s = 2.0 * np.sqrt(1.0 + r22 - r11 - r33)
        q = [(r13 - r31) / s, (r12 + r21) / s, 0.25 * s, (r23 + r32) / s]
    else:
        s = 2.0 * np.sqrt(1.0 + r33 - r11 - r22)
        q = [(r21 - r12) / s, (r13 + r31) / s, (r23 + r32) / s, 0.25 * s]
    q = np.array(q)
    q /= np.linalg.norm(q)
    return -q if q[0] < 0 else q


# -- camera model <-> K, dist ----------------------------------------------------------------

def _intrinsics(model: str, params: np.ndarray):
    """COLMAP model params -> (K in COLMAP pixels, OpenCV dist)."""
    p = params
    if model == "SIMPLE_PINHOLE":
        fx = fy = p[0]; cx, cy = p[1], p[2]; dist = []
    elif model == "PINHOLE":
        fx, fy, cx, cy = p[:4]; dist = []
    elif model == "SIMPLE_RADIAL":
        fx = fy = p[0]; cx, cy = p[1], p[2]; dist = [p[3], 0.0, 0.0, 0.0]
    elif model == "RADIAL":
        fx = fy = p[0]; cx, cy = p[1], p[2]; dist = [p[3], p[4], 0.0, 0.0]
    elif model == "OPENCV":
        fx, fy, cx, cy = p[:4]; dist = list(p[4:8])
    elif model == "FULL_OPENCV":
        fx, fy, cx, cy = p[:4]; dist = list(p[4:12])
    else:  # pragma: no cover - filtered before
        raise AssertionError(model)
    K = np.array([[fx, 0.0, cx - PIXEL_OFFSET], [0.0, fy, cy - PIXEL_OFFSET], [0.0, 0.0, 1.0]])
    return K, dist


def _model_for(camera: Camera) -> tuple[str, list[float]]:
    """The simplest COLMAP model holding ``camera`` exactly, and its params (COLMAP pixels)."""
    if camera.skew != 0:
        raise ValueError(f"camera {camera.name!r}: COLMAP camera models have no skew "
                         f"(K[0,1] = {camera.skew:g})")
    d = camera.dist
    if np.any(d[8:] != 0):
        raise ValueError(f"camera {camera.name!r}: COLMAP has no thin-prism terms s1..s4")
    cx, cy = camera.cx + PIXEL_OFFSET, camera.cy + PIXEL_OFFSET
    if not camera.has_distortion:
        return "PINHOLE", [camera.fx, camera.fy, cx, cy]
    if np.all(d[4:] == 0):
        return "OPENCV", [camera.fx, camera.fy, cx, cy, *d[:4]]
    return "FULL_OPENCV", [camera.fx, camera.fy, cx, cy, *d[:8]]


# -- locating the files -------------------------------------------------------------------

def _model_files(path: Path) -> tuple[Path, Path, bool, bool]:
    """(cameras file, images file, cameras binary?, images binary?) for a folder or a file."""
    if path.is_dir():
        for names, binary in ((_BIN_NAMES, True), (_TEXT_NAMES, False)):
            cams, imgs = path / names[0], path / names[1]
            if cams.is_file() and imgs.is_file():
                return cams, imgs, binary, binary
        raise CalibrationError(path, "not a COLMAP model folder: needs cameras.bin + images.bin "
                               "or cameras.txt + images.txt")
    if not path.is_file():
        raise CalibrationError(path, "no such file or folder")
    kind, binary = sniff(path)
    if kind is None:
        raise CalibrationError(path, "not a COLMAP cameras or images file")
    order = (_BIN_NAMES, _TEXT_NAMES) if binary else (_TEXT_NAMES, _BIN_NAMES)
    other_idx = 1 if kind == "cameras" else 0
    for names in order:
        other = path.parent / names[other_idx]
        if other.is_file() and other.resolve() != path.resolve():
            other_binary = names is _BIN_NAMES
            if kind == "cameras":
                return path, other, binary, other_binary
            return other, path, other_binary, binary
    want = "images" if kind == "cameras" else "cameras"
    raise CalibrationError(path, f"this is a COLMAP {kind} file, but no {want}.bin or {want}.txt "
                           f"was found beside it in {path.parent}")


def sniff(path) -> tuple[str | None, bool]:
    """What a single COLMAP file holds, from its content: ``("cameras"|"images"|None, binary)``.

    Text files are recognised by COLMAP's header comments or the shape of their first data
    line; binary files by parsing their structure to the last byte. A binary file that does
    not parse is still recognised by its COLMAP file name, so the reader can say what is wrong.
    """
    path = Path(path)
    try:
        with open(path, "rb") as f:
            head = f.read(4096)
    except OSError:
        return None, False
    if b"\x00" in head:  # COLMAP binaries start with a uint64 count: NUL bytes
        for kind, fn in (("cameras", _parse_cameras_bin), ("images", _parse_images_bin)):
            try:
                fn(path)
                return kind, True
            except CalibrationError:
                pass
        if path.name in _BIN_NAMES:
            return path.name.split(".")[0], True
        return None, True
    text = head.decode("utf-8", errors="replace")
    kind = _sniff_text(text)
    return kind, False


def _sniff_text(text: str) -> str | None:
    for line in text.splitlines():
        s = line.strip()
        if not s:
            continue
        if s.startswith("#"):
            u = s.upper().replace(" ", "")
            if "CAMERA_ID,MODEL" in u or s.startswith("# Camera list"):
                return "cameras"
            if "IMAGE_ID,QW" in u or s.startswith("# Image list"):
                return "images"
            continue
        toks = s.split()
        if len(toks) >= 4 and is_int(toks[0]) and toks[1] in CAMERA_MODELS:
            return "cameras"
        if len(toks) >= 10 and is_int(toks[0]) and is_int(toks[8]):
            return "images"
        return None
    return None


# -- reading ------------------------------------------------------------------------------

def read_colmap(path) -> Rig:
    """Read a COLMAP sparse model (text or binary) as a rig, one camera per image.

    Parameters
    ----------
    path : str or Path
        The model folder, or its ``cameras.*`` or ``images.*`` file.

    Returns
    -------
    Rig
        Cameras in the order of the images file, named by image name, with cx, cy converted
        to the project's pixel-centre convention (``- 0.5``).

    Raises
    ------
    CalibrationError
        For a malformed file (message names the file and the line, or the byte offset for
        binary files), an unsupported camera model or an image whose camera is missing.
    """
    path = Path(path)
    cams_path, imgs_path, cam_binary, img_binary = _model_files(path)
    cams = _parse_cameras_bin(cams_path) if cam_binary else _parse_cameras_text(cams_path)
    images = _parse_images_bin(imgs_path) if img_binary else _parse_images_text(imgs_path)
    cameras = []
    for img in images:
        image_id, q, t, camera_id, name, where = img
        if camera_id not in cams:
            raise CalibrationError(imgs_path, f"image {image_id} ({name!r}) refers to camera "
                                   f"{camera_id}, which {cams_path.name} does not define",
                                   **where)
        model, w, h, params, cam_where = cams[camera_id]
        if model not in _SUPPORTED:
            raise CalibrationError(cams_path, f"camera model {model} is not supported (supported: "
                                   f"{', '.join(_SUPPORTED)})", **cam_where)
        K, dist = _intrinsics(model, params)
        qn = float(np.linalg.norm(q))
        if not qn > 1e-12:
            raise CalibrationError(imgs_path, f"image {image_id} ({name!r}): quaternion is zero",
                                   **where)
        cameras.append(make_camera(imgs_path, name, w, h, K, dist, quaternion_to_rotation(q), t,
                                   line=where.get("line")))
    return make_rig(cameras, imgs_path.parent)


def _check_params(path, model: str, params, where: dict):
    if model not in CAMERA_MODELS:
        raise CalibrationError(path, f"unknown COLMAP camera model {model!r}", **where)
    n = CAMERA_MODELS[model][1]
    if len(params) != n:
        raise CalibrationError(path, f"camera model {model} takes {n} parameters, got {len(params)}",
                               **where)


def _parse_cameras_text(path: Path) -> dict:
    out = {}
    for ln, toks in numbered_lines(read_text(path)):
        if not toks or toks[0].startswith("#"):
            continue
        where = {"line": ln}
        if len(toks) < 4:
            raise CalibrationError(path, "expected CAMERA_ID MODEL WIDTH HEIGHT PARAMS[]", ln)
        if not is_int(toks[0]) or not is_int(toks[2]) or not is_int(toks[3]):
            raise CalibrationError(path, "CAMERA_ID, WIDTH and HEIGHT must be integers, got "
                                   f"{toks[0]!r} {toks[2]!r} {toks[3]!r}", ln)
        cid = int(toks[0])
        params = parse_numbers(toks[4:], path, ln, f"camera {cid} params")
        _check_params(path, toks[1], params, where)
        if cid in out:
            raise CalibrationError(path, f"CAMERA_ID {cid} appears twice", ln)
        out[cid] = (toks[1], int(toks[2]), int(toks[3]), params, where)
    return out


def _parse_images_text(path: Path) -> list:
    out = []
    lines = numbered_lines(read_text(path))
    i = 0
    while i < len(lines):
        ln, toks = lines[i]
        i += 1
        if not toks or toks[0].startswith("#"):
            continue
        if len(toks) < 10:
            raise CalibrationError(path, "expected IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME, "
                                   f"got {len(toks)} tokens", ln)
        if not is_int(toks[0]) or not is_int(toks[8]):
            raise CalibrationError(path, f"IMAGE_ID and CAMERA_ID must be integers, got "
                                   f"{toks[0]!r} and {toks[8]!r}", ln)
        v = parse_numbers(toks[1:8], path, ln, "QW QX QY QZ TX TY TZ")
        out.append((int(toks[0]), v[:4], v[4:7], int(toks[8]), " ".join(toks[9:]), {"line": ln}))
        i += 1  # the POINTS2D line always follows (possibly empty); its content is not needed
    return out


class _Reader:
    """Little-endian struct reader over a byte string, with errors naming the byte offset."""

    def __init__(self, path: Path):
        self.path = path
        try:
            self.data = path.read_bytes()
        except OSError as e:
            raise CalibrationError(path, f"cannot read file ({e.strerror or e})") from None
        self.pos = 0

    def take(self, fmt: str, what: str):
        n = struct.calcsize("<" + fmt)
        if self.pos + n > len(self.data):
            raise CalibrationError(self.path, f"file ends at byte {len(self.data)} while reading "
                                   f"{what} at byte {self.pos} (truncated?)")
        vals = struct.unpack_from("<" + fmt, self.data, self.pos)
        self.pos += n
        return vals

    def skip(self, n: int, what: str):
        if self.pos + n > len(self.data):
            raise CalibrationError(self.path, f"file ends at byte {len(self.data)} while reading "
                                   f"{what} at byte {self.pos} (truncated?)")
        self.pos += n

    def cstring(self, what: str) -> str:
        end = self.data.find(b"\x00", self.pos)
        if end < 0:
            raise CalibrationError(self.path, f"{what} at byte {self.pos} has no terminating NUL")
        raw = self.data[self.pos:end]
        self.pos = end + 1
        try:
            return raw.decode("utf-8")
        except UnicodeDecodeError:
            raise CalibrationError(self.path, f"{what} at byte {self.pos} is not UTF-8") from None

    def finish(self):
        if self.pos != len(self.data):
            raise CalibrationError(self.path, f"{len(self.data) - self.pos} unexpected bytes after "
                                   f"the last record (at byte {self.pos})")


def _parse_cameras_bin(path: Path) -> dict:
    r = _Reader(path)
    (n,) = r.take("Q", "num_cameras")
    if n > len(r.data) // 24:
        raise CalibrationError(path, f"num_cameras {n} does not fit in a {len(r.data)}-byte file")
    out = {}
    for k in range(n):
        at = r.pos
        cid, model_id, w, h = r.take("IiQQ", f"camera {k}")
        where = {"camera": str(cid)}
        if model_id not in _MODEL_NAMES:
            raise CalibrationError(path, f"camera record {k} at byte {at}: unknown model_id {model_id}",
                                   **where)
        model = _MODEL_NAMES[model_id]
        params = np.array(r.take("d" * CAMERA_MODELS[model][1], f"camera {cid} params"))
        if cid in out:
            raise CalibrationError(path, f"camera_id {cid} appears twice", **where)
        out[cid] = (model, int(w), int(h), params, where)
    r.finish()
    return out


def _parse_images_bin(path: Path) -> list:
    r = _Reader(path)
    (n,) = r.take("Q", "num_images")
    if n > len(r.data) // 73:
        raise CalibrationError(path, f"num_images {n} does not fit in a {len(r.data)}-byte file")
    out = []
    for k in range(n):
        vals = r.take("I7dI", f"image {k}")
        image_id, q, t, camera_id = vals[0], np.array(vals[1:5]), np.array(vals[5:8]), vals[8]
        name = r.cstring(f"image {image_id} name")
        (npts,) = r.take("Q", f"image {image_id} num_points2D")
        r.skip(24 * npts, f"image {image_id} points2D")
        if not (np.all(np.isfinite(q)) and np.all(np.isfinite(t))):
            raise CalibrationError(path, f"image {image_id}: non-finite pose", camera=name)
        out.append((image_id, q, t, camera_id, name, {"camera": name}))
    r.finish()
    return out


# -- writing ------------------------------------------------------------------------------

def _records(rig: Rig):
    """(camera_id, model, params, image_id, qvec, t, name, camera) per camera, ids from 1."""
    recs = []
    for i, cam in enumerate(rig, start=1):
        model, params = _model_for(cam)
        if any(c.isspace() for c in cam.name):
            raise ValueError(f"camera {cam.name!r}: COLMAP text names cannot hold whitespace")
        recs.append((i, model, params, i, rotation_to_quaternion(cam.R), cam.t, cam.name, cam))
    return recs


def write_colmap_text(rig: Rig, directory) -> Path:
    """Write ``rig`` as a COLMAP text model (cameras.txt, images.txt, empty points3D.txt).

    One COLMAP camera and one image per rig camera (ids 1, 2, ...), image named by the camera
    name. Intrinsics use the simplest exact model (PINHOLE, OPENCV or FULL_OPENCV) and cx, cy
    are shifted by +0.5 to COLMAP's pixel convention. Numbers are written with 17 significant
    digits, so reading back is exact.

    Parameters
    ----------
    rig : Rig
    directory : str or Path
        Created if needed.

    Returns
    -------
    Path
        The directory.

    Raises
    ------
    ValueError
        For a camera COLMAP cannot represent (skew, thin-prism distortion, whitespace in name).
    """
    d = Path(directory)
    recs = _records(rig)
    d.mkdir(parents=True, exist_ok=True)
    g = lambda v: format(float(v), ".17g")  # noqa: E731
    cam_lines = ["# Camera list with one line of data per camera:",
                 "#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]",
                 f"# Number of cameras: {len(recs)}"]
    img_lines = ["# Image list with two lines of data per image:",
                 "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME",
                 "#   POINTS2D[] as (X, Y, POINT3D_ID)",
                 f"# Number of images: {len(recs)}, mean observations per image: 0"]
    for cid, model, params, iid, q, t, name, cam in recs:
        cam_lines.append(" ".join([str(cid), model, str(cam.width), str(cam.height),
                                   *map(g, params)]))
        img_lines.append(" ".join([str(iid), *map(g, q), *map(g, t), str(cid), name]))
        img_lines.append("")
    (d / "cameras.txt").write_text("\n".join(cam_lines) + "\n")
    (d / "images.txt").write_text("\n".join(img_lines) + "\n")
    (d / "points3D.txt").write_text(
        "# 3D point list with one line of data per point:\n"
        "#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)\n"
        "# Number of points: 0, mean track length: 0\n")
    return d


def write_colmap_binary(rig: Rig, directory) -> Path:
    """Write ``rig`` as a COLMAP binary model (cameras.bin, images.bin, empty points3D.bin).

    Same content as :func:`write_colmap_text`, in the byte layout of the module docstring;
    images have no 2D points.

    Parameters
    ----------
    rig : Rig
    directory : str or Path
        Created if needed.

    Returns
    -------
    Path
        The directory.
    """
    d = Path(directory)
    recs = _records(rig)
    d.mkdir(parents=True, exist_ok=True)
    cams = [struct.pack("<Q", len(recs))]
    imgs = [struct.pack("<Q", len(recs))]
    for cid, model, params, iid, q, t, name, cam in recs:
        cams.append(struct.pack("<IiQQ", cid, CAMERA_MODELS[model][0], cam.width, cam.height))
        cams.append(struct.pack("<%dd" % len(params), *map(float, params)))
        imgs.append(struct.pack("<I7dI", iid, *map(float, q), *map(float, t), cid))
        imgs.append(name.encode("utf-8") + b"\x00")
        imgs.append(struct.pack("<Q", 0))
    (d / "cameras.bin").write_bytes(b"".join(cams))
    (d / "images.bin").write_bytes(b"".join(imgs))
    (d / "points3D.bin").write_bytes(struct.pack("<Q", 0))
    return d
