"""The tracking loop (core/tracker.py) on a tiny synthetic capture: a textured sphere that
drifts. Checks what the loop promises: constant topology, output files, resume, divergence."""
import os
import threading

import numpy as np
import pytest

from _tiny_capture import RADIUS, sphere_center, write_tiny_capture
from elastic_mesh_capture.core import track_io, tracker
from elastic_mesh_capture.core.capture_file import load_capture
from elastic_mesh_capture.core.deform import IntegratorSettings
from elastic_mesh_capture.core.mesh import edges, ring_neighbourhood
from elastic_mesh_capture.core.observations import FrameLoader

SETTINGS = dict(vertices=400, hull_resolution=40, flow_hull_resolution=32,
                integrator=IntegratorSettings(max_iterations=25),
                initial_integrator=IntegratorSettings(max_iterations=25))


@pytest.fixture(scope="module")
def capture(tmp_path_factory):
    root = tmp_path_factory.mktemp("tiny")
    write_tiny_capture(root, frames=(0, 1, 2))
    return load_capture(root)


def _settings(**kw):
    return tracker.TrackerSettings(**{**SETTINGS, **kw})


def test_track_follows_the_sphere_with_constant_topology(capture):
    loader = FrameLoader(capture)
    # F_e re-sampled only where a patch moved (off by default), to track with it end to end
    results = list(tracker.track(loader.frame, [0, 1, 2], _settings(photometric_move=0.1)))
    assert [r.frame for r in results] == [0, 1, 2]
    F = results[0].faces
    assert F is not None and F.dtype == np.int32 and all(r.faces is None for r in results[1:])
    for r in results:
        c = sphere_center(r.frame)
        radius = np.linalg.norm(r.V - c, axis=1)
        # the mesh sits on the moving sphere (a visual hull of 6 views is a few % too big)
        assert abs(np.median(radius) / RADIUS - 1) < 0.06, r.frame
        assert r.diagnostics["self_intersections"] == 0
        assert min(r.diagnostics["silhouette_iou"].values()) > 0.9
    # the mesh moved with the sphere, not merely re-fitted in place
    shift = (results[2].V - results[0].V).mean(axis=0)
    np.testing.assert_allclose(shift, sphere_center(2) - sphere_center(0), atol=0.03)
    for key in ("iterations", "force_means", "rigid_clusters", "textured_vertices",
                "repulsion_pairs", "stage_seconds", "seconds", "cpu_seconds"):
        assert key in results[1].diagnostics
    # F_e's samplings: the first evaluation of a frame samples every vertex, later ones only
    # where a patch moved (photometric_move > 0 here), so the fraction is below 1
    for r in results[1:]:
        pr = r.diagnostics["photometric_resampled"]
        assert pr["evaluations"] >= 2 and pr["vertices"] >= len(r.V), pr
        assert pr["vertices"] / (pr["evaluations"] * len(r.V)) == pytest.approx(pr["fraction"])
        assert 0 < pr["fraction"] < 1, pr
    # the process's CPU time over a frame: positive, and at most every core busy the whole time
    d = results[1].diagnostics
    assert 0 < d["cpu_seconds"] <= (os.cpu_count() or 1) * d["seconds"] * 1.05 + 0.05
    # the motion flow registered the vertices on the hull of t (the support is on); with six
    # views the sphere's hull is a polyhedron around it, so much of the sphere is inside it
    for r in results[1:]:
        assert isinstance(r.diagnostics["flow_supported"], float), r.diagnostics["flow_supported"]
        assert 0.05 <= r.diagnostics["flow_supported"] < 1.0


def test_run_writes_track_diagnostics_and_resumes(capture, tmp_path):
    loader = FrameLoader(capture)
    out = tmp_path / "track.npz"
    cancel = threading.Event()

    def stop_after_first(done, total, res):
        if res.frame == 1:
            cancel.set()

    info = tracker.run(loader.frame, [0, 1, 2], out, _settings(), cancel=cancel,
                       progress=stop_after_first)
    assert not info["complete"] and info["frames"] == [0, 1]
    partial = track_io.load_track(out)
    assert list(partial.frames) == [0, 1]
    assert track_io.checkpoint_dir(out).exists()
    logs = []
    info = tracker.run(loader.frame, [0, 1, 2], out, _settings(), log=logs.append)
    assert info["complete"] and info["resumed_from"] == 1 and info["frames"] == [0, 1, 2]
    assert any("resuming after frame 1" in m for m in logs)
    tr = track_io.load_track(out)
    assert list(tr.frames) == [0, 1, 2] and tr.vertices.shape[1] == partial.vertices.shape[1]
    np.testing.assert_array_equal(tr.vertices[:2], partial.vertices)
    diag = track_io.load_diagnostics(track_io.diagnostics_path(out))
    assert [d["frame"] for d in diag["frames"]] == [0, 1, 2] and diag["meta"]["complete"]
    # other parameters refuse to resume into the same checkpoint
    with pytest.raises(track_io.CheckpointMismatch):
        tracker.run(loader.frame, [0, 1, 2], out, _settings(vertices=300))


def test_divergence_stops_with_an_error_and_keeps_the_frames_done(capture, tmp_path):
    loader = FrameLoader(capture)
    out = tmp_path / "track.npz"
    # an absurd step makes the deformation of frame 1 explode
    bad = _settings(integrator=IntegratorSettings(max_iterations=25, step=200.0, max_step=200.0,
                                                  fold_angle=180.0, divergence_stretch=1.5))
    with pytest.raises(tracker.TrackError, match="frame 1") as err:
        tracker.run(loader.frame, [0, 1, 2], out, bad)
    assert err.value.done == [0]
    assert list(track_io.load_track(out).frames) == [0]


def test_a_camera_missing_a_frame_is_skipped_with_a_warning(tmp_path):
    write_tiny_capture(tmp_path, frames=(0, 1))
    (tmp_path / "images" / "cam1" / "0001.png").unlink()
    warnings = []
    loader = FrameLoader(load_capture(tmp_path), warn=warnings.append)
    frame = loader.frame(1)
    assert "cam1" not in [c.name for c in frame.cameras] and len(frame.views) == 5
    assert any("cam1" in w and "frame 1" in w for w in warnings)


def test_warm_start_begins_the_frame_at_the_flow_prediction(capture):
    """warm_start="flow": the deformation of a frame starts from the motion flow's prediction,
    so with a single iteration the mesh has already moved with the sphere; from the mesh of t
    it has not."""
    loader = FrameLoader(capture)
    shift = sphere_center(1) - sphere_center(0)
    moved = {}
    for ws in ("none", "flow"):
        res = list(tracker.track(loader.frame, [0, 1], _settings(
            warm_start=ws, integrator=IntegratorSettings(max_iterations=1))))
        moved[ws] = (res[1].V - res[0].V).mean(axis=0)
        assert res[1].diagnostics["self_intersections"] == 0
        held = res[1].diagnostics["warm_start_held"]
        assert (held is None) if ws == "none" else isinstance(held, int)
        assert ("warm_start" in res[1].diagnostics["stage_seconds"]) == (ws == "flow")
    err = {ws: np.linalg.norm(m - shift) / np.linalg.norm(shift) for ws, m in moved.items()}
    assert err["flow"] < 0.3 < err["none"], err


def test_first_frame_textures_join_eq3_and_survive_a_resume(capture, tmp_path):
    """anchor_weight > 0 (the default): every tracked frame also compares with the first frame's textures
    (diagnostics ``first_frame_textured``), which changes the track; a resumed run samples
    them again and ends where an uninterrupted one does. When the first frame cannot be read
    for the resume, the log says so and the frames are tracked without them."""
    loader = FrameLoader(capture)
    plain = list(tracker.track(loader.frame, [0, 1, 2], _settings(anchor_weight=0.0)))
    anchored = list(tracker.track(loader.frame, [0, 1, 2], _settings()))
    assert tracker.TrackerSettings().anchor_weight == 1.0
    assert all(r.diagnostics["first_frame_textured"] == 0 for r in plain[1:])
    n = len(anchored[0].V)
    assert all(0.3 * n < r.diagnostics["first_frame_textured"] <= n for r in anchored[1:])
    # by default (photometric_move 0) every evaluation of F_e samples every vertex
    assert all(r.diagnostics["photometric_resampled"]["fraction"] == 1.0 for r in anchored[1:])
    assert np.abs(plain[2].V - anchored[2].V).max() > 1e-3
    # interrupted after frame 1, then resumed
    out = tmp_path / "track.npz"
    cancel = threading.Event()
    tracker.run(loader.frame, [0, 1, 2], out, _settings(anchor_weight=1.0), cancel=cancel,
                progress=lambda done, total, res: res.frame == 1 and cancel.set())
    info = tracker.run(loader.frame, [0, 1, 2], out, _settings(anchor_weight=1.0))
    assert info["resumed_from"] == 1 and info["complete"]
    tr = track_io.load_track(out)
    np.testing.assert_allclose(tr.vertices[2], anchored[2].V, atol=1e-6)

    def no_first_frame(number):
        if number == 0:
            raise FileNotFoundError("images/cam0/0000.png is gone")
        return loader.frame(number)

    resume = {"frame": 1, "V": anchored[1].V, "V_prev": anchored[0].V, "rest": anchored[0].V,
              "faces": anchored[0].faces}
    logs = []
    res = list(tracker.track(no_first_frame, [0, 1, 2], _settings(anchor_weight=1.0),
                             resume=resume, log=logs.append))
    assert [r.frame for r in res] == [2] and res[0].diagnostics["first_frame_textured"] == 0
    assert any("frame 0" in m and "0000.png is gone" in m and "anchor_weight" in m for m in logs)


def test_frame_zero_searches_along_the_normals_before_the_gradient(capture):
    """initial_search (default 3 edges): frame 0's deformation runs a pass whose F_e is the
    search along the normal, then the gradient's pass from where it ended; 0 leaves only the
    gradient's."""
    frame = FrameLoader(capture).frame(0)
    V, F, d = tracker.initial_state(frame, _settings())
    assert tracker.TrackerSettings().initial_search == 3.0
    assert d["search"]["iterations"] >= 1 and d["iterations"] >= 1
    V1, F1, d1 = tracker.initial_state(frame, _settings(initial_search=0.0))
    assert "search" not in d1 and np.array_equal(F, F1)
    assert np.abs(V - V1).max() > 1e-4          # the search pass changed where it ended
    for Vx in (V, V1):
        radius = np.linalg.norm(Vx - sphere_center(0), axis=1)
        assert abs(np.median(radius) / RADIUS - 1) < 0.06


def test_frame_zero_builds_its_view_images_beside_the_remesh(capture, monkeypatch):
    """Frame 0's per-view images (F_e's RGB derivatives, F_s's contour distances) are built
    on a helper thread while the hull is remeshed, and the mesh is the same bit for bit as
    with one thread (where nothing runs beside: the deformation builds them on first use)."""
    made = {}
    prepare = tracker._prepare_views

    def spy(frame, settings, gradient=True):
        made["thread"] = threading.current_thread().name
        made["gradient"] = gradient
        return prepare(frame, settings, gradient)

    monkeypatch.setattr(tracker, "_prepare_views", spy)
    monkeypatch.setenv("EMC_THREADS", "2")
    frame = FrameLoader(capture).frame(0)
    V, F, d = tracker.initial_state(frame, _settings())
    assert made == {"thread": made["thread"], "gradient": False}
    assert made["thread"].startswith("emc-prefetch")
    assert all(v.has_cached("contour") and v.has_cached("photometric_rgb_derivatives")
               for v in frame.views)
    monkeypatch.setenv("EMC_THREADS", "1")
    V1, F1, _ = tracker.initial_state(FrameLoader(capture).frame(0), _settings())
    assert np.array_equal(V, V1) and np.array_equal(F, F1)


def test_inertia_turns_with_the_surface_from_the_second_tracked_frame(capture, monkeypatch):
    """inertia_rotation (the default): from the second tracked frame on (the first has no
    q^{t-1}), the rotations of the surface from the mesh of t-1 to that of t are fitted and F_n's
    prediction turns each velocity by them; off, Eq. (10) predicts alone."""
    loader = FrameLoader(capture)
    seen = []

    def spy(current, previous, neighbourhood):
        seen.append((np.array(current), np.array(previous), neighbourhood))
        return real(current, previous, neighbourhood)

    real = tracker.local_rotations
    monkeypatch.setattr(tracker, "local_rotations", spy)
    short = IntegratorSettings(max_iterations=3)
    assert tracker.TrackerSettings().inertia_rotation is True
    res = list(tracker.track(loader.frame, [0, 1, 2], _settings(integrator=short)))
    assert len(seen) == 1
    two_ring = ring_neighbourhood(edges(res[0].faces), len(res[0].V), 2)
    assert (seen[0][2] != two_ring).nnz == 0                  # inertia_rings=2: the 2-ring
    np.testing.assert_array_equal(seen[0][0], res[1].V)
    np.testing.assert_array_equal(seen[0][1], res[0].V)
    assert "inertia_rotations" not in res[1].diagnostics["stage_seconds"]
    assert "inertia_rotations" in res[2].diagnostics["stage_seconds"]
    seen.clear()
    plain = list(tracker.track(loader.frame, [0, 1, 2], _settings(integrator=short,
                                                                   inertia_rotation=False)))
    assert seen == [] and "inertia_rotations" not in plain[2].diagnostics["stage_seconds"]
    np.testing.assert_array_equal(plain[1].V, res[1].V)     # frame 1 has no inertia either way
    with pytest.raises(ValueError, match="inertia_rings=0"):
        tracker.TrackerSettings(inertia_rings=0)


def test_the_photometric_rate_reaches_the_force_model(capture, monkeypatch):
    """photometric_every (2 by default) is handed to every tracked frame's ForceModel; 0 is an
    error naming the setting."""
    loader = FrameLoader(capture)
    rates = []

    class Spy(tracker.ForceModel):
        def __init__(self, *a, **kw):
            super().__init__(*a, **kw)
            rates.append(self.photometric_every)

    monkeypatch.setattr(tracker, "ForceModel", Spy)
    short = IntegratorSettings(max_iterations=2)
    assert tracker.TrackerSettings().photometric_every == 2
    list(tracker.track(loader.frame, [0, 1], _settings(integrator=short)))
    list(tracker.track(loader.frame, [0, 1], _settings(integrator=short, photometric_every=1)))
    assert rates == [2, 1]
    with pytest.raises(ValueError, match="photometric_every=0"):
        tracker.TrackerSettings(photometric_every=0)


def test_a_negative_first_frame_texture_weight_is_an_error():
    with pytest.raises(ValueError, match="anchor_weight=-1"):
        tracker.TrackerSettings(anchor_weight=-1.0)


def test_an_unknown_warm_start_is_an_error_naming_the_choices():
    with pytest.raises(ValueError, match="none, flow"):
        tracker.TrackerSettings(warm_start="inertia")


def test_tracking_does_not_depend_on_the_thread_count(capture, monkeypatch):
    """Reading ahead (core.threads.Prefetch), the motion flow beside the textures
    (core.threads.run_beside) and the thread pool change when work is done, never its
    result: one thread, two, and four (a bigger farm node: the cameras shared among more
    threads)."""
    loader = FrameLoader(capture)
    runs = {}
    for n in ("1", "2", "4"):
        monkeypatch.setenv("EMC_THREADS", n)
        runs[n] = list(tracker.track(loader.frame, [0, 1, 2], _settings()))
    for n in ("2", "4"):
        for a, b in zip(runs["1"], runs[n]):
            assert np.array_equal(a.V, b.V), (n, a.frame)
    assert "read_ahead_seconds" in runs["2"][2].diagnostics
    assert runs["2"][2].diagnostics["read_ahead_seconds"] > 0


def test_frame_zero_reports_and_removes_pairs_the_hull_remesh_made(capture, folding_projection,
                                                                   monkeypatch):
    # frame 0 starts clean and says what the remesher repaired
    from elastic_mesh_capture.core import remesh

    frame = FrameLoader(capture).frame(0)
    V, F, d = tracker.initial_state(frame, _settings())
    assert d["hull_pairs_repaired"] > 0
    assert d["self_intersections"] == 0
    monkeypatch.setattr(remesh._Surface, "project", folding_projection)
    assert tracker.initial_state(frame, _settings())[2]["hull_pairs_repaired"] == 0


def test_flow_hull_keeps_what_is_built_from_it(capture):
    """flow_hull's FlowHull is the pair (V, F); its registration target and triangle index
    are built once (ahead, by prepare(), on the read-ahead thread) and give the support of
    the plain pair."""
    import pickle

    frame = FrameLoader(capture).frame(1)
    s = _settings()
    hull = tracker.flow_hull(frame, s)
    V, F = hull
    assert len(hull) == 2 and V.shape[1] == 3 and F.shape[1] == 3
    plain = tracker.flow_support(V[::3] * 0.97, (V, F), frame, s)
    assert hull.prepare() is hull and hull.target is hull.target and hull.triangles is hull.triangles
    np.testing.assert_array_equal(hull.target.points, V)
    kept = tracker.flow_support(V[::3] * 0.97, hull, frame, s)
    assert np.array_equal(plain[0], kept[0]) and plain[1] == kept[1]
    again = pickle.loads(pickle.dumps(hull))
    assert isinstance(again, tracker.FlowHull) and np.array_equal(again[0], V)


def test_flow_support_on_the_hull_of_t_plus_1(capture):
    """flow_support_next: a vertex whose predicted position lies deep inside the hull of t+1
    loses its support; on its surface it keeps it; 0 ignores the prediction (0.5, the
    default, is the tolerance tried here)."""
    loader = FrameLoader(capture)
    f0, f1 = loader.frame(0), loader.frame(1)
    s = _settings(flow_support_next=0.0)
    assert tracker.TrackerSettings().flow_support_next == 0.5
    hull0, hull1 = tracker.flow_hull(f0, s), tracker.flow_hull(f1, s)
    X = hull0[0]
    base, _ = tracker.flow_support(X, hull0, f0, s)
    assert base is not None and base.mean() > 0.9          # the hull's own vertices are on it
    c = hull1[0].mean(axis=0)
    deep = np.arange(len(X)) % 2 == 0
    predicted = hull1[0][np.argmin(((X[:, None] - hull1[0][None]) ** 2).sum(-1), axis=1)]
    predicted[deep] = c + 0.3 * (predicted[deep] - c)      # well inside the hull of t+1
    kw = dict(predicted=predicted, hull_next=hull1, frame_next=f1)
    off, _ = tracker.flow_support(X, hull0, f0, s, **kw)
    np.testing.assert_array_equal(off, base)
    on, frac = tracker.flow_support(X, hull0, f0, _settings(flow_support_next=0.5), **kw)
    assert not on[deep].any()
    np.testing.assert_array_equal(on[~deep], base[~deep])
    assert frac == pytest.approx(on.mean(), abs=1e-4)
    with pytest.raises(ValueError, match="flow_support_next=-1"):
        tracker.TrackerSettings(flow_support_next=-1.0)


def test_contact_options_reach_the_frame(capture, monkeypatch):
    """flow_support_next gets Eq. (10)'s prediction 2 q^t - q^(t-1) and the hull of t+1;
    visibility_erode reaches every visibility of a tracked frame (the force model's C_v, the
    textures of t and of the first frame)."""
    loader = FrameLoader(capture)
    calls, erodes = [], []
    real_support, real_vis = tracker.flow_support, tracker.visible_vertices

    def support_spy(V_t, hull_t, frame_t, settings, **kw):
        calls.append((np.array(V_t), kw))
        return real_support(V_t, hull_t, frame_t, settings, **kw)

    def vis_spy(*a, erode=0, **kw):
        erodes.append(erode)
        return real_vis(*a, erode=erode, **kw)

    class Spy(tracker.ForceModel):
        def __init__(self, *a, **kw):
            super().__init__(*a, **kw)
            erodes.append(("model", self.visibility_kw.get("erode")))

    monkeypatch.setattr(tracker, "flow_support", support_spy)
    monkeypatch.setattr(tracker, "visible_vertices", vis_spy)
    monkeypatch.setattr(tracker, "ForceModel", Spy)
    short = IntegratorSettings(max_iterations=2)
    res = list(tracker.track(loader.frame, [0, 1, 2], _settings(
        integrator=short, flow_support_next=0.5, visibility_erode=1)))
    assert len(calls) == 2
    V1, kw = calls[1]
    np.testing.assert_array_equal(V1, res[1].V)
    np.testing.assert_allclose(kw["predicted"], 2.0 * res[1].V - res[0].V)
    assert kw["frame_next"].number == 2 and len(kw["hull_next"]) == 2
    assert erodes and all(e == 1 or e == ("model", 1) for e in erodes)
    assert erodes.count(("model", 1)) == 2
    with pytest.raises(ValueError, match="visibility_erode=-1"):
        tracker.TrackerSettings(visibility_erode=-1)


def test_the_read_ahead_builds_the_images_the_deformation_reads(capture):
    """_prepare (the read-ahead) leaves each view with F_e's derivative image, Eq. (13)'s
    gradient and F_s's contour lookup cached, and only those the weights use."""
    from elastic_mesh_capture.core.forces import ForceWeights

    loader = FrameLoader(capture)
    frame, _, secs = tracker._prepare(loader.frame, 1, _settings())
    assert secs > 0
    for view in frame.views:
        assert {"photometric_rgb_derivatives", "gradient", "contour"} <= set(view._cache)
    frame, _, _ = tracker._prepare(loader.frame, 2, _settings(weights=ForceWeights(0, 0.15, 0.15, 0.2, 0.1, 0.2)))
    for view in frame.views:
        assert "photometric_rgb_derivatives" not in view._cache and "gradient" not in view._cache
        assert "contour" in view._cache
