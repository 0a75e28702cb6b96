"""Moving the elastic mesh along the forces (paper Sec. 2.4, steps 4.1-4.4): the force model
that evaluates Eq. (1) for a mesh state, and the integrator shared by the intra-frame
deformation (frame 0, :mod:`core.initial_mesh`) and the tracker.

Integrator (the paper leaves it open; chosen and measured here)
---------------------------------------------------------------
A damped explicit integrator with velocity (semi-implicit Euler / heavy ball)::

    u   <- momentum * u + step * e * F(q)        (F: Eq. (1), each force normalised)
    u_v <- u_v * min(1, max_step * e / |u_v|)     (per-vertex displacement cap)
    q   <- q + u

with ``e`` the mean edge length of the mesh at the start. ``momentum = 1 - d dt`` is the
velocity damping of Eq. (6)'s ``-d_v qdot_v`` term (``momentum=0`` is a plain damped gradient
step). Because every force is divided by its largest magnitude (by the running maximum, see
:class:`core.forces.ForceNormalizer`), ``|F| <= sum of the weights`` (= 1.0 for the paper's
coefficients) and ``step`` is directly the largest displacement per iteration in edge lengths.
Defaults: ``step = 0.5``, ``momentum = 0.5`` (so a force of constant direction moves a vertex by
up to ``step / (1 - momentum) = 1`` edge length times its normalised magnitude per iteration),
the cap ``max_step = 0.5`` edge lengths. Measured on the synthetic textured sphere (2,562
vertices, start at 1.05 r): step 0.2 left the mesh at 1.009-1.014 r after 150 iterations,
step 0.5 reaches 0.997 r within ~60 (see tools/bench_forces.py and the report).

Stopping rule (step 4.4): the ``tol_percentile`` (99th) percentile of the vertex displacements
of an iteration below ``tol`` (default 0.01) edge lengths for ``patience`` (3) consecutive
iterations -> converged; otherwise stop at ``max_iterations``. Not the strict maximum: on the
synthetic sphere a handful of vertices (texture discontinuities, vertices seen by two cameras
only) keep trading F_e against F_i at ~0.1 edge lengths per iteration for ever while the 99th
percentile falls below 0.01; ``tol_percentile=100`` is the strict rule.

Plateau rule (optional, ``plateau_window`` > 0; off by default and for tracking, where it was
measured and left off, see :class:`core.tracker.TrackerSettings`): the iterations are taken in
blocks of ``plateau_window``; when a block's mean ``tol_percentile`` displacement has not
fallen by ``plateau_tol`` (relative) below the lowest block mean so far, the mesh has stopped
settling and only jitters at the noise floor of the normalised forces, so the deformation stops
there (the last iterate is kept). Why: with every force divided by its largest magnitude, the
vertices never come to rest; on the full-size kimono and crossing captures the 99th-percentile
step fell for 10 to 20 iterations and then held at 0.06-0.13 edge lengths, far above ``tol``,
while the frame's drift after 15 iterations was within 0.03 % of the height of that after 40.
But the drift left in each frame carries into the next: over whole captures the rule tracked
worse than 40 iterations (crossing-full 1.14-1.30 % against 0.72-0.82 %), so it is a way to
trade accuracy for time, not the tracker's default. The displacement series has the period of
the visibility refresh (every ``refresh_every`` = 5 iterations, the step jumps just after it)
and of F_e's evaluation (every other iteration), hence blocks rather than single iterations.

Energy rule (optional, ``energy_patience`` > 0; on for the intra-frame deformation of frame 0,
see :class:`core.tracker.TrackerSettings`): with F_e on, the mean E_e over the vertices that
have it is recorded at every iteration; when it has not reached a new low (by ``energy_tol``,
0.5 %, relative) for ``energy_patience`` (4 for frame 0) iterations, the deformation stops
and returns the iterate with the lowest mean E_e. Why: the forces are normalised per
iteration, so Eq. (1) has no total energy to watch, and on real footage the displacement rule
is met late or never (F_e's noise keeps a few vertices moving while the mesh has long stopped
improving). On dome-lkB (20 cameras, 20k vertices) mean E_e fell from 1.83 to 1.39 within 8
iterations, hovered at 1.37-1.40 until about 30 and then rose slowly (1.44 at 60); on the
small sample the frame-0 mesh after 15 iterations was as close to the ground truth as after
60 (BENCHMARKS.md, issue 3). 0.5 % is the noise of the mean once it has levelled off
(consecutive values on dome-lkB differ by 0.5 to 1 %: visibility refreshes and F_e's own
noise); on the small sample, kimono and dome-lkB, patience 4 with 0.5 % and patience 5 with
0.2 % gave frame-0 meshes within 0.005 % of the height of each other. The cost: tracked from
the energy-rule frame-0 mesh rather than the 60-iteration one, the worst drift on the
full-size captures rose from 1.42 to 1.46 % (kimono-full) and from 2.60 to 2.83 %
(crossing-full), with the tracker's defaults; the 10 s budget of frame 0 on dome-lkB decided.
The tracker itself keeps the displacement rule: with F_d driving large motions the energy
rule stopped too early (small kimono: 1.68 % worst drift against 1.60 %).

Divergence: non-finite positions, an edge longer than ``divergence_stretch`` (5) times the
longest edge at the start, or a vertex farther than ``divergence_travel`` (0.5) times the
bounding-box diagonal from where it started raise :class:`DivergenceError` naming the iteration
and the reason.

Fold guard: F_i is the paper's protection against local self-intersection, but with the forces
normalised and weighted as in Sec. 3 a strong, noisy F_e (its tangential part especially) can
still flip a triangle within one step. After every step, faces whose normal turned by more
than ``fold_angle`` (default 90 degrees) against the previous iteration have the step of
their vertices undone (and those vertices' velocities zeroed), repeated until no face flips
(at most ``fold_passes`` times). This is a constraint on the integrator, not a seventh force:
it only ever withholds motion. ``fold_angle = 180`` turns it off.

Contact guard: the paper keeps surfaces apart with F_i (locally) and F_r (among vertices no
camera sees), but where two sheets meet in view of the cameras (legs that touch, a sleeve
against the body) neither applies: our C_v counts a vertex as seen when it is within the depth
tolerance of the front surface, so the vertices of a contact are not in V_empty. Every
``collision_every`` (10) iterations and after the last one, the mesh is tested for intersecting
face pairs (:func:`core.mesh.intersecting_pairs`, faces sharing a vertex excluded). The
vertices of intersecting faces (and their ``collision_rings``-ring, default 0) back off
towards where they were at the last intersection-free test, with zero velocity, and the test
is repeated until no pair is left: in the first four rounds each halves what is left of their
motion since then (``collision_backoff`` 0.5); what four halvings did not clear goes all the
way back, with a 1-ring (the rule of ``collision_backoff=0``, used from the first round
then); after ``collision_passes`` (8) rounds every vertex goes back. Since each test starts
from an intersection-free state (the initial mesh of a frame), the result of every frame is
intersection-free by induction. Like the fold guard it only withholds motion: colliding parts
stop at the contact. Backing off by halves instead of all the way (``collision_backoff=0``)
and holding only the faces' own vertices instead of their 1-ring keeps the parts that touch
close to the contact rather than frozen where they were ten iterations before: on the
kimono capture the sleeves meet the body from about the third frame on, and the old rule
holds them back from then on. The ablation row "contact guard: full revert, 1 ring" in
BENCHMARKS.md covers the first five frames only, where contacts are still few; over the
whole capture, compare ``--set integrator.collision_backoff=0 --set
integrator.collision_rings=1`` on the command line. The test costs about as much as a few
force evaluations at 35,000 vertices (BENCHMARKS.md, stage ``contact_guard``), hence not at
every iteration. After a round's first test, only the pairs with a face that moved are tested
again (``intersecting_pairs(active=...)``): the others cannot have changed.
Two refinements of the contact response, off by default here and on for tracking
(:class:`core.tracker.TrackerSettings`; measured there):

* *Sliding* (``collision_slide`` rounds, default 0). Before any backing off, each vertex of an
  intersecting face loses only the part of its motion since the last clean test that goes
  through the faces it collides with: for every pair, the other face's normal at the clean
  state, turned to the side the vertex was on, is summed per vertex, and the motion's negative
  component along that direction is removed (from the velocity too). What the slide does not
  clear is backed off by halves as above. A sleeve pressed against the body keeps moving along
  it instead of stopping where it touched.
* *Releasing* (``collision_release``, force names joined by ``"+"``, default none). The
  vertices the guard's latest test held lose those forces until its next test. In a contact
  the motion flow is least reliable: the coarse hull of ``t+1`` fuses the sheets that touch,
  and both are registered onto its one surface, so F_d keeps pushing them into each other.
  F_s does the same where a lagging sheet's contour generators are pulled in across the
  sheet beneath it. On kimono, with the guard's held vertices traced over one frame, F_d was
  the largest force along their motion into the contact, about twice F_s; with F_d
  released, F_s was. Released, the vertices are placed by the other forces instead of
  pushing, being held and pushing again.

``collision_every = 0`` turns it off. When the starting mesh itself intersects (a user
template, say; the remeshed visual hull has no pair, :mod:`core.remesh`), the pairs it starts
with are tolerated and only new ones are held back, so no frame has more intersecting pairs than its
start (the result's ``contacts["tolerated_pairs"]`` counts them). Turning the guard off
instead, as an earlier version did, let one such pair in a frame-0 mesh of the crossing
capture grow to hundreds over the frames that followed.

Refresh: visibility C_v, contour generators and V_empty are recomputed every ``refresh_every``
(5) iterations (rendering the mesh is the most expensive step), vertex normals at every
iteration. Every 7 iterations instead (4 refreshes of a tracked frame's 25 instead of 5) gave
worst-frame drifts of 0.93 and 0.83 % on kimono-full and 0.86 and 0.86 % on crossing-full
(unjittered and ground-truth frame-0 meshes, against 0.89, 0.87, 0.82 and 0.88 % every 5; ad
hoc at 3240068): within the spread, for about 0.25 s of a frame's 11 at 35,000 vertices, and
not pursued over more starts. Testing for contacts every 13 iterations (twice a frame
instead of three times) let kimono-full's minimum IoU fall to 0.946 from the ground-truth
start.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np

from .forces import FORCE_NAMES, ForceNormalizer, ForceWeights, Frame, total_force
from .forces import photometric as _pe
from .forces.drift import FlowLines, drift_force
from .forces.inertia import inertia_force, predict
from .forces.repulsive import repulsive_force
from .forces.silhouette import silhouette_force
from .forces.smoothness import Springs, scale_free_rest, smoothness_force, springs_for_mesh
from .mesh import MeshTopology
from .mesh import face_cross, face_normals, vertex_normals
from .rowops import row_any, row_norms, row_sq, zero_rows
from .threads import blas_threads, map_threads

__all__ = ["DivergenceError", "IntegratorSettings", "MeshState", "ForceModel", "DeformResult",
           "deform", "guarded_move"]


class DivergenceError(RuntimeError):
    """The deformation blew up. ``iteration`` and ``reason`` say when and why; ``V`` holds the
    last finite positions."""

    def __init__(self, iteration: int, reason: str, V=None):
        super().__init__(f"deformation diverged at iteration {iteration}: {reason}")
        self.iteration = iteration
        self.reason = reason
        self.V = V


@dataclass
class IntegratorSettings:
    """See the module docstring. Lengths are in mean edge lengths."""

    step: float = 0.5
    momentum: float = 0.5
    max_step: float = 0.5
    tol: float = 0.01
    patience: int = 3
    max_iterations: int = 200
    refresh_every: int = 5
    divergence_stretch: float = 5.0
    divergence_travel: float = 0.5
    percentile: float = 95.0
    tol_percentile: float = 99.0
    fold_angle: float = 90.0
    fold_passes: int = 4
    collision_every: int = 10
    collision_rings: int = 0
    collision_passes: int = 8
    collision_backoff: float = 0.5
    collision_slide: int = 0             # rounds of the contact guard that slide (see above)
    collision_release: str = ""          # forces the guard's held vertices lose, "+"-joined
    energy_patience: int = 0
    energy_tol: float = 0.005
    plateau_window: int = 0              # iterations per block of the plateau rule (0: off)
    plateau_tol: float = 0.1             # relative fall a block's mean must make
    fresh_scale: str = ""                # forces normalised afresh (core.forces; tracking: F_s)

    def __post_init__(self):
        self.released_forces()
        if int(self.plateau_window) < 0:
            raise ValueError(f"plateau_window={self.plateau_window}: expected 0 (off) or a "
                             "number of iterations")
        if not 0.0 <= float(self.plateau_tol) < 1.0:
            raise ValueError(f"plateau_tol={self.plateau_tol}: expected a relative fall in [0, 1)")
        if int(self.collision_slide) < 0:
            raise ValueError(f"collision_slide={self.collision_slide}: expected 0 or more rounds")

    def released_forces(self) -> tuple:
        """The force names of :attr:`collision_release` (empty when it is off)."""
        names = tuple(n.strip() for n in str(self.collision_release).split("+") if n.strip())
        bad = [n for n in names if n not in FORCE_NAMES]
        if bad:
            raise ValueError(f"collision_release={self.collision_release!r}: {', '.join(map(repr, bad))} "
                             f"is not a force; expected names from {', '.join(FORCE_NAMES)} "
                             "joined by '+'")
        return names


@dataclass
class MeshState:
    """What is refreshed every few iterations: C_v, contour generators, V_empty."""

    visible: np.ndarray            # (n, c) bool
    contour: np.ndarray | None     # (n, c) bool or None when F_s is off
    empty: np.ndarray              # (n,) bool

    @property
    def n_visible(self) -> np.ndarray:
        return self.visible.sum(1)


class ForceModel:
    """Evaluates the six raw forces of a mesh state for one frame's deformation.

    Parameters
    ----------
    F : (m, 3) int32
        Faces (fixed topology).
    rest_V : (n, 3) float64
        The initial state; the springs' natural lengths and the mean edge length come from it.
    frame : Frame
        The observations at ``t+1`` (views with images and masks).
    weights : ForceWeights
        Forces with weight 0 are not evaluated.
    springs : Springs, optional
        Default: :func:`core.forces.smoothness.springs_for_mesh` of ``rest_V``.
    reference : TextureStats, optional
        C_v0 textures at ``t`` (:func:`core.forces.photometric.reference_textures`); None at
        frame 0.
    flow : (starts, ends) pair of (N, 3) arrays, optional
        Motion-flow lines for F_d.
    current, previous : (n, 3) arrays, optional
        ``q^t`` and ``q^{t-1}`` for F_n (``previous = current`` at the first tracked frame).
    drift_form, inertia_form : {"end", "paper"}
        Line potentials, see :mod:`core.forces.drift`.
    photometric : dict, optional
        Keyword arguments for :func:`core.forces.photometric.photometric_force`.
    visibility : dict, optional
        Keyword arguments for :func:`core.visibility.visible_vertices` (e.g. ``scale=0.5``).
    contour_radius : float
        Pixels, for :func:`core.visibility.contour_generators`.
    repulse_rings : int
        Neighbourhood skipped by F_r.
    photometric_smoothing : int
        Passes of 1-ring averaging applied to F_e (see :meth:`_smooth`); 0 turns it off.
    drift_dead_zone : float
        Mean edge lengths around a flow line's end within which F_d is zero
        (:func:`core.forces.drift.drift_force`).
    drift_normal : bool
        The dead zone takes only F_d's tangential part; its part along the vertex normal is
        kept whole (:func:`core.forces.drift.drift_force` with ``normals``).
    topology : MeshTopology, optional
        :class:`core.mesh.MeshTopology` of ``F`` (the tracker keeps one for the whole run);
        made here when not given.
    inertia_rotations : (n, 3, 3), optional
        F_n's prediction turns each vertex's velocity by these rotations
        (:func:`core.forces.inertia.predict`).
    scale_free_springs : bool
        Scale the natural lengths to the mesh's current size at every evaluation
        (:func:`core.forces.smoothness.scale_free_rest`; used for frame 0).
    photometric_every : int
        F_e (with E_e) is evaluated afresh at every ``photometric_every``-th call of
        :meth:`forces` and at the first call with a new :class:`MeshState` (a refresh); the
        calls between return the last evaluation. 1 (the default here) evaluates it at
        every call, as the paper's loop does; the tracker uses 2
        (:class:`core.tracker.TrackerSettings`, where it is measured).
    photometric_move : float
        0 (the default) evaluates F_e afresh for every vertex whenever it is evaluated. Above
        0, an evaluation after the first re-samples only the vertices whose patch could have
        changed since their own last evaluation: those whose patch moved by more than
        ``photometric_move`` mean edge lengths (the vertex's displacement plus its normal's
        turn times the distance to its corner samples, :func:`_patch_corner`) or whose
        visibility row changed at a refresh. The others keep their last raw F_e and E_e (F_e
        of a vertex depends only on its own position, normal and C_v, so the re-sampled rows
        are what a full evaluation gives); the smoothing then runs over the whole field.
    """

    def __init__(self, F, rest_V, frame: Frame, weights: ForceWeights | None = None,
                 springs: Springs | None = None, reference=None, flow=None, current=None,
                 previous=None, drift_form: str = "end", inertia_form: str = "end",
                 photometric: dict | None = None, visibility: dict | None = None,
                 contour_radius: float = 1.0, repulse_rings: int = 3,
                 scale_free_springs: bool = False, photometric_smoothing: int = 2,
                 drift_dead_zone: float = 0.0, drift_normal: bool = False,
                 inertia_rotations=None, photometric_every: int = 1,
                 topology: MeshTopology | None = None, photometric_move: float = 0.0):
        self.F = np.asarray(F, np.int32)
        rest_V = np.asarray(rest_V, np.float64)
        self.n = len(rest_V)
        if topology is None:
            topology = MeshTopology(self.F, self.n)
        elif not topology.matches(self.F, self.n):
            raise ValueError("the topology given is not that of F")
        self.topology = topology
        self.frame = frame
        self.weights = weights or ForceWeights()
        self.springs = springs if springs is not None else springs_for_mesh(rest_V, self.F)
        self.edges = topology.edges()
        self.edge_length = float(np.linalg.norm(rest_V[self.edges[:, 1]] - rest_V[self.edges[:, 0]],
                                                axis=1).mean())
        self.reference = reference
        self.flow = flow
        self._flow_lines = FlowLines(flow[0], flow[1]) if flow is not None and self.weights.delta else None
        self.current = current
        self.previous = previous
        # F_n's target, once per deformation (core.forces.inertia.predict)
        self._inertia_target = (predict(current, previous, inertia_rotations)
                                if self.weights.epsilon and current is not None
                                and previous is not None else None)
        self.drift_form = drift_form
        self.inertia_form = inertia_form
        self.photometric_kw = dict(photometric or {})
        self.photometric_smoothing = int(photometric_smoothing)
        self.photometric_every = int(photometric_every)
        if self.photometric_every < 1:
            raise ValueError(f"photometric_every={photometric_every}: expected 1 or more iterations")
        self._pe_last = None         # (state, F_e, E_e) of F_e's last evaluation
        self._pe_age = 0             # calls of forces() since then, that one included
        self.photometric_move = float(photometric_move)
        if not self.photometric_move >= 0.0:
            raise ValueError(f"photometric_move={photometric_move}: expected 0 or more edge lengths")
        # photometric_move > 0: per vertex, the raw F_e and E_e of its last evaluation and the
        # position, normal and visibility row it was evaluated at
        self._pe_rows = None
        # how far a patch corner moves per unit of the normal's turn, in edge lengths
        self._pe_corner = _patch_corner(self.photometric_kw.get("size", 3),
                                        self.photometric_kw.get("spacing", 0.5))
        self.photometric_resampled = []   # vertices re-sampled per evaluation (diagnostics)
        self.drift_dead_zone = float(drift_dead_zone) * self.edge_length
        self.drift_normal = bool(drift_normal)
        self.visibility_kw = dict(visibility or {})
        self.contour_radius = float(contour_radius)
        self.repulse_rings = int(repulse_rings)
        self.scale_free_springs = bool(scale_free_springs)
        self.timings: dict[str, list] = {}
        w = self.weights.as_dict()
        if w["drift"] and flow is None:
            raise ValueError("drift weight is non-zero but no motion-flow lines were given")
        if w["inertia"] and (current is None or previous is None):
            raise ValueError("inertia weight is non-zero but q^t / q^{t-1} were not given")
        if len(frame.views) == 0 and (w["photometric"] or w["silhouette"]):
            raise ValueError(f"frame {frame.number}: no camera views to deform against")

    def smooth(self, f, passes):
        """Average a per-vertex field over each vertex's closed 1-ring, ``passes`` times.

        F_e is estimated per vertex from a patch one edge wide, and its tangential part is
        noisy from vertex to vertex; left as is it crumples the mesh locally (neighbouring
        rings interpenetrate). Averaging over the 1-ring widens the force's support to about
        the size of the patches of neighbouring vertices, which is the scale the texture can
        resolve anyway. Measured in BENCHMARKS.md (ablation row "no F_e smoothing").
        """
        mean = self.topology.ring_mean()
        for _ in range(passes):
            f = mean @ f
        return f

    def _time(self, name, t0):
        self.timings.setdefault(name, []).append(time.perf_counter() - t0)

    def refresh(self, V, cross=None, normals=None) -> MeshState:
        """Recompute visibility, contour generators and V_empty at positions ``V``.

        ``cross`` and ``normals``: :func:`core.mesh.face_cross` and
        :func:`core.mesh.vertex_normals` of ``V`` when the caller has them (the deformation
        loop computes them once per iterate)."""
        from .visibility import contour_generators, face_planes, render_depths, visible_vertices

        t0 = time.perf_counter()
        cams = self.frame.cameras
        scale = self.visibility_kw.get("scale", 1.0)
        depths = render_depths(V, self.F, cams, scale, cull_backfaces=True)
        kw = {k: v for k, v in self.visibility_kw.items() if k != "scale"}
        if kw.get("erode"):
            kw["adjacency"] = self.topology.adjacency()
        if normals is None:
            normals = vertex_normals(V, self.F, cross=cross)
        vis = visible_vertices(V, self.F, cams, depth_maps=depths, normals=normals,
                               edges_=self.edges, **kw)
        contour = None
        if self.weights.beta:
            planes = face_planes(V, self.F, cross=cross)
            contour = np.stack(map_threads(
                lambda cd: contour_generators(V, self.F, cd[0], depth=cd[1], radius=self.contour_radius,
                                              topology=self.topology.edge_faces(), planes=planes),
                zip(cams, depths)), axis=1)
        self._time("refresh", t0)
        return MeshState(vis, contour, ~row_any(vis))

    def _photometric(self, V, normals, state: MeshState):
        """Raw F_e and E_e at ``V``: every vertex, or with ``photometric_move`` > 0 only those
        whose patch may have changed since their last evaluation (see the class docstring)."""
        kw = dict(reference=self.reference, **self.photometric_kw)
        rows = self._pe_rows
        if self.photometric_move <= 0.0 or rows is None:
            Fe, Ee = _pe.photometric_force(V, normals, self.frame.views, state.visible,
                                           self.edge_length, **kw)
            if self.photometric_move > 0.0:
                self._pe_rows = (Fe.copy(), Ee.copy(), V.copy(), np.array(normals, np.float64),
                                 state.visible.copy())
            self.photometric_resampled.append(len(V))
            return Fe, Ee
        Fe, Ee, at, n_at, vis_at = rows
        moved = (row_norms(V - at) + self._pe_corner * self.edge_length * row_norms(normals - n_at)
                 > self.photometric_move * self.edge_length)
        moved |= row_any(state.visible != vis_at)
        idx = np.flatnonzero(moved)
        self.photometric_resampled.append(len(idx))
        if len(idx):
            if self.reference is not None:
                kw["reference"] = self.reference.rows(idx)
            Fe[idx], Ee[idx] = _pe.photometric_force(V[idx], normals[idx], self.frame.views,
                                                     state.visible[idx], self.edge_length, **kw)
            at[idx], n_at[idx], vis_at[idx] = V[idx], normals[idx], state.visible[idx]
        return Fe.copy(), Ee.copy()

    def forces(self, V, state: MeshState, velocity=None, normals=None) -> tuple[dict, dict]:
        """Raw (unnormalised) forces at ``V``: ``({name: (n, 3)}, extras)`` where extras holds
        ``E_e`` (n,) and ``repulsion_pairs`` when those forces are on. ``normals``: the
        vertex normals of ``V`` when the caller has them."""
        w = self.weights.as_dict()
        out, extra = {}, {}
        if normals is None:
            normals = vertex_normals(V, self.F)
        if w["photometric"]:
            t0 = time.perf_counter()
            last = self._pe_last
            if last is not None and last[0] is state and self._pe_age < self.photometric_every:
                out["photometric"], extra["E_e"] = last[1], last[2]
                extra["E_e_reused"] = True      # E_e of an earlier iterate (the energy rule skips it)
                self._pe_age += 1
            else:
                out["photometric"], extra["E_e"] = self._photometric(V, normals, state)
                if self.photometric_smoothing > 0:
                    out["photometric"] = self.smooth(out["photometric"], self.photometric_smoothing)
                self._pe_last, self._pe_age = (state, out["photometric"], extra["E_e"]), 1
            self._time("photometric", t0)
        if w["silhouette"]:
            t0 = time.perf_counter()
            out["silhouette"] = silhouette_force(V, normals, self.frame.views, state.contour,
                                                 state.visible)
            self._time("silhouette", t0)
        if w["smoothness"]:
            t0 = time.perf_counter()
            rs = scale_free_rest(V, self.springs) if self.scale_free_springs else 1.0
            out["smoothness"] = smoothness_force(V, self.springs, rest_scale=rs)
            self._time("smoothness", t0)
        if w["drift"]:
            t0 = time.perf_counter()
            # l_v, each vertex's nearest flow line, is found afresh at every iteration: searching
            # only at each refresh raised the sample's worst-frame drift from 0.94 % to 1.02 %.
            # The search reuses a vertex's line while it stays provably the nearest
            # (core.forces.drift.FlowLines.nearest, reuse): 2-19 % of the vertices are
            # searched again per iteration on the scale capture at 14,740 vertices, and the
            # frame's track is the same bit for bit (ad hoc, one frame in one process).
            out["drift"], extra["drift_lines"] = drift_force(V, self.flow[0], self.flow[1], form=self.drift_form,
                                                             dead_zone=self.drift_dead_zone,
                                                             normals=normals if self.drift_normal else None,
                                                             flow_lines=self._flow_lines, reuse_lines=True)
            self._time("drift", t0)
        if w["inertia"]:
            t0 = time.perf_counter()
            out["inertia"] = inertia_force(V, self.current, self.previous, form=self.inertia_form,
                                           prediction=self._inertia_target)
            self._time("inertia", t0)
        if w["repulsive"]:
            t0 = time.perf_counter()
            out["repulsive"], extra["repulsion_pairs"] = repulsive_force(
                V, state.empty, self.edges, self.topology.rings(self.repulse_rings))
            self._time("repulsive", t0)
        return out, extra


@dataclass
class DeformResult:
    """Outcome of :func:`deform`."""

    V: np.ndarray
    iterations: int
    converged: bool
    displacement: list = field(default_factory=list)      # max |u| per iteration, edge lengths
    displacement_percentile: list = field(default_factory=list)  # tol_percentile of |u|, same units
    force_means: dict = field(default_factory=dict)       # name -> mean raw |F| at the last iteration
    extras: dict = field(default_factory=dict)            # last E_e, repulsion pairs, ...
    state: MeshState | None = None
    seconds: float = 0.0
    timings: dict = field(default_factory=dict)           # name -> total seconds
    contacts: dict = field(default_factory=dict)          # the contact guard's counts
    energy: list = field(default_factory=list)            # mean E_e per iteration (F_e on)
    stopped_by: str = "max_iterations"    # or "displacement", "plateau", "energy", "callback"
    best_iteration: int | None = None                     # the iterate returned (energy rule)


def _patch_corner(size, spacing) -> float:
    """The distance from a vertex to its patch's corner samples, in mean edge lengths (0.71 for
    the default 3 x 3 patch 0.5 edges apart): how far a corner moves per unit of the normal's
    turn (``ForceModel``'s ``photometric_move``)."""
    return float(spacing) * (int(size) - 1) / 2.0 * 2.0 ** 0.5


def _longest_row(d) -> float:
    """``row_norms(d).max()``: the root of the largest squared length, the same number for
    one square root instead of one per row."""
    return float(np.sqrt(row_sq(d).max()))


def _undo_folds(V, Vn, u, F, cos_max, passes, n0=None):
    """Undo the step of the vertices of faces whose normal turned by more than the fold angle.

    ``n0``: the unit face normals at ``V`` when known. Returns ``(Vn, u, normals, cross)``
    with the unit face normals and :func:`core.mesh.face_cross` of the returned ``Vn`` when a
    pass found no fold left (else None, None)."""
    if n0 is None:
        n0 = face_normals(V, F)
    cn = face_cross(Vn, F)
    nn = face_normals(Vn, F, cross=cn)
    for k in range(max(1, int(passes))):
        bad = np.einsum("ij,ij->i", nn, n0) < cos_max
        if not bad.any():
            return Vn, u, nn, cn
        idx = np.unique(F[bad])
        Vn = Vn.copy()
        Vn[idx] = V[idx]
        u = u.copy()
        u[idx] = 0.0
        if k == max(1, int(passes)) - 1:
            break                      # the last pass: returned unchecked
        # only the faces of the vertices put back have changed: their cross products and
        # normals are computed again, the others' kept (the same numbers as all of them anew)
        back = np.zeros(len(V), bool)
        back[idx] = True
        f = np.flatnonzero(back[F[:, 0]] | back[F[:, 1]] | back[F[:, 2]])
        cn, nn = cn.copy(), nn.copy()
        cn[f] = face_cross(Vn, F[f])
        nn[f] = face_normals(Vn, F[f], cross=cn[f])
    return Vn, u, None, None


_HALVINGS = 4       # rounds of the contact guard that back off by halves before the old rule


class _ContactGuard:
    """The contact guard of the module docstring: keeps the mesh free of intersecting faces."""

    def __init__(self, V, F, settings: IntegratorSettings, start_pairs=None,
                 topology: MeshTopology | None = None):
        from .mesh import FaceBoxes, intersecting_pairs

        self.F = F
        self.s = settings
        self._pairs = intersecting_pairs
        self._boxes = FaceBoxes
        self.stats = {"checks": 0, "intersecting_pairs_found": 0, "vertices_held": 0,
                      "vertices_slid": 0, "full_reverts": 0, "seconds": 0.0,
                      "final_intersecting_pairs": None}
        self.last_held = np.zeros(len(V), bool)    # the vertices the last call held back
        t0 = time.perf_counter()
        self.enabled = settings.collision_every > 0
        if not self.enabled:
            start = np.zeros((0, 2), np.int64)
        elif start_pairs is not None:     # known to the caller: not tested again
            start = np.asarray(start_pairs, np.int64).reshape(-1, 2)
        else:
            start = intersecting_pairs(V, F)
        # pairs that already intersect at the start (a user template, say) are tolerated:
        # only new pairs are held back
        self.tolerated = _pair_keys(start, len(F))
        if len(start):
            self.stats["tolerated_pairs"] = int(len(start))
        self.clean = np.array(V, dtype=np.float64)
        if self.enabled:
            top = topology if topology is not None else MeshTopology(F, len(V))
            self._A = top.adjacency()
        else:
            self._A = None
        self.stats["seconds"] += time.perf_counter() - t0

    def __call__(self, V, u):
        """``(V, u)`` with colliding vertices sent back to the last clean state."""
        if not self.enabled:
            return V, u
        t0 = time.perf_counter()
        self.stats["checks"] += 1
        held = np.zeros(len(V), bool)
        V_in = V
        frac = np.ones(len(V))                 # how much of its motion since `clean` a vertex keeps
        back = float(self.s.collision_backoff)
        moved = None             # faces moved by the last round: only their pairs can change
        slide = int(self.s.collision_slide)
        boxes = None             # the faces' boxes at V, updated for the faces each round moves
        for k in range(max(1, int(self.s.collision_passes)) + slide + 1):
            boxes = self._boxes(V, self.F) if boxes is None else boxes.update(V, moved)
            P = self._pairs(V, self.F, active=moved, boxes=boxes)
            if len(self.tolerated) and len(P):
                P = P[~np.isin(_pair_keys(P, len(self.F)), self.tolerated)]
            if len(P) == 0:
                break
            if k == 0:
                self.stats["intersecting_pairs_found"] += int(len(P))
            if k < slide:
                V_next, u = self._slide(V, u, P)
                moved = self._moved_faces(V, V_next)
                moved[P.ravel()] = True        # a pair the slide left as it was is still there
                V = V_in = V_next
                continue
            if k == self.s.collision_passes + slide:   # last resort: the whole step back
                held[:] = True
                frac[:] = 0.0
                self.stats["full_reverts"] += 1
            else:
                grow = np.zeros(len(V), bool)
                grow[np.unique(self.F[P].ravel())] = True
                # rounds 0-3 halve the motion left; from round 4 (what four halvings did not
                # clear) the old rule: all the way back, with a 1-ring
                gentle = k - slide < _HALVINGS
                rings = int(self.s.collision_rings)
                for _ in range(rings if gentle else max(1, rings)):
                    grow |= (self._A @ grow.astype(np.int8)) > 0
                held |= grow
                frac[grow] = frac[grow] * back if gentle else 0.0
                frac[frac <= back ** _HALVINGS] = 0.0
            V_next = np.where((frac == 1.0)[:, None], V_in, self.clean + frac[:, None] * (V_in - self.clean))
            moved = self._moved_faces(V, V_next)
            V = V_next
            u = np.where(held[:, None], 0.0, u)
        self.last_held = held
        self.stats["vertices_held"] += int(held.sum())
        # what the last pass left (or all reverted); with tolerated pairs, not known here
        self.stats["final_intersecting_pairs"] = None if len(self.tolerated) else 0
        self.clean = V.copy()
        self.stats["seconds"] += time.perf_counter() - t0
        return V, u

    def _moved_faces(self, V, V_next):
        """(m,) bool: faces with a vertex that is not where it was."""
        ch = row_any(V_next != V)
        F = self.F
        return ch[F[:, 0]] | ch[F[:, 1]] | ch[F[:, 2]]

    def _slide(self, V, u, P):
        """Take out of each colliding vertex's motion since ``clean`` the part that goes
        through the faces it collides with; the part along them is kept."""
        C, F = self.clean, self.F
        n = face_normals(C, F)
        m = np.zeros_like(V)
        for a, b in ((P[:, 0], P[:, 1]), (P[:, 1], P[:, 0])):
            vs = F[a]                                          # (p, 3) vertices of one face
            nb = n[b]                                          # the other face's normal
            side = np.sign(np.einsum("pkj,pj->pk", C[vs] - C[F[b, 0]][:, None, :], nb))
            np.add.at(m, vs.ravel(), (side[:, :, None] * nb[:, None, :]).reshape(-1, 3))
        ln = row_norms(m)
        idx = np.flatnonzero(ln > 0)
        m = m[idx] / ln[idx, None]
        d = V[idx] - C[idx]
        dn = np.minimum(np.einsum("ij,ij->i", d, m), 0.0)
        V = V.copy()
        V[idx] = C[idx] + d - dn[:, None] * m
        u = u.copy()
        un = np.minimum(np.einsum("ij,ij->i", u[idx], m), 0.0)
        u[idx] -= un[:, None] * m
        self.stats["vertices_slid"] += int(np.count_nonzero(dn < 0))
        return V, u


def _pair_keys(P, m: int) -> np.ndarray:
    """One int64 per face pair ``(i, j)``, ``i < j`` (of ``m`` faces), for set tests."""
    P = np.asarray(P, np.int64).reshape(-1, 2)
    return P[:, 0] * np.int64(m) + P[:, 1]


def guarded_move(V, V_target, F, settings: IntegratorSettings | None = None, start_pairs=None,
                 topology: MeshTopology | None = None):
    """Move an intersection-free mesh ``V`` to ``V_target`` under the integrator's guards.

    The fold guard and the contact guard of the module docstring treat the whole move as one
    step: vertices of faces that would flip stay at ``V``, and those of intersecting faces
    slide along the contact (``collision_slide`` rounds) and back off towards ``V`` by halves
    (then all the way), so the result is free of intersecting face pairs whenever ``V`` is.
    Used to start a frame's deformation from a prediction
    (:class:`core.tracker.TrackerSettings` ``warm_start``).

    ``start_pairs`` ((p, 2) int, optional): the intersecting face pairs of ``V`` when the
    caller knows them (an empty array for a mesh a contact guard has just cleared), so that
    ``V`` is not tested again. ``topology``: :class:`core.mesh.MeshTopology` of ``F`` when
    the caller keeps one.

    Returns
    -------
    V_moved : (n, 3) float64
    held : int
        Vertices the guards kept short of ``V_target``.
    """
    s = settings or IntegratorSettings()
    V = np.asarray(V, np.float64)
    F = np.asarray(F, np.int32)
    target = np.asarray(V_target, np.float64)
    Vn = target.copy()
    u = Vn - V
    if s.fold_angle < 180.0:
        Vn, u, _, _ = _undo_folds(V, Vn, u, F, np.cos(np.radians(s.fold_angle)), s.fold_passes)
    if s.collision_every > 0:
        guard = _ContactGuard(V, F, s, start_pairs, topology)
        Vn, u = guard(Vn, u)
    held = int(np.count_nonzero(row_any(Vn != target)))
    return Vn, held


def deform(V, model: ForceModel, settings: IntegratorSettings | None = None,
           force_hook: Callable | None = None, callback: Callable | None = None,
           start_pairs=None) -> DeformResult:
    """Deform ``V`` until the forces of ``model`` are in equilibrium (Sec. 2.4 step 4).

    Parameters
    ----------
    V : (n, 3) float64
        Initial positions (not modified).
    model : ForceModel
    settings : IntegratorSettings
    force_hook : callable, optional
        ``force_hook(V, F_total, raw, state, extras) -> F_total``, applied after Eq. (1)
        (step 4.2: the texture propagation of Eq. (14) goes here). ``extras`` holds this
        iteration's ``E_e`` when F_e is on.
    callback : callable, optional
        ``callback(iteration, V, max_displacement)`` after each iteration; returning True stops.
    start_pairs : (p, 2) int, optional
        The intersecting face pairs of ``V`` when the caller knows them (empty for a mesh that
        :func:`guarded_move` or an earlier deformation's contact guard has just cleared): the
        contact guard then tolerates these without testing ``V`` again.

    Returns
    -------
    DeformResult

    Raises
    ------
    DivergenceError

    Notes
    -----
    Runs with the BLAS libraries limited to one thread (:func:`core.threads.blas_threads`).
    """
    with blas_threads():
        return _deform(V, model, settings, force_hook, callback, start_pairs)


def _deform(V, model, settings, force_hook, callback, start_pairs) -> DeformResult:
    s = settings or IntegratorSettings()
    V = np.array(V, dtype=np.float64)
    V_start = V.copy()
    e = model.edge_length
    E = model.edges
    L0max = float(row_norms(V[E[:, 1]] - V[E[:, 0]]).max())
    diag = float(np.linalg.norm(V.max(0) - V.min(0)))
    u = np.zeros_like(V)
    norm = ForceNormalizer(s.percentile, fresh=s.fresh_scale)
    t_start = time.perf_counter()
    state = None
    quiet = 0
    result = DeformResult(V, 0, False)
    guard = _ContactGuard(V, model.F, s, start_pairs, getattr(model, "topology", None))
    release = s.released_forces()
    released = np.zeros(len(V), bool)      # the vertices the guard's latest test held
    ever_released = released.copy()
    raw, extra = {}, {}
    best_E, best_V, since_best = np.inf, None, 0
    best_block = np.inf        # the plateau rule's lowest block mean so far
    window = int(s.plateau_window)
    fold_normals = None        # (positions, their unit face normals) from the fold guard
    cross = None               # (positions, their face_cross) when known (from the fold guard)
    # ForceModel's own refresh and forces take the iterate's geometry; a stand-in model or a
    # subclass that overrides them gets the plain calls
    own_model = (getattr(type(model), "refresh", None) is ForceModel.refresh
                 and getattr(type(model), "forces", None) is ForceModel.forces)
    for it in range(int(s.max_iterations)):
        if it and s.collision_every > 0 and it % s.collision_every == 0:
            V, u = guard(V, u)
            if release:
                released = guard.last_held.copy()
                ever_released |= released
        # the face cross products and vertex normals of this iterate, once for all its uses
        geo = {}
        if own_model:
            if cross is None or cross[0] is not V:
                cross = (V, face_cross(V, model.F))
            geo = {"normals": vertex_normals(V, model.F, cross=cross[1])}
        if state is None or it % max(1, s.refresh_every) == 0:
            state = (model.refresh(V, cross=cross[1], **geo) if own_model else model.refresh(V))
        raw, extra = model.forces(V, state, **geo)
        if release and released.any():
            for name in release:
                if name in raw:
                    raw[name] = zero_rows(raw[name], released)
        bad = [k for k, f in raw.items() if not np.all(np.isfinite(f))]
        if bad:
            raise DivergenceError(it, "non-finite values in the raw force(s) " + ", ".join(bad), V)
        if "E_e" in extra and not extra.get("E_e_reused"):
            Ee = np.asarray(extra["E_e"], np.float64)
            Ee = Ee[np.isfinite(Ee)]
            Em = float(Ee.mean()) if len(Ee) else np.nan
            result.energy.append(Em)
            if s.energy_patience > 0 and np.isfinite(Em):
                if Em < best_E * (1.0 - s.energy_tol):
                    best_E, best_V, since_best = Em, V.copy(), 0
                    result.best_iteration = it
                else:
                    since_best += 1
                    if since_best >= s.energy_patience:
                        # the photometric energy has stopped falling: return its best iterate
                        V, u = best_V, np.zeros_like(u)
                        result.converged, result.stopped_by = True, "energy"
                        break
        Ft = total_force(raw, model.weights, norm) if raw else np.zeros_like(V)
        if force_hook is not None:
            t0 = time.perf_counter()
            Ft = force_hook(V, Ft, raw, state, extra)
            model._time("force_hook", t0)
        u = s.momentum * u + (s.step * e) * Ft
        mag = row_norms(u)
        cap = s.max_step * e
        over = mag > cap
        u[over] *= (cap / mag[over])[:, None]
        Vn = V + u
        if s.fold_angle < 180.0:
            # the face normals of V are those of the last iteration's result when nothing
            # (the contact guard, the energy rule) has moved it since
            n0 = fold_normals[1] if fold_normals is not None and fold_normals[0] is V else None
            Vn, u, nn, cn = _undo_folds(V, Vn, u, model.F, np.cos(np.radians(s.fold_angle)),
                                        s.fold_passes, n0)
            fold_normals = (Vn, nn) if nn is not None else None
            cross = (Vn, cn) if cn is not None else None
        # divergence checks
        if not np.all(np.isfinite(Vn)):
            raise DivergenceError(it, "non-finite vertex positions", V)
        Lmax = _longest_row(Vn[E[:, 1]] - Vn[E[:, 0]])
        if Lmax > s.divergence_stretch * L0max:
            raise DivergenceError(it, f"an edge stretched to {Lmax:.4g}, more than "
                                  f"{s.divergence_stretch} x the longest initial edge ({L0max:.4g})", V)
        travel = _longest_row(Vn - V_start)
        if travel > s.divergence_travel * diag:
            raise DivergenceError(it, f"a vertex travelled {travel:.4g}, more than "
                                  f"{s.divergence_travel} x the bounding-box diagonal ({diag:.4g})", V)
        V = Vn
        mag = np.minimum(mag, cap)
        dmax = float(mag.max(initial=0.0)) / e
        dq = float(np.percentile(mag, s.tol_percentile)) / e if len(mag) else 0.0
        result.displacement.append(dmax)
        result.displacement_percentile.append(dq)
        result.iterations = it + 1
        if callback is not None and callback(it, V, dmax):
            result.stopped_by = "callback"
            break
        quiet = quiet + 1 if dq < s.tol else 0
        if quiet >= s.patience:
            result.converged, result.stopped_by = True, "displacement"
            break
        if window > 0 and (it + 1) % window == 0:
            block = float(np.mean(result.displacement_percentile[-window:]))
            if block > best_block * (1.0 - s.plateau_tol):
                result.converged, result.stopped_by = True, "plateau"
                break
            best_block = min(best_block, block)
    V, u = guard(V, u)
    result.V = V
    result.contacts = guard.stats
    if release:
        guard.stats["vertices_released"] = int(ever_released.sum())
    model.timings["contact_guard"] = [guard.stats["seconds"]]
    result.force_means = {k: float(row_norms(f).mean()) for k, f in raw.items()}
    result.extras = extra
    result.state = state
    result.seconds = time.perf_counter() - t_start
    result.timings = {k: float(np.sum(v)) for k, v in model.timings.items()}
    return result
