"""F_r, the repulsive force between vertices no camera sees (Eq. (12)).

Algorithm of the paper (Sec. 2.2): for every ``v`` in V_empty (``C_v`` empty), every vertex
``v'`` of V_empty closer than ``l_min(v)`` (the length of ``v``'s shortest incident edge) adds

    f_r(v, v') = -(q_v' - q_v) / ||q_v' - q_v||^3.

Which vertices are skipped (the paper leaves it open): ``v``'s own geodesic neighbourhood, the
vertices within ``rings`` edge hops of ``v`` (default 3). Justification: the 1-ring is never
closer than ``l_min(v)`` (every incident edge is at least that long), but vertices two or three
hops away can be -- on a regular mesh the 2-ring lies at about 1.7-2 edge lengths, yet where the
surface is curved or the triangles are uneven (a thin triangle, a sharp crease) a 2- or 3-ring
vertex can come within one shortest edge -- and these belong to the same local sheet, which the
smoothness springs already keep apart. Surfaces that should repel (two legs touching) are
geodesically far apart: many rings. Three rings is about three edge lengths of surface, far
less than any limb's circumference at the vertex counts used (>= 10k vertices).

The candidate pairs come from one ``cKDTree.query_pairs`` over V_empty with the largest
``l_min``, then each ordered pair is kept if it is closer than ``l_min`` of its first vertex.
The ring test uses the sparse matrix ``(A + I)^rings`` of the mesh graph (computed once per
topology with :func:`ring_neighbourhood` and passed back in).
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy.spatial import cKDTree

from ..mesh import ring_neighbourhood
from . import ForceInputError
from ..rowops import row_norms

__all__ = ["shortest_incident_edge", "ring_neighbourhood", "repulsive_force"]


def shortest_incident_edge(V, edges_) -> np.ndarray:
    """``l_min(v)`` (n,): the length of each vertex's shortest incident edge (inf if none)."""
    V = np.asarray(V, np.float64)
    E = np.asarray(edges_, np.int64)
    L = row_norms(V[E[:, 1]] - V[E[:, 0]])
    out = np.full(len(V), np.inf)
    np.minimum.at(out, E[:, 0], L)
    np.minimum.at(out, E[:, 1], L)
    return out


def _in_sparse(R: sp.csr_matrix, i, j) -> np.ndarray:
    """Vectorised ``R[i, j] != 0`` for index arrays (scipy's element lookup: a search in each
    pair's row, without touching the rest of the matrix)."""
    if len(i) == 0:
        return np.zeros(0, bool)
    if getattr(R, "format", None) != "csr":
        R = sp.csr_matrix(R)
    return np.asarray(R[np.asarray(i, np.int64), np.asarray(j, np.int64)]).ravel() != 0


def repulsive_force(V, empty, edges_, neighbourhood: sp.csr_matrix | None = None, rings: int = 3):
    """Eq. (12) over V_empty.

    Parameters
    ----------
    V : (n, 3) float64
    empty : (n,) bool
        V_empty: vertices no camera sees (``~visible.any(axis=1)``).
    edges_ : (k, 2) int
        Mesh edges (:func:`core.mesh.edges`).
    neighbourhood : sparse (n, n), optional
        From :func:`ring_neighbourhood` (pass it in when iterating; built if None).
    rings : int
        Ring count for the skipped neighbourhood when ``neighbourhood`` is None.

    Returns
    -------
    F : (n, 3) float64
        Zero outside V_empty.
    pairs : int
        Number of ordered repulsion pairs ``(v, v')`` that contributed.
    """
    V = np.asarray(V, np.float64)
    empty = np.asarray(empty, bool)
    n = len(V)
    if empty.shape != (n,):
        raise ForceInputError(f"empty mask has shape {empty.shape}, the mesh {n} vertices")
    F = np.zeros((n, 3))
    idx = np.flatnonzero(empty)
    if len(idx) < 2:
        return F, 0
    # l_min of the vertices of V_empty, from the edges that touch one (the others' is not used)
    E = np.asarray(edges_, np.int64)
    lmin = shortest_incident_edge(V, E[empty[E[:, 0]] | empty[E[:, 1]]])
    r = float(np.max(lmin[idx][np.isfinite(lmin[idx])], initial=0.0))
    if not r > 0:
        return F, 0
    P = cKDTree(V[idx]).query_pairs(r, output_type="ndarray")
    if len(P) == 0:
        return F, 0
    a, b = idx[P[:, 0]], idx[P[:, 1]]
    a, b = np.r_[a, b], np.r_[b, a]                          # ordered pairs (v, v')
    d = V[b] - V[a]
    dist = row_norms(d)
    keep = (dist < lmin[a]) & (dist > 0)
    a, b, d, dist = a[keep], b[keep], d[keep], dist[keep]
    R = neighbourhood if neighbourhood is not None else ring_neighbourhood(edges_, n, rings)
    far = ~_in_sparse(R, a, b)
    a, d, dist = a[far], d[far], dist[far]
    f = -d / dist[:, None] ** 3
    for c in range(3):
        F[:, c] = np.bincount(a, f[:, c], minlength=n)
    return F, int(len(a))
