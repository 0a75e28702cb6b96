"""Reader for the Middlebury multi-view stereo ``*_par.txt`` files.

Layout (Seitz et al.'s data sets, e.g. ``dinoSparseRing/dinoSR_par.txt``)::

    16                                          <- number of images
    dinoSR0001.png k11 k12 k13 k21 ... k33 r11 r12 ... r33 t1 t2 t3
    ...                                         <- one line per image, 22 tokens

``K`` and ``R`` are row-major, ``R, t`` map world to camera, and the projection is
``K [R | t]``. No distortion.

Conventions: the data sets were calibrated with OpenCV/Bouguet-style tools, so pixel
centres at integer coordinates (top-left pixel centre (0, 0)) are *assumed* and K is used
unchanged; the files do not say.

Camera names are the image file stems (``dinoSR0001.png`` -> ``"dinoSR0001"``). The image
size is read from the image's header when the image exists beside the par file (the path in
the file is relative to the par file's folder); otherwise it is the ``image_size`` parameter
(default 640 x 480, the size of all the Middlebury MVS images).
"""
from __future__ import annotations

from pathlib import Path, PurePosixPath

import numpy as np

from ..capture import Rig
from ._common import CalibrationError, image_size as _image_size, make_camera, make_rig, \
    numbered_lines, parse_numbers, read_text

__all__ = ["read_middlebury", "DEFAULT_IMAGE_SIZE"]

#: (width, height) used for a camera whose image is not found beside the par file.
DEFAULT_IMAGE_SIZE = (640, 480)


def read_middlebury(path, image_size=DEFAULT_IMAGE_SIZE) -> Rig:
    """Read a Middlebury ``*_par.txt`` camera file.

    Parameters
    ----------
    path : str or Path
        The par file.
    image_size : (int, int), optional
        ``(width, height)`` in pixels for cameras whose image file is not found beside the
        par file. Default (640, 480).

    Returns
    -------
    Rig
        One camera per image line, in file order, named by the image file stem.

    Raises
    ------
    CalibrationError
        When the count line, a camera line, K or R is malformed (message names file and line).
    """
    path = Path(path)
    lines = [(ln, toks) for ln, toks in numbered_lines(read_text(path)) if toks]
    if not lines:
        raise CalibrationError(path, "the file is empty (expected an image count)")
    count_line, count_toks = lines[0]
    if len(count_toks) != 1:
        raise CalibrationError(path, f"the first line must hold the number of images alone, got "
                               f"{len(count_toks)} tokens", count_line)
    try:
        count = int(count_toks[0])
    except ValueError:
        raise CalibrationError(path, f"image count {count_toks[0]!r} is not an integer", count_line) from None
    rows = lines[1:]
    if len(rows) != count:
        raise CalibrationError(path, f"the first line says {count} images but {len(rows)} image "
                               "lines follow", count_line)
    default = tuple(int(v) for v in image_size)
    cameras = []
    for ln, toks in rows:
        image_name = toks[0]
        name = PurePosixPath(image_name.replace("\\", "/")).stem
        if len(toks) != 22:
            raise CalibrationError(path, f"expected 22 tokens (imgname k11..k33 r11..r33 t1 t2 t3), "
                                   f"got {len(toks)}", ln, name)
        v = parse_numbers(toks[1:], path, ln, "k11..k33 r11..r33 t1 t2 t3", camera=name)
        size = _image_size(path.parent / image_name) or default
        cameras.append(make_camera(path, name, size[0], size[1], v[0:9].reshape(3, 3), [],
                                   v[9:18].reshape(3, 3), v[18:21], line=ln))
    return make_rig(cameras, path)
