"""Camera projection and undistortion follow OpenCV exactly; footage patterns resolve by value."""
import cv2
import numpy as np
import pytest

from conftest import shared_data
from elastic_mesh_capture.core.capture import Camera, Rig, undistort_image, undistort_points
from elastic_mesh_capture.core.capture_file import CaptureError, parse_frame_range
from elastic_mesh_capture.core.frames import FootageError, FrameSource, expand_pattern


def _random_camera(rng, dist):
    rvec = rng.normal(size=3) * 0.3
    R, _ = cv2.Rodrigues(rvec)
    K = np.array([[812.3, 0.0, 330.2], [0, 798.1, 251.9], [0, 0, 1]])
    return Camera("c", 640, 480, K, dist, R, [0.1, -0.2, 4.0])


@pytest.mark.parametrize("dist", [
    [],
    [-0.21, 0.05, 0.001, -0.0007],
    [-0.21, 0.05, 0.001, -0.0007, 0.01],
    [-0.21, 0.05, 0.001, -0.0007, 0.01, 0.02, -0.01, 0.003],
    [-0.21, 0.05, 0.001, -0.0007, 0.01, 0.02, -0.01, 0.003, 0.001, -0.002, 0.0005, 0.0015],
])
def test_project_matches_cv2(dist):
    rng = np.random.default_rng(1)
    cam = _random_camera(rng, dist)
    X = rng.uniform(-1, 1, size=(500, 3))
    uv = cam.project(X)
    rvec, _ = cv2.Rodrigues(cam.R)
    ref, _ = cv2.projectPoints(X, rvec, cam.t, cam.K, np.asarray(dist, float) if len(dist) else None)
    np.testing.assert_allclose(uv, ref.reshape(-1, 2), atol=1e-9)


def _distort_whole_formula(x, y, d):
    """OpenCV's distortion model written out term by term, zero coefficients included."""
    k1, k2, p1, p2, k3, k4, k5, k6, s1, s2, s3, s4 = d
    r2 = x * x + y * y
    r4 = r2 * r2
    r6 = r4 * r2
    radial = (1 + k1 * r2 + k2 * r4 + k3 * r6) / (1 + k4 * r2 + k5 * r4 + k6 * r6)
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x) + s1 * r2 + s2 * r4
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y + s3 * r2 + s4 * r4
    return xd, yd


def test_distortion_skipping_zero_terms_is_the_whole_formula_bit_for_bit():
    from elastic_mesh_capture.core.capture import _distort_normalized

    rng = np.random.default_rng(7)
    x, y = rng.normal(0, 0.6, 5000), rng.normal(0, 0.6, 5000)
    full = rng.normal(0, 0.1, 12)
    patterns = [np.zeros(12, bool), np.ones(12, bool)] + [rng.random(12) < 0.4 for _ in range(40)]
    for on in patterns:
        d = np.where(on, full, 0.0)
        for ours, ref in zip(_distort_normalized(x, y, d), _distort_whole_formula(x, y, d)):
            assert np.array_equal(ours, ref), f"coefficients {np.flatnonzero(on)}"
    assert not np.array_equal(_distort_normalized(x, y, full)[0], x)


def test_points_behind_camera_are_nan():
    cam = Camera("c", 100, 100, [[100, 0, 49.5], [0, 100, 49.5], [0, 0, 1]])
    uv = cam.project([[0, 0, 1], [0, 0, -1]])
    assert np.all(np.isfinite(uv[0])) and np.all(np.isnan(uv[1]))


def test_undistort_points_inverts_projection_and_matches_cv2():
    rng = np.random.default_rng(2)
    dist = [-0.2, 0.04, 0.001, -0.0008, 0.005]
    cam = _random_camera(rng, dist)
    X = rng.uniform(-0.8, 0.8, size=(300, 3))
    uv = cam.project(X)
    xn = undistort_points(uv, cam)
    Xc = cam.to_camera(X)
    np.testing.assert_allclose(xn, Xc[:, :2] / Xc[:, 2:], atol=1e-9)
    ref = cv2.undistortPointsIter(uv.reshape(-1, 1, 2), cam.K, np.asarray(dist), None, None,
                                  (cv2.TERM_CRITERIA_COUNT, 20, 0)).reshape(-1, 2)
    np.testing.assert_allclose(xn, ref, atol=1e-7)


def test_skew_is_applied_as_in_the_pinhole_model():
    # cv2.projectPoints ignores K[0,1]; calibrations that carry skew (dome-lkB) need it.
    K = np.array([[800.0, -0.8, 320.0], [0, 801.0, 240.0], [0, 0, 1]])
    cam = Camera("s", 640, 480, K)
    X = np.array([[0.3, 0.4, 2.0]])
    h = K @ X[0]
    np.testing.assert_allclose(cam.project(X)[0], h[:2] / h[2], atol=1e-12)
    np.testing.assert_allclose(undistort_points(cam.project(X), cam)[0], X[0, :2] / X[0, 2], atol=1e-12)


def test_undistort_image_matches_cv2():
    rng = np.random.default_rng(3)
    cam = _random_camera(rng, [-0.25, 0.06, 0.001, 0.0005, 0.0])
    img = (rng.uniform(0, 255, size=(480, 640, 3))).astype(np.uint8)
    img = cv2.GaussianBlur(img, (9, 9), 3)
    ours = undistort_image(img, cam)
    ref = cv2.undistort(img, cam.K, cam.dist_coeffs())
    diff = np.abs(ours.astype(int) - ref.astype(int))
    assert diff.max() <= 1


def test_camera_rejects_bad_rotation_and_K():
    with pytest.raises(ValueError, match="not a rotation"):
        Camera("bad", 10, 10, np.eye(3), R=np.diag([1, 1, -1]))
    with pytest.raises(ValueError, match="fx, fy > 0"):
        Camera("bad", 10, 10, np.diag([0.0, 1.0, 1.0]))


def test_rig_names_unique_and_lookup():
    c = Camera("a", 10, 10, np.eye(3))
    with pytest.raises(ValueError, match="appears twice"):
        Rig([c, c])
    r = Rig([c, c.with_(name="b")])
    assert r["b"].name == "b" and r.names == ["a", "b"]
    with pytest.raises(KeyError, match="no camera named 'z'"):
        r["z"]


def test_frame_pattern_tolerates_padding(tmp_path):
    (tmp_path / "m").mkdir()
    for n in ["lkB_0009_seg.png", "lkB_00010_seg.png", "lkB_0000_seg.png"]:
        cv2.imwrite(str(tmp_path / "m" / n), np.zeros((4, 4), np.uint8))
    src = FrameSource("m/lkB_{camera:04d}_seg.png", root=tmp_path, kind="masks")
    assert src.path("10").endswith("lkB_00010_seg.png")
    assert src.path("9").endswith("lkB_0009_seg.png")
    assert src.kind_of("0") == "still"
    with pytest.raises(FootageError, match="camera '3'"):
        src.path("3")


def test_frame_sequence_with_offset_and_missing_frame(tmp_path):
    for cam in (1, 2):
        d = tmp_path / f"cam{cam}"
        d.mkdir()
        for f in (0, 1, 2, 10):
            cv2.imwrite(str(d / f"{f:05d}.png"), np.full((4, 5), f, np.uint8))
    src = FrameSource("cam{camera}/{frame:05d}.png", root=tmp_path, camera_offset=1)
    assert src.frames("0") == [0, 1, 2, 10]
    assert src.read("1", 10)[0, 0] == 10
    with pytest.raises(FootageError, match=r"camera '0': frame 5 is missing"):
        src.read("0", 5)
    assert expand_pattern("cam{camera}/{frame:05d}.png", "0", 7, 1) == "cam1/00007.png"


def test_rgb_read_is_the_channels_reversed_and_contiguous(tmp_path):
    rng = np.random.default_rng(4)
    for i, (dtype, ch) in enumerate(((np.uint8, 3), (np.uint8, 4), (np.uint16, 3), (np.uint16, 4))):
        top = np.iinfo(dtype).max
        bgr = (rng.random((6, 7, ch)) * top).astype(dtype)
        cv2.imwrite(str(tmp_path / f"c{i}.png"), bgr)
        src = FrameSource(f"c{i}.png", root=tmp_path)
        got = src.read("0", rgb=True)
        want = bgr[..., [2, 1, 0, 3][:ch]]
        assert got.dtype == dtype and got.flags["C_CONTIGUOUS"]
        np.testing.assert_array_equal(got, want)
        np.testing.assert_array_equal(src.read("0"), bgr)         # as decoded without rgb
    # dtypes OpenCV does not convert are gathered, also contiguous
    from elastic_mesh_capture.core.frames import _bgr_to_rgb
    a = rng.random((5, 4, 3))
    b = _bgr_to_rgb(a)
    assert b.flags["C_CONTIGUOUS"] and np.array_equal(b, a[..., ::-1])


def test_video_source(tmp_path):
    path = tmp_path / "c0.avi"
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10, (32, 24))
    assert w.isOpened()
    for f in range(5):
        w.write(np.full((24, 32, 3), 40 * f, np.uint8))
    w.release()
    src = FrameSource("{camera}.avi", root=tmp_path, video_start=100)
    assert src.kind_of("c0") == "video"
    assert src.frames("c0") == [100, 101, 102, 103, 104]
    for f in (103, 101):  # random access both ways
        assert abs(int(src.read("c0", f).mean()) - 40 * (f - 100)) <= 3
    with pytest.raises(FootageError, match="outside the video"):
        src.read("c0", 105)


def test_parse_frame_range():
    assert parse_frame_range("3-7") == (3, 7)
    assert parse_frame_range("5") == (5, 5)
    assert parse_frame_range([0, 9]) == (0, 9)
    with pytest.raises(CaptureError):
        parse_frame_range("7-3")


def test_dome_masks_resolve_with_inconsistent_padding():
    root = shared_data("dome-lkB")
    masks = FrameSource("masks/lkB_{camera:04d}_segmented.png", root=root, kind="masks")
    images = FrameSource("images/lkB_{camera:05d}.png", root=root, camera_offset=1)
    for cam in map(str, range(20)):
        m = masks.read(cam)
        im = images.read(cam)
        assert m.shape[:2] == im.shape[:2] == (768, 1024)
    assert masks.path("10").endswith("lkB_00010_segmented.png")
    assert images.path("0").endswith("lkB_00001.png")


def test_undistort_points_stops_early_and_uses_a_guess():
    """The early exit and the initial guess give the same answer as the full iteration, and a
    NaN pixel does not stop the others from converging."""
    cam = Camera("c", K=[[800, 0, 320], [0, 800, 240], [0, 0, 1]], width=640, height=480,
                 dist=[-0.25, 0.08, 0.001, -0.0005, 0.0])
    rng = np.random.default_rng(3)
    X = np.column_stack([rng.uniform(-0.35, 0.35, (200, 2)), np.ones(200)])
    uv = cam.project(X)
    full = undistort_points(uv, cam, iterations=200, tol=0.0)
    np.testing.assert_allclose(undistort_points(uv, cam), full, atol=1e-10)
    guess = X[:, :2] / X[:, 2:] + rng.normal(0, 1e-3, (200, 2))
    np.testing.assert_allclose(undistort_points(uv, cam, initial=guess), full, atol=1e-10)
    np.testing.assert_allclose(full, X[:, :2], atol=1e-9)
    uv2 = uv.copy()
    uv2[0] = np.nan
    out = undistort_points(uv2, cam)
    assert np.all(np.isnan(out[0]))
    np.testing.assert_allclose(out[1:], full[1:], atol=1e-10)


def test_radial_only_undistortion_is_the_full_model_bit_for_bit():
    """With radial coefficients alone the iteration skips the model's zero terms: the values
    are those of the full formula, to the last bit (and the radial path is taken: a tangential
    coefficient changes the answer)."""
    cam = Camera("c", K=[[800, 0, 320], [0, 800, 240], [0, 0, 1]], width=640, height=480,
                 dist=[-0.25, 0.08, 0.0, 0.0, 0.01])
    rng = np.random.default_rng(5)
    uv = rng.uniform([0, 0], [640, 480], (300, 2))
    k1, k2, p1, p2, k3, k4, k5, k6, s1, s2, s3, s4 = cam.dist
    assert not any((p1, p2, k4, k5, k6, s1, s2, s3, s4))
    K = cam.K
    y0 = (uv[:, 1] - K[1, 2]) / K[1, 1]
    x0 = (uv[:, 0] - K[0, 2] - K[0, 1] * y0) / K[0, 0]
    x, y = x0.copy(), y0.copy()
    for _ in range(7):                       # the full model, as it was written
        r2 = x * x + y * y
        icdist = (1 + ((k6 * r2 + k5) * r2 + k4) * r2) / (1 + ((k3 * r2 + k2) * r2 + k1) * r2)
        dx = 2 * p1 * x * y + p2 * (r2 + 2 * x * x) + s1 * r2 + s2 * r2 * r2
        dy = p1 * (r2 + 2 * y * y) + 2 * p2 * x * y + s3 * r2 + s4 * r2 * r2
        x, y = (x0 - dx) * icdist, (y0 - dy) * icdist
    got = undistort_points(uv, cam, iterations=7, tol=-1.0)
    assert np.array_equal(got, np.stack([x, y], axis=1))
    tangential = cam.with_(dist=[-0.25, 0.08, 1e-4, 0.0, 0.01])
    assert not np.array_equal(undistort_points(uv, tangential, iterations=7, tol=-1.0), got)
