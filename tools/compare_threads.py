"""Same-process comparison of the tracker on one thread (``EMC_THREADS=1``) against the
default thread count (a benchmark, not a test).

What the thread pool, the read-ahead and ``run_beside`` gain on this machine: the settings
track the same frames of the ``scale`` capture from the same frame-0 mesh in one process,
taking turns (the machines are shared and noisy, so only same-process ratios mean much).
Prints the seconds and the process CPU time of every tracked frame and, per vertex count,
the medians, their ratios (against the default) and whether the last frame's vertices are the
same bit for bit (they should be: results never depend on the threads).

The settings: ``default``; ``one`` (``EMC_THREADS=1``: nothing on other threads, the next
frame read when it is needed); and with ``--read-ahead-only`` also ``read-ahead`` (the pool's
and ``run_beside``'s work done on the tracking thread, as ``run_beside``'s foreground does
it, while the read-ahead keeps its thread): what the pool and ``run_beside`` add to the
read-ahead.

Usage: .venv/bin/python tools/compare_threads.py [--vertices 15000] [--frames 3] [--repeat 2]
       [--read-ahead-only] [--out FILE.json]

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
    ap.add_argument("--read-ahead-only", action="store_true",
                    help="also track with the pool and run_beside on the tracking thread and "
                         "the read-ahead on its own")
    ap.add_argument("--out", type=Path)
    args = ap.parse_args(argv)

    from pkg import load_package
    load_package()
    import numpy as np

    import bench
    from compare_commits import _track, frame0_mesh, scale_frames
    from elastic_mesh_capture.core import threads, tracker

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
            names = ("default", "one") + (("read-ahead",) if args.read_ahead_only else ())
            secs = {k: [] for k in names}
            cpu = {k: [] for k in names}
            last = {}
            for rep in range(args.repeat):
                order = names[rep % len(names):] + names[:rep % len(names)]
                for name in order:
                    if name == "one":
                        os.environ["EMC_THREADS"] = "1"
                    else:
                        os.environ.pop("EMC_THREADS", None)
                    with _read_ahead_only(threads, name == "read-ahead"):
                        s, d, V = _track(tracker, data, frames, nv, V0, F)
                    secs[name] += s
                    cpu[name] += [x.get("cpu_seconds", float("nan")) for x in d]
                    last.setdefault(name, V)
                    print(f"{len(V0)} vertices, {name}, run {rep + 1}: "
                          + ", ".join(f"{x:.2f}" for x in s) + " s; CPU "
                          + ", ".join(f"{x:.2f}" for x in cpu[name][-len(s):]) + " s", flush=True)
            med = {k: float(np.median(v)) for k, v in secs.items()}
            cmed = {k: float(np.median(v)) for k, v in cpu.items()}
            ratios = {k: med[k] / med["default"] for k in names if k != "default"}
            same = all(np.array_equal(last[k], last["default"]) for k in names)
            for k, r in ratios.items():
                print(f"{len(V0)} vertices: median {med[k]:.2f} s ({k}) against "
                      f"{med['default']:.2f} s by default, ratio {r:.3f}; process CPU per frame "
                      f"{cmed[k]:.2f} against {cmed['default']:.2f} s", flush=True)
            print(f"{len(V0)} vertices: last frame's vertices "
                  f"{'the same bit for bit' if same else 'differ'} in every setting", flush=True)
            out["runs"][str(nv)] = {"vertices": int(len(V0)), "seconds": secs, "cpu_seconds": cpu,
                                    "median": med, "cpu_median": cmed, "ratio": ratios["one"],
                                    "ratios": ratios, "same_last_frame": same}
    finally:
        if before is None:
            os.environ.pop("EMC_THREADS", None)
        else:
            os.environ["EMC_THREADS"] = before
    if args.out:
        args.out.write_text(json.dumps(out, indent=1))
    return 0


class _read_ahead_only:
    """With ``on``: the calling thread marked as ``run_beside``'s foreground is (its
    ``map_threads`` and ``run_beside`` calls run there, one after the other), while a
    ``Prefetch`` made on it still gets its read-ahead thread. A measurement's switch, not a
    setting of core's."""

    def __init__(self, threads, on: bool):
        self.threads, self.on, self.saved = threads, on, None

    def __enter__(self):
        if self.on:
            t = self.threads
            self.saved = t.Prefetch.__init__
            saved = self.saved

            def init(prefetch, load, items):
                t._LOCAL.inline = False            # the read-ahead counts the machine's cores
                try:
                    saved(prefetch, load, items)
                finally:
                    t._LOCAL.inline = True
            t.Prefetch.__init__ = init
            t._LOCAL.inline = True
        return self

    def __exit__(self, *exc):
        if self.on:
            self.threads._LOCAL.inline = False
            self.threads.Prefetch.__init__ = self.saved
        return False


if __name__ == "__main__":
    sys.exit(main())
