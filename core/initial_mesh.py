"""The initial elastic mesh of frame 0 (paper Sec. 2.4 step 1): the intra-frame
"frame-and-skin" deformation of [1].

The visual hull mesh (or a user template) is deformed by the photometric F_e, silhouette F_s and
smoothness F_i forces alone (drift, inertia and repulsion are off: there is no previous frame)
with the integrator of :mod:`core.deform` until equilibrium. There is no frame ``t``, so E_e has
only its C_v terms (textures of frame 0's cameras compared with each other).

The springs' natural lengths come from the starting mesh. A visual hull is larger than the
subject, so its edges are too long and springs at those lengths would hold the mesh inflated;
with ``scale_free_springs=True`` (default) the natural lengths are rescaled at every iteration
to the mesh's current mean edge length (:func:`core.forces.smoothness.scale_free_rest`), so the
springs keep the mesh smooth and evenly sampled but do not resist its shrinking. Weights default to the paper's
``alpha, beta, gamma`` (0.2, 0.15, 0.15).
"""
from __future__ import annotations

import numpy as np

from .deform import DeformResult, ForceModel, IntegratorSettings, deform
from .forces import ForceWeights, Frame
from .forces.smoothness import springs_for_mesh
from .mesh import _as_F, _as_V, is_watertight

__all__ = ["initial_mesh", "fit_template", "InitialMeshError"]


class InitialMeshError(ValueError):
    """Bad input to the frame-0 deformation (empty mesh, no cameras, ...)."""


def _check(V, F, frame: Frame, what: str):
    try:
        V = _as_V(V)
        F = _as_F(F, len(V))
    except ValueError as e:
        raise InitialMeshError(f"{what}: {e}") from None
    if len(V) < 4 or len(F) < 4:
        raise InitialMeshError(f"{what}: mesh is empty or degenerate ({len(V)} vertices, {len(F)} faces)")
    if not np.all(np.isfinite(V)):
        raise InitialMeshError(f"{what}: vertex positions contain NaN or inf")
    if not isinstance(frame, Frame) or len(frame.views) == 0:
        raise InitialMeshError(f"{what}: frame {getattr(frame, 'number', '?')} has no camera views")
    for v in frame.views:
        if not v.mask.any():
            raise InitialMeshError(f"{what}: camera {v.camera.name!r} has an empty mask at frame "
                                   f"{frame.number}; drop that view")
    return V, F


def fit_template(V, F, frame: Frame, weights: ForceWeights | None = None,
                 iterations: int = 150, settings: IntegratorSettings | None = None,
                 scale_free_springs: bool = True, k_structural: float = 1.0, k_flex: float = 0.5,
                 photometric: dict | None = None, visibility: dict | None = None,
                 callback=None, photometric_every: int = 1):
    """Fit a given closed mesh to frame ``frame`` by the intra-frame deformation.

    Parameters
    ----------
    V : (n, 3) float64
        Starting mesh (a template, or a visual hull), world units.
    F : (m, 3) int32
        Its faces (outward, watertight recommended).
    frame : Frame
        The views of frame 0 (images and silhouettes).
    weights : ForceWeights, optional
        Default ``ForceWeights.intra_frame()``: alpha 0.2, beta 0.15, gamma 0.15, others 0. If
        weights for drift/inertia/repulsion are given they are ignored (set to 0).
    iterations : int
        Iteration budget (overrides ``settings.max_iterations``).
    settings : IntegratorSettings, optional
    scale_free_springs : bool
        See the module docstring.
    k_structural, k_flex : float
        Spring constants.
    photometric, visibility : dict, optional
        Passed to :class:`core.deform.ForceModel`.
    callback : callable, optional
        See :func:`core.deform.deform`.
    photometric_every : int
        F_e evaluated afresh at every that many iterations (:class:`core.deform.ForceModel`);
        1, the default, at every iteration. The energy rule then judges the fresh
        evaluations only.

    Returns
    -------
    V : (n, 3) float64
        The deformed mesh.
    F : (m, 3) int32
        Unchanged faces.
    diagnostics : dict
        ``iterations``, ``converged``, ``seconds``, ``displacement`` (max per iteration, edge
        lengths), ``force_means``, ``timings`` (seconds per stage), ``E_e_mean`` (last),
        ``edge_length``, ``watertight``.
    """
    V, F = _check(V, F, frame, "initial mesh")
    w = weights or ForceWeights.intra_frame()
    w = ForceWeights.intra_frame(w.alpha, w.beta, w.gamma)
    springs = springs_for_mesh(V, F, k_structural, k_flex)
    model = ForceModel(F, V, frame, w, springs=springs, photometric=photometric,
                       visibility=visibility, scale_free_springs=scale_free_springs,
                       photometric_every=photometric_every)
    s = settings or IntegratorSettings()
    s = IntegratorSettings(**{**s.__dict__, "max_iterations": int(iterations)})
    res: DeformResult = deform(V, model, s, callback=callback)
    diag = {
        "iterations": res.iterations,
        "converged": res.converged,
        "stopped_by": res.stopped_by,
        "best_iteration": res.best_iteration,
        "energy": res.energy,
        "seconds": res.seconds,
        "displacement": res.displacement,
        "displacement_percentile": res.displacement_percentile,
        "force_means": res.force_means,
        "timings": res.timings,
        "E_e_mean": float(np.mean(res.extras["E_e"])) if "E_e" in res.extras else None,
        "edge_length": model.edge_length,
        "watertight": bool(is_watertight(F)),
    }
    return res.V, F, diag


def initial_mesh(V_hull, F_hull, frame: Frame, weights: ForceWeights | None = None,
                 iterations: int = 150, **kwargs):
    """Frame 0's elastic mesh: the visual hull mesh deformed by F_e, F_s and F_i to equilibrium.

    Same parameters and returns as :func:`fit_template` (``V_hull``, ``F_hull`` from
    :mod:`core.visual_hull`).
    """
    return fit_template(V_hull, F_hull, frame, weights, iterations, **kwargs)
