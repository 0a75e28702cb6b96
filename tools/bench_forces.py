"""Benchmark: one full evaluation of the six forces at ~35k vertices and 15 cameras 1024x768.

Synthetic scene: the procedurally textured unit sphere of tests/_sphere_scene.py ray cast into
15 cameras; the mesh is an icosphere of 40,962 vertices (subdivision 6) at radius 1.02;
flow lines from each vertex towards radius 1.0; previous frame 0.5% larger. Prints the median
of 3 runs per stage, in seconds.

    .venv/bin/python tools/bench_forces.py [--subdiv 6] [--cams 15] [--scale 1.0]
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))
from tools.pkg import load_package  # noqa: E402

load_package()

import numpy as np  # noqa: E402

from _sphere_scene import sphere_frame  # noqa: E402
from elastic_mesh_capture.core.deform import ForceModel  # noqa: E402
from elastic_mesh_capture.core.forces import ForceNormalizer, ForceWeights, total_force  # noqa: E402
from elastic_mesh_capture.core.mesh import icosphere  # noqa: E402


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--subdiv", type=int, default=6)
    ap.add_argument("--cams", type=int, default=15)
    ap.add_argument("--scale", type=float, default=1.0, help="visibility render scale")
    ap.add_argument("--runs", type=int, default=3)
    a = ap.parse_args(argv)
    t0 = time.perf_counter()
    frame = sphere_frame(a.cams, 1.0, width=1024, height=768, f=1100.0,
                         elevations=(0.35, 0.0, -0.35))
    print(f"scene: {a.cams} cameras 1024x768 ray cast in {time.perf_counter() - t0:.1f} s")
    V0, F = icosphere(a.subdiv, 1.0)
    V = 1.02 * V0
    model = ForceModel(F, V, frame, ForceWeights(), flow=(V, V0.copy()), current=V,
                       previous=1.005 * V0, visibility={"scale": a.scale})
    print(f"mesh: {len(V)} vertices, {len(F)} faces, mean edge {model.edge_length:.4f}")
    times = {}
    for _ in range(a.runs):
        model.timings.clear()
        t = time.perf_counter()
        state = model.refresh(V)
        t_ref = time.perf_counter() - t
        t = time.perf_counter()
        raw, extra = model.forces(V, state)
        t_f = time.perf_counter() - t
        t = time.perf_counter()
        total_force(raw, model.weights, ForceNormalizer())
        t_tot = time.perf_counter() - t
        for k, v in model.timings.items():
            times.setdefault(k, []).append(sum(v))
        times.setdefault("forces (all six)", []).append(t_f)
        times.setdefault("total_force (Eq. 1)", []).append(t_tot)
        times.setdefault("refresh+forces", []).append(t_ref + t_f + t_tot)
    print(f"visible (vertex, camera) pairs: {int(state.visible.sum())}, "
          f"contour generators: {int(state.contour.any(1).sum())}, V_empty: {int(state.empty.sum())}, "
          f"repulsion pairs: {extra.get('repulsion_pairs')}")
    print(f"median of {a.runs} runs, seconds:")
    for k, v in times.items():
        print(f"  {k:24s} {np.median(v):7.3f}")


if __name__ == "__main__":
    main()
