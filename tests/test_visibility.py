import numpy as np
import pytest

from elastic_mesh_capture.core.capture import Camera
from elastic_mesh_capture.core import mesh as M
from elastic_mesh_capture.core import visibility as VIS


def look_at(C, target=(0.0, 0.0, 0.0), W=320, H=240, f=300.0, dist=None, name="cam"):
    C = np.asarray(C, dtype=np.float64)
    z = np.asarray(target, dtype=np.float64) - C
    z /= np.linalg.norm(z)
    up = np.array([0, 0, 1.0]) if abs(z[2]) < 0.9 else np.array([0, 1.0, 0])
    x = np.cross(z, -up)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    K = [[f, 0, (W - 1) / 2], [0, f, (H - 1) / 2], [0, 0, 1]]
    return Camera(name, W, H, K, [] if dist is None else dist, R, -R @ C)


def _ray_sphere_depth(cam, r=1.0, shape=None):
    """Analytic camera z of the unit sphere at the origin at each pixel centre (inf: miss)."""
    H, W = shape or (cam.height, cam.width)
    s = W / cam.width
    xs, ys = np.meshgrid((np.arange(W) + 0.5) / s - 0.5, (np.arange(H) + 0.5) / s - 0.5)
    d = cam.ray_directions(np.stack([xs.ravel(), ys.ravel()], 1))      # world, unit
    C = cam.center
    b = d @ C
    disc = b * b - (C @ C - r * r)
    with np.errstate(invalid="ignore"):
        tt = -b - np.sqrt(disc)
    zc = tt * (d @ cam.R[2])
    return np.where(disc > 0, zc, np.inf).reshape(H, W)


def test_depth_of_sphere_matches_analytic():
    V, F = M.icosphere(4)
    C = V[0] * 5.0                                   # centre pixel ray passes through vertex 0
    cam = look_at(C)
    D, I = VIS.render(V, F, cam)
    assert D.shape == (240, 320) and D.dtype == np.float32 and I.dtype == np.int32
    cy, cx = 119.5, 159.5                            # image centre between 4 pixels: use vertex
    uv = cam.project(V[:1])[0]
    np.testing.assert_allclose(uv, [cx, cy], atol=1e-9)
    # the four pixels around the centre see the sphere's front at depth 4 (polyhedral: a hair more)
    quad = D[119:121, 159:161]
    np.testing.assert_allclose(quad, 4.0, atol=2e-3)
    assert np.all(np.isin(I[119:121, 159:161], np.flatnonzero(np.any(F == 0, axis=1))))
    ref = _ray_sphere_depth(cam)
    hit, ref_hit = np.isfinite(D), np.isfinite(ref)
    assert np.array_equal(hit, I >= 0)
    iou = (hit & ref_hit).sum() / (hit | ref_hit).sum()
    assert iou > 0.98
    # no cracks: every pixel well inside the analytic disc is covered
    inner = _ray_sphere_depth(cam, r=0.98)
    assert np.all(hit[np.isfinite(inner)])
    both = hit & ref_hit & np.isfinite(inner)
    err = D[both] - ref[both]
    # inscribed polyhedron: never in front of the sphere, and within the sagitta of a face
    assert err.min() > -1e-4 and err.max() < 0.01


def test_backface_culling_and_scale():
    V, F = M.icosphere(3)
    cam = look_at([0.3, -4.0, 0.5])
    D = VIS.render_depth(V, F, cam)
    Dc = VIS.render_depth(V, F, cam, cull_backfaces=True)
    np.testing.assert_array_equal(D, Dc)
    Dh = VIS.render_depth(V, F, cam, scale=0.5)
    assert Dh.shape == (120, 160)
    ref = _ray_sphere_depth(cam, shape=(120, 160))
    both = np.isfinite(Dh) & np.isfinite(_ray_sphere_depth(cam, r=0.97, shape=(120, 160)))
    assert np.all(np.isfinite(Dh)[np.isfinite(_ray_sphere_depth(cam, r=0.97, shape=(120, 160)))])
    assert np.abs(Dh[both] - ref[both]).max() < 0.03
    S = VIS.mesh_silhouette(V, F, cam, scale=0.5)
    assert S.dtype == bool and np.array_equal(S, np.isfinite(Dh))
    # a mesh behind the camera renders nothing
    assert not np.isfinite(VIS.render_depth(V + cam.center * 3, F, cam)).any()


def test_nearest_face_wins():
    # two squares, the nearer one half covering the farther one
    V = np.array([[-2, -2, 5], [2, -2, 5], [2, 2, 5], [-2, 2, 5],
                  [0, -0.5, 3], [6, -0.5, 3], [6, 0.5, 3], [0, 0.5, 3]], dtype=np.float64)
    F = np.array([[0, 1, 2], [0, 2, 3], [4, 5, 6], [4, 6, 7]], dtype=np.int32)
    cam = Camera("c", 100, 100, [[100, 0, 49.5], [0, 100, 49.5], [0, 0, 1]])
    D, I = VIS.render(V, F, cam)
    assert D[49, 40] == pytest.approx(5.0) and I[49, 40] in (0, 1)
    assert D[49, 60] == pytest.approx(3.0) and I[49, 60] in (2, 3)
    assert D[20, 60] == pytest.approx(5.0)
    assert np.isinf(D[0, 0]) and I[0, 0] == -1
    # the depth alone (no face-index map) is the same depth
    D_only, none = VIS.render(V, F, cam, face_ids=False)
    assert none is None and np.array_equal(D_only, D)
    # perspective-correct depth on a slanted plane: z = 4 + x at pixel column u
    V2 = np.array([[-1, -1, 3], [1, -1, 5], [1, 1, 5], [-1, 1, 3]], dtype=np.float64)
    D2 = VIS.render_depth(V2, F[:2], cam)
    u = np.arange(100)
    xn = (u - 49.5) / 100
    z_true = 4 / (1 - xn)                          # ray x = xn z on the plane z = 4 + x
    ok = np.isfinite(D2[49])
    assert ok.sum() > 30
    np.testing.assert_allclose(D2[49, ok], z_true[ok], rtol=1e-5)


def test_distortion_keeps_vertices_inside_silhouette():
    V, F = M.icosphere(3)
    cam = look_at([0, -3.0, 0], dist=[-0.3, 0.1, 0.001, -0.002])
    S = VIS.mesh_silhouette(V, F, cam)
    vis = VIS.visible_vertices(V, F, [cam], min_cos=0.3)[:, 0]   # away from the outline
    uv = np.rint(cam.project(V[vis])).astype(int)
    assert vis.sum() > 50
    assert np.all(S[uv[:, 1], uv[:, 0]])
    # the silhouette's area matches the distorted projection of the analytic one
    ref = np.isfinite(_ray_sphere_depth(cam.with_(dist=[])))
    assert abs(int(S.sum()) - int(ref.sum())) / ref.sum() < 0.2      # distortion shrinks it
    und = VIS.mesh_silhouette(V, F, cam.with_(dist=[]))
    assert (und & ref).sum() / (und | ref).sum() > 0.97


def test_visible_fraction_of_sphere():
    V, F = M.icosphere(4)
    d = 5.0
    cams = [look_at([d, 0, 0], name="a"), look_at([0, 0, -d], name="b")]
    C = VIS.visible_vertices(V, F, cams)
    assert C.shape == (len(V), 2) and C.dtype == bool
    expected = (1 - 1 / d) / 2                      # spherical cap seen from distance d
    np.testing.assert_allclose(C.mean(axis=0), expected, atol=0.02)
    # exactly the vertices on the camera's side of the contour circle (cos = 1/d), up to a ring
    for k, cam in enumerate(cams):
        cosang = V @ cam.center / d
        assert np.all(C[cosang > 1 / d + 0.05, k])
        assert not np.any(C[cosang < 1 / d - 0.05, k])
    # depth test alone (no normal test) gives the same answer away from the contour
    C2 = VIS.visible_vertices(V, F, cams, min_cos=None)
    cosang = V @ cams[0].center / d
    far = np.abs(cosang - 1 / d) > 0.2      # near the rim the surfaces meet within tolerance
    assert np.array_equal(C2[far, 0], C[far, 0])


def test_hidden_vertex_is_not_visible():
    V, F = M.icosphere(4)
    small_V, small_F = M.icosphere(2, radius=0.3)
    cam = look_at([6.0, 0, 0])
    blocker = small_V + [3.0, 0, 0]
    Vall = np.vstack([V, blocker])
    Fall = np.vstack([F, small_F + len(V)])
    C = VIS.visible_vertices(Vall, Fall, [cam])[:, 0]
    C_alone = VIS.visible_vertices(V, F, [cam])[:, 0]
    # the front vertex of the big sphere is seen alone and hidden behind the blocker
    front = np.argmax(V[:, 0])
    assert C_alone[front] and not C[front]
    # hidden: the big sphere's vertices whose ray to the camera passes through the blocker
    d = cam.center - V
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    t = np.einsum("ij,ij->i", [3.0, 0, 0] - V, d)
    miss = np.linalg.norm(V + t[:, None] * d - [3.0, 0, 0], axis=1)
    shadowed = (miss < 0.25) & (V[:, 0] > 0.5)
    assert shadowed.sum() > 20
    assert not C[: len(V)][shadowed].any()
    assert C_alone[shadowed].all()
    assert np.array_equal(C[: len(V)][miss > 0.4], C_alone[miss > 0.4])
    # the blocker's own front is visible
    assert C[len(V) + np.argmax(small_V[:, 0])]
    # precomputed depth maps give the same answer
    D = [VIS.render_depth(Vall, Fall, cam, scale=0.5)]
    Ch = VIS.visible_vertices(Vall, Fall, [cam], depth_maps=D)[:, 0]
    assert np.mean(Ch == C) > 0.99


def test_contour_generators_on_sphere():
    V, F = M.icosphere(4)
    d = 4.0
    cam = look_at([0.0, -d, 1.0], name="c")
    u = cam.center / np.linalg.norm(cam.center)
    dist = np.linalg.norm(cam.center)
    cg = VIS.contour_generators(V, F, cam)
    assert cg.sum() > 40
    # the contour circle seen from distance D: angle(q, C) = arccos(r / D)
    ang = np.degrees(np.arccos(V[cg] @ u))
    expected = np.degrees(np.arccos(1 / dist))
    assert np.abs(ang - expected).max() < 4.0          # within about one edge (3.8 degrees)
    # and they go all the way round
    e1 = np.cross(u, [1.0, 0, 0]); e1 /= np.linalg.norm(e1)
    e2 = np.cross(u, e1)
    phi = np.arctan2(V[cg] @ e2, V[cg] @ e1)
    assert np.histogram(phi, bins=12, range=(-np.pi, np.pi))[0].min() > 0
    # the mask-only variant is a superset ring, the edge test is what makes it thin
    loose = VIS.contour_generators(V, F, cam, require_contour_edge=False, radius=2.0)
    assert np.all(loose[cg]) and loose.sum() > cg.sum()
    # a far camera: near the great circle perpendicular to the view
    far = look_at([0.0, -200.0, 0.0], f=12000.0)
    cgf = VIS.contour_generators(V, F, far)
    assert np.abs(V[cgf, 1]).max() < 0.08


def test_errors():
    V, F = M.icosphere(1)
    cam = look_at([0, -4.0, 0])
    with pytest.raises(ValueError, match="scale"):
        VIS.render_depth(V, F, cam, scale=0)
    with pytest.raises(ValueError, match="2 cameras|1 cameras"):
        VIS.visible_vertices(V, F, [cam], depth_maps=[np.zeros((2, 2)), np.zeros((2, 2))])
    with pytest.raises(ValueError, match="'cam'"):
        VIS.visible_vertices(V, F, [cam], depth_maps=[np.zeros((240, 100))])


def test_erode_drops_a_camera_next_to_an_occluding_contour_not_at_the_rim():
    # a small sphere touching the big one: vertices just under it lie within the depth
    # tolerance (one edge length) of its surface, so the plain test counts them as seen
    V, F = M.icosphere(4)
    small_V, small_F = M.icosphere(2, radius=0.3)
    cam = look_at([6.0, 0, 0])
    c = np.array([1.3, 0.0, 0.0])
    Vall = np.vstack([V, small_V + c])
    Fall = np.vstack([F, small_F + len(V)])
    d = cam.center - V
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    t = np.einsum("ij,ij->i", c - V, d)
    shadowed = (np.linalg.norm(V + t[:, None] * d - c, axis=1) < 0.3) & (t > 0)
    plain = VIS.visible_vertices(Vall, Fall, [cam])
    eroded = VIS.visible_vertices(Vall, Fall, [cam], erode=1)
    assert plain[: len(V)][shadowed, 0].any()
    assert not eroded[: len(V)][shadowed, 0].any()
    # exactly one ring of erosion around the occluded vertices (facing the camera, failing the
    # depth test); the rim of the silhouette, next to back faces, keeps the camera
    A = M.vertex_adjacency(Fall, len(Vall))
    facing = np.einsum("ij,ij->i", M.vertex_normals(Vall, Fall), cam.center - Vall) >= 0
    no_depth = VIS.visible_vertices(Vall, Fall, [cam], min_cos=None)[:, 0]
    occluded = facing & ~no_depth
    assert occluded[: len(V)][shadowed].sum() > 20
    near = np.asarray(A @ occluded.astype(float)).ravel() > 0
    assert np.array_equal(eroded[:, 0], plain[:, 0] & ~(occluded | near))
    rim = plain[:, 0] & (np.asarray(A @ (~facing).astype(float)).ravel() > 0) & ~near
    assert rim.sum() > 20 and eroded[rim, 0].all()
    # the vertex facing the camera, far from any contour, keeps it; 0 rings is the plain test
    clear = int(np.argmax(V @ [0.8, 0.6, 0.0]))      # 37 degrees off the blocker's axis
    assert eroded[clear, 0]
    assert np.array_equal(VIS.visible_vertices(Vall, Fall, [cam], erode=0), plain)
    with pytest.raises(ValueError, match="erode"):
        VIS.visible_vertices(Vall, Fall, [cam], erode=-1)
