"""The result operators, run headless: load a track file as shape keys (undoable), export glTF
and Alembic, poll with a reason when there is nothing to export."""
import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

from _track_scene import deforming_sphere, evaluated_positions, fresh_scene  # noqa: E402
from elastic_mesh_capture.addon import shape_keys as sk  # noqa: E402
from elastic_mesh_capture.addon.operators import track_result  # noqa: E402


@pytest.fixture(scope="module", autouse=True)
def registered():
    mine = not hasattr(bpy.types, "EMC_OT_load_track")
    if mine:
        track_result.register()
    yield
    if mine:
        track_result.unregister()


def test_load_track_is_undoable_others_write_files():
    assert {'REGISTER', 'UNDO'} <= track_result.EMC_OT_load_track.bl_options
    assert 'UNDO' not in track_result.EMC_OT_export_gltf.bl_options
    assert bpy.ops.emc.load_track.idname() == "EMC_OT_load_track"  # registered under that id
    # background Blender cannot undo (no window): say so rather than pretend
    with pytest.raises(RuntimeError, match="poll"):
        bpy.ops.ed.undo()


def test_load_track_operator(tmp_path):
    from elastic_mesh_capture.core import track_io
    t = deforming_sphere(range(0, 6))
    path = tmp_path / "track.npz"
    track_io.save_track(path, t.faces, t.vertices, t.frames)
    bpy, scene, root = fresh_scene()
    bpy.context.view_layer.objects.active = root
    assert bpy.ops.emc.load_track(filepath=str(path), frame_start=1, frame_end=3) == {'FINISHED'}
    obj = next(o for o in scene.objects if o.get(sk.RESULT_PROP))
    assert obj.parent == root and sk.tracked_frames(obj) == [1, 2, 3]
    bpy.context.view_layer.objects.active = obj
    assert bpy.ops.emc.load_track(filepath=str(path)) == {'FINISHED'}
    assert sk.tracked_frames(obj) == [0, 1, 2, 3, 4, 5]
    assert len([o for o in scene.objects if o.get(sk.RESULT_PROP)]) == 1
    assert np.abs(evaluated_positions(bpy, obj, 4) - t.vertices[4]).max() <= 1e-6
    with pytest.raises(RuntimeError, match="no frames in 10-12"):
        bpy.ops.emc.load_track(filepath=str(path), frame_start=10, frame_end=12)
    with pytest.raises(RuntimeError, match="cannot load track"):
        bpy.ops.emc.load_track(filepath=str(tmp_path / "missing.npz"))


def test_export_operators(tmp_path):
    bpy, scene, root = fresh_scene()
    with pytest.raises(RuntimeError, match="No tracked result"):
        bpy.ops.emc.export_gltf(filepath=str(tmp_path / "a.glb"))
    sk.write_track(None, deforming_sphere(range(1, 5)), scene.collection, root=root)
    assert bpy.ops.emc.export_gltf(filepath=str(tmp_path / "a.glb")) == {'FINISHED'}
    assert bpy.ops.emc.export_alembic(filepath=str(tmp_path / "a.abc")) == {'FINISHED'}
    assert (tmp_path / "a.glb").stat().st_size > 1000 and (tmp_path / "a.abc").stat().st_size > 1000
    with pytest.raises(RuntimeError, match="must end in .abc"):
        bpy.ops.emc.export_alembic(filepath=str(tmp_path / "a.txt"))
