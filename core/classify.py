"""Vertex classification (paper Sec. 2.3): rigid parts by motion, significant texture.

By motion (2.3.1)
-----------------
The estimated motions (lines from each vertex to its estimated destination, from F_d's motion
flow and/or F_n's prediction) are clustered: short lines are non-rigid; the rest are grouped
by the proximity of their start points, then by the similarity of their directions. Here both
groupings are one graph: two long lines are joined when their starts are within
``position_radius`` **and** their directions differ by less than ``angle_threshold``; the
clusters are the connected components (so the direction clusters automatically lie inside the
proximity clusters, and a rigid part whose line directions turn slowly across it -- a
rotation -- stays one cluster). Components smaller than ``min_cluster_size`` are non-rigid.
Because chaining can also join a smoothly *bending* region, each cluster is then checked: if
its best rigid fit (:func:`fit_rigid`) leaves an RMS residual above ``max_residual`` it is
left non-rigid (the paper leaves ambiguous parts non-rigid on purpose).

Rigid clusters get one rotation and translation each (Horn's closed-form quaternion method,
B. K. P. Horn, "Closed-form solution of absolute orientation using unit quaternions",
JOSA A 4(4), 1987) and stiffer springs.

By texture (2.3.2)
------------------
Eq. (13) marks vertices whose weakest image gradient over the cameras that see them, at t and
t+1, divided by ``1 + E_e``, exceeds ``T``; Eq. (14) lets each such vertex lead the forces of
its geodesic neighbourhood.
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components, dijkstra
from scipy.spatial import cKDTree

from .mesh import edges
from .rowops import row_min, row_norms

__all__ = ["ClassifyError", "classify_motion", "fit_rigid", "rigidify", "stiffen_springs",
           "min_gradient_strength", "texture_significance", "surface_graph",
           "propagate_forces", "propagation_plan", "DEFAULT_STIFFEN_FACTOR"]

#: Spring-constant multiplier inside a rigid cluster (paper step 3.2). What it does depends on
#: the normalisation of Eq. (1) (:mod:`core.forces`): F_i is divided by the 95th percentile of
#: its own magnitudes, so once the clusters hold more than a few percent of the vertices their
#: stiffened springs set that scale. A cluster's springs are then ``factor`` times stronger
#: than the springs around it, but not stronger against the *other* forces; the springs outside
#: the clusters are the ones that weaken against them. Measured ad hoc on the full-size
#: captures (each track resumed from the same saved frame-0 mesh; worst-frame mean drift, % of
#: the height; at 10 and the defaults: kimono-full 1.14, crossing-full 1.35, where BENCHMARKS.md's
#: runs, which build the frame-0 mesh in the same process, give 1.12 and 1.35):
#:
#: * ``stiffen=1`` (no stiffening): kimono-full 1.29 (worse by more than that capture's
#:   0.04-point noise, BENCHMARKS.md "Sensitivity to the frame-0 mesh"), crossing-full 1.19
#:   (better, but within its 0.24-point noise). The legs' edges strained less (crossing-full's
#:   left leg: 2.2 % mean strain at frame 3 against 4.1 %).
#: * F_i scaled by the unstiffened springs' force instead, so a cluster really is ``factor``
#:   times stiffer against the other forces: at 10 the explicit integration of those springs
#:   is too stiff for the step and they oscillate (left leg: 14 % mean strain at frame 3);
#:   kimono-full 1.20, crossing-full 1.42. At 3: 1.23 and 1.25.
#:
#: So 10, normalised with the rest of F_i, stays.
DEFAULT_STIFFEN_FACTOR = 10.0


class ClassifyError(ValueError):
    """Bad input to a classification function."""


def _pts(P, name, n=None):
    P = np.asarray(P, dtype=np.float64)
    if P.ndim != 2 or P.shape[1] != 3:
        raise ClassifyError(f"{name} must be an (n, 3) array, got shape {P.shape}")
    if n is not None and len(P) != n:
        raise ClassifyError(f"{name} has {len(P)} rows, expected {n}")
    return P


def _spacing(P):
    if len(P) < 2:
        return 1.0
    d, _ = cKDTree(P).query(P, k=2)
    h = float(np.median(d[:, 1]))
    return h if h > 0 else float(d[:, 1].max() or 1.0)


# -- rigid fits ------------------------------------------------------------------------------
def _horn_matrix(S):
    """Horn's symmetric 4x4 matrix from the cross-covariance ``S = sum w p q^T`` (.., 3, 3)."""
    Sxx, Sxy, Sxz = S[..., 0, 0], S[..., 0, 1], S[..., 0, 2]
    Syx, Syy, Syz = S[..., 1, 0], S[..., 1, 1], S[..., 1, 2]
    Szx, Szy, Szz = S[..., 2, 0], S[..., 2, 1], S[..., 2, 2]
    N = np.empty(S.shape[:-2] + (4, 4))
    N[..., 0, 0] = Sxx + Syy + Szz
    N[..., 0, 1] = N[..., 1, 0] = Syz - Szy
    N[..., 0, 2] = N[..., 2, 0] = Szx - Sxz
    N[..., 0, 3] = N[..., 3, 0] = Sxy - Syx
    N[..., 1, 1] = Sxx - Syy - Szz
    N[..., 1, 2] = N[..., 2, 1] = Sxy + Syx
    N[..., 1, 3] = N[..., 3, 1] = Szx + Sxz
    N[..., 2, 2] = -Sxx + Syy - Szz
    N[..., 2, 3] = N[..., 3, 2] = Syz + Szy
    N[..., 3, 3] = -Sxx - Syy + Szz
    return N


def _quat_to_R(q):
    """Rotation matrices (.., 3, 3) from unit quaternions (.., 4) ``(w, x, y, z)``."""
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    R = np.empty(q.shape[:-1] + (3, 3))
    R[..., 0, 0] = w * w + x * x - y * y - z * z
    R[..., 0, 1] = 2 * (x * y - w * z)
    R[..., 0, 2] = 2 * (x * z + w * y)
    R[..., 1, 0] = 2 * (x * y + w * z)
    R[..., 1, 1] = w * w - x * x + y * y - z * z
    R[..., 1, 2] = 2 * (y * z - w * x)
    R[..., 2, 0] = 2 * (x * z - w * y)
    R[..., 2, 1] = 2 * (y * z + w * x)
    R[..., 2, 2] = w * w - x * x - y * y + z * z
    return R


def _fit_rigid_groups(P, Q, labels, k, weights=None):
    """Horn fits of every group ``labels == c`` (c = 0..k-1) at once, vectorised.

    Returns R (k, 3, 3), t (k, 3), rms residual (k,) and weight sums (k,)."""
    w = np.ones(len(P)) if weights is None else np.asarray(weights, dtype=np.float64)
    W = np.bincount(labels, weights=w, minlength=k)
    Wsafe = np.where(W > 0, W, 1.0)
    cp = np.stack([np.bincount(labels, weights=w * P[:, i], minlength=k) for i in range(3)], 1)
    cq = np.stack([np.bincount(labels, weights=w * Q[:, i], minlength=k) for i in range(3)], 1)
    cp /= Wsafe[:, None]
    cq /= Wsafe[:, None]
    Pc, Qc = P - cp[labels], Q - cq[labels]
    S = np.empty((k, 3, 3))
    for i in range(3):
        for j in range(3):
            S[:, i, j] = np.bincount(labels, weights=w * Pc[:, i] * Qc[:, j], minlength=k)
    _, vec = np.linalg.eigh(_horn_matrix(S))
    q = vec[..., :, -1]                              # eigenvector of the largest eigenvalue
    R = _quat_to_R(q / np.linalg.norm(q, axis=-1, keepdims=True))
    t = cq - np.einsum("kij,kj->ki", R, cp)
    res = Q - (np.einsum("nij,nj->ni", R[labels], P) + t[labels])
    rms = np.sqrt(np.bincount(labels, weights=w * np.einsum("ij,ij->i", res, res),
                              minlength=k) / Wsafe)
    return R, t, rms, W


def fit_rigid(P, Q, weights=None):
    """Least-squares rotation and translation with ``Q ~ R P + t`` (Horn 1987, quaternions).

    The optimal rotation is the unit quaternion that is the eigenvector of the largest
    eigenvalue of Horn's symmetric 4x4 matrix built from the cross-covariance of the centred
    point sets. A unit quaternion is always a proper rotation, so a reflection is never
    returned (where the best orthogonal fit would be a reflection -- e.g. planar or mirrored
    data -- the best *rotation* is returned instead).

    Parameters
    ----------
    P, Q : (n, 3) float arrays
        Corresponding points (n >= 1; n >= 3 non-collinear for a unique rotation).
    weights : (n,) float array, optional
        Non-negative weights.

    Returns
    -------
    R : (3, 3) float64
        Rotation (``det R = +1``).
    t : (3,) float64

    Examples
    --------
    >>> P = np.random.default_rng(0).normal(size=(10, 3))
    >>> Rz = np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]])
    >>> R, t = fit_rigid(P, P @ Rz.T + [1, 2, 3])
    >>> bool(np.allclose(R, Rz) and np.allclose(t, [1, 2, 3]))
    True
    """
    P = _pts(P, "P")
    Q = _pts(Q, "Q", len(P))
    if len(P) == 0:
        raise ClassifyError("fit_rigid needs at least one point pair")
    if weights is not None:
        weights = np.asarray(weights, dtype=np.float64).reshape(-1)
        if len(weights) != len(P) or np.any(weights < 0) or not weights.sum() > 0:
            raise ClassifyError("weights must be (n,) non-negative with a positive sum")
    R, t, _, _ = _fit_rigid_groups(P, Q, np.zeros(len(P), dtype=np.int64), 1, weights)
    return R[0], t[0]


# -- classification by motion ------------------------------------------------------------------
def classify_motion(starts, ends, min_length=None, position_radius=None,
                    angle_threshold: float = 20.0, min_cluster_size: int = 20,
                    max_residual=None, return_fits: bool = False):
    """Cluster estimated motion lines into rigid parts (paper Sec. 2.3.1).

    Parameters
    ----------
    starts, ends : (N, 3) float arrays
        Each vertex's position at ``t`` and its estimated position at ``t+1``.
    min_length : float, optional
        Lines shorter than this (world units) are non-rigid. Default: one vertex spacing
        (median nearest-neighbour distance of ``starts``, about the mean edge length):
        below that the registration noise makes directions meaningless.
    position_radius : float, optional
        Start points closer than this are neighbours (world units). Default 1.5 spacings,
        which links each vertex to its mesh ring but not across a gap of a non-rigid or
        non-moving band.
    angle_threshold : float
        Neighbouring lines whose directions differ by less than this many degrees are joined
        (default 20 degrees; direction noise of a line of length ``min_length`` with
        registration noise ~0.3 spacings is about that).
    min_cluster_size : int
        Smaller clusters are non-rigid (default 20 vertices).
    max_residual : float, optional
        A cluster whose rigid fit leaves an RMS residual above this is non-rigid (world
        units). Default: half a spacing plus 10 % of the cluster's mean line length.
    return_fits : bool
        Also return the per-cluster rotations and translations.

    Returns
    -------
    labels : (N,) int64
        -1 for non-rigid, 0..k-1 for the rigid clusters (numbered by decreasing size).
    R : (k, 3, 3), t : (k, 3)
        Only with ``return_fits``: ``ends ~ R[c] @ starts + t[c]`` for cluster ``c``.
    """
    S = _pts(starts, "starts")
    E = _pts(ends, "ends", len(S))
    n = len(S)
    labels = np.full(n, -1, dtype=np.int64)
    h = _spacing(S)
    min_length = h if min_length is None else float(min_length)
    radius = 1.5 * h if position_radius is None else float(position_radius)
    D = E - S
    length = row_norms(D)
    long_ = np.flatnonzero(length >= min_length)
    empty = (labels, np.zeros((0, 3, 3)), np.zeros((0, 3))) if return_fits else labels
    if len(long_) < max(int(min_cluster_size), 1):
        return empty
    u = D[long_] / length[long_, None]
    pairs = cKDTree(S[long_]).query_pairs(radius, output_type="ndarray")
    cos_thr = np.cos(np.deg2rad(float(angle_threshold)))
    if len(pairs):
        ok = np.einsum("ij,ij->i", u[pairs[:, 0]], u[pairs[:, 1]]) >= cos_thr
        pairs = pairs[ok]
    m = len(long_)
    G = sp.coo_matrix((np.ones(len(pairs), dtype=np.int8), (pairs[:, 0], pairs[:, 1])),
                      shape=(m, m)) if len(pairs) else sp.coo_matrix((m, m), dtype=np.int8)
    _, comp = connected_components(G, directed=False)
    sizes = np.bincount(comp)
    big = np.flatnonzero(sizes >= int(min_cluster_size))
    if big.size == 0:
        return empty
    remap = np.full(len(sizes), -1, dtype=np.int64)
    remap[big] = np.arange(big.size)
    lab = remap[comp]
    keep = lab >= 0
    idx = long_[keep]
    lab = lab[keep]
    k = big.size
    R, t, rms, _ = _fit_rigid_groups(S[idx], E[idx], lab, k)
    mean_len = np.bincount(lab, weights=length[idx], minlength=k) / np.bincount(lab, minlength=k)
    tol = 0.5 * h + 0.1 * mean_len if max_residual is None else np.full(k, float(max_residual))
    good = rms <= tol
    # number the accepted clusters by decreasing size
    counts = np.bincount(lab, minlength=k)
    order = np.flatnonzero(good)[np.argsort(-counts[good], kind="stable")]
    final = np.full(k, -1, dtype=np.int64)
    final[order] = np.arange(order.size)
    labels[idx] = final[lab]
    if return_fits:
        return labels, R[order], t[order]
    return labels


def rigidify(starts, ends, labels, weights=None):
    """Replace each rigid cluster's line ends by one common rigid motion of its starts.

    Parameters
    ----------
    starts, ends : (N, 3) float arrays
    labels : (N,) int array
        From :func:`classify_motion` (-1 non-rigid, left unchanged).
    weights : (N,) float array, optional
        Fit weights.

    Returns
    -------
    (N, 3) float64
        ``ends`` with ``R_c starts + t_c`` for every vertex of rigid cluster ``c`` (Horn fit
        of the cluster's starts to its ends).
    """
    S = _pts(starts, "starts")
    E = _pts(ends, "ends", len(S))
    lab = np.asarray(labels).reshape(-1)
    if len(lab) != len(S):
        raise ClassifyError(f"labels has {len(lab)} entries, expected {len(S)}")
    out = E.copy()
    m = lab >= 0
    if not np.any(m):
        return out
    uniq, inv = np.unique(lab[m], return_inverse=True)
    w = None if weights is None else np.asarray(weights, dtype=np.float64)[m]
    R, t, _, _ = _fit_rigid_groups(S[m], E[m], inv, len(uniq), w)
    out[m] = np.einsum("nij,nj->ni", R[inv], S[m]) + t[inv]
    return out


def stiffen_springs(k, springs, labels, factor: float = DEFAULT_STIFFEN_FACTOR):
    """Spring constants with the springs inside a rigid cluster multiplied by ``factor``.

    Parameters
    ----------
    k : float or (s,) float array
        Spring constants (one for all, or per spring).
    springs : (s, 2) int array
        Vertex index pairs (structural and/or flex springs).
    labels : (N,) int array
        From :func:`classify_motion`.
    factor : float
        Multiplier (default :data:`DEFAULT_STIFFEN_FACTOR` = 10).

    Returns
    -------
    (s,) float64
        A spring is stiffened when both its ends are in the same rigid cluster (label >= 0).
    """
    S = np.asarray(springs)
    if S.ndim != 2 or S.shape[1] != 2 or (S.size and not np.issubdtype(S.dtype, np.integer)):
        raise ClassifyError(f"springs must be an (s, 2) integer array, got {S.shape} {S.dtype}")
    lab = np.asarray(labels).reshape(-1)
    if S.size and (S.min() < 0 or S.max() >= len(lab)):
        raise ClassifyError(f"spring vertex indices must lie in [0, {len(lab)})")
    kk = np.broadcast_to(np.asarray(k, dtype=np.float64), (len(S),)).copy()
    a, b = lab[S[:, 0]], lab[S[:, 1]]
    kk[(a >= 0) & (a == b)] *= float(factor)
    return kk


# -- classification by texture ----------------------------------------------------------------
def min_gradient_strength(grad, visible, grad_prev=None, visible_prev=None):
    """The numerator of Eq. (13): the weakest image gradient over the cameras that see a vertex.

    Parameters
    ----------
    grad : (N, C) float array
        Image-gradient strength ``||grad p_{v,c}||`` at each vertex's projection in each camera
        at ``t+1`` (any units; ``T`` must use the same).
    visible : (N, C) bool array
        ``c in C_v``.
    grad_prev, visible_prev : (N, C') arrays, optional
        The same at ``t`` (``C_v0``); the minimum is then over both frames' visible cameras.

    Returns
    -------
    (N,) float64
        The minimum over all visible (vertex, camera, frame) entries; **0** where no camera
        sees the vertex at either frame. Choice: a vertex nobody sees has no texture evidence,
        so it must never count as significant, and 0 makes Eq. (13) false for any ``T >= 0``
        (``inf`` would make it true).
    """
    def one(g, v, name):
        g = np.asarray(g, dtype=np.float64)
        v = np.asarray(v, dtype=bool)
        if g.ndim != 2 or g.shape != v.shape:
            raise ClassifyError(f"{name}: gradient {g.shape} and visibility {v.shape} must be the "
                                "same (N, C) shape")
        return row_min(np.where(v, g, np.inf)) if v.shape[1] else np.full(len(v), np.inf)

    m = one(grad, visible, "t+1")
    if grad_prev is not None or visible_prev is not None:
        if grad_prev is None or visible_prev is None:
            raise ClassifyError("give both grad_prev and visible_prev, or neither")
        m0 = one(grad_prev, visible_prev, "t")
        if len(m0) != len(m):
            raise ClassifyError(f"frame t has {len(m0)} vertices, frame t+1 has {len(m)}")
        m = np.minimum(m, m0)
    return np.where(np.isfinite(m), m, 0.0)


def texture_significance(grad_min, E_e, T: float):
    """Eq. (13): ``grad_min / (1 + E_e) > T``.

    Parameters
    ----------
    grad_min : (N,) float array
        From :func:`min_gradient_strength`.
    E_e : (N,) float array
        Photo-consistency (Eq. 3) at each vertex, >= 0 (non-finite counts as inconsistent).
    T : float
        Threshold, in the units of ``grad_min``.

    Returns
    -------
    (N,) bool
    """
    g = np.asarray(grad_min, dtype=np.float64).reshape(-1)
    e = np.asarray(E_e, dtype=np.float64).reshape(-1)
    if g.shape != e.shape:
        raise ClassifyError(f"grad_min {g.shape} and E_e {e.shape} must have the same length")
    with np.errstate(invalid="ignore"):
        r = g / (1.0 + np.where(np.isfinite(e), np.maximum(e, 0.0), np.inf))
    return np.nan_to_num(r, nan=0.0) > float(T)


def surface_graph(V, F, edges_=None) -> sp.csr_matrix:
    """Symmetric sparse graph of the mesh edges weighted by their lengths (world units).

    Build it once per frame (the topology never changes; lengths change slowly) and pass it
    to :func:`propagate_forces`. Zero-length edges get a tiny positive weight (csgraph treats
    explicit zeros as missing edges). ``edges_``: :func:`core.mesh.edges` of ``F`` when the
    caller keeps them.
    """
    V = _pts(V, "V")
    E = (edges(F) if edges_ is None else np.asarray(edges_)).astype(np.int64)
    n = len(V)
    if E.size and E.max() >= n:
        raise ClassifyError(f"face indices must lie in [0, {n})")
    w = np.maximum(row_norms(V[E[:, 1]] - V[E[:, 0]]), np.finfo(float).tiny)
    return sp.csr_matrix((np.concatenate([w, w]), (np.concatenate([E[:, 0], E[:, 1]]),
                                                   np.concatenate([E[:, 1], E[:, 0]]))),
                         shape=(n, n))


def propagation_plan(significant, V, F, radius: float, unit=None, graph=None) -> tuple:
    """Who leads whom in Eq. (14), and how strongly: the part of :func:`propagate_forces` that
    depends only on the significant vertices and the surface graph, not on the forces.

    The tracker's significant set changes only when visibility is refreshed (every few
    iterations) while the forces change at every iteration; computing the plan once per set
    saves one multi-source Dijkstra per iteration (about 9 ms at 15,000 vertices). Pass it to
    :func:`propagate_forces` as ``plan``; the result is the same as without it, bit for bit.

    Parameters
    ----------
    significant : (N,) bool array
    V : (N, 3) float array
    F : (m, 3) int array
    radius, unit, graph
        As in :func:`propagate_forces`.

    Returns
    -------
    tuple
        ``(reach, sources, omega)``: the led vertices (K,) int, their leading significant vertex
        (K,) int and ``omega`` (K, 1); opaque to callers.
    """
    V = _pts(V, "V")
    sig = np.asarray(significant, dtype=bool).reshape(-1)
    if len(sig) != len(V):
        raise ClassifyError(f"significant has {len(sig)} entries, expected {len(V)}")
    G = surface_graph(V, F) if graph is None else graph
    if unit is None:
        unit = float(G.data.mean()) if G.nnz else 1.0
    idx = np.flatnonzero(sig)
    if idx.size and radius > 0:
        dist, _, sources = dijkstra(G, directed=False, indices=idx, limit=float(radius),
                                    min_only=True, return_predecessors=True)
        reach = np.flatnonzero(np.isfinite(dist) & (sources >= 0))
        return reach, sources[reach], np.exp(-dist[reach] / float(unit))[:, None]
    return idx, idx, np.ones((idx.size, 1))


def propagate_forces(F_forces, significant, V, F, radius: float, unit=None, graph=None,
                     return_sources: bool = False, plan=None):
    """Eq. (14): well-textured vertices lead the forces of their geodesic neighbourhood.

    For every vertex ``v_j`` within geodesic distance ``radius`` of a significant vertex,
    ``F(v_j) = omega F(v) + (1 - omega) F_prev(v_j)`` with ``omega = exp(-D_g(v, v_j) / unit)``.

    Choices (the paper leaves them open):

    * ``D_g`` is the shortest path along mesh edges (one multi-source Dijkstra limited to
      ``radius``: ``scipy.sparse.csgraph.dijkstra(..., min_only=True)``); on a regular
      triangulation it overestimates the surface geodesic by up to 15 %.
    * The unit of ``D_g`` in ``omega`` is the mean edge length by default, so ``omega`` is
      about ``e^-1`` one ring away, independently of world units.
    * A vertex near several significant vertices takes the force of the **nearest** one (a
      geodesic Voronoi partition, which is what "replace" implies); significant vertices keep
      their own force (``D_g = 0``, ``omega = 1``).
    * ``F(v)`` is the significant vertex's own force before propagation.

    Parameters
    ----------
    F_forces : (N, 3) float array
        The forces ``F_prev`` (Eq. 1) before propagation.
    significant : (N,) bool array
        From :func:`texture_significance`.
    V : (N, 3) float array
    F : (m, 3) int array
    radius : float
        Neighbourhood radius in world units (e.g. 3 mean edge lengths).
    unit : float, optional
        Length unit of ``D_g`` in ``omega`` (default: mean edge length).
    graph : csr_matrix, optional
        :func:`surface_graph` of ``(V, F)`` (saves rebuilding it every iteration).
    return_sources : bool
        Also return, per vertex, the leading significant vertex (-1 where none).
    plan : tuple, optional
        :func:`propagation_plan` of the same ``significant``, ``radius``, ``unit`` and graph
        (then those are not used again): saves the Dijkstra when only the forces changed.

    Returns
    -------
    (N, 3) float64
        The propagated forces (and the (N,) int sources with ``return_sources``).
    """
    Fp = _pts(F_forces, "F_forces")
    if plan is None:
        plan = propagation_plan(significant, _pts(V, "V", len(Fp)), F, radius, unit, graph)
    reach, s, omega = plan
    if reach.size and reach.max() >= len(Fp):
        raise ClassifyError(f"the propagation plan reaches vertex {reach.max()} but there are "
                            f"{len(Fp)} forces")
    out = Fp.copy()
    src = np.full(len(Fp), -1, dtype=np.int64)
    out[reach] = omega * Fp[s] + (1.0 - omega) * Fp[reach]
    src[reach] = s
    return (out, src) if return_sources else out
