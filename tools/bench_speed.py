"""Speed benchmark for issues 3 and 4 (a benchmark, not a test).

(a) dome-lkB (20 cameras, 1024x768, frame 0): the visual hull alone at 1% of the subject's
    height per voxel (``visual_hull`` + ``hull_mesh`` at resolution 100 along the hull's
    longest side, the standing subject's height), and hull + initial mesh at ~20,000 vertices
    (``core.tracker.initial_state`` with ``TrackerSettings(vertices=20000)``).
(b) per-frame tracking cost (``core.tracker.track_frame``) at 15,000 and 35,000 vertices with
    15 cameras at 1024x768: on the ``scale`` capture when ``samples/render_capture.py`` has
    rendered it into the cache, else on a synthetic stand-in (printed): a procedurally
    textured ellipsoid (semi-axes 0.35 x 0.25 x 0.9, texture fixed to the body) ray cast into
    15 cameras on three rings, moving 1 cm along x and turning 2 degrees about z per frame.
    The mesh of frame 0 is its visual hull remeshed to the vertex count and snapped onto the
    true ellipsoid; frames 1..--frames are tracked in sequence.

Prints the machine (hostname, CPU, cores, load average), medians of repeated runs, the cost per
stage (the tracker's ``diagnostics['stage_seconds']``) and the peak memory. ``--compare fd``
runs everything a second time in the same process with the finite-difference photometric
gradient (the code path before the analytic gradient) and prints the ratio; the machine is
shared, so only same-process ratios are meaningful.

Usage: .venv/bin/python tools/bench_speed.py [--part a|b|ab] [--repeat 3] [--frames 3]
       [--vertices 15000 35000] [--compare fd]
"""
from __future__ import annotations

import argparse
import os
import platform
import socket
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))
from tools.bench import stage_medians  # noqa: E402
from tools.pkg import load_package  # noqa: E402

load_package()
from elastic_mesh_capture.core import tracker as _tr  # noqa: E402
from elastic_mesh_capture.core.capture import Camera  # noqa: E402
from elastic_mesh_capture.core.forces import Frame, View  # noqa: E402
from elastic_mesh_capture.core.forces import photometric as _pe  # noqa: E402
from elastic_mesh_capture.core.forces.smoothness import springs_for_mesh  # noqa: E402
from elastic_mesh_capture.core.metrics import peak_memory_mb  # noqa: E402
from elastic_mesh_capture.core.visual_hull import hull_mesh, visual_hull, visual_hull_mesh  # noqa: E402

DOME = Path("/work/shared/data/dome-lkB")


def machine() -> str:
    cpu = platform.processor() or "?"
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    la = ", ".join(f"{x:.2f}" for x in os.getloadavg())
    return f"{socket.gethostname()}, {cpu}, {os.cpu_count()} cores, load average {la}"


def _fmt_stages(st):
    return ", ".join(f"{k} {v:.2f}" for k, v in sorted(st.items(), key=lambda kv: -kv[1]))


# -- (a) dome-lkB ----------------------------------------------------------------------------
def dome_frame():
    from elastic_mesh_capture.core.capture_file import capture_from_args
    from elastic_mesh_capture.core.observations import FrameLoader

    cap = capture_from_args(DOME / "CalibParamsB.txt", "images/lkB_{camera:05d}.png",
                            masks="masks/lkB_{camera:04d}_segmented.png", camera_offset=1,
                            mask_camera_offset=0, root=DOME)
    return FrameLoader(cap).frame(cap.frame_numbers[0])


def part_a(repeat, vertices):
    frame = dome_frame()
    masks, rig = _tr._masks_rig(frame)
    th = []
    for _ in range(repeat):
        t = time.perf_counter()
        vol = visual_hull(masks, rig, resolution=100)
        hull_mesh(vol)
        th.append(time.perf_counter() - t)
    print(f"  visual hull alone (voxel {vol.voxel_size:.4f} = 1% of the hull's longest side): "
          f"median {np.median(th):.2f} s, min {np.min(th):.2f} s of {repeat}")
    ti, diags = [], []
    for _ in range(repeat):
        t = time.perf_counter()
        V, F, d = _tr.initial_state(frame, _tr.TrackerSettings(vertices=vertices))
        ti.append(time.perf_counter() - t)
        diags.append(d)
    hs = [d["stage_seconds"]["visual_hull"] for d in diags]
    print(f"  hull + initial mesh ({len(V)} vertices, {diags[-1].get('iterations')} iterations, "
          f"converged {diags[-1].get('converged')}): median {np.median(ti):.2f} s "
          f"(hull incl. remesh {np.median(hs):.2f} s), min {np.min(ti):.2f} s of {repeat}")
    return {"hull": float(np.median(th)), "initial": float(np.median(ti))}


# -- (f) one photometric force evaluation, finite differences vs analytic -------------------
def part_f(repeat, vertices):
    """Same process, same mesh: the dome-lkB hull at ``vertices``, 20 cameras, with and
    without C_v0 textures (tracking: normal + tangents; frame 0: normal only)."""
    from elastic_mesh_capture.core.mesh import edges, vertex_normals

    frame = dome_frame()
    masks, rig = _tr._masks_rig(frame)
    V, F = visual_hull_mesh(masks, rig, target_vertices=vertices, resolution=96)
    vis = _tr._visibility(V, F, frame, 0.5)
    N = vertex_normals(V, F)
    E = edges(F)
    e = float(np.linalg.norm(V[E[:, 1]] - V[E[:, 0]], axis=1).mean())
    ref = _pe.reference_textures(V, N, frame.views, vis, e)
    Vm = V - 0.3 * e * N                     # the hull moved inwards, as while deforming
    out = {}
    for label, reference in (("frame 0 (normal)", None), ("tracking (normal + tangents)", ref)):
        ts = {"fd": [], "analytic": []}
        res = {}
        for _ in range(repeat):
            for g in ("analytic", "fd"):
                t = time.perf_counter()
                res[g] = _pe.photometric_force(Vm, N, frame.views, vis, e, reference=reference, gradient=g)
                ts[g].append(time.perf_counter() - t)
        Fa, Ff = res["analytic"][0], res["fd"][0]
        na, nf = np.linalg.norm(Fa, axis=1), np.linalg.norm(Ff, axis=1)
        m = (na > 0) & (nf > 0)
        cos = np.einsum("ij,ij->i", Fa[m], Ff[m]) / (na[m] * nf[m])
        dE = np.abs(res["analytic"][1] - res["fd"][1])
        ta, tf = np.median(ts["analytic"]), np.median(ts["fd"])
        print(f"  {label}, {len(V)} vertices, {int(vis.sum())} visible pairs: fd {tf:.3f} s, analytic "
              f"{ta:.3f} s (median of {repeat}) -> {tf / ta:.2f}x; direction cosine median "
              f"{np.median(cos):.3f}, > 0 for {np.mean(cos > 0):.3f}; |E_e| difference median "
              f"{np.median(dE):.2e} (E_e median {np.median(res['fd'][1]):.3f})")
        out[label] = tf / ta
    return out


# -- (b) tracking ----------------------------------------------------------------------------
AXES = np.array([0.35, 0.25, 0.9])


def _pose(k):
    a = np.radians(2.0) * k
    R = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1.0]])
    return R, np.array([0.01 * k, 0.0, 0.0])


def _render_ellipsoid(cam: Camera, k):
    from _sphere_scene import texture

    R, c = _pose(k)
    H, W = cam.height, cam.width
    ys, xs = np.mgrid[0:H, 0:W]
    d = cam.ray_directions(np.stack([xs.ravel(), ys.ravel()], 1).astype(float))
    o = (cam.center - c) @ R                 # body frame (R^T (x - c))
    db = d @ R
    o2, d2 = o / AXES, db / AXES
    a = np.einsum("ij,ij->i", d2, d2)
    b = d2 @ o2
    disc = b * b - a * (o2 @ o2 - 1.0)
    hit = disc > 0
    s = (-b[hit] - np.sqrt(disc[hit])) / a[hit]
    Xb = o + s[:, None] * db[hit]
    img = np.full((H * W, 3), 0.1, np.float32)
    img[hit] = texture(Xb)
    return img.reshape(H, W, 3), hit.reshape(H, W)


def synthetic_frames(n_frames, n_cams=15):
    from _sphere_scene import ring_cameras

    cams = ring_cameras(n_cams, distance=4.0, width=1024, height=768, f=1100.0,
                        elevations=(0.35, 0.0, -0.35))
    frames = []
    for k in range(n_frames + 1):
        views = [View(c, *_render_ellipsoid(c, k)) for c in cams]
        frames.append(Frame(k, views))
    return frames


def _snap(V, k):
    R, c = _pose(k)
    Xb = (V - c) @ R
    Xb = Xb / np.sqrt(((Xb / AXES) ** 2).sum(1))[:, None]
    return Xb @ R.T + c


def scale_capture():
    try:
        sys.path.insert(0, str(ROOT / "samples"))
        import render_capture  # noqa: F401

        cache = Path.home() / ".cache" / "elastic_mesh_capture" / "scale-full"
        if not (cache / "capture.json").exists():
            return None
        from elastic_mesh_capture.core.capture_file import load_capture
        from elastic_mesh_capture.core.observations import FrameLoader

        return FrameLoader(load_capture(cache))
    except Exception as e:  # the capture is optional
        print(f"  (scale capture not usable: {e})")
        return None


def part_b(n_frames, vertex_counts):
    loader = scale_capture()
    if loader is not None:
        print("  data: the 'scale' capture (cache scale-full)")
        nums = loader.capture.frame_numbers[:n_frames + 1]
        frames = [loader.frame(f) for f in nums]
    else:
        print("  data: synthetic stand-in (the 'scale' capture is not rendered): textured "
              "ellipsoid, 15 cameras 1024x768, 1 cm + 2 deg per frame")
        frames = synthetic_frames(n_frames)
    out = {}
    for nv in vertex_counts:
        settings = _tr.TrackerSettings(vertices=nv)
        masks, rig = _tr._masks_rig(frames[0])
        V, F = visual_hull_mesh(masks, rig, target_vertices=nv, resolution=settings.hull_resolution)
        if loader is None:
            V = _snap(V, 0)
        anchor = _tr.first_frame_textures(V, F, frames[0], settings)   # as track() does
        state = _tr._State(F, V.copy(), V, V.copy(), frames[0], frames[0].number, anchor=anchor)
        springs0 = springs_for_mesh(V, F)
        diags, cpu = [], []
        for fr in frames[1:]:
            c0 = time.process_time()
            res = _tr.track_frame(state, fr, settings, springs0)
            cpu.append(time.process_time() - c0)
            state = state.after(res, fr)
            diags.append(res.diagnostics)
        secs = [d["seconds"] for d in diags]
        its = [d["iterations"] for d in diags]
        err = ""
        if loader is None:
            err = (f", distance to the true surface at the last frame "
                   f"{np.median(np.linalg.norm(_snap(res.V, fr.number) - res.V, axis=1)) / 1.8 * 100:.3f}% "
                   f"of the height (median)")
        ious = [min(d["silhouette_iou"].values()) for d in diags]
        print(f"  {len(V)} vertices: per frame median {np.median(secs):.2f} s (frames {', '.join(f'{s:.2f}' for s in secs)};"
              f" process CPU median {np.median(cpu):.2f} s; iterations {its}; min IoU {min(ious):.4f}{err})")
        print(f"    stages (median s/frame): {_fmt_stages(stage_medians(diags))}")
        out[nv] = float(np.median(secs))
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--part", default="afb", help="any of a, f, b")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--frames", type=int, default=3)
    ap.add_argument("--vertices", type=int, nargs="+", default=[15000, 35000])
    ap.add_argument("--initial-vertices", type=int, default=20000)
    ap.add_argument("--compare", choices=["fd"], default=None,
                    help="also run with the finite-difference photometric gradient")
    a = ap.parse_args(argv)
    print(f"machine: {machine()}")
    modes = ["analytic"] + ([a.compare] if a.compare else [])
    results = {}
    for mode in modes:
        _pe.DEFAULT_GRADIENT = mode
        print(f"photometric gradient: {mode}")
        r = {}
        if "a" in a.part:
            if DOME.exists():
                print("(a) dome-lkB, 20 cameras 1024x768, frame 0")
                r.update(part_a(a.repeat, a.initial_vertices))
            else:
                print(f"(a) skipped: {DOME} is absent")
        if "f" in a.part and mode == "analytic":
            if DOME.exists():
                print("(f) one photometric force evaluation on dome-lkB, fd vs analytic")
                part_f(a.repeat, a.initial_vertices)
        if "b" in a.part:
            print(f"(b) tracking, {a.frames} frames")
            r.update({f"track {k}": v for k, v in part_b(a.frames, a.vertices).items()})
        results[mode] = r
        print(f"  load average now {os.getloadavg()[0]:.2f}; peak memory so far {peak_memory_mb():.0f} MiB")
    _pe.DEFAULT_GRADIENT = "analytic"
    if len(modes) == 2:
        print("ratio fd / analytic (same process):")
        for k, v in results["analytic"].items():
            print(f"  {k:<14} {results[modes[1]][k] / v:.2f}x")
    print(f"peak memory: {peak_memory_mb():.0f} MiB")


if __name__ == "__main__":
    main()
