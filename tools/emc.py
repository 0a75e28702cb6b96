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


def _import(argv):
    """Import a capture into a new .blend: import --capture DIR --out scene.blend (see addon/cli.py)"""
    from tools import blender_cli

    return blender_cli.main(["import", *argv])


VERBS = {
    "test": _test,
    "build": _build,
    "import": _import,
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
