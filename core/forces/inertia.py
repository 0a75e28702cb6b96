"""F_n, the inertia force (Eq. (10), (11)).

Frames are deformed one after another, so each vertex's positions at ``t-1`` and ``t`` are
known. The prediction by constant-velocity extrapolation is Eq. (10),

    qhat_v = 2 q_v^t - q_v^{t-1},

and E_n is "a local potential built like the drift's, around the predicted motion". Chosen
here: each vertex's own line from ``q_v^t`` (start) to ``qhat_v`` (end), with the same line
potential as the drift force (:func:`core.forces.drift.line_potential`), so that with the
default ``form="end"``

    F_n(v) = grad E_n(q_v) = 2 (qhat_v - q_v)      (q_v at or past the start of its line),

a pull towards the predicted position. The vertex's own line is used rather than the nearest
one: the prediction is per vertex, and the lines of neighbours are nearly parallel anyway.
At the first tracked frame (no ``t-1``) pass ``previous = current``: the prediction is "no
motion" and F_n pulls towards ``q^t``.

Turned velocity (an extension; :class:`core.tracker.TrackerSettings` ``inertia_rotation``).
Eq. (10) extrapolates along a straight line. A point of a part that rotates (a leg swinging
from the hip) moves on an arc, and the straight line leaves the arc outwards: every frame the
prediction lies farther from the pivot than the point goes. With ``rotations``, each
vertex's velocity is turned by the rotation ``R_v`` of the surface around it from ``t-1`` to
``t`` (:func:`local_rotations`, a Kabsch fit over its ring neighbourhood):

    qhat_v = q_v^t + R_v (q_v^t - q_v^{t-1}),

which is exact for a part rotating at a constant rate about a fixed axis and is Eq. (10)
where the surface only translates (``R_v = I``).
"""
from __future__ import annotations

import numpy as np

from . import ForceInputError
from .drift import line_potential

__all__ = ["predict", "local_rotations", "inertia_force", "inertia_energy"]


def predict(current, previous, rotations=None) -> np.ndarray:
    """Eq. (10): ``2 q^t - q^{t-1}`` (n, 3); with ``rotations`` (n, 3, 3), the velocity turned
    by each vertex's rotation, ``q^t + R_v (q^t - q^{t-1})`` (see :func:`local_rotations`)."""
    c = np.asarray(current, np.float64)
    p = np.asarray(previous, np.float64)
    if c.shape != p.shape:
        raise ForceInputError(f"positions at t {c.shape} and t-1 {p.shape} differ in shape")
    if rotations is None:
        return 2.0 * c - p
    R = np.asarray(rotations, np.float64)
    if R.shape != (len(c), 3, 3):
        raise ForceInputError(f"rotations have shape {R.shape}, expected ({len(c)}, 3, 3)")
    return c + np.einsum("nij,nj->ni", R, c - p)


def local_rotations(current, previous, neighbourhood) -> np.ndarray:
    """The rotation of the surface around each vertex from ``previous`` to ``current``.

    Parameters
    ----------
    current, previous : (n, 3) float64
        ``q^t`` and ``q^{t-1}``.
    neighbourhood : (n, n) sparse matrix
        Each vertex's neighbourhood, itself included, whose points are fitted equally
        weighted: :func:`core.mesh.ring_neighbourhood` of the mesh's edges (the tracker uses
        the 2-ring, :class:`core.tracker.TrackerSettings` ``inertia_rings``).

    Returns
    -------
    (n, 3, 3) float64
        ``R_v``, the proper rotation that best maps the neighbourhood's ``previous``
        positions onto its ``current`` ones about their centroids (Kabsch, by SVD); the
        identity where the neighbourhood only translated.
    """
    import scipy.sparse as sp

    c = np.asarray(current, np.float64)
    p = np.asarray(previous, np.float64)
    n = len(c)
    M = sp.csr_matrix(neighbourhood, dtype=np.float64)
    if M.shape != (n, n):
        raise ValueError(f"neighbourhood has shape {M.shape}, expected ({n}, {n})")
    M.data[:] = 1.0
    M = sp.diags(1.0 / np.asarray(M.sum(axis=1)).ravel()) @ M          # neighbourhood means
    mp, mc = M @ p, M @ c
    # sum over the neighbourhood of (p_j - mean p)(c_j - mean c)^T = mean(p c^T) - mp mc^T
    pc = (p[:, :, None] * c[:, None, :]).reshape(n, 9)
    H = (M @ pc).reshape(n, 3, 3) - mp[:, :, None] * mc[:, None, :]
    U, _, Wt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(np.einsum("nij,njk->nik", U, Wt)))
    D = np.ones((n, 3))
    D[:, 2] = np.where(d == 0, 1.0, d)
    # R maps previous -> current: R = W D U^T
    return np.einsum("nji,nj,nkj->nik", Wt, D, U)


def inertia_force(V, current, previous, form: str = "end", rotations=None,
                  prediction=None) -> np.ndarray:
    """Eq. (11): ``F_n(v) = grad E_n(q_v)``.

    Parameters
    ----------
    V : (n, 3) float64
        Positions being deformed (``q_v`` at ``t+1``).
    current, previous : (n, 3) float64
        ``q^t`` and ``q^{t-1}``.
    form : {"end", "paper"}
        See :mod:`core.forces.drift`.
    rotations : (n, 3, 3), optional
        See :func:`predict`.
    prediction : (n, 3) float64, optional
        ``predict(current, previous, rotations)`` when it is known already (a deformation
        asks for F_n at every iteration; the prediction does not change).

    Returns
    -------
    (n, 3) float64
    """
    V = np.asarray(V, np.float64)
    qhat = predict(current, previous, rotations) if prediction is None else np.asarray(prediction, np.float64)
    if V.shape != qhat.shape:
        raise ForceInputError(f"mesh has shape {V.shape} but the previous frames {qhat.shape}")
    return line_potential(V, np.asarray(current, np.float64), qhat, form)[1]


def inertia_energy(V, current, previous, form: str = "end", rotations=None) -> np.ndarray:
    """E_n (n,) (``rotations``: see :func:`predict`)."""
    return line_potential(np.asarray(V, np.float64), np.asarray(current, np.float64),
                          predict(current, previous, rotations), form)[0]
