"""The headless entry: ``blender -b --command elastic_mesh_capture VERB ...``.

Registered with ``bpy.utils.register_cli_command`` when the extension is enabled; the repo's
own command (``./emc import ...``, see tools/blender_cli.py) calls :func:`main` through the
bpy module, which cannot run ``--command`` itself.

Verbs (argparse subcommands, :data:`VERBS`):

``import --capture PATH --out scene.blend [--images PAT] [--masks PAT] [--camera-offset N]
[--mask-camera-offset N] [--frames A-B] [--fps F] [--overwrite]``
    Loads the capture (a folder with capture.json, a capture.json, or a calibration file plus
    ``--images``), checks it completely, then builds it in a new empty scene (Blender's
    startup file's cube, light and camera are not kept) and saves ``--out``. An existing
    ``--out`` is never replaced unless ``--overwrite`` is given. Image paths in the .blend are
    stored relative to it (Blender's default remapping).

``track --capture PATH --out result.blend [--frames A-B] [--gltf out.glb] [--abc out.abc]
[--vertices N] [--init MESH] [--track FILE.npz] [--blend FILE.blend] [--overwrite] ...``
    Runs the tracker synchronously (no modal operator, no timers) through
    :func:`core.cli.track_capture` (so ``core.tracker.run``): the track file is ``--track``,
    by default ``<out stem>.track.npz`` beside ``--out``, with its diagnostics JSON and its
    checkpoint folder beside it; a rerun after a kill resumes from that checkpoint, a rerun of a
    finished range only re-reads it. Then, and only then, the scene is changed: the capture's
    cameras are imported unless the open file already holds a capture root for the same
    calibration (:func:`find_capture_root`); the frames are written as shape keys onto the
    capture's result object of the same topology, or a new one (``shape_keys.write_track``
    replaces a frame's key, so a second run over the same range gives the same keys, not
    duplicates); the per-frame diagnostics are stored on the object; ``--gltf`` / ``--abc``
    are exported; ``--out`` is saved last. With no open file (``blender -b --command ...``,
    or the bpy module without ``--blend``) the work starts from an empty scene.

    The input .blend is never written over by accident: an existing ``--out`` -- the open file
    or any other -- is replaced only with ``--overwrite``. Everything that can be checked is
    checked before tracking (paths, output suffixes, the frame range against the footage, that
    silhouettes can be obtained, the capture import plan), and nothing is saved unless the
    whole command succeeds, so on any error the .blend is as it was.

    ``--blend FILE`` opens that file first: the bpy module's stand-in for
    ``blender -b FILE.blend --command ...`` (``./emc scene track --blend FILE ...``).

``export [--blend FILE.blend] [--gltf out.glb] [--abc out.abc] [--object NAME ...]``
    Exports the tracked result objects (all of the scene's, or those named) of the open file.

Exit codes (shared with ``python -m core track``, see :mod:`core.cli`): 0 success; 1 bad input
(the message names the file, camera or frame) or a refused overwrite; 2 bad command-line usage;
3 tracking failed midway (frames done are kept in the track file and its checkpoint; rerun to
resume); 130 interrupted by Ctrl-C, 143 by SIGTERM (checkpoint kept; rerun to resume).
"""
from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from ..core import cli as core_cli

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


# --------------------------------------------------------------------------- track

def _setup_track(p: argparse.ArgumentParser):
    p.add_argument("--capture", required=True, metavar="PATH",
                   help="capture folder holding capture.json, a capture.json, or a calibration "
                        "file (then --images is required)")
    p.add_argument("--out", required=True, metavar="FILE.blend", help=".blend file to write")
    p.add_argument("--blend", metavar="FILE.blend",
                   help="open this .blend first (what `blender -b FILE.blend` does)")
    p.add_argument("--track", metavar="FILE.npz",
                   help="track file (default: <out stem>.track.npz beside --out); its "
                        "diagnostics and checkpoint go beside it")
    p.add_argument("--gltf", metavar="FILE.glb", help="also export glTF (.glb or .gltf)")
    p.add_argument("--abc", metavar="FILE.abc", help="also export Alembic")
    p.add_argument("--images", default="", metavar="PATTERN",
                   help="footage pattern (with a calibration file as --capture)")
    p.add_argument("--masks", default="", metavar="PATTERN", help="mask pattern (optional)")
    p.add_argument("--camera-offset", type=int, default=0, metavar="N",
                   help="added to integer camera names in the images pattern")
    p.add_argument("--mask-camera-offset", type=int, default=0, metavar="N",
                   help="the same for the masks pattern")
    p.add_argument("--fps", type=float, default=0.0, help="frame rate (default: the capture's)")
    p.add_argument("--texture-size", type=int, default=1024, metavar="N",
                   help="bake an N x N texture from the cameras onto a newly created result "
                        "object (0: no texture)")
    p.add_argument("--overwrite", action="store_true",
                   help="replace an existing --out (also when it is the open file)")
    core_cli.add_tracking_arguments(p)


def _blend_path(text, flag) -> Path:
    out = Path(text).expanduser().resolve()
    if out.suffix.lower() != ".blend":
        raise CommandError(f"{flag} {text!r}: must be a .blend file")
    return out


def _export_path(text, suffixes, flag):
    if not text:
        return None
    p = Path(text).expanduser().resolve()
    if p.suffix.lower() not in suffixes:
        raise CommandError(f"{flag} {text!r}: must end in {' or '.join(suffixes)}")
    return p


def _open_blend(path):
    """Open ``--blend`` (refusing a missing file); return the open file's path or None."""
    import bpy

    if path:
        p = _blend_path(path, "--blend")
        if not p.is_file():
            raise CommandError(f"--blend {str(p)!r}: no such file")
        bpy.ops.wm.open_mainfile(filepath=str(p), load_ui=False)
    return Path(bpy.data.filepath).resolve() if bpy.data.filepath else None


def _check_out(out: Path, opened, overwrite: bool):
    if out.exists() and not overwrite:
        if opened is not None and out == opened:
            raise CommandError(f"--out {str(out)!r} is the open .blend file; pass --overwrite to "
                               "save the result into it, or choose another --out")
        raise CommandError(f"--out {str(out)!r} already exists; pass --overwrite to replace it")


def _same_file(a, b) -> bool:
    return bool(a) and bool(b) and os.path.realpath(str(a)) == os.path.realpath(str(b))


def find_capture_root(scene, capture):
    """The capture root object in ``scene`` imported from ``capture``'s calibration, or None."""
    from .cameras import ROOT_PROP

    for obj in scene.objects:
        if obj.get(ROOT_PROP) and _same_file(obj.get("emc_capture_source", ""), capture.rig.source):
            return obj
    return None


def find_result_object(root, track):
    """The tracked result under ``root`` with ``track``'s topology (vertex and face count)."""
    from . import shape_keys

    if root is None:
        return None
    for obj in root.children_recursive:
        if (obj.type == "MESH" and obj.get(shape_keys.RESULT_PROP)
                and len(obj.data.vertices) == track.n_vertices
                and len(obj.data.polygons) == len(track.faces)):
            return obj
    return None


def _run_track(args) -> int:
    import bpy

    from ..core.track_io import load_diagnostics, load_track
    from . import export as emc_export
    from . import scene as emc_scene
    from . import shape_keys

    # 1. Check everything before tracking; change nothing.
    out = _blend_path(args.out, "--out")
    opened = _open_blend(args.blend)
    _check_out(out, opened, args.overwrite)
    gltf = _export_path(args.gltf, (".glb", ".gltf"), "--gltf")
    abc = _export_path(args.abc, (".abc",), "--abc")
    track_path = Path(args.track).expanduser().resolve() if args.track else \
        out.with_name(out.stem + ".track.npz")
    if track_path.suffix.lower() != ".npz":
        raise CommandError(f"--track {args.track!r}: the track file must end in .npz")
    args.track_path = track_path  # for the interruption message (see main)
    capture = emc_scene.load_capture_input(args.capture, args.images, args.masks,
                                           args.camera_offset, "", args.fps,
                                           args.mask_camera_offset)
    frames = core_cli.resolve_frames(capture, args.frames)
    settings = core_cli.settings_from_args(args)
    template = core_cli.read_template(args.init)
    bar = core_cli.ProgressBar(len(frames), sys.stderr)
    loader = core_cli.prepare(capture, frames, args.silhouettes,
                              warn=lambda m: bar.message(f"warning: {m}"))
    root = find_capture_root(bpy.context.scene, capture) if opened is not None else None
    plan = emc_scene.plan_import(capture) if root is None else None

    # 2. Track (resumes from the checkpoint beside the track file).
    res = core_cli.track_capture(capture, frames, track_path, settings, args.silhouettes,
                                 template, resume=not args.no_resume, loader=loader, bar=bar,
                                 restart_if_changed=args.restart_if_changed)
    track = load_track(track_path)
    diags = {int(d["frame"]): d for d in load_diagnostics(res["diagnostics"])["frames"]
             if "frame" in d}

    # 3. The scene: import the capture if needed, write the shape keys, export, save.
    if opened is None:
        bpy.ops.wm.read_homefile(use_empty=True)
    scene = bpy.context.scene
    imported = root is None
    if imported:
        result = emc_scene.build_capture(scene, plan)
        root, collection = result.root, result.collection
        for w in result.warnings:
            bar.message(f"warning: {w}")
        if hasattr(scene, "emc"):
            scene.emc.capture_path = str(Path(args.capture).resolve())
            scene.emc.collection = collection
    else:
        collection = root.users_collection[0] if root.users_collection else scene.collection
    obj = find_result_object(root, track)
    created = obj is None
    obj = shape_keys.write_track(obj, track, collection, root=root, frames=frames,
                                 name=f"{capture.name} track")
    if created and int(track.frames[0]) == frames[0]:
        from .operators.stages import INITIAL_FRAME_PROP

        obj[INITIAL_FRAME_PROP] = frames[0]  # its Basis is the initial mesh (the sidebar's view)
    if created and args.texture_size > 0:
        bar.message(_bake(obj, loader, frames[0], args.texture_size))
    shape_keys.store_diagnostics(obj, {f: _object_diagnostics(diags[f]) for f in frames
                                       if f in diags})
    obj["emc_track_file"] = str(track_path)
    written = []
    if gltf is not None:
        gltf.parent.mkdir(parents=True, exist_ok=True)
        written.append(emc_export.export_gltf(gltf, [obj]))
    if abc is not None:
        abc.parent.mkdir(parents=True, exist_ok=True)
        written.append(emc_export.export_alembic(abc, [obj]))
    out.parent.mkdir(parents=True, exist_ok=True)
    bpy.ops.wm.save_as_mainfile(filepath=str(out), check_existing=False)
    keys = shape_keys.tracked_frames(obj)
    print(f"wrote {out}: object {obj.name!r} with {len(keys)} frame shape keys "
          f"({keys[0]}-{keys[-1]}), {len(frames)} tracked now"
          + (", capture imported" if imported else "") + f"; track {track_path}"
          + "".join(f"; {p}" for p in written) + f" ({res['seconds']:.1f} s)")
    return 0


def _bake(obj, loader, frame: int, size: int) -> str:
    """Texture a new result object from ``frame``'s views (its mesh is that frame's shape).

    A texture that cannot be made is a warning, not a failure: the animation is the result.
    """
    from .texture import texture_object

    try:
        fr = loader.frame(frame)
        res = texture_object(obj, [v.camera for v in fr.views], [v.image for v in fr.views],
                             size=size, masks=[v.mask for v in fr.views])
    except (ValueError, OSError) as e:
        return f"warning: texture not baked: {e}"
    return f"texture: {res.message} ({size}x{size}, from frame {frame})"


def _object_diagnostics(d: dict) -> dict:
    """The per-frame record stored on the object (what the panel shows)."""
    out = {"iou": d.get("silhouette_iou") or {}, "iterations": d.get("iterations"),
           "seconds": d.get("seconds")}
    for k in ("converged", "rigid_clusters", "textured_vertices", "repulsion_pairs",
              "self_intersections", "stage"):
        if k in d:
            out[k] = d[k]
    return out


# --------------------------------------------------------------------------- export

def _setup_export(p: argparse.ArgumentParser):
    p.add_argument("--blend", metavar="FILE.blend",
                   help="open this .blend first (what `blender -b FILE.blend` does)")
    p.add_argument("--gltf", metavar="FILE.glb", help="glTF file to write (.glb or .gltf)")
    p.add_argument("--abc", metavar="FILE.abc", help="Alembic file to write")
    p.add_argument("--object", action="append", default=[], metavar="NAME",
                   help="result object to export (repeatable; default: every tracked result)")


def _run_export(args) -> int:
    import bpy

    from . import export as emc_export
    from . import shape_keys

    gltf = _export_path(args.gltf, (".glb", ".gltf"), "--gltf")
    abc = _export_path(args.abc, (".abc",), "--abc")
    if gltf is None and abc is None:
        raise CommandError("nothing to do: give --gltf and/or --abc")
    opened = _open_blend(args.blend)
    where = str(opened) if opened else "the current scene"
    scene = bpy.context.scene
    if args.object:
        objs = []
        for name in args.object:
            o = scene.objects.get(name)
            if o is None or not o.get(shape_keys.RESULT_PROP):
                raise CommandError(f"{where}: no tracked result object named {name!r}")
            objs.append(o)
    else:
        objs = [o for o in scene.objects if o.get(shape_keys.RESULT_PROP)]
        if not objs:
            raise CommandError(f"{where}: no tracked result object (run the track verb first)")
    written = []
    if gltf is not None:
        written.append(emc_export.export_gltf(gltf, objs))
    if abc is not None:
        written.append(emc_export.export_alembic(abc, objs))
    print(f"exported {', '.join(repr(o.name) for o in objs)} to " + ", ".join(map(str, written)))
    return 0


#: verb -> (help, configure(parser), run(args) -> int)
VERBS = {
    "import": ("import a calibrated capture into a new .blend", _setup_import, _run_import),
    "track": ("track a capture and write the result as shape keys into a .blend",
              _setup_track, _run_track),
    "export": ("export the tracked result of a .blend to glTF and/or Alembic",
               _setup_export, _run_export),
}


def build_parser(prog: str = PROG) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog=prog, description="Elastic Mesh Capture, headless.")
    sub = parser.add_subparsers(dest="verb", required=True, metavar="VERB")
    for name, (help_, setup, run) in VERBS.items():
        p = sub.add_parser(name, help=help_, description=help_)
        setup(p)
        p.set_defaults(run=run)
    return parser


def main(argv, prog: str = PROG) -> int:
    """Run one verb; the ``register_cli_command`` handler.

    Parameters
    ----------
    argv : list of str
        The arguments after the command id, e.g. ``["import", "--capture", "DIR", "--out",
        "scene.blend"]``.
    prog : str
        The command's name in messages (``./emc scene`` through the bpy module).

    Returns
    -------
    int
        Exit code (see the module docstring).
    """
    parser = build_parser(prog)
    try:
        args = parser.parse_args(list(argv))
    except SystemExit as e:  # argparse already printed usage / help
        return e.code if isinstance(e.code, int) else 2
    return core_cli.guarded(lambda: args.run(args), f"{prog} {args.verb}",
                            out=lambda: getattr(args, "track_path", None))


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
