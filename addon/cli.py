"""The headless entry: ``blender -b --command elastic_mesh_capture VERB ...``.

Registered with ``bpy.utils.register_cli_command`` when the extension is enabled; the repo's
own command (``./emc import ...``, see tools/blender_cli.py) calls :func:`main` through the
bpy module, which cannot run ``--command`` itself.

Verbs (argparse subcommands; later issues add ``track`` and ``export`` to :data:`VERBS`):

``import --capture PATH --out scene.blend [--images PAT] [--masks PAT] [--camera-offset N]
[--mask-camera-offset N] [--frames A-B] [--fps F] [--overwrite]``
    Loads the capture (a folder with capture.json, a capture.json, or a calibration file plus
    ``--images``), checks it completely, then builds it in a new empty scene (Blender's
    startup file's cube, light and camera are not kept) and saves ``--out``. An existing
    ``--out`` is never replaced unless ``--overwrite`` is given. Image paths in the .blend are
    stored relative to it (Blender's default remapping).

Exit codes: 0 success; 1 bad input (the message names the file and what is wrong) or a
refused overwrite; 2 bad command-line usage (argparse's message and usage).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

COMMAND_ID = "elastic_mesh_capture"
PROG = f"blender -b --command {COMMAND_ID}"

_handle = None


class CommandError(ValueError):
    """Bad input to a CLI verb; printed as ``error: ...`` with exit code 1."""


def _setup_import(p: argparse.ArgumentParser):
    p.add_argument("--capture", required=True, metavar="PATH",
                   help="capture folder holding capture.json, a capture.json, or a calibration "
                        "file (then --images is required)")
    p.add_argument("--out", required=True, metavar="FILE.blend", help=".blend file to write")
    p.add_argument("--images", default="", metavar="PATTERN",
                   help="footage pattern with {camera}/{frame}, relative to the calibration's "
                        "folder (calibration file only)")
    p.add_argument("--masks", default="", metavar="PATTERN", help="mask pattern (optional)")
    p.add_argument("--camera-offset", type=int, default=0, metavar="N",
                   help="added to integer camera names in the images pattern")
    p.add_argument("--mask-camera-offset", type=int, default=0, metavar="N",
                   help="the same for the masks pattern")
    p.add_argument("--frames", default="", metavar="A-B", help="frame range (inclusive)")
    p.add_argument("--fps", type=float, default=0.0, help="frame rate (default: the capture's)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing --out")


def _run_import(args) -> int:
    import bpy

    from . import scene as emc_scene

    out = Path(args.out).expanduser().resolve()
    if out.suffix.lower() != ".blend":
        raise CommandError(f"--out {args.out!r}: must be a .blend file")
    if out.exists() and not args.overwrite:
        raise CommandError(f"--out {str(out)!r} already exists; pass --overwrite to replace it")
    # Load and check everything before touching the session.
    capture = emc_scene.load_capture_input(args.capture, args.images, args.masks,
                                           args.camera_offset, args.frames, args.fps,
                                           args.mask_camera_offset)
    plan = emc_scene.plan_import(capture)
    bpy.ops.wm.read_homefile(use_empty=True)
    scene = bpy.context.scene
    result = emc_scene.build_capture(scene, plan)
    if hasattr(scene, "emc"):
        scene.emc.capture_path = str(Path(args.capture).resolve())
        scene.emc.collection = result.collection
    out.parent.mkdir(parents=True, exist_ok=True)
    bpy.ops.wm.save_as_mainfile(filepath=str(out), check_existing=False)
    for w in result.warnings:
        print(f"warning: {w}", file=sys.stderr)
    fr = capture.frame_range
    print(f"wrote {out}: {len(result.cameras)} cameras in collection {result.collection.name!r}, "
          f"frames {f'{fr[0]}-{fr[1]}' if fr else 'single instant'}")
    return 0


#: verb -> (help, configure(parser), run(args) -> int)
VERBS = {
    "import": ("import a calibrated capture into a new .blend", _setup_import, _run_import),
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog=PROG, description="Elastic Mesh Capture, headless.")
    sub = parser.add_subparsers(dest="verb", required=True, metavar="VERB")
    for name, (help_, setup, run) in VERBS.items():
        p = sub.add_parser(name, help=help_, description=help_)
        setup(p)
        p.set_defaults(run=run)
    return parser


def main(argv) -> int:
    """Run one verb; the ``register_cli_command`` handler.

    Parameters
    ----------
    argv : list of str
        The arguments after the command id, e.g. ``["import", "--capture", "DIR", "--out",
        "scene.blend"]``.

    Returns
    -------
    int
        Exit code (see the module docstring).
    """
    parser = build_parser()
    try:
        args = parser.parse_args(list(argv))
    except SystemExit as e:  # argparse already printed usage / help
        return e.code if isinstance(e.code, int) else 2
    try:
        return int(args.run(args) or 0)
    except (ValueError, OSError, KeyError) as e:
        print(f"{COMMAND_ID} {args.verb}: error: {e}", file=sys.stderr)
        return 1


def register():
    global _handle
    import bpy

    _handle = bpy.utils.register_cli_command(COMMAND_ID, main)


def unregister():
    global _handle
    import bpy

    if _handle is not None:
        bpy.utils.unregister_cli_command(_handle)
        _handle = None
