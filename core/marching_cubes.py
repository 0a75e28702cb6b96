"""Iso-surfaces of sampled 3D fields: marching tetrahedra on the Freudenthal (Kuhn) grid.

Why tetrahedra and not the Lorensen-Cline cube table: the 256-case cube table is ambiguous on
faces with a saddle, and neighbouring cubes can resolve the same face differently, leaving
holes. Splitting every cube into the 6 tetrahedra that share its main diagonal (0,0,0)-(1,1,1)
(the Kuhn / Freudenthal triangulation) gives a *simplicial complex* that tiles the grid with
consistent face diagonals, and the level set of the piecewise-linear interpolant over a
simplicial complex is a closed 2-manifold whenever no sample equals the level exactly. The
table has 16 cases (4 bits per tetrahedron) and is generated here from the case logic, not
copied. The price is about twice as many (and less regular) triangles as marching cubes, which
the remesher (:mod:`.remesh`) removes anyway.

Conventions: ``volume[i, j, k]`` is the field at the point ``origin + spacing * (i, j, k)``;
*inside* is ``volume > level`` (an occupancy fraction or a signed distance positive inside);
samples equal to the level count as outside; the volume is treated as outside beyond its
borders, so the surface is always closed. Faces are oriented counter-clockwise seen from
outside (normals by the right-hand rule point to decreasing values).
"""
from __future__ import annotations

import itertools

import numpy as np

from .rowops import cross3

__all__ = ["marching_tetrahedra"]

# The 6 tetrahedra of a unit cube: monotone lattice paths (0,0,0) -> (1,1,1), one per axis order.
_PERMS = list(itertools.permutations(range(3)))
_TET_OFFSETS = np.zeros((6, 4, 3), dtype=np.int64)
for _t, _perm in enumerate(_PERMS):
    for _s, _axis in enumerate(_perm):
        _TET_OFFSETS[_t, _s + 1:, _axis] += 1
# Orientation of each tetrahedron (sign of det[v1-v0, v2-v0, v3-v0]).
_TET_SIGN = np.sign(np.linalg.det((_TET_OFFSETS[:, 1:] - _TET_OFFSETS[:, :1]).astype(float)))

# Lattice edge directions; every tetrahedron edge (p < q along its path) is one of them.
_DIRS = np.array([[1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 0], [1, 0, 1], [0, 1, 1], [1, 1, 1]])
_DIR_INDEX = {tuple(d): i for i, d in enumerate(_DIRS)}
_PAIRS = [(p, q) for p in range(4) for q in range(p + 1, 4)]   # the 6 edges of a tetrahedron
_PAIR_INDEX = {pq: i for i, pq in enumerate(_PAIRS)}
_EDGE_DIR = np.array([[_DIR_INDEX[tuple(_TET_OFFSETS[t, q] - _TET_OFFSETS[t, p])] for p, q in _PAIRS]
                      for t in range(6)])                      # (6 tets, 6 edges)


def _build_table():
    """Triangles (as tetrahedron-edge indices) for each of the 16 inside/outside cases.

    Oriented for a positively oriented tetrahedron: derived on a reference tetrahedron with
    crossings at edge midpoints, flipping each triangle so its normal points from the inside
    vertices towards the outside ones.
    """
    ref = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]])  # det > 0
    table = np.full((16, 2, 3), -1, dtype=np.int64)
    for case in range(16):
        ins = [v for v in range(4) if case >> v & 1]
        out = [v for v in range(4) if not case >> v & 1]
        if len(ins) in (0, 4):
            continue
        if len(ins) in (1, 3):
            a, others = (ins[0], out) if len(ins) == 1 else (out[0], ins)
            tris = [[tuple(sorted((a, o))) for o in others]]
        else:
            (a, b), (c, d) = ins, out
            cyc = [tuple(sorted(e)) for e in ((a, c), (a, d), (b, d), (b, c))]
            tris = [[cyc[0], cyc[1], cyc[2]], [cyc[0], cyc[2], cyc[3]]]
        direction = ref[out].mean(0) - ref[ins].mean(0)
        for k, tri in enumerate(tris):
            P = np.array([(ref[p] + ref[q]) / 2 for p, q in tri])
            n = cross3(P[1] - P[0], P[2] - P[0])
            if n @ direction < 0:
                tri = [tri[0], tri[2], tri[1]]
            table[case, k] = [_PAIR_INDEX[e] for e in tri]
    return table


_TABLE = _build_table()


def marching_tetrahedra(volume, level: float = 0.0, spacing=1.0, origin=0.0):
    """Extract the closed iso-surface ``volume == level`` as a watertight, manifold mesh.

    Parameters
    ----------
    volume : (nx, ny, nz) array_like of float
        Field samples on a regular grid. NaN is not allowed.
    level : float
        Iso value; inside is ``volume > level``.
    spacing : float or (3,) array_like
        Grid step along each axis, in world units.
    origin : float or (3,) array_like
        World position of sample ``[0, 0, 0]``.

    Returns
    -------
    V : (n, 3) float64
        Vertices in world units (on grid edges, linearly interpolated).
    F : (m, 3) int32
        Faces, counter-clockwise seen from outside. Empty arrays when nothing is inside.

    Notes
    -----
    The result is a closed 2-manifold (every edge in exactly two faces, every vertex's faces
    forming one fan) but may have several components, and it may have near-degenerate faces
    where the level passes close to a sample.
    """
    vol = np.asarray(volume, dtype=np.float64)
    if vol.ndim != 3:
        raise ValueError(f"volume must be 3D, got shape {vol.shape}")
    if np.isnan(vol).any():
        raise ValueError("volume holds NaN")
    spacing = np.broadcast_to(np.asarray(spacing, dtype=np.float64), (3,))
    origin = np.broadcast_to(np.asarray(origin, dtype=np.float64), (3,))
    inside = vol > level
    if not inside.any():
        return np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int32)
    # Pad by one outside sample so the surface closes at the borders.
    inside = np.pad(inside, 1, constant_values=False)
    vol = np.pad(vol, 1, constant_values=min(level - 1.0, float(vol.min())))
    origin = origin - spacing
    shape = np.array(vol.shape)

    # Cubes with mixed corners.
    code = np.zeros(tuple(shape - 1), dtype=np.uint8)
    for bit, (di, dj, dk) in enumerate(itertools.product((0, 1), repeat=3)):
        code |= inside[di:shape[0] - 1 + di, dj:shape[1] - 1 + dj, dk:shape[2] - 1 + dk].astype(
            np.uint8) << bit
    cubes = np.argwhere((code != 0) & (code != 255))                  # (c, 3)

    strides = np.array([shape[1] * shape[2], shape[2], 1])
    flat_in = inside.ravel()
    flat_v = vol.ravel()
    # Per cube and tetrahedron: linear index of the 4 vertices, (c, 6, 4).
    tv = (cubes[:, None, None, :] + _TET_OFFSETS[None]) @ strides
    case = (flat_in[tv] * (1 << np.arange(4))).sum(-1)                # (c, 6)
    tris = _TABLE[case]                                               # (c, 6, 2, 3) tet-edge ids
    valid = tris[..., 0] >= 0                                         # (c, 6, 2)
    ci, ti, ki = np.nonzero(valid)
    local_edges = tris[ci, ti, ki]                                    # (m, 3)
    pairs = np.array(_PAIRS)
    p_local = pairs[local_edges, 0]
    q_local = pairs[local_edges, 1]
    P = tv[ci[:, None], ti[:, None], p_local]                         # start sample (m, 3)
    Q = tv[ci[:, None], ti[:, None], q_local]
    edge_id = P * 7 + _EDGE_DIR[ti[:, None], local_edges]
    uid, inverse = np.unique(edge_id.ravel(), return_inverse=True)
    F = inverse.reshape(-1, 3).astype(np.int32)
    flip = _TET_SIGN[ti] < 0
    F[flip] = F[flip][:, [0, 2, 1]]

    # Vertex positions: interpolate along each unique lattice edge.
    first = np.zeros(uid.size, dtype=np.int64)
    first[inverse] = np.arange(inverse.size)
    Ps, Qs = P.ravel()[first], Q.ravel()[first]
    a, b = flat_v[Ps], flat_v[Qs]
    with np.errstate(divide="ignore", invalid="ignore"):
        s = np.clip((level - a) / (b - a), 0.0, 1.0)
    s = np.nan_to_num(s, nan=0.5)
    ijk_p = np.stack(np.unravel_index(Ps, vol.shape), 1).astype(np.float64)
    ijk_q = np.stack(np.unravel_index(Qs, vol.shape), 1).astype(np.float64)
    ijk = ijk_p + s[:, None] * (ijk_q - ijk_p)
    V = origin + ijk * spacing
    return V, F
