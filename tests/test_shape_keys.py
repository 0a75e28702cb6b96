"""The tracked result as shape keys: one key per frame, keyframed 0-1-0, evaluated mesh equals the
track, idempotent re-writes, the user's own keys/modifiers/materials untouched, diagnostics."""
import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

from _track_scene import deforming_sphere, evaluated_positions, fresh_scene  # noqa: E402
from elastic_mesh_capture.addon import shape_keys as sk  # noqa: E402


def _fcurves(obj):
    ad = obj.data.shape_keys.animation_data
    from bpy_extras import anim_utils
    return anim_utils.action_get_channelbag_for_slot(ad.action, ad.action_slot).fcurves


def _our_keys(obj):
    return [kb.name for kb in obj.data.shape_keys.key_blocks if kb.name.startswith(sk.PREFIX)]


@pytest.fixture
def scene_track():
    bpy, scene, root = fresh_scene()
    track = deforming_sphere(range(1, 8))
    obj = sk.write_track(None, track, scene.collection, root=root)
    return scene, root, track, obj


def test_one_key_per_frame_and_keyframes(scene_track):
    scene, root, track, obj = scene_track
    assert obj.parent == root and np.allclose(np.array(obj.matrix_parent_inverse), np.eye(4))
    assert _our_keys(obj) == [sk.key_name(f) for f in track.frames]
    assert sk.tracked_frames(obj) == list(track.frames)
    # mesh base = first frame
    co = np.empty(len(obj.data.vertices) * 3, np.float32)
    obj.data.vertices.foreach_get("co", co)
    np.testing.assert_array_equal(co.reshape(-1, 3), track.vertices[0])
    fcs = _fcurves(obj)
    assert len(fcs) == len(track.frames)
    for f in track.frames:
        fc = fcs.find(f'key_blocks["{sk.key_name(f)}"].value')
        assert fc is not None
        co = [tuple(k.co) for k in fc.keyframe_points]
        assert co == [(f - 1, 0.0), (f, 1.0), (f + 1, 0.0)]
        assert {k.interpolation for k in fc.keyframe_points} == {"LINEAR"}
        assert fc.evaluate(f - 2) == 0.0 and fc.evaluate(f + 2) == 0.0


def test_evaluated_mesh_equals_track(scene_track):
    scene, root, track, obj = scene_track
    err = 0.0
    for f, V in zip(track.frames, track.vertices):
        err = max(err, np.abs(evaluated_positions(bpy, obj, int(f)) - V).max())
    print(f"max |evaluated - track| = {err:.2e}")
    assert err <= 1e-6
    # between frames: linear interpolation of the neighbours
    scene.frame_set(3, subframe=0.25)
    dg = bpy.context.evaluated_depsgraph_get()
    me = obj.evaluated_get(dg).to_mesh()
    co = np.empty(len(me.vertices) * 3, np.float32)
    me.vertices.foreach_get("co", co)
    obj.evaluated_get(dg).to_mesh_clear()
    expect = 0.75 * track.vertices[2] + 0.25 * track.vertices[3]
    assert np.abs(co.reshape(-1, 3) - expect).max() < 1e-5
    # world space: the capture root's transform applies
    W = evaluated_positions(bpy, obj, 5, space="world")
    M = np.array(root.matrix_world)
    np.testing.assert_allclose(W, track.vertices[4] @ M[:3, :3].T + M[:3, 3], atol=1e-5)


def test_rewrite_range_is_idempotent_and_replaces(scene_track):
    scene, root, track, obj = scene_track
    before = {f: sk.read_frame(obj, f) for f in track.frames}
    new = deforming_sphere(range(3, 6))
    new.vertices = new.vertices * 1.1 + 0.2  # different contents for frames 3..5
    for _ in range(2):
        assert sk.write_track(obj, new, scene.collection) is obj
    assert _our_keys(obj) == [sk.key_name(f) for f in track.frames]
    assert len(_fcurves(obj)) == len(track.frames)
    for f in track.frames:
        fc = _fcurves(obj).find(f'key_blocks["{sk.key_name(f)}"].value')
        assert len(fc.keyframe_points) == 3
        if 3 <= f <= 5:
            np.testing.assert_allclose(sk.read_frame(obj, f), new.vertices[f - 3], atol=1e-6)
            assert np.abs(evaluated_positions(bpy, obj, int(f)) - new.vertices[f - 3]).max() <= 1e-6
        else:
            np.testing.assert_array_equal(sk.read_frame(obj, f), before[f])
    # a subset of a track through frames=
    sk.write_track(obj, track, scene.collection, frames=[4])
    np.testing.assert_array_equal(sk.read_frame(obj, 4), before[4])
    np.testing.assert_allclose(sk.read_frame(obj, 3), new.vertices[0], atol=1e-6)


def test_user_keys_modifiers_materials_untouched():
    bpy, scene, root = fresh_scene()
    track = deforming_sphere(range(1, 6))
    obj = sk.write_track(None, track, scene.collection, root=root, frames=[1, 2])
    smile = obj.shape_key_add(name="Smile", from_mix=False)
    rng = np.random.default_rng(0)
    smile_co = (track.vertices[0] + rng.normal(0, 0.01, track.vertices[0].shape)).astype(np.float32)
    smile.data.foreach_set("co", smile_co.ravel())
    smile.value = 0.0
    smile.slider_max = 2.0
    mod = obj.modifiers.new("Smooth", "SMOOTH")
    mod.factor = 0.3
    mat = bpy.data.materials.new("Skin")
    obj.data.materials.append(mat)
    # the user keys "Smile"'s value too
    smile.value = 0.5
    smile.keyframe_insert("value", frame=10)
    sk.write_track(obj, track, scene.collection)          # adds 3..5, rewrites 1, 2
    sk.write_track(obj, track, scene.collection, frames=[2, 3])
    kb = obj.data.shape_keys.key_blocks["Smile"]
    got = np.empty(smile_co.size, np.float32)
    kb.data.foreach_get("co", got)
    np.testing.assert_array_equal(got, smile_co.ravel())
    assert kb.slider_max == 2.0 and kb.value == pytest.approx(0.5)
    assert _fcurves(obj).find('key_blocks["Smile"].value') is not None
    assert [m.name for m in obj.modifiers] == ["Smooth"] and obj.modifiers[0].factor == pytest.approx(0.3)
    assert [m.name for m in obj.data.materials] == ["Skin"]
    assert sk.tracked_frames(obj) == [1, 2, 3, 4, 5]
    sk.remove_frames(obj, [5])
    assert sk.tracked_frames(obj) == [1, 2, 3, 4] and "Smile" in obj.data.shape_keys.key_blocks


def test_bad_input_is_reported():
    bpy, scene, root = fresh_scene()
    track = deforming_sphere(range(1, 4))
    obj = sk.write_track(None, track, scene.collection, root=root)
    with pytest.raises(sk.TrackWriteError, match="frame 9.*vertices"):
        sk.write_frame(obj, 9, track.vertices[0][:-1])
    with pytest.raises(sk.TrackWriteError, match=r"frames \[7\] are not in the track"):
        sk.write_track(obj, track, scene.collection, frames=[7])
    bad = np.array(track.vertices[0])
    bad[3] = np.nan
    with pytest.raises(sk.TrackWriteError, match="frame 2.*NaN"):
        sk.write_frame(obj, 2, bad)
    np.testing.assert_array_equal(sk.read_frame(obj, 2), track.vertices[1])


def test_diagnostics_round_trip(scene_track):
    scene, root, track, obj = scene_track
    sk.store_diagnostics(obj, {1: {"iou": {"cam0": np.float32(0.91), "cam 1": 0.88}, "iterations": np.int64(40)}})
    sk.store_diagnostics(obj, {2: {"iou": {"cam0": 0.95}, "iterations": 12},
                               1: {"iou": {"cam0": 0.93}, "iterations": 41}})
    d = sk.load_diagnostics(obj)
    assert sorted(d) == [1, 2]
    assert d[1] == {"iou": {"cam0": 0.93}, "iterations": 41}
    assert d[2]["iou"]["cam0"] == pytest.approx(0.95)
    assert isinstance(obj[sk.DIAGNOSTICS_PROP], str)


def test_track_file_round_trip(tmp_path):
    from elastic_mesh_capture.core import track_io
    t = deforming_sphere(range(0, 4))
    track_io.save_track(tmp_path / "track.npz", t.faces, t.vertices, t.frames)
    loaded = track_io.load_track(tmp_path / "track.npz")
    bpy, scene, root = fresh_scene()
    obj = sk.write_track(None, loaded, scene.collection, root=root)
    assert sk.tracked_frames(obj) == [0, 1, 2, 3]
    assert np.abs(evaluated_positions(bpy, obj, 2) - t.vertices[2]).max() <= 1e-6
