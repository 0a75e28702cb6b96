"""Same-process speed comparison of the tracker at another commit against the working tree
(a benchmark, not a test).

The machines are shared and noisy, so two versions are compared in one process: the other
commit is checked out into a temporary git worktree and imported as a second package
(``emc_old``) beside this one, and both track the same frames of the ``scale`` capture from
the same frame-0 mesh, alternating which goes first. Prints the seconds of every tracked frame
and, per vertex count, the medians and their ratio (working tree / other commit).

The two trackers share this tree's ``core.capture`` and ``core.frames`` (the frames are read
once, as this tree reads them, and both must accept the same Camera and Frame objects), so the
comparison refuses commits where those two modules differ from the working tree, unless
``--allow-shared-diff`` is given: then the other commit runs with this tree's two modules,
which is sound when they changed in ways its code does not see (how an image is decoded, say;
the JSON records ``shared_modules_differ``), and a change inside them is not measured.

Usage: .venv/bin/python tools/compare_commits.py COMMIT [--vertices 15000 35000] [--frames 3]
       [--repeat 2] [--out FILE.json] [--allow-shared-diff]

Needs the scale capture rendered into the cache (``./emc bench`` renders it). The frame-0
mesh at each vertex count is built once with this tree's tracker and reused by both.
"""
from __future__ import annotations

import argparse
import importlib.util
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tools"))
sys.path.insert(0, str(ROOT / "samples"))

SHARED = ("capture", "frames")      # modules both trackers take from the working tree


def _load_other(tree: Path):
    """Import the checkout at ``tree`` as the package ``emc_old`` (with SHARED aliased)."""
    import elastic_mesh_capture.core.capture  # noqa: F401  (load the shared modules first)
    import elastic_mesh_capture.core.frames  # noqa: F401

    spec = importlib.util.spec_from_file_location(
        "emc_old", tree / "__init__.py", submodule_search_locations=[str(tree)])
    module = importlib.util.module_from_spec(spec)
    sys.modules["emc_old"] = module
    for name in SHARED:
        sys.modules[f"emc_old.core.{name}"] = sys.modules[f"elastic_mesh_capture.core.{name}"]
    spec.loader.exec_module(module)
    import emc_old.core.tracker as tracker
    return tracker


def scale_frames(tool: str, n_frames: int):
    """The ``scale`` capture (``bench.CaptureData``), its first ``n_frames + 1`` frames and the
    machine's facts (printed), or None with the reason on stderr when the capture is not
    rendered into the cache."""
    import bench
    from render_capture import default_out

    folder = default_out("scale", "full")
    if not folder.exists():
        print(f"{tool}: {folder} is missing (./emc bench renders the scale capture)",
              file=sys.stderr)
        return None
    data = bench.CaptureData(folder, "scale")
    m = bench.machine_info()
    print(f"machine: {m['hostname']} ({bench._cpu_text(m)}, {m['cores']} logical cores), "
          f"load average {m['load_average']}, {m['date']}")
    return data, data.frames[:n_frames + 1], m


def frame0_mesh(tracker, data, frames, vertices):
    """``(V0, F)``: frame ``frames[0]``'s mesh at ``vertices``, built by ``tracker`` (the
    module) once and then tracked from by every variant."""
    import bench

    first = bench.run_tracker(data, frames[:1], tracker.TrackerSettings(vertices=vertices),
                              log=lambda *a: None)
    return first["V"][0], first["F"]


def _track(tracker, data, frames, vertices, V0, F):
    """Seconds of each tracked frame (frames[1:]) from the frame-0 mesh ``V0``, each frame's
    diagnostics (stage seconds, process CPU seconds) and the last frame's vertices."""
    start = {"frame": int(frames[0]), "V": V0, "V_prev": V0, "faces": F, "rest": V0}
    secs, diags, V = [], [], None
    t0 = time.perf_counter()
    for res in tracker.track(data.frame, frames, tracker.TrackerSettings(vertices=vertices),
                             resume=start):
        secs.append(time.perf_counter() - t0)
        diags.append(res.diagnostics)
        V = res.V
        t0 = time.perf_counter()
    return secs, diags, V


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("commit")
    ap.add_argument("--vertices", type=int, nargs="+", default=[15000, 35000])
    ap.add_argument("--frames", type=int, default=3, help="tracked frames per run")
    ap.add_argument("--repeat", type=int, default=2, help="runs of each version")
    ap.add_argument("--out", type=Path)
    ap.add_argument("--allow-shared-diff", action="store_true",
                    help="run even when core/capture.py or core/frames.py differ (the other "
                         "commit then uses this tree's)")
    args = ap.parse_args(argv)

    from pkg import load_package
    load_package()
    import numpy as np

    import bench
    from elastic_mesh_capture.core import tracker as new

    differ = [m for m in SHARED if subprocess.run(
        ["git", "-C", str(ROOT), "diff", "--quiet", args.commit, "--", f"core/{m}.py"]).returncode]
    if differ and not args.allow_shared_diff:
        print(f"compare_commits: core/{{{','.join(differ)}}}.py differ between {args.commit} and "
              "the working tree; the two trackers share them (--allow-shared-diff runs the "
              "other commit with this tree's)", file=sys.stderr)
        return 2
    if differ:
        print(f"compare_commits: {args.commit} runs with this tree's core/"
              f"{{{','.join(differ)}}}.py", flush=True)
    found = scale_frames("compare_commits", args.frames)
    if found is None:
        return 2
    data, frames, m = found
    # "commit" is the other version; "working_tree" this one (its HEAD, "+dirty core" when
    # core/ has uncommitted changes)
    out = {"commit": args.commit, "working_tree": bench._COMMIT,
           "frames": [int(f) for f in frames], "machine": m, "runs": {},
           "shared_modules_differ": differ}
    with tempfile.TemporaryDirectory() as tmp:
        tree = Path(tmp) / "other"
        subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", "-f", str(tree),
                        args.commit], check=True, capture_output=True)
        try:
            old = _load_other(tree)
            for nv in args.vertices:
                V0, F = frame0_mesh(new, data, frames, nv)
                secs = {"other": [], "this": []}
                diags = {"other": [], "this": []}
                last = {}
                for rep in range(args.repeat):
                    order = (("other", old), ("this", new))
                    for name, tracker in (order if rep % 2 == 0 else order[::-1]):
                        s, d, V = _track(tracker, data, frames, nv, V0, F)
                        secs[name] += s
                        diags[name] += d
                        last.setdefault(name, V)
                        print(f"{nv} vertices, {name}, run {rep + 1}: "
                              + ", ".join(f"{x:.2f}" for x in s) + " s", flush=True)
                med = {k: float(np.median(v)) for k, v in secs.items()}
                ratio = med["this"] / med["other"]
                cpu = {k: float(np.median([x["cpu_seconds"] for x in v if "cpu_seconds" in x]
                                          or [np.nan])) for k, v in diags.items()}
                stages = {k: bench.stage_medians(v) for k, v in diags.items()}
                same = bool(np.array_equal(last["this"], last["other"]))
                print(f"{nv} vertices: median {med['this']:.2f} s (working tree) against "
                      f"{med['other']:.2f} s ({args.commit}), ratio {ratio:.3f}; process CPU "
                      f"per frame {cpu['this']:.2f} against {cpu['other']:.2f} s; last frame's "
                      f"vertices {'the same bit for bit' if same else 'differ'}", flush=True)
                for k in sorted(set(stages["this"]) | set(stages["other"]),
                                key=lambda k: -stages["other"].get(k, 0.0)):
                    print(f"  {k}: {stages['this'].get(k, 0.0):.3f} s against "
                          f"{stages['other'].get(k, 0.0):.3f} s", flush=True)
                out["runs"][str(nv)] = {"seconds": secs, "median": med, "ratio": ratio,
                                        "vertices": int(len(V0)), "cpu_seconds_median": cpu,
                                        "stage_seconds_median": stages,
                                        "same_last_frame": same}
        finally:
            subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(tree)],
                           capture_output=True)
    if args.out:
        args.out.write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
