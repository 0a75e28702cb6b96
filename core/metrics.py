"""Metrics against ground truth, shared by the tests and the benchmark.

Every function works on plain arrays (``V`` (n, 3) float64, ``F`` (m, 3) int32) and the
:class:`core.capture.Camera` / :class:`core.capture.Rig` conventions (OpenCV axes, pixel
centres at integer coordinates).

Geometry
    :func:`closest_points_on_mesh` (exact point-to-triangle-mesh closest points),
    :func:`surface_distance` (two-sided point-to-surface distance from area-uniform samples),
    :func:`bind_to_surface` / :func:`correspondence_drift` (how far tracked vertices slide
    away from the ground-truth surface points they were tied to at frame 0).
Images
    :func:`silhouette_coverage`, :func:`silhouette_iou`, :func:`silhouette_ious` (fractional
    pixel-coverage IoU against masks) and :func:`texture_error` (the paper's texture error:
    texture the mesh at t+1 with the images of t, compare with the images of t+1).
Mesh sanity
    :func:`self_intersection_count`, :func:`topology_constant`.
Cost
    :class:`Stopwatch` / :func:`stage_timer` (time per named stage) and :func:`peak_memory_mb`.

Choices the issue and the paper leave open are documented on each function.
"""
from __future__ import annotations

import contextlib
import sys
import time
from dataclasses import dataclass, field
from typing import Iterable, Mapping, Sequence

import numpy as np
from scipy.spatial import cKDTree

from .capture import Camera, project_points
from .mesh import _as_F, _as_V, edges, face_areas, face_normals, self_intersections
from .visibility import render, render_depth
from .rowops import cross3, row_norms

__all__ = [
    "MetricsError", "closest_points_on_mesh", "point_mesh_distance", "points_near_mesh",
    "triangle_index", "sample_surface",
    "surface_distance", "Binding", "bind_to_surface", "correspondence_drift", "drift_components",
    "silhouette_coverage", "silhouette_iou", "silhouette_ious", "texture_error",
    "self_intersection_count", "topology_constant", "Stopwatch", "stage_timer",
    "peak_memory_mb",
]

_PAIR_BUDGET = 1 << 21      # (point, candidate triangle) pairs evaluated per vectorised batch


class MetricsError(ValueError):
    """Inputs to a metric that do not fit together (shapes, cameras, images)."""


# ============================================================================================
# exact closest points
# ============================================================================================
def _closest_on_triangles_robust(P, A, B, C):
    """Exact closest points on triangles ``(A, B, C)`` to points ``P``, all (N, 3).

    The slow, unconditionally robust path (used for the rare pairs where
    :func:`_closest_on_triangles` cannot decide, e.g. degenerate triangles): the orthogonal
    projection onto the plane when it lies inside the triangle, otherwise the nearest of the
    closest points on the three clamped edge segments. Degenerate (zero-area) triangles are
    the union of their edges.

    Returns
    -------
    Q : (N, 3) closest points
    bary : (N, 3) barycentric weights of ``Q`` on ``(A, B, C)`` (non-negative, sum 1)
    d2 : (N,) squared distances ``|P - Q|^2``
    """
    e0, e1 = B - A, C - A
    ap = P - A
    d00 = np.einsum("ij,ij->i", e0, e0)
    d01 = np.einsum("ij,ij->i", e0, e1)
    d11 = np.einsum("ij,ij->i", e1, e1)
    d20 = np.einsum("ij,ij->i", ap, e0)
    d21 = np.einsum("ij,ij->i", ap, e1)
    den = d00 * d11 - d01 * d01
    # relative degeneracy threshold: den = |e0 x e1|^2 (Lagrange identity)
    ok = den > 1e-24 * np.maximum(d00 * d11, 1e-300)
    with np.errstate(divide="ignore", invalid="ignore"):
        sden = np.where(ok, den, 1.0)
        v = (d11 * d20 - d01 * d21) / sden
        w = (d00 * d21 - d01 * d20) / sden
    u = 1.0 - v - w
    inside = ok & (u >= 0) & (v >= 0) & (w >= 0)
    bary = np.stack([u, v, w], axis=1)
    Q = A + v[:, None] * e0 + w[:, None] * e1
    d2 = np.where(inside, np.einsum("ij,ij->i", P - Q, P - Q), np.inf)
    best_b = np.zeros_like(bary)
    best_q = np.zeros_like(Q)
    best_d2 = np.full(len(P), np.inf)
    for S, E, ks, ke in ((A, B, 0, 1), (B, C, 1, 2), (C, A, 2, 0)):     # edges AB, BC, CA
        d = E - S
        dd = np.einsum("ij,ij->i", d, d)
        with np.errstate(divide="ignore", invalid="ignore"):
            t = np.where(dd > 0, np.einsum("ij,ij->i", P - S, d) / np.where(dd > 0, dd, 1.0), 0.0)
        t = np.clip(t, 0.0, 1.0)
        q = S + t[:, None] * d
        e2 = np.einsum("ij,ij->i", P - q, P - q)
        better = e2 < best_d2
        best_d2 = np.where(better, e2, best_d2)
        best_q[better] = q[better]
        b = np.zeros_like(bary)
        b[:, ks] = 1.0 - t
        b[:, ke] += t
        best_b[better] = b[better]
    out = ~inside
    Q[out], bary[out], d2[out] = best_q[out], best_b[out], best_d2[out]
    return Q, bary, d2


def _dot3(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _closest_on_triangles(P, A, B, C):
    """Exact closest points on triangles to points, vectorised (structure-of-arrays).

    Ericson's form ("Real-Time Collision Detection", 5.1.5) of the Voronoi-region test that
    Eberly derives in (s, t): the point is classified against the regions of the three
    vertices, the three edges and the face from six dot products, without branches; the
    first region that matches (vertices A, B, then edge AB, vertex C, edge AC, edge BC, face)
    gives the barycentric weights. Pairs it cannot decide (degenerate triangles: the face
    region's denominator vanishes) go to :func:`_closest_on_triangles_robust`.

    Parameters
    ----------
    P, A, B, C : (3, N) float64
        Points and triangle corners, one column each.

    Returns
    -------
    Q : (3, N) closest points
    bary : (3, N) weights on A, B, C
    d2 : (N,) squared distances
    """
    ab, ac = B - A, C - A
    ap, bp, cp = P - A, P - B, P - C
    d1, d2 = _dot3(ab, ap), _dot3(ac, ap)
    d3, d4 = _dot3(ab, bp), _dot3(ac, bp)
    d5, d6 = _dot3(ab, cp), _dot3(ac, cp)
    vc = d1 * d4 - d3 * d2
    vb = d5 * d2 - d1 * d6
    va = d3 * d6 - d5 * d4
    with np.errstate(divide="ignore", invalid="ignore"):
        den = va + vb + vc
        v, w = vb / den, vc / den
        u = 1.0 - v - w
        # regions in reverse priority, so that the first one that matches wins
        t = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        r = (va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0)                       # edge BC
        u, v, w = np.where(r, 0.0, u), np.where(r, 1.0 - t, v), np.where(r, t, w)
        t = d2 / (d2 - d6)
        r = (vb <= 0) & (d2 >= 0) & (d6 <= 0)                                  # edge AC
        u, v, w = np.where(r, 1.0 - t, u), np.where(r, 0.0, v), np.where(r, t, w)
        r = (d6 >= 0) & (d5 <= d6)                                             # vertex C
        u, v, w = np.where(r, 0.0, u), np.where(r, 0.0, v), np.where(r, 1.0, w)
        t = d1 / (d1 - d3)
        r = (vc <= 0) & (d1 >= 0) & (d3 <= 0)                                  # edge AB
        u, v, w = np.where(r, 1.0 - t, u), np.where(r, t, v), np.where(r, 0.0, w)
        r = (d3 >= 0) & (d4 <= d3)                                             # vertex B
        u, v, w = np.where(r, 0.0, u), np.where(r, 1.0, v), np.where(r, 0.0, w)
        r = (d1 <= 0) & (d2 <= 0)                                              # vertex A
        u, v, w = np.where(r, 1.0, u), np.where(r, 0.0, v), np.where(r, 0.0, w)
    Q = u * A + v * B + w * C
    D = P - Q
    dist2 = _dot3(D, D)
    bad = ~(np.isfinite(dist2) & (u >= -1e-9) & (v >= -1e-9) & (w >= -1e-9))
    bary = np.stack([u, v, w])
    if bad.any():
        i = np.flatnonzero(bad)
        q, b, e2 = _closest_on_triangles_robust(P[:, i].T, A[:, i].T, B[:, i].T, C[:, i].T)
        Q[:, i], bary[:, i], dist2[i] = q.T, b.T, e2
    return Q, bary, dist2


class _TriangleIndex:
    """Exact closest-triangle search: cKDTrees over triangle centroids, grouped by size.

    Conservative by construction. A triangle ``T`` with centroid ``c_T`` and bounding radius
    ``r_T = max_i |v_i - c_T|`` is never nearer to ``p`` than ``|p - c_T| - r_T``. Triangles
    are grouped into levels of similar ``r_T`` (level 0: ``r_T <= sqrt(2) median``, level l:
    up to ``2**((l+1)/2) median``), each with its own tree and ``r_max``, so that a few large
    triangles do not loosen the bound for all. Levels are visited from the smallest
    triangles up, sharing the running upper bound ``u`` on each point's distance; a later
    level is skipped for a point when its nearest centroid is ``>= u + r_max`` away. Per
    level:

    1. the ``k`` nearest centroids are found; the nearest ``_FIRST`` are evaluated exactly,
       improving ``u``;
    2. the other candidates are evaluated exactly only when ``|p - c_T| - r_T <= u`` (others
       cannot be nearer);
    3. every triangle of the level not among the ``k`` has ``|p - c_T| >= d_k`` (the k-th
       centroid distance) and so lies at least ``d_k - r_max`` away. For points with
       ``u > d_k - r_max`` the centroids within ``u + r_max`` are counted
       (``query_ball_point(return_length=True)``) and that many (rounded up to a power of
       two) are evaluated as in 1-2; since ``u`` only decreases, that set holds every triangle
       that could be nearer.

    The answer is therefore the exact closest point, not a heuristic.
    """

    _FIRST = 4

    def __init__(self, V, F):
        self.V, self.F = V, F
        T = V[F]
        self.TA, self.TB, self.TC = (np.ascontiguousarray(T[:, i].T) for i in range(3))
        cent = T.mean(axis=1)
        r = np.sqrt(((T - cent[:, None, :]) ** 2).sum(-1)).max(axis=1)
        self.r = r
        med = float(np.median(r))
        if med > 0:
            lev = np.maximum(0, np.ceil(2 * np.log2(np.maximum(r, 1e-300) / (2 ** 0.5 * med)))).astype(int)
        else:
            lev = np.zeros(len(F), dtype=int)
        self.levels = []
        for L in np.unique(lev):
            ids = np.flatnonzero(lev == L)
            self.levels.append((ids, cKDTree(cent[ids]), float(r[ids].max())))

    def _d2(self, PT, rows, f):
        """Exact squared distances of points ``PT[:, rows]`` to faces ``f`` (pairwise)."""
        out = np.empty(len(f))
        for s in range(0, len(f), _PAIR_BUDGET):
            sl = slice(s, s + _PAIR_BUDGET)
            ff = f[sl]
            out[sl] = _closest_on_triangles(PT[:, rows[sl]], self.TA[:, ff], self.TB[:, ff],
                                            self.TC[:, ff])[2]
        return out

    def _round(self, PT, P, rows, kk, ids, tree, best_d2, best_f):
        """Evaluate the ``kk`` nearest centroids of ``rows`` of one level (with pruning).

        Returns the k-th centroid distance of each row.
        """
        dk, fk = tree.query(P[rows], k=kk, workers=-1)
        dk = dk.reshape(len(rows), kk)
        f = ids[fk.reshape(len(rows), kk)]
        d2 = np.full((len(rows), kk), np.inf)
        k0 = min(self._FIRST, kk)
        d2[:, :k0] = self._d2(PT, np.repeat(rows, k0), f[:, :k0].ravel()).reshape(len(rows), k0)
        u = np.sqrt(np.minimum(d2[:, :k0].min(axis=1), best_d2[rows]))
        if kk > k0:
            lb = dk[:, k0:] - self.r[f[:, k0:]]
            i, j = np.nonzero(lb <= (u * (1 + 1e-12) + 1e-300)[:, None])
            d2[i, j + k0] = self._d2(PT, rows[i], f[i, j + k0])
        j = np.argmin(d2, axis=1)
        dj = d2[np.arange(len(rows)), j]
        better = dj < best_d2[rows]
        best_d2[rows[better]] = dj[better]
        best_f[rows[better]] = f[np.arange(len(rows)), j][better]
        return dk[:, -1]

    def near(self, P, distance: float) -> np.ndarray:
        """(N,) bool: exactly ``query(P)[3] < distance``, decided by the bounds of each level
        where they suffice. A triangle is never farther from ``p`` than its centroid (which
        lies on it), so a centroid nearer than ``distance`` decides yes; no triangle of a level
        is nearer than ``d_1 - r_max`` (its nearest centroid, its largest radius), so where
        every level's bound is ``>= distance`` the answer is no. Only the points left between
        the two are searched exactly, and a point's search does not depend on the others."""
        yes = np.zeros(len(P), bool)
        maybe = np.zeros(len(P), bool)
        for _, tree, r_max in self.levels:
            d1 = tree.query(P, k=1, workers=-1)[0]
            yes |= d1 < distance
            maybe |= d1 - r_max < distance
        todo = np.flatnonzero(maybe & ~yes)
        if todo.size:
            yes[todo] = self.query(P[todo])[3] < distance
        return yes

    def query(self, P, k: int = 16):
        n = len(P)
        PT = np.ascontiguousarray(P.T)
        best_d2 = np.full(n, np.inf)
        best_f = np.zeros(n, dtype=np.int64)
        for level, (ids, tree, r_max) in enumerate(self.levels):
            m = len(ids)
            kk = max(1, min(int(k), m))
            step = max(1, _PAIR_BUDGET // kk)
            fail = []
            cand = np.arange(n)
            if level:           # skip points the level's nearest centroid already rules out
                d1 = tree.query(P, k=1, workers=-1)[0]
                cand = np.flatnonzero(d1 - r_max < np.sqrt(best_d2))
            for s in range(0, len(cand), step):
                rows = cand[s:s + step]
                dkk = self._round(PT, P, rows, kk, ids, tree, best_d2, best_f)
                if kk < m:
                    fail.append(rows[np.sqrt(best_d2[rows]) > dkk - r_max])
            todo = np.concatenate(fail) if fail else np.zeros(0, dtype=np.int64)
            if todo.size == 0:
                continue
            # certificate: every centroid within u + r_max must be among the evaluated ones, so
            # query as many as the ball holds (rounded up to a power of two, at most m); since
            # u only decreases, one more round suffices.
            radius = np.sqrt(best_d2[todo]) * (1 + 1e-12) + r_max
            cnt = np.asarray(tree.query_ball_point(P[todo], radius, return_length=True, workers=-1))
            kneed = np.minimum(m, 2 ** np.ceil(np.log2(np.maximum(cnt, kk + 1))).astype(np.int64))
            for kb in np.unique(kneed):
                grp = todo[kneed == kb]
                step = max(1, _PAIR_BUDGET // int(kb))
                for s in range(0, len(grp), step):
                    self._round(PT, P, grp[s:s + step], int(kb), ids, tree, best_d2, best_f)
        q, b, d2 = _closest_on_triangles(PT, self.TA[:, best_f], self.TB[:, best_f], self.TC[:, best_f])
        return q.T, best_f, b.T, np.sqrt(d2)


def _check_mesh(V, F, what="mesh"):
    V = _as_V(V)
    F = _as_F(F, len(V))
    if len(F) == 0:
        raise MetricsError(f"{what} has no faces")
    return V, F


def closest_points_on_mesh(P, V, F, k: int = 16):
    """Exact closest points on a triangle mesh.

    Candidates come from a cKDTree over triangle centroids (``k`` nearest, enlarged until the
    bounding-sphere bound proves no other triangle can be nearer, see :class:`_TriangleIndex`);
    each candidate is evaluated with an exact, vectorised point-triangle distance.

    Parameters
    ----------
    P : (N, 3) array_like
        Query points (world units).
    V : (n, 3) float64
        Mesh vertices.
    F : (m, 3) int32
        Mesh faces.
    k : int
        Initial number of candidate triangles per point.

    Returns
    -------
    points : (N, 3) float64
        Closest points on the mesh surface.
    face_index : (N,) int64
        Face holding each closest point (the lowest-distance candidate; ties at shared edges
        and vertices go to either face).
    barycentric : (N, 3) float64
        Weights of ``points`` on the face's vertices ``V[F[face_index]]`` (non-negative, sum
        1), so ``points == (barycentric[:, :, None] * V[F[face_index]]).sum(1)``.

    Examples
    --------
    >>> V = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], float); F = np.array([[0, 1, 2]])
    >>> q, f, b = closest_points_on_mesh([[0.2, 0.2, 3.0]], V, F)
    >>> q.round(6).tolist(), b.round(6).tolist()
    ([[0.2, 0.2, 0.0]], [[0.6, 0.2, 0.2]])
    """
    V, F = _check_mesh(V, F)
    P = np.asarray(P, dtype=np.float64).reshape(-1, 3)
    q, f, b, _ = _TriangleIndex(V, F).query(P, k)
    return q, f, b


def point_mesh_distance(P, V, F, k: int = 16) -> np.ndarray:
    """Unsigned distance (N,) from points ``P`` (N, 3) to the surface of mesh ``(V, F)``.

    Exact; see :func:`closest_points_on_mesh`.
    """
    V, F = _check_mesh(V, F)
    P = np.asarray(P, dtype=np.float64).reshape(-1, 3)
    return _TriangleIndex(V, F).query(P, k)[3]


def triangle_index(V, F):
    """An index of the triangles of mesh ``(V, F)`` for repeated :func:`points_near_mesh`
    queries (opaque; built once, it saves rebuilding it at every query)."""
    return _TriangleIndex(*_check_mesh(V, F))


def points_near_mesh(P, V, F, distance: float, index=None) -> np.ndarray:
    """Which points lie nearer than ``distance`` to the surface of mesh ``(V, F)``.

    The same answer as ``point_mesh_distance(P, V, F) < distance``, for less work: most points
    are decided by a bound from the nearest triangle centroids, and only those the bounds leave
    open are measured exactly (see :class:`_TriangleIndex`).

    Parameters
    ----------
    P : (N, 3) array_like
        Query points (world units).
    V : (n, 3) float64
    F : (m, 3) int32
    distance : float
        World units.
    index : optional
        :func:`triangle_index` of ``(V, F)``, when the caller keeps one (the same answer).

    Returns
    -------
    (N,) bool

    Examples
    --------
    >>> V = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], float); F = np.array([[0, 1, 2]])
    >>> points_near_mesh([[0.2, 0.2, 0.5], [0.2, 0.2, 3.0]], V, F, 1.0).tolist()
    [True, False]
    """
    if index is None:
        index = triangle_index(V, F)
    elif len(index.F) != len(F) or len(index.V) != len(V):
        raise MetricsError(f"the triangle index has {len(index.V)} vertices and {len(index.F)} "
                           f"faces, the mesh {len(V)} and {len(F)}")
    P = np.asarray(P, dtype=np.float64).reshape(-1, 3)
    return index.near(P, float(distance))


def sample_surface(V, F, n: int, seed: int = 0):
    """Points distributed uniformly by area on a triangle mesh.

    A face is drawn with probability proportional to its area, then a point uniformly inside it
    (``u = 1 - sqrt(r1)``, ``v = sqrt(r1)(1 - r2)``, ``w = sqrt(r1) r2``).

    Parameters
    ----------
    V : (n, 3) float64
    F : (m, 3) int32
    n : int
        Number of samples.
    seed : int
        Seed of ``numpy.random.default_rng``; the same seed gives the same samples.

    Returns
    -------
    points : (n, 3) float64
    face_index : (n,) int64
    barycentric : (n, 3) float64
    """
    V, F = _check_mesh(V, F)
    a = face_areas(V, F)
    tot = a.sum()
    if not (tot > 0):
        raise MetricsError("cannot sample a mesh of zero area")
    rng = np.random.default_rng(seed)
    f = rng.choice(len(F), size=int(n), p=a / tot)
    r1, r2 = rng.random(int(n)), rng.random(int(n))
    s = np.sqrt(r1)
    b = np.stack([1.0 - s, s * (1.0 - r2), s * r2], axis=1)
    P = np.einsum("ij,ijk->ik", b, V[F[f]])
    return P, f.astype(np.int64), b


def surface_distance(V_a, F_a, V_b, F_b, samples: int = 30_000, seed: int = 0,
                     include_vertices: bool = False) -> dict:
    """Two-sided point-to-surface distance between two triangle meshes.

    ``samples`` points are drawn uniformly by area on each mesh (:func:`sample_surface`, fixed
    ``seed``) and their exact distance to the *surface* (not the vertices) of the other mesh is
    computed (:func:`point_mesh_distance`).

    Parameters
    ----------
    V_a, F_a : (n, 3) float64, (m, 3) int32
        Mesh A (e.g. the reconstruction).
    V_b, F_b : (n', 3) float64, (m', 3) int32
        Mesh B (e.g. the ground truth).
    samples : int
        Samples per mesh.
    seed : int
        Sampling seed (mesh B uses ``seed + 1``).
    include_vertices : bool
        Also measure from every vertex of each mesh (for ``hausdorff`` only; the means use the
        area-uniform samples). Costs as many queries again as there are vertices.

    Returns
    -------
    dict
        ``mean_ab``: mean distance from A's samples to B's surface (accuracy);
        ``mean_ba``: mean distance from B's samples to A's surface (completeness);
        ``mean``: ``(mean_ab + mean_ba) / 2``;
        ``rms``: root mean square over both sample sets pooled;
        ``hausdorff``: the largest distance seen over both sample sets (and both vertex sets
        with ``include_vertices``): a lower bound on the true Hausdorff distance, tight as
        ``samples`` grows.
        All in world units.
    """
    V_a, F_a = _check_mesh(V_a, F_a, "mesh A")
    V_b, F_b = _check_mesh(V_b, F_b, "mesh B")
    Pa = sample_surface(V_a, F_a, samples, seed)[0]
    Pb = sample_surface(V_b, F_b, samples, seed + 1)[0]
    ia, ib = _TriangleIndex(V_a, F_a), _TriangleIndex(V_b, F_b)
    if include_vertices:
        Pa, Pb = np.vstack([Pa, V_a[np.unique(F_a)]]), np.vstack([Pb, V_b[np.unique(F_b)]])
    dab = ib.query(Pa)[3]
    dba = ia.query(Pb)[3]
    sa, sb = dab[:samples], dba[:samples]
    mean_ab, mean_ba = float(sa.mean()), float(sb.mean())
    return dict(mean_ab=mean_ab, mean_ba=mean_ba, mean=0.5 * (mean_ab + mean_ba),
                rms=float(np.sqrt((np.sum(sa ** 2) + np.sum(sb ** 2)) / (len(sa) + len(sb)))),
                hausdorff=float(max(dab.max(), dba.max())))


# ============================================================================================
# correspondence drift
# ============================================================================================
@dataclass(frozen=True)
class Binding:
    """Ground-truth surface points tied to tracked vertices at frame 0.

    Attributes
    ----------
    face : (n,) int64
        Ground-truth face of each tracked vertex's closest point at frame 0.
    bary : (n, 3) float64
        Barycentric weights of that point on ``V_gt[F_gt[face]]``.
    """

    face: np.ndarray
    bary: np.ndarray

    def points(self, V_gt, F_gt) -> np.ndarray:
        """The bound points (n, 3) on the ground-truth mesh ``V_gt`` of some frame."""
        return np.einsum("ij,ijk->ik", self.bary, np.asarray(V_gt, dtype=np.float64)[np.asarray(F_gt)[self.face]])


def bind_to_surface(V_track0, V_gt0, F_gt) -> Binding:
    """Tie each tracked vertex at frame 0 to its closest ground-truth surface point.

    Parameters
    ----------
    V_track0 : (n, 3) float64
        Tracked mesh vertices at frame 0.
    V_gt0 : (n_gt, 3) float64
        Ground-truth vertices at frame 0.
    F_gt : (m_gt, 3) int32
        Ground-truth faces (constant over frames: the ground truth's vertices move, its
        triangles do not change).

    Returns
    -------
    Binding
    """
    q, f, b = closest_points_on_mesh(V_track0, V_gt0, F_gt)
    return Binding(face=f, bary=b)


def correspondence_drift(V_track_t, binding: Binding, V_gt_t, F_gt) -> np.ndarray:
    """Distance of each tracked vertex from the ground-truth point it was tied to at frame 0.

    The bound point moves with the ground truth (same face, same barycentric weights, the
    ground truth's vertices at frame ``t``). At frame 0 the drift is the vertex's distance to
    the ground-truth surface; a tracker whose vertices slide along the surface keeps a small
    surface distance but accumulates drift.

    Parameters
    ----------
    V_track_t : (n, 3) float64
        Tracked vertices at frame t (same vertex order as at frame 0).
    binding : Binding
        From :func:`bind_to_surface`.
    V_gt_t : (n_gt, 3) float64
        Ground-truth vertices at frame t.
    F_gt : (m_gt, 3) int32

    Returns
    -------
    (n,) float64
        Drift per tracked vertex, world units.
    """
    return row_norms(_drift_vectors(V_track_t, binding, V_gt_t, F_gt)[0])


def _drift_vectors(V_track_t, binding: Binding, V_gt_t, F_gt):
    """``q_v - b_v`` (n, 3), tracked vertex minus bound point, and the checked ``V_gt_t``,
    ``F_gt``; the inputs are checked as :func:`correspondence_drift` documents."""
    V_track_t = _as_V(V_track_t)
    V_gt_t, F_gt = _check_mesh(V_gt_t, F_gt, "ground truth")
    if len(V_track_t) != len(binding.face):
        raise MetricsError(f"tracked mesh has {len(V_track_t)} vertices but the binding was made "
                           f"for {len(binding.face)}")
    if len(binding.face) and binding.face.max() >= len(F_gt):
        raise MetricsError("binding refers to faces the ground-truth mesh does not have "
                           "(was it bound to another ground-truth topology?)")
    return V_track_t - binding.points(V_gt_t, F_gt), V_gt_t, F_gt


def drift_components(V_track_t, binding: Binding, V_gt_t, F_gt) -> tuple[np.ndarray, np.ndarray]:
    """The drift of :func:`correspondence_drift` split across and along the surface.

    The drift vector ``q_v - b_v`` (tracked vertex minus its bound ground-truth point) is
    split on the unit normal of the bound face at frame ``t``: its component along the normal
    is how far the vertex is off the surface there (at frame 0 this is all of the drift), the
    rest is how far it has slid along the surface from the point it was tied to. The two
    parts add in quadrature to the drift.

    Parameters
    ----------
    V_track_t, binding, V_gt_t, F_gt
        As :func:`correspondence_drift`.

    Returns
    -------
    across : (n,) float64
        ``|(q_v - b_v) . n|``, world units.
    along : (n,) float64
        The length of the rest, world units.
    """
    d, V_gt_t, F_gt = _drift_vectors(V_track_t, binding, V_gt_t, F_gt)
    tri = V_gt_t[F_gt[binding.face]]
    n = cross3(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    ln = row_norms(n)
    if np.any(ln == 0):
        raise MetricsError(f"{int(np.sum(ln == 0))} bound ground-truth faces are degenerate at "
                           "this frame (no normal to split the drift on)")
    n /= ln[:, None]
    dn = np.einsum("ij,ij->i", d, n)
    along = row_norms(d - dn[:, None] * n)
    return np.abs(dn), along


# ============================================================================================
# silhouettes
# ============================================================================================
def _mask_to_float(mask, camera: Camera) -> np.ndarray:
    m = np.asarray(mask)
    if m.ndim == 3 and m.shape[2] in (1, 3, 4):
        m = m[..., 0]
    if m.shape != (camera.height, camera.width):
        raise MetricsError(f"camera {camera.name!r}: mask is {m.shape[1::-1] if m.ndim == 2 else m.shape}, "
                           f"expected {camera.width}x{camera.height}")
    if m.dtype == bool:
        return m.astype(np.float64)
    if np.issubdtype(m.dtype, np.integer):
        mx = int(m.max()) if m.size else 0
        if mx <= 1:
            return m.astype(np.float64)
        return m.astype(np.float64) / float(np.iinfo(m.dtype).max)
    m = m.astype(np.float64)
    if m.size and (np.nanmin(m) < 0 or np.nanmax(m) > 1):
        raise MetricsError(f"camera {camera.name!r}: a float mask must lie in [0, 1], "
                           f"got [{np.nanmin(m)}, {np.nanmax(m)}]")
    return m


def silhouette_coverage(V, F, camera: Camera, supersample: int = 4,
                        cull_backfaces: bool = False) -> np.ndarray:
    """Fraction of each pixel's area covered by the projected mesh.

    The mesh silhouette is rasterised with the z-buffer renderer of :mod:`core.visibility` at
    ``supersample`` times the camera's resolution (a sub-pixel is covered when its centre is
    inside a projected triangle) and box-downsampled: pixel ``(x, y)`` of the camera image
    spans ``[x - 0.5, x + 0.5] x [y - 0.5, y + 0.5]``, which holds exactly the
    ``supersample**2`` sub-pixels ``(sx .. sx + s - 1, sy .. sy + s - 1)``, so the coverage
    is a multiple of ``1 / supersample**2``, with an error of at most about one sub-pixel row
    along the silhouette boundary.

    Parameters
    ----------
    V : (n, 3) float64
    F : (m, 3) int32
    camera : Camera
    supersample : int
        Sub-pixels per pixel along each axis (1: plain pixel-centre rasterisation).
    cull_backfaces : bool
        Passed to :func:`core.visibility.render` (same silhouette for a closed outward mesh,
        about twice as fast; wrong for open or inconsistently oriented meshes).

    Returns
    -------
    (H, W) float64
        Coverage in [0, 1].
    """
    s = int(supersample)
    if s < 1 or s != supersample:
        raise MetricsError(f"supersample must be a positive integer, got {supersample}")
    V, F = _check_mesh(V, F)
    depth = render(V, F, camera, scale=float(s), cull_backfaces=cull_backfaces, face_ids=False)[0]
    H, W = camera.height, camera.width
    if depth.shape != (H * s, W * s):            # image_size rounds; integer s is exact
        raise MetricsError(f"camera {camera.name!r}: supersampled render has shape {depth.shape}")
    cov = np.isfinite(depth).reshape(H, s, W, s).sum(axis=(1, 3))
    return cov / float(s * s)


def _soft_iou(cov, m) -> float:
    union = np.maximum(cov, m).sum()
    if union == 0:
        return float("nan")
    return float(np.minimum(cov, m).sum() / union)


def silhouette_iou(V, F, camera: Camera, mask, supersample: int = 4,
                   cull_backfaces: bool = False) -> float:
    """Intersection over union of the mesh's projected silhouette and a mask, with pixel coverage.

    ``IoU = sum(min(cov, m)) / sum(max(cov, m))`` over all pixels, where ``cov`` is the
    fractional coverage of :func:`silhouette_coverage` and ``m`` the mask as a fraction in
    [0, 1]. For binary ``cov`` and ``m`` this is the ordinary IoU of pixel sets; for fractional
    ones it is its standard fuzzy (Ruzicka) generalisation, and it is 1 exactly when ``m``
    equals the coverage.

    Parameters
    ----------
    V : (n, 3) float64
    F : (m, 3) int32
    camera : Camera
    mask : (H, W) or (H, W, C) array
        The camera's silhouette mask (only the first channel is used). ``bool``: as is;
        integers whose maximum is <= 1: taken as 0/1; other integers: divided by the dtype's
        maximum (255 for uint8, 65535 for uint16); floats: must lie in [0, 1].
    supersample : int
        See :func:`silhouette_coverage`.
    cull_backfaces : bool
        See :func:`silhouette_coverage`.

    Returns
    -------
    float
        IoU in [0, 1]; NaN when both the silhouette and the mask are empty.
    """
    if supersample == 1:
        binary = _binary_mask(mask, camera)
        if binary is not None:
            # pixel-centre coverage against a 0/1 mask: the sums of the general formula are
            # pixel counts, so counting the two sets gives the same float (at 1024x768 about
            # 12 ms less per camera than the float images of the general path)
            V, F = _check_mesh(V, F)
            cov = np.isfinite(render(V, F, camera, scale=1.0, cull_backfaces=cull_backfaces,
                                     face_ids=False)[0])
            union = np.count_nonzero(cov | binary)
            if union == 0:
                return float("nan")
            return float(np.float64(np.count_nonzero(cov & binary)) / np.float64(union))
    m = _mask_to_float(mask, camera)
    return _soft_iou(silhouette_coverage(V, F, camera, supersample, cull_backfaces), m)


def _binary_mask(mask, camera: Camera):
    """The mask as (H, W) bool when it holds only 0 and 1 (bool, or integers between 0 and
    1, which :func:`_mask_to_float` takes as they are), else None (a 0/255 or fractional
    mask, or the wrong size: the general path scales it or raises the error)."""
    m = np.asarray(mask)
    if m.ndim == 3 and m.shape[2] in (1, 3, 4):
        m = m[..., 0]
    if m.shape != (camera.height, camera.width):
        return None              # _mask_to_float raises the error
    if m.dtype == bool:
        return m
    if np.issubdtype(m.dtype, np.integer) and (not m.size or (int(m.min()) >= 0
                                                               and int(m.max()) <= 1)):
        return m != 0
    return None


def silhouette_ious(V, F, rig: Sequence[Camera], masks, supersample: int = 4,
                    cull_backfaces: bool = False) -> dict:
    """:func:`silhouette_iou` for every camera of a rig.

    Parameters
    ----------
    V, F : mesh
    rig : Rig or sequence of Camera
    masks : mapping camera name -> mask, or sequence of masks in rig order
    supersample, cull_backfaces : see :func:`silhouette_iou`

    Returns
    -------
    dict
        camera name -> IoU, in rig order.
    """
    cams = list(rig)
    if isinstance(masks, Mapping):
        missing = [c.name for c in cams if c.name not in masks]
        if missing:
            raise MetricsError(f"no mask for camera(s) {', '.join(missing)}")
        ms = [masks[c.name] for c in cams]
    else:
        ms = list(masks)
        if len(ms) != len(cams):
            raise MetricsError(f"{len(ms)} masks given for {len(cams)} cameras")
    return {c.name: silhouette_iou(V, F, c, m, supersample, cull_backfaces) for c, m in zip(cams, ms)}


# ============================================================================================
# texture error
# ============================================================================================
def _image_to_float(img, camera: Camera, what: str) -> np.ndarray:
    a = np.asarray(img)
    if a.ndim == 2:
        a = a[..., None]
    if a.ndim != 3 or a.shape[:2] != (camera.height, camera.width):
        raise MetricsError(f"camera {camera.name!r}: {what} image has shape {a.shape}, expected "
                           f"({camera.height}, {camera.width}, channels)")
    if a.dtype == np.uint8:
        return a.astype(np.float32)
    if np.issubdtype(a.dtype, np.floating):
        return (a * 255.0).astype(np.float32)
    raise MetricsError(f"camera {camera.name!r}: {what} image must be uint8 (0..255) or float "
                       f"in [0, 1], got dtype {a.dtype}")


def _pixel_surface_barycentrics(V, F, faces, uv, camera: Camera):
    """Barycentrics of the surface points seen through pixels ``uv`` on their faces ``faces``.

    The viewing ray through each pixel (distortion removed) is intersected with the plane of
    its face (Moller-Trumbore); this is perspective-correct. Weights are clipped to >= 0 and
    renormalised: pixels on a face's edge (the rasteriser widens edges by 1e-4 px, and fills
    distorted triangles linearly) can land a hair outside.
    """
    O = camera.center
    d = camera.ray_directions(uv)
    T = V[F[faces]]
    e1, e2 = T[:, 1] - T[:, 0], T[:, 2] - T[:, 0]
    p = cross3(d, e2)
    det = np.einsum("ij,ij->i", e1, p)
    det = np.where(np.abs(det) > 1e-300, det, 1e-300)
    tv = O - T[:, 0]
    b1 = np.einsum("ij,ij->i", tv, p) / det
    qv = cross3(tv, e1)
    b2 = np.einsum("ij,ij->i", d, qv) / det
    b = np.clip(np.stack([1.0 - b1 - b2, b1, b2], axis=1), 0.0, None)
    s = b.sum(axis=1, keepdims=True)
    return b / np.where(s > 0, s, 1.0)


def _bilinear(img, uv) -> np.ndarray:
    """Bilinear samples (N, C) of ``img`` (H, W, C) float32 at pixel coordinates ``uv`` (N, 2)."""
    import cv2

    n = len(uv)
    cols = 4096                                 # cv2.remap wants maps below 32767 per side
    rows = max(1, -(-n // cols))
    maps = np.zeros((2, rows * cols), dtype=np.float32)
    maps[:, :n] = uv.T
    out = cv2.remap(img, maps[0].reshape(rows, cols), maps[1].reshape(rows, cols),
                    cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return out.reshape(rows * cols, -1)[:n]


def texture_error(V_t, V_t1, F, rig: Sequence[Camera], images_t, images_t1, *,
                  blend: str = "best", tolerance: float = 0.5, min_cos: float = 0.0,
                  details: bool = False):
    """The paper's texture error: the mesh at t+1 textured with the images of t vs. the images of t+1.

    For every camera ``c`` and every pixel whose centre the mesh at t+1 covers (z-buffer,
    :func:`core.visibility.render` on ``V_t1``):

    1. the surface point seen there is located on its face by ray-plane intersection
       (perspective-correct barycentrics);
    2. the *same* surface point of the tracked mesh at t is taken: same face, same barycentric
       weights, vertex positions ``V_t`` (vertex i at t+1 corresponds to vertex i at t);
    3. that point is textured from the images of t. It is a candidate in camera ``c'`` when it
       is visible there at t: in front of the camera and inside the image, not occluded (its
       camera depth is at most the mesh-at-t depth map's value at the nearest pixel plus
       ``tolerance`` mean edge lengths plus one pixel's worth of depth), and its face at t
       faces the camera (cosine between face normal and the direction to the camera centre
       ``> min_cos``). ``blend="best"`` (default) samples the single best-facing candidate
       camera (largest cosine), which avoids the blur that averaging misregistered views would
       add; ``blend="mean"`` averages all candidates weighted by that cosine (grazing views,
       whose bilinear samples near the silhouette mix in background, count little). Colours
       are sampled bilinearly.
       Every camera of the rig is a candidate, ``c`` itself included.
    4. the squared difference with the photograph of t+1 at that pixel is accumulated per
       channel.

    Pixels whose point no camera sees at t are left out (counted in ``details``). The result is
    the mean over all counted pixels of all cameras and all channels, on 256 levels (0..255),
    the paper's "per-pixel mean squared texture error" (10.20 and 9.82 there).

    Parameters
    ----------
    V_t : (n, 3) float64
        Tracked vertices at frame t.
    V_t1 : (n, 3) float64
        Tracked vertices at frame t+1 (same topology ``F``).
    F : (m, 3) int32
    rig : Rig or sequence of Camera
    images_t, images_t1 : mapping camera name -> image
        ``(H, W, 3)`` (or ``(H, W)``) images of frames t and t+1 as captured (with the
        cameras' distortion). ``uint8`` (0..255) or float in [0, 1] (scaled by 255).
    blend : {"best", "mean"}
        How to texture from several cameras at t (see 3.).
    tolerance : float
        Occlusion tolerance at t in mean edge lengths.
    min_cos : float
        Back-facing threshold at t.
    details : bool
        Return a dict instead of the float.

    Returns
    -------
    float
        The MSE, or NaN when no pixel was counted; with ``details=True`` a dict with ``mse``,
        ``pixels`` (counted), ``unseen`` (covered pixels no camera saw at t) and
        ``per_camera`` (name -> (mse, pixels)).
    """
    if blend not in ("best", "mean"):
        raise MetricsError(f"blend must be 'best' or 'mean', got {blend!r}")
    V_t = _as_V(V_t)
    V_t1 = _as_V(V_t1)
    F = _as_F(F, len(V_t))
    if V_t.shape != V_t1.shape:
        raise MetricsError(f"meshes at t and t+1 have {len(V_t)} and {len(V_t1)} vertices; a "
                           "tracked mesh keeps its vertices")
    cams = list(rig)
    for what, imgs in (("frame t", images_t), ("frame t+1", images_t1)):
        missing = [c.name for c in cams if c.name not in imgs]
        if missing:
            raise MetricsError(f"no {what} image for camera(s) {', '.join(missing)}")
    src = [_image_to_float(images_t[c.name], c, "frame t") for c in cams]
    nch = {a.shape[2] for a in src}
    if len(nch) != 1:
        raise MetricsError(f"frame t images have different channel counts {sorted(nch)}")
    # visibility at t, once per camera
    E = edges(F)
    mel = float(row_norms(V_t[E[:, 1]] - V_t[E[:, 0]]).mean())
    depth_t = [render_depth(V_t, F, c) for c in cams]
    n_t = face_normals(V_t, F)
    total_se, total_n, unseen = 0.0, 0, 0
    per_camera = {}
    for c in cams:
        dst = _image_to_float(images_t1[c.name], c, "frame t+1")
        if dst.shape[2] != src[0].shape[2]:
            raise MetricsError(f"camera {c.name!r}: frame t+1 image has {dst.shape[2]} channels, "
                               f"frame t images {src[0].shape[2]}")
        ids = render(V_t1, F, c)[1]
        ys, xs = np.nonzero(ids >= 0)
        if xs.size == 0:
            per_camera[c.name] = (float("nan"), 0)
            continue
        faces = ids[ys, xs].astype(np.int64)
        uv = np.stack([xs, ys], axis=1).astype(np.float64)
        b = _pixel_surface_barycentrics(V_t1, F, faces, uv, c)
        Y = np.einsum("ij,ijk->ik", b, V_t[F[faces]])           # same surface point at t
        nrm = n_t[faces]
        N = len(Y)
        best_cos = np.full(N, -np.inf)
        acc = np.zeros((N, src[0].shape[2]))
        cnt = np.zeros(N)
        for j, cj in enumerate(cams):
            z = cj.depth(Y)
            uvj = project_points(Y, cj)
            with np.errstate(invalid="ignore"):
                inside = ((z > 0) & (uvj[:, 0] >= 0) & (uvj[:, 0] <= cj.width - 1)
                          & (uvj[:, 1] >= 0) & (uvj[:, 1] <= cj.height - 1))
            k = np.flatnonzero(inside)
            if k.size == 0:
                continue
            px = np.rint(uvj[k, 0]).astype(np.int64)
            py = np.rint(uvj[k, 1]).astype(np.int64)
            tol = tolerance * mel + z[k] / min(cj.fx, cj.fy)
            ok = z[k] <= depth_t[j][py, px] + tol
            to_cam = cj.center - Y[k]
            cos = np.einsum("ij,ij->i", nrm[k], to_cam) / row_norms(to_cam)
            ok &= cos > min_cos
            k, cos = k[ok], cos[ok]
            if k.size == 0:
                continue
            col = _bilinear(src[j], uvj[k])
            if blend == "best":
                better = cos > best_cos[k]
                kb = k[better]
                best_cos[kb] = cos[better]
                acc[kb] = col[better]
                cnt[kb] = 1.0
            else:
                acc[k] += cos[:, None] * col
                cnt[k] += cos
        seen = cnt > 0
        unseen += int(N - seen.sum())
        pred = acc[seen] / cnt[seen, None]
        obs = dst[ys[seen], xs[seen]].astype(np.float64)
        se = float(((pred - obs) ** 2).sum())
        npx = int(seen.sum())
        per_camera[c.name] = (se / (npx * pred.shape[1]) if npx else float("nan"), npx)
        total_se += se
        total_n += npx * pred.shape[1]
    mse = total_se / total_n if total_n else float("nan")
    if details:
        return dict(mse=mse, pixels=total_n // max(1, src[0].shape[2]), unseen=unseen,
                    per_camera=per_camera)
    return mse


# ============================================================================================
# mesh sanity
# ============================================================================================
def self_intersection_count(V, F) -> int:
    """Number of intersecting face pairs that share no vertex (:func:`core.mesh.self_intersections`)."""
    return self_intersections(V, F)


def topology_constant(faces_list: Iterable) -> bool:
    """True when every face array in ``faces_list`` is identical (same shape, same indices).

    A tracked mesh must keep its triangles over the whole sequence; a per-frame reconstruction
    (visual hull) generally does not. An empty or one-element list is constant.
    """
    it = iter(faces_list)
    try:
        F0 = np.asarray(next(it))
    except StopIteration:
        return True
    return all(np.array_equal(F0, np.asarray(Fi)) for Fi in it)


# ============================================================================================
# cost
# ============================================================================================
@dataclass
class Stopwatch:
    """Wall-clock time per named stage, accumulated over repeated entries.

    Examples
    --------
    >>> sw = Stopwatch()
    >>> with sw.stage("forces"):
    ...     pass
    >>> sw.count["forces"]
    1
    """

    total: dict = field(default_factory=dict)
    count: dict = field(default_factory=dict)

    @contextlib.contextmanager
    def stage(self, name: str):
        """Context manager adding the time spent inside it to stage ``name``."""
        t0 = time.perf_counter()
        try:
            yield self
        finally:
            dt = time.perf_counter() - t0
            self.total[name] = self.total.get(name, 0.0) + dt
            self.count[name] = self.count.get(name, 0) + 1

    __call__ = stage

    def mean(self, name: str) -> float:
        """Mean seconds per entry of stage ``name``."""
        return self.total[name] / self.count[name]

    def summary(self) -> dict:
        """name -> dict(total seconds, count, mean seconds), in first-entry order."""
        return {k: dict(total=v, count=self.count[k], mean=v / self.count[k]) for k, v in self.total.items()}


def stage_timer(name: str, stopwatch: Stopwatch):
    """``with stage_timer("hull", sw):`` -- the same as ``with sw.stage("hull"):``."""
    return stopwatch.stage(name)


def peak_memory_mb() -> float:
    """Peak resident memory of this process so far, in MiB (2**20 bytes).

    ``resource.getrusage(RUSAGE_SELF).ru_maxrss`` (KiB on Linux, bytes on macOS); elsewhere
    ``VmHWM`` of /proc/self/status, then the Windows process peak working set; NaN if none is
    available. (tracemalloc would see only Python allocations and slows everything down.)
    """
    try:
        import resource

        r = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        return r / 2 ** 20 if sys.platform == "darwin" else r / 1024.0
    except (ImportError, OSError, AttributeError):
        pass
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith("VmHWM:"):
                    return float(line.split()[1]) / 1024.0
    except OSError:
        pass
    try:                                            # Windows
        import ctypes
        from ctypes import wintypes

        class _PMC(ctypes.Structure):
            _fields_ = [("cb", wintypes.DWORD), ("PageFaultCount", wintypes.DWORD),
                        ("PeakWorkingSetSize", ctypes.c_size_t), ("WorkingSetSize", ctypes.c_size_t),
                        ("QuotaPeakPagedPoolUsage", ctypes.c_size_t), ("QuotaPagedPoolUsage", ctypes.c_size_t),
                        ("QuotaPeakNonPagedPoolUsage", ctypes.c_size_t),
                        ("QuotaNonPagedPoolUsage", ctypes.c_size_t), ("PagefileUsage", ctypes.c_size_t),
                        ("PeakPagefileUsage", ctypes.c_size_t)]

        pmc = _PMC()
        pmc.cb = ctypes.sizeof(_PMC)
        h = ctypes.windll.kernel32.GetCurrentProcess()
        if ctypes.windll.psapi.GetProcessMemoryInfo(h, ctypes.byref(pmc), pmc.cb):
            return pmc.PeakWorkingSetSize / 2 ** 20
    except Exception:       # noqa: BLE001 - any failure means "not available"
        pass
    return float("nan")
