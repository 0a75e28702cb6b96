"""Helpers shared by the calibration readers: the error type, number parsing with line
numbers, validation of K and R before a :class:`~..capture.Camera` is built, image sizes
from image headers.
"""
from __future__ import annotations

import os
import struct
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

from ..capture import Camera, Rig

#: Tolerance on ``R R^T = I`` and ``det R = 1`` (the same as :class:`Camera`'s), so rotations
#: written with 6 decimals (the dome file) are accepted as they are, without re-orthonormalising.
ROTATION_TOL = 1e-4


class CalibrationError(ValueError):
    """A calibration file could not be read.

    The message names the file, the line (when one line is at fault), the camera (when one
    camera is at fault) and what is wrong, e.g.
    ``"rig/CalibParams.txt: line 3: camera '0': K row 2: expected 3 numbers, got 2"``.

    Attributes
    ----------
    path : str
        The file (or directory) being read.
    line : int or None
        1-based line number, when known.
    camera : str or None
        Camera name or node, when known.
    reason : str
        What is wrong, without the location prefix.
    """

    def __init__(self, path, reason: str, line: int | None = None, camera: str | None = None):
        self.path = str(path)
        self.line = line
        self.camera = camera
        self.reason = reason
        where = [self.path]
        if line is not None:
            where.append(f"line {line}")
        if camera is not None:
            where.append(f"camera {camera!r}")
        super().__init__(": ".join(where) + ": " + reason)


def read_text(path) -> str:
    """The file's text (UTF-8, with a fallback to Latin-1 so any byte string decodes)."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as e:
        raise CalibrationError(path, f"cannot read file ({e.strerror or e})") from None
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError:
        return data.decode("latin-1")


def numbered_lines(text: str) -> list[tuple[int, list[str]]]:
    """``(line_number, tokens)`` for every line of ``text`` (1-based, blank lines keep [])."""
    return [(i, line.split()) for i, line in enumerate(text.splitlines(), start=1)]


def parse_numbers(tokens: Sequence[str], path, line: int, what: str, count: int | None = None,
                  camera: str | None = None) -> np.ndarray:
    """Tokens to a float64 array, or a :class:`CalibrationError` naming the bad token.

    Parameters
    ----------
    tokens : sequence of str
    path, line : where the tokens come from (for the message).
    what : str
        What the numbers are, e.g. ``"K row 2"``.
    count : int, optional
        The exact number of tokens required.
    """
    if count is not None and len(tokens) != count:
        raise CalibrationError(path, f"{what}: expected {count} numbers, got {len(tokens)}"
                               + (f" ({' '.join(tokens)})" if tokens else ""), line, camera)
    out = np.empty(len(tokens), dtype=np.float64)
    for i, tok in enumerate(tokens):
        try:
            out[i] = float(tok)
        except ValueError:
            raise CalibrationError(path, f"{what}: {tok!r} is not a number", line, camera) from None
    if not np.all(np.isfinite(out)):
        raise CalibrationError(path, f"{what}: numbers must be finite, got {' '.join(tokens)}",
                               line, camera)
    return out


def is_number(token: str) -> bool:
    try:
        float(token)
    except ValueError:
        return False
    return True


def is_int(token: str) -> bool:
    try:
        int(token)
    except ValueError:
        return False
    return True


def k_problem(K: np.ndarray) -> str | None:
    """Why ``K`` is not a valid intrinsic matrix, or None when it is."""
    K = np.asarray(K, dtype=np.float64).reshape(3, 3)
    if not np.all(np.isfinite(K)):
        return "K has non-finite entries"
    if K[1, 0] != 0 or K[2, 0] != 0 or K[2, 1] != 0 or K[2, 2] != 1:
        return f"K must be upper triangular with K[2,2] = 1, got {K.tolist()}"
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        return f"K must have positive focal lengths, got fx={K[0, 0]:g}, fy={K[1, 1]:g}"
    return None


def rotation_problem(R: np.ndarray) -> str | None:
    """Why ``R`` is not a rotation matrix, or None when it is (within :data:`ROTATION_TOL`)."""
    R = np.asarray(R, dtype=np.float64).reshape(3, 3)
    if not np.all(np.isfinite(R)):
        return "R has non-finite entries"
    det = float(np.linalg.det(R))
    orth = float(np.abs(R @ R.T - np.eye(3)).max())
    if abs(det - 1.0) > ROTATION_TOL or orth > ROTATION_TOL:
        return (f"R is not a rotation matrix (det {det:.6f}, max |R R^T - I| {orth:.2e}; "
                f"tolerance {ROTATION_TOL:g})")
    return None


def make_camera(path, name, width, height, K, dist, R, t, line: int | None = None,
                K_line: int | None = None, R_line: int | None = None) -> Camera:
    """Build a :class:`Camera`, turning any invalid value into a :class:`CalibrationError`.

    ``K_line`` / ``R_line`` are the lines blamed when K / R is at fault; ``line`` otherwise.
    """
    name = str(name)
    p = k_problem(K)
    if p:
        raise CalibrationError(path, p, K_line if K_line is not None else line, name)
    p = rotation_problem(R)
    if p:
        raise CalibrationError(path, p, R_line if R_line is not None else line, name)
    try:
        return Camera(name, int(width), int(height), K, dist, R, t)
    except (ValueError, TypeError) as e:
        raise CalibrationError(path, str(e), line, name) from None


def make_rig(cameras: Iterable[Camera], path) -> Rig:
    """A :class:`Rig` from ``cameras``; duplicate names and empty rigs become CalibrationErrors."""
    cameras = list(cameras)
    if not cameras:
        raise CalibrationError(path, "no cameras found")
    seen: dict[str, int] = {}
    for c in cameras:
        if c.name in seen:
            raise CalibrationError(path, f"camera name {c.name!r} appears twice")
        seen[c.name] = 1
    return Rig(cameras, source=str(path))


def image_size(path) -> tuple[int, int] | None:
    """``(width, height)`` of an image file, or None when it is absent or unreadable.

    PNG and JPEG sizes come from the file header (no decoding); other formats are decoded
    with ``cv2.imread``.
    """
    path = Path(path)
    if not path.is_file():
        return None
    try:
        with open(path, "rb") as f:
            head = f.read(32)
            if head[:8] == b"\x89PNG\r\n\x1a\n" and head[12:16] == b"IHDR":
                w, h = struct.unpack(">II", head[16:24])
                return int(w), int(h)
            if head[:2] == b"\xff\xd8":
                size = _jpeg_size(f)
                if size:
                    return size
    except OSError:
        return None
    import cv2

    img = cv2.imread(os.fspath(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        return None
    return int(img.shape[1]), int(img.shape[0])


def _jpeg_size(f) -> tuple[int, int] | None:
    """Scan JPEG markers for a start-of-frame segment and return its (width, height)."""
    f.seek(2)
    while True:
        b = f.read(1)
        while b and b != b"\xff":
            b = f.read(1)
        while b == b"\xff":
            b = f.read(1)
        if not b:
            return None
        marker = b[0]
        if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:
            continue
        seg = f.read(2)
        if len(seg) < 2:
            return None
        length = struct.unpack(">H", seg)[0]
        if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):
            data = f.read(5)
            if len(data) < 5:
                return None
            h, w = struct.unpack(">HH", data[1:5])
            return int(w), int(h)
        f.seek(length - 2, 1)


def line_of(text: str, needle: str, start_line: int = 1) -> int | None:
    """1-based number of the first line at or after ``start_line`` that contains ``needle``."""
    for i, line in enumerate(text.splitlines(), start=1):
        if i >= start_line and needle in line:
            return i
    return None
