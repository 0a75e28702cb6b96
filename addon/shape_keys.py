"""The tracked result in the scene: one mesh object, one shape key per frame, keyframed.

Layout
------
* One mesh object of constant topology, parented to the capture root with an identity
  ``matrix_parent_inverse`` and an identity ``matrix_basis``, so its local coordinates *are*
  calibration coordinates (see :mod:`.cameras`).
* The mesh itself (and the Basis shape key) is the first written frame's positions.
* Frame ``f`` is the shape key ``"emc_frame_%04d" % f`` (:data:`PREFIX` is reserved: keys
  without it -- the user's own -- are never read, changed or removed). Each key holds the
  frame's *absolute* positions, relative to the Basis, so at weight 1 the mesh is that frame.
* Key ``f``'s value is keyframed 0 at ``f - 1``, 1 at ``f`` and 0 at ``f + 1``, all LINEAR
  with constant extrapolation (0 outside). At an integer frame exactly one of our keys is 1;
  between ``f`` and ``f + 1`` the two weights are ``1 - s`` and ``s``, so playback
  interpolates positions linearly. A frame that was never tracked shows the Basis (weights of
  both neighbours are 0 there): gaps are visible, not papered over.
* Re-writing frame ``f`` overwrites key ``f``'s coordinates and replaces the keyframes of its
  own F-curve only, so writing a range twice gives the same keys (idempotent) and leaves the
  other frames alone. Modifiers and materials are never touched.

Animation data lives on ``mesh.shape_keys.animation_data``. Blender 4.4+ stores F-curves in a
slotted action's channelbag (``action.layers[0].strips[0].channelbag(slot)``); 4.2/4.3 in
``action.fcurves``. :func:`_fcurves` branches on ``bpy.app.version``. The tests run on Blender
5.0.1, so only the slotted path is exercised by them.

Undo. These functions change ID data only; they are undoable when called from an operator
with ``bl_options = {'REGISTER', 'UNDO'}`` (Blender pushes the memfile undo step after the
operator). Background Blender has no window, so ``bpy.ops.ed.undo`` cannot run there
(its poll fails) and undo is not tested headless.
"""
from __future__ import annotations

import json

import bpy
import numpy as np
from mathutils import Matrix

PREFIX = "emc_frame_"
#: Custom property on the object holding the per-frame diagnostics (a JSON string).
DIAGNOSTICS_PROP = "emc_diagnostics"
#: Custom property marking the object as a tracked result.
RESULT_PROP = "emc_track"
#: Custom property: scene frame = capture frame + this (set by :func:`write_frame`).
OFFSET_PROP = "emc_frame_offset"
ACTION_SUFFIX = "_emc_track"
_SLOTTED = bpy.app.version >= (4, 4, 0)


class TrackWriteError(ValueError):
    """The track cannot be written onto the given object (topology, shape, frame)."""


def key_name(frame: int) -> str:
    """Name of the shape key holding ``frame`` (``emc_frame_0007``)."""
    return f"{PREFIX}{int(frame):04d}"


def frame_of_key(name: str):
    """Frame number of one of our key names, or None for any other name."""
    if not name.startswith(PREFIX):
        return None
    try:
        return int(name[len(PREFIX):])
    except ValueError:
        return None


def tracked_frames(obj) -> list[int]:
    """Sorted frame numbers that have a shape key on ``obj``."""
    key = obj.data.shape_keys if obj is not None and obj.type == "MESH" else None
    if key is None:
        return []
    return sorted(f for f in (frame_of_key(kb.name) for kb in key.key_blocks) if f is not None)


# --------------------------------------------------------------------------- mesh creation

def create_mesh_object(name: str, faces, vertices, collection, root=None):
    """A new triangle-mesh object from ``faces`` (m, 3) and ``vertices`` (n, 3), vectorised.

    Parented to ``root`` (identity ``matrix_parent_inverse``) if given, so the vertices are in
    the root's (calibration) coordinates.
    """
    F = np.ascontiguousarray(faces, dtype=np.int32)
    V = np.ascontiguousarray(vertices, dtype=np.float32)
    if F.ndim != 2 or F.shape[1] != 3:
        raise TrackWriteError(f"faces must be (m, 3), got {F.shape}")
    if V.ndim != 2 or V.shape[1] != 3:
        raise TrackWriteError(f"vertices must be (n, 3), got {V.shape}")
    if F.size and (F.min() < 0 or F.max() >= len(V)):
        raise TrackWriteError(f"faces index vertices outside 0..{len(V) - 1}")
    mesh = bpy.data.meshes.new(name)
    mesh.vertices.add(len(V))
    mesh.vertices.foreach_set("co", V.ravel())
    mesh.loops.add(F.size)
    mesh.loops.foreach_set("vertex_index", F.ravel())
    mesh.polygons.add(len(F))
    mesh.polygons.foreach_set("loop_start", np.arange(0, F.size, 3, dtype=np.int32))
    mesh.update(calc_edges=True)
    mesh.validate(clean_customdata=False)
    obj = bpy.data.objects.new(name, mesh)
    collection.objects.link(obj)
    if root is not None:
        obj.parent = root
        obj.matrix_parent_inverse = Matrix.Identity(4)
    obj.matrix_basis = Matrix.Identity(4)
    obj[RESULT_PROP] = True
    return obj


# --------------------------------------------------------------------------- animation data

def _shape_key_anim(obj, create=True):
    """(AnimData, action, fcurves collection) of ``obj``'s shape-key datablock."""
    key = obj.data.shape_keys
    ad = key.animation_data
    if ad is None:
        if not create:
            return None, None, None
        ad = key.animation_data_create()
    action = ad.action
    if action is None:
        if not create:
            return ad, None, None
        action = bpy.data.actions.new(obj.name + ACTION_SUFFIX)
        ad.action = action
    return ad, action, _fcurves(ad, action, create)


def _fcurves(ad, action, create=True):
    """The F-curve collection the shape-key animation uses (slotted on 4.4+)."""
    if not _SLOTTED:
        return action.fcurves
    from bpy_extras import anim_utils

    slot = ad.action_slot
    if slot is None:
        slot = next((s for s in action.slots if s.target_id_type == "KEY"), None)
        if slot is None:
            if not create:
                return None
            slot = action.slots.new(id_type="KEY", name=ad.id_data.name)
        ad.action_slot = slot
    if create:
        return anim_utils.action_ensure_channelbag_for_slot(action, slot).fcurves
    bag = anim_utils.action_get_channelbag_for_slot(action, slot)
    return None if bag is None else bag.fcurves


def _key_fcurve(fcurves, name):
    path = f'key_blocks["{name}"].value'
    return fcurves.find(path), path


def _set_keys(fcurves, name, frame, scene_frame):
    """Replace key ``name``'s F-curve with 0, 1, 0 at ``scene_frame - 1, +0, +1`` (LINEAR)."""
    fc, path = _key_fcurve(fcurves, name)
    if fc is not None and not hasattr(fc.keyframe_points, "clear"):  # no clear() on old builds
        fcurves.remove(fc)
        fc = None
    if fc is None:
        fc = fcurves.new(path)
    else:
        fc.keyframe_points.clear()
    pts = fc.keyframe_points
    pts.add(3)
    f = float(scene_frame)
    pts.foreach_set("co", [f - 1.0, 0.0, f, 1.0, f + 1.0, 0.0])
    pts.foreach_set("interpolation", [_LINEAR] * 3)
    fc.extrapolation = "CONSTANT"
    fc.update()
    return fc


_LINEAR = bpy.types.Keyframe.bl_rna.properties["interpolation"].enum_items["LINEAR"].value


# --------------------------------------------------------------------------- writing

def _check_vertices(obj, V, frame):
    V = np.asarray(V)
    n = len(obj.data.vertices)
    if V.shape != (n, 3):
        raise TrackWriteError(f"frame {frame}: vertices have shape {V.shape}, object "
                              f"{obj.name!r} has {n} vertices (topology must stay constant)")
    if not np.isfinite(V).all():
        raise TrackWriteError(f"frame {frame}: vertices contain NaN or infinite values")
    return np.ascontiguousarray(V, dtype=np.float32)


def write_frame(obj, frame: int, V, frame_offset: int = 0):
    """Write one frame's positions as its shape key and keyframe it (idempotent).

    Parameters
    ----------
    obj : bpy.types.Object
        The result mesh object (see :func:`write_track`); its vertex count must equal ``len(V)``.
    frame : int
        Capture frame number; the key is named :func:`key_name` ``(frame)``.
    V : (n, 3) array_like
        Positions in the object's local (calibration) coordinates.
    frame_offset : int
        Scene frame = ``frame + frame_offset``.

    Returns
    -------
    bpy.types.ShapeKey
        The frame's key block.
    """
    if obj is None or obj.type != "MESH":
        raise TrackWriteError(f"frame {frame}: target {getattr(obj, 'name', obj)!r} is not a mesh object")
    Vf = _check_vertices(obj, V, frame)
    if obj.data.shape_keys is None:
        obj.shape_key_add(name="Basis", from_mix=False)
    name = key_name(frame)
    kb = obj.data.shape_keys.key_blocks.get(name)
    if kb is None:
        kb = obj.shape_key_add(name=name, from_mix=False)
    kb.relative_key = obj.data.shape_keys.reference_key
    kb.slider_min, kb.slider_max = 0.0, 1.0
    kb.data.foreach_set("co", Vf.ravel())
    kb.value = 0.0
    _, _, fcurves = _shape_key_anim(obj)
    obj[OFFSET_PROP] = int(frame_offset)
    _set_keys(fcurves, name, frame, int(frame) + int(frame_offset))
    obj.data.update()
    return kb


def write_track(obj, track, collection, root=None, frames=None, name: str = "EMC Track",
                frame_offset: int = 0):
    """Write a track (all frames or a subset) as shape keys on one mesh object.

    Parameters
    ----------
    obj : bpy.types.Object or None
        The result object to write onto; None creates one from ``track.faces`` and the first
        frame's positions, linked to ``collection`` and parented to ``root``.
    track : Track-like
        ``.faces`` (m, 3) int, ``.vertices`` (T, n, 3) float, ``.frames`` (T,) int
        (:func:`core.track_io.load_track`).
    collection : bpy.types.Collection
        Where a new object is linked.
    root : bpy.types.Object, optional
        Capture root to parent a new object to.
    frames : iterable of int, optional
        Which of ``track.frames`` to write (default all). Only these frames' keys and
        keyframes are replaced.
    name : str
        Name of a new object.
    frame_offset : int
        Scene frame = capture frame + ``frame_offset``.

    Returns
    -------
    bpy.types.Object
    """
    Vt = np.asarray(track.vertices)
    tf = np.asarray(track.frames).astype(np.int64)
    if Vt.ndim != 3 or Vt.shape[2] != 3 or len(Vt) != len(tf):
        raise TrackWriteError(f"track vertices must be (T, n, 3) with T = len(frames) = {len(tf)}, "
                              f"got {Vt.shape}")
    if frames is None:
        idx = np.arange(len(tf))
    else:
        want = np.unique(np.asarray(list(frames), dtype=np.int64))
        missing = np.setdiff1d(want, tf)
        if missing.size:
            raise TrackWriteError(f"frames {missing.tolist()} are not in the track "
                                  f"(it has frames {tf.min()}..{tf.max()})")
        idx = np.flatnonzero(np.isin(tf, want))
    if obj is None:
        obj = create_mesh_object(name, track.faces, Vt[idx[0]] if len(idx) else Vt[0],
                                 collection, root)
    elif obj.type == "MESH" and len(obj.data.polygons) != len(track.faces):
        raise TrackWriteError(f"object {obj.name!r} has {len(obj.data.polygons)} faces, the "
                              f"track has {len(track.faces)} (topology must stay constant)")
    for i in idx:
        write_frame(obj, int(tf[i]), Vt[i], frame_offset)
    return obj


def remove_frames(obj, frames):
    """Delete our keys (and their F-curves) for ``frames``; other keys are untouched."""
    key = obj.data.shape_keys
    if key is None:
        return
    _, _, fcurves = _shape_key_anim(obj, create=False)
    for f in frames:
        kb = key.key_blocks.get(key_name(f))
        if kb is None:
            continue
        if fcurves is not None:
            fc, _ = _key_fcurve(fcurves, kb.name)
            if fc is not None:
                fcurves.remove(fc)
        obj.shape_key_remove(kb)


def read_frame(obj, frame) -> np.ndarray:
    """The stored positions (n, 3) float64 of ``frame``'s key."""
    kb = obj.data.shape_keys.key_blocks.get(key_name(frame)) if obj.data.shape_keys else None
    if kb is None:
        raise KeyError(f"object {obj.name!r} has no shape key for frame {frame}")
    out = np.empty(len(kb.data) * 3, dtype=np.float32)
    kb.data.foreach_get("co", out)
    return out.reshape(-1, 3).astype(np.float64)


# --------------------------------------------------------------------------- diagnostics

def store_diagnostics(obj, diagnostics):
    """Merge per-frame diagnostics into ``obj["emc_diagnostics"]`` (a JSON string).

    Parameters
    ----------
    obj : bpy.types.Object
    diagnostics : dict
        ``{frame: {"iou": {camera: float}, "iterations": int, ...}}``; values must be JSON
        serialisable (numpy scalars are converted). Frames given replace the stored ones.

    Notes
    -----
    A JSON string rather than a nested IDProperty: camera names are arbitrary strings and the
    record may grow fields; one string is saved in the .blend as is and parsed in one call.
    """
    data = load_diagnostics(obj)
    for f, d in diagnostics.items():
        data[int(f)] = _plain(d)
    obj[DIAGNOSTICS_PROP] = json.dumps({str(k): data[k] for k in sorted(data)}, sort_keys=True)


def load_diagnostics(obj) -> dict:
    """``{frame: dict}`` stored by :func:`store_diagnostics` (empty when none)."""
    raw = obj.get(DIAGNOSTICS_PROP)
    if not raw:
        return {}
    try:
        return {int(k): v for k, v in json.loads(raw).items()}
    except (ValueError, AttributeError) as ex:
        raise ValueError(f"object {obj.name!r}: {DIAGNOSTICS_PROP} is not valid JSON ({ex})") from ex


def _plain(x):
    if isinstance(x, dict):
        return {str(k): _plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple, np.ndarray)):
        return [_plain(v) for v in x]
    if isinstance(x, np.generic):
        return x.item()
    return x
