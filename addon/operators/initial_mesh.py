"""``emc.build_initial_mesh``: the mesh tracking starts from, at the current frame.

Runs :func:`core.tracker.initial_state` synchronously (seconds: the visual hull carved,
remeshed and deformed by F_e, F_s, F_i; or a template fitted the same way), then gives the
mesh UVs and a texture baked from the cameras (:func:`core.texture.uv_atlas`,
:func:`core.texture.bake_texture`, applied by :func:`addon.texture.apply_texture`: UV map
``EMC_UV``, a packed image, and the ``EMC_Texture`` material only when the object has no
material yet). The bake uses the frame's images and silhouettes as the tracker sees them.

Never overwrites user data:

* By default it creates a **new** object (parented to the capture root, so its local
  coordinates are calibration coordinates) every time.
* With ``rebuild=True`` (the sidebar's "Re-build" button, offered only when one of *our*
  result objects exists) it replaces that object's mesh datablock: the old mesh is removed
  only when nothing else uses it, the object's modifiers stay, and the old mesh's material
  slots are carried over. It refuses when the object carries shape keys of the user's own
  (they would not survive a change of topology). A template object chosen by the user is only
  read (its evaluated mesh), never modified.

The initial mesh is also written as the shape key of its frame, and its diagnostics (the
silhouette IoU per camera, iterations) are stored on the object, so the Track stage's list and
the exports see it as the first tracked frame.
"""
from __future__ import annotations

import time

import bpy
import numpy as np
from bpy.props import BoolProperty

from .. import shape_keys
from . import stages


def template_from_object(obj, root, depsgraph=None):
    """A mesh object's evaluated shape as ``(V, F)`` in the capture root's coordinates.

    Polygons are triangulated (``loop_triangles``); the object is not modified.
    """
    depsgraph = depsgraph or bpy.context.evaluated_depsgraph_get()
    ev = obj.evaluated_get(depsgraph)
    me = ev.to_mesh()
    try:
        me.calc_loop_triangles()
        n, m = len(me.vertices), len(me.loop_triangles)
        co = np.empty(n * 3, np.float32)
        me.vertices.foreach_get("co", co)
        tri = np.empty(m * 3, np.int32)
        me.loop_triangles.foreach_get("vertices", tri)
    finally:
        ev.to_mesh_clear()
    M = np.array(ev.matrix_world)
    if root is not None:
        M = np.array(root.matrix_world.inverted()) @ M
    V = co.reshape(-1, 3).astype(np.float64) @ M[:3, :3].T + M[:3, 3]
    return V, tri.reshape(-1, 3)


def _template(context):
    """(V, F) of the chosen template, or None for the visual hull."""
    i = context.scene.emc.initial
    if i.source == 'TEMPLATE':
        return template_from_object(i.template, stages.capture_root(context.scene))
    if i.source == 'FILE':
        from ...core.mesh_io import read_mesh

        return read_mesh(bpy.path.abspath(i.template_path))
    return None


def build_initial(context, frame_number: int):
    """Core's initial mesh and texture for ``frame_number`` (no Blender data changed).

    Returns
    -------
    dict
        ``V`` (n, 3), ``F`` (m, 3), ``diagnostics``, ``uv`` (m, 3, 2) or None, ``texture``
        (size, size, 3) uint8 RGB or None, ``warnings`` list, ``seconds``.
    """
    from ...core.observations import FrameLoader
    from ...core.tracker import initial_state
    from ..properties import silhouette_settings, tracker_settings

    t0 = time.perf_counter()
    scene = context.scene
    cap = stages.scene_capture(scene)
    loader = FrameLoader(cap, silhouette_settings(scene.emc))
    frame = loader.frame(frame_number)
    settings = tracker_settings(scene.emc, stages.capture_root(scene))
    V, F, diag = initial_state(frame, settings, _template(context))
    out = {"V": V, "F": F, "diagnostics": diag, "uv": None, "texture": None,
           "warnings": list(loader.warnings)}
    size = int(scene.emc.initial.texture_size)
    if size > 0:
        from ...core.texture import bake_texture, uv_atlas

        uv, _charts = uv_atlas(V, F, size=size)
        tex, _coverage = bake_texture(V, F, uv, [v.camera for v in frame.views],
                                      [v.image for v in frame.views], size=size,
                                      masks=[v.mask for v in frame.views])
        out["uv"], out["texture"] = uv, tex
    out["seconds"] = time.perf_counter() - t0
    return out


def _apply_texture(obj, uv, texture, name):
    """Put the baked texture on ``obj`` (:func:`addon.texture.apply_texture`).

    Returns ``(info, warning)`` messages; a texture that cannot be applied is a warning (the
    mesh is kept, untextured), not a failure of the whole build.
    """
    from ..texture import apply_texture

    try:
        res = apply_texture(obj, uv, texture, name=name)
    except ValueError as e:
        return "", f"texture not applied: {e}"
    return (res.message, "") if res.material is not None else ("", res.message)


def _replace_mesh(obj, F, V):
    """Give our object ``obj`` a new mesh (F, V); keep its modifiers and material slots."""
    scratch = shape_keys.create_mesh_object(obj.data.name, F, V, bpy.context.scene.collection)
    new, old = scratch.data, obj.data
    bpy.data.objects.remove(scratch)
    for mat in old.materials:
        new.materials.append(mat)
    obj.data = new
    if old.users == 0:
        bpy.data.meshes.remove(old)
    for prop in (shape_keys.DIAGNOSTICS_PROP, shape_keys.OFFSET_PROP):
        obj.pop(prop, None)
    return obj


class EMC_OT_build_initial_mesh(bpy.types.Operator):
    """Build the mesh tracking starts from at the current frame (visual hull, template object or mesh file, fitted to the images), with UVs and a texture baked from the cameras"""

    bl_idname = "emc.build_initial_mesh"
    bl_label = "Build Initial Mesh"
    bl_options = {'REGISTER', 'UNDO'}

    rebuild: BoolProperty(
        name="Re-build", default=False,
        description="Replace the mesh of the existing result object (ours) instead of creating "
                    "a new object; its tracked frames are discarded")

    @classmethod
    def poll(cls, context):
        return stages.poll_reason(cls, stages.capture_reason(context.scene))

    def execute(self, context):
        r = stages.rebuild_reason(context) if self.rebuild else stages.initial_mesh_reason(context)
        if r:
            self.report({'ERROR'}, r)
            return {'CANCELLED'}
        scene = context.scene
        f = int(scene.frame_current)
        try:
            res = build_initial(context, f)
        except (ValueError, OSError, RuntimeError) as e:
            self.report({'ERROR'}, f"Initial mesh at frame {f} failed: {e}")
            return {'CANCELLED'}
        V, F, diag = res["V"], res["F"], res["diagnostics"]
        cap_name = stages.capture_collection(scene).name
        if self.rebuild:
            obj = _replace_mesh(stages.result_object(context), F, V)
        else:
            obj = shape_keys.create_mesh_object(f"{cap_name} Mesh", F, V,
                                                stages.capture_collection(scene),
                                                stages.capture_root(scene))
        obj[stages.INITIAL_FRAME_PROP] = f
        obj[stages.INITIAL_SOURCE_PROP] = diag.get("source", "")
        warnings = list(res["warnings"])
        if res["texture"] is not None:
            info, w = _apply_texture(obj, res["uv"], res["texture"], f"{obj.name} Texture")
            if info:
                print(f"emc.build_initial_mesh: {info}")
            if w:
                warnings.append(w)
        shape_keys.write_frame(obj, f, V)
        shape_keys.store_diagnostics(obj, {f: diag})
        for w in warnings:
            print(f"emc.build_initial_mesh: warning: {w}")
        for o in context.selected_objects:
            o.select_set(False)
        obj.select_set(True)
        context.view_layer.objects.active = obj
        iou = diag.get("silhouette_iou") or {}
        msg = (f"{'Re-built' if self.rebuild else 'Built'} {obj.name!r}: {len(V)} vertices at "
               f"frame {f} in {res['seconds']:.1f} s"
               + (f", silhouette IoU >= {min(iou.values()):.3f}" if iou else ""))
        if warnings:
            self.report({'WARNING'}, "; ".join(warnings[:2]))
        self.report({'INFO'}, msg)
        return {'FINISHED'}


classes = (EMC_OT_build_initial_mesh,)


register, unregister = bpy.utils.register_classes_factory(classes)
