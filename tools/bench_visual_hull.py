"""Benchmark (not a test): visual hull and remeshing on dome-lkB's 20 cameras (1024x768).

Prints the median of --repeat runs (default 5) of:
  carve   visual_hull() at --resolution (100: a voxel is 1% of the hull's longest side,
          which for the standing subject is its height), masks already in memory;
  mesh    hull_mesh(): marching tetrahedra + dropping specks;
  remesh  isotropic_remesh() to --vertices (default 20000).
The machine's load average is printed too: other processes share its 2 cores.

Usage: .venv/bin/python tools/bench_visual_hull.py [--repeat 5] [--resolution 100] [--vertices 20000]
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tools"))
from tools.pkg import load_package  # noqa: E402

load_package()
from check_visual_hull import load_dome  # noqa: E402
from elastic_mesh_capture.core.remesh import isotropic_remesh  # noqa: E402
from elastic_mesh_capture.core.visual_hull import hull_mesh, visual_hull  # noqa: E402


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--resolution", type=int, default=100)
    ap.add_argument("--vertices", type=int, default=20000)
    args = ap.parse_args(argv)
    rig, masks = load_dome()
    times = {"carve": [], "mesh": [], "remesh": []}
    for _ in range(args.repeat):
        t0 = time.perf_counter()
        vol = visual_hull(masks, rig, resolution=args.resolution)
        t1 = time.perf_counter()
        V, F = hull_mesh(vol)
        t2 = time.perf_counter()
        V2, F2 = isotropic_remesh(V, F, target_vertices=args.vertices)
        t3 = time.perf_counter()
        times["carve"].append(t1 - t0)
        times["mesh"].append(t2 - t1)
        times["remesh"].append(t3 - t2)
    print(f"dome-lkB, {len(rig)} cameras, resolution {args.resolution} (voxel {vol.voxel_size:.4f}, "
          f"grid {vol.field.shape}, {vol.stats['exact']} exact evaluations), "
          f"raw mesh {len(V)} vertices, remeshed {len(V2)}; load average {os.getloadavg()[0]:.2f}")
    print(f"  {'step':<22} median of {args.repeat} (s)   min (s)")
    for k, v in times.items():
        print(f"  {k:<22} {np.median(v):10.3f}   {np.min(v):10.3f}")
    hull = np.array(times["carve"]) + np.array(times["mesh"])
    total = hull + np.array(times["remesh"])
    print(f"  {'hull (carve + mesh)':<22} {np.median(hull):10.3f}   {np.min(hull):10.3f}")
    print(f"  {'hull + remesh':<22} {np.median(total):10.3f}   {np.min(total):10.3f}")


if __name__ == "__main__":
    main()
