"""Reader and writer for rigs in OpenCV ``cv2.FileStorage`` files (YAML or XML; JSON too).

Layout accepted (either form; YAML shown, XML is the same tree)::

    %YAML:1.0                        # form 1: a top-level sequence "cameras"
    ---
    cameras:
       -
          name: "cam0"               # required in this form (string or integer)
          width: 1024
          height: 768
          K: !!opencv-matrix  {rows: 3, cols: 3, dt: d, data: [...]}
          dist: !!opencv-matrix {rows: 1, cols: 5, dt: d, data: [...]}
          R: !!opencv-matrix  {rows: 3, cols: 3, dt: d, data: [...]}
          t: !!opencv-matrix  {rows: 3, cols: 1, dt: d, data: [...]}

    %YAML:1.0                        # form 2: one top-level map node per camera,
    ---                              # named by the node name; non-map nodes (and bare
    cam0:                            # top-level matrices) are skipped
       camera_matrix: ...
       distortion_coefficients: ...
       rvec: [0.1, 0.2, 0.3]
       tvec: [0.0, 0.0, 2.0]
       image_width: 1024
       image_height: 768

Keys of a camera node (aliases separated by "/"):

* ``K`` / ``camera_matrix``: 3x3 intrinsics (required);
* ``dist`` / ``distortion_coefficients``: 0, 4, 5, 8 or 12 OpenCV coefficients (optional,
  default none);
* ``R`` (3x3 rotation) or ``rvec`` (3 Rodrigues values): world -> camera (one required);
* ``t`` / ``tvec``: 3 values, world -> camera (required);
* ``width`` / ``image_width`` and ``height`` / ``image_height``: pixels (required).

Any numeric value may be an ``opencv-matrix`` or a plain sequence of numbers (read in
row-major order). Matrix data are read element by element, so integer-looking entries in a
``dt: d`` matrix are read as the numbers they show.

Conventions: this is the project's own format, so everything is in the project's
conventions (OpenCV axes, top-left pixel centre at (0, 0), R, t world -> camera) and is used
unchanged.

:func:`write_opencv` writes form 1 in YAML (17 significant digits, so a round trip is exact).
"""
from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from ..capture import Rig
from ._common import CalibrationError, make_camera, make_rig, read_text

__all__ = ["read_opencv", "write_opencv"]

_ALIASES = {
    "K": ("K", "camera_matrix"),
    "dist": ("dist", "distortion_coefficients"),
    "t": ("t", "tvec"),
    "width": ("width", "image_width"),
    "height": ("height", "image_height"),
}
_DIST_SIZES = (0, 4, 5, 8, 12)


def _open(path: Path):
    import cv2

    if not path.is_file():
        raise CalibrationError(path, "no such file")
    try:
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    except Exception as e:  # cv2.error, or SystemError wrapping it
        msg = str(e.__cause__ or e)
        m = re.search(r"\((\d+)\):\s*(.*?)'?\s*$", msg.strip())
        if m:
            raise CalibrationError(path, f"not a valid OpenCV FileStorage file: {m.group(2)}",
                                   int(m.group(1))) from None
        raise CalibrationError(path, f"not a valid OpenCV FileStorage file: {msg.strip()}") from None
    if not fs.isOpened():
        raise CalibrationError(path, "cv2.FileStorage could not open the file")
    return fs


def _is_matrix(node) -> bool:
    return node.isMap() and {"rows", "cols", "data"} <= set(node.keys())


def _numbers(node, path, camera, key, line):
    """A node's numbers (opencv-matrix, sequence or scalar) as a flat float64 array."""
    if _is_matrix(node):
        rows, cols = int(node.getNode("rows").real()), int(node.getNode("cols").real())
        data = node.getNode("data")
        vals = _numbers(data, path, camera, key, line)
        if vals.size != rows * cols:
            raise CalibrationError(path, f"{key}: matrix says {rows}x{cols} but holds {vals.size} "
                                   "values", line, camera)
        return vals
    if node.isSeq():
        out = np.empty(node.size())
        for i in range(node.size()):
            el = node.at(i)
            if not (el.isReal() or el.isInt()):
                raise CalibrationError(path, f"{key}: element {i} is not a number", line, camera)
            out[i] = el.real()
        return out
    if node.isReal() or node.isInt():
        return np.array([node.real()])
    raise CalibrationError(path, f"{key}: expected numbers, got {node.string()!r}"
                           if node.isString() else f"{key}: expected numbers", line, camera)


def _get(node, key: str):
    """The first present alias of ``key`` in ``node`` (or None)."""
    for k in _ALIASES.get(key, (key,)):
        n = node.getNode(k)
        if not n.empty() and not n.isNone():
            return k, n
    return None, None


def _locate(text: str, node_name: str, in_sequence: bool, xml: bool) -> int | None:
    """Best-effort 1-based line where a camera node starts (for messages)."""
    if in_sequence:
        pat = (rf"<name>\s*{re.escape(node_name)}\s*</name>" if xml
               else rf"^\s*-?\s*name\s*:\s*[\"']?{re.escape(node_name)}[\"']?\s*$")
    else:
        pat = rf"<{re.escape(node_name)}[\s>]" if xml else rf"^{re.escape(node_name)}\s*:"
    rx = re.compile(pat)
    for i, line in enumerate(text.splitlines(), start=1):
        if rx.search(line):
            return i
    return None


def _camera(node, name, path, line):
    def need(key, what):
        k, n = _get(node, key)
        if n is None:
            names = " or ".join(repr(a) for a in _ALIASES.get(key, (key,)))
            raise CalibrationError(path, f"missing {names} ({what})", line, name)
        return k, n

    k, n = need("K", "3x3 intrinsic matrix")
    K = _numbers(n, path, name, k, line)
    if K.size != 9:
        raise CalibrationError(path, f"{k}: expected 9 values (3x3), got {K.size}", line, name)
    K = K.reshape(3, 3)

    k, n = _get(node, "dist")
    dist = np.zeros(0) if n is None else _numbers(n, path, name, k, line)
    if dist.size not in _DIST_SIZES:
        raise CalibrationError(path, f"{k}: expected 0, 4, 5, 8 or 12 distortion coefficients, "
                               f"got {dist.size}", line, name)

    rn, rvn = node.getNode("R"), node.getNode("rvec")
    if not rn.empty() and not rn.isNone():
        R = _numbers(rn, path, name, "R", line)
        if R.size != 9:
            raise CalibrationError(path, f"R: expected 9 values (3x3), got {R.size}", line, name)
        R = R.reshape(3, 3)
    elif not rvn.empty() and not rvn.isNone():
        import cv2

        rv = _numbers(rvn, path, name, "rvec", line)
        if rv.size != 3:
            raise CalibrationError(path, f"rvec: expected 3 values, got {rv.size}", line, name)
        R = cv2.Rodrigues(rv.reshape(3, 1))[0]
    else:
        raise CalibrationError(path, "missing 'R' or 'rvec' (world -> camera rotation)", line, name)

    k, n = need("t", "world -> camera translation")
    t = _numbers(n, path, name, k, line)
    if t.size != 3:
        raise CalibrationError(path, f"{k}: expected 3 values, got {t.size}", line, name)

    size = []
    for key in ("width", "height"):
        k, n = need(key, "image size in pixels")
        v = _numbers(n, path, name, k, line)
        if v.size != 1 or v[0] != np.round(v[0]) or v[0] <= 0:
            raise CalibrationError(path, f"{k}: expected a positive integer", line, name)
        size.append(int(v[0]))
    return make_camera(path, name, size[0], size[1], K, dist, R, t, line=line)


def read_opencv(path) -> Rig:
    """Read a rig from an OpenCV FileStorage YAML or XML file (layout: module docstring).

    Parameters
    ----------
    path : str or Path

    Returns
    -------
    Rig
        Cameras in file order.

    Raises
    ------
    CalibrationError
        When the file does not parse (message has cv2's line number) or a camera node lacks
        a required key or holds an invalid value (message names the node and, when it can be
        found in the text, its line).
    """
    path = Path(path)
    text = read_text(path)
    xml = text.lstrip().startswith("<")
    fs = _open(path)
    try:
        root = fs.root()
        cameras = []
        seq = root.getNode("cameras")
        if not seq.empty() and seq.isSeq():
            for i in range(seq.size()):
                node = seq.at(i)
                if not node.isMap():
                    raise CalibrationError(path, f"cameras[{i}] is not a map")
                nn = node.getNode("name")
                if nn.isString():
                    name = nn.string()
                elif nn.isInt():
                    name = str(int(nn.real()))
                else:
                    raise CalibrationError(path, f"cameras[{i}] has no 'name' (string)")
                cameras.append(_camera(node, name, path, _locate(text, name, True, xml)))
        else:
            for key in root.keys():
                node = root.getNode(key)
                if not node.isMap() or _is_matrix(node):
                    continue
                cameras.append(_camera(node, key, path, _locate(text, key, False, xml)))
        if not cameras:
            raise CalibrationError(path, "no camera nodes found (expected a 'cameras' sequence or "
                                   "top-level map nodes holding K, R/rvec, t, width, height)")
        return make_rig(cameras, path)
    finally:
        fs.release()


def write_opencv(rig: Rig, path) -> Path:
    """Write ``rig`` as an OpenCV FileStorage YAML file that :func:`read_opencv` reads back.

    Layout: form 1 of the module docstring (a ``cameras`` sequence, each with ``name``,
    ``width``, ``height``, ``K`` 3x3, ``dist`` 1xN with N the shortest OpenCV length holding
    all non-zero coefficients (at least 4), ``R`` 3x3 and ``t`` 3x1), in the project's
    conventions. Always YAML, whatever the file extension.

    Parameters
    ----------
    rig : Rig
    path : str or Path
        Output file; its folder is created if needed.

    Returns
    -------
    Path
        The file written.
    """
    import cv2

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE | cv2.FILE_STORAGE_FORMAT_YAML)
    if not fs.isOpened():
        raise OSError(f"{path}: cannot open for writing")
    try:
        fs.writeComment("Elastic Mesh Capture rig: OpenCV camera axes, R,t world->camera, "
                        "top-left pixel centre (0,0)")
        fs.startWriteStruct("cameras", cv2.FILE_NODE_SEQ)
        for cam in rig:
            fs.startWriteStruct("", cv2.FILE_NODE_MAP)
            fs.write("name", cam.name)
            fs.write("width", int(cam.width))
            fs.write("height", int(cam.height))
            fs.write("K", np.ascontiguousarray(cam.K, dtype=np.float64))
            fs.write("dist", np.ascontiguousarray(cam.dist_coeffs()[None, :], dtype=np.float64))
            fs.write("R", np.ascontiguousarray(cam.R, dtype=np.float64))
            fs.write("t", np.ascontiguousarray(cam.t.reshape(3, 1), dtype=np.float64))
            fs.endWriteStruct()
        fs.endWriteStruct()
    finally:
        fs.release()
    return path
