"""The tracker's command lines: ``python -m core track`` (no Blender) and the Blender ``track`` /
``export`` verbs through the bpy module, on a tiny synthetic capture built in a tmp folder.

The capture: 6 cameras at 96x72 on two rings around a textured sphere (radius 0.5) that moves
0.04 along +x per frame over 3 frames (0-2), ray cast per pixel in numpy; calibration written by
``core.calibration.opencv.write_opencv``, images and masks as PNGs, a capture.json. Runs use
~400 vertices and a few iterations so each is a few seconds.
"""
from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from elastic_mesh_capture.core.calibration.opencv import write_opencv
from elastic_mesh_capture.core.capture import Rig
from elastic_mesh_capture.core import cli as core_cli
from elastic_mesh_capture.core.track_io import load_diagnostics, load_track

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _sphere_scene import ring_cameras, texture  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
RADIUS = 0.5
STEP = 0.04
FAST = ["--vertices", "400", "--max-iterations", "20", "--initial-iterations", "10",
        "--hull-resolution", "40"]


def _center(frame):
    return np.array([STEP * frame, 0.0, 0.0])


def _render(cam, center):
    """Ray-cast image (H, W, 3) uint8 (RGB) and mask (H, W) bool of the moving sphere."""
    H, W = cam.height, cam.width
    ys, xs = np.mgrid[0:H, 0:W]
    d = cam.ray_directions(np.stack([xs.ravel(), ys.ravel()], 1).astype(float))
    o = cam.center - center
    b = d @ o
    disc = b * b - (o @ o - RADIUS ** 2)
    hit = disc > 0
    s = -b[hit] - np.sqrt(disc[hit])
    X = o + s[:, None] * d[hit]          # sphere-local point: the texture moves with it
    img = np.full((H * W, 3), 0.1)
    img[hit] = texture(X)
    return (img.reshape(H, W, 3) * 255).round().astype(np.uint8), hit.reshape(H, W)


def make_capture(root: Path, frames=3, cams=6, masks=True, drop=(), empty_masks=()) -> Path:
    """Write the synthetic capture under ``root``; ``drop``/``empty_masks`` hold (camera index,
    frame) pairs whose image is not written / whose mask is all black."""
    rig = Rig(ring_cameras(cams, distance=3.0, width=96, height=72))
    write_opencv(rig, root / "calibration.yaml")
    for f in range(frames):
        for i, cam in enumerate(rig):
            img, m = _render(cam, _center(f))
            if (i, f) not in drop:
                p = root / "images" / cam.name / f"{f:04d}.png"
                p.parent.mkdir(parents=True, exist_ok=True)
                cv2.imwrite(str(p), img[..., ::-1])
            if masks:
                p = root / "masks" / cam.name / f"{f:04d}.png"
                p.parent.mkdir(parents=True, exist_ok=True)
                mm = np.zeros_like(m) if (i, f) in empty_masks else m
                cv2.imwrite(str(p), mm.astype(np.uint8) * 255)
    spec = {"name": "ball", "calibration": "calibration.yaml",
            "images": "images/{camera}/{frame:04d}.png", "frames": [0, frames - 1], "fps": 10}
    if masks:
        spec["masks"] = "masks/{camera}/{frame:04d}.png"
    (root / "capture.json").write_text(json.dumps(spec))
    return root


@pytest.fixture(scope="module")
def capture(tmp_path_factory):
    return make_capture(tmp_path_factory.mktemp("ball"))


def core_cmd(*args):
    return [sys.executable, "-m", "core", "track", *map(str, args)]


def run_core(*args, timeout=300):
    t0 = time.monotonic()
    p = subprocess.run(core_cmd(*args), cwd=ROOT, capture_output=True, text=True, timeout=timeout)
    p.seconds = time.monotonic() - t0
    return p


def _checkpoint_state(out: Path):
    p = out.with_name(out.stem + ".checkpoint") / "state.npz"
    if not p.is_file():
        return None
    try:
        with np.load(p) as z:
            return int(z["frame"]), z["frames_done"].tolist()
    except Exception:  # being replaced right now
        return None


def _wait_checkpoint(proc, out: Path, timeout=120.0):
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        if _checkpoint_state(out) is not None:
            return True
        if proc.poll() is not None:
            return False
        time.sleep(0.02)
    return False


# --------------------------------------------------------------------------- (a) end to end

def test_core_track_end_to_end(capture, tmp_path):
    out = tmp_path / "run" / "track.npz"
    p = run_core("--calibration", capture / "calibration.yaml",
                 "--images", capture / "images/{camera}/{frame:04d}.png",
                 "--masks", capture / "masks/{camera}/{frame:04d}.png",
                 "--frames", "0-2", "--out", out, *FAST)
    assert p.returncode == 0, p.stderr
    tr = load_track(out)
    assert tr.frames.tolist() == [0, 1, 2]
    assert tr.vertices.shape[0] == 3 and tr.faces.shape[1] == 3
    assert 200 <= tr.n_vertices <= 800
    assert np.isfinite(tr.vertices).all()
    # the mesh follows the sphere: its centroid moves STEP per frame along +x
    dx = tr.vertices[:, :, 0].mean(1) - tr.vertices[0, :, 0].mean()
    np.testing.assert_allclose(dx, STEP * np.arange(3), atol=0.5 * STEP)
    diag = load_diagnostics(out.with_name("track.diagnostics.json"))
    assert [d["frame"] for d in diag["frames"]] == [0, 1, 2]
    for d in diag["frames"]:
        assert d["iterations"] >= 1
        assert len(d["silhouette_iou"]) == 6 and min(d["silhouette_iou"].values()) > 0.8
    assert (out.parent / "track.checkpoint" / "state.npz").is_file()
    # one log line per frame, a progress bar with totals, a summary on stdout
    for f in range(3):
        assert f"frame {f}" in p.stderr
    assert "min silhouette IoU" in p.stderr and "3/3 frames" in p.stderr and "s/frame" in p.stderr
    assert "ETA" in p.stderr
    assert f"wrote {out}" in p.stdout
    # a rerun of the finished range only re-reads the checkpoint and writes the same track
    p2 = run_core("--capture", capture, "--out", out, *FAST)
    assert p2.returncode == 0, p2.stderr
    assert "resuming after frame 2" in p2.stderr
    np.testing.assert_array_equal(load_track(out).vertices, tr.vertices)


# --------------------------------------------------------------------------- (b) interruptions

def test_killed_run_resumes(capture, tmp_path):
    out = tmp_path / "track.npz"
    proc = subprocess.Popen(core_cmd("--capture", capture, "--out", out, *FAST), cwd=ROOT,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        assert _wait_checkpoint(proc, out), "no checkpoint appeared"
        proc.send_signal(signal.SIGKILL)
        proc.wait(30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == -signal.SIGKILL
    state = _checkpoint_state(out)
    assert state is not None and len(state[1]) < 3, f"the run was not killed midway: {state}"
    last = state[0]
    first_saved = np.load(out.with_name("track.checkpoint") / "vertices" / "00000000.npy")
    p = run_core("--capture", capture, "--out", out, *FAST)
    assert p.returncode == 0, p.stderr
    assert f"resuming after frame {last}" in p.stderr
    tr = load_track(out)
    assert tr.frames.tolist() == [0, 1, 2]
    np.testing.assert_array_equal(tr.vertices[0], first_saved)  # kept, not recomputed
    logged = [int(line.split()[1].rstrip(":")) for line in p.stderr.splitlines()
              if line.startswith("frame ")]
    assert logged == [f for f in (0, 1, 2) if f > last]  # only the frames left are tracked


#: Heavier than FAST: tracked frames of several seconds leave a wide margin for SIGINT to land
#: while frames are still to do (the run is interrupted after its first frame, so the test
#: itself stays quick).
SLOWER = [*FAST, "--vertices", "3000", "--max-iterations", "150"]


def _interruptible():
    """In the child: SIGINT back to its default. A shell without job control starts
    background jobs with SIGINT ignored, children inherit that, and Python then installs no
    KeyboardInterrupt handler; Ctrl-C in a terminal always reaches a foreground job."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def test_ctrl_c_keeps_checkpoint(capture, tmp_path):
    out = tmp_path / "track.npz"
    proc = subprocess.Popen(core_cmd("--capture", capture, "--out", out, *SLOWER), cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=_interruptible)
    sent = 0
    try:
        assert _wait_checkpoint(proc, out), "no checkpoint appeared"
        # Ctrl-C, pressed again every half second until the process is gone (as a user
        # would; on a loaded machine a single SIGINT was seen to go unanswered)
        deadline = time.monotonic() + 60
        while True:
            proc.send_signal(signal.SIGINT)
            sent += 1
            try:
                _, err = proc.communicate(timeout=0.5)
                break
            except subprocess.TimeoutExpired:
                if time.monotonic() > deadline:
                    raise
    finally:
        if proc.poll() is None:
            proc.kill()
    state = _checkpoint_state(out)
    if proc.returncode == 0:
        pytest.fail(f"the run finished before SIGINT arrived ({sent} sent): {state}")
    assert proc.returncode == 130, err
    assert "interrupted" in err and "rerun the same command" in err and "resume" in err
    assert state is not None
    tr = load_track(out)  # the finished frames are in the track file too
    assert tr.frames.tolist() == state[1]


# --------------------------------------------------------------------------- (c) bad input

def _main(capsys, *args):
    code = core_cli.main(["track", *map(str, args)])
    return code, capsys.readouterr().err


def test_bad_calibration_path(capsys, tmp_path):
    missing = tmp_path / "nope" / "calibration.yaml"
    code, err = _main(capsys, "--calibration", missing, "--images", "x/{camera}/{frame}.png",
                      "--out", tmp_path / "t.npz")
    assert code == 1
    assert str(missing) in err
    assert not (tmp_path / "t.npz").exists()


def test_frames_beyond_footage(capsys, capture, tmp_path):
    code, err = _main(capsys, "--capture", capture, "--frames", "0-5", "--out",
                      tmp_path / "t.npz", *FAST)
    assert code == 1
    assert "frame 3" in err and "beyond the footage" in err
    assert not (tmp_path / "t.npz").exists()


def test_no_masks_no_plates(capsys, tmp_path):
    cap = make_capture(tmp_path / "bare", frames=1, cams=3, masks=False)
    code, err = _main(capsys, "--capture", cap, "--out", tmp_path / "t.npz")
    assert code == 1
    assert "no masks and no background plates" in err
    # with a method that needs no masks it gets past that check (here: frames beyond -> 1)
    code, err = _main(capsys, "--capture", cap, "--silhouettes", "chroma", "--frames", "0-3",
                      "--out", tmp_path / "t.npz")
    assert code == 1 and "frame 1" in err


def test_usage_errors(capsys, capture, tmp_path):
    assert _main(capsys, "--capture", capture)[0] == 2                        # no --out
    code, err = _main(capsys, "--capture", capture, "--out", tmp_path / "t.npz",
                      "--weights", "alpha=0.2,omega=1")
    assert code == 2 and "omega" in err
    code, err = _main(capsys, "--out", tmp_path / "t.npz")                    # no input
    assert code == 2 and "--capture" in err
    assert core_cli.main(["track", "--capture", str(capture), "--out", "x.npz",
                          "--vertices", "-3"]) == 2


def test_mismatched_checkpoint_is_bad_input(capsys, capture, tmp_path):
    out = tmp_path / "t.npz"
    from elastic_mesh_capture.core import track_io
    V = np.zeros((4, 3))
    track_io.write_checkpoint(track_io.checkpoint_dir(out), 0, V, V, V,
                              np.array([[0, 1, 2], [0, 2, 3]]), "other-run")
    code, err = _main(capsys, "--capture", capture, "--out", out, *FAST)
    assert code == 1 and "different parameters" in err and "--no-resume" in err
    code, err = _main(capsys, "--capture", capture, "--out", out, "--restart-if-changed", *FAST)
    assert code == 0, err
    assert "starting over" in err and load_track(out).frames.tolist() == [0, 1, 2]


def test_parse_weights_and_settings():
    assert core_cli.parse_weights("alpha=0, zeta=0.5") == {"alpha": 0.0, "zeta": 0.5}
    p = core_cli.build_parser()
    a = p.parse_args(["track", "--capture", "c", "--out", "t.npz", "--weights", "beta=0",
                      "--vertices", "700", "--max-iterations", "9"])
    s = core_cli.settings_from_args(a)
    assert s.weights.beta == 0.0 and s.weights.alpha == 0.2
    assert s.vertices == 700 and s.integrator.max_iterations == 9
    assert s.hull_bounds is None
    a = p.parse_args(["track", "--capture", "c", "--out", "t.npz", "--bounds", "-1", "-1", "0",
                      "1", "1", "2"])
    assert core_cli.settings_from_args(a).hull_bounds == [[-1.0, -1.0, 0.0], [1.0, 1.0, 2.0]]
    a = p.parse_args(["track", "--capture", "c", "--out", "t.npz", "--bounds", "-1", "-1", "3",
                      "1", "1", "2"])
    with pytest.raises(core_cli.InputError, match="--bounds"):
        core_cli.settings_from_args(a)


def test_set_reaches_any_tracker_setting():
    p = core_cli.build_parser()
    a = p.parse_args(["track", "--capture", "c", "--out", "t.npz", "--set", "flow_support=0",
                      "--set", "drift_normal=off", "--set", "integrator.fresh_scale=",
                      "--set", "initial_integrator.energy_patience=6", "--max-iterations", "9",
                      "--set", "integrator.max_iterations=12", "--set", "warm_start=flow"])
    s = core_cli.settings_from_args(a)
    assert s.flow_support == 0.0 and s.drift_normal is False and s.warm_start == "flow"
    assert s.integrator.fresh_scale == "" and s.initial_integrator.energy_patience == 6
    assert s.integrator.max_iterations == 12                      # --set is applied last
    assert s.integrator.tol == 0.03                               # the rest keeps its defaults
    assert s.integrator.collision_slide == 1
    assert s.integrator.released_forces() == ("drift", "silhouette")
    s = core_cli.settings_from_args(p.parse_args(
        ["track", "--capture", "c", "--out", "t.npz", "--set", "integrator.collision_release=",
         "--set", "integrator.collision_slide=0"]))
    assert s.integrator.released_forces() == () and s.integrator.collision_slide == 0
    for bad, msg in (("flow_suport=0", "unknown tracker setting 'flow_suport'"),
                     ("drift_normal=maybe", "not a valid bool"),
                     ("warm_start=inertia", "expected one of none, flow"),
                     ("integrator.max_iterations=1.5", "not a valid int"),
                     ("integrator.collision_release=drfit", "'drfit' is not a force"),
                     ("flow_support", "expected NAME=VALUE"),
                     ("weights.alpha=0", "unknown tracker setting")):
        with pytest.raises(argparse.ArgumentTypeError, match=msg):
            core_cli.parse_setting(bad)


def test_progress_bar_text():
    import io

    buf = io.StringIO()
    bar = core_cli.ProgressBar(4, buf, width=8, tty=False)
    bar.start(1)
    bar.update(3)
    line = buf.getvalue().strip().splitlines()[-1]
    assert line.startswith("[######..] 3/4 frames") and "s/frame" in line and "ETA" in line


# --------------------------------------------------------------------------- (d) partial footage

def test_missing_image_and_empty_mask_skip_cameras(capsys, tmp_path):
    cap = make_capture(tmp_path / "holes", drop={(1, 1)}, empty_masks={(2, 2)})
    out = tmp_path / "t.npz"
    code, err = _main(capsys, "--capture", cap, "--out", out, *FAST)
    assert code == 0, err
    assert "warning: frame 1: camera 'cam1' skipped" in err
    assert "warning: frame 2: camera 'cam2' skipped" in err and "empty" in err
    diag = {d["frame"]: d for d in load_diagnostics(tmp_path / "t.diagnostics.json")["frames"]}
    assert "cam1" not in diag[1]["cameras"] and len(diag[1]["cameras"]) == 5
    assert "cam2" not in diag[2]["cameras"] and "cam1" in diag[2]["cameras"]
    assert load_track(out).frames.tolist() == [0, 1, 2]


# --------------------------------------------------------------------------- (e) Blender verbs

def run_emc(*args, timeout=300):
    return subprocess.run([sys.executable, str(ROOT / "tools" / "emc.py"), *map(str, args)],
                          cwd=ROOT, capture_output=True, text=True, timeout=timeout)


def _blend_summary(path):
    """(result objects, {object: sorted emc frame keys}, other key names, capture roots) of a .blend."""
    bpy = pytest.importorskip("bpy")
    bpy.ops.wm.open_mainfile(filepath=str(path), load_ui=False)
    try:
        results = [o for o in bpy.data.objects if o.get("emc_track")]
        keys, other = {}, {}
        for o in results:
            names = [kb.name for kb in o.data.shape_keys.key_blocks]
            keys[o.name] = sorted(n for n in names if n.startswith("emc_frame_"))
            other[o.name] = [n for n in names if not n.startswith("emc_frame_")]
        roots = [o.name for o in bpy.data.objects if o.get("emc_capture_root")]
        diag = {o.name: json.loads(o["emc_diagnostics"]) for o in results}
        return results and [o.name for o in results], keys, other, roots, diag
    finally:
        bpy.ops.wm.read_homefile(use_empty=True)


def _digest(path):
    import hashlib

    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


@pytest.mark.blender
def test_scene_track_writes_blend_glb_abc_and_reruns_idempotently(capture, tmp_path):
    pytest.importorskip("bpy")
    out, glb, abc = tmp_path / "r.blend", tmp_path / "exp" / "r.glb", tmp_path / "exp" / "r.abc"
    p = run_emc("scene", "track", "--capture", capture, "--out", out, "--gltf", glb, "--abc", abc,
                "--texture-size", "64", *FAST)
    assert p.returncode == 0, p.stderr
    assert "texture:" in p.stderr
    assert "frame 2:" in p.stderr and "3/3 frames" in p.stderr
    assert (tmp_path / "r.track.npz").is_file() and (tmp_path / "r.track.checkpoint").is_dir()
    assert glb.stat().st_size > 1000 and abc.stat().st_size > 1000
    names, keys, other, roots, diag = _blend_summary(out)
    assert len(names) == 1 and len(roots) == 1
    assert keys[names[0]] == ["emc_frame_0000", "emc_frame_0001", "emc_frame_0002"]
    assert other[names[0]] == ["Basis"]
    assert sorted(diag[names[0]]) == ["0", "1", "2"] and len(diag[names[0]]["1"]["iou"]) == 6
    from pygltflib import GLTF2

    g = GLTF2().load(str(glb))
    assert len(g.meshes) == 1 and len(g.meshes[0].primitives[0].targets) == 3
    assert len(g.images) == 1 and len(g.animations) == 1     # textured, animated

    # the open file is the --out: refused without --overwrite, and left as it was
    before = _digest(out)
    p = run_emc("scene", "track", "--blend", out, "--capture", capture, "--out", out, *FAST)
    assert p.returncode == 1 and "--overwrite" in p.stderr
    assert _digest(out) == before

    # again over the same range, into the same file: same keys, no duplicates, no re-import
    p = run_emc("scene", "track", "--blend", out, "--capture", capture, "--out", out,
                "--overwrite", *FAST)
    assert p.returncode == 0, p.stderr
    assert "resuming after frame 2" in p.stderr and "capture imported" not in p.stdout
    names2, keys2, other2, roots2, _ = _blend_summary(out)
    assert names2 == names and keys2 == keys and other2 == other and roots2 == roots

    # bad input: frames beyond the footage -> non-zero, nothing written, the .blend unchanged
    before = _digest(out)
    p = run_emc("scene", "track", "--blend", out, "--capture", capture, "--out", out,
                "--overwrite", "--frames", "0-6", *FAST)
    assert p.returncode == 1 and "frame 3" in p.stderr
    assert _digest(out) == before
    p = run_emc("scene", "track", "--capture", tmp_path / "missing", "--out", tmp_path / "n.blend")
    assert p.returncode == 1 and str(tmp_path / "missing") in p.stderr
    assert not (tmp_path / "n.blend").exists()

    # the export verb re-exports the saved result
    p = run_emc("scene", "export", "--blend", out, "--gltf", tmp_path / "again.glb")
    assert p.returncode == 0, p.stderr
    assert len(GLTF2().load(str(tmp_path / "again.glb")).meshes[0].primitives[0].targets) == 3
    assert run_emc("scene", "export", "--blend", out).returncode == 1   # nothing to export to


@pytest.mark.blender
def test_scene_track_without_silhouettes_saves_nothing(tmp_path):
    pytest.importorskip("bpy")
    cap = make_capture(tmp_path / "bare", frames=1, cams=3, masks=False)
    out = tmp_path / "r.blend"
    p = run_emc("scene", "track", "--capture", cap, "--out", out)
    assert p.returncode == 1 and "no masks and no background plates" in p.stderr
    assert not out.exists() and not (tmp_path / "r.track.npz").exists()


def test_emc_track_verb_is_the_core_command(capture, tmp_path):
    p = run_emc("track", "--capture", capture, "--frames", "0-9", "--out", tmp_path / "t.npz")
    assert p.returncode == 1 and "frame 3" in p.stderr and p.stderr.startswith("./emc track")
    assert run_emc("track", "--out", tmp_path / "t.npz").returncode == 2


@pytest.mark.blender
@pytest.mark.slow
def test_emc_sample_two_frames(tmp_path):
    """The README's first command, shortened: 2 frames of the bundled sample at 300 vertices."""
    pytest.importorskip("bpy")
    p = run_emc("sample", "--frames", "0-1", "--vertices", "300", "--max-iterations", "4",
                "--out-dir", tmp_path / "s")
    assert p.returncode == 0, p.stderr
    for name in ("scene.blend", "sample.glb", "sample.abc", "track.npz", "track.diagnostics.json"):
        assert (tmp_path / "s" / name).is_file(), name
        assert str(tmp_path / "s" / name) in p.stdout   # it says where it wrote them
    assert load_track(tmp_path / "s" / "track.npz").frames.tolist() == [0, 1]
    _, keys, _, _, _ = _blend_summary(tmp_path / "s" / "scene.blend")
    assert list(keys.values()) == [["emc_frame_0000", "emc_frame_0001"]]


def test_failure_midway_exits_3_and_keeps_frames(capsys, tmp_path):
    # frame 2 has an empty silhouette in every camera: it cannot be observed at all
    cap = make_capture(tmp_path / "dark", cams=4, empty_masks={(i, 2) for i in range(4)})
    out = tmp_path / "t.npz"
    code, err = _main(capsys, "--capture", cap, "--out", out, *FAST)
    assert code == 3, err
    assert "tracking failed: frame 2" in err and "rerun the same command" in err
    assert "resume after frame 1" in err
    assert load_track(out).frames.tolist() == [0, 1]      # the frames done are kept
