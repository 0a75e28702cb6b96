"""A loaded capture -> Blender data: collection, capture root, cameras, backgrounds, frames.

Everything here converts; the reading and validation is core's (``core.capture_file``). The
import is all-or-nothing: :func:`load_capture_input` and :func:`plan_import` do every check
that can fail before :func:`build_capture` creates anything, and if creation still fails
midway, what was created is removed again, so bpy.data is as it was.

Frame numbers. A scene frame is a capture frame: frame ``f`` of the footage is shown at scene
frame ``f`` (so scenes can't hold captures with negative frame numbers; Blender's scene frames
start at 0). Image sequences are Blender 'SEQUENCE' images whose image user maps scene frame
``f`` to file number ``f - frame_start + 1 + frame_offset``; with ``frame_start`` the first
file's frame and ``frame_offset = frame_start - 1`` that is ``f``. A video becomes a MovieClip
whose ``frame_start`` is the capture's ``video_start`` (video frame 0 is capture frame
``video_start``). A still (one image per camera, e.g. dome-lkB) is a plain 'FILE' image.

Blender finds the files of a sequence by rewriting the *last run of digits* in the first
file's name, zero-padded to the same width. Sequences whose names don't follow that (the
frame is not the last number, or the padding changes) still import, with a warning that the
background will not follow them.
"""
from __future__ import annotations

import os
import re
from dataclasses import dataclass, field
from pathlib import Path

import bpy

from ..core.capture_file import Capture, CaptureError, capture_from_args, load_capture
from ..core.frames import FootageError
from . import cameras

__all__ = ["ImportResult", "load_capture_input", "plan_import", "build_capture", "import_capture",
           "set_frame_range", "add_background"]

_LAST_NUMBER = re.compile(r"^(?P<head>.*?)(?P<digits>\d+)(?P<tail>\D*)$")


@dataclass
class _Footage:
    kind: str             # "images" | "video" | "still"
    path: str             # first file (sequence), the video, or the still
    first: int | None = None
    last: int | None = None


@dataclass
class _Plan:
    capture: Capture
    images: dict          # camera name -> _Footage
    masks: dict           # camera name -> _Footage (may be empty)
    warnings: list = field(default_factory=list)


@dataclass
class ImportResult:
    """What :func:`import_capture` created."""

    collection: object
    root: object
    cameras: list
    warnings: list


def load_capture_input(path, images: str = "", masks: str = "", camera_offset: int = 0,
                       frames: str = "", fps: float = 0.0, mask_camera_offset: int = 0) -> Capture:
    """Load a capture with core from what a user gives the importer.

    Parameters
    ----------
    path : str or Path
        A capture folder holding ``capture.json``, a ``capture.json`` file, or a calibration
        file or COLMAP model folder (any format ``core.calibration`` detects; then ``images``
        is required).
    images, masks : str
        Footage patterns (``{camera}``, ``{frame}``), relative to the calibration's folder.
        Used only with a calibration file; a ``capture.json`` names its own.
    camera_offset : int
        Added to integer camera names in the images pattern (calibration file only).
    mask_camera_offset : int
        The same for the masks pattern: dome-lkB numbers its images from 1 but its masks
        from 0, like its cameras (calibration file only).
    frames : str
        Optional ``"A-B"`` frame range; empty means the capture's own (or all frames found).
    fps : float
        Frame rate; 0 keeps the capture's (25 when it gives none).

    Raises
    ------
    CaptureError, FootageError, CalibrationError
        All ValueErrors naming the file at fault.
    """
    p = Path(path)
    if not str(path):
        raise CaptureError("no capture given: choose a capture folder, capture.json or calibration file")
    if not p.exists():
        raise CaptureError(f"{p}: no such file or folder")
    if (p.is_dir() and (p / "capture.json").exists()) or (
            p.is_file() and p.suffix.lower() == ".json" and _is_capture_json(p)):
        cap = load_capture(p)
        if frames:
            from ..core.capture_file import parse_frame_range
            cap.frame_range = parse_frame_range(frames)
        if fps:
            cap.fps = float(fps)
        return cap
    if p.is_dir() and not images:
        raise CaptureError(f"{p}: folder holds no capture.json (give a calibration file or "
                           "model folder and an images pattern instead)")
    if not images:
        raise CaptureError(f"{p}: a calibration file needs an images pattern "
                           "(e.g. images/{camera}/{frame:04d}.png)")
    return capture_from_args(calibration=p, images=images, masks=masks or None,
                             camera_offset=int(camera_offset), frames=frames or None,
                             fps=float(fps) if fps else 25.0, root=p.parent,
                             name=p.stem, where=str(p), mask_camera_offset=int(mask_camera_offset))


def _is_capture_json(p: Path) -> bool:
    """A .json that is a capture description (not a transforms.json calibration)."""
    if p.name == "capture.json":
        return True
    try:
        import json
        spec = json.loads(p.read_text())
    except (OSError, ValueError):
        return False
    return isinstance(spec, dict) and "calibration" in spec and "images" in spec


def _footage(src, cam: str, frames: list[int] | None) -> _Footage:
    kind = src.kind_of(cam)
    if kind == "images":
        have = src.frames(cam)
        use = [f for f in have if frames is None or f in frames] or have
        return _Footage("images", src.path(cam, use[0]), use[0], use[-1])
    return _Footage(kind, src.path(cam), src.video_start if kind == "video" else None)


def _sequence_warning(src, cam: str, fo: _Footage) -> str | None:
    """Warn when Blender's digit rewriting of the first file misses some frame's file."""
    m = _LAST_NUMBER.match(os.path.basename(fo.path))
    if m is None:
        return f"camera {cam!r}: {fo.path!r} has no frame number Blender can follow"
    width = len(m["digits"])
    directory = os.path.dirname(fo.path)
    for f in src.frames(cam):
        if not fo.first <= f <= fo.last:
            continue
        expect = os.path.join(directory, f"{m['head']}{f:0{width}d}{m['tail']}")
        if os.path.normpath(src.path(cam, f)) != os.path.normpath(expect):
            return (f"camera {cam!r}: Blender's image sequence expects {expect!r} for frame {f} "
                    f"but the file is {src.path(cam, f)!r}; the background will not show it")
    return None


def plan_import(capture: Capture) -> _Plan:
    """Check everything the import needs and resolve every camera's files; create nothing.

    Raises
    ------
    CaptureError, FootageError
        A camera without footage, or a frame range Blender cannot hold.
    """
    warnings = list(capture.check())  # raises when a camera has no footage
    if capture.frame_range is not None and capture.frame_range[0] < 0:
        raise CaptureError(f"{capture.root}: frame range {capture.frame_range} starts below 0; "
                           "Blender scene frames start at 0")
    frames = capture.frame_numbers if capture.frame_range is not None else None
    images, masks = {}, {}
    for cam in capture.rig:
        fo = _footage(capture.images, cam.name, frames)
        images[cam.name] = fo
        if fo.kind == "images":
            w = _sequence_warning(capture.images, cam.name, fo)
            if w:
                warnings.append(w)
        if capture.masks is not None:
            try:
                masks[cam.name] = _footage(capture.masks, cam.name, frames)
            except FootageError as e:
                warnings.append(f"{e} (no mask background for this camera)")
    return _Plan(capture, images, masks, warnings)


def set_frame_range(scene, capture: Capture):
    """Scene frame range and rate from the capture (a still capture keeps the current frame)."""
    if capture.frame_range is not None:
        a, b = capture.frame_range
        scene.frame_start = a  # Blender pushes frame_end up if needed; then set it
        scene.frame_end = b
        scene.frame_current = a
    else:
        scene.frame_start = scene.frame_end = scene.frame_current
    fps = float(capture.fps)
    scene.render.fps = max(1, int(round(fps)))
    scene.render.fps_base = scene.render.fps / fps


def add_background(cam_data, footage: _Footage, created: list, alpha: float = 1.0,
                   show: bool = True):
    """Add ``footage`` as a background of camera data ``cam_data``, synced to scene frames.

    New Image/MovieClip datablocks are appended to ``created`` (for roll-back).
    """
    cam_data.show_background_images = True
    bg = cam_data.background_images.new()
    bg.alpha = alpha
    bg.show_background_image = show
    bg.frame_method = "STRETCH"  # the image spans the camera frame exactly (non-square pixels)
    bg.display_depth = "BACK"
    if footage.kind == "video":
        clip = bpy.data.movieclips.load(footage.path, check_existing=False)
        created.append(clip)
        clip.frame_start = footage.first if footage.first is not None else clip.frame_start
        bg.source = "MOVIE_CLIP"
        bg.use_camera_clip = False
        bg.clip = clip
        return bg
    img = bpy.data.images.load(footage.path, check_existing=False)
    created.append(img)
    bg.source = "IMAGE"
    bg.image = img
    if footage.kind == "images":
        img.source = "SEQUENCE"
        iu = bg.image_user
        iu.frame_start = footage.first
        iu.frame_offset = footage.first - 1
        iu.frame_duration = footage.last - footage.first + 1
        iu.use_auto_refresh = True
        iu.use_cyclic = False
    else:
        img.source = "FILE"
    return bg


def build_capture(scene, plan: _Plan) -> ImportResult:
    """Create the collection, capture root, cameras and backgrounds for a checked plan.

    On any failure everything created so far is removed before the error propagates.
    """
    capture = plan.capture
    created: list = []  # ID datablocks, in creation order
    warnings = list(plan.warnings)
    try:
        col = bpy.data.collections.new(capture.name)
        created.append(col)
        scene.collection.children.link(col)
        root = cameras.create_capture_root(col, f"{col.name} root", up=cameras.rig_up_vector(capture.rig))
        created.append(root)
        root["emc_capture_source"] = str(capture.rig.source)
        objs = []
        for cam in capture.rig:
            obj = cameras.camera_to_blender(cam, col, root, name_prefix=f"{col.name}_")
            created += [obj.data, obj]
            objs.append(obj)
            if obj["emc_dropped"]:
                warnings.append(f"camera {cam.name!r}: {obj['emc_dropped']}")
            add_background(obj.data, plan.images[cam.name], created)
            if cam.name in plan.masks:
                add_background(obj.data, plan.masks[cam.name], created, alpha=0.5, show=False)
        set_frame_range(scene, capture)
        if objs:
            cameras.apply_camera_render_settings(scene, objs[0])
    except Exception:
        _remove(created)
        raise
    return ImportResult(col, root, objs, warnings)


def _remove(ids):
    for idb in reversed(ids):
        try:
            if isinstance(idb, bpy.types.Object):
                bpy.data.objects.remove(idb)
            elif isinstance(idb, bpy.types.Camera):
                bpy.data.cameras.remove(idb)
            elif isinstance(idb, bpy.types.Image):
                bpy.data.images.remove(idb)
            elif isinstance(idb, bpy.types.MovieClip):
                bpy.data.movieclips.remove(idb)
            elif isinstance(idb, bpy.types.Collection):
                bpy.data.collections.remove(idb)
        except ReferenceError:
            pass


def import_capture(scene, capture: Capture) -> ImportResult:
    """Check ``capture`` and build it in ``scene`` (all or nothing). See the module docstring."""
    return build_capture(scene, plan_import(capture))


def summarize(warnings: list, limit: int = 3) -> str:
    """One line for a report: the first few warnings and how many more."""
    if not warnings:
        return ""
    s = "; ".join(warnings[:limit])
    return s + (f" (+{len(warnings) - limit} more, see the console)" if len(warnings) > limit else "")
