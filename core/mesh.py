"""Triangle-mesh kernels on plain arrays.

Every function takes vertices ``V`` (n, 3) float64 and/or faces ``F`` (m, 3) int32 (vertex
indices, counter-clockwise seen from outside, i.e. normals by the right-hand rule point out)
and returns arrays aligned with them: per-vertex quantities are (n, ...), per-face (m, ...),
per-edge (k, ...) in the order of :func:`edges`. Nothing here loops over vertices in Python.

The tracker calls these in its inner loop, so topology-only results (edges, springs, the
opposite vertices across edges) are cheap to recompute but callers that iterate should compute
them once per mesh and keep them: the topology never changes during tracking.
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components, dijkstra

from .rowops import column_max, column_min, cross3, row_any, row_norms, unit_rows
from .threads import map_blocks, map_threads, worker_count

__all__ = [
    "MeshError", "MeshTopology", "icosphere", "edges", "edge_faces", "vertex_adjacency",
    "ring_neighbourhood",
    "face_cross", "row_norms", "face_normals", "face_areas", "vertex_normals", "edge_lengths", "is_watertight",
    "is_manifold", "euler_characteristic", "structural_springs", "flex_springs", "spring_lengths",
    "geodesic_distances", "self_intersections", "intersecting_pairs", "FaceBoxes", "untangle",
    "remove_unreferenced",
    "mesh_volume", "bounding_box",
]


class MeshError(ValueError):
    """A mesh array with the wrong shape or out-of-range indices."""


# -- input checks ----------------------------------------------------------------------------
def _as_V(V) -> np.ndarray:
    V = np.asarray(V, dtype=np.float64)
    if V.ndim != 2 or V.shape[1] != 3:
        raise MeshError(f"vertices must be an (n, 3) array, got shape {V.shape}")
    return V


def _as_F(F, n: int | None = None) -> np.ndarray:
    F = np.asarray(F)
    if F.size == 0:
        return np.zeros((0, 3), dtype=np.int32)
    if F.ndim != 2 or F.shape[1] != 3:
        raise MeshError(f"faces must be an (m, 3) array of vertex indices, got shape {F.shape}")
    if not np.issubdtype(F.dtype, np.integer):
        raise MeshError(f"faces must hold integer vertex indices, got dtype {F.dtype}")
    if F.min() < 0 or (n is not None and F.max() >= n):
        raise MeshError(f"face indices must lie in [0, {n}), got range [{F.min()}, {F.max()}]")
    return F.astype(np.int32, copy=False)


# -- construction ----------------------------------------------------------------------------
def icosphere(subdivisions: int = 2, radius: float = 1.0):
    """A geodesic sphere: an icosahedron subdivided ``subdivisions`` times, projected to the sphere.

    Parameters
    ----------
    subdivisions : int
        Number of 1-to-4 subdivisions; gives ``10 * 4**s + 2`` vertices and ``20 * 4**s`` faces
        (s=5: 10,242 vertices; s=6: 40,962).
    radius : float
        Sphere radius.

    Returns
    -------
    V : (n, 3) float64
    F : (m, 3) int32
        Outward (counter-clockwise) orientation.

    Examples
    --------
    >>> V, F = icosphere(1)
    >>> V.shape, F.shape
    ((42, 3), (80, 3))
    """
    if int(subdivisions) < 0:
        raise ValueError(f"subdivisions must be >= 0, got {subdivisions}")
    p = (1.0 + 5 ** 0.5) / 2
    V = np.array([[-1, p, 0], [1, p, 0], [-1, -p, 0], [1, -p, 0],
                  [0, -1, p], [0, 1, p], [0, -1, -p], [0, 1, -p],
                  [p, 0, -1], [p, 0, 1], [-p, 0, -1], [-p, 0, 1]], dtype=np.float64)
    F = np.array([[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11],
                  [1, 5, 9], [5, 11, 4], [11, 10, 2], [10, 7, 6], [7, 1, 8],
                  [3, 9, 4], [3, 4, 2], [3, 2, 6], [3, 6, 8], [3, 8, 9],
                  [4, 9, 5], [2, 4, 11], [6, 2, 10], [8, 6, 7], [9, 8, 1]], dtype=np.int32)
    V /= row_norms(V, keepdims=True)
    for _ in range(int(subdivisions)):
        E, inv = _edges_with_inverse(F)
        mid = V[E[:, 0]] + V[E[:, 1]]
        mid /= row_norms(mid, keepdims=True)
        m = len(V) + inv.reshape(-1, 3)          # midpoint index of face edges (0-1, 1-2, 2-0)
        a, b, c = F[:, 0], F[:, 1], F[:, 2]
        ab, bc, ca = m[:, 0], m[:, 1], m[:, 2]
        F = np.concatenate([np.stack([a, ab, ca], 1), np.stack([b, bc, ab], 1),
                            np.stack([c, ca, bc], 1), np.stack([ab, bc, ca], 1)]).astype(np.int32)
        V = np.vstack([V, mid])
    return V * float(radius), F


# -- topology --------------------------------------------------------------------------------
def _half_edges(F: np.ndarray):
    """Directed face edges (3m, 2) in the order face 0 edges (0-1, 1-2, 2-0), face 1, ..."""
    return np.stack([F, np.roll(F, -1, axis=1)], axis=2).reshape(-1, 2)


def _edges_with_inverse(F: np.ndarray):
    he = _half_edges(F).astype(np.int64)
    lo, hi = np.minimum(he[:, 0], he[:, 1]), np.maximum(he[:, 0], he[:, 1])
    n = int(hi.max()) + 1 if hi.size else 1
    key, inv = np.unique(lo * n + hi, return_inverse=True)
    E = np.stack([key // n, key % n], axis=1).astype(np.int32)
    return E, inv.ravel()


def edges(F) -> np.ndarray:
    """Unique undirected edges.

    Parameters
    ----------
    F : (m, 3) int array

    Returns
    -------
    (k, 2) int32
        Each edge once, as ``(i, j)`` with ``i < j``, sorted lexicographically. A closed
        manifold mesh has ``k = 3m / 2``.
    """
    F = _as_F(F)
    if len(F) == 0:
        return np.zeros((0, 2), dtype=np.int32)
    return _edges_with_inverse(F)[0]


def edge_faces(F):
    """Edges and the faces on each side of them.

    Returns
    -------
    E : (k, 2) int32
        As :func:`edges`.
    faces : (k, 2) int32
        The first two faces that use each edge (-1 where there is none: a boundary edge has one).
    opposite : (k, 2) int32
        The vertex of each of those faces that is not on the edge (-1 where no face).
    counts : (k,) int
        How many faces use each edge (2 on a closed manifold; 1 on a boundary; >2 non-manifold).
    """
    F = _as_F(F)
    E, inv = _edges_with_inverse(F)
    k = len(E)
    counts = np.bincount(inv, minlength=k)
    order = np.argsort(inv, kind="stable")
    start = np.concatenate([[0], np.cumsum(counts)[:-1]])
    faces = np.full((k, 2), -1, dtype=np.int32)
    opposite = np.full((k, 2), -1, dtype=np.int32)
    he_face = np.repeat(np.arange(len(F), dtype=np.int32), 3)
    he_opp = F[:, [2, 0, 1]].ravel()              # vertex opposite half-edge (0-1, 1-2, 2-0)
    for slot in (0, 1):
        has = counts > slot
        idx = order[start[has] + slot]
        faces[has, slot] = he_face[idx]
        opposite[has, slot] = he_opp[idx]
    return E, faces, opposite, counts


def vertex_adjacency(F, n: int | None = None) -> sp.csr_matrix:
    """Symmetric vertex adjacency of the edge graph.

    Parameters
    ----------
    F : (m, 3) int array
    n : int, optional
        Number of vertices (default ``F.max() + 1``).

    Returns
    -------
    (n, n) scipy.sparse.csr_matrix of int8
        1 where two vertices share an edge.
    """
    F = _as_F(F, n)
    n = int(F.max()) + 1 if n is None else int(n)
    E = edges(F)
    A = sp.coo_matrix((np.ones(2 * len(E), dtype=np.int8),
                       (np.concatenate([E[:, 0], E[:, 1]]), np.concatenate([E[:, 1], E[:, 0]]))),
                      shape=(n, n))
    return A.tocsr()


def ring_neighbourhood(edges_, n: int, rings: int = 3) -> sp.csr_matrix:
    """Each vertex's closed ``rings``-ring: the vertices within ``rings`` edge hops of it.

    Parameters
    ----------
    edges_ : (k, 2) int array
        The mesh's edges (:func:`edges`).
    n : int
        Number of vertices.
    rings : int
        Edge hops (1: the vertex and its 1-ring).

    Returns
    -------
    (n, n) scipy.sparse.csr_matrix of int8, sorted indices
        1 where two vertices are within ``rings`` hops (the diagonal included): the pattern
        of ``(A + I)^rings`` of the edge graph.
    """
    E = np.asarray(edges_, np.int64)
    A = sp.coo_matrix((np.ones(2 * len(E), np.int8), (np.r_[E[:, 0], E[:, 1]], np.r_[E[:, 1], E[:, 0]])),
                      shape=(n, n)).tocsr()
    A = (A + sp.identity(n, dtype=np.int8, format="csr")).astype(bool).astype(np.int8)
    R = A.copy()
    for _ in range(int(rings) - 1):
        R = (R @ A).astype(bool).astype(np.int8)
    R = R.tocsr()
    R.sort_indices()
    return R


def structural_springs(F) -> np.ndarray:
    """Structural springs of the spring-mass smoothness model (paper Fig. 3): the mesh edges.

    Returns
    -------
    (k, 2) int32
        Same as :func:`edges`.
    """
    return edges(F)


def flex_springs(F) -> np.ndarray:
    """Flex ("bending") springs: the two vertices opposite each interior edge.

    For an edge shared by faces ``(a, b, c)`` and ``(b, a, d)`` the flex spring joins ``c`` and
    ``d``; it resists folding about the edge and so keeps the local curvature (paper Fig. 3).
    Boundary and non-manifold edges (not exactly two faces) get no flex spring.

    Returns
    -------
    (k', 2) int32
        One row per interior edge, in the order of :func:`edges` restricted to interior edges,
        each pair sorted ``(min, max)``. Pairs that coincide with an edge (tetrahedral corners)
        are kept; duplicates are not removed.
    """
    E, faces, opp, counts = edge_faces(F)
    S = opp[counts == 2]
    return np.sort(S, axis=1).astype(np.int32)


def spring_lengths(V, springs) -> np.ndarray:
    """Lengths of springs (or edges) ``springs`` (k, 2) in the current pose ``V``: the natural
    lengths ``l_{v,vj}`` of Eq. (6) when evaluated on the rest shape.

    Returns
    -------
    (k,) float64
    """
    V = _as_V(V)
    S = np.asarray(springs, dtype=np.int64).reshape(-1, 2)
    return row_norms(V[S[:, 1]] - V[S[:, 0]])


def edge_lengths(V, F) -> np.ndarray:
    """Lengths (k,) of the edges of :func:`edges` ``(F)``."""
    return spring_lengths(V, edges(F))


class MeshTopology:
    """What depends only on the faces of a mesh whose topology does not change (the tracker's
    one mesh), computed on first use and kept: its edges, vertex adjacency, edge-face
    incidence, ring neighbourhoods and 1-ring mean.

    The tracker makes one per run and every frame's force model and contact guard read from
    it, instead of building each again every frame (at 68k faces about 0.4 s a frame).
    The arrays and matrices it returns are shared: read them, do not modify them.

    Parameters
    ----------
    F : (m, 3) int array
        Faces (copied).
    n : int
        Number of vertices.

    Examples
    --------
    >>> V, F = icosphere(1)
    >>> top = MeshTopology(F, len(V))
    >>> top.edges() is top.edges(), len(top.edges())
    (True, 120)
    """

    def __init__(self, F, n: int):
        self.F = np.array(_as_F(F, n), dtype=np.int32)
        self.F.setflags(write=False)
        self.n = int(n)
        self._kept = {}

    def _get(self, key, make):
        if key not in self._kept:
            self._kept[key] = make()
        return self._kept[key]

    def matches(self, F, n: int) -> bool:
        """Whether this describes faces ``F`` on ``n`` vertices."""
        F = np.asarray(F)
        return int(n) == self.n and F.shape == self.F.shape and bool(np.array_equal(F, self.F))

    def edges(self) -> np.ndarray:
        """:func:`edges` of the faces."""
        return self._get("edges", lambda: edges(self.F))

    def adjacency(self) -> sp.csr_matrix:
        """:func:`vertex_adjacency` of the faces (int8 csr)."""
        return self._get("adjacency", lambda: vertex_adjacency(self.F, self.n))

    def edge_faces(self):
        """:func:`edge_faces` of the faces."""
        return self._get("edge_faces", lambda: edge_faces(self.F))

    def rings(self, rings: int) -> sp.csr_matrix:
        """:func:`ring_neighbourhood` of the edges, ``rings`` hops."""
        return self._get(("rings", int(rings)), lambda: ring_neighbourhood(self.edges(), self.n, rings))

    def ring_mean(self) -> sp.csr_matrix:
        """The row-stochastic mean over each vertex's closed 1-ring (itself and its
        neighbours, equal weights), float64 csr."""
        def make():
            A = self.adjacency().astype(np.float64) + sp.identity(self.n, format="csr")
            deg = np.asarray(A.sum(axis=1)).ravel()
            return sp.diags(1.0 / deg) @ A
        return self._get("ring_mean", make)


# -- geometry --------------------------------------------------------------------------------
def _face_cross(V, F):
    a = V[F[:, 0]]
    return cross3(V[F[:, 1]] - a, V[F[:, 2]] - a)


def face_cross(V, F) -> np.ndarray:
    """Unnormalised face normals (m, 3): ``(b - a) x (c - a)`` for each face ``(a, b, c)``,
    twice the face's area long. :func:`face_normals` and :func:`vertex_normals` take it as
    ``cross`` so that a loop that needs both computes it once per position."""
    V = _as_V(V)
    return _face_cross(V, _as_F(F, len(V)))


def face_normals(V, F, cross=None) -> np.ndarray:
    """Unit face normals (m, 3), right-hand rule; zero for degenerate faces.

    ``cross``: :func:`face_cross` ``(V, F)`` when the caller has it."""
    V = _as_V(V)
    F = _as_F(F, len(V))
    c = _face_cross(V, F) if cross is None else cross
    return unit_rows(c)


def face_areas(V, F) -> np.ndarray:
    """Face areas (m,), in squared world units."""
    V = _as_V(V)
    F = _as_F(F, len(V))
    return 0.5 * row_norms(_face_cross(V, F))


def vertex_normals(V, F, cross=None) -> np.ndarray:
    """Area-weighted unit vertex normals (n, 3).

    Each vertex gets the sum of its faces' normals weighted by face area (the sum of the
    unnormalised cross products), normalised. Unreferenced vertices and vertices whose faces
    cancel get a zero normal. ``cross``: :func:`face_cross` ``(V, F)`` when the caller has it.
    """
    V = _as_V(V)
    F = _as_F(F, len(V))
    c = _face_cross(V, F) if cross is None else cross
    n = len(V)
    idx = F.ravel()
    N = np.stack([np.bincount(idx, weights=np.repeat(c[:, k], 3), minlength=n) for k in range(3)], 1)
    return unit_rows(N)


def mesh_volume(V, F) -> float:
    """Signed enclosed volume by the divergence theorem, ``sum(a . (b x c)) / 6``.

    Positive for a closed mesh with outward (counter-clockwise) faces; meaningful only for
    closed meshes.
    """
    V = _as_V(V)
    F = _as_F(F, len(V))
    a, b, c = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    return float(np.einsum("ij,ij->", a, cross3(b, c)) / 6.0)


def bounding_box(V):
    """Axis-aligned bounding box: ``(lo (3,), hi (3,))``."""
    V = _as_V(V)
    if len(V) == 0:
        raise MeshError("bounding box of an empty vertex array")
    return column_min(V), column_max(V)


def remove_unreferenced(V, F):
    """Drop vertices no face uses.

    Returns
    -------
    V2 : (n2, 3) float64
    F2 : (m, 3) int32
        Faces reindexed into ``V2``.
    kept : (n2,) int
        Index in ``V`` of each vertex of ``V2`` (``V2 = V[kept]``).
    """
    V = _as_V(V)
    F = _as_F(F, len(V))
    kept = np.unique(F)
    remap = np.full(len(V), -1, dtype=np.int64)
    remap[kept] = np.arange(len(kept))
    return V[kept], remap[F].astype(np.int32), kept


# -- topology checks -------------------------------------------------------------------------
def is_watertight(F) -> bool:
    """True when every edge is shared by exactly two faces (no boundary, no non-manifold edge)."""
    F = _as_F(F)
    if len(F) == 0:
        return False
    _, inv = _edges_with_inverse(F)
    return bool(np.all(np.bincount(inv) == 2))


def is_manifold(F, allow_boundary: bool = False) -> bool:
    """True for an oriented 2-manifold triangle mesh.

    Checks, all vectorised:

    * every edge is shared by exactly two faces (or one or two with ``allow_boundary``);
    * the orientation is consistent: no directed edge ``i -> j`` is used by two faces;
    * no degenerate face (a repeated vertex);
    * every vertex's faces form a single fan (its link is one cycle, or one path on a
      boundary), i.e. no two surface sheets pinch at a vertex.

    Parameters
    ----------
    F : (m, 3) int array
    allow_boundary : bool
        Accept open meshes (edges with one face). Default False: the mesh must be closed, as
        the tracker's elastic mesh is.
    """
    F = _as_F(F)
    if len(F) == 0:
        return False
    if np.any((F[:, 0] == F[:, 1]) | (F[:, 1] == F[:, 2]) | (F[:, 2] == F[:, 0])):
        return False
    E, inv = _edges_with_inverse(F)
    counts = np.bincount(inv, minlength=len(E))
    if np.any(counts > 2) or (not allow_boundary and np.any(counts < 2)):
        return False
    he = _half_edges(F).astype(np.int64)
    n = int(F.max()) + 1
    if len(np.unique(he[:, 0] * n + he[:, 1])) != len(he):
        return False
    # Corner graph: corner (f, local k) of vertex F[f, k]; two corners of the same vertex are
    # joined when their faces share an edge through that vertex. One component per vertex
    # <=> every vertex link is connected (a single fan).
    order = np.argsort(inv, kind="stable")
    start = np.concatenate([[0], np.cumsum(counts)[:-1]])
    two = counts == 2
    h1, h2 = order[start[two]], order[start[two] + 1]     # the two half-edges of each edge
    f1, k1 = h1 // 3, h1 % 3
    f2, k2 = h2 // 3, h2 % 3
    # half-edge (f, k) goes from local corner k to local corner (k+1)%3; its twin runs backwards
    c1a, c1b = f1 * 3 + k1, f1 * 3 + (k1 + 1) % 3
    c2a, c2b = f2 * 3 + (k2 + 1) % 3, f2 * 3 + k2          # same vertices as c1a, c1b
    rows = np.concatenate([c1a, c1b])
    cols = np.concatenate([c2a, c2b])
    G = sp.coo_matrix((np.ones(len(rows), dtype=np.int8), (rows, cols)), shape=(3 * len(F),) * 2)
    ncomp, _ = connected_components(G, directed=False)
    return bool(ncomp == len(np.unique(F)))


def euler_characteristic(F, n: int | None = None) -> int:
    """``V - E + F``; 2 for a closed genus-0 surface.

    ``n`` is the vertex count (default: the number of distinct vertices the faces use).
    """
    F = _as_F(F)
    nv = len(np.unique(F)) if n is None else int(n)
    return int(nv - len(edges(F)) + len(F))


# -- geodesics -------------------------------------------------------------------------------
def _unfolded_diagonals(V, F):
    """Shortcuts across each interior edge: the straight line between the two opposite
    vertices in the plane of the two faces unfolded about the edge, where it stays inside the
    unfolded pair (convex quad). Each is the length of a real path on the surface."""
    E, faces, opp, counts = edge_faces(F)
    keep = (counts == 2)
    E, opp = E[keep], opp[keep]
    a, b = V[E[:, 0]], V[E[:, 1]]
    c, d = V[opp[:, 0]], V[opp[:, 1]]
    e = b - a
    L = row_norms(e)
    with np.errstate(invalid="ignore", divide="ignore"):
        u = e / L[:, None]
        xc = np.einsum("ij,ij->i", c - a, u)
        xd = np.einsum("ij,ij->i", d - a, u)
        yc = row_norms(c - a - xc[:, None] * u)
        yd = row_norms(d - a - xd[:, None] * u)
        length = np.hypot(xc - xd, yc + yd)
        x0 = xc + (xd - xc) * yc / (yc + yd)      # where the unfolded segment crosses the edge
    ok = (L > 0) & (yc > 0) & (yd > 0) & (x0 > 0) & (x0 < L)
    return opp[ok], length[ok]


def geodesic_distances(V, F, sources, max_distance: float | None = None,
                       method: str = "unfolded", sparse: bool = False, chunk: int = 256):
    """Approximate geodesic distances from ``sources`` by Dijkstra on a graph of surface paths.

    This is a graph approximation, not an exact polyhedral geodesic: every graph edge is the
    length of a real path on the mesh surface, so the result is an **upper bound** of the
    true geodesic distance on the polyhedral surface. Two graphs are offered:

    * ``"edges"``: the mesh edges weighted by their lengths. On a regular triangulation a
      path in a direction between two edge directions is up to 2/sqrt(3) (15%) too long.
    * ``"unfolded"`` (default): the edges plus, across every interior edge, the straight line
      between the two opposite vertices in the unfolded plane of the two faces (where that
      line crosses the edge). Directions are then 30 degrees apart and the worst-case excess
      on a regular triangulation drops to about 3.5%.

    Parameters
    ----------
    V : (n, 3) float64
    F : (m, 3) int32
    sources : int or (s,) int array
        Source vertex indices.
    max_distance : float, optional
        Stop the search at this distance (world units); farther vertices get ``inf`` (or no
        entry when ``sparse``). Makes many-source queries with a small radius cheap.
    method : {"unfolded", "edges"}
    sparse : bool
        Return a ``scipy.sparse.csr_matrix`` (s, n) holding only the reached vertices
        (recommended with ``max_distance`` on big meshes). Note: the source's own distance is 0
        and so is not stored; read ``D[i, sources[i]]`` as 0 (use ``D.getrow(i).indices`` plus
        the source itself for the neighbourhood).
    chunk : int
        Sources per Dijkstra call (bounds memory to ``chunk * n`` floats).

    Returns
    -------
    (s, n) float64 ndarray, or csr_matrix when ``sparse``
        Distances in world units; ``inf`` where unreachable or beyond ``max_distance``.
    """
    V = _as_V(V)
    F = _as_F(F, len(V))
    n = len(V)
    src = np.atleast_1d(np.asarray(sources, dtype=np.int64))
    if src.size and (src.min() < 0 or src.max() >= n):
        raise MeshError(f"source vertex indices must lie in [0, {n})")
    E = edges(F)
    w = row_norms(V[E[:, 1]] - V[E[:, 0]])
    if method == "unfolded":
        D2, w2 = _unfolded_diagonals(V, F)
        E = np.vstack([E, D2])
        w = np.concatenate([w, w2])
    elif method != "edges":
        raise ValueError(f"method must be 'unfolded' or 'edges', got {method!r}")
    # csgraph treats explicit zeros as missing edges; keep zero-length edges as tiny weights
    w = np.maximum(w, np.finfo(np.float64).tiny)
    G = _min_duplicates(E, w, n)   # a coo->csr build would sum duplicate pairs
    limit = np.inf if max_distance is None else float(max_distance)
    if not sparse:
        return dijkstra(G, directed=False, indices=src, limit=limit)
    blocks = []
    for s0 in range(0, len(src), max(1, int(chunk))):
        D = dijkstra(G, directed=False, indices=src[s0:s0 + chunk], limit=limit)
        D[~np.isfinite(D)] = 0.0
        blocks.append(sp.csr_matrix(D))
    return sp.vstack(blocks, format="csr") if blocks else sp.csr_matrix((0, n))


def _min_duplicates(E, w, n):
    """Symmetric csr graph with the minimum weight where a vertex pair appears twice."""
    lo, hi = np.minimum(E[:, 0], E[:, 1]).astype(np.int64), np.maximum(E[:, 0], E[:, 1]).astype(np.int64)
    key = lo * n + hi
    order = np.lexsort((w, key))
    key, w = key[order], w[order]
    first = np.concatenate([[True], key[1:] != key[:-1]])
    key, w = key[first], w[first]
    i, j = key // n, key % n
    return sp.csr_matrix((np.concatenate([w, w]), (np.concatenate([i, j]), np.concatenate([j, i]))),
                         shape=(n, n))


# -- self-intersections ----------------------------------------------------------------------
def _stable_order(keys, n_keys=None):
    """``np.argsort(keys, kind="stable")`` for integer ``keys`` in ``[0, n_keys)``.

    With few possible keys (at most four per entry) it is a counting sort: scipy's COO to
    CSR conversion, which keeps the entries of a row in their given order. The grid cells of
    a full intersection test at 68k faces: 5 ms instead of 31 ms for 355k random keys
    (ad hoc); else numpy's stable sort."""
    m = len(keys)
    if n_keys is None or n_keys > 4 * m + 1024 or m == 0:
        return np.argsort(keys, kind="stable")
    A = sp.coo_matrix((np.ones(m, np.int8), (keys, np.arange(m))), shape=(int(n_keys), m)).tocsr()
    return A.indices.astype(np.int64, copy=False)


def _home_pairs(cell_ids, tri_ids, tags):
    """The pairs of triangles listed in the same cell whose two entries' tags or to 7 (the
    cell is the pair's home, see :func:`_face_cells`), in cell order. Inputs are flat (cell,
    triangle, tag) entries sorted by cell (:func:`_stable_order`)."""
    bounds = np.flatnonzero(np.diff(cell_ids)) + 1
    start = np.concatenate([[0], bounds])
    stop = np.concatenate([bounds, [len(cell_ids)]])
    cnt = stop - start
    pos = np.arange(len(cell_ids))
    group_stop = np.repeat(stop, cnt)
    n_after = group_stop - pos - 1                   # partners after each entry in its cell
    total = int(n_after.sum())
    if total == 0:
        e = np.zeros(0, dtype=np.int64)
        return e, e
    first = np.repeat(pos, n_after)
    # second = first + 1 + (the pair's rank among its first entry's partners), as one repeat
    second = np.arange(total) + np.repeat(pos + 1 - (np.cumsum(n_after) - n_after), n_after)
    # the home test on the tags before the triangles are gathered (half the pairs go)
    home = np.flatnonzero((tags[first] | tags[second]) == 7)
    first, second = first[home], second[home]
    return tri_ids[first], tri_ids[second]


def _orient(a, b, c, d):
    """Signed volume (times 6) of tetrahedra (a, b, c, d), rows."""
    return np.einsum("ij,ij->i", cross3(b - a, c - a), d - a)


def _segments_hit_triangles(p, q, a, b, c):
    """Does segment p-q cross triangle abc (rows)? Proper crossing of the plane (strict), the
    line passing inside or on the triangle's boundary."""
    sp_ = _orient(a, b, c, p)
    sq = _orient(a, b, c, q)
    cross = (sp_ * sq) < 0
    s1 = _orient(p, q, a, b)
    s2 = _orient(p, q, b, c)
    s3 = _orient(p, q, c, a)
    inside = ((s1 >= 0) & (s2 >= 0) & (s3 >= 0)) | ((s1 <= 0) & (s2 <= 0) & (s3 <= 0))
    return cross & inside


def _one_side(d):
    """(p,) bool: the three signed distances of each row of ``d`` (p, 3) are all > 0 or all
    < 0 (per column: numpy's reductions over a length-3 axis are several times slower)."""
    p, n = d > 0, d < 0
    return (p[:, 0] & p[:, 1] & p[:, 2]) | (n[:, 0] & n[:, 1] & n[:, 2])


def _tri_tri_intersect(A, B):
    """Vectorised triangle-triangle test for (p, 3, 3) stacks A and B.

    Two non-coplanar triangles intersect iff an edge of one crosses the other (the ends of
    their intersection segment lie on their edges). A plane-side rejection (Moller 1997) runs
    first. Exactly coplanar pairs are reported as not intersecting.
    """
    nA = cross3(A[:, 1] - A[:, 0], A[:, 2] - A[:, 0])
    dB = np.einsum("ij,ikj->ik", nA, B - A[:, :1])      # B's vertices vs A's plane
    nB = cross3(B[:, 1] - B[:, 0], B[:, 2] - B[:, 0])
    dA = np.einsum("ij,ikj->ik", nB, A - B[:, :1])
    cand = ~(_one_side(dB) | _one_side(dA))
    hit = np.zeros(len(A), dtype=bool)
    idx = np.flatnonzero(cand)
    if idx.size == 0:
        return hit
    a, b = A[idx], B[idx]
    h = np.zeros(len(idx), dtype=bool)
    for T, S in ((a, b), (b, a)):
        for i, j in ((0, 1), (1, 2), (2, 0)):
            h |= _segments_hit_triangles(S[:, i], S[:, j], T[:, 0], T[:, 1], T[:, 2])
    hit[idx] = h
    return hit


def _face_cells(ilo, ihi, dims, faces=None):
    """The grid entries of faces ``faces`` (all when None) with cell boxes ``ilo``..``ihi``
    (per face, inclusive): the cell index of every (face, covered cell) entry, the face, and
    the entry's "the face starts here" bits (see :func:`intersecting_pairs`)."""
    f = np.arange(len(ilo)) if faces is None else np.asarray(faces, np.int64)
    lo3 = ilo[f]
    span = ihi[f] - lo3 + 1
    ncell = span[:, 0] * span[:, 1] * span[:, 2]
    e = np.repeat(np.arange(len(f)), ncell)
    k = np.arange(int(ncell.sum())) - np.repeat(np.cumsum(ncell) - ncell, ncell)
    sx, sy = span[e, 0], span[e, 1]
    cx = lo3[e, 0] + k % sx
    cy = lo3[e, 1] + (k // sx) % sy
    cz = lo3[e, 2] + k // (sx * sy)
    cell = (cz * dims[1] + cy) * dims[0] + cx
    # Each pair is kept only in the cell holding the low corner of the two boxes' overlap in
    # cell coordinates, max(ilo_i, ilo_j) per axis. Both faces cover the cell, so both ilo are
    # <= its coordinate, and the max equals it exactly when one of the two faces starts there:
    # a bit per axis and entry ("the face starts in this cell"), or-ed over the pair.
    start = ((cx == lo3[e, 0]).astype(np.uint8) | ((cy == lo3[e, 1]).astype(np.uint8) << 1)
             | ((cz == lo3[e, 2]).astype(np.uint8) << 2))
    return cell, f[e], start


#: largest grid (cells) for which :func:`_faces_sharing_cells` marks cells densely
_DENSE_CELLS = 1 << 24


def _faces_sharing_cells(act, ilo, ihi, dims):
    """Sorted indices of a set of faces that holds every face covering a grid cell some face
    of ``act`` covers (the faces that can pair with an active one), or None (every face) when
    the grid is too large to mark densely.

    A face whose box spans at most two cells along each axis covers a cell ``h`` only if its
    first cell is ``h - d`` with ``d`` in ``{0, 1}^3``: those eight shifts of the active faces'
    cells are marked, and a face is kept when its first cell is marked or its box is larger,
    so the other faces' cells are never enumerated. With 50 active faces among 68k (spread
    over the mesh) a partial test took 26 ms instead of 55 ms (same process), with the
    same pairs; the cost left is the boxes of every face."""
    a = np.flatnonzero(act)
    if len(a) == 0:
        return a
    nx, ny, nz = (int(d) for d in dims)
    if nx * ny * nz > _DENSE_CELLS:
        return None
    cell, _, _ = _face_cells(ilo, ihi, dims, a)
    hx, hy, hz = cell % nx, (cell // nx) % ny, cell // (nx * ny)
    mark = np.zeros(nx * ny * nz, bool)
    for dz in (0, 1):
        for dy in (0, 1):
            for dx in (0, 1):
                ok = (hx >= dx) & (hy >= dy) & (hz >= dz)
                mark[((hz[ok] - dz) * ny + hy[ok] - dy) * nx + hx[ok] - dx] = True
    span = ihi - ilo
    big = (span[:, 0] > 1) | (span[:, 1] > 1) | (span[:, 2] > 1)
    first = (ilo[:, 2] * ny + ilo[:, 1]) * nx + ilo[:, 0]
    return np.flatnonzero(mark[first] | big)


class FaceBoxes:
    """The faces' axis-aligned bounding boxes, one contiguous array per axis, kept up to date
    as some vertices move (the broad phase of :func:`intersecting_pairs`).

    A contact guard tests the same mesh again and again with only a few faces moved between
    tests: :meth:`update` recomputes the boxes of those faces only, and passed as ``boxes``
    the test skips the whole mesh's gather. The values are those a fresh computation gives
    (minima and maxima are exact), so the test's pairs, and their order, are the same.

    Parameters
    ----------
    V : (n, 3) float64
    F : (m, 3) int32
    """

    def __init__(self, V, F):
        V = _as_V(V)
        self.F = _as_F(F, len(V))
        self._corners = [np.ascontiguousarray(self.F[:, k]) for k in range(3)]
        self.lo, self.hi = [], []
        for a in range(3):
            lo, hi = self._axis(V, a, None)
            self.lo.append(lo)
            self.hi.append(hi)

    def _axis(self, V, a, faces):
        va = np.ascontiguousarray(V[:, a])
        c = self._corners if faces is None else [f[faces] for f in self._corners]
        x0, x1, x2 = va[c[0]], va[c[1]], va[c[2]]
        return np.minimum(np.minimum(x0, x1), x2), np.maximum(np.maximum(x0, x1), x2)

    def update(self, V, faces) -> "FaceBoxes":
        """Recompute the boxes of ``faces`` (indices, or an (m,) bool mask) at positions ``V``."""
        faces = np.asarray(faces)
        if faces.dtype == bool:
            faces = np.flatnonzero(faces)
        if len(faces):
            V = _as_V(V)
            for a in range(3):
                self.lo[a][faces], self.hi[a][faces] = self._axis(V, a, faces)
        return self


def intersecting_pairs(V, F, cell_size: float | None = None, chunk: int = 2_000_000,
                       active=None, boxes: FaceBoxes | None = None) -> np.ndarray:
    """Pairs of faces that intersect, excluding pairs that share a vertex.

    Broad phase: a uniform grid whose cell is the median face bounding-box extent; each face
    is listed in every cell its box overlaps, and a pair is tested only in the cell holding the
    low corner of the two boxes' overlap (so each pair once, and only if the boxes overlap).
    Narrow phase: :func:`_tri_tri_intersect` (plane-side rejection, then the six
    edge-triangle crossing tests), vectorised in chunks.

    Parameters
    ----------
    V : (n, 3) float64
    F : (m, 3) int32
    cell_size : float, optional
        Grid cell edge (world units); default the median of the faces' largest box extents.
    chunk : int
        Candidate pairs per narrow-phase batch (memory bound).
    active : (m,) bool, optional
        Test only the pairs with at least one active face (e.g. the faces that moved since a
        full test: the other pairs cannot have changed).
    boxes : FaceBoxes, optional
        The faces' boxes at ``V`` when the caller keeps them (:meth:`FaceBoxes.update` after
        each move); else computed here.

    Returns
    -------
    (p, 2) int64
        Face index pairs ``(i, j)``, ``i < j``.
    """
    V = _as_V(V)
    F = _as_F(F, len(V))
    if len(F) < 2:
        return np.zeros((0, 2), dtype=np.int64)
    if boxes is None:
        boxes = FaceBoxes(V, F)
    elif len(boxes.lo[0]) != len(F):
        raise MeshError(f"boxes are of {len(boxes.lo[0])} faces, F has {len(F)}")
    # one axis at a time (numpy's element-wise work on (m, 3) rows has an inner loop three
    # elements long, several times slower): 68k faces 9.6 ms instead of 13.8 ms, same values
    lo_c, hi_c = boxes.lo, boxes.hi
    if cell_size is None:
        ext = np.maximum(np.maximum(hi_c[0] - lo_c[0], hi_c[1] - lo_c[1]), hi_c[2] - lo_c[2])
        med = float(np.median(ext))
        cell_size = med if med > 0 else float(ext.max() or 1.0)
    ilo = np.empty((len(F), 3), np.int64)
    ihi = np.empty((len(F), 3), np.int64)
    for a in range(3):
        origin = lo_c[a].min()
        ilo[:, a] = np.floor((lo_c[a] - origin) / cell_size)
        ihi[:, a] = np.floor((hi_c[a] - origin) / cell_size)
    dims = column_max(ihi) + 1
    act = None
    faces = None                                    # the faces listed in the grid (None: all)
    if active is not None:
        act = np.asarray(active, bool)
        if len(act) != len(F):
            raise MeshError(f"active has {len(act)} entries for {len(F)} faces")
        faces = _faces_sharing_cells(act, ilo, ihi, dims)
    cell, tri, start = _grid_entries(ilo, ihi, dims, faces)
    if active is not None:
        # only the cells an active face covers can hold a pair to test: the others' entries
        # are dropped before pairing (the grid is the full test's, so the pairs found are
        # exactly those of the full test that involve an active face)
        n_cells = int(dims.prod())
        if n_cells <= 64 * len(cell) + 1_000_000:
            hot = np.zeros(n_cells, bool)
            hot[cell[act[tri]]] = True
            keep = hot[cell]
        else:                                        # a sparse grid: look the cells up by sorting
            keep = np.isin(cell, cell[act[tri]])
        cell, tri, start = cell[keep], tri[keep], start[keep]
    order = _stable_order(cell, int(np.prod(dims)))
    cell, tri, start = cell[order], tri[order], start[order]

    def one_block(b):
        """The intersecting pairs homed in the cells of entries ``b[0]:b[1]``."""
        i, j = _home_pairs(cell[b[0]:b[1]], tri[b[0]:b[1]], start[b[0]:b[1]])
        if act is not None:
            keep = act[i] | act[j]
            i, j = i[keep], j[keep]
        # exclude pairs that share a vertex (first: most pairs of a cell are neighbours, and
        # this test is cheaper than the boxes' below; at 68k faces the two took 50 ms in this
        # order against 80 ms in the other, with the same pairs left)
        Fi, Fj = F[i], F[j]
        share = np.zeros(len(i), dtype=bool)
        for a in range(3):
            for c in range(3):
                share |= Fi[:, a] == Fj[:, c]
        i, j = i[~share], j[~share]
        # then drop pairs whose boxes do not overlap in world units, one axis at a time on
        # the pairs the axes before left (at 68k faces 14 ms instead of 35 ms for the 266k
        # pairs, the same pairs in the same order)
        for a in range(3):
            keep = np.maximum(lo_c[a][i], lo_c[a][j]) <= np.minimum(hi_c[a][i], hi_c[a][j])
            i, j = i[keep], j[keep]
        out = [np.zeros((0, 2), dtype=np.int64)]
        for s in range(0, len(i), chunk):
            ii, jj = i[s:s + chunk], j[s:s + chunk]
            h = _tri_tri_intersect(V[F[ii]], V[F[jj]])
            out.append(np.stack([ii[h], jj[h]], axis=1))
        return np.concatenate(out)

    # blocks of whole cells on the thread pool, concatenated in cell order: the same pairs in
    # the same order as one block
    P = np.concatenate(map_threads(one_block, _cell_blocks(cell, _parts(len(cell)))))
    return np.sort(P, axis=1).astype(np.int64)


#: grid entries per thread below which an intersection test stays on one thread
_MIN_ENTRIES = 50_000


def _parts(n_entries: int) -> int:
    return max(1, min(worker_count(), n_entries // _MIN_ENTRIES))


def _grid_entries(ilo, ihi, dims, faces=None):
    """:func:`_face_cells` of ``faces`` (all when None), the faces split into ranges on the
    thread pool and the entries concatenated in face order (the same arrays)."""
    f = np.arange(len(ilo)) if faces is None else np.asarray(faces, np.int64)
    # (about four grid entries per face)
    res = map_blocks(lambda a, b: _face_cells(ilo, ihi, dims, f[a:b]), len(f), _MIN_ENTRIES // 4)
    return tuple(np.concatenate([r[q] for r in res]) for q in range(3))


def _cell_blocks(cell_sorted, parts: int) -> list:
    """``parts`` ranges ``(a, b)`` of the cell-sorted entries, cut only between cells."""
    n = len(cell_sorted)
    cuts = [0]
    for k in range(1, parts):
        c = int(np.searchsorted(cell_sorted, cell_sorted[min(n - 1, k * n // parts)], side="left"))
        cuts.append(max(cuts[-1], c))
    cuts.append(n)
    return [(a, b) for a, b in zip(cuts[:-1], cuts[1:])]


def self_intersections(V, F, **kwargs) -> int:
    """Number of intersecting face pairs that do not share a vertex.

    See :func:`intersecting_pairs` for the method and options. 0 for a clean mesh.

    Examples
    --------
    >>> V, F = icosphere(2)
    >>> self_intersections(V, F)
    0
    """
    return int(len(intersecting_pairs(V, F, **kwargs)))


def untangle(V, F, V_safe=None, halvings: int = 4, smoothing_rounds: int = 20,
             return_stats: bool = False):
    """Remove intersecting face pairs by moving only the vertices around them.

    Two repairs, each local to the faces of the intersecting pairs (grown by one ring of
    vertices whenever a round leaves a pair):

    1. *Back off* (with ``V_safe``): the pairs' vertices go back towards their positions in
       ``V_safe`` by halves (``halvings`` rounds), then all the way. ``V_safe`` is the same
       mesh before the move that made the pairs (for the remesher, before the projection onto
       the input surface). If it had no pair, this ends without one once the region holds
       every face that a pair reaches (the full back-off is repeated while the region grows).
    2. *Smooth* (if pairs are left, or without ``V_safe``): the region's vertices move to the
       mean of their neighbours (``smoothing_rounds`` rounds at most), which unfolds the small
       local creases that make such pairs.

    Vertices outside the region do not move. After each round the pairs are re-tested among
    the faces that have moved (a pair of faces that did not move cannot have changed).

    Parameters
    ----------
    V : (n, 3) float64
    F : (m, 3) int32
    V_safe : (n, 3) float64, optional
        Positions to back off towards (same topology).
    halvings : int
        Back-off rounds by halves before the full back-off.
    smoothing_rounds : int
        Rounds of umbrella smoothing at most.
    return_stats : bool
        Also return a dict: ``pairs_before``, ``pairs_after``, ``vertices_moved``,
        ``rounds``.

    Returns
    -------
    V : (n, 3) float64
        The repaired positions (``V`` itself, copied, when it had no pair).
    stats : dict, only with ``return_stats``

    Examples
    --------
    >>> V, F = icosphere(2)
    >>> W = V.copy(); W[0] = -1.2 * V[0]          # one vertex pushed through the far side
    >>> self_intersections(W, F) > 0
    True
    >>> self_intersections(untangle(W, F, V_safe=V), F)
    0
    """
    V = _as_V(V).copy()
    F = _as_F(F, len(V))
    if V_safe is not None:
        V_safe = _as_V(V_safe)
        if V_safe.shape != V.shape:
            raise MeshError(f"V_safe has shape {V_safe.shape}, V has {V.shape}")
    P = intersecting_pairs(V, F)
    stats = {"pairs_before": int(len(P)), "pairs_after": int(len(P)), "vertices_moved": 0,
             "rounds": 0}
    if len(P) == 0:
        return (V, stats) if return_stats else V
    A = vertex_adjacency(F, len(V)).astype(np.float64)
    deg = np.maximum(np.asarray(A.sum(1)).ravel(), 1.0)
    V_proj = V.copy()
    keep = np.ones(len(V))                 # fraction of the move from V_safe that is kept
    region = np.zeros(len(V), bool)
    moved = np.zeros(len(V), bool)

    def grow(P, region, ring: bool):
        hit = np.zeros(len(V), bool)
        hit[F[P.ravel()].ravel()] = True
        if ring and not (hit & ~region).any():           # stuck: one ring more
            hit |= A @ hit.astype(np.float64) > 0
        return region | hit

    def retest(V):
        return intersecting_pairs(V, F, active=row_any(moved[F]))

    rounds = [("halve", int(halvings))] if V_safe is not None else []
    if V_safe is not None:
        rounds.append(("safe", 8))               # repeated while the region grows
    rounds.append(("smooth", int(smoothing_rounds)))
    for step, count in rounds:
        for i in range(count):
            if len(P) == 0:
                break
            grown = grow(P, region, ring=step == "smooth")
            if step == "safe" and i > 0 and not (grown & ~region).any():
                break                           # backed off all the way and still a pair
            region = grown
            if step == "smooth":
                V[region] = (A @ V)[region] / deg[region, None]
            else:
                keep[region] = keep[region] * 0.5 if step == "halve" else 0.0
                V[region] = V_safe[region] + keep[region, None] * (V_proj[region] - V_safe[region])
            moved |= region
            stats["rounds"] += 1
            P = retest(V)
    stats["pairs_after"] = int(len(P))
    stats["vertices_moved"] = int(moved.sum())
    return (V, stats) if return_stats else V
