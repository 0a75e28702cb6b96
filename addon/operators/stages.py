"""What each stage of the sidebar needs, as plain functions (testable without a window).

Finding things in the scene:

* :func:`capture_collection`, :func:`capture_root`, :func:`capture_cameras`: the imported
  capture (``scene.emc.collection``, its root Empty and its camera objects);
* :func:`preview_cameras`: the capture cameras a silhouette preview is for (selected, else
  active);
* :func:`result_object`: the mesh object the stages build and track (ours: it carries
  ``emc_track`` and the frame it was built at, :data:`INITIAL_FRAME_PROP`);
* :func:`scene_capture`: the core ``Capture`` behind the scene, loaded from the import
  settings (cached while those settings and the capture file are unchanged).

Reasons: every ``*_reason`` function returns ``""`` when its stage can run and otherwise a
short sentence saying what is missing; panels show it under the disabled button and the
operators' ``poll``/``execute`` refuse with it.
"""
from __future__ import annotations

import os
from pathlib import Path

import bpy

from ..cameras import CAMERA_PROP, ROOT_PROP
from ..shape_keys import RESULT_PROP, tracked_frames

#: Custom property of our result object: the capture frame its initial mesh was built at.
INITIAL_FRAME_PROP = "emc_initial_frame"
#: Custom property of our result object: how its initial mesh was made ("visual_hull", ...).
INITIAL_SOURCE_PROP = "emc_initial_source"

__all__ = ["INITIAL_FRAME_PROP", "capture_collection", "capture_root", "capture_cameras",
           "preview_cameras", "result_object", "result_objects", "base_frame", "scene_capture",
           "capture_reason", "silhouette_reason", "initial_mesh_reason", "rebuild_reason",
           "track_reason", "track_start", "export_result_reason", "user_shape_keys"]


# --------------------------------------------------------------------------- scene lookups

def capture_collection(scene):
    """The imported capture's collection (``scene.emc.collection``), or None."""
    col = scene.emc.collection
    try:
        return col if col is not None and col.name in bpy.data.collections else None
    except ReferenceError:
        return None


def capture_root(scene):
    """The capture root Empty in the capture collection, or None."""
    col = capture_collection(scene)
    if col is None:
        return None
    return next((o for o in col.all_objects if o.get(ROOT_PROP)), None)


def capture_cameras(scene) -> list:
    """The capture's camera objects (those carrying the core camera name)."""
    col = capture_collection(scene)
    if col is None:
        return []
    return [o for o in col.all_objects if o.type == 'CAMERA' and o.get(CAMERA_PROP)]


def preview_cameras(context) -> list:
    """Selected capture cameras, else the active object if it is one, else []."""
    cams = set(capture_cameras(context.scene))
    sel = [o for o in getattr(context, "selected_objects", []) if o in cams]
    if sel:
        return sel
    a = getattr(context, "active_object", None)
    return [a] if a is not None and a in cams else []


def result_objects(scene) -> list:
    """Our result mesh objects in the scene (built by the Initial Mesh stage or loaded)."""
    return [o for o in scene.objects if o.type == 'MESH' and o.get(RESULT_PROP)]


def result_object(context):
    """The result object the Track stage works on: the active one if it is ours, else the
    scene's first built one (with an initial frame), else the first loaded one, else None."""
    objs = result_objects(context.scene)
    a = getattr(context, "active_object", None)
    if a is not None and a in objs:
        return a
    built = [o for o in objs if INITIAL_FRAME_PROP in o]
    return (built or objs or [None])[0]


def base_frame(obj):
    """The capture frame ``obj``'s initial mesh belongs to (its first tracked frame for a
    loaded track), or None."""
    if obj is None:
        return None
    if INITIAL_FRAME_PROP in obj:
        return int(obj[INITIAL_FRAME_PROP])
    frames = tracked_frames(obj)
    return frames[0] if frames else None


def user_shape_keys(obj) -> list:
    """Names of shape keys on ``obj`` that are not ours (nor the Basis)."""
    from ..shape_keys import frame_of_key

    key = obj.data.shape_keys if obj is not None and obj.type == 'MESH' else None
    if key is None:
        return []
    return [kb.name for kb in key.key_blocks
            if kb != key.reference_key and frame_of_key(kb.name) is None]


_CACHE: dict = {}


def _capture_key(s):
    path = bpy.path.abspath(s.capture_path)
    p = Path(path)
    spec = p / "capture.json" if p.is_dir() else p
    try:
        mtime = os.stat(spec).st_mtime_ns
    except OSError:
        mtime = None
    return (path, s.images, s.masks, int(s.camera_offset), int(s.mask_camera_offset), s.frames,
            float(s.fps), mtime)


def scene_capture(scene):
    """The core ``Capture`` the scene was imported from (``scene.emc`` import settings).

    Cached while the settings and the capture file's modification time are unchanged.

    Raises
    ------
    CaptureError, FootageError, CalibrationError (ValueErrors), OSError
        When the capture cannot be loaded (moved, edited); the message names the file.
    """
    from .. import scene as emc_scene

    s = scene.emc
    key = _capture_key(s)
    hit = _CACHE.get("capture")
    if hit is not None and hit[0] == key:
        return hit[1]
    cap = emc_scene.load_capture_input(key[0], s.images, s.masks, s.camera_offset, s.frames,
                                       s.fps, s.mask_camera_offset)
    _CACHE["capture"] = (key, cap)
    return cap


def clear_cache():
    """Forget the cached capture (tests; after the files on disk changed in place)."""
    _CACHE.clear()


# --------------------------------------------------------------------------- reasons

def poll_reason(cls, reason: str) -> bool:
    """An operator's poll: True when ``reason`` is empty, else show it as the poll message."""
    if reason:
        cls.poll_message_set(reason)
    return not reason


def capture_reason(scene) -> str:
    """"" when a capture is imported and loadable, else why not."""
    if capture_collection(scene) is None or not scene.emc.capture_path:
        return "Import a capture first"
    if capture_root(scene) is None:
        return f"Collection {scene.emc.collection.name!r} has no capture root: import again"
    try:
        scene_capture(scene)
    except (ValueError, OSError) as e:
        return f"The capture cannot be loaded: {e}"
    return ""


def _frame_reason(scene, frame: int, what: str) -> str:
    cap = scene_capture(scene)
    a, b = cap.frame_range if cap.frame_range is not None else (frame, frame)
    if not a <= frame <= b:
        return f"{what} {frame} is outside the capture's frames {a}-{b}"
    return ""


def _silhouette_method_reason(scene) -> str:
    from ...core.observations import silhouette_method
    from ..properties import silhouette_settings

    try:
        silhouette_method(scene_capture(scene), silhouette_settings(scene.emc))
    except ValueError as e:
        return str(e)
    return ""


def silhouette_reason(context) -> str:
    """Why the silhouette preview can't run ("" when it can)."""
    scene = context.scene
    r = capture_reason(scene)
    if r:
        return r
    if not preview_cameras(context):
        return "Select a capture camera (or make one active)"
    return (_silhouette_method_reason(scene)
            or _frame_reason(scene, scene.frame_current, "Current frame"))


def initial_mesh_reason(context) -> str:
    """Why the initial mesh can't be built ("" when it can)."""
    scene = context.scene
    r = capture_reason(scene)
    if r:
        return r
    i = scene.emc.initial
    if i.source == 'TEMPLATE':
        t = i.template
        if t is None:
            return "Choose a template mesh object"
        if t.type != 'MESH':
            return f"Template {t.name!r} is not a mesh object"
        if t.get(RESULT_PROP):
            return f"Template {t.name!r} is a tracked result: choose your own mesh"
    elif i.source == 'FILE':
        if not i.template_path:
            return "Choose a PLY or OBJ mesh file"
        p = Path(bpy.path.abspath(i.template_path))
        if not p.is_file():
            return f"{p} does not exist"
        if p.suffix.lower() not in (".ply", ".obj"):
            return f"{p.name} is not a PLY or OBJ file"
    return (_silhouette_method_reason(scene)
            or _frame_reason(scene, scene.frame_current, "Current frame"))


def rebuild_reason(context) -> str:
    """Why the result object's mesh can't be re-built in place ("" when it can)."""
    r = initial_mesh_reason(context)
    if r:
        return r
    obj = result_object(context)
    if obj is None:
        return "No initial mesh to re-build yet"
    mine = user_shape_keys(obj)
    if mine:
        return (f"{obj.name!r} has your own shape keys ({', '.join(mine[:3])}); re-building "
                "would lose them: build a new object instead")
    return ""


def track_start(obj, first: int):
    """The frame whose state the tracking of ``first..`` continues from, or None.

    That is ``first`` itself when it is the initial mesh's frame, else ``first - 1`` (which
    must be tracked already).
    """
    base = base_frame(obj)
    if base is None:
        return None
    if first == base:
        return base
    return first - 1 if first - 1 in tracked_frames(obj) and first > base else None


def track_reason(context) -> str:
    """Why the Track stage can't run ("" when it can)."""
    from ..properties import track_frames

    scene = context.scene
    r = capture_reason(scene)
    if r:
        return r
    obj = result_object(context)
    if obj is None:
        return "Build the initial mesh first"
    a, b = track_frames(scene)
    if b < a:
        return f"Last frame {b} is before the first frame {a}"
    base = base_frame(obj)
    if a < base:
        return f"Tracking starts at the initial mesh's frame {base} or later, not {a}"
    r = _frame_reason(scene, b, "Last frame") or _frame_reason(scene, a, "First frame")
    if r:
        return r
    if b == base:
        return f"Frame {b} is the initial mesh: choose a last frame after it"
    if track_start(obj, a) is None:
        done = tracked_frames(obj)
        last = max((f for f in done if f < a), default=base)
        return f"Frame {a - 1} is not tracked yet: start at frame {last + 1} or earlier"
    return _silhouette_method_reason(scene)


def export_result_reason(context, path: str, suffixes, what: str) -> str:
    """Why exporting the result to ``path`` can't run ("" when it can)."""
    objs = result_objects(context.scene)
    if not objs:
        return "Build the initial mesh and track first"
    if not any(len(tracked_frames(o)) > 1 for o in objs):
        return "Track a frame range first (only the initial frame is there)"
    if not path:
        return f"Set the {what} path"
    p = Path(bpy.path.abspath(path))
    if p.suffix.lower() not in suffixes:
        return f"The {what} path must end in {' or '.join(suffixes)}"
    if path.startswith("//") and not bpy.data.filepath:
        return f"Save the .blend first (the {what} path is relative to it) or give an absolute path"
    if not p.parent.is_dir():
        return f"Folder {p.parent} does not exist"
    return ""
