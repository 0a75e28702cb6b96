"""core.texture: UV atlas (no overlaps, positive areas, separated charts) and texture baking
from synthetic ray-cast cameras (accuracy, occlusion, unseen texels, gutter, bad input)."""
import numpy as np
import pytest

from elastic_mesh_capture.core import texture as T
from elastic_mesh_capture.core.capture import Camera
from elastic_mesh_capture.core.mesh import icosphere

from _sphere_scene import look_at, ring_cameras, texture as colour_of


def _random_surface_points(V, F, uv, n, rng, faces=None):
    f = rng.choice(np.arange(len(F)) if faces is None else faces, n)
    b = rng.dirichlet([1.0, 1.0, 1.0], n)
    X = np.einsum("ki,kij->kj", b, V[F[f]])
    U = np.einsum("ki,kij->kj", b, uv[f])
    return X, U


def _ray_cast(cam, spheres, bg=0.1):
    """Image of several textured spheres ``(centre, radius, colour_fn)``: nearest hit wins."""
    H, W = cam.height, cam.width
    ys, xs = np.mgrid[0:H, 0:W]
    d = cam.ray_directions(np.stack([xs.ravel(), ys.ravel()], 1).astype(float))
    o = cam.center
    best = np.full(H * W, np.inf)
    img = np.full((H * W, 3), bg, np.float32)
    for c, r, fn in spheres:
        oc = o - np.asarray(c, float)
        b = d @ oc
        disc = b * b - (oc @ oc - r * r)
        s = np.where(disc > 0, -b - np.sqrt(np.maximum(disc, 0)), np.inf)
        win = (s > 0) & (s < best)
        best[win] = s[win]
        X = o + s[win, None] * d[win]
        img[win] = fn((X - c) / r)
    return (np.clip(img, 0, 1) * 255).round().astype(np.uint8).reshape(H, W, 3)


def _cameras(n=8, width=320, height=240, distortion=True):
    cams = ring_cameras(n, width=width, height=height)
    if distortion:      # lens distortion on every other camera: bake must project through it
        cams = [c.with_(dist=[-0.08, 0.02, 0.001, -0.001]) if i % 2 else c
                for i, c in enumerate(cams)]
    return cams


def _overlap_free(uv, size):
    t, f, _ = T.rasterize_uv(uv, size, strict=True)
    return np.bincount(t, minlength=size * size).max() <= 1


def _charts_separated(uv, charts, size):
    """No texel of one chart is an 8-neighbour of a texel of another chart."""
    t, f, _ = T.rasterize_uv(uv, size)
    img = np.full(size * size, -1, np.int64)
    img[t] = charts[f]
    img = np.pad(img.reshape(size, size), 1, constant_values=-1)
    c = img[1:-1, 1:-1]
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            n = img[1 + dy:size + 1 + dy, 1 + dx:size + 1 + dx]
            if np.any((c >= 0) & (n >= 0) & (n != c)):
                return False
    return True


def helicoid(turns=2.0, n_around=160, n_across=6, pitch=0.05):
    """An open spiral ramp: every normal points mostly +z, yet its z-projection overlaps itself."""
    th = np.linspace(0, 2 * np.pi * turns, n_around)
    r = np.linspace(1.0, 2.0, n_across)
    TH, RR = np.meshgrid(th, r, indexing="ij")
    V = np.stack([RR * np.cos(TH), RR * np.sin(TH), pitch * TH], -1).reshape(-1, 3)
    i, j = np.meshgrid(np.arange(n_around - 1), np.arange(n_across - 1), indexing="ij")
    a = (i * n_across + j).ravel()
    b, c, d = a + n_across, a + n_across + 1, a + 1
    F = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)]).astype(np.int32)
    return V, F


# ------------------------------------------------------------------------------ atlas

@pytest.mark.parametrize("size", [256, 1024])
def test_atlas_sphere_valid(size):
    V, F = icosphere(4)
    uv, charts = T.uv_atlas(V, F, size=size, margin=2)
    assert uv.shape == (len(F), 3, 2) and charts.shape == (len(F),)
    assert uv.min() >= 0 and uv.max() <= 1
    assert (T.uv_face_areas(uv) > 0).all()
    assert _overlap_free(uv, size) and _overlap_free(uv, 2 * size)
    assert _charts_separated(uv, charts, size)
    # uniform texel density: UV area / 3D area is the same for every face (orthographic
    # projection shrinks tilted faces, by at most the cosine bound of the chart's faces)
    a3 = np.linalg.norm(np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]]), axis=1) / 2
    ratio = T.uv_face_areas(uv) / a3
    assert ratio.max() / ratio.min() < 1 / 0.2 + 1e-6
    # the atlas uses a fair share of the square
    assert T.uv_face_areas(uv).sum() > 0.3


def test_atlas_bumpy_mesh_many_charts():
    V, F = icosphere(4)
    rng = np.random.default_rng(1)
    V = V * (1 + 0.25 * np.sin(7 * V[:, [0]]) * np.cos(5 * V[:, [1]]) + 0.02 * rng.standard_normal((len(V), 1)))
    uv, charts = T.uv_atlas(V, F, size=512)
    assert charts.max() + 1 > 6
    assert (T.uv_face_areas(uv) > 0).all()
    assert _overlap_free(uv, 512) and _overlap_free(uv, 1024)
    assert _charts_separated(uv, charts, 512)


def test_atlas_splits_self_overlapping_charts():
    V, F = helicoid()
    uv, charts = T.uv_atlas(V, F, size=512)
    assert charts.max() + 1 >= 2
    assert (T.uv_face_areas(uv) > 0).all()
    assert _overlap_free(uv, 512) and _overlap_free(uv, 1024)
    assert _charts_separated(uv, charts, 512)
    # the ramp's z projection does overlap, so without splitting the atlas must refuse
    with pytest.raises(T.TextureError, match="overlap"):
        T.uv_atlas(V, F, size=512, max_splits=0)


def test_atlas_degenerate_face_gets_area():
    V, F = icosphere(2)
    V = np.vstack([V, [[5, 5, 5], [5, 5, 5], [5, 5, 5]]])
    F = np.vstack([F, [[len(V) - 3, len(V) - 2, len(V) - 1]]]).astype(np.int32)
    uv, charts = T.uv_atlas(V, F, size=256)
    assert (T.uv_face_areas(uv) > 0).all()
    assert _overlap_free(uv, 256)


def test_atlas_bad_input():
    with pytest.raises(T.TextureError, match="no faces"):
        T.uv_atlas(np.zeros((3, 3)), np.zeros((0, 3), np.int32))
    # 300 separate triangles are 300 charts: with 5x5-texel cells they cannot fit in 16x16
    rng = np.random.default_rng(0)
    V = rng.standard_normal((900, 3))
    F = np.arange(900, dtype=np.int32).reshape(-1, 3)
    with pytest.raises(T.TextureError, match="300 charts .* do not fit in a 16x16"):
        T.uv_atlas(V, F, size=16, margin=2)
    with pytest.raises(T.TextureError, match="size must be"):
        T.uv_atlas(V, F, size=4)


# ------------------------------------------------------------------------------ bake

@pytest.fixture(scope="module")
def sphere_bake():
    V, F = icosphere(4)
    uv, charts = T.uv_atlas(V, F, size=512)
    cams = _cameras()
    sph = [((0, 0, 0), 1.0, colour_of)]
    images = [_ray_cast(c, sph) for c in cams]
    tex, cov = T.bake_texture(V, F, uv, cams, images, size=512)
    return V, F, uv, cams, images, tex, cov


def test_bake_matches_surface_colour(sphere_bake):
    V, F, uv, cams, images, tex, cov = sphere_bake
    assert tex.shape == (512, 512, 3) and tex.dtype == np.uint8
    assert (cov == T.SEEN).sum() > 0.9 * (cov > 0).sum()
    X, U = _random_surface_points(V, F, uv, 5000, np.random.default_rng(0))
    got = T.sample_texture(tex, U)
    want = colour_of(X / np.linalg.norm(X, axis=1, keepdims=True))
    err = np.abs(got - want)
    assert err.mean() < 3 / 255, err.mean() * 255
    assert np.percentile(err, 99) < 24 / 255


def test_bake_at_lower_image_resolution(sphere_bake):
    """Images given at half the cameras' resolution are sampled at the scaled coordinates."""
    import cv2

    V, F, uv, cams, images, tex, cov = sphere_bake
    half = [cv2.resize(im, (im.shape[1] // 2, im.shape[0] // 2), interpolation=cv2.INTER_AREA)
            for im in images]
    tex2, _ = T.bake_texture(V, F, uv, cams, half, size=512)
    X, U = _random_surface_points(V, F, uv, 3000, np.random.default_rng(3))
    want = colour_of(X / np.linalg.norm(X, axis=1, keepdims=True))
    assert np.abs(T.sample_texture(tex2, U) - want).mean() < 6 / 255


def test_bake_respects_occlusion():
    """A small red sphere between camera 0 and the big sphere must not paint the big one red."""
    Vb, Fb = icosphere(4)
    Vs, Fs = icosphere(3, radius=0.3)
    cs = np.array([1.6, 0.0, 0.45])
    V = np.vstack([Vb, Vs + cs])
    F = np.vstack([Fb, Fs + len(Vb)]).astype(np.int32)
    uv, _ = T.uv_atlas(V, F, size=512)
    cams = _cameras(distortion=False)
    red = lambda X: np.tile([1.0, 0.0, 0.0], (len(X), 1))       # noqa: E731
    sph = [((0, 0, 0), 1.0, colour_of), (cs, 0.3, red)]
    images = [_ray_cast(c, sph) for c in cams]
    # the small sphere hides a patch of the big one from camera 0
    X, U = _random_surface_points(V, F, uv, 20000, np.random.default_rng(1), np.arange(len(Fb)))
    uv0 = cams[0].project(X)
    d0 = cams[0].center - X
    nrm = X / np.linalg.norm(X, axis=1, keepdims=True)
    facing = np.einsum("ij,ij->i", nrm, d0) / np.linalg.norm(d0, axis=1) > 0.5
    ray = d0 / np.linalg.norm(d0, axis=1, keepdims=True)
    oc = X - cs
    b = np.einsum("ij,ij->i", ray, oc)
    hidden = facing & (b * b - (np.einsum("ij,ij->i", oc, oc) - 0.09) > 0.002) & (b < 0)
    assert hidden.sum() > 100 and np.isfinite(uv0[hidden]).all()
    tex, cov = T.bake_texture(V, F, uv, cams, images, size=512)
    want = colour_of(nrm[hidden])
    got = T.sample_texture(tex, U[hidden])
    assert np.abs(got - want).mean() < 6 / 255
    # without the depth test (huge tolerance) the patch does take the occluder's red
    tex_bad, _ = T.bake_texture(V, F, uv, cams, images, size=512, tolerance=1e3, feather=0)
    bad = T.sample_texture(tex_bad, U[hidden])
    assert np.abs(bad - want).mean() > 2 * np.abs(got - want).mean()


@pytest.mark.parametrize("subdivisions", [3, 4])
def test_bake_unseen_texels_and_gutter(subdivisions):
    V, F = icosphere(subdivisions)
    uv, charts = T.uv_atlas(V, F, size=256)
    # two cameras on the +x side only: the -x hemisphere is unseen
    cams = []
    for i, a in enumerate((-0.3, 0.3)):
        R, t = look_at(4 * np.array([np.cos(a), np.sin(a), 0.1]))
        cams.append(Camera(f"c{i}", 200, 150, [[240, 0, 99.5], [0, 240, 74.5], [0, 0, 1]], None, R, t))
    images = [_ray_cast(c, [((0, 0, 0), 1.0, colour_of)]) for c in cams]
    tex, cov = T.bake_texture(V, F, uv, cams, images, size=256, gutter=2, background=(255, 0, 255))
    assert (cov == T.UNSEEN).sum() > 0.3 * (cov > 0).sum()
    # unseen texels are inpainted over the surface: next to the seen part they continue its
    # colours, and nowhere do they drop to the background
    from scipy.spatial import cKDTree

    t, f, b = T.rasterize_uv(uv, 256)
    t, first = np.unique(t, return_index=True)
    X = np.einsum("ki,kij->kj", b[first], V[F[f[first]]])
    state = cov.ravel()[t]
    col = tex.reshape(-1, 3)[t].astype(float)
    d, j = cKDTree(X[state == T.SEEN]).query(X[state == T.UNSEEN])
    near = d < 0.05
    assert near.sum() > 50
    diff = np.abs(col[state == T.UNSEEN][near] - col[state == T.SEEN][j[near]]).mean()
    assert diff < 12, diff
    lo, hi = col[state == T.SEEN].min(0), col[state == T.SEEN].max(0)
    assert (col[state == T.UNSEEN] >= lo).all() and (col[state == T.UNSEEN] <= hi).all()
    # gutter: within 2 texels of a chart filled, beyond it the background colour
    from scipy import ndimage

    dist = ndimage.distance_transform_edt(cov == T.OUTSIDE)
    magenta = np.all(tex == (255, 0, 255), axis=2)
    assert not magenta[(dist > 0) & (dist <= 2)].any()
    assert magenta[dist > 2].all()
    # default: every texel outside the charts is filled (nothing left at background)
    tex_all, _ = T.bake_texture(V, F, uv, cams, images, size=256, background=(255, 0, 255))
    assert not np.all(tex_all == (255, 0, 255), axis=2).any()


def test_bake_bad_input(sphere_bake):
    V, F, uv, cams, images, tex, cov = sphere_bake
    with pytest.raises(T.TextureError, match="7 images given for 8 cameras"):
        T.bake_texture(V, F, uv, cams, images[:7], size=64)
    bad = list(images)
    bad[3] = images[3][:, :200]
    with pytest.raises(T.TextureError, match="cam3"):
        T.bake_texture(V, F, uv, cams, bad, size=64)
    with pytest.raises(T.TextureError, match="uv must be"):
        T.bake_texture(V, F, uv[:-1], cams, images, size=64)
    far = [c.with_(t=c.t + [0, 0, -100]) for c in cams]      # cameras behind: nothing seen
    with pytest.raises(T.TextureError, match="no camera sees"):
        T.bake_texture(V, F, uv, far, images, size=64)
