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
"""
from __future__ import annotations

import numpy as np

from . import ForceInputError
from .drift import line_potential

__all__ = ["predict", "inertia_force", "inertia_energy"]


def predict(current, previous) -> np.ndarray:
    """Eq. (10): ``2 q^t - q^{t-1}`` (n, 3)."""
    c = np.asarray(current, np.float64)
    p = np.asarray(previous, np.float64)
    if c.shape != p.shape:
        raise ForceInputError(f"positions at t {c.shape} and t-1 {p.shape} differ in shape")
    return 2.0 * c - p


def inertia_force(V, current, previous, form: str = "end") -> np.ndarray:
    """Eq. (11): ``F_n(v) = grad E_n(q_v)``.

    Parameters
    ----------
    V : (n, 3) float64
        Positions being deformed (``q_v`` at ``t+1``).
    current, previous : (n, 3) float64
        ``q^t`` and ``q^{t-1}``.
    form : {"end", "paper"}
        See :mod:`core.forces.drift`.

    Returns
    -------
    (n, 3) float64
    """
    V = np.asarray(V, np.float64)
    qhat = predict(current, previous)
    if V.shape != qhat.shape:
        raise ForceInputError(f"mesh has shape {V.shape} but the previous frames {qhat.shape}")
    return line_potential(V, np.asarray(current, np.float64), qhat, form)[1]


def inertia_energy(V, current, previous, form: str = "end") -> np.ndarray:
    """E_n (n,)."""
    return line_potential(np.asarray(V, np.float64), np.asarray(current, np.float64),
                          predict(current, previous), form)[0]
