"""The heterogeneous deformation model (paper Sec. 2.4): the frame-to-frame tracking loop.

For frame ``t = first`` the initial elastic mesh is built (:mod:`core.initial_mesh`: the visual
hull deformed by F_e, F_s and F_i, or a given template fitted the same way; choice: a first
pass whose F_e searches along the normals, ``TrackerSettings.initial_search``, then the pass
with F_e's gradient). Then for every following frame ``t+1``:

2. *Motion vectors.* The visual hull of ``t+1`` is carved (:mod:`core.visual_hull`) and the mesh
   vertices at ``t`` are registered onto its vertices (:func:`core.motion_flow.motion_flow`),
   giving the flow lines of F_d. Choice: vertices inside the hull of ``t`` and away from its
   surface (its concavities: a sleeve's inner side, between the legs) are registered through
   their neighbours only (:func:`flow_support`; the hull of ``t`` is the one carved for the
   previous frame). The inertia prediction gives F_n: Eq. (10)'s ``2 q^t - q^{t-1}`` with
   the velocity turned by the local rotation of the surface from ``t-1`` to ``t``
   (``TrackerSettings.inertia_rotation``, an extension; off is Eq. (10)).
3. *Classification by motion* (2.3.1). The flow lines are clustered
   (:func:`core.classify.classify_motion`); each rigid cluster's flow ends are replaced by one
   common rotation and translation (:func:`core.classify.rigidify`) and the springs inside it
   are made ``stiffen`` times stiffer. Choice: only the flow lines are clustered; the inertia
   prediction is already a per-vertex extrapolation and is left as it is.
4. *Deformation.* :func:`core.deform.deform` moves the vertices along Eq. (1) until equilibrium;
   at every iteration, step 4.2 applies the texture classification (2.3.2): vertices whose
   texture is significant by Eq. (13) lead their geodesic surroundings by Eq. (14)
   (:func:`core.classify.propagate_forces`). Significance is re-evaluated whenever visibility
   is refreshed.
5. The result is the shape at ``t+1``; the vertex displacements are the motion.

Choices the paper leaves open, made here (and measured in BENCHMARKS.md):

* The springs' natural lengths are those of the initial elastic mesh (frame ``first``) for the
  whole track, so the mesh keeps its intrinsic shape and errors do not accumulate in the rest
  state.
* The C_v0 textures of Eq. (3) are sampled once per frame at the mesh of ``t`` in the images of
  ``t`` (:func:`core.forces.photometric.reference_textures`).
* An extension, not a choice the paper leaves: the first frame's textures, sampled at the
  initial elastic mesh, join the C_v0 terms (``TrackerSettings.anchor_weight``; 0 is the
  paper's Eq. (3)), so that textured surface is pulled back to where it started.
* ``T`` of Eq. (13) is ``texture_threshold`` in the units of :attr:`core.forces.View.gradient`
  (grey levels in [0, 1] per pixel); the neighbourhood of Eq. (14) extends
  ``propagation_radius`` mean edge lengths and D_g is measured in mean edge lengths.

The tracker never reads files: it is handed frames by a ``get_frame(number) -> Frame`` callable
(:class:`core.observations.FrameLoader` for captures on disk). :func:`track` is a generator of
per-frame results; :func:`run` adds checkpoints, the track file and the diagnostics file.
"""
from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterator

import numpy as np

from . import classify as _cls
from .deform import DivergenceError, ForceModel, IntegratorSettings, deform, guarded_move
from .forces import Frame, ForceWeights
from .forces import photometric as _pe
from .forces.inertia import local_rotations
from .forces.smoothness import Springs, springs_for_mesh
from .initial_mesh import fit_template, initial_mesh
from .mesh import MeshTopology, is_manifold, vertex_normals
from .metrics import self_intersection_count, silhouette_iou, triangle_index
from .motion_flow import flow_target, hull_support, motion_flow
from .visibility import render_depths, visible_vertices
from .threads import Prefetch, blas_threads, map_threads, run_beside
from .visual_hull import HullError, visual_hull_mesh
from .rowops import row_norms

__all__ = ["TrackerSettings", "FrameResult", "TrackError", "initial_state", "track_frame",
           "track", "run", "flow_hull", "flow_support", "first_frame_textures"]


class TrackError(RuntimeError):
    """Tracking stopped at a frame; ``frame`` names it, ``done`` holds the frames finished."""

    def __init__(self, message: str, frame: int | None = None, done=()):
        super().__init__(message)
        self.frame = frame
        self.done = list(done)


#: values of :attr:`TrackerSettings.warm_start`
WARM_STARTS = ("none", "flow")


@dataclass
class TrackerSettings:
    """Every parameter of a tracking run (all saved with the checkpoint's parameter hash).

    Lengths are in mean edge lengths of the mesh unless stated otherwise.
    """

    weights: ForceWeights = field(default_factory=ForceWeights)
    # tol 0.03 edge lengths: on the sample the 99th-percentile step of a frame's deformation
    # settles at a noise floor of 0.02-0.025 edge lengths (F_e against F_i), so the integrator's
    # default 0.01 would never be reached and every frame would run to max_iterations.
    # max_iterations 25: frames rarely meet the tolerance. With each frame starting from the
    # motion flow's prediction (warm_start) the mesh starts near its place, and 25 iterations
    # tracked as well as 40, with 25/40 of the deformation's work: a frame of the scale
    # capture at 14,723 vertices took 6.9 s against 9.4 s (ratio 0.73; frames 1-2 twice each
    # in one process, alternating; ad hoc at 0278cfe). Worst-frame drift (%) from the
    # sensitivity section's five starts (unjittered, seeds 1, 2, 3; ground truth), 25 against
    # 40 (ad hoc at 768a955 on an AMD EPYC host, the same frame-0 meshes as BENCHMARKS.md at
    # 6ab70a8): kimono-full 0.92, 0.93, 0.92, 0.93, 0.84 against 0.93, 0.94, 0.95, 0.93, 0.88;
    # crossing-full 0.85, 0.92, 0.79, 0.83, 0.83 against 0.78, 0.76, 0.82, 0.81, 0.72. So the
    # worst of the ten, 0.93 against 0.95, with minimum IoU 0.957 or more either way; crossing
    # is worse on average by 0.07 % of the height, kimono better by 0.03 (BENCHMARKS.md's
    # sensitivity section at 0278cfe, with 25, reproduced these runs exactly). 20 iterations,
    # unjittered: kimono-full 0.95, crossing-full 0.93. 22 against 25, the five starts in the
    # same order (ad hoc at 3240068, after the speed-ups of docs/method.md): kimono-full 0.92,
    # 0.99, 0.92, 0.90, 0.87 against 0.89, 0.94, 0.88, 0.92, 0.87; crossing-full 0.84, 0.94,
    # 0.87, 0.92, 0.88 against 0.82, 0.88, 0.88, 0.83, 0.88: 0.99 % from one start leaves no
    # margin, for 12 % of the deformation's work. Before the flow start (the paper's
    # loop, from the mesh of t) 40 were needed: on the small sample and kimono captures 40
    # tracked as well as 80 (the ablation row "80 iterations" in BENCHMARKS.md), and 28
    # or 20 raised crossing-full's worst-frame drift from 0.89 % to 1.26 % and 1.66 %
    # (docs/method.md). BENCHMARKS.md's whole-capture variant "40 iterations" measures 40
    # against the other defaults.
    # The plateau rule (core.deform; plateau_window=5, plateau_tol=0.1) stops a frame once its
    # steps no longer fall, after 15-25 iterations on the full-size captures, but is off: the
    # drift it leaves grows over the frames. From the sensitivity section's five starts
    # (unjittered, seeds 1, 2, 3; ground truth), kimono-full 0.93, 0.92, 0.94, 0.91; 1.06 %
    # and crossing-full 1.14, 1.25, 1.30, 1.17; 1.15 % (against 0.93, 0.94, 0.95, 0.93; 0.88
    # and 0.78, 0.76, 0.82, 0.81; 0.72 % with 40, the default then), though within a frame
    # the drift after 15 iterations was within 0.03 % of the height of that after 40 (ad hoc
    # at commit 768a955 on an AMD EPYC host; BENCHMARKS.md, whole-capture variant "stop at the
    # step's plateau").
    # fresh_scale: F_s normalised afresh at every iteration (core.forces, "F_s afresh").
    # collision_slide=1, collision_release="drift+silhouette": the contact guard lets
    # colliding vertices slide along what they touch, and the vertices its latest test held
    # lose F_d and F_s until its next test (core.deform, "Contact guard"). Over whole
    # captures against the guard without them: BENCHMARKS.md, "Whole-capture variants", row
    # "contact guard without sliding or releasing". Ad-hoc runs from the same frame-0 meshes
    # (worst-frame drift / minimum IoU; flow damping 0.05 then, drift dead zone 2 unless
    # said): kimono-full 1.41 % / 0.912 without either, 1.31 % / 0.926 sliding only,
    # 1.23 % / 0.931 sliding and releasing F_d from every vertex held so far in the frame;
    # with dead zone 3, releasing F_d and F_s that way 1.16 % / 0.948 but crossing-full
    # 1.36 % (against 1.19 % with F_d alone), released until the next test only (the
    # default) 1.16 % / 0.949 and crossing-full 1.25 % / 0.963.
    integrator: IntegratorSettings = field(default_factory=lambda: IntegratorSettings(
        max_iterations=25, tol=0.03, fresh_scale="silhouette", collision_slide=1,
        collision_release="drift+silhouette"))
    # The intra-frame deformation of frame 0 stops by the energy rule (core.deform: mean E_e
    # without a new low by 0.5 % for 4 iterations; it returns the best iterate), within 60.
    # The displacement rule was never met within 150 on the small captures; the sample's
    # frame-0 mesh by the energy rule, after 60 and after 150 iterations is compared in
    # BENCHMARKS.md (issue 3).
    initial_integrator: IntegratorSettings = field(default_factory=lambda: IntegratorSettings(
        max_iterations=60, energy_patience=4))
    # Frame 0's deformation first searches along the normals (core.forces.photometric,
    # "Search along the normal", as in [1]) within +- initial_search mean edge lengths in
    # initial_search_steps steps on each side, then goes on with F_e's gradient, whose reach
    # is only about half a patch. 0: the gradient alone. The visual hull leaves parts of the
    # subject more than an edge inside it where no silhouette carves (kimono-full's sleeves,
    # 0.83 edges on average along their normals), which the gradient alone never reaches.
    # Measured ad hoc (frame-0 mean distance to the ground truth, % of the height; the
    # gradient alone -> search then gradient): kimono-full 0.401 -> 0.178 (its sleeves
    # 1.21 -> 0.35), crossing-full 0.096 -> 0.096, the sample 0.107 -> 0.112. The search
    # alone, without the gradient after it, left the sample at 0.177 (it follows noise where
    # E_e is flat); +- 2 edges reached kimono's sleeves less well (0.61 with the search alone
    # against 0.38 with +- 3). BENCHMARKS.md's issue-3 section times frame 0.
    # The search is what made frame 0 slow at 1024x768: on dome-lkB (20 cameras, 19,654
    # vertices) the search pass took 50.9 s of 62.0 (hull 4.7 s, gradient pass 4.1 s; Intel
    # Xeon host, ad hoc, one run; BENCHMARKS.md's issue-3 section times the whole, and
    # `./emc bench --captures none --skip-speed --set NAME=VALUE --out-dir DIR --report FILE`
    # times it with a setting). Since commit 5858024 it scores the 25 offsets only for the
    # pairs that pass at the middle and outermost ones (core.forces.photometric,
    # _search_cameras; same result): on an AMD EPYC host frame 0 went from 41.9 to 16.8 s,
    # the search pass 7.4 s of it (ad hoc, one run each). The timings below are from
    # before.
    # Measured ad hoc and not adopted: initial_search_steps=6 (13 offsets, 0.5 edge lengths
    # apart, instead of 25) took dome-lkB's frame 0 to 27.5 s (search pass 18.0 s, final mean
    # E_e 1.476 against 1.501); frame-0 error (mean distance to the ground truth, % of the
    # height) kimono-full 0.183 against 0.178 (sleeves 0.37 / 0.35), crossing-full 0.098 /
    # 0.096, the sample 0.110 / 0.112. Tracked from that frame-0 mesh (worst-frame drift %, unjittered, the sensitivity
    # section's seeds 1, 2, 3, from the ground truth): kimono-full 0.95, 1.01, 1.00, 1.02, 1.41
    # and crossing-full 0.84, 0.96, 1.00, 0.89, 1.18, against 0.96, 0.95, 0.99, 1.00, 0.88 and
    # 0.89, 0.93, 0.77, 0.71, 0.92 from the defaults' (BENCHMARKS.md, sensitivity section): it
    # tracks worse, so it is not the default. Not enough for issue 3's 10 s either way.
    initial_search: float = 3.0
    initial_search_steps: int = 12
    # F_e (the search included) evaluated afresh at every initial_photometric_every-th
    # iteration of frame 0's passes, reused between (as photometric_every does for tracking);
    # the energy rule judges the fresh evaluations only. 1: every iteration (the default).
    # Ad hoc (as above): 2 took dome-lkB's frame 0 from 62.0 to 45.8 s (the search pass ran
    # 29 iterations instead of 24, the energy rule seeing half as many evaluations); frame-0
    # error kimono-full 0.183, crossing-full 0.103, the sample 0.118 (against 0.178, 0.096,
    # 0.112). 5 (one evaluation per visibility refresh) never met the energy rule within the
    # 60 iterations and left the sample at 0.184 and kimono-full at 0.215.
    initial_photometric_every: int = 1
    vertices: int = 5000                 # frame-0 mesh vertex count (visual hull remeshed)
    hull_resolution: int = 96            # voxels along the hull's longest side
    hull_tolerance: int = 0              # cameras that may reject a hull voxel (bad masks)
    flow_hull_resolution: int = 64       # per-frame hulls for the motion flow
    # Capture volume [[x0, y0, z0], [x1, y1, z1]] (world units) that clips every visual hull
    # (core.visual_hull: a floor, the studio's volume); None: found from the silhouettes.
    hull_bounds: list | None = None
    visibility_scale: float = 0.5        # depth maps at this fraction of the image size
    # C_v eroded by this many rings on the mesh during tracking (core.visibility,
    # visible_vertices ``erode``; the paper's C_v is 0): a camera no longer counts for a vertex
    # within that many rings of a vertex it faces but the depth test hides, so that F_e's
    # patch does not straddle an occluding contour. The depth test ignores occluders nearer
    # than an edge length in depth, so where two parts touch (crossing's legs from frame 9)
    # the vertices just under the other leg still "saw" the camera, and F_e dragged them with
    # the other leg's motion: the legs slid along and twisted about their axes against each
    # other. The textures of t and of the first frame use the same C_v; frame 0's deformation
    # does not. Measured ad hoc from the bench's frame-0 meshes at 73f1f81 (worst-frame drift
    # %, unjittered, jittered seeds 1-3, from the ground truth): crossing-full 0.89, 0.93, 0.78,
    # 0.71, 0.92 (mean 0.85) against 1.07, 1.08, 1.11, 1.10, 1.03 (mean 1.08) with 0;
    # kimono-full 0.96, 0.95, 0.99, 1.00, 0.88 (mean 0.96) against 0.95, 1.01, 0.97, 0.90, 0.84
    # (mean 0.94); the sample 0.50 against 0.49; minimum IoU 0.969 / 0.962 unjittered.
    # 2 rings: crossing-full 0.80, 0.88, 0.76, 0.75, 0.72, kimono-full 1.00, 0.96, 0.99,
    # 0.99, 0.93 (1 kept: kimono no better, a smaller departure from the paper's C_v).
    # Eroding around every vertex the camera does not see (the rim of the silhouette too)
    # gave crossing-full 0.85, 0.97, 0.85, 1.03, 1.16 and kimono-full 0.98, 1.02, 0.95, 0.97,
    # 0.94. BENCHMARKS.md, "Whole-capture variants", row "the paper's C_v: no erosion".
    # Frame 0's deformation eroded the same way (ad hoc, not adopted): frame-0 error (mean
    # distance to the ground truth, % of the height) kimono-full 0.170 against 0.178,
    # crossing-full 0.094 / 0.096, the sample 0.109 / 0.112; tracked from those meshes (the
    # five starts as above) kimono-full 0.97, 0.91, 0.94, 0.93, 0.86 but crossing-full 0.86,
    # 1.08, 1.14, 0.84, 0.93, against the sensitivity section's 0.96, 0.95, 0.99, 1.00, 0.88
    # and 0.89, 0.93, 0.77, 0.71, 0.92.
    visibility_erode: int = 1
    drift_form: str = "end"              # see core.forces.drift
    inertia_form: str = "end"            # see core.forces.inertia
    classify_motion: bool = True         # 2.3.1 on/off
    stiffen: float = _cls.DEFAULT_STIFFEN_FACTOR
    texture_propagation: bool = True     # 2.3.2 / Eq. (14) on/off
    texture_threshold: float = 0.02      # T of Eq. (13)
    propagation_radius: float = 3.0      # Eq. (14) neighbourhood, mean edge lengths
    # Pixel coverage of the diagnostic IoU: 1 samples pixel centres (exact for the rendered
    # mesh, 1.0 s per frame at 15 cameras 1024x768 and 15k vertices; 2 took 2.7 s). The
    # benchmark scores IoU itself with 4 x 4 coverage (core.metrics.silhouette_ious).
    iou_supersample: int = 1
    photometric_smoothing: int = 2       # 1-ring averaging passes on F_e (core.deform.ForceModel)
    # F_e is evaluated afresh at every photometric_every-th iteration of a frame's deformation
    # and whenever visibility is refreshed (core.deform.ForceModel); the iterations between
    # reuse the last F_e (and E_e). The paper's loop re-evaluates every force at every
    # iteration (1). F_e is the costliest force (sampling a patch per vertex and camera) and
    # changes little between two iterations (a vertex moves by 0.01 to 0.1 mean edge lengths
    # per iteration, its patch spans one): with 2 a frame takes 24 evaluations instead of 40.
    # Worst-frame mean drift (%; unjittered, the sensitivity section's seeds 1, 2, 3, from the
    # ground truth), 1 (BENCHMARKS.md at f10ff94) -> 2 (ad hoc, c0ae313 with this option,
    # from the same frame-0 meshes): crossing-full 0.99, 0.98, 1.06, 0.96, 1.14 -> 0.96, 0.93,
    # 1.02, 1.01, 1.08; kimono-full 0.98, 0.94, 1.04, 0.98, 0.91 -> 0.97, 0.96, 1.01, 0.99,
    # 0.89 (seed 2's minimum IoU 0.937 -> 0.948); the sample 0.48 -> 0.49. Not adopted, ad
    # hoc likewise: 3 (crossing-full 1.18, 1.13, 1.03, 0.99, 1.02), reusing F_d the same way
    # (1.26, 1.16, 1.18, 1.08, 1.02) and refreshing visibility every 10 iterations instead of
    # 5 (1.05, 1.10, 1.02, 1.02, 1.21). One frame of the scale capture, both rates in one
    # process: 0.87 times the time of 1 at 14,735 vertices (3 repeats), 0.71 at 34,139 (2).
    # BENCHMARKS.md at a555f1e (this default; its variant "the paper's loop" is 1), worst-frame
    # drift 2 against 1: the sample 0.49 / 0.48 %, kimono-full 0.95 / 0.97 %, crossing-full
    # 1.07 / 1.16 %. Those crossing-full figures differ from the ad-hoc ones above only by
    # 46c2c28, which changed the inertia rotations by 7e-13: from the unjittered frame-0 mesh,
    # 2 gives 0.96 % with the rotations before it and 1.07 % after (ad hoc; the frames agree
    # to 0.01 % up to frame 10). Crossing-full's worst frame is that sensitive. 3 again with
    # the flow start and flow support at t+1 (ad hoc at 768a955, the same five starts):
    # kimono-full 1.05, 0.97, 0.95, 0.95, 0.93 (the unjittered start fails) and crossing-full
    # 0.89, 0.80, 0.87, 0.79, 0.74, against 0.93, 0.94, 0.95, 0.93, 0.88 and 0.78, 0.76,
    # 0.82, 0.81, 0.72 with 2.
    photometric_every: int = 2
    # F_e re-sampled at an evaluation only for the vertices whose patch moved by more than
    # this many mean edge lengths since their own last evaluation (the vertex's displacement
    # plus its normal's turn times the distance to the patch's corners), or whose visibility
    # changed (core.deform.ForceModel); the others keep their last F_e. 0 re-samples every
    # vertex, as the paper's loop does, and is the default. A vertex's patch spans one edge
    # and moves by 0.005 to 0.1 edges between two evaluations late in a frame (median; scale
    # capture at 14,723 vertices), so most of them are sampled again where they were. With
    # 0.1, 48 % of the vertex evaluations were made (the rest reused) and F_e's stage took
    # 0.58 s per frame against 0.98 s (0.05: 62 %, 0.76 s), the frames 0.91 of the time (1.06
    # with 0.05, the host's noise; ad hoc at 39b00d1, scale capture, 4 frames three times
    # each, the values taking turns in one process). Against 39b00d1 (this option at 0) in one
    # process (tools/compare_commits.py,
    # docs/benchmarks/experiments/compare_39b00d1_move.json): frames 0.955 of the time at
    # 14,723 vertices and 0.948 at 34,123, F_e's stage 0.72 against 1.09 s and 1.37 against
    # 2.14 s per frame. Tracking, from the bench's frame-0 meshes (ad hoc at 39b00d1, ./emc
    # bench --captures sample,kimono,crossing --skip-ablations --skip-variants --skip-issue3
    # --skip-speed --set photometric_move=V), worst-frame mean drift (%) of the unjittered
    # start and the sensitivity section's seeds 1, 2, 3 (and from the ground truth), 0 -> 0.05
    # -> 0.1: kimono-full 0.96, 0.88, 0.98, 0.89 (0.88) -> 0.91, 0.87, 0.91, 0.88 (0.92) ->
    # 0.90, 0.92, 0.92, 0.93 (0.89); crossing-full 0.80, 0.81, 0.83, 0.93 (0.84) -> 0.85,
    # 0.91, 0.87, 0.79 (0.79) -> 0.79, 0.92, 0.76, 0.88 (0.75), legs apart in all 6 fused
    # frames; the sample 0.64 -> 0.63 -> 0.62. The minimum IoU stayed 0.954 or more (0.941 at
    # 0.05 from the ground truth, where 0 gave 0.951). The texture error rose with 0.1 on the
    # sample (179 against 166) and crossing-full (120 against 115), not on kimono-full (319
    # each).
    # The ablations (kimono-full, frames 0-4, AMD EPYC family 25 host at 9507e58) settle it:
    # with 0.1 the full model's texture error was 306.2 against 298.9 with Eq. (14) off, so
    # the paper's (14) claim did not reproduce; with 0 it is 286.0 against 316.6, and it does
    # (docs/benchmarks/experiments/ablations_photometric_move0{,1}_9507e58.json). On that
    # host the whole captures' worst-frame drift was 0.62, 0.89, 0.75 % with 0 against 0.68,
    # 0.90, 0.74 % with 0.1 (sample, kimono-full, crossing-full). Five per cent of a frame's
    # time does not pay for a texture error 7 % higher, so 0 is the default and 0.1 a
    # setting for quicker runs (BENCHMARKS.md's variant "F_e re-sampled only where a patch
    # moved").
    photometric_move: float = 0.0
    # Mean edge lengths around a flow line's end where F_d is zero (core.forces.drift). The
    # geometric motion flow is uncertain along the surface by about half the motion; with no
    # dead zone its error is what the mesh drifts by. 3 edge lengths let F_e place vertices
    # within that uncertainty while F_d still guides motions larger than that. Measured in
    # BENCHMARKS.md (ablation rows "drift dead zone 0" and "drift dead zone 1", over the first
    # five frames). The whole-capture variant "drift dead zone 2", in BENCHMARKS.md at f10ff94
    # (its row went when photometric_every's came): worst-frame drift 0.48 % on the sample,
    # 0.97 % on kimono-full, 0.98 % on crossing-full (legs apart at 5 of its 6 fused frames,
    # 6 with 3), against 0.48, 0.98 and 0.99 % with 3. On the small sample, 0.5, 1, 2
    # and 3 edge lengths left 1.76, 0.97, 0.84 and 0.84 % of the height of mean drift at the
    # last frame. Over whole captures, ad-hoc runs from the same frame-0 meshes with the
    # contact guard's sliding and releasing F_d on (flow damping 0.05 then): 2, 3 and 4 edge
    # lengths gave 1.35, 1.19 and 1.17 % worst-frame drift on crossing-full (its uniform legs
    # slide along the flow's error), 1.23, 1.25 and 1.27 % on kimono-full, 0.77 % each on the
    # sample. How much of that is the flow's error (ad hoc, crossing-full, from the same
    # frame-0 mesh, at commit a4a5998): with the ground truth's motion of each vertex's bound
    # point as the flow (an oracle), the worst-frame drift is 0.88 % with no dead zone but
    # 1.87 % with 3 edge lengths; with the registration's flow and no dead zone it is 2.05 %
    # (1.35 % with 3). A flow as good as the truth would need no dead zone; this one does.
    # Tried and not adopted: 2.5 (at ddc8ee4, where it was the default, the whole benchmark
    # but the ablations, issue 3 and speed: docs/benchmarks/experiments/drift-dead-zone-2.5/).
    # From the defaults' frame-0 meshes it beat 3 (kimono-full 0.94 against 0.97 %,
    # crossing-full 1.13 against 1.26 %, legs apart 6 of 6), but from the jittered frame-0
    # meshes of the sensitivity section it did not: crossing-full 1.35, 1.36, 1.35 % against
    # 1.32, 1.34, 1.20 with 3, and from the ground truth 1.33 against 1.13 % (kimono-full
    # 0.91, 1.00, 0.98 against 0.98, 1.00, 0.95; from the ground truth 0.94 against 0.87).
    # The first gain was within the spread a start 1e-6 away gives. (Its whole-capture variant
    # row went when inertia_rotation's came, to keep the benchmark's length; that report
    # stands as it ran.)
    drift_dead_zone: float = 3.0
    # Motion-flow support (core.motion_flow, "Support"): vertices of the mesh at t farther than
    # this many voxels of the flow hull from the visual hull of t lie in its concavities and
    # have no match on the hull of t+1; their own matches are ignored and they move with their
    # neighbours. 0: every vertex is registered (the paper's plain registration). Measured in
    # BENCHMARKS.md (ablation row "flow support off").
    flow_support: float = 0.15
    # The same on the hull of t+1, for where the vertices are expected there (Eq. (10)'s
    # prediction 2 q^t - q^(t-1); core.tracker.flow_support): a vertex predicted inside that
    # hull farther than this many voxels from its surface will be hidden where two parts
    # touch, and its nearest hull points are on the surface bridging the contact. 0: off;
    # default 0.5 voxels. On crossing-full's tracked meshes at 73f1f81, frames 10 -> 11 (the
    # legs touch), the flow's mean error on the legs' vertices within 3 % of the height of the
    # other leg fell from 6.2 and 6.1 % of the height to 1.2 and 1.4 % with 0.5 voxels
    # (ad hoc, against the ground truth's motion); BENCHMARKS.md's "Motion flow" tables give
    # it per capture (column "support at t and t+1"). Tracked (ad hoc, the five starts of
    # visibility_erode's comment, with visibility_erode=0) crossing-full's mean fell from 1.08 to 1.01 % but
    # kimono-full's rose from 0.94 to 0.96 %: crossing-full 1.09, 1.01, 0.91, 1.02, 1.03,
    # kimono-full 0.97, 0.99, 1.03, 0.94, 0.88; with visibility_erode=1 too,
    # eroding around every unseen vertex (not adopted, see there) crossing-full 1.01, 0.98,
    # 0.99, 0.94, 1.22, kimono-full 1.04, 0.98, 0.99, 0.99, 0.85. With the start from the
    # flow (warm_start="flow", below) the flow's errors at a contact enter each frame's
    # start, and dropping the lines hidden at t+1 paid on both captures, at every one of the
    # sensitivity section's five starts (unjittered, seeds 1, 2, 3; ground truth;
    # worst-frame mean drift %, 0 -> 0.5; ad hoc at bbb22a8 with bench.jittered_start /
    # bench.truth_start, the unjittered start from BENCHMARKS.md's whole-capture variant at
    # d770d78): crossing-full 0.96, 0.955, 0.995, 0.999, 0.78 -> 0.78, 0.76, 0.82, 0.81,
    # 0.72; kimono-full 0.94, 0.99, 0.96, 0.96, 0.91 -> 0.93, 0.94, 0.95, 0.93, 0.88 (minimum
    # IoU 0.955 or more); the sample 0.60 -> 0.62. Hence 0.5. Row "no flow support at t+1"
    # in "Whole-capture variants" measures 0 against the other defaults.
    flow_support_next: float = 0.5
    # F_d's dead zone on its tangential part only (core.forces.drift): the registration is
    # uncertain along the surface, not across it. Measured in BENCHMARKS.md (ablation row
    # "isotropic drift dead zone").
    drift_normal: bool = True
    # Where each frame's deformation starts (the paper's loop leaves it open): "flow" (the
    # default) at the motion flow's line ends (rigid clusters' fitted motion included), moved
    # there through the fold and contact guards (core.deform.guarded_move); "none" at the mesh
    # of t, as the paper's loop reads. From the mesh of t, motions smaller than the drift dead
    # zone are left to the photometric force, and where it cannot place a vertex the mesh lags
    # (kimono's sleeves and skin); from the flow, the mesh keeps whatever the flow got wrong
    # along the surface where no texture can correct it (crossing's uniform legs slide along
    # their axes). Worst-frame mean drift (%) from the sensitivity section's five starts
    # (unjittered, seeds 1, 2, 3; ground truth), "none" -> "flow", on the AMD EPYC host
    # (BENCHMARKS.md's sensitivity section: for "none" the report at 5858024, for "flow" the
    # one at d770d78, which made it the default; both with flow_support_next=0, before it
    # became 0.5, see there): kimono-full
    # 1.010, 1.041, 1.037, 1.005, 0.947 -> 0.940, 0.992, 0.957, 0.965, 0.909; crossing-full
    # 0.92, 0.79, 0.77, 0.93, 0.82 -> 0.96, 0.955, 0.995, 0.999, 0.78; the sample (unjittered)
    # 0.49 -> 0.60. "none" fails the 1 % criterion on kimono-full from four starts of five,
    # "flow" passes it from all five on both captures, with crossing-full's margin narrower:
    # hence "flow". (On
    # the earlier Intel host, from the unjittered starts alone, "flow" was about the same as
    # "none" on kimono and worse on the sample and crossing.) Not adopted, ad hoc at 02729ef
    # from the same five frame-0 meshes (bench.jittered_start, bench.truth_start): the flow's
    # displacement along the vertex normal only (its reliable part, as for F_d's
    # dead zone): kimono-full 1.035, 1.084, 1.095, 1.089, 1.039, crossing-full 1.49, 1.33,
    # 1.50, 1.41, 1.38; half of the flow's displacement: kimono-full 1.105 and 1.076 from the
    # unjittered start and seed 1 (stopped there).
    # BENCHMARKS.md's whole-capture variant "the paper's loop: start at the mesh of t"
    # measures "none" against the other defaults. Its cost: on the scale capture at 14,723
    # vertices, frames 1-3 tracked twice with each value in one process (alternating, from
    # one frame-0 mesh; ad hoc at 8226ca1), "flow" took 12.5 s per frame against 11.5 s
    # (medians of six frames, ratio 1.09; the frames ranged 9.1-12.7 s with "none"), every
    # frame running its 40 iterations either way.
    warm_start: str = "flow"
    # Levenberg-Marquardt damping of the motion flow's coarse rigid solves
    # (core.motion_flow.motion_flow ``damping``; its docstring says what larger values trade:
    # 0.5 recovers less of a known rotation than the function's default 0.05). The tracker
    # uses 0.5: less guessing along weakly constrained directions (a limb's axis) tracked
    # every benchmarked capture better over its whole length, in two sessions' whole-capture
    # variants (BENCHMARKS.md, "Whole-capture variants", row "flow damping 0.05"). At commit
    # c88da97, with 0.05 the default: sample 0.78 -> 0.77 % worst-frame drift, kimono-full
    # 1.16 % / 0.9486 minimum IoU -> 1.15 % / 0.9631, crossing-full 1.25 % / 0.9629 -> 1.21 % /
    # 0.9664, legs apart at 6 of 6 fused frames either way.
    flow_damping: float = 0.5
    # The first frame's textures in Eq. (3), an extension of the paper: its Eq. (3) compares
    # t+1 with t only, so nothing ties a vertex to what it looked like at the start and every
    # frame's error stays in the track (about 0.05 to 0.1 % of the height per frame on the
    # benchmark captures). With anchor_weight > 0 the first frame's textures, sampled at the
    # rest mesh (its visibility, its normals' tangent frames, the patch spacing of the mesh
    # of t), join the C_v0 terms, each counted anchor_weight times; 0 is the paper's Eq. (3).
    # The first frame's images stay in memory for the whole run.
    # Measured ad hoc, tracking kimono-full and crossing-full from their frame-0 meshes of
    # commit 2ec3d5f (before initial_search; worst-frame mean drift, %; the paper's form
    # 1.135 / 1.353, noise about 0.04 / 0.24): weight 1 1.10 / 1.21 (1.07 / 1.08 with
    # the rest mesh's patch spacing at every frame), 0.5 1.07 / 1.33, 2 1.09 / 1.19
    # (both with the rest mesh's spacing). Kimono's body and skin improve, its sleeves (1.2 %
    # off the ground truth at frame 0 then, their first-frame textures inconsistent) got
    # worse; leaving out vertices whose first-frame E_e exceeds 1: 1.06 / 1.27. A tangent
    # frame carried by each vertex's 1-ring rotation since the first frame (a patch that
    # turned compares with its texture unturned) did no better: 1.09 / 1.22. From the
    # frame-0 mesh of initial_search (below), kimono-full 1.075 -> 0.971 with weight 1.
    # BENCHMARKS.md's whole-capture variant "the paper's Eq. (3)" measures it with the other
    # defaults. Weight 2 at commit 5858024 (AMD EPYC host, ad hoc as for max_iterations
    # above): kimono-full 1.092 % from the unjittered start and 1.059 % from seed 1, against
    # 1.010 and 1.041 % with weight 1.
    anchor_weight: float = 1.0
    # F_n's prediction turns each vertex's velocity by the rotation of the surface around it
    # from t-1 to t, q^t + R_v (q^t - q^{t-1}) (core.forces.inertia.local_rotations over the
    # vertex's inertia_rings-ring), an extension of the paper; False is its Eq. (10),
    # 2 q^t - q^{t-1}. Eq. (10) carries a point on a rotating part along the tangent of its
    # arc, outwards from the pivot: a swinging leg's points are predicted lower along the leg
    # every frame, and on crossing-full's untextured legs (the drift dead zone leaves their
    # motion along the surface to F_n) the mesh slid down them by about 1 % of the height by
    # frame 9. The turned velocity follows the arc, and is Eq. (10) where the surface only
    # translates. BENCHMARKS.md at f10ff94 (worst-frame mean drift, %; Eq. (10), from the
    # previous report -> turned; unjittered, seeds 1, 2, 3, from the ground truth):
    # crossing-full 1.26, 1.32, 1.34, 1.20, 1.13 -> 0.99, 0.98, 1.06, 0.96, 1.14;
    # kimono-full 0.97, 0.98, 1.00, 0.95, 0.87 -> 0.98, 0.94, 1.04, 0.98, 0.91, but its
    # seed 2 ends with a minimum IoU of 0.937 (0.9525 before; the others 0.952 to 0.962);
    # the sample 0.51 -> 0.48. The whole-capture variant "the paper's Eq. (10)" is the
    # other defaults with this off.
    inertia_rotation: bool = True
    # The neighbourhood of the rotations' fits: the vertex and its inertia_rings-ring. Ad hoc
    # on crossing-full: 1, 2 and 4 rings gave 1.05, 0.99 and 1.03 % worst-frame drift.
    inertia_rings: int = 2

    def __post_init__(self):
        if not self.anchor_weight >= 0:
            raise ValueError(f"anchor_weight={self.anchor_weight!r}: expected a weight >= 0")
        if int(self.inertia_rings) < 1:
            raise ValueError(f"inertia_rings={self.inertia_rings!r}: expected 1 or more rings")
        if int(self.initial_photometric_every) < 1:
            raise ValueError(f"initial_photometric_every={self.initial_photometric_every!r}: "
                             "expected 1 or more iterations")
        if int(self.photometric_every) < 1:
            raise ValueError(f"photometric_every={self.photometric_every!r}: expected 1 or more "
                             "iterations")
        if int(self.visibility_erode) < 0:
            raise ValueError(f"visibility_erode={self.visibility_erode!r}: expected 0 or more rings")
        if not self.flow_support_next >= 0:
            raise ValueError(f"flow_support_next={self.flow_support_next!r}: expected 0 (off) or "
                             "a tolerance in voxels > 0")
        if self.warm_start not in WARM_STARTS:
            raise ValueError(f"warm_start={self.warm_start!r}: expected one of "
                             f"{', '.join(WARM_STARTS)}")

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "TrackerSettings":
        d = dict(d)
        if "weights" in d and isinstance(d["weights"], dict):
            d["weights"] = ForceWeights(**d["weights"])
        for k in ("integrator", "initial_integrator"):
            if k in d and isinstance(d[k], dict):
                d[k] = IntegratorSettings(**d[k])
        return cls(**d)


@dataclass
class FrameResult:
    """One finished frame: positions (n, 3) float64 and its diagnostics dict."""

    frame: int
    V: np.ndarray
    diagnostics: dict
    faces: np.ndarray | None = None   # set on the first frame (the initial mesh) only
    flow_hull: tuple | None = None    # the visual hull (V, F) carved for the motion flow


@dataclass
class _State:
    F: np.ndarray
    rest: np.ndarray          # initial elastic mesh (springs' natural lengths)
    V: np.ndarray             # q^t
    V_prev: np.ndarray        # q^{t-1}
    frame: Frame | None       # observations at t (None after a resume until re-read)
    frame_number: int
    hull: tuple | None = None  # the flow hull (V, F) of t when it was carved for the last frame
    anchor: "_FirstFrameTextures | None" = None   # see TrackerSettings.anchor_weight
    clean: bool = False        # q^t is known to have no intersecting face pairs (tested)
    closed: bool | None = None  # F closed and consistently oriented (is_closed(), once a run)
    topology: MeshTopology | None = None   # of F, made on first use and kept for the run

    def mesh_topology(self) -> MeshTopology:
        """The :class:`core.mesh.MeshTopology` of ``F``, made once and passed on by :meth:`after`."""
        if self.topology is None:
            self.topology = MeshTopology(self.F, len(self.V))
        return self.topology

    def is_closed(self) -> bool:
        """Whether ``F`` is a closed, consistently oriented mesh (:func:`core.mesh.is_manifold`),
        computed once and carried to the next frames' states."""
        if self.closed is None:
            self.closed = is_manifold(self.F)
        return self.closed

    def after(self, res: FrameResult, frame: Frame) -> "_State":
        """The state for the next frame: ``res``, tracked onto ``frame``, becomes q^t."""
        return _State(self.F, self.rest, res.V, self.V, frame, res.frame, res.flow_hull,
                      self.anchor, clean=res.diagnostics.get("self_intersections") == 0,
                      closed=self.closed, topology=self.topology)


class _FirstFrameTextures:
    """The textures of the first frame at the rest mesh (``anchor_weight``): Eq. (3)'s C_v0
    terms as :func:`core.forces.photometric.reference_textures` samples them, over the first
    frame's images and visibility, weighted by ``weight``. Re-sampled when the patch spacing
    (the mesh of t's mean edge length) changes, so that they and the patches at t+1 sample
    the same grid."""

    def __init__(self, rest, F, frame: Frame, weight: float, visibility_scale: float,
                 visibility_erode: int = 0):
        self.rest, self.F, self.frame, self.weight = rest, F, frame, float(weight)
        self.normals = vertex_normals(rest, F)
        self.visible = _visibility(rest, F, frame, visibility_scale, visibility_erode)
        self._cached = (None, None)

    def __call__(self, edge_length: float) -> _pe.TextureStats:
        if self._cached[0] != edge_length:
            st = _pe.reference_textures(self.rest, self.normals, self.frame.views, self.visible,
                                        edge_length)
            self._cached = (edge_length, st.scaled(self.weight))
        return self._cached[1]


def _uses_first_frame_textures(settings: TrackerSettings) -> bool:
    return bool(settings.anchor_weight > 0 and settings.weights.alpha)


def first_frame_textures(rest, F, frame: Frame | None, settings: TrackerSettings):
    """The first frame's textures for ``TrackerSettings.anchor_weight`` (None when it is 0,
    F_e is off or the first frame is missing)."""
    if frame is None or not _uses_first_frame_textures(settings):
        return None
    return _FirstFrameTextures(rest, F, frame, settings.anchor_weight, settings.visibility_scale,
                               settings.visibility_erode)


def _frame_iou(V, F, frame: Frame, supersample: int, closed: bool = False) -> dict:
    """Silhouette IoU per camera. For a ``closed``, consistently oriented mesh the faces turned
    away from the camera are not rendered: a ray that meets such a surface crosses it as often
    inwards as outwards, so a face turned towards the camera covers every pixel the mesh
    covers, and about half the faces give the same silhouette."""
    ious = map_threads(lambda v: float(silhouette_iou(V, F, v.camera, v.mask, supersample,
                                                      cull_backfaces=closed)),
                       frame.views)
    return {v.camera.name: x for v, x in zip(frame.views, ious)}


def _masks_rig(frame: Frame):
    from .capture import Rig

    return [v.mask for v in frame.views], Rig(frame.cameras)


def initial_state(frame: Frame, settings: TrackerSettings, template=None):
    """Step 1: the initial elastic mesh of the first frame.

    Runs with the BLAS libraries limited to one thread (:func:`core.threads.blas_threads`).

    Parameters
    ----------
    frame : Frame
        The first frame's observations.
    settings : TrackerSettings
    template : (V, F) pair, optional
        A mesh to fit instead of the visual hull (in calibration world units).

    Returns
    -------
    (V, F, diagnostics)
    """
    with blas_threads():
        return _initial_state(frame, settings, template)


def _initial_state(frame: Frame, settings: TrackerSettings, template=None):
    t0 = time.perf_counter()
    if template is None:
        V, F, diag, diag_search, hull_stats, t_hull = _hull_initial_mesh(frame, settings)
    else:
        Vt, Ft = template
        t_hull = 0.0
        hull_stats = None
        V, F, diag, diag_search = _intra_frame(fit_template, np.asarray(Vt, np.float64),
                                               np.asarray(Ft, np.int32), frame, settings)
    d = {"frame": int(frame.number), "stage": "initial",
         "source": "template" if template is not None else "visual_hull",
         "vertices": int(len(V)), "faces": int(len(F)),
         "seconds": time.perf_counter() - t0, "stage_seconds": {"visual_hull": t_hull},
         "cameras": [c.name for c in frame.cameras]}
    if hull_stats is not None:
        # intersecting face pairs the remesher's projection made and removed (core.remesh)
        d["hull_pairs_repaired"] = sum(u["pairs_before"] for u in hull_stats["untangled"])
    for k in ("iterations", "converged", "stopped_by", "best_iteration", "force_means", "E_e_mean"):
        if k in diag:
            d[k] = diag[k]
    if diag_search is not None:
        d["search"] = {k: diag_search[k] for k in ("iterations", "stopped_by", "E_e_mean")}
    d["silhouette_iou"] = _frame_iou(V, F, frame, settings.iou_supersample)
    d["self_intersections"] = int(self_intersection_count(V, F))
    return np.asarray(V, np.float64), np.asarray(F, np.int32), d


def _hull_initial_mesh(frame: Frame, settings: TrackerSettings):
    """Frame 0's mesh from its visual hull: the hull remeshed to ``settings.vertices``, then
    the intra-frame deformation (:func:`_intra_frame`). Returns ``(V, F, diagnostics,
    diagnostics of the search pass or None, the remesher's stats, seconds of the hull)``.

    The remesher runs on one thread; meanwhile a helper thread builds the per-view images
    the deformation reads (F_e's RGB derivatives, F_s's contour distances), which the
    deformation's first iterations would otherwise build (the same images)."""
    t0 = time.perf_counter()
    masks, rig = _masks_rig(frame)
    # one job on the read-ahead helper (core.threads.Prefetch, keyed 0; with EMC_THREADS=1
    # get() runs it here instead)
    with Prefetch(lambda _: _prepare_views(frame, settings, gradient=False), [0]) as ahead:
        try:
            Vh, Fh, hull_stats = visual_hull_mesh(masks, rig, target_vertices=settings.vertices,
                                                  resolution=settings.hull_resolution,
                                                  tolerance=settings.hull_tolerance,
                                                  bounds=settings.hull_bounds,
                                                  frame=frame.number, return_stats=True)
        except HullError as e:
            raise TrackError(f"frame {frame.number}: visual hull failed: {e}", frame.number) from e
        t_hull = time.perf_counter() - t0
        ahead.get(0)
    V, F, diag, diag_search = _intra_frame(initial_mesh, Vh, Fh, frame, settings)
    return V, F, diag, diag_search, hull_stats, t_hull


def _intra_frame(first, V, F, frame: Frame, settings: TrackerSettings):
    """The intra-frame deformation of frame 0 from ``(V, F)`` (``first`` is
    :func:`core.initial_mesh.initial_mesh` or ``fit_template``): with ``initial_search`` a
    first pass whose F_e is the search along the normal, then the pass with F_e's gradient.
    Returns ``(V, F, diagnostics, diagnostics of the search pass or None)``."""
    w = settings.weights
    kw = dict(weights=ForceWeights.intra_frame(w.alpha, w.beta, w.gamma),
              iterations=settings.initial_integrator.max_iterations,
              settings=settings.initial_integrator,
              visibility={"scale": settings.visibility_scale},
              photometric_every=int(settings.initial_photometric_every))
    diag_search = None
    if settings.initial_search > 0 and w.alpha:
        V, F, diag_search = first(V, F, frame, photometric={
            "gradient": "search", "search_range": settings.initial_search,
            "search_steps": settings.initial_search_steps}, **kw)
        first = fit_template
    V, F, diag = first(V, F, frame, **kw)
    return V, F, diag, diag_search


def _gradient_strength(V, views, visible) -> np.ndarray:
    """||grad p_{v,c}|| (n, c): the image-gradient magnitude at each vertex's projection."""
    n = len(V)
    G = np.zeros((n, len(views)))

    def one_view(j):        # (on the thread pool: each view fills its own column)
        view = views[j]
        idx = np.nonzero(visible[:, j])[0]
        if idx.size == 0:
            return
        uv = view.camera.project(V[idx])
        u = np.clip(np.rint(uv[:, 0]), 0, view.camera.width - 1).astype(np.intp)
        v = np.clip(np.rint(uv[:, 1]), 0, view.camera.height - 1).astype(np.intp)
        G[idx, j] = view.gradient[v, u]

    map_threads(one_view, range(len(views)))
    return G


def _visibility(V, F, frame: Frame, scale: float, erode: int = 0,
                topology: MeshTopology | None = None) -> np.ndarray:
    depths = render_depths(V, F, frame.cameras, scale, cull_backfaces=True)
    kw = {} if topology is None else {"adjacency": topology.adjacency(), "edges_": topology.edges()}
    return visible_vertices(V, F, frame.cameras, depth_maps=depths, erode=erode, **kw)


class _TextureLeader:
    """Step 4.2: Eq. (13) significance and Eq. (14) propagation, as a deform() force hook."""

    def __init__(self, F, V_t, frame_t: Frame, vis_t, frame_t1: Frame, settings: TrackerSettings,
                 edge_length: float, edges_=None):
        self.F = F
        self._views = frame_t1.views
        self.settings = settings
        self.unit = edge_length
        self.radius = settings.propagation_radius * edge_length
        self.G_t = _gradient_strength(V_t, frame_t.views, vis_t)
        self.vis_t = vis_t
        self.graph = _cls.surface_graph(V_t, F, edges_)
        self._state_id = None
        self.significant = np.zeros(len(V_t), bool)
        self._plan = None
        self.counts = []

    def __call__(self, V, Ft, raw, state, extra):
        if id(state) != self._state_id:
            self._state_id = id(state)
            E_e = extra.get("E_e")
            if E_e is None:
                self.significant = np.zeros(len(V), bool)
            else:
                G1 = _gradient_strength(V, self._views, state.visible)
                gmin = _cls.min_gradient_strength(G1, state.visible, self.G_t, self.vis_t)
                self.significant = _cls.texture_significance(gmin, E_e, self.settings.texture_threshold)
            self.counts.append(int(self.significant.sum()))
            # the significant set changes only here, so Eq. (14)'s geodesic neighbourhoods too
            self._plan = (_cls.propagation_plan(self.significant, V, self.F, self.radius,
                                                unit=self.unit, graph=self.graph)
                          if self.significant.any() else None)
        if self._plan is None:
            return Ft
        return _cls.propagate_forces(Ft, self.significant, V, self.F, self.radius, plan=self._plan)


def track_frame(state: _State, frame: Frame, settings: TrackerSettings, springs0: Springs,
                cancel=None, hull=None) -> FrameResult:
    """Steps 2 to 5 for one frame: deform the mesh of ``t`` (``state``) onto ``frame`` (t+1).

    ``hull`` is :func:`flow_hull` of ``frame`` when it was carved already (else it is carved
    here). Runs with the BLAS libraries limited to one thread
    (:func:`core.threads.blas_threads`)."""
    with blas_threads():
        return _track_frame(state, frame, settings, springs0, cancel, hull)


def _track_frame(state: _State, frame: Frame, settings: TrackerSettings, springs0: Springs,
                 cancel=None, hull=None) -> FrameResult:
    t0 = time.perf_counter()
    c0 = time.process_time()
    F = state.F
    w = settings.weights
    if w.epsilon and np.array_equal(state.V, state.V_prev):
        # The first tracked frame has no q^{t-1}: Eq. (10) would predict no motion and F_n
        # would hold every vertex back, so inertia is off until a velocity is known.
        w = dataclasses.replace(w, epsilon=0.0)
    stages = {}
    V_t = state.V
    topology = state.mesh_topology()
    edges = topology.edges()
    e = float(row_norms(V_t[edges[:, 1]] - V_t[edges[:, 0]]).mean())

    def motion():
        """Steps 2 and 3: the flow lines of F_d (None when it is off), the springs (stiffer in
        the rigid clusters), the cluster count and the flow support's diagnostics."""
        nonlocal hull
        flow, support_info, springs, n_clusters = None, None, springs0, 0
        if w.delta:
            # 2. motion vectors: F_d from the hull of t+1 (F_n's Eq. (10) needs nothing here)
            ts = time.perf_counter()
            if hull is None:
                hull = flow_hull(frame, settings)
            hull_t = state.hull
            if settings.flow_support > 0 and hull_t is None and state.frame is not None:
                hull_t = flow_hull(state.frame, settings)       # first tracked frame, or resumed
            stages["visual_hull"] = time.perf_counter() - ts
            ts = time.perf_counter()
            support, support_info = flow_support(V_t, hull_t, state.frame, settings,
                                                 predicted=2.0 * V_t - state.V_prev,
                                                 hull_next=hull, frame_next=frame)
            starts, ends, _ = motion_flow(V_t, getattr(hull, "target", hull[0]), faces=F,
                                          support=support, damping=settings.flow_damping)
            stages["motion_flow"] = time.perf_counter() - ts
            flow = (starts, ends)
        if settings.classify_motion and flow is not None:
            # 3. classification by motion
            ts = time.perf_counter()
            labels = _cls.classify_motion(flow[0], flow[1])
            n_clusters = int(labels.max() + 1) if labels.size and labels.max() >= 0 else 0
            if n_clusters:
                flow = (flow[0], _cls.rigidify(flow[0], flow[1], labels))
                k = _cls.stiffen_springs(springs0.k, springs0.pairs, labels, settings.stiffen)
                springs = springs0.with_k(k)
            stages["classify"] = time.perf_counter() - ts
        return flow, springs, n_clusters, support_info

    def textures():
        """The C_v0 textures at t and the texture classification's leader (Eq. (13), (14)),
        then F_n's rotations of the velocities (TrackerSettings.inertia_rotation; None when
        off)."""
        ts = time.perf_counter()
        reference, leader = None, None
        if w.alpha and state.frame is not None:
            vis_t = _visibility(V_t, F, state.frame, settings.visibility_scale,
                                settings.visibility_erode, topology)
            reference = _pe.reference_textures(V_t, vertex_normals(V_t, F), state.frame.views,
                                               vis_t, e)
            if settings.texture_propagation:
                leader = _TextureLeader(F, V_t, state.frame, vis_t, frame, settings, e, edges)
        if w.alpha and state.anchor is not None:      # without t's (a resume that lost it) alone
            first = state.anchor(e)
            reference = first if reference is None else reference.combined(first)
        stages["reference"] = time.perf_counter() - ts
        rotations = None
        if w.epsilon and settings.inertia_rotation:
            # F_n's prediction turns each velocity with the surface
            # (TrackerSettings.inertia_rotation); it needs only q^t and q^{t-1}
            ts = time.perf_counter()
            rotations = local_rotations(V_t, state.V_prev,
                                        topology.rings(settings.inertia_rings))
            stages["inertia_rotations"] = time.perf_counter() - ts
        return reference, leader, rotations

    # Steps 2-3 and the textures of t (with F_n's rotations) depend only on the meshes of t
    # and t-1 and the observations, not on each other: they run side by side
    # (core.threads.run_beside; stage times overlap). The motion flow is the longer of the
    # two (on the scale capture at 34,123 vertices 2.2 s against 1.6 to 1.7 s per frame,
    # docs/benchmarks/experiments/compare_7cc5671_silhouette.json), so the rotations, which
    # ran after both, fill the wait for it.
    ((flow, springs, n_clusters, support_info),
     (reference, leader, rotations)) = run_beside(motion, textures)
    # 4. deform
    model = ForceModel(F, V_t, frame, w, springs=springs, reference=reference, flow=flow,
                       current=V_t, previous=state.V_prev, drift_form=settings.drift_form,
                       inertia_form=settings.inertia_form,
                       visibility={"scale": settings.visibility_scale,
                                   "erode": settings.visibility_erode},
                       photometric_smoothing=settings.photometric_smoothing,
                       drift_dead_zone=settings.drift_dead_zone,
                       drift_normal=settings.drift_normal, inertia_rotations=rotations,
                       photometric_every=settings.photometric_every, topology=topology,
                       photometric_move=settings.photometric_move)
    callback = (lambda it, V, d: bool(cancel.is_set())) if cancel is not None else None
    # warm start (see TrackerSettings.warm_start): the frame's deformation starts from the
    # flow's prediction, through the integrator's fold and contact guards. When the frame
    # before counted q^t intersection-free, neither contact guard tests it again, and the warm
    # start's result is intersection-free too (its guard's induction).
    known = np.zeros((0, 2), np.int64) if state.clean else None
    V_start, held = V_t, None
    if settings.warm_start == "flow" and flow is not None:
        ts = time.perf_counter()
        V_start, held = guarded_move(V_t, V_t + (flow[1] - flow[0]), F, settings.integrator,
                                     start_pairs=known, topology=topology)
        stages["warm_start"] = time.perf_counter() - ts
    res = deform(V_start, model, settings.integrator, force_hook=leader, callback=callback,
                 start_pairs=known)
    stages.update({k: float(v) for k, v in res.timings.items()})
    stages["deform"] = res.seconds

    ts = time.perf_counter()
    diag = {"frame": int(frame.number), "stage": "track", "iterations": int(res.iterations),
            "converged": bool(res.converged), "stopped_by": res.stopped_by,
            "force_means": res.force_means,
            "rigid_clusters": n_clusters,
            "flow_supported": support_info,
            "warm_start_held": held,
            "textured_vertices": int(leader.counts[-1]) if leader is not None and leader.counts else 0,
            "first_frame_textured": (int(np.count_nonzero(state.anchor(e).count))
                                     if state.anchor is not None and w.alpha else 0),
            "repulsion_pairs": int(res.extras.get("repulsion_pairs", 0) or 0),
            "photometric_resampled": _resampled_fraction(model.photometric_resampled, len(V_t)),
            "contact_guard": res.contacts,
            "cameras": [c.name for c in frame.cameras],
            "silhouette_iou": _frame_iou(res.V, F, frame, settings.iou_supersample,
                                         state.is_closed())}
    # the contact guard's last test already counted the result's intersections
    n_int = res.contacts.get("final_intersecting_pairs")
    diag["self_intersections"] = int(self_intersection_count(res.V, F) if n_int is None else n_int)
    stages["diagnostics"] = time.perf_counter() - ts
    diag["stage_seconds"] = stages
    diag["seconds"] = time.perf_counter() - t0
    # CPU time of the whole process over the frame (every thread, the read-ahead of the next
    # frame included): cpu_seconds / seconds is how many cores the frame kept busy
    diag["cpu_seconds"] = time.process_time() - c0
    return FrameResult(int(frame.number), res.V, diag, flow_hull=hull)


def _resampled_fraction(counts, n_vertices: int) -> dict:
    """F_e's samplings over a frame: evaluations, vertices re-sampled, and their fraction of
    what re-sampling every vertex at every evaluation costs (1.0 with ``photometric_move=0``)."""
    total = int(sum(counts))
    n = len(counts)
    return {"evaluations": n, "vertices": total,
            "fraction": float(total / (n * n_vertices)) if n and n_vertices else 0.0}


def flow_support(V_t, hull_t, frame_t: Frame | None, settings: TrackerSettings,
                 predicted=None, hull_next=None, frame_next: Frame | None = None):
    """The motion flow's support (:func:`core.motion_flow.hull_support`) for the mesh of ``t``.

    Parameters
    ----------
    V_t : (n, 3) float64
        The mesh at ``t``.
    hull_t : (V, F) pair or None
        The flow hull of ``t`` (:func:`flow_hull`).
    frame_t : Frame or None
        The observations at ``t`` (for which vertices are inside every silhouette).
    settings : TrackerSettings
        ``flow_support`` (voxels of the flow hull; 0 turns it off), ``flow_support_next``
        (likewise, for the hull of ``t+1``) and ``flow_hull_resolution``.
    predicted : (n, 3) float64, optional
        Where the vertices are expected at ``t+1`` (the tracker passes Eq. (10)'s
        constant-velocity prediction ``2 q^t - q^(t-1)``). With ``hull_next`` and
        ``frame_next`` and ``flow_support_next > 0``, a vertex also loses its support when
        that position lies inside the hull of ``t+1`` farther than ``flow_support_next``
        voxels from its surface: it will be hidden inside the hull there (two legs that
        touch), so its nearest hull points are on the surface that bridges the contact.
    hull_next : (V, F) pair, optional
        The flow hull of ``t+1``.
    frame_next : Frame, optional
        The observations at ``t+1``.

    Returns
    -------
    support : (n,) float64 or None
        None: every vertex is registered.
    info : float, str or None
        The supported fraction, or why the support is off (None when it is turned off).
    """
    support, info = None, None
    if settings.flow_support > 0:
        if hull_t is None or frame_t is None:
            info = "off: the frame of t is not available"
        else:
            support, frac = _support_on(V_t, hull_t, frame_t, settings.flow_support, settings)
            info = round(frac, 4) if support is not None else f"off: only {frac:.1%} supported"
    if (settings.flow_support_next > 0 and predicted is not None and hull_next is not None
            and frame_next is not None):
        nxt, _ = _support_on(np.asarray(predicted, np.float64), hull_next, frame_next,
                             settings.flow_support_next, settings)
        if nxt is not None:
            support = nxt if support is None else support * nxt
            info = round(float(support.mean()), 4)
    return support, info


def _support_on(X, hull, frame: Frame, voxels: float, settings: TrackerSettings):
    """:func:`core.motion_flow.hull_support` of ``X`` on ``hull`` with a tolerance of
    ``voxels`` voxels of the flow hull."""
    voxel = float(np.ptp(hull[0], axis=0).max()) / settings.flow_hull_resolution
    return hull_support(X, hull[0], hull[1], voxels * voxel, inside=_inside_silhouettes(X, frame),
                        index=getattr(hull, "triangles", None))


def _inside_silhouettes(V, frame: Frame):
    """(n,) bool: inside the silhouette in every view of ``frame`` that sees the point (a point
    projecting outside an image is not constrained by it)."""
    inside = np.ones(len(V), bool)
    for view in frame.views:
        cam = view.camera
        uv = cam.project(V)
        u, v = np.rint(uv[:, 0]), np.rint(uv[:, 1])
        ok = (cam.depth(V) > 0) & (u >= 0) & (v >= 0) & (u < cam.width) & (v < cam.height)
        m = np.ones(len(V), bool)
        m[ok] = view.mask[v[ok].astype(np.intp), u[ok].astype(np.intp)] > 0
        inside &= m
    return inside


class FlowHull(tuple):
    """A frame's flow hull: the pair ``(V, F)``, with what the motion flow and its support
    compute from the hull alone, made on first use and kept: :attr:`target` (its vertices'
    k-d tree and normals, :func:`core.motion_flow.flow_target`) and :attr:`triangles` (its
    triangles' index, :func:`core.metrics.triangle_index`). The hull of ``t+1`` is used as the
    registration's target and by the support at ``t+1``, then as the hull of ``t`` by the
    next frame's support; :meth:`prepare` builds both while the frame is read ahead, off the
    frame's own path."""

    def __new__(cls, V, F):
        return super().__new__(cls, (V, F))

    def __getnewargs__(self):
        return tuple(self)

    @property
    def target(self):
        if "_target" not in self.__dict__:
            self._target = flow_target(self[0])
        return self._target

    @property
    def triangles(self):
        if "_triangles" not in self.__dict__:
            self._triangles = triangle_index(self[0], self[1])
        return self._triangles

    def prepare(self) -> "FlowHull":
        self.target, self.triangles      # noqa: B018 (built and kept)
        return self


def flow_hull(frame: Frame, settings: TrackerSettings) -> FlowHull:
    """The coarse visual hull (V, F) of a frame for the motion flow (``flow_hull_resolution``
    voxels along its longest side, clipped to ``hull_bounds``), as a :class:`FlowHull`.

    Raises
    ------
    TrackError
        When the hull cannot be carved (named by frame)."""
    masks, rig = _masks_rig(frame)
    try:
        return FlowHull(*visual_hull_mesh(masks, rig, target_vertices=None,
                                          resolution=settings.flow_hull_resolution,
                                          tolerance=settings.hull_tolerance,
                                          bounds=settings.hull_bounds, frame=frame.number))
    except HullError as err:
        raise TrackError(f"frame {frame.number}: visual hull failed: {err}", frame.number) from err


def track(get_frame: Callable[[int], Frame], frames, settings: TrackerSettings | None = None,
          template=None, resume=None, cancel=None, log=None) -> Iterator[FrameResult]:
    """Track a mesh through ``frames`` (increasing frame numbers), yielding each finished frame.

    Parameters
    ----------
    get_frame : callable
        ``get_frame(number) -> Frame``.
    frames : sequence of int
    settings : TrackerSettings
    template : (V, F), optional
        Fit this mesh at the first frame instead of building it from the visual hull.
    resume : dict, optional
        ``{"frame", "V", "V_prev", "faces", "rest"}`` of the last finished frame: tracking
        continues with the frame after it (frames up to it are not yielded again).
    cancel : threading.Event, optional
        When set, the current frame's deformation stops and no further frame starts.

    Yields
    ------
    FrameResult
        The first result of a fresh run is the initial mesh; it alone carries ``faces``.

    Raises
    ------
    TrackError
        When a frame cannot be observed, its hull fails or its deformation diverges.

    Notes
    -----
    The BLAS libraries are limited to one thread (:func:`core.threads.blas_threads`) from the
    first frame until the generator finishes or is closed, between yields too. The next frame
    is read on a background thread while the current one deforms.
    """
    settings = settings or TrackerSettings()
    frames = [int(f) for f in frames]
    if not frames:
        raise TrackError("no frames to track")
    def observe(number):
        try:
            return get_frame(number)
        except TrackError:
            raise
        except ValueError as e:  # ObservationError, FootageError, SilhouetteError, ...
            raise TrackError(f"frame {number}: {e}", number) from e

    todo = frames[1:] if resume is None else [f for f in frames if f > int(resume["frame"])]
    # Each frame to track is read, and its flow hull carved, on a background thread while the
    # frame before it deforms (core.threads.Prefetch; nothing runs ahead with EMC_THREADS=1).
    # The read starts with the frame, so it runs beside the motion flow and the textures of t
    # (on the scale capture at 34,123 vertices it was done before the deformation began, and
    # about 5 of the deformation's core-seconds per frame were idle). Starting it when the
    # deformation starts instead, to fill those, was slower: same-process ratio 1.137 over
    # 12 frames, process CPU per frame 13.0 against 12.1 s (ad hoc at cf4553e,
    # docs/benchmarks/experiments/compare_cf4553e_late_read.json): the deformation's short
    # numpy operations then share the GIL with the read.
    # The BLAS limit is set for the whole run, before that thread starts: threadpoolctl's scan
    # of the loaded libraries (once per process, core.threads.prepare_blas_control) must not
    # meet an extension module imported on another thread, or both wait for ever (it hung
    # the command line). The frames' own limits are then nested.
    with blas_threads(), Prefetch(lambda f: _prepare(observe, f, settings), todo) as ahead:
        if resume is None:
            first = observe(frames[0])
            V, F, d = initial_state(first, settings, template)
            state = _State(F, V.copy(), V, V.copy(), first, frames[0])
            yield FrameResult(frames[0], V, d, faces=F)
        else:
            F = np.asarray(resume["faces"], np.int32)
            V = np.asarray(resume["V"], np.float64)
            state = _State(F, np.asarray(resume["rest"], np.float64), V,
                           np.asarray(resume["V_prev"], np.float64), None, int(resume["frame"]))
            if todo:   # the frame of t is only needed for the C_v0 textures
                state.frame = _reread(get_frame, int(resume["frame"]), log,
                                      "its textures are skipped for the next frame")
        springs0 = springs_for_mesh(state.rest, F)
        anchor = None
        if todo and _uses_first_frame_textures(settings):
            f0 = first if resume is None else _reread(
                get_frame, frames[0], log,
                "the first frame's textures (anchor_weight) are left out of the frames to come")
            anchor = first_frame_textures(state.rest, F, f0, settings)
        state.anchor = anchor
        for f in todo:
            if cancel is not None and cancel.is_set():
                return
            frame, hull, read_seconds = ahead.get(f)
            try:
                res = track_frame(state, frame, settings, springs0, cancel, hull=hull)
            except DivergenceError as e:
                raise TrackError(f"frame {f}: {e}", f) from e
            res.diagnostics["read_ahead_seconds"] = read_seconds
            if cancel is not None and cancel.is_set():
                return
            state = state.after(res, frame)
            yield res


def _reread(get_frame, number: int, log, consequence: str) -> Frame | None:
    """A frame read again for resuming, or None (logged with ``consequence``) when it cannot
    be: resuming needs it for its textures only."""
    try:
        return get_frame(number)
    except Exception as e:
        if log:
            log(f"frame {number}: not re-read for resuming ({e}); {consequence}")
        return None


def _prepare(observe, number: int, settings: TrackerSettings):
    """What :func:`track` reads ahead: a frame to track, its flow hull (None when F_d is off)
    and the seconds both took (on the background thread, beside the previous frame's
    deformation; the diagnostics' ``read_ahead_seconds``)."""
    t0 = time.perf_counter()
    frame = observe(number)
    hull = flow_hull(frame, settings).prepare() if settings.weights.delta else None
    _prepare_views(frame, settings)
    return frame, hull, time.perf_counter() - t0


def _prepare_views(frame: Frame, settings: TrackerSettings, gradient: bool = True) -> None:
    """Build the per-view images that the frame's deformation reads (each cached on its
    :class:`core.forces.View` on first use): F_e's RGB derivatives, Eq. (13)'s gradient
    magnitudes (unless ``gradient`` is False: frame 0 has no Eq. (13)), F_s's contour
    distances. Done here, on the read-ahead thread, they are off the deformation's path
    (the same images as built on first use)."""
    w = settings.weights
    for view in frame.views:
        if w.alpha:
            _pe.prepare_view(view)
            if gradient and settings.texture_propagation:
                view.gradient
        if w.beta:
            view.contour_lookup


def _digest(*arrays) -> str:
    import hashlib

    h = hashlib.sha256()
    for a in arrays:
        a = np.ascontiguousarray(a)
        h.update(str((a.dtype.str, a.shape)).encode())
        h.update(a.tobytes())
    return h.hexdigest()


def run(get_frame, frames, out, settings: TrackerSettings | None = None, template=None,
        resume: bool = True, cancel=None, progress=None, log=None) -> dict:
    """Track and write ``out`` (track.npz), its diagnostics JSON and a checkpoint per frame.

    An interrupted or failed run keeps what is done: the checkpoint (resumed by the next call
    with the same parameters) and, on a failure, a track file holding the finished frames.

    Parameters
    ----------
    progress : callable, optional
        ``progress(done, total, FrameResult)`` after every frame.

    Returns
    -------
    dict
        ``{"track": Path, "diagnostics": Path, "frames": [...], "resumed_from": int or None,
        "complete": bool}``.
    """
    from . import track_io

    settings = settings or TrackerSettings()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    frames = [int(f) for f in frames]
    params = {"settings": settings.as_dict(), "first_frame": frames[0],
              "template": None if template is None else _digest(*template)}
    h = track_io.params_hash(params)
    ck_dir = track_io.checkpoint_dir(out)
    ck = track_io.read_checkpoint(ck_dir, h) if resume else None
    if not resume:
        track_io.clear_checkpoint(ck_dir)
    diags, done_frames, resumed_from = [], [], None
    resume_state = None
    diag_path = track_io.diagnostics_path(out)
    if ck is not None:
        resumed_from = ck.frame
        done_frames = [int(f) for f in ck.frames_done]
        if diag_path.exists():
            try:
                old = track_io.load_diagnostics(diag_path)["frames"]
                diags = [d for d in old if d.get("frame") in set(done_frames)]
            except Exception:
                diags = []
        resume_state = {"frame": ck.frame, "V": ck.V, "V_prev": ck.V_prev, "faces": ck.faces,
                        "rest": ck.extra.get("rest", ck.V)}
        if log:
            log(f"resuming after frame {ck.frame} ({len(done_frames)} frames done, checkpoint {ck_dir})")
    total = len(frames)
    meta = {"settings": settings.as_dict(), "params_hash": h}
    rest = None if resume_state is None else resume_state["rest"]
    faces = None if resume_state is None else resume_state["faces"]
    prev_V = None if resume_state is None else resume_state["V"]
    error = None

    def finish(complete):
        if done_frames:
            V_all = ck_state_vertices()
            track_io.save_track(out, faces, V_all, np.asarray(done_frames, np.int32))
        track_io.save_diagnostics(diag_path, diags, meta=dict(meta, complete=complete))

    def ck_state_vertices():
        st = track_io.read_checkpoint(ck_dir, h)
        return st.load_vertices()

    try:
        for res in track(get_frame, frames, settings, template, resume_state, cancel, log):
            if res.faces is not None:  # the initial mesh: its topology and rest state
                faces, rest = res.faces, res.V.copy()
            done_frames.append(res.frame)
            diags.append(res.diagnostics)
            track_io.write_checkpoint(ck_dir, res.frame, res.V,
                                      res.V if prev_V is None else prev_V,
                                      np.zeros_like(res.V), faces, h,
                                      frames_done=done_frames, rest=rest)
            prev_V = res.V
            track_io.save_diagnostics(diag_path, diags, meta=dict(meta, complete=False))
            if progress is not None:
                progress(len(done_frames), total, res)
    except TrackError as e:
        error = e
        e.done = list(done_frames)
    except BaseException:
        # Ctrl-C or an unexpected error: the checkpoint is intact; write what is done, then
        # let it propagate.
        finish(False)
        raise
    complete = error is None and set(frames) <= set(done_frames)
    finish(complete)
    if error is not None:
        raise error
    return {"track": out, "diagnostics": diag_path, "frames": done_frames,
            "resumed_from": resumed_from, "complete": complete, "checkpoint": ck_dir}
