"""Export the tracked result through Blender's own exporters: glTF/GLB and Alembic.

glTF (``bpy.ops.export_scene.gltf``)
    Every shape key becomes a morph target of one mesh and the keys' 0-1-0 keyframes become
    the node's ``weights`` animation (one LINEAR sampler, sampled at every frame of the range,
    time = scene frame / fps). Choices:

    * ``export_apply=False``: applying modifiers makes Blender drop the shape keys, i.e. the
      whole animation; modifiers on the result object are therefore *not* in the glTF (bake
      them into the track if they matter).
    * ``export_force_sampling=True`` with ``export_frame_range=True`` over the tracked range
      (the scene's range is set for the call and restored): one weight sample per frame,
      exactly the keyed values; ``export_optimize_animation_size=False`` keeps every sample.
    * ``export_yup=True``: glTF is +Y up, the exporter maps Blender (x, y, z) to (x, z, -y)
      for positions and node transforms alike.
    * Node transform: the object's *world* matrix, i.e. the capture root's transform (which
      makes the rig's up +Z) is kept as the node's TRS rather than baked into the vertices.
      So the model is upright in viewers, the vertex/morph data stay calibration coordinates
      (Y-up converted), and a consumer who wants calibration coordinates back applies
      ``inverse(node matrix)`` after the glTF-to-Blender axis change (see the tests).
    * Only the given objects are exported (``use_selection``; the selection and active object
      are restored afterwards), materials as Blender would, cameras and lights not.

Alembic (``bpy.ops.wm.alembic_export``)
    Alembic stores the *evaluated* mesh per frame (vertex positions), so shape keys -- and,
    unlike glTF, the object's modifiers -- are baked. ``flatten=False`` (default) keeps the
    hierarchy: the capture root is written as a parent transform even though only the result
    object is selected, so the mesh's local coordinates stay calibration coordinates on
    re-import. Blender writes Alembic Y-up and its importer converts back to Z-up.
"""
from __future__ import annotations

import contextlib
from pathlib import Path

import bpy

from . import shape_keys


class ExportError(ValueError):
    """An export cannot run (bad path, nothing to export, exporter failure)."""


def _check_objects(objects, what):
    objects = [o for o in objects if o is not None]
    if not objects:
        raise ExportError(f"{what}: nothing to export (no objects given)")
    layer = bpy.context.view_layer
    layer.update()  # objects linked since the last update are not in layer.objects yet
    for o in objects:
        if layer.objects.get(o.name) != o:
            raise ExportError(f"{what}: object {o.name!r} is not in the view layer "
                              f"{layer.name!r}, so it cannot be selected for export")
    return objects


def _check_path(filepath, suffixes, what):
    p = Path(filepath)
    if p.suffix.lower() not in suffixes:
        raise ExportError(f"{what}: {p} must end in {' or '.join(suffixes)}")
    if not p.parent.is_dir():
        raise ExportError(f"{what}: folder {p.parent} does not exist")
    return p


def tracked_scene_range(objects):
    """(first, last) scene frame over the tracked frames of ``objects``.

    Raises
    ------
    ExportError
        When none of the objects has tracked frames.
    """
    frames = []
    for o in objects:
        off = int(o.get(shape_keys.OFFSET_PROP, 0))
        frames += [f + off for f in shape_keys.tracked_frames(o)]
    if not frames:
        raise ExportError("objects " + ", ".join(repr(o.name) for o in objects)
                          + " have no tracked frames (no emc_frame_* shape keys)")
    return min(frames), max(frames)


@contextlib.contextmanager
def selected_only(objects):
    """Select exactly ``objects`` (first one active); restore selection and active afterwards."""
    layer = bpy.context.view_layer
    before = [o for o in layer.objects if o.select_get()]
    active = layer.objects.active
    try:
        for o in before:
            o.select_set(False)
        for o in objects:
            o.select_set(True)
        layer.objects.active = objects[0]
        yield
    finally:
        for o in objects:
            o.select_set(False)
        for o in before:
            o.select_set(True)
        layer.objects.active = active


@contextlib.contextmanager
def scene_frame_range(scene, start, end):
    """Temporarily set the scene's frame range (and restore it and the current frame)."""
    old = scene.frame_start, scene.frame_end, scene.frame_current
    try:
        scene.frame_start, scene.frame_end = int(start), int(end)
        yield
    finally:
        scene.frame_start, scene.frame_end = old[0], old[1]
        scene.frame_set(old[2])


def _range(objects, frame_start, frame_end, what):
    lo, hi = tracked_scene_range(objects) if frame_start is None or frame_end is None else (None, None)
    start = lo if frame_start is None else int(frame_start)
    end = hi if frame_end is None else int(frame_end)
    if end < start:
        raise ExportError(f"{what}: frame range {start}-{end} is empty")
    return start, end


def export_gltf(filepath, objects, frame_start=None, frame_end=None, morph_normals: bool = True,
                materials: bool = True, extras: bool = False) -> Path:
    """Export ``objects`` with their shape-key animation as glTF 2.0 morph targets.

    Parameters
    ----------
    filepath : str or Path
        ``.glb`` (binary, one file) or ``.gltf`` (JSON + ``.bin`` beside it).
    objects : sequence of bpy.types.Object
        The result object(s) (:func:`shape_keys.write_track`).
    frame_start, frame_end : int, optional
        Scene frame range of the animation; default the tracked frames' range.
    morph_normals : bool
        Also export per-target normals (``export_morph_normal``): correct shading per frame,
        at the price of one more vec3 per vertex and frame in the file.
    materials : bool
        Export materials (``export_materials='EXPORT'``) or none.
    extras : bool
        Export custom properties (the ``emc_*`` ones included) as glTF extras.

    Returns
    -------
    Path
        The written file.
    """
    what = "glTF export"
    p = _check_path(filepath, (".glb", ".gltf"), what)
    objects = _check_objects(objects, what)
    start, end = _range(objects, frame_start, frame_end, what)
    scene = bpy.context.scene
    with selected_only(objects), scene_frame_range(scene, start, end):
        result = bpy.ops.export_scene.gltf(
            filepath=str(p),
            export_format="GLB" if p.suffix.lower() == ".glb" else "GLTF_SEPARATE",
            use_selection=True,
            export_apply=False,
            export_yup=True,
            export_morph=True,
            export_morph_normal=bool(morph_normals),
            export_morph_tangent=False,
            export_morph_animation=True,
            export_animations=True,
            export_animation_mode="ACTIONS",
            export_frame_range=True,
            export_frame_step=1,
            export_force_sampling=True,
            export_optimize_animation_size=False,
            export_anim_slide_to_zero=False,
            export_materials="EXPORT" if materials else "NONE",
            export_cameras=False,
            export_lights=False,
            export_extras=bool(extras),
        )
    if "FINISHED" not in result or not p.exists():
        raise ExportError(f"{what}: Blender's glTF exporter did not write {p} ({result})")
    return p


def export_alembic(filepath, objects, frame_start=None, frame_end=None, flatten: bool = False,
                   evaluation_mode: str = "VIEWPORT") -> Path:
    """Export ``objects``' evaluated meshes per frame to Alembic.

    Parameters
    ----------
    filepath : str or Path
        ``.abc`` file.
    objects : sequence of bpy.types.Object
    frame_start, frame_end : int, optional
        Scene frame range; default the tracked frames' range.
    flatten : bool
        False keeps the parent hierarchy (the capture root's transform stays a parent xform);
        True writes each object with its world transform and no parents.
    evaluation_mode : {"VIEWPORT", "RENDER"}
        Which modifier settings Blender evaluates with.

    Returns
    -------
    Path
    """
    what = "Alembic export"
    p = _check_path(filepath, (".abc",), what)
    objects = _check_objects(objects, what)
    start, end = _range(objects, frame_start, frame_end, what)
    scene = bpy.context.scene
    with selected_only(objects), scene_frame_range(scene, start, end):
        result = bpy.ops.wm.alembic_export(
            filepath=str(p), start=start, end=end, selected=True, flatten=bool(flatten),
            uvs=True, normals=True, orcos=False, vcolors=False, face_sets=False,
            export_hair=False, export_particles=False, export_custom_properties=False,
            evaluation_mode=evaluation_mode, init_scene_frame_range=False,
            as_background_job=False)
    if "FINISHED" not in result or not p.exists():
        raise ExportError(f"{what}: Blender's Alembic exporter did not write {p} ({result})")
    return p
