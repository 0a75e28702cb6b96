"""Dispatcher behind ./emc. Each verb lives in its own module under tools/ or addon/cli.py."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


NODE_TOOLS = ROOT / ".cache" / "node"


def ensure_node_tools(quiet: bool = False) -> bool:
    """Install the Khronos glTF validator (npm ``gltf-validator``) into .cache/node on first use.

    Returns False (and the GLB validation tests skip, saying why) when npm is not available.
    """
    if (NODE_TOOLS / "node_modules" / "gltf-validator").exists():
        return True
    import shutil

    if shutil.which("npm") is None or shutil.which("node") is None:
        if not quiet:
            print("emc: node/npm not found; the glTF validator tests will be skipped", file=sys.stderr)
        return False
    NODE_TOOLS.mkdir(parents=True, exist_ok=True)
    print("emc: installing the Khronos glTF validator (npm gltf-validator) into .cache/node ...",
          file=sys.stderr)
    rc = subprocess.call(["npm", "install", "--silent", "--no-audit", "--no-fund", "--prefix",
                          str(NODE_TOOLS), "gltf-validator@2.0.0-dev.3.10"],
                         stdout=subprocess.DEVNULL)
    return rc == 0


def _test(argv):
    """Run the test suite (pytest), passing any extra arguments through."""
    ensure_node_tools()
    return subprocess.call([sys.executable, "-m", "pytest", *argv], cwd=ROOT)


def _build(argv):
    """Build the installable extension .zip (bundles SciPy + OpenCV wheels) into dist/."""
    from tools import build_extension

    return build_extension.main(argv)


def _track(argv):
    """Track a capture into track.npz, no Blender: track --capture DIR --out track.npz (python -m core track)"""
    from tools.pkg import load_package

    load_package()
    from elastic_mesh_capture.core import cli

    return cli.main(["track", *argv], prog="./emc")


def _scene(argv):
    """Blender verbs through the bpy module: scene import|track|export ... (addon/cli.py)"""
    from tools import blender_cli

    return blender_cli.main(argv, prog="./emc scene")


def _import(argv):
    """Import a capture into a new .blend: import --capture DIR --out scene.blend (= scene import)"""
    from tools import blender_cli

    return blender_cli.main(["import", *argv], prog="./emc import")


SAMPLE = ROOT / "samples" / "sample"
SAMPLE_OUT = ROOT / "out" / "sample"
SAMPLE_VERTICES = 2500


def sample_argv(out_dir=SAMPLE_OUT, vertices=SAMPLE_VERTICES, extra=()) -> list:
    """The ``scene track`` arguments of the main job on the bundled sample."""
    out_dir = Path(out_dir)
    return ["track", "--capture", str(SAMPLE), "--out", str(out_dir / "scene.blend"),
            "--track", str(out_dir / "track.npz"), "--gltf", str(out_dir / "sample.glb"),
            "--abc", str(out_dir / "sample.abc"), "--vertices", str(int(vertices)),
            "--overwrite", "--restart-if-changed", *extra]


def _sample(argv):
    """The main job: track the bundled sample into out/sample/ (scene.blend, sample.glb, sample.abc)"""
    import argparse
    import time

    p = argparse.ArgumentParser(
        prog="./emc sample",
        description="Import samples/sample, track all its frames and write out/sample/scene.blend, "
                    "sample.glb, sample.abc and track.npz (+ diagnostics), through the same code "
                    "as `./emc scene track`. A rerun resumes from (or reuses) the checkpoint; a checkpoint "
                    "of other parameters (or an older tracker) is discarded.")
    p.add_argument("--out-dir", default=str(SAMPLE_OUT), metavar="DIR",
                   help="output folder (default out/sample)")
    p.add_argument("--vertices", type=int, default=SAMPLE_VERTICES, metavar="N",
                   help=f"mesh vertex count (default {SAMPLE_VERTICES})")
    p.add_argument("--max-iterations", type=int, metavar="N", help="iterations per frame at most")
    p.add_argument("--frames", metavar="A-B", help="frame range (default: all the sample's)")
    p.add_argument("--no-resume", action="store_true", help="start over, ignoring a checkpoint")
    try:
        a = p.parse_args(argv)
    except SystemExit as e:
        return e.code if isinstance(e.code, int) else 2
    extra = []
    if a.max_iterations:
        extra += ["--max-iterations", str(a.max_iterations)]
    if a.frames:
        extra += ["--frames", a.frames]
    if a.no_resume:
        extra.append("--no-resume")
    out_dir = Path(a.out_dir).resolve()
    from tools import blender_cli

    t0 = time.monotonic()
    rc = blender_cli.main(sample_argv(out_dir, a.vertices, extra), prog="./emc sample")
    if rc == 0:
        files = [out_dir / n for n in ("scene.blend", "sample.glb", "sample.abc", "track.npz",
                                       "track.diagnostics.json")]
        print(f"\nsample done in {time.monotonic() - t0:.0f} s; wrote:")
        for f in files:
            print(f"  {f}" + ("" if f.exists() else "  (missing!)"))
    return rc


def _bench(argv):
    """Ground-truth benchmark: tracker vs baselines on the rendered captures -> BENCHMARKS.md (tools/bench.py)"""
    from tools import bench

    return bench.main(argv)


VERBS = {
    "sample": _sample,
    "track": _track,
    "scene": _scene,
    "import": _import,
    "test": _test,
    "build": _build,
    "bench": _bench,
}


def main(argv=None):
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help", "help"):
        print("usage: ./emc VERB [ARGS]\n\nverbs:")
        for name, fn in VERBS.items():
            print(f"  {name:10s} {(fn.__doc__ or '').strip().splitlines()[0]}")
        return 0
    verb, rest = argv[0], argv[1:]
    if verb not in VERBS:
        print(f"emc: unknown verb {verb!r}; try ./emc --help", file=sys.stderr)
        return 2
    return VERBS[verb](rest) or 0


if __name__ == "__main__":
    sys.exit(main())
