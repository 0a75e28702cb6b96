"""Same-process comparison of the tracker on one thread (``EMC_THREADS=1``) against the
default thread count (a benchmark, not a test).

What the thread pool, the read-ahead and ``run_beside`` gain on this machine: both settings
track the same frames of the ``scale`` capture from the same frame-0 mesh in one process,
alternating which goes first (the machines are shared and noisy, so only same-process ratios
mean much). Prints the seconds and the process CPU time of every tracked frame and, per vertex
count, the medians, their ratio (one thread / default) and whether the last frame's vertices
are the same bit for bit (they should be: results never depend on the threads).

Usage: .venv/bin/python tools/compare_threads.py [--vertices 15000] [--frames 3] [--repeat 2]
       [--out FILE.json]

Needs the scale capture rendered into the cache (``./emc bench`` renders it).
"""
from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tools"))
sys.path.insert(0, str(ROOT / "samples"))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--vertices", type=int, nargs="+", default=[15000])
    ap.add_argument("--frames", type=int, default=3, help="tracked frames per run")
    ap.add_argument("--repeat", type=int, default=2, help="runs of each setting")
    ap.add_argument("--out", type=Path)
    args = ap.parse_args(argv)

    from pkg import load_package
    load_package()
    import numpy as np

    import bench
    from compare_commits import _track, frame0_mesh, scale_frames
    from elastic_mesh_capture.core import tracker

    found = scale_frames("compare_threads", args.frames)
    if found is None:
        return 2
    data, frames, m = found
    out = {"commit": bench._COMMIT, "frames": [int(f) for f in frames], "machine": m, "runs": {}}
    before = os.environ.get("EMC_THREADS")
    try:
        for nv in args.vertices:
            os.environ.pop("EMC_THREADS", None)
            V0, F = frame0_mesh(tracker, data, frames, nv)
            secs = {"default": [], "one": []}
            cpu = {"default": [], "one": []}
            last = {}
            for rep in range(args.repeat):
                order = ("default", "one") if rep % 2 == 0 else ("one", "default")
                for name in order:
                    if name == "one":
                        os.environ["EMC_THREADS"] = "1"
                    else:
                        os.environ.pop("EMC_THREADS", None)
                    s, d, V = _track(tracker, data, frames, nv, V0, F)
                    secs[name] += s
                    cpu[name] += [x.get("cpu_seconds", float("nan")) for x in d]
                    last.setdefault(name, V)
                    print(f"{len(V0)} vertices, {name}, run {rep + 1}: "
                          + ", ".join(f"{x:.2f}" for x in s) + " s; CPU "
                          + ", ".join(f"{x:.2f}" for x in cpu[name][-len(s):]) + " s", flush=True)
            med = {k: float(np.median(v)) for k, v in secs.items()}
            cmed = {k: float(np.median(v)) for k, v in cpu.items()}
            ratio = med["one"] / med["default"]
            same = bool(np.array_equal(last["one"], last["default"]))
            print(f"{len(V0)} vertices: median {med['one']:.2f} s on one thread against "
                  f"{med['default']:.2f} s by default, ratio {ratio:.3f}; process CPU per frame "
                  f"{cmed['one']:.2f} against {cmed['default']:.2f} s; last frame's vertices "
                  f"{'the same bit for bit' if same else 'differ'}", flush=True)
            out["runs"][str(nv)] = {"vertices": int(len(V0)), "seconds": secs, "cpu_seconds": cpu,
                                    "median": med, "cpu_median": cmed, "ratio": ratio,
                                    "same_last_frame": same}
    finally:
        if before is None:
            os.environ.pop("EMC_THREADS", None)
        else:
            os.environ["EMC_THREADS"] = before
    if args.out:
        args.out.write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
