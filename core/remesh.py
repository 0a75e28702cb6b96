"""Isotropic remeshing to near-uniform edge lengths (Botsch & Kobbelt 2004), vectorised.

The tracker's structural springs want even edges, so the visual hull's iso-surface (small,
uneven marching-tetrahedra triangles) is remeshed to a target edge length L:

1. split every edge longer than 4/3 L (all at once, red-green templates per face);
2. collapse edges shorter than 4/5 L into their midpoint;
3. flip edges to bring vertex valences towards 6;
4. tangential relaxation (uniform Laplacian, tangent component only);
5. project the vertices back onto the input surface (closest point on its triangles).

Choices the paper does not make, made here:

* **Batches, not a loop over edges.** Each step picks a set of operations that do not touch
  each other and applies them simultaneously; steps are repeated until nothing changes (or a
  round cap). Collapses are independent when neither endpoint of one lies in the closed
  one-ring of an endpoint of another (so their link conditions stay valid); flips are
  independent when they share no vertex. Shorter edges / larger valence gains go first.
* **Collapse checks**: the link condition (the endpoints share exactly two neighbours, which
  keeps the mesh manifold), both opposite vertices keep valence >= 3, no new edge longer than
  4/3 L, and no face folds (each moved face's normal stays within ~72 degrees of its old one).
* **Flip checks**: the new edge does not exist yet, the two new faces are not degenerate and
  do not fold against each other or against the old pair.
* **No intersecting faces from the projection.** Projecting onto the closest point can fold
  a sharp concave crease of the hull (where a leg meets the pelvis, say) so that two faces a
  ring apart cross: on an Intel Xeon the crossing-full capture's frame-0 hull came out with
  one such pair (on an AMD EPYC, none), and the tracker keeps a pair it starts with in every
  frame. After the last projection the vertices of any pair are backed off by halves towards
  their relaxed positions (which had no pair on the captures here), and smoothed if that is
  not enough (:func:`core.mesh.untangle`); the rest of the mesh keeps its
  projected positions. Only the last: the earlier projections' pairs are undone by the next
  iterations' relaxation anyway (on dome-lkB at 20,000 vertices they made 11, 7 and 3 pairs
  and the result had none), and repairing them too changed the result (the check of
  tools/check_visual_hull.py fell from 0.9601 to 0.9599 IoU in camera 0) and took 45 % longer.
  The price is one :func:`core.mesh.intersecting_pairs` (``return_stats`` reports a repair).
* **L from the target vertex count.** A closed mesh of genus g has F = 2 V - 4 + 4 g faces,
  so F ~ 2 V; equilateral faces of edge L have area sqrt(3)/4 L^2, hence
  A ~ 2 V sqrt(3)/4 L^2 and L = sqrt(2 A / (sqrt(3) V)). Because the result's edges are not
  all equal, L is then corrected after every iteration by sqrt(V_obtained / V_target).
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy.spatial import cKDTree

from .mesh import _stable_order, untangle
from .rowops import cross3, row_all, row_norms, scale_rows, unit_rows
from .threads import map_blocks, worker_count

__all__ = ["target_edge_length", "edge_length_cv", "isotropic_remesh", "closest_points_on_mesh"]


# -- small helpers ---------------------------------------------------------------------------
def _face_normals(V, F):
    return cross3(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])


def _vertex_normals(V, F):
    fn = _face_normals(V, F)
    idx = F.ravel()
    vn = np.stack([np.bincount(idx, weights=np.repeat(fn[:, j], 3), minlength=len(V))
                   for j in range(3)], axis=1)
    return unit_rows(vn)


def _edges(F, n: int | None = None):
    """Unique edges (ne, 2) (a < b), half-edge -> edge index (3m,), the two half-edges of
    every edge (ne, 2) (the mesh is closed and manifold, so there are exactly two), the edge
    keys ``a * n + b`` (sorted) and n."""
    n = int(F.max()) + 1 if n is None else int(n)
    F = F.astype(np.int64, copy=False)
    h0, h1 = F.ravel(), F[:, [1, 2, 0]].ravel()
    lo, hi = np.minimum(h0, h1), np.maximum(h0, h1)
    key = lo * n + hi
    # np.argsort(key, kind="stable") as two counting sorts (by the larger vertex, then
    # stably by the smaller: the same permutation; 2.5 against 5 ms at 120k half-edges)
    by_hi = _stable_order(hi, n)
    order = by_hi[_stable_order(lo[by_hi], n)]
    ks = key[order]
    if len(ks) % 2 or np.any(ks[0::2] != ks[1::2]) or np.any(ks[2::2] == ks[1:-1:2]):
        raise ValueError("remeshing needs a closed, manifold mesh (an edge is not shared by "
                         "exactly two faces)")
    uniq = ks[0::2]
    inv = np.empty(len(key), dtype=np.int64)
    inv[order] = np.arange(len(key)) // 2
    E = np.stack([uniq // n, uniq % n], axis=1)
    return E, inv, order.reshape(-1, 2), uniq, n


def _adjacency(E, n):
    A = sp.coo_matrix((np.ones(2 * len(E), dtype=np.int8),
                       (np.concatenate([E[:, 0], E[:, 1]]), np.concatenate([E[:, 1], E[:, 0]]))),
                      shape=(n, n)).tocsr()
    return A


def _compact(V, F):
    used = np.zeros(len(V), dtype=bool)
    used[F.ravel()] = True
    remap = np.cumsum(used) - 1
    return V[used], remap[F].astype(np.int64)


def target_edge_length(area: float, n_vertices: int) -> float:
    """Edge length of a closed equilateral mesh with ``n_vertices`` vertices over ``area``.

    ``L = sqrt(2 A / (sqrt(3) n))``, from F ~ 2 n faces of area sqrt(3)/4 L^2 each.
    """
    if n_vertices <= 0 or area <= 0:
        raise ValueError(f"need a positive area and vertex count, got {area}, {n_vertices}")
    return float(np.sqrt(2.0 * area / (np.sqrt(3.0) * n_vertices)))


def edge_length_cv(V, F) -> float:
    """Coefficient of variation (std / mean) of a mesh's edge lengths."""
    V = np.asarray(V, dtype=np.float64)
    F = np.asarray(F, dtype=np.int64)
    a, b = F.ravel(), np.roll(F, -1, axis=1).ravel()
    n = np.int64(len(V))
    key = np.unique(np.minimum(a, b) * n + np.maximum(a, b))   # each edge once (1-D, fast)
    L = row_norms(V[key // n] - V[key % n])
    return float(L.std() / L.mean())


# -- closest points --------------------------------------------------------------------------
def _closest_on_triangles(p, a, b, c):
    """Closest points on triangles (a, b, c) to points p, all (n, 3) (Ericson's regions)."""
    ab, ac, ap = b - a, c - a, p - a
    d1 = np.einsum("ij,ij->i", ab, ap)
    d2 = np.einsum("ij,ij->i", ac, ap)
    bp = p - b
    d3 = np.einsum("ij,ij->i", ab, bp)
    d4 = np.einsum("ij,ij->i", ac, bp)
    cp = p - c
    d5 = np.einsum("ij,ij->i", ab, cp)
    d6 = np.einsum("ij,ij->i", ac, cp)
    va = d3 * d6 - d5 * d4
    vb = d5 * d2 - d1 * d6
    vc = d1 * d4 - d3 * d2
    # the regions' points only where they apply, and a row's factor by columns
    # (core.rowops.scale_rows): the same values as the full-array broadcasts
    with np.errstate(divide="ignore", invalid="ignore"):
        den = va + vb + vc
        out = a + scale_rows(ab, vb / den) + scale_rows(ac, vc / den)
        m = (va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0)
        if m.any():
            w = (d4[m] - d3[m]) / ((d4[m] - d3[m]) + (d5[m] - d6[m]))
            out[m] = b[m] + scale_rows(c[m] - b[m], w)
        m = (vb <= 0) & (d2 >= 0) & (d6 <= 0)
        if m.any():
            out[m] = a[m] + scale_rows(ac[m], d2[m] / (d2[m] - d6[m]))
        m = (d6 >= 0) & (d5 <= d6)
        out[m] = c[m]
        m = (vc <= 0) & (d1 >= 0) & (d3 <= 0)
        if m.any():
            out[m] = a[m] + scale_rows(ab[m], d1[m] / (d1[m] - d3[m]))
        m = (d3 >= 0) & (d4 <= d3)
        out[m] = b[m]
        m = (d1 <= 0) & (d2 <= 0)
        out[m] = a[m]
    bad = ~row_all(np.isfinite(out))
    out[bad] = a[bad]
    return out


class _Surface:
    """The reference surface, for closest-point projection."""

    def __init__(self, V, F, k: int = 16):
        self.V, self.F = V, F
        self.tree = cKDTree(V[F].mean(1))
        self.k = min(int(k), len(F))

    def project(self, P, k: int | None = None):
        """The closest point to each point of ``P`` among its ``k`` nearest triangles (by
        centroid); the points in blocks on the thread pool (each point's answer is its own)."""
        k = self.k if k is None else min(int(k), len(self.F))
        _, idx = self.tree.query(P, k=k, workers=worker_count())
        idx = idx.reshape(len(P), -1)
        return np.concatenate(map_blocks(lambda a, b: self._closest(P[a:b], idx[a:b]),
                                         len(P), 4096))

    def _closest(self, P, idx):
        n, k = idx.shape
        tri = self.F[idx].reshape(-1, 3)                       # (n k, 3)
        rp = np.repeat(P, k, axis=0)
        q = _closest_on_triangles(rp, self.V[tri[:, 0]], self.V[tri[:, 1]], self.V[tri[:, 2]])
        d = row_norms(q - rp).reshape(n, k)
        return q.reshape(n, k, 3)[np.arange(n), d.argmin(1)]


def closest_points_on_mesh(P, V, F, k: int = 16) -> np.ndarray:
    """Closest points on a triangle mesh to query points.

    Parameters
    ----------
    P : (n, 3) array_like
        Query points.
    V : (nv, 3) array_like
    F : (m, 3) int array_like
    k : int
        Candidate triangles per point (those with the nearest centroids). Exact when the
        true closest triangle is among them, which holds for points near a mesh whose
        triangles are small compared with the distance between its sheets.

    Returns
    -------
    (n, 3) float64
    """
    return _Surface(np.asarray(V, dtype=np.float64), np.asarray(F, dtype=np.int64), k).project(
        np.asarray(P, dtype=np.float64).reshape(-1, 3))


# -- the four operations -----------------------------------------------------------------------
def _split_long(V, F, hi: float, max_rounds: int = 8):
    for _ in range(max_rounds):
        E, inv, _, _, _ = _edges(F)
        L = row_norms(V[E[:, 0]] - V[E[:, 1]])
        split = L > hi
        if not split.any():
            break
        mid_index = np.full(len(E), -1, dtype=np.int64)
        mid_index[split] = len(V) + np.arange(split.sum())
        V = np.concatenate([V, (V[E[split, 0]] + V[E[split, 1]]) / 2])
        M = mid_index[inv].reshape(-1, 3)             # midpoint of edge (k, k+1) of each face
        s = M >= 0
        ns = s.sum(1)
        out = [F[ns == 0]]
        # one split: rotate so the split edge is (a, b)
        f1 = np.nonzero(ns == 1)[0]
        if len(f1):
            k = s[f1].argmax(1)
            a, b, c = (F[f1, (k + j) % 3] for j in range(3))
            m = M[f1, k]
            out += [np.stack([a, m, c], 1), np.stack([m, b, c], 1)]
        # two splits: rotate so the unsplit edge is (c, a), splits on (a, b) and (b, c)
        f2 = np.nonzero(ns == 2)[0]
        if len(f2):
            k = (s[f2].argmin(1) + 1) % 3
            a, b, c = (F[f2, (k + j) % 3] for j in range(3))
            mab, mbc = M[f2, k], M[f2, (k + 1) % 3]
            out.append(np.stack([mab, b, mbc], 1))
            d1 = row_norms(V[a] - V[mbc])
            d2 = row_norms(V[mab] - V[c])
            use1 = d1 <= d2
            out.append(np.where(use1[:, None], np.stack([a, mab, mbc], 1), np.stack([a, mab, c], 1)))
            out.append(np.where(use1[:, None], np.stack([a, mbc, c], 1), np.stack([mab, mbc, c], 1)))
        f3 = np.nonzero(ns == 3)[0]
        if len(f3):
            v0, v1, v2 = F[f3, 0], F[f3, 1], F[f3, 2]
            m0, m1, m2 = M[f3, 0], M[f3, 1], M[f3, 2]
            out += [np.stack(t, 1) for t in ((v0, m0, m2), (v1, m1, m0), (v2, m2, m1), (m0, m1, m2))]
        F = np.concatenate(out).astype(np.int64)
    return V, F


def _ring_max(A, x, rows):
    """max of x over the closed one-ring of each of the vertices ``rows`` (sorted, unique),
    one value per row."""
    start = A.indptr[rows]
    count = A.indptr[rows + 1] - start
    out = x[rows]
    nz = count > 0
    if not nz.any():
        return out
    start, count = start[nz], count[nz]
    first = np.cumsum(count) - count              # where each row's ring starts below
    pos = np.arange(int(count.sum())) + np.repeat(start - first, count)
    red = np.maximum.reduceat(x[A.indices[pos]], first)
    out[nz] = np.maximum(out[nz], red)
    return out


def _independent(A, n, prio, ends, ring: bool):
    """A maximal set of operations, none touching another, preferring high ``prio``.

    ``ends`` lists each operation's vertices. Two operations conflict when they share a vertex
    or (``ring``) when a vertex of one lies in the one-ring of a vertex of the other.
    Repeats "take the local maxima, block their neighbourhoods" until nothing is left.
    """
    win = np.zeros(len(prio), dtype=bool)
    alive = np.ones(len(prio), dtype=bool)
    for _ in range(64):
        idx = np.nonzero(alive)[0]
        if len(idx) == 0:
            break
        m = np.full(n, -1.0)
        for v in ends:
            np.maximum.at(m, v[idx], prio[idx])
        if ring:
            # the ring maxima are read only at the live operations' vertices: computed there
            # alone (the same maxima; the rounds after the first have few operations left)
            at = np.unique(np.concatenate([v[idx] for v in ends]))
            m[at] = _ring_max(A, m, at)
        top = np.ones(len(idx), dtype=bool)
        for v in ends:
            top &= prio[idx] == m[v[idx]]
        new = idx[top]
        win[new] = True
        blocked = np.zeros(n, dtype=bool)
        for v in ends:
            blocked[v[new]] = True
        if ring:
            blocked = blocked | ((A @ blocked.astype(np.int8)) > 0)
        hit = np.zeros(len(idx), dtype=bool)
        for v in ends:
            hit |= blocked[v[idx]]
        alive[idx[hit]] = False
    return win


def _collapse_checks(V, F, A, VF, a, b, c, d, val, lo, hi, cos_fold):
    """Which collapses of edges (a, b) (opposite vertices c, d) into their midpoint are valid."""
    ok = np.asarray(A[a].multiply(A[b]).sum(1)).ravel() == 2          # link condition
    ok &= (val[c] > 3) & (val[d] > 3)
    p = (V[a] + V[b]) / 2
    # no new edge longer than hi
    R = (A[a] + A[b]).tocoo()
    w = R.col
    far = row_norms(p[R.row] - V[w])
    far[(w == a[R.row]) | (w == b[R.row])] = 0
    longest = np.zeros(len(a))
    np.maximum.at(longest, R.row, far)
    ok &= longest < hi
    # no folds: every moved face keeps its normal within acos(cos_fold)
    Q = (VF[a] + VF[b]).tocoo()
    moved = Q.data == 1                                             # faces with both vanish
    r, f = Q.row[moved], Q.col[moved]
    tri = F[f]
    P0 = V[tri]
    P1 = P0.copy()
    hit = (tri == a[r, None]) | (tri == b[r, None])
    P1[hit] = np.repeat(p[r], hit.sum(1), axis=0)
    n0 = cross3(P0[:, 1] - P0[:, 0], P0[:, 2] - P0[:, 0])
    n1 = cross3(P1[:, 1] - P1[:, 0], P1[:, 2] - P1[:, 0])
    tiny = 1e-12 * lo * lo
    a0 = row_norms(n0)
    a1 = row_norms(n1)
    # a degenerate old face has no normal: compare with the edge's (area-weighted) normal
    ref = unit_rows(n0)
    degenerate = a0 <= tiny
    if degenerate.any():
        fan = np.zeros((len(a), 3))
        for j in range(3):
            fan[:, j] = np.bincount(r, weights=n0[:, j], minlength=len(a))
        ref[degenerate] = unit_rows(fan)[r[degenerate]]
    bad = (np.einsum("ij,ij->i", unit_rows(n1), ref) < cos_fold) | (a1 <= tiny)
    badc = np.zeros(len(a), dtype=bool)
    np.logical_or.at(badc, r, bad)
    return ok & ~badc, p


def _collapse_short(V, F, lo: float, hi: float, max_rounds: int = 30, cos_fold: float = 0.3,
                    min_gain: float = 0.002):
    """Collapse edges shorter than ``lo``. Rounds: pick a maximal independent set of short
    edges (shortest first), check those, apply the valid ones; an edge that failed is not
    retried in this call. Stops when a round collapses less than ``min_gain`` of the vertices.
    Vertex ids stay fixed inside the call (dead vertices are dropped at the end)."""
    V = V.copy()
    failed = np.zeros(0, dtype=np.int64)
    n = len(V)
    for _ in range(max_rounds):
        E, inv, hp, keys, _ = _edges(F, n)
        L = row_norms(V[E[:, 0]] - V[E[:, 1]])
        cand = np.nonzero(L < lo)[0]
        if len(failed):
            cand = cand[~np.isin(keys[cand], failed)]
        if len(cand) == 0:
            break
        A = _adjacency(E, n)
        val = np.diff(A.indptr)
        prio = np.empty(len(cand))
        prio[np.argsort(L[cand], kind="stable")] = np.arange(len(cand), 0, -1)
        win = _independent(A, n, prio, [E[cand, 0], E[cand, 1]], ring=True)
        cand = cand[win]
        a, b = E[cand, 0], E[cand, 1]
        Fr = F.ravel()
        c = Fr[(hp[cand, 0] // 3) * 3 + (hp[cand, 0] % 3 + 2) % 3]
        d = Fr[(hp[cand, 1] // 3) * 3 + (hp[cand, 1] % 3 + 2) % 3]
        VF = sp.csr_matrix((np.ones(F.size, dtype=np.int8), (Fr, np.repeat(np.arange(len(F)), 3))),
                           shape=(n, len(F)))
        ok, p = _collapse_checks(V, F, A, VF, a, b, c, d, val, lo, hi, cos_fold)
        failed = np.union1d(failed, keys[cand[~ok]])
        a, b, p = a[ok], b[ok], p[ok]
        if len(a) == 0:
            continue
        remap = np.arange(n)
        remap[b] = a
        V[a] = p
        F = remap[F]
        F = F[(F[:, 0] != F[:, 1]) & (F[:, 1] != F[:, 2]) & (F[:, 2] != F[:, 0])]
        if len(a) < min_gain * n:
            break
    return _compact(V, F)


def _flip_valence(V, F, max_rounds: int = 10, target: int = 6, min_gain: float = 0.001):
    for _ in range(max_rounds):
        E, inv, hp, keys, n = _edges(F)
        val = np.bincount(E.ravel(), minlength=n)
        h1, h2 = hp[:, 0], hp[:, 1]
        Fr = F.ravel()
        a = Fr[h1]
        b = Fr[(h1 // 3) * 3 + (h1 % 3 + 1) % 3]
        c = Fr[(h1 // 3) * 3 + (h1 % 3 + 2) % 3]
        d = Fr[(h2 // 3) * 3 + (h2 % 3 + 2) % 3]
        before = np.abs(val[a] - target) + np.abs(val[b] - target) + np.abs(val[c] - target) \
            + np.abs(val[d] - target)
        after = np.abs(val[a] - 1 - target) + np.abs(val[b] - 1 - target) \
            + np.abs(val[c] + 1 - target) + np.abs(val[d] + 1 - target)
        ok = (after < before) & (val[a] > 3) & (val[b] > 3) & (c != d)
        cd = np.minimum(c, d) * n + np.maximum(c, d)
        pos = np.clip(np.searchsorted(keys, cd), 0, len(keys) - 1)
        ok &= keys[pos] != cd
        idx = np.nonzero(ok)[0]
        if len(idx) == 0:
            break
        a, b, c, d = a[idx], b[idx], c[idx], d[idx]
        n_old1 = unit_rows(cross3(V[b] - V[a], V[c] - V[a]))
        n_old2 = unit_rows(cross3(V[a] - V[b], V[d] - V[b]))
        g1 = cross3(V[d] - V[a], V[c] - V[a])
        g2 = cross3(V[b] - V[d], V[c] - V[d])
        n1, n2 = unit_rows(g1), unit_rows(g2)
        s = unit_rows(n_old1 + n_old2)
        geo = (np.einsum("ij,ij->i", n1, n2) > 0.5) & (np.einsum("ij,ij->i", n1, s) > 0.5) \
            & (np.einsum("ij,ij->i", n2, s) > 0.5)
        geo &= np.einsum("ij,ij->i", n1, n2) >= np.einsum("ij,ij->i", n_old1, n_old2) - 0.2
        idx, a, b, c, d = idx[geo], a[geo], b[geo], c[geo], d[geo]
        if len(idx) == 0:
            break
        gain = (before - after)[idx].astype(np.float64)
        prio = gain * len(idx) + np.random.default_rng(len(idx)).permutation(len(idx))
        win = _independent(None, n, prio, [a, b, c, d], ring=False)
        e = idx[win]
        a, b, c, d = a[win], b[win], c[win], d[win]
        F = F.copy()
        F[hp[e, 0] // 3] = np.stack([a, d, c], 1)
        F[hp[e, 1] // 3] = np.stack([d, b, c], 1)
        if len(e) < min_gain * len(E):
            break
    return F


def _relax(V, F, lam: float = 0.5):
    E, _, _, _, n = _edges(F)
    A = _adjacency(E, n).astype(np.float64)
    deg = np.asarray(A.sum(1)).ravel()
    centroid = (A @ V) / deg[:, None]
    nv = _vertex_normals(V, F)
    move = lam * (centroid - V)
    move -= np.einsum("ij,ij->i", move, nv)[:, None] * nv
    return V + move


# -- driver ----------------------------------------------------------------------------------
def isotropic_remesh(V, F, target_vertices: int | None = None, edge_length: float | None = None,
                     iterations: int = 5, project: bool = True, untangle_pairs: bool = True,
                     return_stats: bool = False):
    """Remesh a closed manifold triangle mesh to near-uniform edges.

    Parameters
    ----------
    V : (n, 3) array_like
    F : (m, 3) int array_like
        Closed, manifold, consistently oriented (several components are fine).
    target_vertices : int, optional
        Wanted vertex count; sets the edge length (see the module notes) and re-adjusts it
        after every iteration. Give this or ``edge_length``.
    edge_length : float, optional
        Target edge length L in world units (kept fixed).
    iterations : int
        Split / collapse / flip / relax / project rounds. With ``target_vertices``, up to 3
        more are run when the count is off by more than 5%.
    project : bool
        Project vertices back onto the input surface after each relaxation.
    untangle_pairs : bool
        After the last projection, remove any intersecting face pair it made with
        :func:`core.mesh.untangle`, backing the pair's vertices off towards their relaxed,
        unprojected positions (see the module notes).
    return_stats : bool
        Also return a dict: ``edge_length``, ``cv_before``, ``cv_after``, ``vertices``,
        ``iterations`` and ``untangled`` (one entry per last-iteration projection that made
        intersecting pairs: the iteration and :func:`core.mesh.untangle`'s counts; an extra
        iteration run for the vertex count is a last one too).

    Returns
    -------
    V : (k, 3) float64
    F : (l, 3) int32
        Closed, manifold, same orientation as the input.
    stats : dict, only with ``return_stats``
    """
    V = np.asarray(V, dtype=np.float64)
    F = np.asarray(F, dtype=np.int64)
    if V.ndim != 2 or V.shape[1] != 3 or F.ndim != 2 or F.shape[1] != 3 or len(F) == 0:
        raise ValueError(f"need V (n, 3) and F (m, 3), got {V.shape} and {F.shape}")
    V, F = _compact(V, F)
    cv0 = edge_length_cv(V, F)
    area = 0.5 * row_norms(_face_normals(V, F)).sum()
    if target_vertices is not None:
        if int(target_vertices) < 8:
            raise ValueError(f"target_vertices must be at least 8, got {target_vertices}")
        L = target_edge_length(area, int(target_vertices))
    elif edge_length is not None:
        L = float(edge_length)
        if not L > 0:
            raise ValueError(f"edge_length must be positive, got {edge_length}")
    else:
        raise ValueError("give target_vertices or edge_length")
    surface = _Surface(V, F) if project else None
    total = int(iterations)
    it = 0
    untangled = []
    while it < total:
        L_used = L
        V, F = _split_long(V, F, 4.0 / 3.0 * L)
        V, F = _collapse_short(V, F, 0.8 * L, 4.0 / 3.0 * L)
        F = _flip_valence(V, F)
        V = _relax(V, F)
        it += 1
        if surface is not None:
            # 8 candidate triangles per vertex while iterating, 16 for the final positions.
            V_relaxed = V
            last = it >= total
            V = surface.project(V, k=None if last else 8)
            if untangle_pairs and last:
                V, u = untangle(V, F, V_safe=V_relaxed, return_stats=True)
                if u["pairs_before"]:
                    untangled.append({"iteration": it, **u})
        if target_vertices is not None:
            ratio = len(V) / int(target_vertices)
            L *= np.sqrt(ratio)
            if it == total and abs(ratio - 1) > 0.05 and total < int(iterations) + 3:
                total += 1
    stats = {"edge_length": L_used, "cv_before": cv0, "cv_after": edge_length_cv(V, F),
             "vertices": len(V), "iterations": it, "untangled": untangled}
    out = (V, F.astype(np.int32))
    return (*out, stats) if return_stats else out
