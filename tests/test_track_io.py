"""track.npz, diagnostics JSON and checkpoints: round trips, validation, atomicity."""
import json
import os
import zipfile

import numpy as np
import pytest

from elastic_mesh_capture.core import track_io as tio
from elastic_mesh_capture.core.mesh import icosphere


@pytest.fixture
def seq():
    V, F = icosphere(2)
    T = 4
    verts = np.stack([V + [0.01 * t, 0, 0] for t in range(T)])
    return F, verts, np.arange(10, 10 + T)


def test_track_round_trip(tmp_path, seq):
    F, verts, frames = seq
    p = tio.save_track(tmp_path / "track.npz", F.astype(np.int64), verts, frames,
                       rigid_labels=np.zeros((4, len(F)), np.int16))
    assert p == tmp_path / "track.npz" and p.exists()
    tr = tio.load_track(p)
    assert tr.faces.dtype == np.int32 and tr.vertices.dtype == np.float32
    assert tr.frames.dtype == np.int32
    np.testing.assert_array_equal(tr.faces, F)
    np.testing.assert_allclose(tr.vertices, verts, atol=1e-6)
    np.testing.assert_array_equal(tr.frames, frames)
    assert tr.n_frames == 4 and tr.n_vertices == verts.shape[1]
    np.testing.assert_allclose(tr.frame(12), verts[2], atol=1e-6)
    assert tr.extra["rigid_labels"].dtype == np.int16
    assert [x.name for x in tmp_path.iterdir()] == ["track.npz"]   # no temp file left


@pytest.mark.parametrize("bad, msg", [
    (dict(faces=np.zeros((3, 4), np.int32)), "'faces' must be an"),
    (dict(faces=np.zeros((3, 3), np.float32)), "'faces' must be an"),
    (dict(faces=np.array([[0, 1, 999]], np.int32)), "face indices must lie"),
    (dict(vertices=np.zeros((4, 10, 2), np.float32)), "'vertices' must be a"),
    (dict(vertices=np.zeros((4, 10, 3), np.int32)), "'vertices' must be a"),
    (dict(frames=np.arange(3, dtype=np.int32)), "3 frame numbers for 4"),
    (dict(frames=np.array([1, 2, 2, 3], np.int32)), "strictly increasing"),
    (dict(frames=np.zeros((4, 1), np.int32)), "'frames' must be"),
])
def test_malformed_track_names_the_file(tmp_path, seq, bad, msg):
    F, verts, frames = seq
    arrays = dict(faces=F, vertices=verts.astype(np.float32), frames=frames.astype(np.int32))
    arrays.update(bad)
    p = tmp_path / "broken.npz"
    np.savez(p, **arrays)
    with pytest.raises(tio.TrackFileError, match=msg) as e:
        tio.load_track(p)
    assert str(p) in str(e.value)


def test_missing_array_garbage_and_absent_file(tmp_path, seq):
    F, verts, frames = seq
    p = tmp_path / "t.npz"
    np.savez(p, faces=F, vertices=verts)
    with pytest.raises(tio.TrackFileError, match=r"missing array\(s\) \['frames'\]"):
        tio.load_track(p)
    g = tmp_path / "garbage.npz"
    g.write_bytes(b"not a zip at all")
    with pytest.raises(tio.TrackFileError, match="garbage.npz: not a readable"):
        tio.load_track(g)
    with pytest.raises(tio.TrackFileError, match="no such file"):
        tio.load_track(tmp_path / "absent.npz")


def test_save_track_validates_and_refuses_object_extras(tmp_path, seq):
    F, verts, frames = seq
    with pytest.raises(tio.TrackFileError, match="non-finite"):
        bad = verts.copy()
        bad[2, 0, 0] = np.nan
        tio.save_track(tmp_path / "x.npz", F, bad, frames)
    with pytest.raises(tio.TrackFileError, match="dtype object"):
        tio.save_track(tmp_path / "x.npz", F, verts, frames, notes=np.array([{}], dtype=object))
    assert not (tmp_path / "x.npz").exists()


def test_crash_while_saving_track_keeps_old_file(tmp_path, seq, monkeypatch):
    F, verts, frames = seq
    p = tio.save_track(tmp_path / "track.npz", F, verts, frames)
    before = p.read_bytes()

    def boom(f, **arrays):
        f.write(b"partial")
        raise KeyboardInterrupt

    monkeypatch.setattr(tio.np, "savez", boom)
    with pytest.raises(KeyboardInterrupt):
        tio.save_track(p, F, verts[:2], frames[:2])
    assert p.read_bytes() == before
    assert sorted(x.name for x in tmp_path.iterdir()) == ["track.npz"]


def test_diagnostics_round_trip(tmp_path):
    p = tio.diagnostics_path(tmp_path / "track.npz")
    assert p.name == "track.diagnostics.json"
    frames = [{"frame": np.int64(3), "iterations": 41, "seconds": np.float32(2.5),
               "force_mean": {"photometric": 0.1, "silhouette": np.float64(np.nan)},
               "silhouette_iou": {"cam00": 0.97, "cam01": 0.96}, "rigid_clusters": 2,
               "textured_vertices": np.int32(120), "repulsion_pairs": 0,
               "per_camera": np.array([1.0, np.inf])}]
    tio.save_diagnostics(p, frames, meta={"vertices": 35000})
    text = p.read_text()
    json.loads(text)                                           # strict JSON
    assert "NaN" not in text and "Infinity" not in text
    d = tio.load_diagnostics(p)
    f = d["frames"][0]
    assert f["frame"] == 3 and f["iterations"] == 41 and f["seconds"] == 2.5
    assert f["force_mean"]["silhouette"] is None and f["per_camera"] == [1.0, None]
    assert d["meta"] == {"vertices": 35000}
    with pytest.raises(tio.TrackFileError, match="no 'frame'"):
        tio.save_diagnostics(p, [{"iterations": 1}])
    (tmp_path / "bad.json").write_text("{")
    with pytest.raises(tio.TrackFileError, match="bad.json: not valid JSON"):
        tio.load_diagnostics(tmp_path / "bad.json")


def _state(n, k):
    rng = np.random.default_rng(k)
    return rng.normal(size=(n, 3)), rng.normal(size=(n, 3)), rng.normal(size=(n, 3))


def test_checkpoint_round_trip_and_resume(tmp_path, seq):
    F, verts, _ = seq
    n = verts.shape[1]
    d = tio.checkpoint_dir(tmp_path / "track.npz")
    assert d.name == "track.checkpoint"
    h = tio.params_hash({"alpha": 0.2, "vertices": 35000, "w": np.float64(0.5)})
    assert h == tio.params_hash({"w": 0.5, "vertices": 35000, "alpha": 0.2})   # canonical
    assert tio.read_checkpoint(d, h) is None                      # nothing yet
    for f in (5, 6, 7):
        V, Vp, vel = _state(n, f)
        tio.write_checkpoint(d, f, V, Vp, vel, F, h, rigid_labels=np.full(n, f))
    st = tio.read_checkpoint(d, h)
    V, Vp, vel = _state(n, 7)
    assert st.frame == 7
    np.testing.assert_array_equal(st.V, V)                        # float64, exact
    np.testing.assert_array_equal(st.V_prev, Vp)
    np.testing.assert_array_equal(st.velocities, vel)
    np.testing.assert_array_equal(st.faces, F)
    np.testing.assert_array_equal(st.frames_done, [5, 6, 7])
    np.testing.assert_array_equal(st.extra["rigid_labels"], np.full(n, 7))
    allv = st.load_vertices()
    assert allv.shape == (3, n, 3) and allv.dtype == np.float32
    np.testing.assert_allclose(allv[0], _state(n, 5)[0], atol=1e-6)
    tio.clear_checkpoint(d)
    assert not d.exists()


def test_checkpoint_refuses_other_parameters(tmp_path, seq):
    F, verts, _ = seq
    n = verts.shape[1]
    d = tmp_path / "run.checkpoint"
    tio.write_checkpoint(d, 1, *_state(n, 1), F, tio.params_hash({"alpha": 0.2}))
    with pytest.raises(tio.CheckpointMismatch, match=r"different parameters.*delete") as e:
        tio.read_checkpoint(d, tio.params_hash({"alpha": 0.3}))
    assert str(d) in str(e.value)


def test_crash_mid_checkpoint_leaves_last_good_one(tmp_path, seq, monkeypatch):
    F, verts, _ = seq
    n = verts.shape[1]
    d = tmp_path / "run.checkpoint"
    h = "abc"
    tio.write_checkpoint(d, 1, *_state(n, 1), F, h)
    tio.write_checkpoint(d, 2, *_state(n, 2), F, h)
    # 1) a partial temporary file from a killed writer lying around
    (d / ".state.npz.x1y2.tmp").write_bytes(b"PK\x03\x04 partial")
    (d / "vertices" / ".00000003.npy.zz.tmp").write_bytes(b"\x93NUMPY partial")
    # 2) a crash while writing frame 3's state (after its vertex file was written)
    real = tio.np.savez

    def crash(f, **arrays):
        f.write(b"PK\x03\x04 half a zip")
        raise OSError("disk full")

    monkeypatch.setattr(tio.np, "savez", crash)
    with pytest.raises(OSError):
        tio.write_checkpoint(d, 3, *_state(n, 3), F, h)
    monkeypatch.setattr(tio.np, "savez", real)
    st = tio.read_checkpoint(d, h)
    assert st.frame == 2
    np.testing.assert_array_equal(st.V, _state(n, 2)[0])
    np.testing.assert_array_equal(st.frames_done, [1, 2])
    assert st.load_vertices().shape == (2, n, 3)
    # resuming continues the list
    tio.write_checkpoint(d, 3, *_state(n, 3), F, h)
    np.testing.assert_array_equal(tio.read_checkpoint(d, h).frames_done, [1, 2, 3])
    tio.clear_checkpoint(d)
    assert not d.exists()


def test_corrupt_state_is_reported(tmp_path, seq):
    F, verts, _ = seq
    d = tmp_path / "c.checkpoint"
    d.mkdir()
    (d / "state.npz").write_bytes(b"junk")
    with pytest.raises(tio.TrackFileError, match="state.npz: not a readable"):
        tio.read_checkpoint(d, "h")
    with pytest.raises(tio.TrackFileError, match="finite"):
        V, Vp, vel = _state(verts.shape[1], 0)
        V[0, 0] = np.inf
        tio.write_checkpoint(tmp_path / "d.checkpoint", 0, V, Vp, vel, F, "h")
