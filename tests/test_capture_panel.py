"""The sidebar workflow, headless: every operator the Capture panels call (import, preview
silhouettes, build the initial mesh, track, export), the modal tracking path driven like the
modal timer does, and every panel's draw() against a recording stand-in layout in each state
(no capture, capture imported, mesh built, tracked).

Speed: one tiny synthetic capture (6 cameras of 96x72, a textured sphere drifting over 4
frames), ~300-vertex meshes and a few iterations. The expensive states (mesh built, tracked)
are made once per module and saved as .blend files that each test re-opens, so the tests stay
independent.
"""
from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from _bpy_helpers import addon, bpy  # noqa: F401
from _tiny_capture import RADIUS, sphere_center, write_tiny_capture
from _ui_recorder import draw_panel

pytestmark = pytest.mark.blender


def _mods():
    from elastic_mesh_capture.addon import panels, shape_keys
    from elastic_mesh_capture.addon.operators import stages
    return panels, shape_keys, stages


def small_settings(scene):
    """Parameters that keep the tiny capture fast (seconds)."""
    e = scene.emc
    e.initial.vertices = 300
    e.initial.hull_resolution = 32
    e.initial.iterations = 10
    e.initial.texture_size = 64
    e.tracking.max_iterations = 20
    e.tracking.flow_hull_resolution = 24
    e.tracking.visibility_scale = 1.0


def select(obj):
    for o in bpy.context.selected_objects:
        o.select_set(False)
    if obj is not None:
        obj.select_set(True)
    bpy.context.view_layer.objects.active = obj


@pytest.fixture(scope="module")
def capture_dir(tmp_path_factory):
    root, _ = write_tiny_capture(tmp_path_factory.mktemp("tiny") / "capture")
    return root


def _import(capture_dir):
    bpy.ops.wm.read_homefile(use_empty=True)
    _mods()[2].clear_cache()
    assert bpy.ops.emc.import_capture(filepath=str(capture_dir)) == {'FINISHED'}
    small_settings(bpy.context.scene)
    return bpy.context.scene


@pytest.fixture(scope="module")
def built_blend(addon, capture_dir, tmp_path_factory):
    """A .blend with the capture imported and the initial mesh built at frame 0."""
    scene = _import(capture_dir)
    scene.frame_set(0)
    t0 = time.perf_counter()
    assert bpy.ops.emc.build_initial_mesh() == {'FINISHED'}
    print(f"build_initial_mesh: {time.perf_counter() - t0:.2f} s")
    path = tmp_path_factory.mktemp("blend") / "built.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(path))
    return path


@pytest.fixture(scope="module")
def tracked_blend(built_blend, tmp_path_factory):
    """built.blend tracked over frames 0-2 by the operator's execute path."""
    bpy.ops.wm.open_mainfile(filepath=str(built_blend))
    scene = bpy.context.scene
    scene.emc.tracking.use_scene_range = False
    scene.emc.tracking.frame_start, scene.emc.tracking.frame_end = 0, 2
    t0 = time.perf_counter()
    assert bpy.ops.emc.track() == {'FINISHED'}
    print(f"track 0-2 (execute): {time.perf_counter() - t0:.2f} s")
    path = tmp_path_factory.mktemp("blend") / "tracked.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(path))
    return path


def _open(path):
    bpy.ops.wm.open_mainfile(filepath=str(path))
    return bpy.context.scene


def _result(scene):
    _, sk, stages = _mods()
    objs = stages.result_objects(scene)
    assert len(objs) == 1
    return objs[0]


# -- properties ------------------------------------------------------------------------------
def test_properties_have_tooltips_and_core_defaults(addon):
    from elastic_mesh_capture.addon.properties import (EMC_PG_settings, silhouette_settings,
                                                       tracker_settings)
    from elastic_mesh_capture.core.observations import SilhouetteSettings
    from elastic_mesh_capture.core.tracker import TrackerSettings

    bpy.ops.wm.read_homefile(use_empty=True)
    e = bpy.context.scene.emc
    groups = [e] + [getattr(e, g) for g in ("silhouette", "initial", "tracking", "forces", "export")]
    for g in groups:
        for p in g.bl_rna.properties:
            if p.identifier not in ("rna_type", "name"):
                assert p.description.strip(), f"{type(g).__name__}.{p.identifier} has no tooltip"
    # the UI's defaults are core's, so an untouched scene tracks like the command line's default
    assert tracker_settings(e) == TrackerSettings()
    assert silhouette_settings(e) == SilhouetteSettings()
    w = e.forces
    assert np.allclose([w.alpha, w.beta, w.gamma, w.delta, w.epsilon, w.zeta],
                       [0.2, 0.15, 0.15, 0.2, 0.1, 0.2])
    # every field reaches core
    e.forces.zeta, e.tracking.max_iterations, e.initial.vertices = 0.0, 7, 333
    e.tracking.classify_motion, e.tracking.stiffen = False, 3.5
    e.tracking.flow_support, e.tracking.drift_normal = 0.0, False
    e.tracking.warm_start, e.tracking.anchor_weight = False, 1.5
    e.tracking.inertia_rotation, e.tracking.photometric_every = False, 1
    e.tracking.photometric_move = 0.25
    e.initial.normal_search, e.initial.normal_search_steps = 0.0, 6
    e.initial.photometric_every = 2
    e.tracking.flow_support_next, e.tracking.visibility_erode = 0.25, 0
    e.silhouette.method, e.silhouette.key = 'CHROMA', 'BLUE'
    s = tracker_settings(e)
    assert (s.weights.zeta, s.integrator.max_iterations, s.vertices) == (0.0, 7, 333)
    assert (s.classify_motion, s.stiffen) == (False, 3.5)
    assert (s.flow_support, s.drift_normal, s.warm_start) == (0.0, False, "none")
    assert TrackerSettings().warm_start == "flow"
    assert s.anchor_weight == 1.5 and s.initial_search == 0.0
    assert (s.initial_search_steps, s.initial_photometric_every) == (6, 2)
    assert s.inertia_rotation is False and TrackerSettings().inertia_rotation is True
    assert s.photometric_every == 1 and TrackerSettings().photometric_every == 2
    assert s.photometric_move == 0.25 and TrackerSettings().photometric_move == 0.0
    assert (s.flow_support_next, s.visibility_erode) == (0.25, 0)
    assert TrackerSettings().flow_support_next == 0.5
    assert TrackerSettings().visibility_erode == 1
    assert (silhouette_settings(e).method, silhouette_settings(e).key) == ("chroma", "blue")
    assert "silhouette" in EMC_PG_settings.bl_rna.properties


def test_capture_volume_reaches_core_in_calibration_coordinates(addon):
    """The Capture Volume object's box, moved into the capture root's (calibration) frame,
    becomes TrackerSettings.hull_bounds."""
    import mathutils

    from elastic_mesh_capture.addon.properties import tracker_settings

    bpy.ops.wm.read_homefile(use_empty=True)
    scene = bpy.context.scene
    me = bpy.data.meshes.new("box")
    me.from_pydata([(x, y, z) for x in (-1, 1) for y in (-2, 2) for z in (0, 3)], [], [])
    box = bpy.data.objects.new("Volume", me)
    scene.collection.objects.link(box)
    box.location = (10.0, 0.0, 0.0)
    root = bpy.data.objects.new("root", None)
    scene.collection.objects.link(root)
    # calibration -> Blender: a quarter turn about x (y up in the calibration), then 2x
    root.matrix_world = mathutils.Matrix.Rotation(np.pi / 2, 4, 'X') @ mathutils.Matrix.Scale(2.0, 4)
    scene.emc.initial.volume = box
    bpy.context.view_layer.update()
    lo, hi = np.array(tracker_settings(scene.emc, root).hull_bounds)
    # world x 9..11, y -2..2, z 0..3 -> calibration: x/2, z/2 (y_cal = z_world), -y/2 (z_cal)
    np.testing.assert_allclose(lo, [4.5, 0.0, -1.0], atol=1e-6)
    np.testing.assert_allclose(hi, [5.5, 1.5, 1.0], atol=1e-6)
    assert tracker_settings(scene.emc).hull_bounds == [[9.0, -2.0, 0.0], [11.0, 2.0, 3.0]]


# -- no capture ------------------------------------------------------------------------------
def test_panels_without_capture(addon):
    panels, _, _ = _mods()
    bpy.ops.wm.read_homefile(use_empty=True)
    rec = draw_panel(panels.EMC_PT_import)
    (imp,) = rec.operators("emc.import_capture")
    assert not imp.enabled and "Choose a capture" in rec.reasons()[0]
    for cls in (panels.EMC_PT_silhouettes, panels.EMC_PT_initial_mesh, panels.EMC_PT_track):
        rec = draw_panel(cls)
        assert "Import a capture first" in rec.reasons(), cls.__name__
        assert all(not c.enabled for c in rec.operators()
                   if c.args["operator"] in ("emc.preview_silhouettes", "emc.build_initial_mesh",
                                             "emc.track")), cls.__name__
    rec = draw_panel(panels.EMC_PT_export)
    assert [c.enabled for c in rec.operators()] == [False, False]
    assert rec.reasons() == ["Build the initial mesh and track first"] * 2
    assert draw_panel(panels.EMC_PT_diagnostics).of("label")[0].text == "Nothing tracked yet"
    for cls in (panels.EMC_PT_track_settings, panels.EMC_PT_forces):
        assert len(draw_panel(cls).of("prop")) >= 6
    with pytest.raises(RuntimeError, match="Import a capture first"):
        bpy.ops.emc.build_initial_mesh()


def test_recorder_catches_typos(addon):
    """The stand-in layout refuses what the real one would (so a typo in a panel fails)."""
    from _ui_recorder import Layout

    bpy.ops.wm.read_homefile(use_empty=True)
    lay = Layout()
    with pytest.raises(AttributeError, match="no property 'treshold'"):
        lay.prop(bpy.context.scene.emc.silhouette, "treshold")
    with pytest.raises(AssertionError, match="no such operator"):
        lay.operator("emc.trak")
    with pytest.raises(AttributeError, match="no property 'rebuilt'"):
        lay.operator("emc.build_initial_mesh").rebuilt = True
    with pytest.raises(AttributeError):
        lay.row().enabeld = False
    with pytest.raises(TypeError):
        lay.label(txt="x")


# -- imported --------------------------------------------------------------------------------
def test_import_then_preview_silhouettes(addon, capture_dir):
    from elastic_mesh_capture.addon.operators.silhouettes import PREVIEW_PROP
    from elastic_mesh_capture.core.capture_file import load_capture
    from elastic_mesh_capture.core.observations import FrameLoader

    panels, _, stages = _mods()
    scene = _import(capture_dir)
    cams = stages.capture_cameras(scene)
    assert len(cams) == 6 and (scene.frame_start, scene.frame_end) == (0, 3)
    select(None)
    rec = draw_panel(panels.EMC_PT_silhouettes)
    (btn,) = [c for c in rec.operators("emc.preview_silhouettes") if not c.props.get("all_cameras")]
    assert not btn.enabled and rec.reasons() == ["Select a capture camera (or make one active)"]
    rec = draw_panel(panels.EMC_PT_initial_mesh)
    assert rec.operators("emc.build_initial_mesh")[0].enabled and not rec.reasons()
    rec = draw_panel(panels.EMC_PT_track)
    assert rec.reasons() == ["Build the initial mesh first"]
    assert not rec.operators("emc.track")[0].enabled

    cam = cams[2]
    select(cam)
    rec = draw_panel(panels.EMC_PT_silhouettes)
    assert rec.operators("emc.preview_silhouettes")[0].enabled and not rec.reasons()
    scene.frame_set(1)
    n_bg = len(cam.data.background_images)
    assert bpy.ops.emc.preview_silhouettes() == {'FINISHED'}
    imgs = [i for i in bpy.data.images if i.get(PREVIEW_PROP)]
    assert len(imgs) == 1 and imgs[0].get("emc_frame") == 1
    bgs = [b for b in cam.data.background_images if b.image == imgs[0]]
    assert len(bgs) == 1 and abs(bgs[0].alpha - 0.5) < 1e-6 and bgs[0].show_background_image
    assert len(cam.data.background_images) == n_bg + 1
    # the image is core's silhouette, rows flipped to Blender's bottom-up order
    W, H = imgs[0].size
    px = np.empty(W * H * 4, np.float32)
    imgs[0].pixels.foreach_get(px)
    shown = px.reshape(H, W, 4)[::-1, :, 3] > 0.5
    cap = load_capture(capture_dir)
    core_cam = cap.rig.by_name(cam["emc_camera"])
    expect = FrameLoader(cap).frame(1).views[[v.camera.name for v in FrameLoader(cap).frame(1).views]
                                             .index(core_cam.name)].mask
    assert shown.shape == expect.shape and np.array_equal(shown, expect)
    assert 0.05 < shown.mean() < 0.8
    # re-running (another frame) updates the same image and entry
    scene.frame_set(3)
    assert bpy.ops.emc.preview_silhouettes() == {'FINISHED'}
    imgs2 = [i for i in bpy.data.images if i.get(PREVIEW_PROP)]
    assert imgs2 == imgs and imgs2[0].get("emc_frame") == 3
    assert len(cam.data.background_images) == n_bg + 1
    imgs[0].pixels.foreach_get(px)
    assert not np.array_equal(px.reshape(H, W, 4)[::-1, :, 3] > 0.5, shown)  # the sphere moved
    assert bpy.ops.emc.preview_silhouettes(all_cameras=True) == {'FINISHED'}
    assert len([i for i in bpy.data.images if i.get(PREVIEW_PROP)]) == 6
    assert bpy.ops.emc.clear_silhouette_preview() == {'FINISHED'}
    assert not [i for i in bpy.data.images if i.get(PREVIEW_PROP)]
    assert len(cam.data.background_images) == n_bg
    # a method the capture can't provide is a reason, not a crash
    scene.emc.silhouette.method = 'BACKGROUND'
    assert "no background plates" in stages.silhouette_reason(bpy.context)
    with pytest.raises(RuntimeError, match="no background plates"):
        bpy.ops.emc.preview_silhouettes()


# -- initial mesh ----------------------------------------------------------------------------
def test_build_initial_mesh(built_blend):
    panels, sk, stages = _mods()
    scene = _open(built_blend)
    obj = _result(scene)
    root = stages.capture_root(scene)
    assert obj.parent == root and obj.name in stages.capture_collection(scene).objects
    assert obj[stages.INITIAL_FRAME_PROP] == 0 and obj[stages.INITIAL_SOURCE_PROP] == "visual_hull"
    n = len(obj.data.vertices)
    assert 150 < n < 600 and all(p.loop_total == 3 for p in obj.data.polygons)
    assert sk.tracked_frames(obj) == [0]
    # the mesh is the sphere of frame 0, in calibration coordinates (local = calibration)
    V = sk.read_frame(obj, 0)
    r = np.linalg.norm(V - sphere_center(0), axis=1)
    assert abs(np.median(r) - RADIUS) < 0.06 * RADIUS
    d = sk.load_diagnostics(obj)[0]
    assert len(d["silhouette_iou"]) == 6 and min(d["silhouette_iou"].values()) > 0.85
    # UVs and the texture baked from the cameras, on our own material
    assert obj.data.uv_layers.active.name == "EMC_UV"
    (mat,) = obj.data.materials
    assert mat.name.startswith("EMC_Texture")
    node = next(n for n in mat.node_tree.nodes if n.bl_idname == "ShaderNodeTexImage")
    img = node.image
    assert tuple(img.size) == (64, 64) and img.packed_file is not None
    px = np.empty(64 * 64 * 4, np.float32)
    img.pixels.foreach_get(px)
    rgb = px.reshape(64, 64, 4)[..., :3]
    assert rgb.std() > 0.05 and (rgb > 0.3).mean() > 0.3   # the sphere's texture, not black


def test_panels_after_build(built_blend):
    panels, sk, stages = _mods()
    scene = _open(built_blend)
    obj = _result(scene)
    rec = draw_panel(panels.EMC_PT_initial_mesh)
    build = rec.operators("emc.build_initial_mesh")
    assert [(c.enabled, c.props["rebuild"]) for c in build] == [(True, False), (True, True)]
    assert any(f"{obj.name}: {len(obj.data.vertices)} vertices" in c.text for c in rec.of("label"))
    rec = draw_panel(panels.EMC_PT_track)
    (tr,) = rec.operators("emc.track")
    assert tr.enabled and tr.operator_context == 'INVOKE_DEFAULT' and tr.text == "Track Frames 0-3"
    assert rec.operators("emc.load_track")
    rec = draw_panel(panels.EMC_PT_export)
    assert rec.reasons() == ["Track a frame range first (only the initial frame is there)"] * 2
    rec = draw_panel(panels.EMC_PT_diagnostics)
    bars = rec.of("progress")
    assert len(bars) == 2 and bars[0].text.startswith(f"{min(sk.load_diagnostics(obj)[0]['silhouette_iou'].values()):.3f}")
    # bad ranges are reasons
    t = scene.emc.tracking
    t.use_scene_range = False
    t.frame_start, t.frame_end = 0, 9
    assert stages.track_reason(bpy.context) == "Last frame 9 is outside the capture's frames 0-3"
    t.frame_start, t.frame_end = 2, 3
    assert stages.track_reason(bpy.context) == "Frame 1 is not tracked yet: start at frame 1 or earlier"
    t.frame_start, t.frame_end = 0, 0
    assert "choose a last frame after it" in stages.track_reason(bpy.context)
    rec = draw_panel(panels.EMC_PT_track)
    assert not rec.operators("emc.track")[0].enabled and "last frame after" in rec.reasons()[0]
    keys_before = len(obj.data.shape_keys.key_blocks)
    with pytest.raises(RuntimeError, match="last frame after"):
        bpy.ops.emc.track()
    assert len(obj.data.shape_keys.key_blocks) == keys_before
    # a capture that moved away is a reason everywhere, nothing crashes
    scene.emc.capture_path = "/nonexistent/capture"
    stages.clear_cache()
    assert stages.track_reason(bpy.context).startswith("The capture cannot be loaded")
    for cls in panels.classes:
        draw_panel(cls)


def test_rebuild_replaces_only_our_mesh_and_template_makes_new_object(built_blend):
    from elastic_mesh_capture.core.mesh import icosphere

    panels, sk, stages = _mods()
    scene = _open(built_blend)
    obj = _result(scene)
    old_mesh = obj.data.name
    assert old_mesh.startswith("capture Mesh")
    obj.modifiers.new("User Subsurf", 'SUBSURF')
    user_mat = bpy.data.materials.new("User Material")
    obj.data.materials.append(user_mat)
    # a user shape key on our object blocks the re-build (it would be lost)
    obj.shape_key_add(name="User Smile", from_mix=False)
    assert "User Smile" in stages.rebuild_reason(bpy.context)
    with pytest.raises(RuntimeError, match="User Smile"):
        bpy.ops.emc.build_initial_mesh(rebuild=True)
    obj.shape_key_remove(obj.data.shape_keys.key_blocks["User Smile"])
    scene.emc.initial.vertices = 200
    n_meshes, old_ptr = len(bpy.data.meshes), obj.data.as_pointer()
    assert bpy.ops.emc.build_initial_mesh(rebuild=True) == {'FINISHED'}
    assert _result(scene) == obj and obj.data.as_pointer() != old_ptr
    assert len(bpy.data.meshes) == n_meshes and old_mesh not in bpy.data.meshes  # replaced
    assert [m.name for m in obj.modifiers] == ["User Subsurf"] and user_mat.name in obj.data.materials
    assert sk.tracked_frames(obj) == [0] and len(obj.data.vertices) < 300
    # a template mesh of the user's: fitted into a NEW object, the template untouched
    V, F = icosphere(2, radius=1.0)
    me = bpy.data.meshes.new("Scan")
    me.from_pydata(V.tolist(), [], F.tolist())
    tmpl = bpy.data.objects.new("Scan", me)
    scene.collection.objects.link(tmpl)
    before = np.array([v.co[:] for v in me.vertices])
    scene.emc.initial.source = 'TEMPLATE'
    assert stages.initial_mesh_reason(bpy.context) == "Choose a template mesh object"
    scene.emc.initial.template = tmpl
    scene.emc.initial.iterations = 5
    assert bpy.ops.emc.build_initial_mesh() == {'FINISHED'}
    objs = stages.result_objects(scene)
    assert len(objs) == 2 and obj in objs and tmpl not in objs
    new = next(o for o in objs if o != obj)
    assert new[stages.INITIAL_SOURCE_PROP] == "template" and len(new.data.vertices) == len(V)
    assert np.array_equal(np.array([v.co[:] for v in me.vertices]), before) and not tmpl.get("emc_track")


# -- tracking --------------------------------------------------------------------------------
def test_track_execute_writes_keys_and_retrack_replaces_only_its_frames(tracked_blend):
    panels, sk, stages = _mods()
    scene = _open(tracked_blend)
    obj = _result(scene)
    assert sk.tracked_frames(obj) == [0, 1, 2]
    diags = sk.load_diagnostics(obj)
    c0 = sk.read_frame(obj, 0).mean(axis=0)
    for f in (1, 2):
        assert min(diags[f]["silhouette_iou"].values()) > 0.85 and diags[f]["iterations"] >= 1
        # the mesh follows the drifting sphere: its centre moves as the sphere's does. Measured
        # from the frame-0 mesh's own centre, which the 6-camera hull of 96x72 images places
        # up to half a pixel (0.035 units here) off the sphere's, by an amount that differs
        # between CPUs (0.017 on an AMD EPYC, enough to fail an absolute test of 0.02)
        moved = sk.read_frame(obj, f).mean(axis=0) - c0
        truth = sphere_center(f) - sphere_center(0)
        assert np.linalg.norm(moved - truth) < 0.3 * np.linalg.norm(truth) + 0.01
    key1 = sk.read_frame(obj, 1)
    n_keys = len(obj.data.shape_keys.key_blocks)
    t = scene.emc.tracking
    t.frame_start, t.frame_end = 2, 3
    # INVOKE in background Blender runs the same tracking synchronously (no window, no modal)
    assert bpy.ops.emc.track('INVOKE_DEFAULT') == {'FINISHED'}
    assert sk.tracked_frames(obj) == [0, 1, 2, 3]
    assert len(obj.data.shape_keys.key_blocks) == n_keys + 1
    assert np.array_equal(sk.read_frame(obj, 1), key1)   # frames outside the range untouched
    assert sorted(sk.load_diagnostics(obj)) == [0, 1, 2, 3]


def test_panels_after_tracking_and_export_buttons(tracked_blend, tmp_path):
    panels, sk, stages = _mods()
    scene = _open(tracked_blend)
    obj = _result(scene)
    rec = draw_panel(panels.EMC_PT_diagnostics)
    rows = panels.diagnostic_rows(sk.load_diagnostics(obj))
    assert [r[0] for r in rows] == [0, 1, 2]
    bars = rec.of("progress")
    assert len(bars) == 6                      # IoU and iterations for each frame
    for (f, iou, cam, it), b_iou, b_it in zip(rows, bars[::2], bars[1::2]):
        assert b_iou.text == f"{iou:.3f} {cam}" and abs(b_iou.args["factor"] - iou) < 1e-9
        assert b_it.text == str(it)
    assert "IoU min" in rec.of("label")[0].text
    # Export: relative paths need a saved .blend (tracked.blend is saved), then it runs
    e = scene.emc.export
    e.gltf_path, e.abc_path = str(tmp_path / "out.glb"), str(tmp_path / "nope" / "out.abc")
    rec = draw_panel(panels.EMC_PT_export)
    gl, abc = rec.operators()
    assert gl.enabled and gl.operator_context == 'EXEC_DEFAULT' and gl.props["filepath"] == e.gltf_path
    assert not abc.enabled and rec.reasons() == [f"Folder {tmp_path / 'nope'} does not exist"]
    e.abc_path = str(tmp_path / "out.abc")
    rec = draw_panel(panels.EMC_PT_export)
    for c in rec.operators():
        assert c.enabled
        mod, name = c.args["operator"].split(".")
        assert getattr(getattr(bpy.ops, mod), name)(c.operator_context, **c.props) == {'FINISHED'}
    assert (tmp_path / "out.glb").stat().st_size > 1000 and (tmp_path / "out.abc").stat().st_size > 1000


def test_modal_path_real_tracker_in_worker_cancel_keeps_done(built_blend):
    """What the modal operator does, driven headless: the worker thread runs core's tracker,
    the test drains the queue as the modal timer would, and cancels after the first frame."""
    from elastic_mesh_capture.addon.operators import track as track_op

    panels, sk, stages = _mods()
    scene = _open(built_blend)
    obj = _result(scene)
    t = scene.emc.tracking
    t.use_scene_range = False
    t.frame_start, t.frame_end = 0, 3
    job = track_op.prepare(bpy.context)
    assert (job.start, job.frames) == (0, [1, 2, 3])
    threads = []

    def producer(*args, **kwargs):
        for item in track_op.tracker_producer(*args, **kwargs):
            threads.append(threading.get_ident())
            yield item

    job.start_worker(producer)
    ticks, t0 = 0, time.monotonic()
    while time.monotonic() - t0 < 60:
        p = job.drain()                     # one modal TIMER tick
        ticks += 1
        if p.done and not job.worker.cancel_event.is_set():
            job.worker.cancel()             # ESC
        if p.finished and job.queue.empty():
            break
        time.sleep(0.02)
    assert p.finished and p.cancelled and p.error is None
    assert job.worker.join(5.0)
    assert p.done == [1] and sk.tracked_frames(obj) == [0, 1]       # kept what was done
    assert threads and threading.get_ident() not in threads          # the tracker ran elsewhere
    assert ticks > 3                                                 # the main thread kept ticking
    assert "cancelled" in p.status_text()
    kind, msg, ret = track_op.summary(job)
    assert ret == {'FINISHED'} and "kept 1 frame" in msg             # undo step keeps it
    assert min(sk.load_diagnostics(obj)[1]["silhouette_iou"].values()) > 0.85


class _FakeWM:
    """Records what the modal operator asks of the window manager."""

    def __init__(self):
        self.calls = []

    def event_timer_add(self, step, window=None):
        self.calls.append(("timer_add", step))
        self.timer = object()
        return self.timer

    def event_timer_remove(self, timer):
        assert timer is self.timer
        self.calls.append(("timer_remove",))

    def progress_begin(self, a, b):
        self.calls.append(("progress_begin", a, b))

    def progress_update(self, v):
        self.calls.append(("progress_update", v))

    def progress_end(self):
        self.calls.append(("progress_end",))

    def modal_handler_add(self, op):
        self.calls.append(("modal_handler_add",))


class _Ctx:
    """bpy.context with a window, a window manager and a workspace that record calls."""

    def __init__(self):
        self.window = object()
        self.window_manager = _FakeWM()
        self.status = []
        self.workspace = type("WS", (), {"status_text_set": lambda _, t: self.status.append(t)})()
        self.screen = None

    def __getattr__(self, name):
        return getattr(bpy.context, name)


def test_modal_operator_invoke_timer_esc(built_blend, monkeypatch):
    """The operator's own invoke/modal code, with a stand-in window manager and events (a
    headless Blender has no window to run it): progress bar, status text, ESC, the report."""
    from types import SimpleNamespace

    from elastic_mesh_capture.addon.operators import track as track_op

    panels, sk, stages = _mods()
    scene = _open(built_blend)
    obj = _result(scene)
    monkeypatch.setattr(track_op, "can_run_modal", lambda context: True)
    cls = track_op.EMC_OT_track
    reports = []
    Op = type("Op", (), {k: v for k, v in vars(cls).items() if callable(v) and not k.startswith("__")})
    Op.report = lambda self, kind, msg: reports.append((kind, msg))
    op, ctx = Op(), _Ctx()
    assert op.invoke(ctx, SimpleNamespace(type='LEFTMOUSE', value='PRESS')) == {'RUNNING_MODAL'}
    assert track_op.running_job() is op._job and not cls.poll(bpy.context)       # one run at a time
    rec = draw_panel(panels.EMC_PT_track)                               # panel shows the progress
    assert rec.of("progress") and not rec.operators("emc.track")
    wm = ctx.window_manager
    assert ("progress_begin", 0, 3) in wm.calls and ("modal_handler_add",) in wm.calls
    tick = SimpleNamespace(type='TIMER', value='NOTHING', timer=wm.timer)
    other = SimpleNamespace(type='MOUSEMOVE', value='NOTHING', timer=None)
    t0, ret = time.monotonic(), None
    while time.monotonic() - t0 < 60:
        assert op.modal(ctx, other) == {'PASS_THROUGH'}                # UI events go through
        ret = op.modal(ctx, tick)
        if ret != {'PASS_THROUGH'}:
            break
        if op._job.progress.done and not op._job.worker.cancel_event.is_set():
            assert op.modal(ctx, SimpleNamespace(type='ESC', value='PRESS', timer=None)) == {'RUNNING_MODAL'}
        time.sleep(0.02)
    assert ret == {'FINISHED'}
    assert sk.tracked_frames(obj) == [0, 1]
    assert ("progress_update", 1) in wm.calls and wm.calls[-2:] == [("timer_remove",), ("progress_end",)]
    assert any(t and t.startswith("Tracking: 1/3 frames") and "s/frame" in t for t in ctx.status)
    assert ctx.status[-1] is None and track_op.running_job() is None
    assert reports[-1][0] == {'WARNING'} and "cancelled: kept 1 frame(s): 1-1" in reports[-1][1]


def test_tracking_error_is_reported_and_frames_done_are_kept(built_blend):
    """A frame that cannot be observed stops the run with a message naming it; the frames
    finished before it stay written (and the operator's result keeps them for undo)."""
    from elastic_mesh_capture.addon.operators import track as track_op
    from elastic_mesh_capture.core.observations import ObservationError

    panels, sk, stages = _mods()
    scene = _open(built_blend)
    obj = _result(scene)
    job = track_op.prepare(bpy.context)                 # scene range 0-3
    real = job.loader.frame

    def frame(n):
        if n == 2:
            raise ObservationError(f"frame {n}: no camera has both an image and a non-empty silhouette")
        return real(n)

    job.loader = type("L", (), {"frame": staticmethod(frame)})()
    p = job.run()
    assert p.done == [1] and "frame 2: no camera" in p.error
    assert sk.tracked_frames(obj) == [0, 1]
    kind, msg, ret = track_op.summary(job)
    assert kind == {'ERROR'} and ret == {'FINISHED'} and "kept 1 frame(s): 1-1" in msg
