"""Reader for the dome listing format (e.g. ``dome-lkB/CalibParamsB.txt``).

Layout: one block per camera, blocks separated by one or more blank lines, each block
exactly 8 non-blank lines of whitespace-separated numbers::

    0                                   <- camera index (an integer), used as the camera name
    897.975  -0.780621  511.558         <- K row 1 (fx, skew, cx)
    0.0      898.501    386.069         <- K row 2
    0.0      0.0        1.0             <- K row 3
    -0.038376  0.100915                 <- radial distortion k1 k2 (OpenCV's k1, k2)
    r11 r12 r13 t1                      <- [R | t], world -> camera
    r21 r22 r23 t2
    r31 r32 r33 t3

Conventions: OpenCV/Bouguet (the file comes from an OpenCV-style calibration), so the
top-left pixel's centre is (0, 0) and K is used unchanged; this is *assumed*, the file does
not say. The skew K[0, 1] is kept as written. Rotations are kept as written (6 decimals are
orthonormal to ~1e-6, within :data:`._common.ROTATION_TOL`).

The file does not hold the image size; it is the ``image_size`` parameter (1024 x 768, the
dome's cameras). Camera names are the index tokens exactly as written ("0", "1", ...).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..capture import Rig
from ._common import CalibrationError, make_camera, make_rig, numbered_lines, parse_numbers, read_text

__all__ = ["read_dome", "DEFAULT_IMAGE_SIZE"]

#: Image size (width, height) used when none is given: the dome's 1024 x 768 cameras.
DEFAULT_IMAGE_SIZE = (1024, 768)

# What each of a block's 8 lines holds, and how many numbers it has.
_BLOCK = (("camera index", 1), ("K row 1", 3), ("K row 2", 3), ("K row 3", 3),
          ("distortion k1 k2", 2), ("[R|t] row 1", 4), ("[R|t] row 2", 4), ("[R|t] row 3", 4))


def read_dome(path, image_size=DEFAULT_IMAGE_SIZE) -> Rig:
    """Read a dome calibration listing.

    Parameters
    ----------
    path : str or Path
        The listing file (see the module docstring for the layout).
    image_size : (int, int), optional
        ``(width, height)`` in pixels of every camera; the file does not record it.
        Default (1024, 768).

    Returns
    -------
    Rig
        One camera per block, in file order, named by its index token.

    Raises
    ------
    CalibrationError
        On any malformed block; the message names the file, the line and the problem.
    """
    path = Path(path)
    width, height = (int(v) for v in image_size)
    lines = numbered_lines(read_text(path))
    blocks: list[list[tuple[int, list[str]]]] = []
    current: list[tuple[int, list[str]]] = []
    for ln, toks in lines:
        if toks:
            current.append((ln, toks))
        elif current:
            blocks.append(current)
            current = []
    if current:
        blocks.append(current)
    if not blocks:
        raise CalibrationError(path, "the file is empty (expected camera blocks)")

    cameras = []
    for block in blocks:
        first_line, first = block[0]
        if len(first) != 1:
            raise CalibrationError(path, f"a camera block must start with the camera index alone "
                                   f"on its line, got {len(first)} tokens", first_line)
        name = first[0]
        try:
            int(name)
        except ValueError:
            raise CalibrationError(path, f"camera index {name!r} is not an integer", first_line) from None
        # Token counts and numbers first, so a truncated line is blamed on itself.
        rows = [parse_numbers(toks, path, ln, what, count=n, camera=name)
                for (ln, toks), (what, n) in zip(block[1:], _BLOCK[1:])]
        if len(block) < len(_BLOCK):
            raise CalibrationError(path, f"camera block ends after {len(block)} lines; expected "
                                   f"{_BLOCK[len(block)][0]} on the next line ({len(_BLOCK)} lines "
                                   "per block: index, 3 K rows, k1 k2, 3 [R|t] rows)",
                                   block[-1][0] + 1, name)
        if len(block) > len(_BLOCK):
            raise CalibrationError(path, f"camera block has {len(block)} lines, expected "
                                   f"{len(_BLOCK)} (missing blank line before the next camera?)",
                                   block[len(_BLOCK)][0], name)
        K = np.vstack(rows[0:3])
        dist = np.array([rows[3][0], rows[3][1], 0.0, 0.0])
        Rt = np.vstack(rows[4:7])
        cameras.append(make_camera(path, name, width, height, K, dist, Rt[:, :3], Rt[:, 3],
                                   line=first_line, K_line=block[1][0], R_line=block[5][0]))
    return make_rig(cameras, path)
