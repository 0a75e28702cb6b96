"""glTF/GLB and Alembic export of the tracked result, checked by tools that did not write it:
pygltflib decodes the GLB (positions rebuilt from base + weighted morph targets, sampled like a
viewer would), the Khronos glTF Validator validates it, and Blender's Alembic importer reads the
.abc back into a fresh scene."""
import json
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

from _track_scene import deforming_sphere, evaluated_positions, fresh_scene  # noqa: E402
from elastic_mesh_capture.addon import export, shape_keys as sk  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
FRAMES = range(1, 9)
#: Blender (x, y, z) -> glTF (x, z, -y), the exporter's +Y-up conversion.
C = np.array([[1, 0, 0, 0], [0, 0, 1, 0], [0, -1, 0, 0], [0, 0, 0, 1]], float)


@pytest.fixture
def result():
    bpy, scene, root = fresh_scene()
    track = deforming_sphere(FRAMES)
    obj = sk.write_track(None, track, scene.collection, root=root)
    return scene, root, track, obj


# --------------------------------------------------------------------------- glTF decoding

_NP = {5120: np.int8, 5121: np.uint8, 5122: np.int16, 5123: np.uint16, 5125: np.uint32, 5126: np.float32}
_N = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT4": 16}


def _view(g, blob, view_index, offset, count, dtype, n):
    bv = g.bufferViews[view_index]
    item = np.dtype(dtype).itemsize * n
    stride = bv.byteStride or item
    start = (bv.byteOffset or 0) + (offset or 0)
    raw = np.frombuffer(blob, np.uint8, count=stride * (count - 1) + item if count else 0, offset=start)
    if stride == item:
        return raw.view(dtype).reshape(count, n).copy()
    rows = np.lib.stride_tricks.as_strided(raw, (count, item), (stride, 1))
    return rows.copy().view(dtype).reshape(count, n)


def accessor(g, blob, i):
    """Accessor ``i`` as an (count, n) array, sparse accessors resolved."""
    a = g.accessors[i]
    dt, n = _NP[a.componentType], _N[a.type]
    out = (_view(g, blob, a.bufferView, a.byteOffset, a.count, dt, n) if a.bufferView is not None
           else np.zeros((a.count, n), dt))
    if a.sparse is not None and a.sparse.count:
        s = a.sparse
        idx = _view(g, blob, s.indices.bufferView, s.indices.byteOffset, s.count,
                    _NP[s.indices.componentType], 1)[:, 0]
        out[idx] = _view(g, blob, s.values.bufferView, s.values.byteOffset, s.count, dt, n)
    return out


def node_matrix(node):
    if node.matrix:
        return np.array(node.matrix, float).reshape(4, 4).T  # column-major
    x, y, z, w = node.rotation or (0, 0, 0, 1)
    R = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                  [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                  [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
    M = np.eye(4)
    M[:3, :3] = R * np.array(node.scale or (1, 1, 1))
    M[:3, 3] = node.translation or (0, 0, 0)
    return M


def glb_frames(path, times):
    """World positions (in glTF space) of the one animated mesh node at each time in ``times``."""
    import pygltflib

    g = pygltflib.GLTF2().load(str(path))
    blob = g.binary_blob() if str(path).endswith(".glb") else \
        (Path(path).parent / g.buffers[0].uri).read_bytes()
    (ni, node), = [(i, n) for i, n in enumerate(g.nodes) if n.mesh is not None]
    prim, = g.meshes[node.mesh].primitives
    base = accessor(g, blob, prim.attributes.POSITION).astype(np.float64)
    D = np.stack([accessor(g, blob, t["POSITION"]) for t in prim.targets]).astype(np.float64)
    (anim,) = g.animations
    (ch,) = [c for c in anim.channels if c.target.node == ni and c.target.path == "weights"]
    smp = anim.samplers[ch.sampler]
    assert smp.interpolation == "LINEAR"
    t_in = accessor(g, blob, smp.input)[:, 0].astype(np.float64)
    W = accessor(g, blob, smp.output)[:, 0].astype(np.float64).reshape(len(t_in), len(D))
    w = np.stack([np.interp(times, t_in, W[:, k]) for k in range(len(D))], axis=1)  # (T, K)
    P = base[None] + np.einsum("tk,kvc->tvc", w, D)
    N = node_matrix(node)
    return P @ N[:3, :3].T + N[:3, 3], g, w


def test_glb_positions_match_track(result, tmp_path):
    scene, root, track, obj = result
    M = np.array(root.matrix_world)
    path = export.export_gltf(tmp_path / "result.glb", [obj])
    fps = scene.render.fps / scene.render.fps_base
    P, g, w = glb_frames(path, track.frames / fps)
    assert g.meshes[0].extras["targetNames"] == [sk.key_name(f) for f in track.frames]
    np.testing.assert_allclose(w, np.eye(len(track.frames)), atol=1e-6)
    # glTF world -> Blender world -> capture (calibration) coordinates
    T = np.linalg.inv(M) @ np.linalg.inv(C)
    X = P @ T[:3, :3].T + T[:3, 3]
    err = np.abs(X - track.vertices).max()
    print(f"GLB max error {err:.2e} = {err / track.height:.2e} of the height")
    assert err <= 1e-5 * track.height
    # halfway between frames the viewer shows the linear interpolation
    P_mid, _, _ = glb_frames(path, np.array([3.5]) / fps)
    X_mid = P_mid[0] @ T[:3, :3].T + T[:3, 3]
    np.testing.assert_allclose(X_mid, 0.5 * (track.vertices[2] + track.vertices[3]), atol=1e-5 * track.height)


def _validate(path):
    if shutil.which("node") is None:
        pytest.skip("node is not installed: the Khronos glTF Validator runs on Node.js")
    if not (ROOT / ".cache" / "node" / "node_modules" / "gltf-validator").is_dir():
        pytest.skip("gltf-validator is not installed: run `npm install --prefix .cache/node gltf-validator`")
    r = subprocess.run(["node", str(ROOT / "tools" / "validate_gltf.mjs"), str(path)],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode in (0, 1), r.stderr
    report = json.loads(r.stdout)
    return report["issues"]


@pytest.mark.parametrize("suffix", [".glb", ".gltf"])
def test_gltf_validator_has_no_errors(result, tmp_path, suffix):
    scene, root, track, obj = result
    mat = bpy.data.materials.new("Skin")
    obj.data.materials.append(mat)
    path = export.export_gltf(tmp_path / ("result" + suffix), [obj])
    issues = _validate(path)
    print({k: v for k, v in issues.items() if k != "messages"})
    assert issues["numErrors"] == 0, issues["messages"]


def test_gltf_validator_catches_a_broken_file(result, tmp_path):
    """The harness itself can fail: a GLB whose binary chunk is cut short has errors."""
    scene, root, track, obj = result
    path = export.export_gltf(tmp_path / "result.glb", [obj])
    broken = tmp_path / "broken.glb"
    broken.write_bytes(path.read_bytes()[:-200])
    assert _validate(broken)["numErrors"] > 0


def test_export_restores_selection_and_range(result, tmp_path):
    scene, root, track, obj = result
    root.select_set(True)
    obj.select_set(False)
    bpy.context.view_layer.objects.active = root
    scene.frame_start, scene.frame_end = 10, 20
    scene.frame_set(13)
    export.export_gltf(tmp_path / "a.glb", [obj])
    export.export_alembic(tmp_path / "a.abc", [obj])
    assert root.select_get() and not obj.select_get()
    assert bpy.context.view_layer.objects.active == root
    assert (scene.frame_start, scene.frame_end, scene.frame_current) == (10, 20, 13)


def test_export_bad_input(result, tmp_path):
    scene, root, track, obj = result
    with pytest.raises(export.ExportError, match="must end in .glb or .gltf"):
        export.export_gltf(tmp_path / "a.fbx", [obj])
    with pytest.raises(export.ExportError, match="does not exist"):
        export.export_alembic(tmp_path / "nope" / "a.abc", [obj])
    with pytest.raises(export.ExportError, match="no tracked frames"):
        export.export_gltf(tmp_path / "a.glb", [root])
    with pytest.raises(export.ExportError, match="nothing to export"):
        export.export_alembic(tmp_path / "a.abc", [])


@pytest.mark.parametrize("flatten", [False, True])
def test_alembic_reimport_matches_track(result, tmp_path, flatten):
    scene, root, track, obj = result
    M = np.array(root.matrix_world)
    path = export.export_alembic(tmp_path / "result.abc", [obj], flatten=flatten)
    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.ops.wm.alembic_import(filepath=str(path), set_frame_range=True)
    sc = bpy.context.scene
    assert (sc.frame_start, sc.frame_end) == (track.frames[0], track.frames[-1])
    meshes = [o for o in sc.objects if o.type == "MESH"]
    assert len(meshes) == 1
    ob = meshes[0]
    assert (ob.parent is None) == flatten
    err_world = err_local = 0.0
    for f, V in zip(track.frames, track.vertices):
        W = evaluated_positions(bpy, ob, int(f), space="world")
        err_world = max(err_world, np.abs(W - (V @ M[:3, :3].T + M[:3, 3])).max())
        if not flatten:  # the capture root came back as the parent: local = calibration coords
            err_local = max(err_local, np.abs(evaluated_positions(bpy, ob, int(f)) - V).max())
    print(f"Alembic (flatten={flatten}) max error world {err_world:.2e}, local {err_local:.2e}")
    assert err_world <= 1e-5 * track.height
    assert err_local <= 1e-5 * track.height
