"""Reading and writing triangle meshes: PLY (ascii, binary little/big endian) and Wavefront OBJ.

Polygons with more than three corners are triangulated as fans ``(0, i, i+1)`` (right for the
convex faces exporters write). Only vertex positions and faces are read; other properties
(normals, colours, texture coordinates) are skipped. Coordinates are returned as stored (the
caller's world units).
"""
from __future__ import annotations

import os
import re

import numpy as np

__all__ = ["MeshFileError", "read_mesh", "write_mesh", "read_ply", "write_ply", "read_obj",
           "write_obj"]

_PLY_TYPES = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2",
              "int16": "i2", "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4",
              "uint": "u4", "uint32": "u4", "float": "f4", "float32": "f4", "double": "f8",
              "float64": "f8"}


class MeshFileError(ValueError):
    """A mesh file that cannot be read; the message names the file and what is wrong."""


def _fan(polys, path):
    tris = []
    for p in polys:
        if len(p) < 3:
            raise MeshFileError(f"{path}: a face has {len(p)} corners (need at least 3)")
        p = np.asarray(p, np.int64)
        tris.append(np.stack([np.full(len(p) - 2, p[0]), p[1:-1], p[2:]], 1))
    return np.concatenate(tris) if tris else np.zeros((0, 3), np.int64)


def _finish(V, F, path):
    V = np.asarray(V, np.float64).reshape(-1, 3)
    F = np.asarray(F, np.int64).reshape(-1, 3)
    if len(V) == 0:
        raise MeshFileError(f"{path}: no vertices")
    if len(F) and (F.min() < 0 or F.max() >= len(V)):
        raise MeshFileError(f"{path}: face indices out of range [0, {len(V)}) "
                            f"(got {F.min()}..{F.max()})")
    if not np.all(np.isfinite(V)):
        raise MeshFileError(f"{path}: vertex coordinates contain NaN or inf")
    return V, F.astype(np.int32)


def read_ply(path):
    """Read a PLY file. Returns ``V (n, 3) float64, F (m, 3) int32``."""
    path = str(path)
    with open(path, "rb") as fh:
        if fh.readline().strip() != b"ply":
            raise MeshFileError(f"{path}: not a PLY file (no 'ply' magic line)")
        fmt, elements = None, []
        while True:
            line = fh.readline()
            if not line:
                raise MeshFileError(f"{path}: header has no end_header")
            tok = line.decode("ascii", "replace").split()
            if not tok or tok[0] in ("comment", "obj_info"):
                continue
            if tok[0] == "format":
                fmt = tok[1]
            elif tok[0] == "element":
                elements.append([tok[1], int(tok[2]), []])
            elif tok[0] == "property":
                if not elements:
                    raise MeshFileError(f"{path}: property before any element")
                if tok[1] == "list":
                    elements[-1][2].append((tok[4], "list", tok[2], tok[3]))
                else:
                    elements[-1][2].append((tok[2], tok[1]))
            elif tok[0] == "end_header":
                break
        if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
            raise MeshFileError(f"{path}: unsupported PLY format {fmt!r}")
        V = F = None
        if fmt == "ascii":
            words = fh.read().split()
            pos = 0
            for name, count, props in elements:
                if all(len(p) == 2 for p in props):
                    k = len(props)
                    a = np.array(words[pos:pos + k * count], dtype=np.float64).reshape(count, k)
                    pos += k * count
                    if name == "vertex":
                        V = _xyz(a, props, path)
                else:
                    polys = []
                    for _ in range(count):
                        row = None
                        for p in props:
                            if p[1] == "list":
                                m = int(words[pos]); pos += 1
                                vals = [int(w) for w in words[pos:pos + m]]; pos += m
                                if p[0] in ("vertex_indices", "vertex_index") or row is None:
                                    row = vals
                            else:
                                pos += 1
                        polys.append(row)
                    if name == "face":
                        F = _fan(polys, path)
        else:
            end = "<" if fmt == "binary_little_endian" else ">"
            data = fh.read()
            pos = 0
            for name, count, props in elements:
                if all(len(p) == 2 for p in props):
                    dt = np.dtype([(p[0] if p[0] else f"p{i}", end + _PLY_TYPES[p[1]]) for i, p in enumerate(props)])
                    a = np.frombuffer(data, dt, count, pos)
                    pos += dt.itemsize * count
                    if name == "vertex":
                        V = np.stack([a[c].astype(np.float64) for c in ("x", "y", "z")], 1)
                    continue
                # elements with list properties: fast path for a lone list of fixed size 3
                lists = [p for p in props if p[1] == "list"]
                if len(props) == 1 and count:
                    ct, it = end + _PLY_TYPES[props[0][2]], end + _PLY_TYPES[props[0][3]]
                    n0 = int(np.frombuffer(data, ct, 1, pos)[0])
                    dt = np.dtype([("n", ct), ("i", it, (n0,))])
                    a = np.frombuffer(data, dt, count, pos) if pos + dt.itemsize * count <= len(data) else None
                    if a is not None and np.all(a["n"] == n0):
                        pos += dt.itemsize * count
                        if name == "face":
                            F = _fan(a["i"], path) if n0 != 3 else a["i"].astype(np.int64)
                        continue
                polys = []
                for _ in range(count):
                    row = None
                    for p in props:
                        if p[1] == "list":
                            ct, it = np.dtype(end + _PLY_TYPES[p[2]]), np.dtype(end + _PLY_TYPES[p[3]])
                            m = int(np.frombuffer(data, ct, 1, pos)[0]); pos += ct.itemsize
                            vals = np.frombuffer(data, it, m, pos); pos += it.itemsize * m
                            if p[0] in ("vertex_indices", "vertex_index") or row is None:
                                row = vals
                        else:
                            pos += np.dtype(_PLY_TYPES[p[1]]).itemsize
                    polys.append(row)
                if name == "face":
                    F = _fan(polys, path)
    if V is None:
        raise MeshFileError(f"{path}: no vertex element")
    return _finish(V, F if F is not None else np.zeros((0, 3)), path)


def _xyz(a, props, path):
    names = [p[0] for p in props]
    try:
        return a[:, [names.index("x"), names.index("y"), names.index("z")]]
    except ValueError:
        raise MeshFileError(f"{path}: vertex element lacks x, y, z properties") from None


def write_ply(path, V, F, binary: bool = True):
    """Write a PLY (binary little endian by default, or ascii)."""
    V = np.asarray(V, np.float64).reshape(-1, 3)
    F = np.asarray(F, np.int64).reshape(-1, 3)
    fmt = "binary_little_endian" if binary else "ascii"
    head = (f"ply\nformat {fmt} 1.0\ncomment elastic_mesh_capture\nelement vertex {len(V)}\n"
            "property double x\nproperty double y\nproperty double z\n"
            f"element face {len(F)}\nproperty list uchar int vertex_indices\nend_header\n")
    with open(path, "wb") as fh:
        fh.write(head.encode("ascii"))
        if binary:
            fh.write(V.astype("<f8").tobytes())
            rec = np.zeros(len(F), np.dtype([("n", "u1"), ("i", "<i4", (3,))]))
            rec["n"] = 3
            rec["i"] = F
            fh.write(rec.tobytes())
        else:
            np.savetxt(fh, V, fmt="%.17g")
            np.savetxt(fh, np.column_stack([np.full(len(F), 3), F]), fmt="%d")


def read_obj(path):
    """Read a Wavefront OBJ (``v`` and ``f`` records; ``f a/b/c``, negative indices allowed)."""
    path = str(path)
    V, polys = [], []
    with open(path, "r", encoding="utf-8", errors="replace") as fh:
        for lineno, line in enumerate(fh, 1):
            if line.startswith("v "):
                parts = line.split()
                try:
                    V.append([float(x) for x in parts[1:4]])
                except ValueError:
                    raise MeshFileError(f"{path}, line {lineno}: bad vertex {line.strip()!r}") from None
                if len(V[-1]) != 3:
                    raise MeshFileError(f"{path}, line {lineno}: vertex needs 3 coordinates")
            elif line.startswith("f "):
                try:
                    idx = [int(tok.split("/")[0]) for tok in line.split()[1:]]
                except ValueError:
                    raise MeshFileError(f"{path}, line {lineno}: bad face {line.strip()!r}") from None
                n = len(V)
                polys.append([i - 1 if i > 0 else n + i for i in idx])
    return _finish(V, _fan(polys, path), path)


def write_obj(path, V, F):
    """Write a Wavefront OBJ (1-based indices)."""
    V = np.asarray(V, np.float64).reshape(-1, 3)
    F = np.asarray(F, np.int64).reshape(-1, 3)
    with open(path, "w") as fh:
        fh.write("# elastic_mesh_capture\n")
        np.savetxt(fh, V, fmt="v %.17g %.17g %.17g")
        np.savetxt(fh, F + 1, fmt="f %d %d %d")


def read_mesh(path):
    """Read a PLY or OBJ by extension. Returns ``V (n, 3) float64, F (m, 3) int32``."""
    ext = os.path.splitext(str(path))[1].lower()
    if not os.path.exists(path):
        raise MeshFileError(f"{path}: no such file")
    if ext == ".ply":
        return read_ply(path)
    if ext == ".obj":
        return read_obj(path)
    raise MeshFileError(f"{path}: unknown mesh format {ext!r} (PLY and OBJ are supported)")


def write_mesh(path, V, F, **kwargs):
    """Write a PLY or OBJ by extension."""
    ext = os.path.splitext(str(path))[1].lower()
    if ext == ".ply":
        return write_ply(path, V, F, **kwargs)
    if ext == ".obj":
        return write_obj(path, V, F)
    raise MeshFileError(f"{path}: unknown mesh format {ext!r} (PLY and OBJ are supported)")
