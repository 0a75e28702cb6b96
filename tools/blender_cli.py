"""Run the extension's headless verbs through the bpy module (``./emc scene VERB ...``).

``blender -b --command elastic_mesh_capture ...`` needs a Blender binary; the pip ``bpy``
module has none and cannot dispatch ``--command`` itself. This loads the repository as the
package ``elastic_mesh_capture``, registers it (which also registers the CLI command, as an
installed extension would) and calls the same handler, ``addon.cli.main``, with the argv.
"""
from __future__ import annotations

import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))


def main(argv, prog: str = "./emc scene") -> int:
    """Register the extension in this bpy session and run ``addon.cli.main(argv)``.

    ``argv`` starts with the verb (``import``, ``track``, ``export``); ``prog`` names the
    command in messages. Returns the verb's exit code.
    """
    import bpy  # noqa: F401  (fails clearly here when the venv has no bpy)

    from tools.pkg import load_package

    package = load_package()
    package.register()
    try:
        from elastic_mesh_capture.addon import cli
        return cli.main(argv, prog=prog)
    finally:
        package.unregister()


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
