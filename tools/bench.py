"""The ground-truth benchmark (issue 6): the tracker and its baselines on rendered captures.

For each capture (default: ``sample``, ``kimono``, ``crossing``, at full size where the preset
has one, rendered on demand into the cache by ``samples/render_capture.ensure_capture``; the
sample has only its committed small size; ``--small``: the committed small ones under
``samples/``) it runs, side by side and on the same frames:

* ``tracker``: :func:`core.tracker.track` with the full model (frames streamed from disk by
  :class:`core.observations.FrameLoader`);
* ``visual_hull``: the per-frame visual hull alone (:func:`core.visual_hull.visual_hull_mesh`,
  remeshed to the tracker's vertex count; no correspondence, so surface distance and IoU only);
* ``nricp``: non-rigid ICP tracking of the tracker's frame-0 mesh onto each frame's visual hull
  (``trimesh.registration.nricp_amberg``, Amberg et al. 2007), each frame starting from the
  previous result;
* ``static``: the frame-0 mesh held still (the floor).

and scores every frame with :mod:`core.metrics`: correspondence drift (tied to the ground truth
at frame 0 by :func:`~core.metrics.bind_to_surface`), surface distance, silhouette IoU per
camera, self-intersecting face pairs, topology constancy, time per frame and per stage, peak
memory. On one capture (``--ablation-capture``, default kimono) the tracker is also run with each
force ablated and with Eq. (14) off, over the first ``--ablation-frames`` frames, and the paper's
texture error is measured. The crossing capture gets the legs analysis. Every capture is
also tracked with each of :data:`CAPTURE_VARIANTS`, and (``--sensitivity-captures``, default
kimono and crossing) again from its frame-0 mesh jittered by a micrometre, once per
:data:`JITTER_SEEDS`, for the spread under which differences are noise, and once from its
frame-0 mesh moved onto the ground truth, for what the tracker accumulates apart from the
frame-0 reconstruction's error (``--skip-sensitivity`` skips both). Issue 3's checks
(``tools/check_visual_hull.py`` on dome-lkB and dino, the sample's frame-0 mesh, hull speed) and
the speed benchmark on the ``scale`` capture (when rendered) complete the report.

Everything measured goes into ``docs/benchmarks/results.json``; ``BENCHMARKS.md`` and the PNG
plots in ``docs/benchmarks/`` are generated from it (:func:`build_report`, :func:`write_plots`),
so no number in the report is typed by hand.

Surface distance: the ground truth is a union of interpenetrating closed tubes, so it has
interior surface (an arm inside the torso) that no camera can see. Two one-sided means are
reported, both divided by the subject's height: ``to_gt`` from area-uniform samples of the
evaluated mesh to the whole ground-truth surface (accuracy), and ``from_gt`` from samples of the
ground truth's *visible* surface (seen by at least one camera, depth-tested against the ground
truth's own depth maps) to the evaluated mesh (completeness). ``sd`` is their mean.

Usage::

    ./emc bench                                   # everything, full-size captures (sample: small)
    ./emc bench --captures kimono,crossing        # a subset (other sections kept from results.json)
    ./emc bench --small                           # the committed small captures
    .venv/bin/python tools/bench.py --help
"""
from __future__ import annotations

import argparse
import contextlib
import io
import json
import os
import platform
import socket
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
from tools.pkg import load_package  # noqa: E402

DEFAULT_CAPTURES = ("sample", "kimono", "crossing")
ABLATIONS = ("alpha", "beta", "gamma", "delta", "epsilon", "zeta")
OUT_DIR = ROOT / "docs" / "benchmarks"
REPORT = ROOT / "BENCHMARKS.md"
PAPER = {"texture_error_off": 10.20, "texture_error_on": 9.82}


# ============================================================================================
# machine
# ============================================================================================
#: numpy's SIMD targets, best first: the first one this CPU has is the one its kernels run
_SIMD = ("AVX512_SPR", "AVX512_ICL", "AVX512_SKX", "AVX512F", "AVX2", "SSE42", "ASIMD", "VSX")


def machine_info() -> dict:
    """Host name, CPU model (/proc/cpuinfo: its name, family and model), logical cores, load
    average, library versions, and numpy's best SIMD target on this CPU.

    The family and model and the SIMD target tell apart hosts that share a name ("AMD
    EPYC"): numpy's kernels differ by target (AVX-512 against AVX2), and with them the last
    bits of some results, so the same commit can track differently on two such hosts."""
    cpu = platform.processor() or "unknown"
    fields = {}
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            key, _, value = line.partition(":")
            key = key.strip()
            if key in ("model name", "cpu family", "model") and key not in fields:
                fields[key] = value.strip()
            if not line.strip() and fields:
                break                      # the first processor's block is enough
    except OSError:
        pass
    cpu = fields.get("model name", cpu)
    cpu_id = (f"family {fields['cpu family']} model {fields['model']}"
              if "cpu family" in fields and "model" in fields else None)
    try:
        features = np.core._multiarray_umath.__cpu_features__
        simd = next((t for t in _SIMD if features.get(t)), None)
    except AttributeError:
        simd = None
    try:
        load = [round(x, 2) for x in os.getloadavg()]
    except OSError:
        load = None
    return {"hostname": socket.gethostname(), "cpu": cpu, "cpu_id": cpu_id, "simd": simd,
            "cores": os.cpu_count(), "load_average": load, "python": platform.python_version(),
            "numpy": np.__version__, "platform": platform.platform(),
            "date": time.strftime("%Y-%m-%d %H:%M:%S %Z")}


# ============================================================================================
# capture data
# ============================================================================================
class CaptureData:
    """A capture on disk with its ground truth, frames streamed through a FrameLoader."""

    def __init__(self, folder, name=None):
        from elastic_mesh_capture.core.capture_file import load_capture
        from elastic_mesh_capture.core.observations import FrameLoader

        self.folder = Path(folder)
        self.capture = load_capture(self.folder)
        self.name = name or self.capture.name
        if self.capture.ground_truth is None or not Path(self.capture.ground_truth).exists():
            raise FileNotFoundError(f"{self.folder}: capture has no ground_truth.npz")
        with np.load(self.capture.ground_truth) as z:
            self.V_gt = z["vertices"].astype(np.float64)
            self.F_gt = z["faces"].astype(np.int32)
            self.gt_frames = [int(f) for f in z["frames"]]
            self.part = z["part"].astype(np.int32)
            self.part_names = [str(s) for s in z["part_names"]]
            self.height = float(z["height"])
        self.loader = FrameLoader(self.capture)
        self.rig = self.capture.rig
        self.frames = [f for f in self.capture.frame_numbers if f in self.gt_frames]
        self._visible = {}

    def gt(self, frame) -> np.ndarray:
        return self.V_gt[self.gt_frames.index(int(frame))]

    def frame(self, number):
        return self.loader.frame(number)

    def masks(self, number) -> dict:
        key = self.capture.frame_key(number)
        return {c.name: self.capture.masks.read(c.name, key) for c in self.rig}

    def images(self, number) -> dict:
        key = self.capture.frame_key(number)
        return {c.name: self.capture.images.read(c.name, key, rgb=True)[..., :3] for c in self.rig}

    def visible_gt_samples(self, frame, n: int = 20000, seed: int = 0) -> np.ndarray:
        """Area-uniform samples of the ground truth's surface seen by at least one camera."""
        if frame not in self._visible:
            from elastic_mesh_capture.core.metrics import sample_surface
            from elastic_mesh_capture.core.visibility import render_depth

            V = self.gt(frame)
            P = sample_surface(V, self.F_gt, n, seed)[0]
            seen = np.zeros(len(P), bool)
            tol = 0.003 * self.height
            for cam in self.rig:
                D = render_depth(V, self.F_gt, cam)
                uv = cam.project(P)
                z = cam.depth(P)
                ij = np.round(uv).astype(np.int64)
                ok = (z > 0) & (ij[:, 0] >= 0) & (ij[:, 1] >= 0) & (ij[:, 0] < cam.width) & (ij[:, 1] < cam.height)
                d = np.full(len(P), -np.inf)
                d[ok] = D[ij[ok, 1], ij[ok, 0]]
                seen |= ok & (z <= d + tol)
            self._visible[frame] = P[seen]
        return self._visible[frame]


# ============================================================================================
# metrics per frame
# ============================================================================================
def surface_metrics(V, F, data: CaptureData, frame, samples: int = 20000) -> dict:
    """``to_gt``, ``from_gt`` (visible ground truth) and ``sd`` (their mean), each / height."""
    from elastic_mesh_capture.core.metrics import point_mesh_distance, sample_surface

    h = data.height
    P = sample_surface(V, F, samples, 1)[0]
    to_gt = float(point_mesh_distance(P, data.gt(frame), data.F_gt).mean()) / h
    from_gt = float(point_mesh_distance(data.visible_gt_samples(frame), V, F).mean()) / h
    return {"to_gt": to_gt, "from_gt": from_gt, "sd": 0.5 * (to_gt + from_gt)}


def frame_metrics(V, F, data: CaptureData, frame, binding=None, intersections: bool = True,
                  parts=None) -> dict:
    """All per-frame metrics of one mesh: drift (with a binding; split across and along the
    surface, and by ground-truth part with ``parts``, :func:`vertex_parts`), surface
    distance, IoU."""
    from elastic_mesh_capture.core import metrics as M

    out = surface_metrics(V, F, data, frame)
    if binding is not None:
        d = M.correspondence_drift(V, binding, data.gt(frame), data.F_gt) / data.height
        across, along = (x / data.height for x in M.drift_components(V, binding, data.gt(frame), data.F_gt))
        out.update(drift_mean=float(d.mean()), drift_max=float(d.max()),
                   drift_across=float(across.mean()), drift_along=float(along.mean()))
        if parts is not None:
            out["drift_by_part"] = {
                data.part_names[p]: {"vertices": int(np.sum(parts == p)),
                                     "mean": float(d[parts == p].mean()),
                                     "across": float(across[parts == p].mean()),
                                     "along": float(along[parts == p].mean())}
                for p in np.unique(parts)}
    ious = M.silhouette_ious(V, F, data.rig, data.masks(frame))
    vals = np.array([v for v in ious.values() if np.isfinite(v)])
    out.update(iou_min=float(vals.min()), iou_mean=float(vals.mean()), iou=ious)
    if intersections:
        out["self_intersections"] = int(M.self_intersection_count(V, F))
    return out


def components_below(V, F, z_cut: float) -> int:
    """Connected components of the part of a mesh whose faces lie entirely below ``z_cut``."""
    import scipy.sparse as sp
    from scipy.sparse.csgraph import connected_components

    keep = F[(V[F][:, :, 2] < z_cut).all(axis=1)]
    if len(keep) == 0:
        return 0
    used, inv = np.unique(keep, return_inverse=True)
    inv = inv.reshape(keep.shape)
    e = np.concatenate([inv[:, [0, 1]], inv[:, [1, 2]]])
    A = sp.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(len(used), len(used)))
    return int(connected_components(A, directed=False)[0])


def vertex_parts(binding, data: CaptureData) -> np.ndarray:
    """Ground-truth part label of each tracked vertex, through its frame-0 binding."""
    corner = np.argmax(binding.bary, axis=1)
    return data.part[data.F_gt[binding.face, corner]]


def legs_metrics(V, F, labels, data: CaptureData, frame, z_cut: float) -> dict:
    """Gap between the left- and right-leg vertices below ``z_cut`` / height, and components."""
    from scipy.spatial import cKDTree

    li, ri = data.part_names.index("left_leg"), data.part_names.index("right_leg")
    A = V[(labels == li) & (V[:, 2] < z_cut)]
    B = V[(labels == ri) & (V[:, 2] < z_cut)]
    gap = float(cKDTree(B).query(A)[0].min()) / data.height if len(A) and len(B) else float("nan")
    out = {"gap": gap, "components": components_below(V, F, z_cut)}
    if "pelvis" in data.part_names:       # the crotch: the lowest vertex tied to the pelvis
        pel = labels == data.part_names.index("pelvis")
        out["crotch"] = float(V[pel, 2].min()) if pel.any() else float("nan")
    return out


def gt_leg_gap(data: CaptureData, frame, z_cut: float) -> float:
    from scipy.spatial import cKDTree

    V = data.gt(frame)
    li, ri = data.part_names.index("left_leg"), data.part_names.index("right_leg")
    A = V[(data.part == li) & (V[:, 2] < z_cut)]
    B = V[(data.part == ri) & (V[:, 2] < z_cut)]
    return float(cKDTree(B).query(A)[0].min()) / data.height


def texture_errors(Vs, F, data: CaptureData, frames) -> list:
    """The paper's texture error for each consecutive pair of tracked frames (t, t+1)."""
    from elastic_mesh_capture.core.metrics import texture_error

    out = []
    imgs = {frames[0]: data.images(frames[0])}
    for a, b, Va, Vb in zip(frames[:-1], frames[1:], Vs[:-1], Vs[1:]):
        imgs[b] = data.images(b)
        out.append(float(texture_error(Va, Vb, F, data.rig, imgs[a], imgs[b])))
        imgs.pop(a)
    return out


def texture_floor(data: CaptureData, frames) -> float:
    """The texture error of the ground-truth mesh itself (exact correspondence): the metric's
    floor on this capture (resampling, antialiased edges, lighting that changes as the
    surface turns), to read the trackers' texture errors against."""
    return float(np.mean(texture_errors([data.gt(f) for f in frames], data.F_gt, data, frames)))


# ============================================================================================
# methods
# ============================================================================================
def run_tracker(data: CaptureData, frames, settings, resume=None, log=print) -> dict:
    """Track ``frames``; returns V per frame, faces, diagnostics, wall seconds per frame.

    With ``resume`` (the first frame's mesh) the first frame is not re-built. A frame whose
    tracking fails ends the run (``error`` names it); the frames done are kept.
    """
    from elastic_mesh_capture.core.tracker import TrackError, track

    Vs, diags, secs = [], [], []
    F = None if resume is None else np.asarray(resume["faces"], np.int32)
    if resume is not None:
        Vs.append(np.asarray(resume["V"], np.float64))
        diags.append({"frame": int(frames[0]), "stage": "resumed"})
        secs.append(float("nan"))
    error = None
    t0 = time.perf_counter()
    try:
        for res in track(data.frame, frames, settings, resume=resume):
            dt = time.perf_counter() - t0
            if res.faces is not None:
                F = np.asarray(res.faces, np.int32)
            Vs.append(np.asarray(res.V, np.float64))
            diags.append(res.diagnostics)
            secs.append(dt)
            log(f"    frame {res.frame}: {dt:.1f} s")
            t0 = time.perf_counter()
    except TrackError as e:
        error = str(e)
        log(f"    stopped: {e}")
    return {"V": Vs, "F": F, "diagnostics": diags, "seconds": secs, "error": error}


def per_frame_hulls(data: CaptureData, frames, vertices: int, resolution: int) -> tuple:
    """Visual hull mesh of every frame (remeshed to ``vertices``) and the seconds each took."""
    from elastic_mesh_capture.core.capture import Rig
    from elastic_mesh_capture.core.visual_hull import visual_hull_mesh

    meshes, secs = [], []
    for f in frames:
        fr = data.frame(f)
        t0 = time.perf_counter()
        meshes.append(visual_hull_mesh([v.mask for v in fr.views], Rig(fr.cameras),
                                       target_vertices=vertices, resolution=resolution, frame=f))
        secs.append(time.perf_counter() - t0)
    return meshes, secs


def nricp_track(V0, F, hulls, height: float, iterations: int = 5) -> tuple:
    """Non-rigid ICP tracking: the mesh of t registered onto the hull of t+1, frame by frame.

    ``trimesh.registration.nricp_amberg`` with its default stiffness schedule (smoothness
    0.01, 0.02, 0.03, 0.01; normal weight 0.5 then 0) at ``iterations`` iterations per step
    (trimesh's default is 10; 5 halves the cost with little loss), matches closer than 5 % of
    the height, nearest vertices by k-d tree (``use_faces=False``: 2-3x faster, and the hull
    is dense). Returns the vertices per frame (the first is ``V0``) and seconds per frame.
    """
    import trimesh
    from trimesh.registration import nricp_amberg

    steps = [[0.01, 0, 0.5, iterations], [0.02, 0, 0.5, iterations], [0.03, 0, 0.5, iterations],
             [0.01, 0, 0.0, iterations]]
    Vs, secs = [np.asarray(V0, np.float64)], [0.0]
    for Vh, Fh in hulls[1:]:
        t0 = time.perf_counter()
        src = trimesh.Trimesh(Vs[-1], F, process=False)
        tgt = trimesh.Trimesh(Vh, Fh, process=False)
        Vs.append(np.asarray(nricp_amberg(src, tgt, steps=steps, distance_threshold=0.05 * height,
                                          use_faces=False), np.float64))
        secs.append(time.perf_counter() - t0)
    return Vs, secs


def summarize_method(per_frame: list, extra: dict | None = None) -> dict:
    """Sequence summary of per-frame metric dicts (max drift, min IoU, ...)."""
    s = {}
    keys = {k for d in per_frame for k in d}
    for k in ("drift_mean", "drift_max", "sd", "to_gt", "from_gt", "iou_mean"):
        if k in keys:
            vals = [d[k] for d in per_frame if k in d]
            s[f"{k}_mean"] = float(np.mean(vals))
            s[f"{k}_worst"] = float(np.min(vals) if k.startswith("iou") else np.max(vals))
    if "iou_min" in keys:
        s["iou_min"] = float(min(d["iou_min"] for d in per_frame))
        s["silhouette_error"] = float(np.mean([1.0 - d["iou_mean"] for d in per_frame]))
    if "self_intersections" in keys:
        s["self_intersections_max"] = int(max(d["self_intersections"] for d in per_frame))
    s.update(extra or {})
    return s


def _strip(diag: dict) -> dict:
    return {k: v for k, v in diag.items() if k in ("frame", "stage", "iterations", "converged",
                                                   "stopped_by", "best_iteration",
                                                   "rigid_clusters", "textured_vertices",
                                                   "repulsion_pairs", "seconds", "stage_seconds")}


def bench_capture(data: CaptureData, settings, args, log=print) -> tuple[dict, dict]:
    """Every method on one capture. Returns (JSON-able results, the tracker run for reuse)."""
    from elastic_mesh_capture.core.metrics import bind_to_surface, peak_memory_mb, topology_constant

    frames = data.frames[: args.frames] if args.frames else data.frames
    t_start = time.perf_counter()
    log(f"[{data.name}] tracker on frames {frames[0]}-{frames[-1]} ({len(data.rig)} cameras)")
    run = run_tracker(data, frames, settings, log=log)
    F, Vs = run["F"], run["V"]
    binding = bind_to_surface(Vs[0], data.gt(frames[0]), data.F_gt)
    done = frames[: len(Vs)]
    methods = {}
    parts = vertex_parts(binding, data)
    tr = [dict(frame=f, **frame_metrics(V, F, data, f, binding, parts=parts)) for f, V in zip(done, Vs)]
    for d, sec, dg in zip(tr, run["seconds"], run["diagnostics"]):
        d["seconds"] = sec
        d["stage_seconds"] = dg.get("stage_seconds", {})
    tex = texture_errors(Vs, F, data, done) if len(Vs) > 1 else []
    track_secs = [s for s in run["seconds"][1:] if np.isfinite(s)]
    stages = stage_medians(tr[1:])
    methods["tracker"] = {"frames": tr, "summary": summarize_method(tr, {
        "topology_constant": True, "vertices": int(len(Vs[0])), "error": run["error"],
        "texture_error": float(np.mean(tex)) if tex else float("nan"),
        "initial_seconds": run["seconds"][0],
        "seconds_per_frame_median": float(np.median(track_secs)) if track_secs else float("nan"),
        "stage_seconds_median": stages, "peak_memory_mb": peak_memory_mb(),
        "frames_done": len(Vs), "frames_asked": len(frames)})}
    log(f"[{data.name}] per-frame visual hulls")
    hulls, hsecs = per_frame_hulls(data, frames, len(Vs[0]), settings.hull_resolution)
    vh = [dict(frame=f, **frame_metrics(Vh, Fh, data, f, None), seconds=s,
               vertices=int(len(Vh))) for f, (Vh, Fh), s in zip(frames, hulls, hsecs)]
    methods["visual_hull"] = {"frames": vh, "summary": summarize_method(vh, {
        "topology_constant": bool(topology_constant([Fh for _, Fh in hulls])),
        "seconds_per_frame_median": float(np.median(hsecs))})}
    st = [dict(frame=f, **frame_metrics(Vs[0], F, data, f, binding, intersections=(i == 0)))
          for i, f in enumerate(frames)]
    for d in st[1:]:
        d["self_intersections"] = st[0]["self_intersections"]
    methods["static"] = {"frames": st, "summary": summarize_method(st, {"topology_constant": True})}
    if not args.skip_nricp:
        log(f"[{data.name}] non-rigid ICP (trimesh nricp_amberg)")
        Vn, nsecs = nricp_track(Vs[0], F, hulls, data.height, args.nricp_iterations)
        nr = [dict(frame=f, **frame_metrics(V, F, data, f, binding), seconds=s)
              for f, V, s in zip(frames, Vn, nsecs)]
        ntex = texture_errors(Vn, F, data, frames)
        methods["nricp"] = {"frames": nr, "summary": summarize_method(nr, {
            "topology_constant": True, "texture_error": float(np.mean(ntex)),
            "seconds_per_frame_median": float(np.median(nsecs[1:]))})}
    render = {}
    if (data.folder / "render.json").exists():
        info = json.loads((data.folder / "render.json").read_text())
        render = {k: info.get(k) for k in ("size", "samples", "denoiser", "blender")}
    out = {"name": data.name, "folder": str(data.folder), "height": data.height, "render": render,
           "cameras": len(data.rig), "resolution": [data.rig[0].width, data.rig[0].height],
           "gt_vertices": int(data.V_gt.shape[1]), "frames": [int(f) for f in frames],
           "gt_motion": gt_motion(data, frames), "methods": methods,
           "diagnostics": [_strip(d) for d in run["diagnostics"]]}
    if "left_leg" in data.part_names and "right_leg" in data.part_names:
        out["legs"] = legs_section(data, frames, Vs, F, binding, hulls)
    log(f"[{data.name}] motion-flow accuracy")
    out["flow"] = flow_accuracy(data, done, Vs, F, binding, settings)
    out["seconds"] = time.perf_counter() - t_start
    return out, {"V": Vs, "F": F, "frames": done, "binding": binding, "seconds": run["seconds"],
                 "diagnostics": run["diagnostics"], "hulls": hulls}


def gt_motion(data: CaptureData, frames) -> dict:
    """Ground-truth per-frame vertex displacement / height: mean and max over the capture."""
    V = np.stack([data.gt(f) for f in frames])
    d = np.linalg.norm(np.diff(V, axis=0), axis=2) / data.height
    return {"mean": float(d.mean()), "max": float(d.max())}


def legs_section(data: CaptureData, frames, Vs, F, binding, hulls) -> dict:
    """Do the tracked legs stay apart where the per-frame hull fuses them? (crossing)"""
    pel = data.part_names.index("pelvis") if "pelvis" in data.part_names else None
    V0 = data.gt(frames[0])
    z_cut = (float(V0[data.part == pel, 2].min()) if pel is not None else float(np.median(V0[:, 2]))) \
        - 0.02 * data.height
    labels = vertex_parts(binding, data)
    rows = []
    for i, f in enumerate(frames):
        r = {"frame": int(f), "gt_gap": gt_leg_gap(data, f, z_cut),
             "hull_components": components_below(hulls[i][0], hulls[i][1], z_cut)}
        if pel is not None:
            r["gt_crotch"] = float(data.gt(f)[data.part == pel, 2].min())
        if i < len(Vs):
            m = legs_metrics(Vs[i], F, labels, data, f, z_cut)
            r.update(track_gap=m["gap"], track_components=m["components"],
                     track_crotch=m.get("crotch"))
        rows.append(r)
    return {"z_cut": z_cut, "frames": rows}


def legs_kept_apart(legs: dict) -> tuple[list, list]:
    """Frames of :func:`legs_section` where the per-frame hull fuses the legs, and those of them
    where the tracked mesh keeps them as two pieces with a positive gap."""
    fused = [r["frame"] for r in legs["frames"] if r["hull_components"] < 2]
    apart = [r["frame"] for r in legs["frames"] if r["hull_components"] < 2 and
             r.get("track_components", 0) >= 2 and (r.get("track_gap") or 0) > 0]
    return fused, apart


def flow_accuracy(data: CaptureData, frames, Vs, F, binding, settings, pairs: int = 4) -> dict:
    """The motion flow's error against the ground truth's motion, per part, with and without
    the support (core.motion_flow, "Support"), on ``pairs`` frame pairs spread over the track.

    The flow starts from the tracked mesh of ``t``; its displacement ``e - q^t`` is compared
    with the ground-truth displacement of the surface points the vertices were tied to at the
    first frame (the binding), so the mesh's own drift does not count."""
    import dataclasses

    from elastic_mesh_capture.core import tracker as T
    from elastic_mesh_capture.core.motion_flow import motion_flow

    def tied(f):
        tri = data.gt(f)[data.F_gt[binding.face]]
        return np.einsum("ij,ijk->ik", binding.bary, tri)

    st = settings if settings.flow_support > 0 else dataclasses.replace(
        settings, flow_support=T.TrackerSettings().flow_support)
    # the support on the hull of t+1 too (TrackerSettings.flow_support_next), at the run's
    # tolerance, or at FLOW_SUPPORT_NEXT when the run has it off
    st_next = dataclasses.replace(st, flow_support_next=st.flow_support_next or FLOW_SUPPORT_NEXT)
    labels = vertex_parts(binding, data)
    idx = sorted(set(np.linspace(0, len(Vs) - 2, pairs).round().astype(int))) if len(Vs) > 1 else []
    acc = {nm: {"motion": [], "plain": [], "support": [], "support_next": [], "supported": [],
                "supported_next": []} for nm in data.part_names}
    for i in idx:
        f0, f1 = frames[i], frames[i + 1]
        fr0, fr1 = data.frame(f0), data.frame(f1)
        X = Vs[i]
        g = tied(f1) - tied(f0)
        hull0, hull1 = T.flow_hull(fr0, st), T.flow_hull(fr1, st)
        sup, _ = T.flow_support(X, hull0, fr0, st)
        kw = {"faces": F, "damping": st.flow_damping}
        ends = {"plain": motion_flow(X, hull1[0], **kw)[1]}
        ends["support"] = ends["plain"] if sup is None else motion_flow(X, hull1[0], support=sup, **kw)[1]
        predicted = 2.0 * X - Vs[i - 1] if i > 0 else X        # the tracker's: V_prev = V at the start
        sup_n, _ = T.flow_support(X, hull0, fr0, st_next, predicted=predicted, hull_next=hull1,
                                  frame_next=fr1)
        ends["support_next"] = (ends["plain"] if sup_n is None
                                else motion_flow(X, hull1[0], support=sup_n, **kw)[1])
        for p, nm in enumerate(data.part_names):
            sel = labels == p
            if not sel.any():
                continue
            acc[nm]["motion"].append(float(np.linalg.norm(g[sel], axis=1).mean()))
            for k, e in ends.items():
                acc[nm][k].append(float(np.linalg.norm((e - X)[sel] - g[sel], axis=1).mean()))
            acc[nm]["supported"].append(float(sup[sel].mean()) if sup is not None else 1.0)
            acc[nm]["supported_next"].append(float(sup_n[sel].mean()) if sup_n is not None else 1.0)
    rows = {nm: {k: float(np.mean(v)) / (1.0 if k.startswith("supported") else data.height)
                 for k, v in d.items()} for nm, d in acc.items() if d["motion"]}
    return {"pairs": [[int(frames[i]), int(frames[i + 1])] for i in idx], "parts": rows,
            "tolerance_voxels": st.flow_support, "tolerance_next_voxels": st_next.flow_support_next}


def bench_ablations(data: CaptureData, full_run: dict, settings, args, log=print) -> dict:
    """Each force set to 0, and Eq. (14) off, against the full model, on the first frames."""
    import dataclasses

    n = min(args.ablation_frames, len(full_run["V"]))
    frames = full_run["frames"][:n]
    F = full_run["F"]
    V0 = full_run["V"][0]
    resume = {"frame": frames[0], "V": V0, "V_prev": V0, "faces": F, "rest": V0}
    variants = {"full model": None}
    for k in ABLATIONS:
        variants[f"{k} = 0"] = dataclasses.replace(
            settings, weights=dataclasses.replace(settings.weights, **{k: 0.0}))
    variants["Eq. (14) off"] = dataclasses.replace(settings, texture_propagation=False)
    # the choices the paper leaves open (docs/method.md), each undone in turn
    variants["drift dead zone 0"] = dataclasses.replace(settings, drift_dead_zone=0.0)
    variants["drift dead zone 1"] = dataclasses.replace(settings, drift_dead_zone=1.0)
    variants["flow support off"] = dataclasses.replace(settings, flow_support=0.0)
    variants["isotropic drift dead zone"] = dataclasses.replace(settings, drift_normal=False)
    variants["no F_e smoothing"] = dataclasses.replace(settings, photometric_smoothing=0)
    variants["no contact guard"] = dataclasses.replace(
        settings, integrator=dataclasses.replace(settings.integrator, collision_every=0))
    variants["contact guard: full revert, 1 ring"] = dataclasses.replace(
        settings, integrator=dataclasses.replace(settings.integrator, collision_backoff=0.0,
                                                 collision_rings=1))
    variants["F_s running scale"] = dataclasses.replace(
        settings, integrator=dataclasses.replace(settings.integrator, fresh_scale=""))
    variants["80 iterations"] = dataclasses.replace(
        settings, integrator=dataclasses.replace(settings.integrator, max_iterations=80))
    t0 = time.perf_counter()
    rows = {}
    for name, st in variants.items():
        if st is None:
            Vs = full_run["V"][:n]
            err = None
            secs = full_run.get("seconds", [])[1:n]
        else:
            log(f"[ablation {data.name}] {name}")
            run = run_tracker(data, frames, st, resume=resume, log=log)
            Vs, err = run["V"], run["error"]
            secs = run["seconds"][1:]
        pf = [frame_metrics(V, F, data, f, full_run["binding"]) for f, V in zip(frames, Vs)]
        tex = texture_errors(Vs, F, data, frames[: len(Vs)]) if len(Vs) > 1 else []
        rows[name] = summarize_method(pf[1:] if len(pf) > 1 else pf, {
            "texture_error": float(np.mean(tex)) if tex else float("nan"),
            "frames_done": len(Vs), "error": err,
            "seconds_per_frame_median": float(np.median(secs)) if len(secs) else float("nan"),
            "drift_per_frame": [d["drift_mean"] for d in pf],
            "iou_per_frame": [d["iou_min"] for d in pf]})
    return {"capture": data.name, "frames": [int(f) for f in frames], "variants": rows,
            "seconds": time.perf_counter() - t0}


#: Whole-capture variants of the tracker (``--set`` strings), each run on every benchmarked
#: capture from its frame-0 mesh: choices whose effect builds up over a capture, which the
#: five-frame ablations cannot show.
FLOW_SUPPORT_NEXT = 0.5      # voxels: flow_accuracy's "support at t and t+1" when the run has it off

CAPTURE_VARIANTS = {
    "the paper's loop: start at the mesh of t": ["warm_start=none"],
    "40 iterations": ["integrator.max_iterations=40"],
    "stop at the step's plateau": ["integrator.plateau_window=5", "integrator.plateau_tol=0.1"],
    "flow damping 0.05": ["flow_damping=0.05"],
    "contact guard without sliding or releasing": ["integrator.collision_slide=0",
                                                   "integrator.collision_release="],
    "the paper's Eq. (3): no first-frame textures": ["anchor_weight=0"],
    "the paper's Eq. (10): inertia along straight lines": ["inertia_rotation=off"],
    "the paper's loop: F_e at every iteration": ["photometric_every=1", "photometric_move=0"],
    "F_e re-sampled only where a patch moved": ["photometric_move=0.1"],
    "the paper's C_v: no erosion": ["visibility_erode=0"],
    "no flow support at t+1": ["flow_support_next=0"],
}


def bench_variants(runs: dict, settings, log=print) -> dict:
    """Every :data:`CAPTURE_VARIANTS` entry on every capture of ``runs`` (name -> (data, run))
    against the defaults' run: worst-frame drift, minimum IoU, self-intersections, legs kept
    apart where the hull fuses them, seconds per frame."""
    import copy

    from elastic_mesh_capture.core import cli as core_cli

    t0 = time.perf_counter()
    out = {}
    for name, (data, full) in runs.items():
        frames, F, V0 = full["frames"], full["F"], full["V"][0]
        resume = {"frame": frames[0], "V": V0, "V_prev": V0, "faces": F, "rest": V0}
        rows = {}
        for vname, sets in {"defaults": None, **CAPTURE_VARIANTS}.items():
            if sets is None:
                Vs, secs, err = full["V"], full["seconds"][1:], None
            else:
                log(f"[variant {data.name}] {vname}")
                st = core_cli.apply_settings(copy.deepcopy(settings),
                                             [core_cli.parse_setting(x) for x in sets])
                run = run_tracker(data, frames, st, resume=resume, log=log)
                Vs, secs, err = run["V"], run["seconds"][1:], run["error"]
            pf = [frame_metrics(V, F, data, f, full["binding"]) for f, V in zip(frames, Vs)]
            row = summarize_method(pf[1:] if len(pf) > 1 else pf, {
                "set": sets or [], "frames_done": len(Vs), "error": err,
                "seconds_per_frame_median": float(np.median(secs)) if len(secs) else float("nan"),
                "drift_per_frame": [d["drift_mean"] for d in pf]})
            if "left_leg" in data.part_names and "right_leg" in data.part_names:
                fused, apart = legs_kept_apart(legs_section(data, frames, Vs, F, full["binding"],
                                                            full["hulls"]))
                row["legs_fused"], row["legs_apart"] = len(fused), len(apart)
            rows[vname] = row
        out[data.name] = rows
    return {"captures": out, "seconds": time.perf_counter() - t0}


def variants_table(var: dict) -> list[str]:
    L = ["| capture | variant | `--set` | worst-frame drift | IoU min | self-int. | legs apart | s / frame |",
         "|---|---|---|---|---|---|---|---|"]
    for cap, rows in var["captures"].items():
        for name, r in rows.items():
            legs = f"{r['legs_apart']} of {r['legs_fused']}" if "legs_fused" in r else "n/a"
            sets = " ".join(f"`{x}`" for x in r.get("set", [])) or "(none)"
            L.append(f"| {cap} | {name} | {sets} | {_pct(r.get('drift_mean_worst'))} | "
                     f"{_num(r.get('iou_min'), '{:.4f}')} | {_num(r.get('self_intersections_max'))} | "
                     f"{legs} | {_num(r.get('seconds_per_frame_median'), '{:.1f}')}"
                     + (" (stopped)" if isinstance(r.get("error"), str) else "") + " |")
    return L


#: Jittered frame-0 starts of the sensitivity section: Gaussian noise of this standard
#: deviation (world units; a micrometre on the captures here) on every vertex, one per seed.
JITTER_SIGMA = 1e-6
JITTER_SEEDS = (1, 2, 3)


def jittered_start(V0, F, frame: int, seed: int, sigma: float = JITTER_SIGMA) -> dict:
    """A tracker resume state at ``frame``: the frame-0 mesh ``V0`` moved by Gaussian noise of
    standard deviation ``sigma`` (same noise for every call with the same ``seed``)."""
    V = np.asarray(V0, np.float64) + np.random.default_rng(seed).normal(scale=sigma,
                                                                        size=np.shape(V0))
    return {"frame": int(frame), "V": V, "V_prev": V, "faces": F, "rest": V}


def truth_start(data: CaptureData, full: dict) -> dict:
    """A tracker resume state at the first frame: every vertex of the frame-0 mesh moved onto
    the ground-truth point it is tied to (``full["binding"]``), so that the frame-0 mesh has no
    error of its own. The move can make faces intersect where the mesh was far from the truth
    (the contact guard tolerates the pairs a track starts with)."""
    f0 = full["frames"][0]
    P = full["binding"].points(data.gt(f0), data.F_gt)
    return {"frame": int(f0), "V": P, "V_prev": P, "faces": full["F"], "rest": P}


TRUTH_ROW = "on the ground truth"


def bench_sensitivity(runs: dict, settings, seeds=JITTER_SEEDS, sigma: float = JITTER_SIGMA,
                      truth: bool = True, log=print) -> dict:
    """How much the headline figures move when the frame-0 mesh moves by ``sigma``: each
    capture of ``runs`` (name -> (data, run)) is tracked again from jittered copies of its
    frame-0 mesh, scored against the same binding. The spread is the noise floor under which a
    difference between two variants (or two commits) says nothing.

    With ``truth``, each capture is also tracked from its frame-0 mesh moved onto the ground
    truth (:func:`truth_start`; row :data:`TRUTH_ROW`, left out of the spread): what the
    tracker accumulates by itself, apart from the error of the frame-0 reconstruction."""
    t0 = time.perf_counter()
    out = {}
    for data, full in runs.values():
        frames, F, V0 = full["frames"], full["F"], full["V"][0]
        # (row, seed, what the log says, the resume state; None: the capture section's run)
        plans = [("unjittered", None, None, None)]
        plans += [(f"seed {seed}", seed, f"jittered, seed {seed}",
                   lambda seed=seed: jittered_start(V0, F, frames[0], seed, sigma)) for seed in seeds]
        if truth:
            plans.append((TRUTH_ROW, None, TRUTH_ROW, lambda: truth_start(data, full)))
        rows = {}
        for name, seed, said, start in plans:
            if start is None:
                Vs, err = full["V"], None
            else:
                log(f"[sensitivity {data.name}] frame-0 mesh {said}")
                run = run_tracker(data, frames, settings, resume=start(), log=log)
                Vs, err = run["V"], run["error"]
            pf = [frame_metrics(V, F, data, f, full["binding"], intersections=False)
                  for f, V in zip(frames, Vs)]
            rows[name] = {
                "seed": seed, "frames_done": len(Vs), "error": err,
                "drift_first": float(pf[0]["drift_mean"]),
                "drift_worst": float(max(d["drift_mean"] for d in pf)),
                "drift_last": float(pf[-1]["drift_mean"]),
                "iou_min": float(min(d["iou_min"] for d in pf[1:] or pf))}
        worst = [r["drift_worst"] for k, r in rows.items() if k != TRUTH_ROW]
        out[data.name] = {"rows": rows, "drift_worst_spread": float(max(worst) - min(worst))}
    return {"captures": out, "sigma": sigma, "seconds": time.perf_counter() - t0}


def sensitivity_table(sens: dict) -> list[str]:
    L = ["| capture | frame-0 mesh | frame-0 drift | worst-frame drift | last-frame drift | IoU min |",
         "|---|---|---|---|---|---|"]
    for cap, c in sens["captures"].items():
        for name, r in c["rows"].items():
            L.append(f"| {cap} | {name} | {_pct(r.get('drift_first'))} | {_pct(r['drift_worst'])} | "
                     f"{_pct(r['drift_last'])} | {_num(r['iou_min'], '{:.4f}')}"
                     + (" (stopped)" if isinstance(r.get("error"), str) else "") + " |")
    L.append("")
    for cap, c in sens["captures"].items():
        L.append(f"- {cap}: worst-frame drift spread (largest minus smallest of the rows above, "
                 f"*{TRUTH_ROW}* left out) {_pct(c['drift_worst_spread'])} of the height")
        rows = c["rows"]
        if TRUTH_ROW in rows and "unjittered" in rows:
            a, b = rows["unjittered"], rows[TRUTH_ROW]
            L.append(f"  - from a frame-0 mesh on the ground truth the worst frame drifts "
                     f"{_pct(b['drift_worst'])} (last frame {_pct(b['drift_last'])}) against "
                     f"{_pct(a['drift_worst'])} ({_pct(a['drift_last'])}) from the reconstructed "
                     f"one, whose own frame-0 drift is {_pct(a.get('drift_first'))}")
    return L


# ============================================================================================
# issue 3 checks and speed
# ============================================================================================
def _median_time(fn, repeat: int):
    ts, out = [], None
    for _ in range(max(1, repeat)):
        t0 = time.perf_counter()
        out = fn()
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts)), ts, out


def load_dome_frame():
    """dome-lkB as a Frame (images and masks of the 20 cameras), or None when absent."""
    import cv2

    sys.path.insert(0, str(ROOT / "tools"))
    import check_visual_hull as cvh
    from elastic_mesh_capture.core.forces import Frame, View

    if not (cvh.DATA / "dome-lkB").exists():
        return None
    rig, masks = cvh.load_dome()
    views = []
    for i, (cam, m) in enumerate(zip(rig, masks)):
        img = cv2.imread(str(cvh.DATA / "dome-lkB" / "images" / f"lkB_{i + 1:05d}.png"), cv2.IMREAD_COLOR)
        if img is None:
            raise FileNotFoundError(f"dome-lkB: no image for camera {cam.name}")
        views.append(View(cam, cv2.cvtColor(img, cv2.COLOR_BGR2RGB).astype(np.float32) / 255.0, m))
    return Frame(0, views)


def bench_issue3(sample: CaptureData | None, sample_run: dict | None, settings, args, log=print) -> dict:
    """Issue 3's Done-when: the dome-lkB / dino check, the sample's frame-0 mesh, speed."""
    import dataclasses

    from elastic_mesh_capture.core.capture import Rig
    from elastic_mesh_capture.core.forces.photometric import photometric_energy
    from elastic_mesh_capture.core.forces import Frame, View
    from elastic_mesh_capture.core.tracker import _hull_initial_mesh
    from elastic_mesh_capture.core.mesh import edge_lengths, vertex_normals
    from elastic_mesh_capture.core.metrics import surface_distance
    from elastic_mesh_capture.core.visibility import visible_vertices
    from elastic_mesh_capture.core.visual_hull import hull_mesh, visual_hull, visual_hull_mesh

    out = {}
    t0 = time.perf_counter()
    if sample is not None and sample_run is not None:
        f0 = sample_run["frames"][0]
        fr = sample.frame(f0)
        masks, rig = [v.mask for v in fr.views], Rig(fr.cameras)
        Vh, Fh = visual_hull_mesh(masks, rig, target_vertices=settings.vertices,
                                  resolution=settings.hull_resolution, frame=f0)
        V0, F0 = sample_run["V"][0], sample_run["F"]
        Vgt = sample.gt(f0)
        rows = {}
        # the iteration cap of the intra-frame deformation is a choice: the default against 150
        from elastic_mesh_capture.core.tracker import initial_state

        fixed = []
        for its in (60, 150):          # the energy rule off: every iteration up to the cap
            st_fixed = dataclasses.replace(settings, initial_integrator=dataclasses.replace(
                settings.initial_integrator, max_iterations=its, energy_patience=0))
            Vi, Fi, _ = initial_state(fr, st_fixed)
            fixed.append((f"frame-0 mesh ({its} iterations, no energy rule)", (Vi, Fi)))
        # the search along the normal before the gradient (TrackerSettings.initial_search)
        Vi, Fi, _ = initial_state(fr, dataclasses.replace(settings, initial_search=0.0))
        fixed.append(("frame-0 mesh (the gradient alone: `initial_search=0`)", (Vi, Fi)))
        d0 = sample_run["diagnostics"][0]
        meshes = (("raw visual hull", (Vh, Fh)),
                  (f"frame-0 mesh (default: energy rule, {d0.get('iterations')} iterations, "
                   f"best {d0.get('best_iteration')})", (V0, F0)), *fixed)
        for name, (V, F) in meshes:
            sd = surface_distance(V, F, Vgt, sample.F_gt)
            vis = visible_vertices(V, F, fr.cameras, scale=settings.visibility_scale)
            e = float(edge_lengths(V, F).mean())
            E = photometric_energy(V, vertex_normals(V, F), fr.views, vis, e)
            rows[name] = {"sd": sd["mean"] / sample.height, "sd_ab": sd["mean_ab"] / sample.height,
                          "sd_ba": sd["mean_ba"] / sample.height,
                          "sd_visible": surface_metrics(V, F, sample, f0)["sd"],
                          "E_e_sum": float(np.nansum(E)), "E_e_mean": float(np.nanmean(E)),
                          "vertices": int(len(V))}
        out["sample_frame0"] = rows
    buf = io.StringIO()
    dome = None
    try:
        sys.path.insert(0, str(ROOT / "tools"))
        import check_visual_hull as cvh

        if (cvh.DATA / "dome-lkB").exists() and not args.skip_dome_check:
            log("[issue 3] tools/check_visual_hull.py (dome-lkB leave-one-out, dino)")
            with contextlib.redirect_stdout(buf):
                ok = cvh.check_dome(100, 20000)
                print()
                ok &= cvh.check_dino(100, 10000)
            out["check_visual_hull"] = {"ok": bool(ok), "output": buf.getvalue()}
        dome = load_dome_frame()
    except Exception as e:  # noqa: BLE001 - the report says what failed
        out["check_visual_hull"] = {"ok": False, "output": buf.getvalue() + f"\nfailed: {e!r}"}
    if dome is not None:
        log("[issue 3] hull / initial-mesh speed on dome-lkB")
        masks, rig = [v.mask for v in dome.views], Rig(dome.cameras)
        t_hull, ts_hull, vol = _median_time(lambda: hull_mesh(visual_hull(masks, rig, resolution=100)),
                                            args.repeat)

        dome_settings = dataclasses.replace(settings, vertices=20000, hull_resolution=100)

        def hull_and_initial():
            # fresh views every run: their cached distance transforms and image derivatives
            # are part of the cost. The tracker's frame 0: the hull remeshed, then the
            # intra-frame deformation (its search pass included)
            fresh = Frame(dome.number, [View(v.camera, v.image, v.mask) for v in dome.views])
            return _hull_initial_mesh(fresh, dome_settings)[:4]

        t_init, ts_init, res = _median_time(hull_and_initial, args.repeat_heavy)
        out["speed"] = {"hull_1pct_seconds": t_hull, "hull_runs": ts_hull,
                        "hull_vertices": int(len(vol[0])),
                        "hull_initial_seconds": t_init, "hull_initial_runs": ts_init,
                        "initial_vertices": int(len(res[0])), "cameras": len(rig),
                        "initial_iterations": res[2].get("iterations"),
                        "initial_stopped_by": res[2].get("stopped_by"),
                        "initial_search_iterations": (res[3] or {}).get("iterations"),
                        "resolution": [rig[0].width, rig[0].height]}
    out["seconds"] = time.perf_counter() - t0
    return out


#: Issue 4's per-frame targets (seconds) by vertex count, 15 cameras at 1024x768.
SPEED_TARGETS = {15000: 3.0, 35000: 10.0}


def stage_medians(diags) -> dict:
    """Median seconds per stage over frames' diagnostics (``stage_seconds``; a stage a frame
    lacks counts 0 there)."""
    keys = sorted({k for d in diags for k in d.get("stage_seconds", {})})
    return {k: float(np.median([d.get("stage_seconds", {}).get(k, 0.0) for d in diags]))
            for k in keys}


def bench_speed(args, settings, log=print) -> dict:
    """Seconds per frame on the ``scale`` capture (35k vertices, 15 cameras 1024x768), in a
    subprocess so that its peak memory is the tracker's alone."""
    import subprocess

    sys.path.insert(0, str(ROOT / "samples"))
    from render_capture import default_out

    folder = default_out("scale", "full")
    if not (folder / "render.json").exists():
        return {"skipped": f"the scale capture is not rendered ({folder}); render it with "
                           "`.venv/bin/python samples/render_capture.py scale --size full`"}
    by_size = {int(nv): [] for nv in args.speed_vertices}
    # the vertex counts take turns, so that a slow spell of the shared machine falls on both
    for rep in range(max(1, int(args.speed_repeat))):
        for nv in by_size:
            log(f"[speed] scale capture at {nv} vertices, run {rep + 1} of {args.speed_repeat} "
                "(subprocess)")
            cmd = [sys.executable, str(Path(__file__).resolve()), "--speed-worker", str(folder),
                   "--speed-vertices", str(nv), "--speed-frames", str(args.speed_frames)]
            p = subprocess.run(cmd, capture_output=True, text=True)
            if p.returncode != 0:
                return {"skipped": f"speed worker ({nv} vertices) failed: {p.stderr[-2000:]}"}
            by_size[nv].append(json.loads(p.stdout.strip().splitlines()[-1]))
    runs = []
    for nv, reps in by_size.items():
        r = merge_speed_runs(reps)
        r["requested_vertices"] = nv
        r["target_seconds"] = SPEED_TARGETS.get(nv)
        runs.append(r)
    return {"runs": runs}


def merge_speed_runs(reps: list) -> dict:
    """One vertex count's speed record from repeated worker runs (:func:`speed_worker`): the
    medians over every tracked frame of every run, each run's frame times
    (``seconds_per_frame_runs``), the median initial mesh and the highest peak memory."""
    r = dict(reps[0])
    frames = [d for x in reps for d in x.get("frame_diagnostics", [])]
    secs = [t for x in reps for t in x["seconds_per_frame"]]
    r["seconds_per_frame_runs"] = [list(x["seconds_per_frame"]) for x in reps]
    r["seconds_per_frame"] = secs
    r["seconds_per_frame_median"] = float(np.median(secs)) if secs else float("nan")
    r["initial_seconds_runs"] = [x["initial_seconds"] for x in reps]
    r["initial_seconds"] = float(np.median(r["initial_seconds_runs"]))
    r["peak_memory_mb"] = max(x["peak_memory_mb"] for x in reps)
    r["runs"] = len(reps)
    if frames:
        r["stage_seconds_median"] = stage_medians(frames)
        for key, out in (("read_ahead_seconds", "read_ahead_seconds_median"),
                         ("cpu_seconds", "cpu_seconds_per_frame_median")):
            vals = [d[key] for d in frames if key in d]
            r[out] = float(np.median(vals)) if vals else None
    r.pop("frame_diagnostics", None)
    return r


def speed_worker(folder, vertices: int, frames: int) -> dict:
    from elastic_mesh_capture.core.metrics import peak_memory_mb
    from elastic_mesh_capture.core.tracker import TrackerSettings

    data = CaptureData(folder, "scale")
    st = TrackerSettings(vertices=vertices)
    fr = data.frames[:frames] if frames else data.frames
    run = run_tracker(data, fr, st, log=lambda *a: print(*a, file=sys.stderr))
    secs = run["seconds"][1:]
    diags = run["diagnostics"][1:]
    keep = ("stage_seconds", "read_ahead_seconds", "cpu_seconds")
    return {"capture": str(folder), "vertices": int(len(run["V"][0])), "cameras": len(data.rig),
            "frame_diagnostics": [{k: d[k] for k in keep if k in d} for d in diags],
            "resolution": [data.rig[0].width, data.rig[0].height], "frames": len(run["V"]),
            "initial_seconds": run["seconds"][0],
            "seconds_per_frame_median": float(np.median(secs)) if secs else float("nan"),
            "seconds_per_frame": secs, "error": run["error"],
            "stage_seconds_median": stage_medians(diags),
            "read_ahead_seconds_median": (float(np.median(ra)) if (ra := [
                d["read_ahead_seconds"] for d in diags if "read_ahead_seconds" in d]) else None),
            "cpu_seconds_per_frame_median": (float(np.median(cs)) if (cs := [
                d["cpu_seconds"] for d in diags if "cpu_seconds" in d]) else None),
            "peak_memory_mb": peak_memory_mb()}


# ============================================================================================
# report
# ============================================================================================
def _pct(x, nd=2) -> str:
    return "n/a" if x is None or not np.isfinite(x) else f"{100 * x:.{nd}f} %"


def _num(x, fmt="{:.3f}") -> str:
    if x is None:
        return "n/a"
    if isinstance(x, (bool, np.bool_)):
        return "yes" if x else "no"
    if isinstance(x, (int, np.integer)):
        return str(int(x))
    return "n/a" if not np.isfinite(x) else fmt.format(x)


METHOD_TITLES = {"tracker": "tracker (full model)", "nricp": "non-rigid ICP onto hulls (trimesh)",
                 "visual_hull": "per-frame visual hull", "static": "static frame-0 mesh"}


def method_table(cap: dict) -> list[str]:
    """Markdown rows: one line per method with the sequence summary."""
    L = ["| method | drift mean (worst frame) | drift max | surface to GT | from visible GT | "
         "IoU min | IoU mean | self-int. (max) | topology constant | s / frame (median) |",
         "|---|---|---|---|---|---|---|---|---|---|"]
    for key in ("tracker", "nricp", "visual_hull", "static"):
        if key not in cap["methods"]:
            continue
        s = cap["methods"][key]["summary"]
        drift = (f"{_pct(s.get('drift_mean_mean'))} ({_pct(s.get('drift_mean_worst'))})"
                 if "drift_mean_mean" in s else "n/a (no correspondence)")
        L.append(f"| {METHOD_TITLES[key]} | {drift} | {_pct(s.get('drift_max_worst'))} | "
                 f"{_pct(s.get('to_gt_mean'), 3)} | {_pct(s.get('from_gt_mean'), 3)} | "
                 f"{_num(s.get('iou_min'), '{:.4f}')} | {_num(s.get('iou_mean_mean'), '{:.4f}')} | "
                 f"{_num(s.get('self_intersections_max'))} | {_num(s.get('topology_constant'))} | "
                 f"{_num(s.get('seconds_per_frame_median'), '{:.2f}')} |")
    return L


def frame_table(cap: dict) -> list[str]:
    """Per-frame rows of the tracker (drift, surface, IoU, self-intersections, time)."""
    L = ["| frame | GT motion | drift mean | drift max | surface to GT | from visible GT | IoU min | "
         "IoU mean | self-int. | seconds |", "|---|---|---|---|---|---|---|---|---|---|"]
    fr = cap["methods"]["tracker"]["frames"]
    gt_steps = cap.get("gt_motion_per_frame") or [None] * len(fr)
    for d, g in zip(fr, gt_steps):
        L.append(f"| {d['frame']} | {_pct(g)} | {_pct(d.get('drift_mean'))} | {_pct(d.get('drift_max'))} | "
                 f"{_pct(d['to_gt'], 3)} | {_pct(d['from_gt'], 3)} | {d['iou_min']:.4f} | "
                 f"{d['iou_mean']:.4f} | {d.get('self_intersections', 'n/a')} | "
                 f"{_num(d.get('seconds'), '{:.1f}')} |")
    return L


def drift_parts_table(cap: dict) -> list[str]:
    """The tracker's drift by ground-truth part: at the first frame, at the part's worst frame
    and at the last frame, with the last frame's split across / along the surface."""
    fr = [d for d in cap["methods"]["tracker"]["frames"] if d.get("drift_by_part")]
    if not fr:
        return []
    L = ["Drift by ground-truth part (each tracked vertex belongs to the part of the point it was "
         "tied to at the first frame). *Across* is the drift's component along the surface normal "
         "there (how far off the surface the vertex is; at the first frame it is all of the "
         "drift), *along* the rest (how far it has slid from its point); both are means over "
         "the part's vertices (`core.metrics.drift_components`), so they do not add up to the "
         "mean drift.", "",
         f"| part | vertices | drift, frame {fr[0]['frame']} | worst frame | drift, frame "
         f"{fr[-1]['frame']} | across | along |", "|---|---|---|---|---|---|---|"]

    def row(name, n, series, last_across, last_along):
        worst = int(np.argmax(series))
        return (f"| {name} | {n} | {_pct(series[0])} | {_pct(series[worst])} (frame "
                f"{fr[worst]['frame']}) | {_pct(series[-1])} | {_pct(last_across)} | "
                f"{_pct(last_along)} |")
    for name, info in fr[-1]["drift_by_part"].items():
        L.append(row(name, info["vertices"], [d["drift_by_part"][name]["mean"] for d in fr],
                     info["across"], info["along"]))
    n_all = sum(i["vertices"] for i in fr[-1]["drift_by_part"].values())
    L.append(row("all", n_all, [d["drift_mean"] for d in fr], fr[-1]["drift_across"],
                 fr[-1]["drift_along"]))
    return L


def acceptance(cap: dict) -> list[str]:
    """Issue 4's Done-when on this capture, checked from the numbers (PASS/FAIL lines)."""
    tr = cap["methods"]["tracker"]
    fr = tr["frames"]
    s = tr["summary"]
    worst_drift = max(d.get("drift_mean", 0.0) for d in fr)
    min_iou = min(d["iou_min"] for d in fr)
    si = max(d.get("self_intersections", 0) for d in fr)
    done = s.get("frames_done", len(fr)) == s.get("frames_asked", len(fr))
    L = [f"- mean drift <= 1 % of height at every frame: worst {_pct(worst_drift)} -> "
         f"**{'PASS' if worst_drift <= 0.01 else 'FAIL'}**",
         f"- silhouette IoU >= 0.95 in every camera at every frame: min {min_iou:.4f} -> "
         f"**{'PASS' if min_iou >= 0.95 else 'FAIL'}**",
         f"- zero self-intersecting face pairs at every frame: max {si} -> **{'PASS' if si == 0 else 'FAIL'}**",
         f"- every frame tracked: {s.get('frames_done', len(fr))} of {s.get('frames_asked', len(fr))}"
         + ("" if done or not isinstance(s.get("error"), str) else f" (stopped: {s.get('error')})") + f" -> **{'PASS' if done else 'FAIL'}**"]
    return L


def legs_table(legs: dict, height: float) -> list[str]:
    L = [f"Below z = {legs['z_cut']:.3f} (just under the pelvis): the ground truth's leg gap, the "
         "number of connected pieces of the per-frame hull there, and the tracked mesh's pieces and "
         "the gap between its left- and right-leg vertices (labelled at frame 0 through the binding); "
         "and the crotch's height (the lowest pelvis point of the ground truth, the lowest vertex "
         "tied to the pelvis on the tracked mesh), which tells a web between the legs (the "
         "tracked crotch drawn down below the cut) from legs that touch.",
         "", "| frame | GT gap | hull pieces | tracked pieces | tracked gap | crotch GT | crotch tracked |",
         "|---|---|---|---|---|---|---|"]
    for r in legs["frames"]:
        L.append(f"| {r['frame']} | {_pct(r['gt_gap'])} | {r['hull_components']} | "
                 f"{r.get('track_components', 'n/a')} | {_pct(r.get('track_gap'))} | "
                 f"{_num(r.get('gt_crotch'), '{:.3f}')} | {_num(r.get('track_crotch'), '{:.3f}')} |")
    fused, apart = legs_kept_apart(legs)
    L += ["", f"The per-frame hull fuses the legs (one piece) at frames {fused or 'none'}; at "
          f"{len(apart)} of those {len(fused)} frames the tracked mesh keeps them as two pieces "
          "with a positive gap."]
    return L


def flow_table(flow: dict) -> list[str]:
    pairs = ", ".join(f"{a}->{b}" for a, b in flow["pairs"])
    L = [f"The motion flow of F_d from the tracked mesh of t to the flow hull of t+1, against the "
         f"ground truth's motion of the points the vertices were tied to at the first frame "
         f"(frame pairs {pairs}; mean over vertices and pairs, / height): registering every vertex "
         f"(the paper) and with the support (vertices inside the hull of t and more than "
         f"{flow['tolerance_voxels']} voxels from its surface move with their neighbours; "
         "core.motion_flow). *Not moving* is the error of a flow of zero.", ""]
    nxt = "support_next" in next(iter(flow["parts"].values()), {})
    if nxt:
        L[-2] += (f" *Support at t and t+1* also drops the vertices whose predicted position "
                  f"(2 q^t - q^(t-1)) lies inside the hull of t+1 more than "
                  f"{flow['tolerance_next_voxels']} voxels from its surface "
                  "(`flow_support_next`, on by default).")
    L += ["| part | GT motion (= not moving) | flow error, every vertex | flow error, with support | "
          "vertices with support |" + (" flow error, support at t and t+1 | vertices with it |" if nxt else ""),
          "|---|---|---|---|---|" + ("---|---|" if nxt else "")]
    for nm, r in flow["parts"].items():
        L.append(f"| {nm} | {_pct(r['motion'])} | {_pct(r['plain'])} | {_pct(r['support'])} | "
                 f"{r['supported'] * 100:.0f} % |"
                 + (f" {_pct(r['support_next'])} | {r['supported_next'] * 100:.0f} % |" if nxt else ""))
    return L


def ablation_table(ab: dict) -> list[str]:
    L = ["| variant | drift mean | drift max | IoU min | silhouette error (1 - IoU) | texture error (MSE, 256 levels) | self-int. | frames done | s / frame |",
         "|---|---|---|---|---|---|---|---|---|"]
    for name, s in ab["variants"].items():
        L.append(f"| {name} | {_pct(s.get('drift_mean_mean'))} | {_pct(s.get('drift_max_worst'))} | "
                 f"{_num(s.get('iou_min'), '{:.4f}')} | {_pct(s.get('silhouette_error'), 3)} | "
                 f"{_num(s.get('texture_error'), '{:.2f}')} | {_num(s.get('self_intersections_max'))} | "
                 f"{s.get('frames_done')}" + (" (stopped)" if isinstance(s.get("error"), str) else "")
                 + f" | {_num(s.get('seconds_per_frame_median'), '{:.1f}')} |")
    return L


def paper_claims(ab: dict) -> list[str]:
    """Which of the paper's Sec. 3.1 ablation claims this run reproduces."""
    v = ab["variants"]
    full = v.get("full model", {})

    def cmp(name, key, what):
        if name not in v or not np.isfinite(v[name].get(key, np.nan)) or not np.isfinite(full.get(key, np.nan)):
            return f"- {what}: not measured"
        a, b = v[name][key], full[key]
        return (f"- {what}: {b:.4g} (full) vs {a:.4g} ({name}) -> "
                f"**{'reproduces' if a > b else 'does not reproduce'}**")

    return [cmp("alpha = 0", "texture_error", "texture error rises with alpha = 0"),
            cmp("beta = 0", "silhouette_error", "silhouette error rises with beta = 0"),
            cmp("Eq. (14) off", "texture_error",
                f"texture MSE lower with (14) than without (paper: {PAPER['texture_error_on']} vs "
                f"{PAPER['texture_error_off']})")]


def build_report(results: dict, plots: str = "docs/benchmarks") -> str:
    """BENCHMARKS.md from a results dict (as written to results.json); pure, no I/O."""
    m = results.get("machine", {})
    L = ["# Benchmarks", "",
         "Generated by `tools/bench.py` (`./emc bench`) from `docs/benchmarks/results.json`; every "
         "number below comes from that run. Regenerate with the command given under each table.", "",
         "## Machine", "",
         f"- host `{m.get('hostname')}`, CPU {_cpu_text(m)}, {m.get('cores')} logical cores, load "
         f"average at start {m.get('load_average')} (the cores are shared with other jobs, so times "
         "are pessimistic)",
         "- each section below names the machine it ran on (sections kept from an earlier "
         "invocation may come from another one). The tracker is reproducible bit for bit on "
         "one machine but not across CPU models: their floating-point rounding differs (numpy's "
         "and OpenCV's vector code paths), and over the tens of iterations of every frame such "
         "differences grow into visible ones, so compare figures from the same machine",
         f"- Python {m.get('python')}, numpy {m.get('numpy')}, {m.get('platform')}",
         f"- last invocation started {m.get('date')} and took {_num(results.get('seconds'), '{:.0f}')} s: "
         f"`{results.get('command')}`",
         f"- sections in this report (each names the invocation that produced it; `./emc bench` runs "
         f"them all in one go): {_sections_total(results)}", "",
         "Drift is the distance of a tracked vertex from the ground-truth surface point it was tied to "
         "at the first frame; *surface to GT* is the mean distance from the mesh's surface to the "
         "ground truth, *from visible GT* the mean distance from the ground-truth surface that some "
         "camera sees to the mesh (the ground truth has interior surface where its tubes "
         "interpenetrate, which is left out of that side); all / the subject's height. IoU is per "
         "camera with pixel coverage. Per-stage times are medians over the tracked frames.", ""]
    for name, cap in results.get("captures", {}).items():
        L += [f"## Capture `{name}`", "",
              f"{cap['cameras']} cameras at {cap['resolution'][0]}x{cap['resolution'][1]}, frames "
              f"{cap['frames'][0]}-{cap['frames'][-1]} ({len(cap['frames'])}), subject height "
              f"{cap['height']:.3f}, ground truth {cap['gt_vertices']} vertices; ground-truth motion per "
              f"frame: mean {_pct(cap['gt_motion']['mean'])}, max {_pct(cap['gt_motion']['max'])} of the "
              f"height. Tracker mesh: {cap['methods']['tracker']['summary'].get('vertices')} vertices."
              + (f" Rendered ({cap['render'].get('size')} size) with Cycles {cap['render'].get('blender')}, "
                 f"{cap['render'].get('samples')} samples per pixel, denoiser {cap['render'].get('denoiser')}."
                 if cap.get("render") else ""),
              "", _section_run(cap), ""]
        L += method_table(cap) + [""]
        s = cap["methods"]["tracker"]["summary"]
        L += ["Issue 4 acceptance on this capture:", ""] + acceptance(cap) + [""]
        fl = (results.get("texture_floor") or {}).get("values", {}).get(name)
        L += [f"Tracker: texture error {_num(s.get('texture_error'), '{:.2f}')}"
              + (f" (the ground truth's own: {fl:.2f}, the metric's floor here)" if fl is not None else "")
              + (f" (non-rigid ICP: {_num(cap['methods']['nricp']['summary'].get('texture_error'), '{:.2f}')})"
                 if "nricp" in cap["methods"] else "")
              + f"; initial mesh {_num(s.get('initial_seconds'), '{:.1f}')} s; "
              f"{_num(s.get('seconds_per_frame_median'), '{:.2f}')} s per tracked frame (median); "
              f"peak memory of the bench process so far {_num(s.get('peak_memory_mb'), '{:.0f}')} MiB.", ""]
        stages = s.get("stage_seconds_median", {})
        if stages:
            L += ["| stage | median s / frame |", "|---|---|"]
            L += [f"| {k} | {v:.3f} |" for k, v in sorted(stages.items(), key=lambda kv: -kv[1])]
            L += [""]
        L += ["Per frame (tracker):", ""] + frame_table(cap) + [""]
        parts_rows = drift_parts_table(cap)
        if parts_rows:
            L += parts_rows + [""]
        L += [f"![drift]({plots}/{name}_drift.png) ![iou]({plots}/{name}_iou.png)", ""]
        if "legs" in cap:
            L += ["### Legs that cross and touch", ""] + legs_table(cap["legs"], cap["height"]) + [""]
        if cap.get("flow"):
            L += ["### Motion flow", ""] + flow_table(cap["flow"]) + [""]
    ab = results.get("ablations")
    if ab:
        L += [f"## Ablations (capture `{ab['capture']}`, frames {ab['frames'][0]}-{ab['frames'][-1]})", "",
              "Each variant starts from the same frame-0 mesh; drift, IoU and silhouette error over the "
              "tracked frames; texture error is the paper's (the mesh at t+1 textured with the images "
              "of t, compared with the images of t+1; mean squared error per pixel and channel on 256 "
              "levels), averaged over the frame pairs.", "",
              _section_run(ab), ""]
        fl = (results.get("texture_floor") or {}).get("values", {}).get(ab["capture"])
        L += ablation_table(ab) + [""] + ([f"The ground truth's own texture error on this capture (all its frames): "
                                           f"{fl:.2f}.", ""] if fl is not None else [])
        L += ["The paper's claims (Sec. 3.1):", ""] + paper_claims(ab) + [""]
        L += [f"![ablations]({plots}/ablations_drift.png)", ""]
    var = results.get("variants")
    if var:
        L += ["## Whole-capture variants", "",
              "Each variant tracks the whole capture from the defaults' frame-0 mesh (the effect of "
              "these choices builds up over the frames, which the five-frame ablations above cannot "
              "show); drift, IoU and self-intersections as in the capture sections, *legs apart* "
              "as in \"Legs that cross and touch\". *start at the mesh of t*: "
              "`TrackerSettings.warm_start` (by default each frame's deformation starts from the "
              "motion flow's prediction; the paper's loop starts it at the mesh of t); "
              "*flow damping*: the motion flow's coarse rigid solves (`core.motion_flow`, "
              "`damping`).", "", _section_run(var), ""]
        L += variants_table(var) + [""]
    sens = results.get("sensitivity")
    if sens:
        L += ["## Sensitivity to the frame-0 mesh", "",
              f"Each capture tracked again from its frame-0 mesh with every vertex moved by "
              f"Gaussian noise of standard deviation {sens['sigma']:g} world units (one draw per "
              "seed), scored against the same binding as the capture sections. Tracking is "
              "deterministic on one machine, but the deformation amplifies tiny differences: a "
              "difference between variants, ablations or commits smaller than this spread cannot "
              "be told from noise (and three seeds can only underestimate the spread).", "",
              f"The row *{TRUTH_ROW}* starts instead from the frame-0 mesh with every vertex moved "
              "onto the ground-truth point it is tied to: its frame-0 drift is zero, so what it "
              "shows is what the tracker accumulates by itself, and the difference to the "
              "unjittered row is the share of the frame-0 reconstruction's error. Moving the "
              "vertices can make faces intersect where the mesh was far from the truth; the "
              "contact guard tolerates them.", "",
              _section_run(sens), ""]
        L += sensitivity_table(sens) + [""]
    i3 = results.get("issue3")
    if i3:
        L += ["## Issue 3 checks (visual hull, initial mesh)", "",
              _section_run(i3), ""]
        if "sample_frame0" in i3:
            L += ["Sample, frame 0 (two-sided surface distance of `core.metrics.surface_distance`, and the "
                  "same with only the visible ground truth; E_e of Eq. (3) summed over the vertices, at "
                  "the frame's own images, no reference texture):", "",
                  "| mesh | vertices | two-sided distance | (mesh->GT, GT->mesh) | two-sided, visible GT | E_e summed | E_e mean |",
                  "|---|---|---|---|---|---|---|"]
            for k, r in i3["sample_frame0"].items():
                L.append(f"| {k} | {r['vertices']} | {_pct(r['sd'], 3)} | {_pct(r['sd_ab'], 3)}, "
                         f"{_pct(r['sd_ba'], 3)} | {_pct(r['sd_visible'], 3)} | {r['E_e_sum']:.1f} | {r['E_e_mean']:.4f} |")
            r0 = i3["sample_frame0"]["raw visual hull"]
            r1 = next(v for k, v in i3["sample_frame0"].items() if k.startswith("frame-0 mesh"))
            L += ["", f"- frame-0 mesh two-sided distance < 0.5 % of height: {_pct(r1['sd'], 3)} -> "
                  f"**{'PASS' if r1['sd'] < 0.005 else 'FAIL'}**",
                  f"- its summed E_e lower than the raw hull's: {r1['E_e_sum']:.1f} vs {r0['E_e_sum']:.1f} "
                  f"-> **{'PASS' if r1['E_e_sum'] < r0['E_e_sum'] else 'FAIL'}** (per vertex: "
                  f"{r1['E_e_mean']:.4f} vs {r0['E_e_mean']:.4f}"
                  + ("; the meshes have different vertex counts" if r1["vertices"] != r0["vertices"] else "")
                  + ")", ""]
        if "speed" in i3:
            sp = i3["speed"]
            L += [f"dome-lkB ({sp['cameras']} cameras {sp['resolution'][0]}x{sp['resolution'][1]}), "
                  "median of the runs listed:", "",
                  f"- visual hull (carve + mesh) at 1 % of the height per voxel: {sp['hull_1pct_seconds']:.2f} s "
                  f"(runs {', '.join(f'{t:.2f}' for t in sp['hull_runs'])}) -> "
                  f"**{'PASS' if sp['hull_1pct_seconds'] < 2 else 'FAIL'}** (< 2 s)",
                  f"- visual hull + remesh + initial mesh at {sp['initial_vertices']} vertices "
                  + (f"(the search along the normal {sp['initial_search_iterations']} iterations, then "
                     if sp.get("initial_search_iterations") is not None else "(")
                  + f"{sp.get('initial_iterations')} iterations, stopped by {sp.get('initial_stopped_by')}): "
                  f"{sp['hull_initial_seconds']:.1f} s (runs {', '.join(f'{t:.1f}' for t in sp['hull_initial_runs'])}) -> "
                  f"**{'PASS' if sp['hull_initial_seconds'] < 10 else 'FAIL'}** (< 10 s)", ""]
        if "check_visual_hull" in i3:
            L += ["`tools/check_visual_hull.py` output:", "", "```", i3["check_visual_hull"]["output"].rstrip(),
                  "```", ""]
    tf = results.get("texture_floor")
    if tf:
        L += ["## Texture error of the ground truth", "",
              "The paper's texture error of the ground-truth mesh itself (exact correspondence): the "
              "floor of the metric on these captures (image resampling, antialiased edges, shading that "
              "changes as the surface turns). The captures' noise textures are far richer than a real "
              "costume, so the absolute values are not comparable with the paper's 9.82-10.20.", "",
              "| capture | texture error (MSE, 256 levels) |", "|---|---|"]
        L += [f"| {k} | {v:.2f} |" for k, v in tf["values"].items()]
        L += ["", _section_run(tf), ""]
    sp = results.get("speed")
    if sp:
        L += ["## Speed (scale capture: 15 cameras at 1024x768)", "", _section_run(sp), ""]
        if "skipped" in sp:
            L += [f"Skipped: {sp['skipped']}", ""]
        for r in sp.get("runs", [sp] if "vertices" in sp else []):
            target = r.get("target_seconds")
            verdict = "" if target is None else (
                f" -> **{'PASS' if r['seconds_per_frame_median'] <= target else 'FAIL'}** (target <= {target:g} s)")
            if len(r.get("seconds_per_frame_runs") or []) > 1:
                runs_ = r["seconds_per_frame_runs"]
                head = (f"{len(runs_)} runs of {r['frames']} frames (a process per run, the vertex "
                        "counts taking turns; a run's first frame is the initial mesh): initial "
                        f"mesh {r['initial_seconds']:.1f} s (median; runs "
                        + ", ".join(f"{x:.1f}" for x in r["initial_seconds_runs"]) + ")")
                times = (f"median of the {sum(len(x) for x in runs_)} tracked frames; "
                         + "; ".join(f"run {i + 1}: " + ", ".join(f"{x:.1f}" for x in xs)
                                     for i, xs in enumerate(runs_)))
                mem = "peak memory (the highest of the runs)"
            else:
                head = (f"{r['frames']} frames in one process (the first is the initial mesh): "
                        f"initial mesh {r['initial_seconds']:.1f} s")
                times = "median; frames " + ", ".join(f"{x:.1f}" for x in r["seconds_per_frame"])
                mem = "peak memory"
            L += [f"{r['vertices']} vertices, {r['cameras']} cameras at {r['resolution'][0]}x"
                  f"{r['resolution'][1]}, {head}, **{r['seconds_per_frame_median']:.1f} s per "
                  f"tracked frame** ({times}){verdict}; {mem} "
                  f"{r['peak_memory_mb']:.0f} MiB -> **{'PASS' if r['peak_memory_mb'] < 4096 else 'FAIL'}** "
                  "(< 4096 MiB).", "", "| stage | median s / frame |", "|---|---|"]
            L += [f"| {k} | {v:.3f} |" for k, v in sorted(r["stage_seconds_median"].items(), key=lambda kv: -kv[1])]
            L += [""]
            if r.get("read_ahead_seconds_median") is not None:
                L += [SPEED_OVERLAP_NOTE.format(r["read_ahead_seconds_median"]), ""]
            if r.get("cpu_seconds_per_frame_median") is not None:
                cpu = r["cpu_seconds_per_frame_median"]
                L += [f"CPU time of the process per tracked frame (every thread, the read-ahead "
                      f"included; median): {cpu:.1f} s, so {cpu / r['seconds_per_frame_median']:.2f} "
                      f"of the machine's {(sp.get('run') or {}).get('cores', '?')} cores were busy on "
                      "average (fewer where parts of the loop run on one thread, or where the "
                      "shared machine gives the process less than its cores).", ""]
    return "\n".join(L) + "\n"


SPEED_OVERLAP_NOTE = (
    "Stages overlap: *motion_flow* (with *classify*) runs beside *reference* and then "
    "*inertia_rotations* "
    "(`core.threads.run_beside`), and the stages inside *deform* are parts of it. Reading a frame "
    "and carving its flow hull are done ahead, on a background thread while the frame before it "
    "deforms (`core.threads.Prefetch`): {:.2f} s per frame (median), outside the frame's time "
    "(*visual_hull* above is then only the hull of t, when it was not carved already).")


def write_plots(results: dict, out_dir) -> list:
    """PNG plots of drift and minimum IoU against frame, one curve per method (Agg backend)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    for name, cap in results.get("captures", {}).items():
        for key, label, fname in (("drift_mean", "mean drift / height (%)", "drift"),
                                  ("iou_min", "min silhouette IoU over cameras", "iou")):
            fig, ax = plt.subplots(figsize=(6, 3.6), dpi=100)
            for meth, title in METHOD_TITLES.items():
                if meth not in cap["methods"]:
                    continue
                fr = [d for d in cap["methods"][meth]["frames"] if key in d]
                if not fr:
                    continue
                y = np.array([d[key] for d in fr]) * (100 if key == "drift_mean" else 1)
                ax.plot([d["frame"] for d in fr], y, marker="o", ms=3, label=title)
            if key == "drift_mean":
                ax.axhline(1.0, color="k", ls=":", lw=0.8, label="1 % target")
            else:
                ax.axhline(0.95, color="k", ls=":", lw=0.8, label="0.95 target")
            ax.set_xlabel("frame")
            ax.set_ylabel(label)
            ax.set_title(f"{name}: {label}")
            ax.legend(fontsize=7)
            fig.tight_layout()
            p = out_dir / f"{name}_{fname}.png"
            fig.savefig(p)
            plt.close(fig)
            paths.append(p)
    ab = results.get("ablations")
    if ab:
        fig, ax = plt.subplots(figsize=(6, 3.6), dpi=100)
        for vname, s in ab["variants"].items():
            y = np.array(s["drift_per_frame"]) * 100
            ax.plot(ab["frames"][: len(y)], y, marker="o", ms=3, label=vname)
        ax.set_xlabel("frame")
        ax.set_ylabel("mean drift / height (%)")
        ax.set_title(f"ablations on {ab['capture']}")
        ax.legend(fontsize=7)
        fig.tight_layout()
        p = out_dir / "ablations_drift.png"
        fig.savefig(p)
        plt.close(fig)
        paths.append(p)
    return paths


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    if isinstance(x, (np.bool_,)):
        return bool(x)
    if isinstance(x, np.integer):
        return int(x)
    if isinstance(x, (float, np.floating)):
        return float(x) if np.isfinite(x) else None
    return x


def _denull(x):
    """JSON null -> NaN (the report treats both as 'n/a')."""
    if isinstance(x, dict):
        return {k: _denull(v) for k, v in x.items()}
    if isinstance(x, list):
        return [_denull(v) for v in x]
    return float("nan") if x is None else x


# ============================================================================================
# command line
# ============================================================================================
def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="./emc bench", description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--captures", help=f"comma-separated presets (default {','.join(DEFAULT_CAPTURES)}; "
                    "'none' for only the speed benchmark, e.g. --captures none --skip-issue3)")
    ap.add_argument("--small", action="store_true",
                    help="the committed small captures (samples/<name>) instead of the full-size ones")
    ap.add_argument("--full", action="store_true", help=argparse.SUPPRESS)  # the default; kept for old commands
    ap.add_argument("--vertices", type=int, default=None,
                    help="tracker mesh vertices (default: the tracker's own default)")
    ap.add_argument("--frames", type=int, help="only the first N frames of each capture")
    ap.add_argument("--ablation-capture", default="kimono")
    ap.add_argument("--ablation-frames", type=int, default=5, help="frames per ablation run (default 5)")
    ap.add_argument("--nricp-iterations", type=int, default=5)
    ap.add_argument("--repeat", type=int, default=3, help="repeats of the cheap timings (median)")
    ap.add_argument("--repeat-heavy", type=int, default=2, help="repeats of the hull + initial mesh timing")
    ap.add_argument("--speed-vertices", type=int, nargs="+", default=[15000, 35000],
                    help="vertex counts of the speed benchmark (default 15000 35000)")
    ap.add_argument("--speed-frames", type=int, default=6,
                    help="frames per speed run, the first built as the initial mesh (default 6). "
                         "A run's first tracked frames cost more than later ones (the first also "
                         "counts the run's springs and first-frame textures, and fresh memory "
                         "pages are faulted in), so a few are tracked and all of them reported")
    ap.add_argument("--speed-repeat", type=int, default=2,
                    help="runs of the speed benchmark per vertex count, taking turns (default 2; "
                         "its figures are medians over every frame of every run)")
    ap.add_argument("--skip-nricp", action="store_true")
    ap.add_argument("--skip-ablations", action="store_true")
    ap.add_argument("--skip-variants", action="store_true",
                    help="skip the whole-capture variants (CAPTURE_VARIANTS: warm start, ...)")
    ap.add_argument("--skip-sensitivity", action="store_true",
                    help="skip the tracks from jittered frame-0 meshes (JITTER_SEEDS) and from "
                         "the frame-0 mesh on the ground truth")
    ap.add_argument("--sensitivity-captures", default="kimono,crossing",
                    help="captures of the sensitivity section, among those benchmarked "
                         "(default kimono,crossing)")
    ap.add_argument("--skip-issue3", action="store_true")
    ap.add_argument("--skip-dome-check", action="store_true", help="skip tools/check_visual_hull.py")
    ap.add_argument("--skip-speed", action="store_true")
    ap.add_argument("--fresh", action="store_true", help="drop sections kept from earlier runs")
    ap.add_argument("--texture-floor-only", action="store_true",
                    help="only measure the ground truth's own texture error on the captures")
    ap.add_argument("--report-only", action="store_true",
                    help="rebuild BENCHMARKS.md and the plots from the stored results")
    ap.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                    help="a tracker setting for the captures and ablations, as the track verbs' "
                         "--set (e.g. --set flow_support=0); pair it with --out-dir and --report "
                         "to keep the committed report")
    ap.add_argument("--out-dir", default=str(OUT_DIR))
    ap.add_argument("--report", default=str(REPORT))
    ap.add_argument("--speed-worker", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    load_package()
    if args.speed_worker:
        print(json.dumps(_jsonable(speed_worker(args.speed_worker, args.speed_vertices[0], args.speed_frames))))
        return 0
    from elastic_mesh_capture.core.tracker import TrackerSettings

    command = " ".join(["./emc bench", *(sys.argv[1:] if argv is None else argv)])
    t_all = time.perf_counter()
    machine = machine_info()
    out_dir = Path(args.out_dir)
    if args.fresh and (out_dir / "sections").exists():
        for p in (out_dir / "sections").glob("*.json"):
            p.unlink()
        (out_dir / "results.json").unlink(missing_ok=True)
    head = {"machine": machine, "command": command}
    if args.report_only:
        results = load_results(out_dir)
    elif args.texture_floor_only:
        names = args.captures.split(",") if args.captures else list(DEFAULT_CAPTURES)
        ts = time.perf_counter()
        floor = {}
        for name in names:
            data = CaptureData(ROOT / "samples" / name, name)
            fr = data.frames[: args.frames] if args.frames else data.frames
            floor[name] = texture_floor(data, fr)
            print(f"{name}: ground truth's texture error {floor[name]:.2f}")
        floor = {**(load_results(out_dir).get("texture_floor") or {}).get("values", {}), **floor}
        sec = {"values": floor, "command": command}
        sec["run"] = _run_info(time.perf_counter() - ts)
        results = save_section(out_dir, "texture_floor", sec)
    else:
        settings = TrackerSettings() if args.vertices is None else TrackerSettings(vertices=args.vertices)
        if args.set:
            from elastic_mesh_capture.core import cli as core_cli

            try:
                pairs = [core_cli.parse_setting(x) for x in args.set]
            except argparse.ArgumentTypeError as e:
                ap.error(f"--set: {e}")
            settings = core_cli.apply_settings(settings, pairs)
        names = ([] if args.captures == "none" else args.captures.split(",")) if args.captures \
            else list(DEFAULT_CAPTURES)
        if not args.skip_issue3 and "sample" not in names:
            # the issue-3 section scores the sample's frame-0 mesh: without the sample's run
            # it would be rewritten without that part
            ap.error("the issue-3 section needs the sample capture: add sample to --captures "
                     "(e.g. --captures sample) or pass --skip-issue3")
        sys.path.insert(0, str(ROOT / "samples"))
        from render_capture import SIZES, ensure_capture

        runs = {}
        for name in names:
            # full size where the preset has one (rendered on demand into the cache; this is
            # slow the first time), else the committed small capture (sample has no full size)
            full = not args.small and "full" in SIZES.get(name, ())
            folder = ensure_capture(name, "full") if full else ROOT / "samples" / name
            data = CaptureData(folder, name + ("-full" if full else ""))
            cap, run = bench_capture(data, settings, args)
            V = np.stack([data.gt(f) for f in cap["frames"]])
            cap["gt_motion_per_frame"] = [None] + list(
                (np.linalg.norm(np.diff(V, axis=0), axis=2).mean(axis=1) / data.height).tolist())
            cap["command"] = command
            cap["run"] = _run_info(cap["seconds"])
            save_section(out_dir, "captures/" + data.name, cap)
            runs[name] = (data, run)
        if not args.skip_ablations and args.ablation_capture in runs:
            data, run = runs[args.ablation_capture]
            ab = bench_ablations(data, run, settings, args)
            ab["command"] = command
            ab["run"] = _run_info(ab["seconds"])
            save_section(out_dir, "ablations", ab)
        if not args.skip_variants and runs:
            var = bench_variants(runs, settings)
            var["command"] = command
            var["run"] = _run_info(var["seconds"])
            save_section(out_dir, "variants", var)
        sens_runs = {n: runs[n] for n in args.sensitivity_captures.split(",") if n in runs}
        if not args.skip_sensitivity and sens_runs:
            sens = bench_sensitivity(sens_runs, settings)
            sens["command"] = command
            sens["run"] = _run_info(sens["seconds"])
            save_section(out_dir, "sensitivity", sens)
        if not args.skip_issue3:
            sample = runs.get("sample")
            i3 = bench_issue3(sample[0] if sample else None, sample[1] if sample else None, settings, args)
            i3["command"] = command
            i3["run"] = _run_info(i3["seconds"])
            save_section(out_dir, "issue3", i3)
        ts = time.perf_counter()
        floor = {} if not runs else {d.name: texture_floor(d, d.frames[: args.frames] if args.frames else d.frames)
                 for name, (d, _) in runs.items()}
        floor = {**(load_results(out_dir).get("texture_floor") or {}).get("values", {}), **floor}
        sec = {"values": floor, "command": command, "run": _run_info(time.perf_counter() - ts)}
        if runs:
            save_section(out_dir, "texture_floor", sec)
        if not args.skip_speed:
            ts = time.perf_counter()
            sp = bench_speed(args, settings)
            sp["seconds"] = time.perf_counter() - ts
            sp["command"] = command
            sp["run"] = _run_info(sp["seconds"])
            save_section(out_dir, "speed", sp)
        head["seconds"] = time.perf_counter() - t_all
        results = save_section(out_dir, "", {}, head)
    write_plots(results, out_dir)
    # the plots' links are relative to the report (an experiment's report elsewhere, --report
    # with --out-dir, links its own plots)
    plots = Path(os.path.relpath(out_dir.resolve(), Path(args.report).resolve().parent)).as_posix()
    Path(args.report).write_text(build_report(results, plots))
    results.setdefault("seconds", time.perf_counter() - t_all)
    print(f"bench done in {results['seconds']:.0f} s; wrote {args.report} and {out_dir}/")
    return 0


def _run_info(seconds) -> dict:
    """When and where a section ran (host, CPU, cores), the load average then, and how long
    it took."""
    m = machine_info()
    return {"date": m["date"], "load_average": m["load_average"], "seconds": seconds,
            "commit": _COMMIT, "host": m["hostname"], "cpu": m["cpu"], "cpu_id": m["cpu_id"],
            "simd": m["simd"], "cores": m["cores"]}


def _git_commit() -> str:
    """The checkout's commit, with ``+dirty core`` when core/ has uncommitted changes."""
    import subprocess

    try:
        h = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True,
                           text=True, timeout=10).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "core"], cwd=ROOT, capture_output=True,
                               text=True, timeout=10).stdout.strip()
        return h + (" +dirty core" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        return "unknown"


_COMMIT = _git_commit()


def _sections_total(results: dict) -> str:
    secs = [("capture " + k, c) for k, c in results.get("captures", {}).items()]
    secs += [(k, results[k]) for k in ("ablations", "variants", "sensitivity", "issue3", "speed")
             if results.get(k)]
    parts = [f"{n} {_num((c.get('run') or {}).get('seconds', c.get('seconds')), '{:.0f}')} s" for n, c in secs]
    tot = sum(float((c.get("run") or {}).get("seconds", c.get("seconds", 0.0)) or 0.0) for _, c in secs
              if np.isfinite(float((c.get("run") or {}).get("seconds", c.get("seconds", 0.0)) or 0.0)))
    return ", ".join(parts) + f"; total {tot:.0f} s"


def _cpu_text(m: dict) -> str:
    """The CPU as the report names it: model name, then family and model and numpy's SIMD
    target where they were recorded (older results lack them)."""
    parts = [str(m.get("cpu")), m.get("cpu_id"), m.get("simd") and f"numpy SIMD {m['simd']}"]
    return ", ".join(x for x in parts if x)


def _section_run(sec: dict) -> str:
    r = sec.get("run") or {}
    where = (f" on `{r['host']}` ({_cpu_text(r)}, {r.get('cores')} logical cores)"
             if r.get("host") else "")
    return (f"Ran {r.get('date', '?')}{where} at commit {r.get('commit', 'unknown')} in "
            f"{_num(r.get('seconds'), '{:.0f}')} s (load average then {r.get('load_average')}); "
            f"reproduce: `{sec.get('command')}`")


def _save(results, path):
    """Write ``results`` to ``path`` atomically (the report is built from this file)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(f".{os.getpid()}.tmp")
    tmp.write_text(json.dumps(_jsonable(results), indent=1))
    tmp.replace(path)


def save_section(out_dir, key: str, value: dict, extra: dict | None = None) -> dict:
    """Store one section (``captures/<name>``, ``ablations``, ``issue3``, ``speed``) in
    ``out_dir/sections/`` and rebuild ``results.json`` from all stored sections, under a file
    lock, so that bench invocations running side by side (one per capture) do not overwrite
    each other's sections. Returns the merged results."""
    import fcntl

    out_dir = Path(out_dir)
    sec = out_dir / "sections"
    sec.mkdir(parents=True, exist_ok=True)
    import tempfile

    with open(Path(tempfile.gettempdir()) / "emc_bench.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if key:
            _save(value, sec / (key.replace("/", "__") + ".json"))
        results = load_results(out_dir)
        results.update(extra or {})
        _save(results, out_dir / "results.json")
        return results


def load_results(out_dir) -> dict:
    """results.json, overlaid with every section file in ``out_dir/sections/``."""
    out_dir = Path(out_dir)
    f = out_dir / "results.json"
    results = _denull(json.loads(f.read_text())) if f.exists() else {}
    results.setdefault("captures", {})
    for p in sorted((out_dir / "sections").glob("*.json")):
        v = _denull(json.loads(p.read_text()))
        if p.stem.startswith("captures__"):
            results["captures"][p.stem.split("__", 1)[1]] = v
        else:
            results[p.stem] = v
    return results


if __name__ == "__main__":
    sys.exit(main())
