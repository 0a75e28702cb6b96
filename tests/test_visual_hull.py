"""Visual hull, marching tetrahedra and isotropic remeshing, on synthetic data.

A unit sphere at the origin is seen by 8 cameras that look at its centre, so its silhouette in
each is an exact disk of radius f r / sqrt(D^2 - r^2) around the principal point.
"""
import numpy as np
import pytest

from elastic_mesh_capture.core.capture import Camera, Rig
from elastic_mesh_capture.core.marching_cubes import marching_tetrahedra
from elastic_mesh_capture.core.mesh import (euler_characteristic, icosphere, is_manifold,
                                             is_watertight, mesh_volume)
from elastic_mesh_capture.core.remesh import closest_points_on_mesh, edge_length_cv, isotropic_remesh
from elastic_mesh_capture.core.visual_hull import (HullError, hull_bounds, hull_mesh,
                                                    silhouette_distance, visual_hull,
                                                    visual_hull_mesh)

W, H, FOC, DIST, RADIUS = 160, 120, 150.0, 4.0, 1.0


def look_at(name, centre, target=(0.0, 0.0, 0.0), up=(0.0, 0.0, 1.0)):
    c = np.asarray(centre, float)
    z = np.asarray(target, float) - c
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-6:
        x = np.cross(z, (0.0, 1.0, 0.0))
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    K = [[FOC, 0, (W - 1) / 2], [0, FOC, (H - 1) / 2], [0, 0, 1]]
    return Camera(name, W, H, K, [], R, -R @ c)


def sphere_rig(n=8):
    # Directions spread over the sphere (a Fibonacci spiral), all at distance DIST.
    i = np.arange(n) + 0.5
    phi = np.arccos(1 - 2 * i / n)
    theta = np.pi * (1 + 5 ** 0.5) * i
    d = np.stack([np.cos(theta) * np.sin(phi), np.sin(theta) * np.sin(phi), np.cos(phi)], 1)
    return Rig([look_at(f"cam{k}", DIST * d[k]) for k in range(n)], source="synthetic")


def disk_mask(cam):
    rho = FOC * RADIUS / np.sqrt(DIST ** 2 - RADIUS ** 2)
    v, u = np.mgrid[0:H, 0:W]
    return (u - cam.cx) ** 2 + (v - cam.cy) ** 2 <= rho ** 2


@pytest.fixture(scope="module")
def rig():
    return sphere_rig()


@pytest.fixture(scope="module")
def masks(rig):
    return [disk_mask(c) for c in rig]


@pytest.fixture(scope="module")
def hull(rig, masks):
    vol = visual_hull(masks, rig, resolution=40)
    V, F = hull_mesh(vol)
    return vol, V, F


def exact_hull_margin(V, rig):
    """Per vertex, the pixel distance to the exact hull's surface: min over cameras of
    (disk radius - distance of the projection from the disk centre)."""
    rho = FOC * RADIUS / np.sqrt(DIST ** 2 - RADIUS ** 2)
    m = np.full(len(V), np.inf)
    for c in rig:
        uv = c.project(V)
        m = np.minimum(m, rho - np.hypot(uv[:, 0] - c.cx, uv[:, 1] - c.cy))
    return m


# -- marching tetrahedra -----------------------------------------------------------------------
def test_marching_tetrahedra_sphere_volume_and_topology():
    g = np.linspace(-1.3, 1.3, 41)
    X, Y, Z = np.meshgrid(g, g, g, indexing="ij")
    V, F = marching_tetrahedra(1 - np.sqrt(X ** 2 + Y ** 2 + Z ** 2), 0.0, g[1] - g[0], g[0])
    assert is_watertight(F) and is_manifold(F)
    assert euler_characteristic(F) == 2
    assert mesh_volume(V, F) == pytest.approx(4 / 3 * np.pi, rel=0.02)   # outward orientation
    assert np.abs(np.linalg.norm(V, axis=1) - 1).max() < 0.01


def test_marching_tetrahedra_random_field_is_manifold():
    rng = np.random.default_rng(3)
    V, F = marching_tetrahedra(rng.random((14, 15, 16)), 0.5)
    assert is_watertight(F) and is_manifold(F)
    # The field touches the volume border: the surface still closes.
    V, F = marching_tetrahedra(np.ones((4, 4, 4)), 0.5)
    assert is_watertight(F) and is_manifold(F) and euler_characteristic(F) == 2
    V, F = marching_tetrahedra(np.zeros((4, 4, 4)), 0.5)
    assert len(F) == 0


# -- silhouettes and bounds --------------------------------------------------------------------
def test_silhouette_distance_sign_and_crop():
    m = np.zeros((40, 50), bool)
    m[10:30, 15:35] = True
    D = silhouette_distance(m)
    assert D[20, 25] == pytest.approx(9.5) and D[20, 5] == pytest.approx(-9.5)
    assert (D > 0).sum() == m.sum()
    Dc = silhouette_distance(m, max_distance=4)
    assert np.allclose(Dc[m], D[m]) and Dc.min() == -4


@pytest.mark.parametrize("cv_threads", [1, 2, 4])
def test_silhouette_distance_is_exact_whatever_opencv_threads(cv_threads):
    # OpenCV's precise distance transform is off by an ulp at many pixels of a large enough
    # image when it runs on one thread: the distances must still be the correctly rounded
    # Euclidean ones, as scipy's exact transform gives them, so that the hull does not
    # depend on the machine's CPU count
    import cv2
    from scipy import ndimage

    yy, xx = np.mgrid[:300, :400]
    m = ((xx - 150) ** 2 + (yy - 140) ** 2 < 90 ** 2) | ((xx - 280) ** 2 / 3 + (yy - 200) ** 2 < 70 ** 2)
    m[40:60, 300:390] = True
    m[120:125, 100:200] = False
    want = np.where(m, ndimage.distance_transform_edt(m).astype(np.float32) - 0.5,
                    0.5 - ndimage.distance_transform_edt(~m).astype(np.float32))
    before = cv2.getNumThreads()
    cv2.setNumThreads(cv_threads)
    try:
        got = silhouette_distance(m)
    finally:
        cv2.setNumThreads(before)
    assert got.dtype == np.float32
    assert np.array_equal(got, want.astype(np.float32))


def test_bounds_contain_the_sphere_and_are_tight(rig, masks):
    lo, hi = hull_bounds(masks, rig)
    assert np.all(lo <= -RADIUS) and np.all(hi >= RADIUS)
    assert np.all(lo > -1.6 * RADIUS) and np.all(hi < 1.6 * RADIUS)


# -- the hull ----------------------------------------------------------------------------------
def test_hull_is_closed_manifold_and_contains_the_sphere(hull, rig):
    vol, V, F = hull
    assert is_watertight(F) and is_manifold(F) and euler_characteristic(F) == 2
    r = np.linalg.norm(V, axis=1)
    assert r.min() > RADIUS - 0.25 * vol.voxel_size          # contains the sphere
    # On the exact visual hull (the intersection of the 8 cones) to a fraction of a pixel ...
    assert np.abs(exact_hull_margin(V, rig)).max() < 0.75
    # ... which is within a few voxels of the sphere.
    assert r.max() < RADIUS + 4 * vol.voxel_size
    # Coarse-to-fine: far fewer exact evaluations than grid points.
    assert vol.stats["exact"] < 0.5 * vol.field.size


def test_hull_respects_lens_distortion(rig):
    cams = [c.with_(dist=[-0.2, 0.05]) for c in rig]
    drig = Rig(cams)
    # Distort the disk masks: a pixel is inside when its undistorted ray hits the disk.
    from elastic_mesh_capture.core.capture import undistort_points
    v, u = np.mgrid[0:H, 0:W]
    uv = np.stack([u.ravel(), v.ravel()], 1).astype(float)
    rho = RADIUS / np.sqrt(DIST ** 2 - RADIUS ** 2)
    masks = [(np.hypot(*undistort_points(uv, c).T) <= rho).reshape(H, W) for c in drig]
    V, F = hull_mesh(visual_hull(masks, drig, resolution=40))
    assert is_watertight(F) and is_manifold(F)
    assert np.abs(np.linalg.norm(V, axis=1).min() - RADIUS) < 0.05


def test_tolerance_survives_one_bad_mask(rig, masks):
    bad = [m.copy() for m in masks]
    bad[3][:, : W // 2 + 5] = False                          # half the silhouette lost
    V0, F0 = hull_mesh(visual_hull(bad, rig, resolution=32))
    assert np.linalg.norm(V0, axis=1).min() < 0.5 * RADIUS   # k = 0: carved into the sphere
    vol = visual_hull(bad, rig, resolution=32, tolerance=1)
    V1, F1 = hull_mesh(vol)
    assert is_watertight(F1) and is_manifold(F1)
    assert np.linalg.norm(V1, axis=1).min() > RADIUS - 0.25 * vol.voxel_size


# -- errors ------------------------------------------------------------------------------------
def test_empty_mask_names_the_camera(rig, masks):
    bad = list(masks)
    bad[2] = np.zeros_like(bad[2])
    with pytest.raises(HullError, match=r"camera 'cam2', frame 7: the mask is empty"):
        visual_hull(bad, rig, frame=7)


def test_mask_size_mismatch_names_the_camera(rig, masks):
    bad = list(masks)
    bad[5] = np.ones((H, W + 1), bool)
    with pytest.raises(HullError, match=r"camera 'cam5'.*161x120.*160x120"):
        visual_hull(bad, rig)
    with pytest.raises(HullError, match="7 masks given for 8 cameras"):
        visual_hull(masks[:7], rig)


def test_camera_that_sees_nothing(rig, masks):
    # A camera facing away from the others' volume: its cone misses theirs.
    away = look_at("away", (0.0, 0.0, 10.0), target=(0.0, 0.0, 20.0))
    r2 = Rig(list(rig) + [away])
    m2 = list(masks) + [disk_mask(away)]
    with pytest.raises(HullError, match=r"empty visual hull.*without camera 'away'"):
        visual_hull(m2, r2)
    # Given bounds that camera cannot see: it is named.
    with pytest.raises(HullError, match=r"camera 'away' sees nothing"):
        visual_hull(m2, r2, bounds=([-1.5] * 3, [1.5] * 3), tolerance=1)


def test_given_bounds_clip_the_hull(rig, masks, hull):
    """A user's box (a floor at z = -0.3 here) is a constraint: the hull ends at its face,
    closed, and is unchanged away from it."""
    _, V0, _ = hull
    lo, hi = hull_bounds(masks, rig)
    lo = np.array([lo[0], lo[1], -0.3])
    V, F = hull_mesh(visual_hull(masks, rig, resolution=40, bounds=(lo, hi)))
    assert is_watertight(F) and is_manifold(F)
    assert V[:, 2].min() >= -0.3 - 1e-6
    assert V[:, 2].min() <= -0.3 + 1e-3            # it reaches the floor (a flat cap)
    cap = np.abs(V[:, 2] + 0.3) < 1e-3
    assert np.hypot(V[cap, 0], V[cap, 1]).max() > 0.9 * np.sqrt(RADIUS ** 2 - 0.3 ** 2)
    np.testing.assert_allclose(V[:, 2].max(), V0[:, 2].max(), atol=0.02)
    with pytest.raises(HullError, match="lo < hi"):
        visual_hull(masks, rig, bounds=(hi, lo))
    # a generous box that only sets the floor gives the same hull as a tight one
    V2, F2 = hull_mesh(visual_hull(masks, rig, resolution=40,
                                   bounds=([-1e3, -1e3, -0.3], [1e3, 1e3, 1e3])))
    np.testing.assert_allclose(V2.min(0), V.min(0), atol=0.02)
    np.testing.assert_allclose(V2.max(0), V.max(0), atol=0.02)
    with pytest.raises(HullError, match="miss the silhouette cones"):
        visual_hull(masks, rig, bounds=([5.0, 5.0, 5.0], [6.0, 6.0, 6.0]))


def test_empty_hull(rig, masks):
    bad = [m.copy() for m in masks]
    bad[0][:] = False
    bad[0][:4, :4] = True                                    # a speck in a corner
    with pytest.raises(HullError, match="empty visual hull"):
        visual_hull(bad, rig)


# -- remeshing ---------------------------------------------------------------------------------
def test_remesh_hits_target_with_even_edges(hull):
    _, V, F = hull
    cv_in = edge_length_cv(V, F)
    V2, F2, st = isotropic_remesh(V, F, target_vertices=1500, return_stats=True)
    assert is_watertight(F2) and is_manifold(F2) and euler_characteristic(F2) == 2
    assert abs(len(V2) - 1500) <= 150
    assert st["cv_before"] == pytest.approx(cv_in) and cv_in > 0.4
    assert st["cv_after"] < 0.2
    # Stays on the input surface and keeps its volume.
    assert mesh_volume(V2, F2) == pytest.approx(mesh_volume(V, F), rel=0.01)
    q = closest_points_on_mesh(V2, V, F)
    assert np.linalg.norm(q - V2, axis=1).max() < 1e-9


def test_visual_hull_mesh_end_to_end(rig, masks):
    V, F = visual_hull_mesh(masks, rig, target_vertices=800, resolution=32)
    assert is_watertight(F) and is_manifold(F)
    assert abs(len(V) - 800) <= 80


def test_closest_points_on_mesh():
    V, F = icosphere(3)
    rng = np.random.default_rng(0)
    d = rng.normal(size=(200, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    q = closest_points_on_mesh(1.3 * d, V, F)
    # The closest point of a convex polyhedron to an outside point along d lies near d.
    assert np.abs(np.linalg.norm(q, axis=1) - 1).max() < 0.02
    assert np.all(np.einsum("ij,ij->i", q, d) > 0.98)
    # A vertex is its own closest point.
    assert np.allclose(closest_points_on_mesh(V[:10] * 1.0, V, F), V[:10])


def test_remesh_removes_a_pair_its_projection_makes(hull, folding_projection):
    # the remesher backs the folded vertex off, and reports it
    from elastic_mesh_capture.core.mesh import self_intersections

    _, V, F = hull
    V1, F1, st1 = isotropic_remesh(V, F, target_vertices=600, untangle_pairs=False,
                                   return_stats=True)
    assert self_intersections(V1, F1) > 0 and st1["untangled"] == []
    V2, F2, st2 = isotropic_remesh(V, F, target_vertices=600, return_stats=True)
    assert np.array_equal(F1, F2)
    assert self_intersections(V2, F2) == 0
    assert [u["iteration"] for u in st2["untangled"]] == [st2["iterations"]]
    assert st2["untangled"][0]["pairs_before"] > 0 and st2["untangled"][0]["pairs_after"] == 0
    # Everything the repair did not touch keeps its projected position.
    n = st2["untangled"][0]["vertices_moved"]
    assert 0 < np.any(V1 != V2, axis=1).sum() <= n < 0.05 * len(V2)


def test_ring_max_is_the_max_over_each_closed_one_ring(hull):
    """The remesher's independent sets read the one-ring maxima only at the live
    operations' vertices and compute them there alone."""
    from elastic_mesh_capture.core import remesh as R

    _, V, F = hull
    E = R._edges(np.asarray(F, np.int64))[0]
    n = len(V) + 1                              # one vertex more, with no edge (dead)
    A = R._adjacency(E, n)
    x = np.random.default_rng(3).permutation(n).astype(float) - 5.0
    rows = np.union1d(np.random.default_rng(4).integers(0, n, 200), [n - 1])
    want = [max(x[r], x[A.indices[A.indptr[r]:A.indptr[r + 1]]].max(initial=-np.inf))
            for r in rows]
    got = R._ring_max(A, x, rows)
    assert np.array_equal(got, want) and got[-1] == x[n - 1] and np.any(got > x[rows])
    assert R._ring_max(A, x, rows[:0]).shape == (0,)
