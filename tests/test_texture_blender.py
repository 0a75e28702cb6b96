"""addon.texture headless: UVs, packed image and material on the tracked mesh; the GLB that
Blender's exporter writes carries the texture (decoded here by hand: GLB header, JSON chunk,
BIN chunk), and the user's own materials are never replaced."""
import json
import struct

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

from elastic_mesh_capture.addon import shape_keys  # noqa: E402
from elastic_mesh_capture.addon import texture as AT  # noqa: E402
from elastic_mesh_capture.core import texture as T  # noqa: E402
from elastic_mesh_capture.core.mesh import icosphere  # noqa: E402


@pytest.fixture
def textured_input():
    bpy.ops.wm.read_homefile(use_empty=True)
    V, F = icosphere(2)
    uv, _ = T.uv_atlas(V, F, size=64, margin=1)
    rng = np.random.default_rng(0)
    tex = rng.integers(0, 256, (64, 64, 3), dtype=np.uint8)
    obj = shape_keys.create_mesh_object("emc_result", F, V, bpy.context.scene.collection)
    return obj, V, F, uv, tex


def _blender_uv(obj, name=AT.UV_NAME):
    layer = obj.data.uv_layers[name]
    a = np.empty(len(layer.data) * 2, dtype=np.float32)
    layer.data.foreach_get("uv", a)
    return a.reshape(-1, 3, 2)


def _read_glb(path):
    data = path.read_bytes()
    magic, version, length = struct.unpack_from("<4sII", data, 0)
    assert magic == b"glTF" and version == 2 and length == len(data)
    n, kind = struct.unpack_from("<I4s", data, 12)
    assert kind == b"JSON"
    doc = json.loads(data[20:20 + n])
    off = 20 + n
    bn, bkind = struct.unpack_from("<I4s", data, off)
    assert bkind == b"BIN\x00"
    return doc, data[off + 8:off + 8 + bn]


def _accessor(doc, binary, index):
    acc = doc["accessors"][index]
    view = doc["bufferViews"][acc["bufferView"]]
    assert acc["componentType"] == 5126                      # FLOAT
    ncomp = {"VEC2": 2, "VEC3": 3}[acc["type"]]
    start = view.get("byteOffset", 0) + acc.get("byteOffset", 0)
    stride = view.get("byteStride", 4 * ncomp)
    raw = np.frombuffer(binary, dtype=np.uint8, count=stride * (acc["count"] - 1) + 4 * ncomp,
                        offset=start)
    rows = np.lib.stride_tricks.as_strided(raw, (acc["count"], 4 * ncomp), (stride, 1))
    return np.ascontiguousarray(rows).view(np.float32).reshape(acc["count"], ncomp)


def test_apply_texture_and_glb_export(textured_input, tmp_path):
    import cv2
    from scipy.spatial import cKDTree

    obj, V, F, uv, tex = textured_input
    res = AT.apply_texture(obj, uv, tex, name="baked")
    assert res.material is not None and res.material.name == AT.MATERIAL_NAME
    assert [s.material for s in obj.material_slots] == [res.material]
    # UVs in Blender are the given ones, corner by corner
    np.testing.assert_allclose(_blender_uv(obj), uv, atol=1e-6)
    assert obj.data.uv_layers.active.name == AT.UV_NAME
    # the image holds the texture flipped (Blender row 0 = bottom) and is packed
    img = bpy.data.images["baked"]
    assert img.packed_file is not None and tuple(img.size) == (64, 64)
    px = np.empty(64 * 64 * 4, dtype=np.float32)
    img.pixels.foreach_get(px)
    np.testing.assert_allclose(px.reshape(64, 64, 4)[::-1, :, :3] * 255, tex, atol=0.51)
    # the material samples that image through the EMC_UV map into Base Color
    nodes = res.material.node_tree.nodes
    tnode = next(n for n in nodes if n.bl_idname == "ShaderNodeTexImage")
    assert tnode.image == img
    bsdf = next(n for n in nodes if n.bl_idname == "ShaderNodeBsdfPrincipled")
    assert bsdf.inputs["Base Color"].links[0].from_node == tnode
    assert tnode.inputs["Vector"].links[0].from_node.uv_map == AT.UV_NAME

    out = tmp_path / "textured.glb"
    bpy.ops.object.select_all(action="DESELECT")
    obj.select_set(True)
    bpy.context.view_layer.objects.active = obj
    r = bpy.ops.export_scene.gltf(filepath=str(out), export_format="GLB", use_selection=True,
                                  export_yup=True, export_apply=False, export_animations=False)
    assert "FINISHED" in r
    doc, binary = _read_glb(out)
    assert len(doc["textures"]) == 1 and len(doc["images"]) == 1
    mat = doc["materials"][0]
    assert mat["pbrMetallicRoughness"]["baseColorTexture"]["index"] == 0
    prim = doc["meshes"][0]["primitives"][0]
    assert "TEXCOORD_0" in prim["attributes"]
    # the embedded PNG is the texture, row 0 at the top, as glTF images are
    iv = doc["bufferViews"][doc["images"][0]["bufferView"]]
    png = np.frombuffer(binary, np.uint8, iv["byteLength"], iv.get("byteOffset", 0))
    decoded = cv2.imdecode(png, cv2.IMREAD_COLOR)[:, :, ::-1]
    np.testing.assert_array_equal(decoded, tex)
    # every exported vertex (position, uv) is one of our corners: glTF v = 1 - Blender v,
    # positions Y-up (x, z, -y)
    pos = _accessor(doc, binary, prim["attributes"]["POSITION"])
    tc = _accessor(doc, binary, prim["attributes"]["TEXCOORD_0"])
    ours = np.hstack([V[F].reshape(-1, 3), uv.reshape(-1, 2)])
    theirs = np.hstack([np.stack([pos[:, 0], -pos[:, 2], pos[:, 1]], 1),
                        np.stack([tc[:, 0], 1 - tc[:, 1]], 1)])
    d, _ = cKDTree(ours).query(theirs)
    assert d.max() < 1e-5
    assert len(pos) >= len(V)
    # the packed image survives a save and reload of the .blend
    blend = tmp_path / "textured.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(blend))
    bpy.ops.wm.open_mainfile(filepath=str(blend))
    img = bpy.data.images["baked"]
    assert img.packed_file is not None
    px = np.empty(64 * 64 * 4, dtype=np.float32)
    img.pixels.foreach_get(px)
    np.testing.assert_allclose(px.reshape(64, 64, 4)[::-1, :, :3] * 255, tex, atol=0.51)
    np.testing.assert_allclose(_blender_uv(bpy.data.objects["emc_result"]), uv, atol=1e-6)


def test_user_material_is_kept(textured_input):
    obj, V, F, uv, tex = textured_input
    mine = bpy.data.materials.new("Skin")
    obj.data.materials.append(mine)
    n_mat = len(bpy.data.materials)
    res = AT.apply_texture(obj, uv, tex, name="baked")
    assert res.material is None
    assert [s.material for s in obj.material_slots] == [mine]
    assert len(bpy.data.materials) == n_mat
    assert "'Skin'" in res.message and "baked" in res.message
    assert res.image.packed_file is not None
    np.testing.assert_allclose(_blender_uv(obj), uv, atol=1e-6)


def test_reapply_reuses_our_material_and_image(textured_input):
    obj, V, F, uv, tex = textured_input
    first = AT.apply_texture(obj, uv, tex, name="baked")
    n_img, n_mat = len(bpy.data.images), len(bpy.data.materials)
    uv2 = uv * 0.5
    tex2 = 255 - tex
    second = AT.apply_texture(obj, uv2, tex2, name="baked")
    assert second.material == first.material and second.image == first.image
    assert (len(bpy.data.images), len(bpy.data.materials)) == (n_img, n_mat)
    assert len(obj.data.uv_layers) == 1
    np.testing.assert_allclose(_blender_uv(obj), uv2, atol=1e-6)
    px = np.empty(64 * 64 * 4, dtype=np.float32)
    second.image.pixels.foreach_get(px)
    np.testing.assert_allclose(px.reshape(64, 64, 4)[::-1, :, :3] * 255, tex2, atol=0.51)
    # a user's image that happens to have our name is not overwritten
    bpy.data.images["baked"][AT.OWNED_PROP] = False
    third = AT.apply_texture(obj, uv, tex, name="baked")
    assert third.image != first.image


def test_texture_object_bakes_from_cameras(textured_input):
    """texture_object reads the mesh back from Blender, unwraps, bakes and applies."""
    from _sphere_scene import render_sphere, ring_cameras

    obj, V, F, uv, tex = textured_input
    cams = ring_cameras(6, width=120, height=90)
    images = [(render_sphere(c)[0] * 255).round().astype(np.uint8) for c in cams]
    res = AT.texture_object(obj, cams, images, size=128)
    assert res.material is not None and tuple(res.image.size) == (128, 128)
    got = _blender_uv(obj)
    assert (T.uv_face_areas(got) > 0).all()


def test_bad_input(textured_input):
    obj, V, F, uv, tex = textured_input
    with pytest.raises(AT.TextureApplyError, match="UVs are for 319 faces"):
        AT.apply_texture(obj, uv[:-1], tex)
    with pytest.raises(AT.TextureApplyError, match="uint8"):
        AT.apply_texture(obj, uv, tex.astype(float))
    cam = bpy.data.objects.new("cam", bpy.data.cameras.new("cam"))
    with pytest.raises(AT.TextureApplyError, match="not a mesh"):
        AT.apply_texture(cam, uv, tex)
