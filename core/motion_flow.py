"""Motion flow for the drift force F_d: point-set registration mesh(t) -> visual hull(t+1).

The paper (Sec. 2.2, Eq. 7) estimates a set of lines ``L = {l_i}``, ``l_i`` starting at the
i-th vertex of the mesh at ``t``, by registering the vertex set of the mesh at ``t`` to the
visual hull at ``t+1`` with Burr's dynamic model (D. J. Burr, "A dynamic model for image
registration", CGIP 15, 1981). This module implements that model so that it scales to tens of
thousands of points without any dense ``N x M`` matrix.

Burr's dynamic model, as implemented here
-----------------------------------------
The moving set ``X`` (N points) carries a displacement field ``d`` (N, 3), initially 0. Each
iteration ``k``, with a Gaussian neighbourhood width ``sigma_k`` that shrinks geometrically
from ``sigma_start`` to ``sigma_end`` (Burr's schedule of shrinking neighbourhoods, i.e.
increasing stiffness):

1. **Forces in both directions.** Every moved point ``x_i + d_i`` is pulled towards its
   nearest neighbour in ``Y`` (forward) and every target point ``y_j`` pulls its nearest moved
   point (backward; this is what pulls the mesh into tips of limbs and concavities the
   forward forces never reach). Nearest neighbours come from ``cKDTree``. Each match gets a
   Gaussian robustness weight ``exp(-f^2 / (2 (tau sigma_k)^2))``; backward weights are scaled
   so both directions carry the same total weight whatever ``N`` and ``M`` are.
2. **Gaussian-weighted neighbourhood averaging.** Departing from Burr's plain average of
   force vectors, each match is used as a *point-to-plane* constraint ``n . u = n . (y - x)``
   (``n`` the PCA normal of ``Y`` at the match), and around every point the Gaussian-weighted
   least-squares increment is solved (Levenberg-Marquardt damped). A plain average of
   nearest-neighbour vectors only sees the normal component of the motion and recovers
   tangential motion (rotation!) very slowly; the least-squares solve uses the whole
   neighbourhood's geometry. At coarse scales (``sigma >= rigid_sigma``) the local model is a
   rigid increment (translation + linearised rotation, 6x6 equations), finer it is a
   translation (3x3). The Gaussian averaging of the equations is heat diffusion on a sparse
   graph: ``m_k = (sigma_k / sigma_step)^2`` steps of a row-normalised Gaussian averaging over
   graph neighbours (a random walk's variance adds up; ``sigma_step`` is measured from the
   stencil). The graph is the mesh's edge graph when ``faces`` are given -- two limbs that
   touch in space but not on the mesh then do not share their motion -- or else the
   symmetrised kNN graph. Because the fit is linear in the equations, the 6x6 equations around
   every point follow from smoothing per-point quantities (see :func:`_solve_rigid`).
3. ``d += increment``.

**Scaling.** Coarse iterations carry their equations on nested random subsamples of ``X``
(``4^-j`` of the points, spacing ``~2^j`` spacings below ``sigma / 2``) and interpolate the
increment to every point; only the last few iterations touch every point. Every step is a
kd-tree query, a sparse mat-vec or a batched 3x3/6x6 solve: no ``N x M`` (or ``N x N``) dense
matrix exists, memory is ``O(N + M)``.

All lengths are in units of the sampling ``spacing`` of ``X`` (the median nearest-neighbour
distance, about the mean edge length of a mesh), so the defaults do not depend on the
calibration's world units.

Why not coherent point drift? CPD is the probabilistic cousin (soft Gaussian correspondences,
Gaussian-regularised field) but needs ``N x M`` responsibilities, or a fast Gauss transform
plus a low-rank kernel, to scale. The nearest-neighbour version here is exact in what it
computes and has no dense matrix.

**Support** (the project's addition; the paper registers every vertex). A vertex of the mesh
at ``t`` that lies in a concavity of the visual hull of ``t`` (the inner side of a sleeve, the
crotch, an armpit) is not on the hull, and the hull of ``t+1`` holds no point that corresponds
to it: its nearest hull points are on the surface that bridges the concavity, and pulling it
there is what makes the mesh lag (a sleeve's inner side dragged onto the hull) or web (the
crotch). :func:`hull_support` marks the vertices inside the hull of ``t`` and farther than a
tolerance from its surface (a vertex outside the hull contradicts a silhouette and keeps its
matches, which pull it back); with ``support`` given, the forward matches of unsupported points and the backward
matches that land on them get no weight, so their motion comes from their supported
neighbours through the neighbourhood averaging (at coarse scales the rigid fits, at fine
scales the mesh's edge graph). BENCHMARKS.md ("Motion flow", per capture) measures the flow's
error against the ground truth's motion per body part with and without it.

Tried and not adopted (ad hoc, at commit a4a5998, full-size captures). Scored per frame on
the same tracked meshes of ``t`` (the tracker's defaults), the flow's mean tangential error
against the ground truth's motion (% of the height, mean over the frames) fell when the
registered points were the nearest points of the hull of ``t`` to the vertices (hull to hull,
like with like, the vertices then moved by the hull's motion): crossing's legs 0.51 -> 0.44,
its pelvis 0.26 -> 0.24, kimono's sleeves 0.73 -> 0.57; and further when the registration
started from the mesh's last velocity ``q^t - q^{t-1}`` instead of zero: legs 0.40, pelvis
0.16. Yet tracked with them (the worst frame's mean drift; 1.35 and 1.14 % with this
module as it is), hull to hull gave 1.20 % on crossing-full (within that capture's noise)
and 1.26 % on kimono-full (worse), both together 1.82 and 1.22 %, and both with a drift dead
zone of 1.5 instead of 3 edge lengths 1.86 and 1.21 %. A flow that is better frame by
frame given the same mesh is not better inside the loop, where each frame's flow starts from
the mesh the last ones left (the velocity repeats their errors). Registering onto a flow
hull of 128 voxels instead of 64 left the error as it was (legs 0.52).

Limits (measured in ``tests/test_motion_flow.py``): tangential motion is only observable
where the surface has shape features at the scale of the motion; on a featureless patch it
comes from the coarser scales (rigid / smooth extrapolation), so expect end-point errors of
~10-25 % of the motion on smooth test shapes while the ends lie on the target surface to a
fraction of the spacing.
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.spatial import cKDTree

from .rowops import cross3, row_norms

__all__ = ["motion_flow", "hull_support", "point_spacing", "point_normals", "FlowTarget",
           "flow_target", "MotionFlowError"]


class MotionFlowError(ValueError):
    """Bad input to the motion-flow registration."""


def _as_points(P, name):
    P = np.asarray(P, dtype=np.float64)
    if P.ndim != 2 or P.shape[1] != 3:
        raise MotionFlowError(f"{name} must be an (n, 3) array of points, got shape {P.shape}")
    if len(P) < 2:
        raise MotionFlowError(f"{name} needs at least 2 points, got {len(P)}")
    if not np.all(np.isfinite(P)):
        raise MotionFlowError(f"{name} holds non-finite coordinates")
    return P


def _query(tree, pts, k=1):
    """cKDTree query; threads only for big batches (thread start-up costs ~ms)."""
    return tree.query(pts, k=k, workers=-1 if len(pts) > 20000 else 1)


def point_spacing(X, tree: cKDTree | None = None) -> float:
    """Median nearest-neighbour distance of a point set.

    Parameters
    ----------
    X : (n, 3) float array
    tree : cKDTree, optional
        A tree built on ``X`` (saves rebuilding it).

    Returns
    -------
    float
        In the units of ``X``. For a mesh's vertices it is close to the mean edge length
        (a little below it).
    """
    X = _as_points(X, "X")
    tree = cKDTree(X) if tree is None else tree
    d, _ = _query(tree, X, k=2)
    h = float(np.median(d[:, 1]))
    if not h > 0:
        # many coincident points: fall back to the mean of the non-zero distances
        nz = d[:, 1][d[:, 1] > 0]
        if nz.size == 0:
            raise MotionFlowError("all points of X coincide; the spacing is 0")
        h = float(nz.mean())
    return h


def _smoothing_operator(X, faces, smooth_k, spacing, tree):
    """Row-stochastic Gaussian averaging ``P`` on a sparse graph of ``X`` (self included),
    and the per-step standard deviation ``sigma_step`` of the random walk it defines."""
    n = len(X)
    if faces is not None:
        F = np.asarray(faces)
        if F.ndim != 2 or F.shape[1] != 3 or not np.issubdtype(F.dtype, np.integer):
            raise MotionFlowError(f"faces must be an (m, 3) integer array, got {F.shape} {F.dtype}")
        if F.size and (F.min() < 0 or F.max() >= n):
            raise MotionFlowError(f"face indices must lie in [0, {n}), got [{F.min()}, {F.max()}]")
        i = np.concatenate([F[:, 0], F[:, 1], F[:, 2]]).astype(np.int64)
        j = np.concatenate([F[:, 1], F[:, 2], F[:, 0]]).astype(np.int64)
    else:
        k = int(min(smooth_k, n - 1))
        _, nb = _query(tree, X, k=k + 1)
        i = np.repeat(np.arange(n), k)
        j = nb[:, 1:].ravel()
        keep = j < n
        i, j = i[keep], j[keep]
    i, j = np.concatenate([i, j]), np.concatenate([j, i])           # symmetrise
    key = np.unique(np.minimum(i, j) * n + np.maximum(i, j))
    a, b = key // n, key % n
    a, b = a[a != b], b[a != b]
    r2 = np.einsum("ij,ij->i", X[a] - X[b], X[a] - X[b])
    w = np.exp(-r2 / (2.0 * spacing ** 2))
    rows = np.concatenate([a, b, np.arange(n)])
    cols = np.concatenate([b, a, np.arange(n)])
    vals = np.concatenate([w, w, np.ones(n)])
    W = sp.csr_matrix((vals, (rows, cols)), shape=(n, n))
    deg = np.asarray(W.sum(axis=1)).ravel()
    P = sp.diags(1.0 / deg) @ W
    P = P.tocsr()
    # variance of one step, per tangent axis of a 2D surface: E|dx|^2 / 2
    pr2 = np.concatenate([r2, r2, np.zeros(n)])
    var = np.bincount(rows, weights=vals * pr2, minlength=n) / deg
    sigma_step = float(np.sqrt(max(np.mean(var) / 2.0, 1e-12)))
    return P.astype(np.float32), sigma_step


def point_normals(P, k: int = 12, tree: cKDTree | None = None) -> np.ndarray:
    """Unoriented unit normals of a sampled surface by PCA of each point's ``k`` nearest
    neighbours (the eigenvector of the smallest eigenvalue of their covariance).

    Parameters
    ----------
    P : (n, 3) float array
    k : int
        Neighbourhood size (default 12).

    Returns
    -------
    (n, 3) float64
        Unit vectors; the sign is arbitrary (only ``n n^T`` is used here).
    """
    P = _as_points(P, "P")
    tree = cKDTree(P) if tree is None else tree
    k = int(min(max(3, k), len(P)))
    _, nb = _query(tree, P, k=k)
    Q = P[nb] - P[nb].mean(axis=1, keepdims=True)
    C = np.einsum("nki,nkj->nij", Q, Q)
    _, vec = np.linalg.eigh(C)
    return vec[:, :, 0]


@dataclass(frozen=True)
class FlowTarget:
    """The points a motion flow registers onto, with what the registration computes from
    them alone: their k-d tree and :func:`point_normals`. Made by :func:`flow_target` and
    passed to :func:`motion_flow` as ``Y``, so that it can be built ahead (the tracker builds
    the target of ``t+1`` while reading that frame, beside the deformation of ``t``)."""

    points: np.ndarray       # (M, 3) float64
    tree: cKDTree
    normals: np.ndarray      # (M, 3) float64, unoriented


def flow_target(Y) -> FlowTarget:
    """:class:`FlowTarget` of the points ``Y`` (M, 3): the same tree and normals as
    :func:`motion_flow` builds from an array."""
    Y = _as_points(Y, "Y")
    tree = cKDTree(Y)
    return FlowTarget(Y, tree, point_normals(Y, tree=tree))


_IU6 = np.triu_indices(6)


def _matches(Xs, Xc, owner, Y, NY, tree_y, iy, tau_s, support=None, support_s=None):
    """Bidirectional nearest-neighbour matches as point-to-plane constraints.

    Forward: every point of ``Xs`` (the current positions of the points that carry the
    equations) to its nearest point of the full ``Y``. Backward: every point of ``Y[iy]`` to
    its nearest point of the full current mesh ``Xc``, credited to that point's ``owner``
    (the index of the nearest carrier; identity at full resolution). Matching sparse samples
    with sparse samples would bias every match outwards by the curvature, so both directions
    match against a full set.

    Returns the constraint positions (p, 3), target normals (p, 3), residuals
    ``n . (y - x)`` (p,), Gaussian weights (p,), owners (p,), and the mean forward distance.
    """
    inv = 1.0 / (2.0 * tau_s ** 2)
    df, jf = _query(tree_y, Xs, k=1)
    nf = NY[jf]
    rf = np.einsum("ij,ij->i", nf, Y[jf] - Xs)
    Ys = Y if iy is None else Y[iy]
    Ns = NY if iy is None else NY[iy]
    tree_c = cKDTree(Xc, balanced_tree=False, compact_nodes=False)
    db, ib = _query(tree_c, Ys, k=1)
    pb = Xc[ib]
    rb = np.einsum("ij,ij->i", Ns, Ys - pb)
    g_f = np.exp(-df ** 2 * inv)
    g_b = (len(Xs) / len(Ys)) * np.exp(-db ** 2 * inv)
    if support is not None:
        g_f = g_f * support_s
        g_b = g_b * support[ib]
    return (np.vstack([Xs, pb]), np.vstack([nf, Ns]), np.concatenate([rf, rb]),
            np.concatenate([g_f, g_b]), np.concatenate([np.arange(len(Xs)), owner[ib]]),
            float(df.mean()))


def _accumulate(J, r, g, owner, n):
    """Per carrier: the upper triangle of ``sum g J J^T``, ``sum g r J`` and ``sum g``."""
    q = J.shape[1]
    iu = np.triu_indices(q)
    A = np.empty((n, len(iu[0]) + q + 1), dtype=np.float64)
    for c, (i, j) in enumerate(zip(*iu)):
        A[:, c] = np.bincount(owner, weights=g * J[:, i] * J[:, j], minlength=n)
    o = len(iu[0])
    for i in range(q):
        A[:, o + i] = np.bincount(owner, weights=g * r * J[:, i], minlength=n)
    A[:, -1] = np.bincount(owner, weights=g, minlength=n)
    return A


def _solve_translation(A, damping):
    """Per point: ``u = (H + damping * tr(H)/3 * I)^-1 b`` from the smoothed channels of
    :func:`_accumulate` (q = 3)."""
    n = len(A)
    iu = np.triu_indices(3)
    H = np.empty((n, 3, 3))
    H[:, iu[0], iu[1]] = A[:, :6]
    H[:, iu[1], iu[0]] = A[:, :6]
    tr = np.trace(H, axis1=1, axis2=2)
    ok = tr > 1e-12 * max(float(tr.max()), 1e-300)
    u = np.zeros((n, 3))
    if np.any(ok):
        Hk = H[ok] + (damping * tr[ok] / 3.0)[:, None, None] * np.eye(3)
        u[ok] = np.linalg.solve(Hk, A[ok, 6:9, None])[:, :, 0]
    return u


def _diffuse(P, A, steps):
    A = A.astype(np.float32)
    for _ in range(int(steps)):
        A = P @ A
    return A.astype(np.float64)


_IU6 = np.triu_indices(6)


def _solve_rigid(A, Xc, damping):
    """Per point ``x_i``: solve the damped 6x6 normal equations of the local rigid increment
    and return its translation ``t`` (the increment at ``x_i`` itself)."""
    n = len(A)
    H0 = np.zeros((n, 6, 6))
    H0[:, _IU6[0], _IU6[1]] = A[:, :21]
    H0[:, _IU6[1], _IU6[0]] = A[:, :21]
    M = np.zeros((n, 6, 6))
    M[:, [0, 1, 2, 3, 4, 5], [0, 1, 2, 3, 4, 5]] = 1.0
    x, y, z = Xc[:, 0], Xc[:, 1], Xc[:, 2]
    # -[x]_x in the lower-left block
    M[:, 3, 1], M[:, 3, 2] = z, -y
    M[:, 4, 0], M[:, 4, 2] = -z, x
    M[:, 5, 0], M[:, 5, 1] = y, -x
    H = M @ H0 @ np.transpose(M, (0, 2, 1))
    b = (M @ A[:, 21:27, None])[:, :, 0]
    tt = np.trace(H[:, :3, :3], axis1=1, axis2=2)
    tr = np.trace(H[:, 3:, 3:], axis1=1, axis2=2)
    ok = tt > 1e-12 * max(float(tt.max()), 1e-300)
    u = np.zeros((n, 3))
    if np.any(ok):
        D = np.zeros((int(ok.sum()), 6, 6))
        idx = np.arange(3)
        D[:, idx, idx] = (damping * tt[ok] / 3.0)[:, None]
        D[:, idx + 3, idx + 3] = (damping * tr[ok] / 3.0 + 1e-12 * tt[ok])[:, None]
        u[ok] = np.linalg.solve(H[ok] + D, b[ok, :, None])[:, :3, 0]
    return u


def motion_flow(X, Y, faces=None, *, iterations: int = 16, sigma_start: float | None = None,
                sigma_end: float = 1.5, rigid_sigma: float = 16.0, coarse_sigma: float = 4.0,
                tau: float = 3.0, damping: float = 0.05, damping_fine: float = 0.3, smooth_k: int = 8,
                spacing: float | None = None, seed: int = 0, callback=None, support=None):
    """Register the mesh vertices at ``t`` to the visual-hull vertices at ``t+1`` (Eq. 7).

    Burr's dynamic model (see the module docstring): bidirectional nearest-neighbour forces,
    Gaussian-weighted neighbourhood averaging, shrinking neighbourhood over the iterations,
    here with point-to-plane forces solved per neighbourhood (locally rigid at coarse scales).
    No dense ``N x M`` matrix is formed.

    Parameters
    ----------
    X : (N, 3) float array
        Vertex positions of the mesh at ``t`` (world units).
    Y : (M, 3) float array or FlowTarget
        Vertex positions of the visual hull at ``t+1`` (same units). Need not correspond to
        ``X`` point by point, nor have the same count. A :class:`FlowTarget` of them
        (:func:`flow_target`) gives the same result.
    faces : (m, 3) int array, optional
        Faces of the mesh at ``t``. When given, the fine-scale smoothing follows the mesh's
        edge graph (surface neighbourhoods: limbs touching in space but not on the mesh do not
        share motion); otherwise the k-nearest-neighbour graph of ``X``.
    iterations : int
        Number of iterations (default 16; 24 gains < 1 % of accuracy in the tests).
    sigma_start, sigma_end : float
        Gaussian neighbourhood width of the first and last iteration, in units of
        ``spacing``; geometric in between. ``sigma_start`` defaults to a quarter of the
        diagonal of ``X``'s bounding box (the first iterations move the subject almost as a
        whole, so motions of several percent of its size are caught); ``sigma_end`` to 1.5
        (the last iterations fit detail at the vertex scale while still averaging the
        sampling noise of nearest-neighbour matches over ~10 vertices).
    rigid_sigma : float
        Iterations with ``sigma >= rigid_sigma`` (units of ``spacing``; default 16) fit a
        locally *rigid* increment (translation + small rotation) per neighbourhood, finer ones
        a translation. A Gaussian-smoothed translation field cannot represent a rotation
        whose tangential part is invisible to point-to-plane matches; the rigid model can.
    coarse_sigma : float
        Iterations with ``sigma >= coarse_sigma`` (default 4) carry their equations on a
        nested random subsample of ``X`` (``4^-j`` of the points, spacing about ``2^j``
        spacings, ``j`` the largest with ``2^j <= sigma / 2``; at least 300 points), match
        against a subsample of ``Y`` of the same fraction, smooth on the subsample's kNN graph
        and interpolate the increment to every point (Gaussian over the 4 nearest carriers);
        finer iterations use every point.
    tau : float
        Robustness width: a match at distance ``f`` gets weight ``exp(-f^2 / (2 (tau sigma)^2))``
        (default 3).
    damping : float
        Levenberg-Marquardt damping of the per-neighbourhood rigid solves (the coarse
        iterations; the fine ones use ``damping_fine``), relative to the mean eigenvalue
        (default 0.05): where the surface does not constrain a direction (flat patch,
        tangential motion) the increment in it shrinks to 0 instead of blowing up. Larger
        values trade recovered tangential motion for less guessing along weakly constrained
        directions (a limb's axis): on the bumpy ellipsoid of tests/test_motion_flow.py, 0.5
        recovers clearly less of a 6-degree rotation than 0.05 (asserted there). The tracker
        passes its ``flow_damping``, 0.5, which tracked the benchmarked captures better
        (BENCHMARKS.md, "Whole-capture variants").
    smooth_k : int
        Neighbours per point of the kNN smoothing graphs (default 8).
    spacing : float, optional
        The length unit of the ``sigma`` parameters in world units; default
        :func:`point_spacing` of ``X``.
    seed : int
        Seed of the coarse iterations' subsampling (results are deterministic for a seed).
    callback : callable, optional
        Called as ``callback(k, ends)`` after iteration ``k`` (diagnostics, tests).
    support : (N,) float array, optional
        Per-point weight in [0, 1] of the point's own matches (:func:`hull_support`): the
        forward match of point ``i`` and every backward match landing on it are scaled by
        ``support[i]``. Points with 0 move with their neighbours. Default: all 1.

    Returns
    -------
    starts : (N, 3) float64
        The line starts: a copy of ``X``.
    ends : (N, 3) float64
        The line ends: where each vertex of ``X`` moves to at ``t+1``.
    info : dict
        ``spacing`` (world units), ``sigma`` (per-iteration width, world units),
        ``samples`` (points of ``X`` used per iteration), ``model`` (per iteration,
        ``"rigid"`` or ``"translation"``), ``residual`` (mean forward nearest-neighbour
        distance before each iteration and after the last, world units), ``seconds``.

    Examples
    --------
    A translated ellipsoid (on a sphere a tangential translation is indistinguishable from
    a rotation about its centre, so a sphere is a poor example):

    >>> rng = np.random.default_rng(0)
    >>> U = rng.normal(size=(3000, 3)); U /= row_norms(U, keepdims=True)
    >>> X = U * [1.0, 0.6, 0.4]
    >>> s, e, info = motion_flow(X, X + [0.0, 0.03, 0.03])
    >>> bool(np.allclose((e - s).mean(axis=0), [0, 0.03, 0.03], atol=0.005))
    True
    """
    t0 = time.perf_counter()
    X = _as_points(X, "X")
    target = Y if isinstance(Y, FlowTarget) else flow_target(Y)
    Y = target.points
    if int(iterations) < 1:
        raise MotionFlowError(f"iterations must be >= 1, got {iterations}")
    N, M = len(X), len(Y)
    if support is not None:
        support = np.asarray(support, np.float64)
        if support.shape != (N,) or not np.all(np.isfinite(support)):
            raise MotionFlowError(f"support must be a finite ({N},) array, got shape {support.shape}")
        if not np.any(support > 0):
            raise MotionFlowError("support is zero for every point: nothing to register")
    tree_x = cKDTree(X)
    h = point_spacing(X, tree_x) if spacing is None else float(spacing)
    if not h > 0:
        raise MotionFlowError(f"spacing must be > 0, got {spacing}")
    L = float(np.linalg.norm(np.ptp(X, axis=0))) or h
    if sigma_start is None:
        sigma_start = max(float(sigma_end), 0.25 * L / h)
    if not (sigma_start > 0 and sigma_end > 0):
        raise MotionFlowError("sigma_start and sigma_end must be > 0")
    n_it = int(iterations)
    sig = h * (np.geomspace(sigma_start, sigma_end, n_it) if n_it > 1 else np.array([sigma_end]))
    P_full = sigma_step_full = None
    if faces is not None or np.any(sig < coarse_sigma * h):
        P_full, sigma_step_full = _smoothing_operator(X, faces, smooth_k, h, tree_x)
    tree_y, NY = target.tree, target.normals
    # the locally rigid fits work in centred, scaled coordinates (conditioning)
    c0 = X.mean(axis=0)
    Yn = (Y - c0) / L
    tree_yn = cKDTree(Yn)
    rng = np.random.default_rng(seed)
    perm_x, perm_y = rng.permutation(N), rng.permutation(M)
    levels = {}
    d = np.zeros_like(X)
    residual, samples, models = [], [], []
    for k in range(n_it):
        s_k = sig[k]
        tau_s = tau * s_k
        if s_k >= coarse_sigma * h and N // 4 >= 300:
            # nested random subsamples with 4^-j of the points (spacing ~ 2^j h), the
            # coarsest level whose spacing stays below sigma / 3; levels are reused
            j = int(max(0, np.floor(np.log2(s_k / (2.0 * h)))))
            if j not in levels:
                nx = int(min(N, max(300, N // 4 ** j)))
                ny = int(min(M, max(300, M // 4 ** j)))
                ix = np.sort(perm_x[:nx])
                iy = perm_y[:ny] if ny < M else None
                sub_tree = cKDTree(X[ix])
                P, sstep = _smoothing_operator(X[ix], None, smooth_k,
                                               point_spacing(X[ix], sub_tree), sub_tree)
                dist_o, idx_o = _query(sub_tree, X, k=min(4, nx))
                owner = idx_o[:, 0] if idx_o.ndim == 2 else idx_o
                levels[j] = (nx, ix, iy, P, sstep, dist_o, idx_o, owner)
            nx, ix, iy, P, sstep, dist_o, idx_o, owner = levels[j]
        else:
            nx, ix, iy, P, sstep, owner = N, None, None, P_full, sigma_step_full, np.arange(N)
        Xc = X + d
        Xs = Xc if ix is None else Xc[ix]
        sup_s = None if support is None else (support if ix is None else support[ix])
        m = max(1, int(round((s_k / sstep) ** 2)))
        if s_k >= rigid_sigma * h:
            pos, nrm, r, g, own, res = _matches((Xs - c0) / L, (Xc - c0) / L, owner, Yn, NY,
                                                tree_yn, iy, tau_s / L, support, sup_s)
            J = np.hstack([nrm, cross3(pos, nrm)])
            A = _accumulate(J, r, g, own, nx)
            inc = L * _solve_rigid(_diffuse(P, A, m), (Xs - c0) / L, damping)
            res *= L
            models.append("rigid")
        else:
            pos, nrm, r, g, own, res = _matches(Xs, Xc, owner, Y, NY, tree_y, iy, tau_s, support, sup_s)
            A = _accumulate(nrm, r, g, own, nx)
            inc = _solve_translation(_diffuse(P, A, m), damping_fine)
            models.append("translation")
        if ix is not None:
            inc = _blend(dist_o, idx_o, inc, s_k / 2.0)
        residual.append(res)
        samples.append(nx)
        d += inc
        if callback is not None:
            callback(k, X + d)
    dfin, _ = _query(tree_y, X + d, k=1)
    residual.append(float(dfin.mean()))
    info = {"spacing": h, "sigma": sig.tolist(), "samples": samples, "model": models,
            "residual": residual, "seconds": time.perf_counter() - t0}
    return X.copy(), X + d, info


def hull_support(X, hull_V, hull_F, tolerance: float, inside=None, min_fraction: float = 0.05,
                 index=None):
    """Which points of ``X`` lie on a visual hull (see "Support" in the module docstring).

    Parameters
    ----------
    X : (N, 3) float array
        The mesh vertices at ``t``.
    hull_V, hull_F : (M, 3) float and (K, 3) int arrays
        The visual hull of ``t`` (same world units).
    tolerance : float
        World units: a point within this distance of the hull's surface is on it. The hull's
        own discretisation sets the scale (:mod:`core.tracker` uses a fraction of its voxel).
    inside : (N,) bool array, optional
        Which points lie inside the hull (inside every silhouette). Only those can be in a
        concavity: a point outside the hull contradicts a silhouette, it is an error of the
        mesh at ``t``, and its matches are what pull it back, so it keeps them.
    min_fraction : float
        When fewer than this fraction of the points are on the hull (a hull that does not fit
        the mesh: another frame, a bad mask), None is returned and every point counts.
    index : optional
        :func:`core.metrics.triangle_index` of the hull, when the caller keeps one.

    Returns
    -------
    support : (N,) float64 or None
        0 for points inside the hull and farther than ``tolerance`` from its surface, 1 for
        the others; pass to :func:`motion_flow`.
    fraction : float
        The fraction of points with support.
    """
    from .metrics import points_near_mesh

    X = _as_points(X, "X")
    if not float(tolerance) > 0:
        raise MotionFlowError(f"support tolerance must be > 0, got {tolerance}")
    hull_V, hull_F = np.asarray(hull_V, np.float64), np.asarray(hull_F, np.int32)
    if inside is None:
        on = points_near_mesh(X, hull_V, hull_F, tolerance, index=index)
    else:
        # only the points inside can lose their support: the others are not measured
        inside = np.asarray(inside, bool)
        if inside.shape != (len(X),):
            raise MotionFlowError(f"inside has shape {inside.shape}, expected ({len(X)},)")
        on = ~inside
        on[inside] = points_near_mesh(X[inside], hull_V, hull_F, tolerance, index=index)
    frac = float(on.mean())
    if frac < float(min_fraction):
        return None, frac
    return on.astype(np.float64), frac


def _blend(dist, idx, values, width):
    """Gaussian-weighted average of ``values`` over each point's nearest carriers."""
    if idx.ndim == 1:
        return values[idx]
    w = np.exp(-(dist / width) ** 2 / 2.0) + 1e-12
    return np.einsum("nk,nkc->nc", w, values[idx]) / w.sum(axis=1, keepdims=True)
