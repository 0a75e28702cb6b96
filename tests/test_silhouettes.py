import numpy as np
import pytest

from conftest import shared_data
from elastic_mesh_capture.core import silhouettes as S
from elastic_mesh_capture.core.capture import Camera


def test_mask_from_image_any_depth():
    m = np.zeros((10, 12), bool)
    m[2:6, 3:9] = True
    for img in (m.astype(np.uint8) * 255, m.astype(np.uint16) * 65535, m.astype(np.float32),
                m, np.dstack([m * 200] * 3).astype(np.uint8)):
        np.testing.assert_array_equal(S.mask_from_image(img), m)
    bgra = np.zeros((10, 12, 4), np.uint8)
    bgra[..., :3] = 255                       # white everywhere: only alpha tells
    bgra[..., 3] = m * 255
    np.testing.assert_array_equal(S.mask_from_image(bgra), m)
    # an opaque RGBA mask (constant alpha, like dome-lkB camera 2): the colour is the mask
    opaque = np.dstack([m * 255] * 3 + [np.full(m.shape, 255)]).astype(np.uint8)
    np.testing.assert_array_equal(S.mask_from_image(opaque), m)
    np.testing.assert_array_equal(S.mask_from_image(opaque[..., [0, 3]]), m)   # grey + alpha
    # threshold is a fraction of the range: 16-bit value 30000 is below half, 40000 above
    v = np.array([[30000, 40000]], np.uint16)
    np.testing.assert_array_equal(S.mask_from_image(v), [[False, True]])
    np.testing.assert_array_equal(S.mask_from_image(v, threshold=0.4), [[True, True]])
    with pytest.raises(S.SilhouetteError, match="channel 5"):
        S.mask_from_image(bgra, channel=5, camera="c3")


def test_chroma_key_synthetic():
    img = np.zeros((20, 20, 3), np.uint8)
    img[:] = (30, 160, 40)                    # BGR green screen
    img[10:, :] = (10, 50, 12)                # a dark fold of the screen is still screen
    img[5:9, 5:9] = (40, 40, 200)             # red subject
    img[12:15, 12:15] = (90, 90, 90)          # grey subject
    fg = S.chroma_key(img)
    expect = np.zeros((20, 20), bool)
    expect[5:9, 5:9] = True
    expect[12:15, 12:15] = True
    np.testing.assert_array_equal(fg, expect)
    np.testing.assert_array_equal(S.chroma_key(img[..., ::-1], order="rgb"), expect)
    blue = img[..., [1, 0, 2]]                # swap B and G: a blue screen
    np.testing.assert_array_equal(S.chroma_key(blue, key="blue"), expect)


def _dome_mask_path(root, k):
    for p in (root / "masks" / f"lkB_{k:04d}_segmented.png", root / "masks" / f"lkB_{k:05d}_segmented.png"):
        if p.exists():
            return p
    raise FileNotFoundError(k)


def test_chroma_key_on_dome_lkB():
    import cv2

    root = shared_data("dome-lkB")
    ious = []
    for cam in (0, 2, 9, 10, 17):             # 2 is RGBA; 9/10 straddle the padding change
        img = cv2.imread(str(root / "images" / f"lkB_{cam + 1:05d}.png"))
        given = S.mask_from_image(cv2.imread(str(_dome_mask_path(root, cam)), cv2.IMREAD_UNCHANGED))
        fg = S.clean_mask(S.chroma_key(img), min_blob_area=2000, max_hole_area=100)
        S.check_mask(fg, Camera(str(cam), 1024, 768, np.diag([1000.0, 1000, 1])), frame=0)
        ious.append((fg & given).sum() / (fg | given).sum())
    assert min(ious) >= 0.9, ious


def _textured_background(shape=(40, 50), seed=0):
    rng = np.random.default_rng(seed)
    return rng.uniform(0.25, 0.85, size=shape + (3,))


def test_horprasert_shadow_highlight_foreground():
    rng = np.random.default_rng(1)
    bg = _textured_background()
    noise = 0.01
    plates = [np.clip(bg + rng.normal(0, noise, bg.shape), 0, 1) for _ in range(12)]
    model = S.BackgroundModel.fit([(p * 255).round().astype(np.uint8) for p in plates])
    img = np.clip(bg + rng.normal(0, noise, bg.shape), 0, 1)
    img[5:15, 5:20] *= 0.6                     # cast shadow: background darkened by 40%
    img[25:35, 30:45] = bg[25:35, 30:45] * 1.3  # highlight: brighter, same chromaticity
    img[20:30, 5:15] = [0.9, 0.1, 0.2]         # an object of another colour
    img[2:6, 40:48] = [0.03, 0.03, 0.03]       # a black object (too dark to be a shadow)
    cls = model.classify((np.clip(img, 0, 1) * 255).round().astype(np.uint8))
    assert np.mean(cls[5:15, 5:20] == S.SHADOW) > 0.97
    assert np.mean(cls[25:35, 30:45] == S.HIGHLIGHT) > 0.97
    assert np.all(cls[20:30, 5:15] == S.FOREGROUND)
    assert np.all(cls[2:6, 40:48] == S.FOREGROUND)
    rest = np.ones(bg.shape[:2], bool)
    for sl in (np.s_[5:15, 5:20], np.s_[25:35, 30:45], np.s_[20:30, 5:15], np.s_[2:6, 40:48]):
        rest[sl] = False
    assert np.mean(cls[rest] == S.BACKGROUND) > 0.99
    fg = S.subtract_background((np.clip(img, 0, 1) * 255).round().astype(np.uint8), model)
    assert fg[20:30, 5:15].all() and not fg[5:15, 5:20].any()
    # one plate also works (floors stand in for the spread)
    one = S.BackgroundModel.fit(plates[0])
    c1 = one.classify(img)
    assert np.mean(c1[5:15, 5:20] == S.SHADOW) > 0.95 and np.all(c1[20:30, 5:15] == S.FOREGROUND)
    with pytest.raises(S.SilhouetteError, match="camera 'c7'.*frame 3.*does not match"):
        model.classify(img[:30], camera="c7", frame=3)


def test_median_plate():
    rng = np.random.default_rng(2)
    bg = (_textured_background((30, 30)) * 255).astype(np.uint8)
    frames = []
    for t in range(9):
        f = bg.copy()
        f[5:12, 3 * t:3 * t + 6] = (255, 0, 255)   # a subject walking across
        frames.append(f)
    plate = S.median_plate(frames)
    assert plate.dtype == np.uint8
    np.testing.assert_array_equal(plate, bg)
    with pytest.raises(S.SilhouetteError, match="no frames"):
        S.median_plate([])


def test_clean_mask_on_the_foregrounds_box_is_the_whole_images_clean_up():
    # clean_mask labels components over the foreground's box grown by a pixel; it must give
    # what labelling the whole image gives, holes against the image border, cut off by the
    # box's padding or not, included
    rng = np.random.default_rng(3)
    yy, xx = np.mgrid[:60, :80]
    cases = 0
    for _ in range(150):
        m = np.zeros((60, 80), bool)
        for _ in range(rng.integers(1, 6)):
            cy, cx, r = rng.integers(-10, 70), rng.integers(-10, 90), rng.integers(2, 25)
            m |= (yy - cy) ** 2 + (xx - cx) ** 2 < r * r
        for _ in range(rng.integers(0, 6)):
            cy, cx, r = rng.integers(0, 60), rng.integers(0, 80), rng.integers(1, 6)
            m &= ~((yy - cy) ** 2 + (xx - cx) ** 2 < r * r)
        m ^= rng.random(m.shape) < 0.02
        if not m.any():
            continue
        box = S.mask_bounds(m)
        ys, xs = np.nonzero(m)
        assert box == (xs.min(), ys.min(), xs.max() + 1, ys.max() + 1)
        cases += box != (0, 0, 80, 60)
        for kw in ({"min_blob_area": 5, "max_hole_area": 30}, {"keep_largest": True,
                   "max_hole_area": 1000}, {"min_blob_area": 40}, {"max_hole_area": 3}):
            want = S._clean_components(m.astype(np.uint8), kw.get("min_blob_area", 0),
                                       kw.get("max_hole_area", 0), kw.get("keep_largest", False))
            np.testing.assert_array_equal(S.clean_mask(m, **kw), want)
    assert cases > 50                 # most masks leave a box smaller than the image
    assert S.mask_bounds(np.zeros((4, 5), bool)) is None
    assert not S.clean_mask(np.zeros((4, 5), bool), min_blob_area=2, max_hole_area=2).any()


def test_clean_mask_speck_and_hole():
    m = np.zeros((30, 30), bool)
    m[5:25, 5:25] = True
    m[10, 10:13] = False              # a 3-pixel hole
    m[1, 27:30] = False
    m[2, 1:4] = True                  # a 3-pixel speck
    c = S.clean_mask(m, min_blob_area=4, max_hole_area=3)
    expect = np.zeros((30, 30), bool)
    expect[5:25, 5:25] = True
    np.testing.assert_array_equal(c, expect)
    # limits are inclusive/exclusive as documented: a 3-pixel speck survives min_blob_area=3,
    # a 3-pixel hole stays with max_hole_area=2
    c2 = S.clean_mask(m, min_blob_area=3, max_hole_area=2)
    assert c2[2, 1:4].all() and not c2[10, 10:13].any()
    # background touching the border is never a hole
    b = np.ones((10, 10), bool)
    b[0, 4:6] = False
    assert not S.clean_mask(b, max_hole_area=10)[0, 4:6].any()
    # opening removes a one-pixel bridge between two blobs; keep_largest keeps one
    two = np.zeros((20, 40), bool)
    two[5:15, 2:12] = True
    two[4:16, 20:34] = True
    two[10, 12:20] = True
    o = S.clean_mask(two, open_radius=1, keep_largest=True)
    assert o[10, 25] and not o[10, 15] and not o[10, 5]


def test_distance_to_contour_square():
    m = np.zeros((40, 50), bool)
    m[10:30, 15:35] = True            # square, contour = its outermost ring of pixels
    for exact in (False, True):
        dist, near = S.distance_to_contour(m, exact=exact)
        assert dist.dtype == np.float32 and near.shape == (40, 50, 2)
        ys, xs = np.mgrid[0:40, 0:50]
        # brute force: exact Euclidean distance to the contour pixels
        cy, cx = np.nonzero(S.contour_pixels(m))
        assert len(cy) == 4 * 20 - 4
        d2 = (xs[..., None] - cx) ** 2 + (ys[..., None] - cy) ** 2
        truth = np.sqrt(d2.min(axis=2))
        np.testing.assert_allclose(dist, truth, atol=1e-5)
        # the nearest pixel is a contour pixel at that distance
        assert S.contour_pixels(m)[near[..., 1], near[..., 0]].all()
        np.testing.assert_allclose(np.hypot(near[..., 0] - xs, near[..., 1] - ys), dist, atol=1e-5)
    # known values: the centre is 10 px from the nearest side ring... (square 20 px wide)
    assert dist[19, 24] == pytest.approx(9.0)  # rows 10..29: ring rows 10 and 29; 19 - 10 = 9
    assert dist[0, 0] == pytest.approx(np.hypot(15, 10))
    assert dist[10, 20] == 0 and tuple(near[10, 20]) == (20, 10)


def test_check_mask_errors():
    cam = Camera("cam07", 8, 6, np.diag([10.0, 10.0, 1.0]))
    good = np.zeros((6, 8), bool)
    good[2:4, 2:5] = True
    assert S.check_mask(good, cam, frame=12).dtype == bool
    with pytest.raises(S.SilhouetteError, match=r"camera 'cam07', frame 12: mask is empty"):
        S.check_mask(np.zeros((6, 8)), cam, frame=12)
    with pytest.raises(S.SilhouetteError, match="full"):
        S.check_mask(np.ones((6, 8)), cam, frame=12)
    with pytest.raises(S.SilhouetteError, match=r"cam07.*mask is 6x8 but the image is 8x6"):
        S.check_mask(np.zeros((8, 6)), cam, frame=12)
    with pytest.raises(S.SilhouetteError, match="frame 4.*4x3"):
        S.check_mask(good, "cam01", frame=4, shape=(3, 4))
    with pytest.raises(S.SilhouetteError, match="no contour"):
        S.distance_to_contour(np.zeros((5, 5), bool), camera="c1", frame=0)


def test_distance_to_contour_cropped_matches_the_full_transform_near_the_contour():
    """With a margin, the transform is exact within the contour's box grown by the margin, and
    beyond it the pixel found is still a contour pixel at an exact (upper-bound) distance."""
    from elastic_mesh_capture.core.silhouettes import contour_pixels, distance_to_contour

    H, W = 240, 320
    v, u = np.mgrid[0:H, 0:W]
    mask = ((u - 200) ** 2 / 30 ** 2 + (v - 110) ** 2 / 50 ** 2 <= 1) | ((u > 150) & (u < 160) & (v > 100) & (v < 180))
    d0, _ = distance_to_contour(mask, exact=True)
    dc, nc = distance_to_contour(mask)                 # the chamfer on the whole image
    d1, n1 = distance_to_contour(mask, margin=12)
    c = contour_pixels(mask)
    ys, xs = np.nonzero(c)
    box = (u >= xs.min() - 12) & (u <= xs.max() + 12) & (v >= ys.min() - 12) & (v <= ys.max() + 12)
    assert not box.all()
    np.testing.assert_array_equal(d1[box], dc[box])               # same as the whole image's
    np.testing.assert_array_equal(n1[box], nc[box])
    d2, n2, (x0, y0) = distance_to_contour(mask, margin=12, crop=True)
    assert (x0, y0) == (xs.min() - 12, ys.min() - 12) and d2.shape == (box.any(1).sum(), box.any(0).sum())
    np.testing.assert_array_equal(d2, d1[y0:y0 + d2.shape[0], x0:x0 + d2.shape[1]])
    np.testing.assert_array_equal(n2, n1[y0:y0 + d2.shape[0], x0:x0 + d2.shape[1]])
    assert np.all(c[n1[..., 1], n1[..., 0]])                      # always a contour pixel
    assert np.all(d1 >= d0 - 1e-4)                                # never below the true one
    assert np.any(d1[~box] > d0[~box] + 1)                        # (where it is one)
    np.testing.assert_allclose(d1, np.hypot(n1[..., 0] - u, n1[..., 1] - v), rtol=1e-6)
