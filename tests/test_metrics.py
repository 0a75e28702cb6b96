"""Metrics on cases with known answers."""
import numpy as np
import pytest

from elastic_mesh_capture.core import mesh as M
from elastic_mesh_capture.core import metrics as MT
from elastic_mesh_capture.core.capture import Camera, Rig


# -- helpers ---------------------------------------------------------------------------------
def look_at(C, W=160, H=120, f=150.0, name="cam"):
    C = np.asarray(C, dtype=np.float64)
    z = -C / np.linalg.norm(C)
    up = np.array([0, 0, 1.0]) if abs(z[2]) < 0.9 else np.array([0, 1.0, 0])
    x = np.cross(z, -up)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    return Camera(name, W, H, [[f, 0, (W - 1) / 2], [0, f, (H - 1) / 2], [0, 0, 1]], [], R, -R @ C)


def ring(n=6, radius=4.0, height=0.8, **kw):
    a = np.linspace(0, 2 * np.pi, n, endpoint=False)
    return Rig([look_at([radius * np.cos(t), radius * np.sin(t), height * (-1) ** i], name=f"c{i}", **kw)
                for i, t in enumerate(a)])


def rot_z(deg):
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def brute_force_distance(P, V, F):
    T = V[F]
    n, m = len(P), len(F)
    Pr = np.repeat(P, m, axis=0)
    Tr = np.tile(T, (n, 1, 1))
    return np.sqrt(MT._closest_on_triangles_robust(Pr, Tr[:, 0], Tr[:, 1], Tr[:, 2])[2].reshape(n, m).min(1))


def sagitta(V, F, R):
    """Largest depth of the faces below the sphere of radius R their vertices lie on."""
    n = M.face_normals(V, F)
    return R - np.abs(np.einsum("ij,ij->i", n, V[F[:, 0]])).min()


# -- exact closest points --------------------------------------------------------------------
def test_triangle_kernel_matches_robust_path_in_every_region():
    rng = np.random.default_rng(3)
    N = 20000
    T = rng.normal(size=(N, 3, 3))
    P = rng.normal(size=(N, 3)) * 2.0            # lands in all seven Voronoi regions
    q1, b1, d1 = MT._closest_on_triangles_robust(P, T[:, 0], T[:, 1], T[:, 2])
    q2, b2, d2 = MT._closest_on_triangles(P.T.copy(), T[:, 0].T.copy(), T[:, 1].T.copy(), T[:, 2].T.copy())
    assert np.abs(d1 - d2).max() < 1e-10
    assert np.abs(q1 - q2.T).max() < 1e-9
    # both agree with a dense sampling of the triangle (an upper bound that converges)
    s = rng.random((100_000, 2))
    s[s.sum(1) > 1] = 1 - s[s.sum(1) > 1]
    A, B, C = T[0]
    pts = A + s[:, :1] * (B - A) + s[:, 1:] * (C - A)
    for p in P[:10] - P[0] + A + rng.normal(0, 0.7, (10, 3)):
        dense = np.linalg.norm(pts - p, axis=1).min()
        exact = np.sqrt(MT._closest_on_triangles_robust(p[None], A[None], B[None], C[None])[2][0])
        assert exact <= dense + 1e-12 and dense - exact < 0.02 * np.linalg.norm(T[0] - T[0].mean(0), axis=1).max()


def test_degenerate_triangles_are_their_edges():
    A = np.array([[0.0, 0, 0]])
    B = np.array([[1.0, 0, 0]])
    C = np.array([[2.0, 0, 0]])                  # collinear: zero area
    P = np.array([[3.0, 1.0, 0.0]])
    q, b, d2 = MT._closest_on_triangles(P.T.copy(), A.T.copy(), B.T.copy(), C.T.copy())
    np.testing.assert_allclose(q.T, [[2.0, 0, 0]], atol=1e-12)
    assert abs(d2[0] - 2.0) < 1e-12


def test_closest_points_exact_vs_brute_force():
    rng = np.random.default_rng(1)
    V, F = M.icosphere(2)
    V = V * [1.0, 0.6, 1.3] + rng.normal(0, 0.03, V.shape)
    # a few huge, thin triangles far away exercise the size levels of the index
    V = np.vstack([V, [[3, -4, 0], [3, 4, 0], [3.01, 0, 6]]])
    F = np.vstack([F, [[len(V) - 3, len(V) - 2, len(V) - 1]]]).astype(np.int32)
    P = np.vstack([rng.normal(0, 1.2, (400, 3)), rng.normal(0, 6, (100, 3))])
    q, f, b = MT.closest_points_on_mesh(P, V, F)
    ref = brute_force_distance(P, V, F)
    np.testing.assert_allclose(np.linalg.norm(P - q, axis=1), ref, rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.einsum("ij,ijk->ik", b, V[F[f]]), q, atol=1e-12)
    assert (b >= 0).all() and np.allclose(b.sum(1), 1)
    np.testing.assert_allclose(MT.point_mesh_distance(P, V, F), ref, atol=1e-12)
    # one candidate to start with: the bounding-sphere certificate must find the rest
    q1, f1, b1 = MT.closest_points_on_mesh(P, V, F, k=1)
    np.testing.assert_allclose(np.linalg.norm(P - q1, axis=1), ref, rtol=0, atol=1e-12)



def test_points_near_mesh_matches_the_exact_distance():
    rng = np.random.default_rng(2)
    V, F = M.icosphere(2)
    V = V * [1.0, 0.6, 1.3] + rng.normal(0, 0.03, V.shape)
    V = np.vstack([V, [[3, -4, 0], [3, 4, 0], [3.01, 0, 6]]])      # a second size level
    F = np.vstack([F, [[len(V) - 3, len(V) - 2, len(V) - 1]]]).astype(np.int32)
    P = np.vstack([rng.normal(0, 1.2, (600, 3)), rng.normal(0, 6, (200, 3))])
    d = brute_force_distance(P, V, F)
    for dist in (0.02, 0.1, 0.5, 2.0):
        near = MT.points_near_mesh(P, V, F, dist)
        np.testing.assert_array_equal(near, d < dist)
        assert 0 < near.sum() < len(P)          # both answers occur at every distance
    # points closer to a triangle than to every centroid, right at the threshold's two sides
    P = np.array([[0.2, 0.2, 0.099], [0.2, 0.2, 0.101]])
    T = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], float)
    assert MT.points_near_mesh(P, T, [[0, 1, 2]], 0.1).tolist() == [True, False]
    # an index kept for repeated queries gives the same answers; another mesh's is refused
    index = MT.triangle_index(T, [[0, 1, 2]])
    for _ in range(2):
        assert MT.points_near_mesh(P, T, [[0, 1, 2]], 0.1, index=index).tolist() == [True, False]
    with pytest.raises(MT.MetricsError, match="the triangle index has 3 vertices and 1 faces"):
        MT.points_near_mesh(P, V, F, 0.1, index=index)


# -- surface distance ------------------------------------------------------------------------
def test_surface_distance_of_a_mesh_to_itself_is_zero():
    V, F = M.icosphere(3)
    V = V * [1.0, 0.7, 1.4]
    r = MT.surface_distance(V, F, V, F, samples=5000)
    for key in ("mean_ab", "mean_ba", "mean", "rms", "hausdorff"):
        assert r[key] < 1e-9, (key, r[key])


@pytest.mark.parametrize("d", [0.02, 0.1])
def test_surface_distance_between_concentric_spheres(d):
    r0 = 1.0
    Va, F = M.icosphere(4, r0)
    Vb, _ = M.icosphere(4, r0 + d)
    Vb = Vb @ rot_z(7.0).T                       # the tessellations do not line up
    Fb = M.icosphere(4)[1]
    ea, eb = sagitta(Va, F, r0), sagitta(Vb, Fb, r0 + d)
    r = MT.surface_distance(Va, F, Vb, Fb, samples=8000)
    # a point of A lies at radius in [r0 - ea, r0], B's surface in the shell [r0+d-eb, r0+d]:
    # every distance lies in [d - eb, d + ea]
    lo, hi = d - eb, d + ea
    assert lo - 1e-12 <= r["mean_ab"] <= hi + 1e-12
    assert lo - 1e-12 <= r["mean_ba"] <= hi + 1e-12
    assert lo - 1e-12 <= r["rms"] <= hi + 1e-12
    assert r["hausdorff"] <= hi + 1e-12
    assert hi - lo < 0.02                       # the bound is tight enough to mean something


def test_surface_distance_sampling_is_reproducible():
    V, F = M.icosphere(2)
    W = V * 1.1
    assert MT.surface_distance(V, F, W, F, samples=500, seed=4) == MT.surface_distance(V, F, W, F, samples=500, seed=4)


# -- correspondence drift --------------------------------------------------------------------
def _gt_sequence(n=4):
    V0, F = M.icosphere(3)
    V0 = V0 * [0.8, 1.0, 1.3]
    frames = [V0]
    for t in range(1, n):
        bend = V0.copy()
        bend[:, 0] += 0.1 * t * np.sin(2 * V0[:, 2])        # non-rigid
        frames.append(bend @ rot_z(10 * t).T + [0.05 * t, 0, 0])
    return frames, F


def test_ground_truth_scored_against_itself_has_zero_drift():
    frames, F = _gt_sequence()
    binding = MT.bind_to_surface(frames[0], frames[0], F)
    for Vt in frames:
        assert MT.correspondence_drift(Vt, binding, Vt, F).max() < 1e-12


def test_rigid_shift_gives_exactly_that_drift():
    frames, F = _gt_sequence()
    binding = MT.bind_to_surface(frames[0], frames[0], F)
    shift = np.array([0.03, -0.04, 0.12])                    # |shift| = 0.13
    for Vt in frames:
        drift = MT.correspondence_drift(Vt + shift, binding, Vt, F)
        np.testing.assert_allclose(drift, 0.13, rtol=0, atol=1e-12)
    # a static "tracker" while the truth moves rigidly by the shift
    drift = MT.correspondence_drift(frames[0], binding, frames[0] + shift, F)
    np.testing.assert_allclose(drift, 0.13, rtol=0, atol=1e-12)


def test_drift_ties_off_surface_vertices_to_their_closest_point():
    frames, F = _gt_sequence(2)
    Vn = M.vertex_normals(frames[0], F)
    V_track0 = frames[0][::7] + 0.01 * Vn[::7]               # 1 cm outside the surface
    binding = MT.bind_to_surface(V_track0, frames[0], F)
    d0 = MT.correspondence_drift(V_track0, binding, frames[0], F)
    assert np.all(d0 <= 0.01 + 1e-12) and np.all(d0 > 0.008)
    with pytest.raises(MT.MetricsError, match="vertices"):
        MT.correspondence_drift(frames[0], binding, frames[1], F)


def test_drift_components_split_a_known_offset_across_and_along_a_plane():
    # a flat ground truth (two triangles in z = 0) and vertices bound on it, then moved by a
    # known amount across (z) and along (x, y) the plane
    V_gt = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], float)
    F_gt = np.array([[0, 1, 2], [0, 2, 3]], np.int32)
    P = np.array([[0.2, 0.1, 0.0], [0.7, 0.4, 0.0], [0.3, 0.8, 0.0]])
    binding = MT.bind_to_surface(P, V_gt, F_gt)
    move = np.array([[0.03, -0.04, 0.0], [0.0, 0.0, -0.02], [0.06, 0.08, 0.05]])
    across, along = MT.drift_components(P + move, binding, V_gt, F_gt)
    np.testing.assert_allclose(across, [0.0, 0.02, 0.05], atol=1e-12)
    np.testing.assert_allclose(along, [0.05, 0.0, 0.10], atol=1e-12)
    # the parts add in quadrature to the drift, also on a curved surface that moves
    frames, F = _gt_sequence(3)
    Vn = M.vertex_normals(frames[0], F)
    V_track0 = frames[0][::5] + 0.01 * Vn[::5]
    binding = MT.bind_to_surface(V_track0, frames[0], F)
    Vt = frames[2][::5] + np.array([0.01, 0.0, -0.02])
    across, along = MT.drift_components(Vt, binding, frames[2], F)
    np.testing.assert_allclose(np.hypot(across, along),
                               MT.correspondence_drift(Vt, binding, frames[2], F), atol=1e-12)
    # at frame 0 the vertices 1 cm outside are off the surface, not slid along it
    across0, along0 = MT.drift_components(V_track0, binding, frames[0], F)
    assert np.all(across0 > 0.008) and np.median(along0) < 0.1 * np.median(across0)
    with pytest.raises(MT.MetricsError, match="vertices"):
        MT.drift_components(frames[0], binding, frames[1], F)


# -- silhouette IoU ----------------------------------------------------------------------------
def test_mesh_exactly_inside_its_own_mask_gives_iou_one():
    V, F = M.icosphere(3)
    rig = ring(4)
    for cam in rig:
        mask = MT.silhouette_coverage(V, F, cam, supersample=4)
        assert 0 < mask.sum() and ((mask > 0) & (mask < 1)).any()      # fractional edge pixels
        assert MT.silhouette_iou(V, F, cam, mask) == 1.0
        shifted = np.roll(mask, 1, axis=1)
        assert MT.silhouette_iou(V, F, cam, shifted) < 0.98
    masks = {c.name: MT.silhouette_coverage(V, F, c) > 0.5 for c in rig}
    ious = MT.silhouette_ious(V, F, rig, masks)
    assert list(ious) == rig.names and all(0.95 < v < 1.0 for v in ious.values())


def test_pixel_centre_iou_against_a_binary_mask_is_the_general_formula():
    """silhouette_iou with supersample=1 and a 0/1 mask counts pixels instead of building
    float images (the tracker's per-frame diagnostics): the same float as the general path."""
    V, F = M.icosphere(3)
    V = V * [1.0, 0.6, 1.3]
    rng = np.random.default_rng(2)
    for cam in ring(4):
        cov = MT.silhouette_coverage(V, F, cam, supersample=1)
        noisy = (cov > 0) ^ (rng.random(cov.shape) < 0.02)
        for mask in (noisy, noisy.astype(np.uint8), np.dstack([noisy.astype(np.uint8)] * 3)):
            want = MT._soft_iou(cov, MT._mask_to_float(mask, cam))
            got = MT.silhouette_iou(V, F, cam, mask, supersample=1)
            assert 0.5 < got < 0.99 and got == want
        # 0/255 and fractional masks take the general path
        assert MT._binary_mask(noisy.astype(np.uint8) * 255, cam) is None
        assert MT._binary_mask(noisy * 0.5, cam) is None
        assert MT._binary_mask(noisy.astype(np.int8) - 1, cam) is None    # -1 is not 0 or 1
    empty = np.zeros((cam.height, cam.width), bool)
    assert np.isnan(MT.silhouette_iou(V + 100.0, F, cam, empty, supersample=1))


def test_closed_mesh_coverage_is_the_same_from_its_front_faces_alone():
    """What the tracker's IoU diagnostics rely on: a closed, consistently oriented mesh covers
    the same pixels with its back faces culled, folded and in either orientation (a ray that
    meets it crosses it inwards as often as outwards)."""
    V, F = M.icosphere(3)
    V = V * [1.0, 0.5, 1.4]
    V = V + 0.25 * np.sin(3 * V[:, [1, 2, 0]])           # bumps that hide parts of the surface
    for faces in (F, F[:, ::-1]):
        assert M.is_manifold(faces)
        for cam in ring(5):
            full = MT.silhouette_coverage(V, faces, cam, supersample=2)
            culled = MT.silhouette_coverage(V, faces, cam, supersample=2, cull_backfaces=True)
            assert full.sum() > 100
            np.testing.assert_array_equal(culled, full)
    # an open mesh is not covered by its front faces alone: the inside of the cut shows
    keep = V[F].mean(1)[:, 0] < 0.5
    cam = look_at([4, 0, 0])
    assert (MT.silhouette_coverage(V, F[keep], cam, 2, cull_backfaces=True).sum()
            < MT.silhouette_coverage(V, F[keep], cam, 2).sum())


def _square_coverage(x0, x1, y0, y1, W, H):
    """Exact fraction of each pixel ([x-0.5, x+0.5] x [y-0.5, y+0.5]) inside the rectangle."""
    cx = np.clip(np.minimum(np.arange(W) + 0.5, x1) - np.maximum(np.arange(W) - 0.5, x0), 0, 1)
    cy = np.clip(np.minimum(np.arange(H) + 0.5, y1) - np.maximum(np.arange(H) - 0.5, y0), 0, 1)
    return np.outer(cy, cx)


def test_iou_of_two_offset_squares_matches_the_analytic_value():
    W, H, f = 96, 80, 100.0
    cam = Camera("front", W, H, [[f, 0, 0], [0, f, 0], [0, 0, 1]], [], np.eye(3), [0, 0, 5.0])
    # world square -> pixel square [x0, x0 + s] x [y0, y0 + s] (u = f X / 5)
    x0, y0, s = 12.3, 9.7, 41.0
    X = np.array([[x0, y0], [x0 + s, y0], [x0 + s, y0 + s], [x0, y0 + s]]) * 5.0 / f
    V = np.hstack([X, np.zeros((4, 1))])
    F = np.array([[0, 1, 2], [0, 2, 3]], dtype=np.int32)
    cov = MT.silhouette_coverage(V, F, cam, supersample=4)
    assert abs(cov.sum() - s * s) / (s * s) < 0.01
    for dx, dy in ((5.6, 3.3), (0.5, 0.0), (20.25, 11.5)):
        mask = _square_coverage(x0 + dx, x0 + dx + s, y0 + dy, y0 + dy + s, W, H)
        inter = (s - dx) * (s - dy)
        analytic = inter / (2 * s * s - inter)
        iou = MT.silhouette_iou(V, F, cam, mask)
        assert abs(iou - analytic) / analytic < 0.01, (dx, dy, iou, analytic)
    # uint8 0/255 masks are read as fractions of 255
    m8 = (_square_coverage(x0, x0 + s, y0, y0 + s, W, H) > 0.5).astype(np.uint8) * 255
    assert MT.silhouette_iou(V, F, cam, m8) > 0.95


def test_bad_mask_names_the_camera():
    V, F = M.icosphere(1)
    cam = look_at([4, 0, 0], name="left")
    with pytest.raises(MT.MetricsError, match="left"):
        MT.silhouette_iou(V, F, cam, np.zeros((10, 10), bool))
    with pytest.raises(MT.MetricsError, match="left"):
        MT.silhouette_iou(V, F, cam, np.full((cam.height, cam.width), 2.0))


# -- texture error -----------------------------------------------------------------------------
def _texture(n):
    """Smooth RGB texture (0..255) on the unit sphere's body-frame directions n (N, 3)."""
    x, y, z = n.T
    return np.stack([128 + 90 * np.sin(5 * x + 2 * y), 128 + 90 * np.sin(4 * y - 3 * z),
                     128 + 90 * np.cos(6 * z + x)], axis=1)


def _photograph(cam, R_body):
    """Image of the unit sphere carrying _texture, rotated by R_body (analytic ray casting)."""
    xs, ys = np.meshgrid(np.arange(cam.width), np.arange(cam.height))
    d = cam.ray_directions(np.stack([xs.ravel(), ys.ravel()], 1).astype(float))
    C = cam.center
    b = d @ C
    disc = b * b - (C @ C - 1.0)
    hit = disc > 0
    t = -b[hit] - np.sqrt(disc[hit])
    X = C + t[:, None] * d[hit]
    img = np.zeros((cam.height * cam.width, 3))
    img[hit] = _texture(X @ R_body)                  # body frame: R_body^T X
    return np.clip(np.rint(img), 0, 255).astype(np.uint8).reshape(cam.height, cam.width, 3)


def test_texture_error_prefers_the_mesh_that_moves_with_the_surface():
    rig = ring(6)
    V0, F = M.icosphere(4)
    R1 = rot_z(12.0)
    img_t = {c.name: _photograph(c, np.eye(3)) for c in rig}
    img_t1 = {c.name: _photograph(c, R1) for c in rig}
    tracked = MT.texture_error(V0, V0 @ R1.T, F, rig, img_t, img_t1, details=True)
    static = MT.texture_error(V0, V0, F, rig, img_t, img_t1, details=True)
    mean_blend = MT.texture_error(V0, V0 @ R1.T, F, rig, img_t, img_t1, blend="mean")
    assert tracked["pixels"] > 5000 and tracked["unseen"] < 0.01 * tracked["pixels"]
    assert tracked["mse"] < 5.0                      # resampling and tessellation only
    assert static["mse"] > 100 * tracked["mse"]      # slid texture
    assert mean_blend < 15.0
    # float images in [0, 1] give the same number
    f_t = {k: v / 255.0 for k, v in img_t.items()}
    f_t1 = {k: v / 255.0 for k, v in img_t1.items()}
    assert abs(MT.texture_error(V0, V0 @ R1.T, F, rig, f_t, f_t1) - tracked["mse"]) < 1e-3
    with pytest.raises(MT.MetricsError, match="c3"):
        MT.texture_error(V0, V0, F, rig, {k: v for k, v in img_t.items() if k != "c3"}, img_t1)


# -- mesh sanity and cost ------------------------------------------------------------------------
def test_self_intersections_and_topology():
    V, F = M.icosphere(2)
    assert MT.self_intersection_count(V, F) == 0
    V2 = np.vstack([V, V + [1.0, 0, 0]])
    F2 = np.vstack([F, F + len(V)]).astype(np.int32)
    assert MT.self_intersection_count(V2, F2) > 0
    assert MT.topology_constant([F, F.copy(), F.copy()])
    assert MT.topology_constant([])
    G = F.copy()
    G[0] = G[0, ::-1]
    assert not MT.topology_constant([F, F, G])
    assert not MT.topology_constant([F, F2])


def test_stopwatch_and_peak_memory():
    import time

    sw = MT.Stopwatch()
    for _ in range(3):
        with sw.stage("a"):
            time.sleep(0.01)
    with MT.stage_timer("b", sw):
        pass
    assert sw.count == {"a": 3, "b": 1}
    assert 0.03 <= sw.total["a"] < 1.0 and abs(sw.mean("a") - sw.total["a"] / 3) < 1e-12
    assert list(sw.summary()) == ["a", "b"]
    peak = MT.peak_memory_mb()
    assert peak > 1
    try:
        hwm = next(float(l.split()[1]) / 1024 for l in open("/proc/self/status") if l.startswith("VmHWM:"))
    except OSError:
        pytest.skip("no /proc/self/status to compare with")
    assert abs(peak - hwm) < 0.05 * hwm + 2, (peak, hwm)


def test_texture_error_of_a_still_scene_is_zero_with_many_pixels():
    # one camera, > 32767 covered pixels (cv2.remap's map size limit must be handled)
    cam = look_at([3.0, 0, 0], W=256, H=256, f=330.0, name="solo")
    V, F = M.icosphere(4)
    img = _photograph(cam, np.eye(3))
    r = MT.texture_error(V, V, F, [cam], {"solo": img}, {"solo": img}, details=True)
    assert r["pixels"] > 32767
    assert r["mse"] < 0.05
