"""Import of captures into Blender (bpy module, headless): cameras, backgrounds, frames,
all-or-nothing errors, export round trip, and the command line."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from _bpy_helpers import addon, bpy, data_counts, empty_scene, small_rig, write_capture  # noqa: F401
from conftest import ROOT, shared_data

pytestmark = pytest.mark.blender


def _scene_mod():
    from elastic_mesh_capture.addon import scene
    return scene


def _cams(collection):
    return sorted((o for o in collection.all_objects if o.type == "CAMERA"), key=lambda o: o.name)


# -- registration ----------------------------------------------------------------------------
def test_register_adds_operators_menu_and_cli_command(addon, capfd):
    from elastic_mesh_capture.addon import cli

    for op in ("import_capture", "export_cameras", "look_through", "about"):
        assert hasattr(bpy.ops.emc, op), op
    assert hasattr(bpy.types.Scene, "emc")
    assert bpy.types.EMC_PT_import.bl_category == "Capture"
    assert cli._handle is not None
    # bpy-as-module cannot run `--command` (no such call in bpy.utils/bpy.ops); what it does
    # show is that the id is taken: registering it again warns about a duplicate.
    extra = bpy.utils.register_cli_command(cli.COMMAND_ID, lambda argv: 0)
    bpy.utils.unregister_cli_command(extra)
    assert 'duplicate command "elastic_mesh_capture"' in capfd.readouterr().err
    handle = cli._handle
    cli.unregister()
    assert cli._handle is None
    with pytest.raises(ValueError, match="already been removed"):
        bpy.utils.unregister_cli_command(handle)
    cli.register()
    assert cli._handle is not None


# -- real data -------------------------------------------------------------------------------
def test_import_dome_lkB_stills_and_masks(empty_scene):
    d = shared_data("dome-lkB")
    s = _scene_mod()
    cap = s.load_capture_input(d / "CalibParamsB.txt", images="images/lkB_{camera:05d}.png",
                               masks="masks/lkB_{camera:04d}_segmented.png", camera_offset=1)
    res = s.import_capture(empty_scene, cap)
    cams = res.cameras
    assert len(cams) == 20 and all(o.parent == res.root for o in cams)
    for o in cams:
        i = int(o["emc_camera"])
        img_bg, mask_bg = o.data.background_images
        assert img_bg.image.source == "FILE" and o.data.show_background_images
        assert Path(bpy.path.abspath(img_bg.image.filepath)) == d / "images" / f"lkB_{i + 1:05d}.png"
        # mask padding is inconsistent on disk (lkB_0009, lkB_00010): matched by value
        assert Path(bpy.path.abspath(mask_bg.image.filepath)).name in (
            f"lkB_{i:04d}_segmented.png", f"lkB_{i:05d}_segmented.png")
        assert not mask_bg.show_background_image
    assert empty_scene.camera == cams[0]
    assert (empty_scene.render.resolution_x, empty_scene.render.resolution_y) == (1024, 768)
    assert any("skew" in w for w in res.warnings) and any("distortion" in w for w in res.warnings)


def test_import_middlebury_dino(empty_scene):
    d = shared_data("middlebury", "dinoSparseRing")
    s = _scene_mod()
    cap = s.load_capture_input(d / "dinoSR_par.txt", images="{camera}.png")
    res = s.import_capture(empty_scene, cap)
    assert len(res.cameras) == 16
    names = {o["emc_camera"] for o in res.cameras}
    assert names == {f"dinoSR{i:04d}" for i in range(1, 17)}
    o = res.cameras[0]
    assert Path(bpy.path.abspath(o.data.background_images[0].image.filepath)) == d / f"{o['emc_camera']}.png"


# -- synthetic captures ----------------------------------------------------------------------
def test_sequence_backgrounds_follow_scene_frames(empty_scene, tmp_path):
    root, rig = write_capture(tmp_path / "cap", frames=(3, 4, 5, 6), fps=29.97)
    s = _scene_mod()
    res = s.import_capture(empty_scene, s.load_capture_input(root))
    sc = empty_scene
    assert (sc.frame_start, sc.frame_end) == (3, 6)
    assert abs(sc.render.fps / sc.render.fps_base - 29.97) < 1e-6 and sc.render.fps == 30
    assert res.collection.name == "cap" and res.collection.name in sc.collection.children
    for o in res.cameras:
        bg = o.data.background_images[0]
        img, iu = bg.image, bg.image_user
        assert img.source == "SEQUENCE" and iu.use_auto_refresh
        assert (iu.frame_start, iu.frame_duration) == (3, 4)
        for f in (3, 5, 6):
            sc.frame_set(f)  # Blender's own frame -> file mapping
            assert iu.frame_current == f
            got = Path(img.filepath_from_user(image_user=iu))
            assert got == root / "images" / o["emc_camera"] / f"{f:04d}.png"
        assert o.data.background_images[1].image.filepath_from_user(image_user=o.data.background_images[1].image_user) \
            .startswith(str(root / "masks" / o["emc_camera"]))


def test_render_settings_and_look_through(empty_scene, tmp_path):
    from elastic_mesh_capture.core.capture import Camera, Rig

    rig = Rig([Camera("a", 40, 30, [[50, 0, 19.5], [0, 60, 14.5], [0, 0, 1]]),
               Camera("b", 24, 36, [[50, 0, 11.5], [0, 40, 17.5], [0, 0, 1]])])
    root, _ = write_capture(tmp_path / "rs", rig=rig, still=True, masks=False)
    s = _scene_mod()
    res = s.import_capture(empty_scene, s.load_capture_input(root))
    r = empty_scene.render
    a, b = res.cameras
    assert empty_scene.camera == a
    assert (r.resolution_x, r.resolution_y, r.pixel_aspect_x, r.pixel_aspect_y) == pytest.approx((40, 30, 1.2, 1.0), rel=1e-7)
    assert bpy.ops.emc.look_through(camera=b.name) == {"FINISHED"}
    assert empty_scene.camera == b
    assert (r.resolution_x, r.resolution_y, r.pixel_aspect_x, r.pixel_aspect_y) == pytest.approx((24, 36, 1.0, 1.25), rel=1e-7)


def test_importing_twice_leaves_the_first_import_alone(empty_scene, tmp_path):
    root, _ = write_capture(tmp_path / "cap")
    s = _scene_mod()
    first = s.import_capture(empty_scene, s.load_capture_input(root))
    before = {o.name: (np.array(o.matrix_world), o.data.lens, o.data.background_images[0].image.name)
              for o in first.cameras}
    first.cameras[0].location.x += 1.0  # a user edit that must survive
    edited = np.array(first.cameras[0].matrix_basis)
    assert bpy.ops.emc.import_capture(filepath=str(root)) == {"FINISHED"}
    cols = [c.name for c in empty_scene.collection.children]
    assert cols == ["cap", "cap.001"]
    assert empty_scene.emc.collection.name == "cap.001"
    first_col = bpy.data.collections["cap"]
    assert sorted(o.name for o in _cams(first_col)) == sorted(before)
    for o in _cams(first_col):
        _, lens, image = before[o.name]
        assert o.data.lens == lens and o.data.background_images[0].image.name == image
        assert len(o.data.background_images) == 2
    np.testing.assert_array_equal(np.array(first.cameras[0].matrix_basis), edited)
    second = _cams(bpy.data.collections["cap.001"])
    assert len(second) == 3 and not set(o.name for o in second) & set(before)


def test_bad_input_names_the_file_and_creates_nothing(empty_scene, tmp_path):
    import json

    root, _ = write_capture(tmp_path / "cap")
    spec = json.loads((root / "capture.json").read_text())
    counts = data_counts()

    (root / "capture.json").write_text(json.dumps(dict(spec, calibration="missing.yaml")))
    with pytest.raises(RuntimeError, match="missing.yaml"):
        bpy.ops.emc.import_capture(filepath=str(root))
    assert data_counts() == counts

    (root / "capture.json").write_text(json.dumps(dict(spec, images="images/{camera}/x{frame:03d}.jpg")))
    with pytest.raises(RuntimeError, match=r"x\{frame:03d\}\.jpg"):
        bpy.ops.emc.import_capture(filepath=str(root / "capture.json"))
    assert data_counts() == counts

    with pytest.raises(RuntimeError, match="needs an images pattern"):
        bpy.ops.emc.import_capture(filepath=str(root / "calibration.yaml"))
    (root / "broken.yaml").write_text("%YAML:1.0\ncameras:\n  - { name: a, width: 4 }\n")
    with pytest.raises(RuntimeError, match="broken.yaml"):
        bpy.ops.emc.import_capture(filepath=str(root / "broken.yaml"), images="images/{camera}/{frame:04d}.png")
    assert data_counts() == counts


def test_failure_midway_removes_what_was_created(empty_scene, tmp_path, monkeypatch):
    root, _ = write_capture(tmp_path / "cap")
    s = _scene_mod()
    cap = s.load_capture_input(root)
    counts = data_counts()
    real = s.add_background
    calls = []

    def flaky(*a, **k):
        calls.append(1)
        if len(calls) == 4:  # second camera's images, after cameras and images exist
            raise OSError("disk on fire")
        return real(*a, **k)

    monkeypatch.setattr(s, "add_background", flaky)
    with pytest.raises(OSError, match="disk on fire"):
        s.import_capture(empty_scene, cap)
    assert len(calls) == 4
    assert data_counts() == counts
    assert len(empty_scene.collection.children) == 0


def test_video_footage_becomes_a_movie_clip(empty_scene, tmp_path):
    import cv2
    import json

    root, rig = write_capture(tmp_path / "vid", rig=small_rig(2, 32, 24), masks=False)
    (root / "videos").mkdir()
    for cam in rig:
        w = cv2.VideoWriter(str(root / "videos" / f"{cam.name}.avi"), cv2.VideoWriter_fourcc(*"MJPG"),
                            25, (cam.width, cam.height))
        for f in range(5):
            w.write(np.full((cam.height, cam.width, 3), 50 * f, np.uint8))
        w.release()
    (root / "capture.json").write_text(json.dumps({"calibration": "calibration.yaml",
                                                   "images": "videos/{camera}.avi", "video_start": 10}))
    s = _scene_mod()
    res = s.import_capture(empty_scene, s.load_capture_input(root))
    assert (empty_scene.frame_start, empty_scene.frame_end) == (10, 14)
    for o in res.cameras:
        bg = o.data.background_images[0]
        assert bg.source == "MOVIE_CLIP" and bg.clip.frame_start == 10
        assert Path(bpy.path.abspath(bg.clip.filepath)) == root / "videos" / f"{o['emc_camera']}.avi"


# -- export ----------------------------------------------------------------------------------
def test_export_round_trip_dome(empty_scene, tmp_path):
    from elastic_mesh_capture.core.calibration import load_rig

    d = shared_data("dome-lkB")
    s = _scene_mod()
    cap = s.load_capture_input(d / "CalibParamsB.txt", images="images/lkB_{camera:05d}.png", camera_offset=1)
    res = s.import_capture(empty_scene, cap)
    bpy.ops.object.select_all(action="DESELECT")  # nothing selected: the capture collection
    empty_scene.emc.collection = res.collection
    out = tmp_path / "rig.yaml"
    assert bpy.ops.emc.export_cameras(filepath=str(out)) == {"FINISHED"}
    back = load_rig(out)
    assert sorted(back.names) == sorted(cap.rig.names)
    for c in cap.rig:
        b = back[c.name]
        assert (b.width, b.height) == (c.width, c.height)
        for got, want in ((b.K, c.K), (b.R, c.R), (b.t, c.t), (b.dist, c.dist)):
            np.testing.assert_allclose(got, want, rtol=0, atol=1e-6)


def test_export_edited_camera_uses_blender_values_and_keeps_skew(empty_scene, tmp_path):
    from elastic_mesh_capture.core.calibration import load_rig

    root, rig = write_capture(tmp_path / "cap", masks=False)
    assert bpy.ops.emc.import_capture(filepath=str(root)) == {"FINISHED"}
    o = _cams(empty_scene.emc.collection)[1]
    o.data.lens *= 2.0
    o.location.z += 0.5  # in the capture root's (calibration) coordinates
    bpy.ops.object.select_all(action="DESELECT")
    o.select_set(True)
    out = tmp_path / "one.yaml"
    assert bpy.ops.emc.export_cameras(filepath=str(out)) == {"FINISHED"}
    (b,) = load_rig(out)
    c = rig[o["emc_camera"]]
    np.testing.assert_allclose(b.K[[0, 1], [0, 1]], 2 * c.K[[0, 1], [0, 1]], rtol=1e-6)
    assert b.skew == c.skew
    np.testing.assert_allclose(b.K[:2, 2], c.K[:2, 2], atol=1e-4)
    np.testing.assert_allclose(b.center, c.center + [0, 0, 0.5], atol=1e-5)
    np.testing.assert_allclose(b.dist, c.dist)


# -- command line ----------------------------------------------------------------------------
def _emc(*args):
    return subprocess.run([sys.executable, str(ROOT / "tools" / "emc.py"), *map(str, args)],
                          capture_output=True, text=True, cwd=ROOT, timeout=120)


def test_cli_import_writes_a_blend(addon, tmp_path):
    root, rig = write_capture(tmp_path / "cap")
    out = tmp_path / "out" / "scene.blend"
    r = _emc("import", "--capture", root, "--out", out)
    assert r.returncode == 0, r.stderr
    assert out.exists() and "3 cameras" in r.stdout
    again = _emc("import", "--capture", root, "--out", out)
    assert again.returncode == 1 and "--overwrite" in again.stderr
    bpy.ops.wm.open_mainfile(filepath=str(out))
    cams = [o for o in bpy.data.objects if o.type == "CAMERA"]
    assert len(cams) == 3 and len(bpy.data.objects) == 4  # + the capture root; no startup cube
    assert (bpy.context.scene.frame_start, bpy.context.scene.frame_end) == (1, 3)
    for o in cams:
        img = o.data.background_images[0].image
        assert Path(bpy.path.abspath(img.filepath)).resolve() == (
            root / "images" / o["emc_camera"] / "0001.png").resolve()
    bpy.ops.wm.read_homefile(use_empty=True)


def test_cli_bad_input_exits_non_zero_with_a_message(addon, tmp_path):
    from elastic_mesh_capture.addon import cli

    r = _emc("import", "--capture", tmp_path / "nowhere", "--out", tmp_path / "x.blend")
    assert r.returncode == 1 and "nowhere" in r.stderr and "no such file" in r.stderr
    assert not (tmp_path / "x.blend").exists()
    # the registered handler itself (what `blender --command` calls)
    assert cli.main(["import", "--out", str(tmp_path / "x.blend")]) == 2
    assert cli.main(["import", "--capture", str(tmp_path), "--out", str(tmp_path / "x.txt")]) == 1
    root, _ = write_capture(tmp_path / "cap")
    assert cli.main(["import", "--capture", str(root / "calibration.yaml"), "--images",
                     "nope/{camera}.png", "--out", str(tmp_path / "x.blend")]) == 1
    assert not (tmp_path / "x.blend").exists()
    assert cli.main([]) == 2


def test_sidebar_says_why_buttons_are_disabled(empty_scene, tmp_path):
    from elastic_mesh_capture.addon.operators.export_cameras import export_reason
    from elastic_mesh_capture.addon.panels import import_reason

    s = empty_scene.emc
    assert "Choose a capture" in import_reason(s)
    s.capture_path = str(tmp_path / "missing")
    assert "does not exist" in import_reason(s)
    root, _ = write_capture(tmp_path / "cap", masks=False)
    s.capture_path = str(root / "calibration.yaml")
    assert "Images pattern" in import_reason(s)
    s.images = "images/{camera}/{frame:04d}.png"
    assert import_reason(s) == ""
    s.capture_path = str(root)
    s.images = ""
    assert import_reason(s) == ""
    assert "import a capture" in export_reason(bpy.context)
    assert not bpy.ops.emc.export_cameras.poll()
    assert bpy.ops.emc.import_capture(filepath=str(root)) == {"FINISHED"}
    assert export_reason(bpy.context) == "" and bpy.ops.emc.export_cameras.poll()
