"""Calibration readers: camera rigs from the calibration files of other tools.

:func:`load_rig` detects the format from the file's *content* (never its extension) and
returns a :class:`~..capture.Rig` in the project's conventions (see ``core/capture.py``):
OpenCV camera axes, ``X_cam = R X_world + t``, OpenCV distortion order, and pixel
coordinates with the **centre of the top-left pixel at (0, 0)**. Every reader converts to
that convention; a malformed file raises :class:`CalibrationError` (a ``ValueError``) naming
the file, the line when one line is at fault, and what is wrong, and nothing is returned
(never a partly read rig).

Formats (``detect`` returns the name in the first column; details in each module):

``"opencv"`` (:mod:`.opencv`)
    ``cv2.FileStorage`` YAML (starts with ``%YAML``), XML (``<?xml`` / ``<opencv_storage>``)
    or JSON (an object with ``opencv-matrix`` values or a ``cameras`` list, and no ``frames``):
    a top-level ``cameras`` sequence of maps with ``name``, or one top-level map node per
    camera; keys ``K``/``camera_matrix``, ``dist``/``distortion_coefficients``, ``R`` or
    ``rvec``, ``t``/``tvec``, ``width``/``image_width``, ``height``/``image_height``.
    Pixel centres: the project's own convention (integer centres); used unchanged.
    :func:`write_opencv` writes this format.

``"colmap"`` (:mod:`.colmap`)
    A COLMAP sparse model: a folder holding ``cameras.txt`` + ``images.txt`` or
    ``cameras.bin`` + ``images.bin``, or one of those files (the other is found beside it).
    Models SIMPLE_PINHOLE, PINHOLE, SIMPLE_RADIAL, RADIAL, OPENCV, FULL_OPENCV; quaternion
    ``qw qx qy qz`` and ``t`` world -> camera. One COLMAP image = one camera, named by the
    image name as stored (sub-folders kept). Pixel centres: COLMAP puts the top-left pixel's
    centre at (0.5, 0.5), so ``cx = cx_colmap - 0.5``, ``cy = cy_colmap - 0.5``.
    :func:`write_colmap_text`, :func:`write_colmap_binary` write models.

``"middlebury"`` (:mod:`.middlebury`)
    ``*_par.txt``: first line the image count, then per image
    ``imgname k11..k33 r11..r33 t1 t2 t3``. Name = image file stem (``"dinoSR0001"``);
    size from the image beside the file, else ``image_size`` (default 640 x 480).
    Pixel centres: OpenCV/Bouguet integer centres are *assumed* (the files do not say);
    K used unchanged.

``"transforms_json"`` (:mod:`.transforms_json`)
    nerfstudio / instant-ngp ``transforms.json``: ``frames`` with ``file_path`` and a
    camera-to-world ``transform_matrix`` in OpenGL/Blender camera axes (+x right, +y up,
    looking down -z), converted to OpenCV world -> camera; intrinsics ``fl_x fl_y cx cy w h``
    or ``camera_angle_x/y``, distortion ``k1 k2 k3 p1 p2``. Name = ``file_path`` stem.
    Pixel centres: both tools put the top-left pixel's centre at (0.5, 0.5) (checked in
    their ray generation: nerfstudio's ``get_image_coords(pixel_offset=0.5)``, instant-ngp's
    ``uv = (pixel + 0.5) / resolution``), so ``cx = cx_file - 0.5``, ``cy = cy_file - 0.5``;
    a missing cx, cy means ``w / 2``, ``h / 2`` in their convention.

``"dome"`` (:mod:`.dome`)
    The dome listing (``CalibParamsB.txt``): blank-line-separated blocks of camera index;
    K 3x3 (skew kept); radial ``k1 k2``; ``[R | t]`` 3x4 world -> camera. Name = the index as
    written (``"0"``); size ``image_size`` (default 1024 x 768, not in the file).
    Pixel centres: OpenCV/Bouguet integer centres are *assumed*; K used unchanged.

Detection (:func:`detect`) looks at the content in this order: a folder (COLMAP model, or a
folder holding ``transforms.json``); binary content (parsed as COLMAP ``cameras.bin`` /
``images.bin``); ``%YAML`` / XML headers; a JSON object with ``frames`` (else OpenCV's JSON
flavour); COLMAP text (header
comments, or a first data line ``ID MODEL W H ...`` / ``ID QW QX QY QZ TX TY TZ CAM NAME``);
a first line holding one integer followed by a line starting with a file name (Middlebury)
or with a number (dome).
"""
from __future__ import annotations

from pathlib import Path

from ..capture import Rig
from ._common import CalibrationError, is_int, is_number
from . import colmap as _colmap
from .colmap import read_colmap, write_colmap_binary, write_colmap_text
from .dome import read_dome
from .middlebury import read_middlebury
from .opencv import read_opencv, write_opencv
from .transforms_json import read_transforms_json

__all__ = ["CalibrationError", "FORMATS", "detect", "load_rig", "read_opencv", "write_opencv",
           "read_colmap", "write_colmap_text", "write_colmap_binary", "read_middlebury",
           "read_transforms_json", "read_dome"]

#: Format name -> reader. Readers take the path and optional keyword options.
FORMATS = {
    "opencv": read_opencv,
    "colmap": read_colmap,
    "middlebury": read_middlebury,
    "transforms_json": read_transforms_json,
    "dome": read_dome,
}

_SNIFF_BYTES = 1 << 16


def detect(path) -> str:
    """The calibration format of ``path``, from its content.

    Parameters
    ----------
    path : str or Path
        A calibration file, or a COLMAP model folder (or a folder holding transforms.json).

    Returns
    -------
    str
        One of ``"opencv"``, ``"colmap"``, ``"middlebury"``, ``"transforms_json"``, ``"dome"``.

    Raises
    ------
    CalibrationError
        When the path does not exist or its content matches no format.
    """
    path = Path(path)
    if path.is_dir():
        names = {p.name for p in path.iterdir()}
        if ({"cameras.bin", "images.bin"} <= names) or ({"cameras.txt", "images.txt"} <= names):
            return "colmap"
        if "transforms.json" in names:
            return "transforms_json"
        raise CalibrationError(path, "folder holds no COLMAP model (cameras + images .txt/.bin) "
                               "and no transforms.json")
    if not path.is_file():
        raise CalibrationError(path, "no such file or folder")
    try:
        with open(path, "rb") as f:
            head = f.read(_SNIFF_BYTES)
    except OSError as e:
        raise CalibrationError(path, f"cannot read file ({e.strerror or e})") from None
    if not head.strip():
        raise CalibrationError(path, "the file is empty")
    kind, binary = _colmap.sniff(path)
    if binary:
        if kind:
            return "colmap"
        raise CalibrationError(path, "binary file that is not a COLMAP cameras.bin or images.bin")
    text = head.decode("utf-8", errors="replace").lstrip("\ufeff")
    s = text.lstrip()
    if s.startswith("%YAML") or s.startswith("<?xml") or s.startswith("<opencv_storage"):
        return "opencv"
    if s.startswith("{"):
        if '"frames"' in text:
            return "transforms_json"
        if '"opencv-matrix"' in text or '"cameras"' in text:
            return "opencv"  # cv2.FileStorage's JSON flavour
        if len(head) == _SNIFF_BYTES:
            return "transforms_json"
        raise CalibrationError(path, "JSON file with neither a 'frames' list (transforms.json) "
                               "nor OpenCV FileStorage content")
    if kind:
        return "colmap"
    lines = [ln.split() for ln in text.splitlines() if ln.strip()]
    if len(lines) >= 2 and len(lines[0]) == 1 and is_int(lines[0][0]):
        return "dome" if is_number(lines[1][0]) else "middlebury"
    raise CalibrationError(path, "unrecognised calibration format (expected OpenCV YAML/XML, "
                           "COLMAP, Middlebury *_par.txt, transforms.json or a dome listing)")


def load_rig(path, format: str | None = None, **options) -> Rig:
    """Read a calibration file as a :class:`Rig`, detecting its format unless given.

    Parameters
    ----------
    path : str or Path
        File or folder (see :func:`detect`).
    format : str, optional
        One of :data:`FORMATS`' keys; detected from the content when None.
    **options
        Passed to the reader, e.g. ``image_size=(w, h)`` for ``"dome"`` and ``"middlebury"``.

    Returns
    -------
    Rig
        Cameras in the project's conventions; ``rig.source`` is the path.

    Raises
    ------
    CalibrationError
        When the format is unknown or the file is malformed.
    """
    path = Path(path)
    fmt = detect(path) if format is None else format
    if fmt not in FORMATS:
        raise CalibrationError(path, f"unknown format {fmt!r} (known: {', '.join(FORMATS)})")
    if fmt == "transforms_json" and path.is_dir():
        path = path / "transforms.json"
    return FORMATS[fmt](path, **options)
