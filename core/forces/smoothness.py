"""F_i, the smoothness force: the spring-mass model of the frame-and-skin mesh (Eq. (6)).

    F_i(v) = sum_j k_j (||q_vj - q_v|| - l_{v,vj}) u_{v,vj}  -  d_v qdot_v

with ``u_{v,vj}`` the unit vector from ``q_v`` to ``q_vj`` (the paper leaves the direction
implicit; along it a stretched spring pulls ``v`` towards ``v_j`` and a compressed one pushes it
away). The springs are the mesh edges (structural springs) and, across every interior edge, the
pair of opposite vertices (flex springs, which resist folding and so keep the curvature):
:func:`springs_for_mesh` builds both with :mod:`core.mesh`. Spring constants are per spring so
that the classifier (Sec. 2.3.1) can stiffen the springs inside rigid clusters.

Damping: the ``-d_v qdot_v`` term is computed here when a velocity is given. The integrator in
:mod:`core.deform` applies its damping to the velocity itself instead (a normalised force would
rescale the damping along with the springs), and calls this with ``velocity=None``.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..rowops import row_norms, scale_rows
from . import ForceInputError

__all__ = ["Springs", "springs_for_mesh", "smoothness_force", "spring_energy", "scale_free_rest"]


@dataclass
class Springs:
    """The springs of a mesh.

    Attributes
    ----------
    pairs : (k, 2) int64
        Vertex pairs (structural springs first, then flex springs).
    rest : (k,) float64
        Natural lengths ``l``, world units.
    k : (k,) float64
        Spring constants (dimensionless; the force is normalised afterwards anyway).
    is_flex : (k,) bool
    """

    pairs: np.ndarray
    rest: np.ndarray
    k: np.ndarray
    is_flex: np.ndarray

    def stiffened(self, vertices_mask, factor: float) -> "Springs":
        """A copy whose springs with both ends in ``vertices_mask`` (n,) have ``k * factor``
        (Sec. 2.3.1 step 3.2: stiffer springs inside a rigid cluster)."""
        m = np.asarray(vertices_mask, bool)
        both = m[self.pairs[:, 0]] & m[self.pairs[:, 1]]
        k = self.k.copy()
        k[both] *= float(factor)
        return self.with_k(k)

    def with_k(self, k) -> "Springs":
        """The same springs with constants ``k`` (k,). The copy shares :meth:`incidence`'s
        matrices with this instance (they depend on the pairs only), so the tracker's
        per-frame stiffened copies build them once."""
        out = Springs(self.pairs, self.rest, np.asarray(k, np.float64), self.is_flex)
        out._incidence = self._incidence_cache()
        return out

    def _incidence_cache(self) -> dict:
        if not hasattr(self, "_incidence"):
            self._incidence = {}
        return self._incidence

    def incidence(self, n: int):
        """The (n, k) sparse matrix with +1 at ``(pairs[j, 0], j)`` and -1 at
        ``(pairs[j, 1], j)``: ``incidence(n) @ f`` sums spring forces ``f`` (k, 3) onto the
        vertices. Built once per set of pairs (the topology is fixed)."""
        import scipy.sparse as sp

        cache = self._incidence_cache()
        if n not in cache:
            P = np.asarray(self.pairs, np.int64)
            j = np.arange(len(P))
            cache[n] = sp.csr_matrix((np.repeat([1.0, -1.0], len(P)), (P.T.ravel(), np.concatenate([j, j]))),
                                     shape=(n, len(P)))
        return cache[n]

    def difference(self, n: int):
        """The (k, n) sparse matrix with -1 at ``(j, pairs[j, 0])`` and +1 at
        ``(j, pairs[j, 1])``: ``difference(n) @ V`` is ``V[pairs[:, 1]] - V[pairs[:, 0]]``,
        the same numbers (each row adds ``-a`` and ``b``), at 205k springs in 1.6 ms instead
        of 5.7 ms for the two gathers. Built once per set of pairs."""
        cache = self._incidence_cache()
        key = ("difference", n)
        if key not in cache:
            D = (-self.incidence(n).T).tocsr()
            D.sort_indices()
            cache[key] = D
        return cache[key]


def springs_for_mesh(V, F, k_structural: float = 1.0, k_flex: float = 0.5, rest_V=None) -> Springs:
    """Structural and flex springs of a triangle mesh, with natural lengths from its rest state.

    Parameters
    ----------
    V : (n, 3) float64
        The rest state (the initial state of the deformation) unless ``rest_V`` is given.
    F : (m, 3) int32
    k_structural, k_flex : float
        Spring constants. Flex springs are softer (default half): they span two edges and only
        need to resist folding.
    rest_V : (n, 3) float64, optional
        Positions whose distances give the natural lengths.

    Returns
    -------
    Springs
    """
    from ..mesh import flex_springs, structural_springs

    V = np.asarray(V if rest_V is None else rest_V, np.float64)
    S = structural_springs(F).astype(np.int64)
    X = flex_springs(F).astype(np.int64)
    X = X[X[:, 0] != X[:, 1]]
    pairs = np.vstack([S, X])
    rest = row_norms(V[pairs[:, 1]] - V[pairs[:, 0]])
    k = np.concatenate([np.full(len(S), float(k_structural)), np.full(len(X), float(k_flex))])
    is_flex = np.concatenate([np.zeros(len(S), bool), np.ones(len(X), bool)])
    return Springs(pairs, rest, k, is_flex)


def smoothness_force(V, springs: Springs, velocity=None, damping=0.0,
                     rest_scale: float = 1.0) -> np.ndarray:
    """Eq. (6): spring forces plus (optionally) damping.

    Parameters
    ----------
    V : (n, 3) float64
        Current vertex positions ``q``.
    springs : Springs
    velocity : (n, 3) float64, optional
        ``qdot``; with ``damping`` adds ``-d_v qdot_v``.
    damping : float or (n,) array
        ``d_v``.
    rest_scale : float
        Multiplies every natural length (see :func:`scale_free_rest`).

    Returns
    -------
    (n, 3) float64
        Zero when every spring is at its natural length (and nothing moves).
    """
    V = np.asarray(V, np.float64)
    P = springs.pairs
    if P.size and P.max() >= len(V):
        raise ForceInputError(f"springs reference vertex {P.max()} but the mesh has {len(V)} vertices")
    d = springs.difference(len(V)) @ V
    L = np.sqrt(np.einsum("ij,ij->i", d, d))
    # k (L - l) u with u = d / L, as one factor per spring (0 for a spring of zero length)
    with np.errstate(invalid="ignore", divide="ignore"):
        c = np.where(L > 0, springs.k * (L - float(rest_scale) * springs.rest) / L, 0.0)
    # force c d on pairs[:, 0], its opposite on pairs[:, 1], summed per vertex by one sparse
    # product (at 34,123 vertices 12 ms against 32 ms for six bincounts)
    out = springs.incidence(len(V)) @ scale_rows(d, c)
    if velocity is not None:
        dv = np.asarray(damping, np.float64)
        vel = np.asarray(velocity, np.float64)
        out -= scale_rows(vel, dv) if dv.ndim == 1 else dv * vel
    return out


def spring_energy(V, springs: Springs) -> float:
    """``sum_j k_j (L_j - l_j)^2 / 2`` (the potential whose negative gradient is the spring part)."""
    V = np.asarray(V, np.float64)
    L = row_norms(V[springs.pairs[:, 1]] - V[springs.pairs[:, 0]])
    return float(0.5 * np.sum(springs.k * (L - springs.rest) ** 2))


def scale_free_rest(V, springs: Springs) -> float:
    """The factor that scales the natural lengths to the mesh's current size: the ratio of the
    current to the rest mean length of the structural springs.

    Used for the intra-frame deformation (frame 0), whose starting mesh (a visual hull) is
    larger than the subject: with ``rest_scale = scale_free_rest(V, springs)`` a uniform
    scaling of the mesh costs no spring energy, so the springs keep the mesh smooth and evenly
    sampled without resisting its shrinking onto the surface.
    """
    V = np.asarray(V, np.float64)
    s = ~springs.is_flex
    P = springs.pairs[s]
    L = row_norms(V[P[:, 1]] - V[P[:, 0]])
    r = float(springs.rest[s].mean()) if s.any() else 0.0
    return float(L.mean() / r) if r > 0 else 1.0
