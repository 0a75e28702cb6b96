"""The baked texture on the tracked mesh: a UV map, a packed image and (maybe) a material.

:func:`apply_texture` puts the output of :func:`core.texture.uv_atlas` and
:func:`core.texture.bake_texture` on a mesh object; :func:`texture_object` runs both on the
object's own mesh first. No Blender unwrapper is used: the core atlas gives the same UVs in
the UI, on farm nodes and in tests (``bpy.ops.uv.smart_project`` needs an edit-mode context).

* **UV map** ``"EMC_UV"`` (:data:`UV_NAME`), created or overwritten. The object's mesh must
  be the triangle mesh built from faces ``F`` in order (:func:`.shape_keys.create_mesh_object`:
  polygon ``i`` is face ``i`` and its loops are ``F[i]``'s corners in order), so corner
  ``(i, k)`` of ``uv`` is loop ``3 i + k``. Other UV maps are left alone; ours becomes the
  active one (the one glTF exports as ``TEXCOORD_0`` when it is the only one).
* **Image**: a byte (sRGB) image of the texture's size, reused when one of that name made
  by :func:`apply_texture` exists (re-baking replaces it in place, so materials using it
  follow; a user's image of that name is left alone and the new one is named ``.001``). Rows
  are flipped (Blender's pixel row 0 is the bottom, the core texture's is the top), alpha is
  1. The image is packed into the .blend (PNG), so the file and its exports carry it.
* **Material** ``"EMC_Texture"`` (:data:`MATERIAL_NAME`): Principled BSDF whose Base Color is
  an Image Texture node reading the image through a UV Map node set to ``"EMC_UV"``. It is
  created and assigned only when the object has no material at all. The user's own materials
  are never replaced or edited: if the object has one, only the image (and the UV map) is
  added and the returned message says how to use it. If the object's material is our own
  ``EMC_Texture`` material, its image node is pointed at the new image.

The core texture keeps the images' channel order; pass RGB (``FrameSource.read(rgb=True)``).
"""
from __future__ import annotations

from dataclasses import dataclass

import bpy
import numpy as np

from ..core import texture as core_texture

UV_NAME = "EMC_UV"
MATERIAL_NAME = "EMC_Texture"
#: Custom property marking a material (and image) as made by :func:`apply_texture`.
OWNED_PROP = "emc_texture"


class TextureApplyError(ValueError):
    """The texture cannot be applied (not a mesh, topology does not match the UVs, bad image)."""


@dataclass
class TextureResult:
    """What :func:`apply_texture` did."""

    image: "bpy.types.Image"
    material: "bpy.types.Material | None"   # None when the user's material was kept
    uv_layer: str
    message: str


def mesh_arrays(obj):
    """``(V, F)`` of a triangle mesh object: local vertex coordinates (n, 3) float64 and faces
    (m, 3) int32 in polygon order (loop order). Raises :class:`TextureApplyError` otherwise."""
    if obj is None or obj.type != "MESH":
        raise TextureApplyError(f"{getattr(obj, 'name', obj)!r} is not a mesh object")
    mesh = obj.data
    _check_triangles(obj, len(mesh.polygons))
    V = np.empty(len(mesh.vertices) * 3, dtype=np.float32)
    mesh.vertices.foreach_get("co", V)
    F = np.empty(len(mesh.loops), dtype=np.int32)
    mesh.loops.foreach_get("vertex_index", F)
    return V.reshape(-1, 3).astype(np.float64), F.reshape(-1, 3)


def _check_triangles(obj, m):
    mesh = obj.data
    totals = np.empty(len(mesh.polygons), dtype=np.int32)
    starts = np.empty(len(mesh.polygons), dtype=np.int32)
    mesh.polygons.foreach_get("loop_total", totals)
    mesh.polygons.foreach_get("loop_start", starts)
    if len(mesh.polygons) != m:
        raise TextureApplyError(f"object {obj.name!r}: the UVs are for {m} faces but its mesh has "
                                f"{len(mesh.polygons)} polygons (was the mesh edited?)")
    if np.any(totals != 3) or np.any(starts != 3 * np.arange(m)):
        raise TextureApplyError(f"object {obj.name!r}: the mesh is not the tracked triangle mesh "
                                "(polygons must be triangles whose loops follow the face order)")


def _image(name: str, tex: np.ndarray):
    h, w = tex.shape[:2]
    img = bpy.data.images.get(name)
    if img is not None and not img.get(OWNED_PROP):
        img = None                       # the user's image of that name: never overwritten
    if img is not None and tuple(img.size) != (w, h):
        img.scale(w, h)
    if img is None:
        img = bpy.data.images.new(name, width=w, height=h, alpha=False)
    rgba = np.ones((h, w, 4), dtype=np.float32)
    rgba[:, :, :3] = tex[::-1].astype(np.float32) / 255.0
    img.pixels.foreach_set(rgba.ravel())
    img.update()
    img.pack()
    img[OWNED_PROP] = True
    return img


def _make_material(image, uv_name: str):
    mat = bpy.data.materials.new(MATERIAL_NAME)
    if bpy.app.version < (5, 0, 0):
        mat.use_nodes = True
    mat[OWNED_PROP] = True
    nodes, links = mat.node_tree.nodes, mat.node_tree.links
    bsdf = next((n for n in nodes if n.bl_idname == "ShaderNodeBsdfPrincipled"), None)
    if bsdf is None:
        bsdf = nodes.new("ShaderNodeBsdfPrincipled")
        out = next((n for n in nodes if n.bl_idname == "ShaderNodeOutputMaterial"), None) \
            or nodes.new("ShaderNodeOutputMaterial")
        links.new(bsdf.outputs["BSDF"], out.inputs["Surface"])
    bsdf.inputs["Roughness"].default_value = 0.8
    tex = nodes.new("ShaderNodeTexImage")
    tex.name = tex.label = "EMC Baked Texture"
    tex.image = image
    tex.location = (bsdf.location.x - 320, bsdf.location.y)
    uvn = nodes.new("ShaderNodeUVMap")
    uvn.uv_map = uv_name
    uvn.location = (tex.location.x - 220, tex.location.y)
    links.new(uvn.outputs["UV"], tex.inputs["Vector"])
    links.new(tex.outputs["Color"], bsdf.inputs["Base Color"])
    return mat


def _our_material(obj):
    mats = [s.material for s in obj.material_slots if s.material is not None]
    if len(mats) == 1 and mats[0].get(OWNED_PROP):
        return mats[0]
    return None


def apply_texture(obj, uv, image_array, name: str = "EMC_Texture", uv_name: str = UV_NAME
                  ) -> TextureResult:
    """Write per-corner UVs, a packed image and (only if there is none) a material onto ``obj``.

    Parameters
    ----------
    obj : bpy.types.Object
        The tracked mesh object (triangles in face order, see the module docstring).
    uv : (m, 3, 2) array
        Per-corner UVs (core convention: ``v`` up, as Blender's).
    image_array : (size, size, 3) uint8
        The texture, row 0 at the top, RGB.
    name : str
        Name of the Blender image.
    uv_name : str
        Name of the UV map.

    Returns
    -------
    TextureResult

    Raises
    ------
    TextureApplyError
        Not a mesh, face count or layout not matching ``uv``, or a malformed image.
    """
    if obj is None or obj.type != "MESH":
        raise TextureApplyError(f"{getattr(obj, 'name', obj)!r} is not a mesh object")
    uv = np.asarray(uv, dtype=np.float64)
    if uv.ndim != 3 or uv.shape[1:] != (3, 2):
        raise TextureApplyError(f"uv must be (m, 3, 2) per-corner UVs, got {uv.shape}")
    tex = np.asarray(image_array)
    if tex.ndim != 3 or tex.shape[2] != 3 or tex.dtype != np.uint8:
        raise TextureApplyError(f"image must be (H, W, 3) uint8, got {tex.shape} {tex.dtype}")
    _check_triangles(obj, len(uv))
    mesh = obj.data
    layer = mesh.uv_layers.get(uv_name) or mesh.uv_layers.new(name=uv_name)
    if layer is None:
        raise TextureApplyError(f"object {obj.name!r}: Blender refused a new UV map (8 at most)")
    layer.data.foreach_set("uv", uv.astype(np.float32).ravel())
    mesh.uv_layers.active = layer
    mesh.update()
    image = _image(name, tex)

    ours = _our_material(obj)
    has_any = any(s.material is not None for s in obj.material_slots) or len(mesh.materials) > 0
    if ours is not None:
        node = next((n for n in ours.node_tree.nodes if n.bl_idname == "ShaderNodeTexImage"), None)
        if node is not None:
            node.image = image
        uvn = next((n for n in ours.node_tree.nodes if n.bl_idname == "ShaderNodeUVMap"), None)
        if uvn is not None:
            uvn.uv_map = uv_name
        msg = f"updated material {ours.name!r} with the baked image {image.name!r}"
        return TextureResult(image, ours, uv_name, msg)
    if has_any:
        names = ", ".join(repr(s.material.name) for s in obj.material_slots if s.material) or "(empty slots)"
        msg = (f"object {obj.name!r} already has material {names}; it was left as it is. The baked "
               f"texture is the packed image {image.name!r} on UV map {uv_name!r}: add an Image "
               "Texture node with it (and a UV Map node) to use it")
        return TextureResult(image, None, uv_name, msg)
    mat = _make_material(image, uv_name)
    mesh.materials.append(mat)
    msg = f"created material {mat.name!r} with the baked image {image.name!r}"
    return TextureResult(image, mat, uv_name, msg)


def texture_object(obj, cameras, images, size: int = 1024, margin: int = 2, masks=None,
                   name: str = "EMC_Texture", **bake_options) -> TextureResult:
    """UV-unwrap ``obj``'s mesh with the core atlas, bake a texture from the cameras, apply it.

    ``obj``'s local coordinates must be the cameras' (calibration) coordinates, as for the
    tracked result under the capture root; the mesh's own vertex positions (the first frame's)
    are used, not the current shape-key mix. ``images`` are RGB, one per camera
    (see :func:`core.texture.bake_texture` for them, ``masks`` and ``bake_options``).
    """
    V, F = mesh_arrays(obj)
    uv, _ = core_texture.uv_atlas(V, F, size=size, margin=margin)
    tex, _ = core_texture.bake_texture(V, F, uv, cameras, images, size=size, masks=masks,
                                       **bake_options)
    return apply_texture(obj, uv, tex, name=name)
