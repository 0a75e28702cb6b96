"""The committed synthetic captures (samples/sample, and samples/kimono, samples/crossing when
present): complete, and their calibration is exactly the camera Blender rendered with (the
ground-truth mesh projected by core lands on the rendered masks to a fraction of a pixel).
"""
from pathlib import Path

import cv2
import numpy as np
import pytest

from elastic_mesh_capture.core.capture_file import load_capture

SAMPLES = Path(__file__).resolve().parent.parent / "samples"
SS = 4  # supersampling of the reference rasteriser


@pytest.fixture(scope="module", params=["sample", "kimono", "crossing"])
def capture(request):
    folder = SAMPLES / request.param
    if request.param != "sample" and not (folder / "capture.json").exists():
        pytest.skip(f"{folder} not rendered (samples/render_capture.py {request.param})")
    return load_capture(folder)


@pytest.fixture(scope="module")
def gt(capture):
    assert capture.ground_truth is not None and capture.ground_truth.exists()
    with np.load(capture.ground_truth) as z:
        return {k: z[k] for k in z.files}


def _mask(capture, cam, frame):
    m = capture.masks.read(cam, capture.frame_key(frame))
    assert m.ndim == 2 and m.dtype == np.uint8, f"{cam} {frame}: mask should be 8-bit grey"
    assert set(np.unique(m)) <= {0, 255}, f"{cam} {frame}: mask holds values other than 0/255"
    return m > 0


def _raster(camera, V, F):
    """Silhouette of the mesh: pixels whose area is more than half covered (4x4 supersampled)."""
    uv = camera.project(V)
    # OpenCV pixel i spans [i - 0.5, i + 0.5]; supersampled pixel j covers [j - 0.5, j + 0.5]/SS
    uvs = SS * (uv + 0.5) - 0.5
    tri = np.round(uvs[F] * 16).astype(np.int32)  # 4 bits of sub-pixel precision
    big = np.zeros((camera.height * SS, camera.width * SS), np.uint8)
    for t in tri:  # a reference rasteriser in a test: per triangle is fine
        cv2.fillConvexPoly(big, t, 1, lineType=cv2.LINE_8, shift=4)
    cover = big.reshape(camera.height, SS, camera.width, SS).mean(axis=(1, 3))
    return cover > 0.5, uv


def kabsch_residual(A, B):
    """RMS distance left after the best rigid motion taking A (n, 3) onto B (n, 3)."""
    a, b = A - A.mean(0), B - B.mean(0)
    U, _, Vt = np.linalg.svd(a.T @ b)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    return float(np.sqrt(np.mean(np.sum((a @ R.T - b) ** 2, axis=1))))


def test_layout_and_completeness(capture, gt):
    assert len(capture.rig) >= 8
    assert capture.check() == []
    frames = capture.frame_numbers
    assert len(frames) >= 8
    np.testing.assert_array_equal(gt["frames"], frames)
    for cam in capture.rig:
        assert capture.images.frames(cam.name) == frames, cam.name
        assert capture.masks.frames(cam.name) == frames, cam.name
        img = capture.images.read(cam.name, frames[0])
        assert img.shape == (cam.height, cam.width, 3) and img.dtype == np.uint8
    # a few masks, every camera: non-empty, not touching the border, and sized sensibly
    for cam in capture.rig:
        for f in (frames[0], frames[-1]):
            m = _mask(capture, cam.name, f)
            frac = m.mean()
            assert 0.03 < frac < 0.6, f"{cam.name} frame {f}: mask covers {frac:.3f} of the image"
            assert not (m[0].any() or m[-1].any() or m[:, 0].any() or m[:, -1].any())


def test_intrinsics_vary_like_a_real_rig(capture):
    K = np.array([c.K for c in capture.rig])
    assert np.any(np.abs(K[:, 0, 0] - K[:, 1, 1]) > 1.0), "some camera should have fx != fy"
    centred = np.array([[(c.width - 1) / 2, (c.height - 1) / 2] for c in capture.rig])
    assert np.all(np.abs(K[:, :2, 2] - centred).max(axis=1) > 0.5), "principal points off-centre"
    assert not any(c.has_distortion for c in capture.rig)
    z = capture.rig.centers()[:, 2]
    assert len(np.unique(np.round(z, 3))) >= 2, "cameras at two heights"


def test_ground_truth_projects_onto_masks(capture, gt):
    """Core's projection of the GT mesh reproduces Blender's silhouettes to a fraction of a pixel."""
    F = gt["faces"]
    frames = list(gt["frames"])
    for f in (frames[0], frames[len(frames) // 2]):
        V = gt["vertices"][frames.index(f)].astype(np.float64)
        for cam in capture.rig:
            m = _mask(capture, cam.name, f)
            sil, uv = _raster(cam, V, F)
            ij = np.round(uv).astype(int)
            # every vertex lies on the mask or within one pixel of it (rim vertices sit on the
            # silhouette's edge, so about half of them round to the pixel just outside)
            near = cv2.dilate(m.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
            assert near[ij[:, 1], ij[:, 0]].mean() >= 0.999, f"{cam.name} frame {f}"
            assert m[ij[:, 1], ij[:, 0]].mean() >= 0.90, f"{cam.name} frame {f}"
            ys, xs = np.nonzero(m)
            bb_mask = np.array([xs.min(), ys.min(), xs.max(), ys.max()])
            bb_gt = np.r_[uv.min(axis=0), uv.max(axis=0)]
            assert np.abs(bb_mask - bb_gt).max() <= 1.5, f"{cam.name} frame {f}: bbox {bb_mask} vs {bb_gt}"
            iou = (sil & m).sum() / (sil | m).sum()
            assert iou > 0.99, f"{cam.name} frame {f}: IoU {iou:.4f}"
            c_mask = np.array([xs.mean(), ys.mean()])
            yr, xr = np.nonzero(sil)
            c_gt = np.array([xr.mean(), yr.mean()])
            assert np.abs(c_mask - c_gt).max() < 0.25, f"{cam.name} frame {f}: centroid {c_mask} vs {c_gt}"


def test_texture_is_visible(capture):
    """The images show a textured subject: strong colour variation inside the mask."""
    cam = capture.rig[0].name
    f = capture.frame_numbers[0]
    img = capture.images.read(cam, f).astype(np.float64)
    m = _mask(capture, cam, f)
    inner = cv2.erode(m.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    assert img[inner].std(axis=0).min() > 20
    outer = cv2.dilate(m.astype(np.uint8), np.ones((5, 5), np.uint8)) == 0
    assert img[outer].max() == 0, "background should be black away from the antialiased edge"


def test_topology_fixed_and_motion_non_rigid(gt):
    F, V, h = gt["faces"], gt["vertices"].astype(np.float64), float(gt["height"])
    assert F.dtype == np.int32 and F.ndim == 2 and F.shape[1] == 3
    assert V.ndim == 3 and V.shape[0] == len(gt["frames"]) and F.max() < V.shape[1]
    assert gt["uv"].shape == (len(F), 3, 2)
    assert 1.0 <= h <= 2.0
    # closed, consistently oriented surface: every directed edge appears once, reversed once
    e = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
    fwd = {tuple(x) for x in e.tolist()}
    assert len(fwd) == len(e) and all((b, a) in fwd for a, b in fwd)
    disp = np.linalg.norm(V[1:] - V[0], axis=2).max(axis=1)
    # over the capture some vertex moves > 0.1 h (0.19 h sample, 0.20 h kimono, 0.43 h crossing)
    assert disp.max() > 0.1 * h, "subject should move"
    # ... at a 25 fps-like rate: a performer moves ~1-2 % of their height per frame
    step_all = np.linalg.norm(np.diff(V, axis=0), axis=2) / h
    assert 0.005 < step_all.mean() < 0.025, f"mean motion per frame {step_all.mean():.4f} h"
    assert step_all.max() < 0.05, f"largest motion per frame {step_all.max():.4f} h"
    res = np.array([kabsch_residual(V[0], V[t]) for t in range(1, len(V))])
    assert res.max() > 0.02 * h, f"motion looks rigid (Kabsch residual {res.max():.4f})"
    # and the motion is smooth: consecutive frames are closer than the first and last
    step = np.linalg.norm(np.diff(V, axis=0), axis=2).max(axis=1)
    assert step.max() < disp.max()


def test_crossing_legs_touch():
    """The crossing capture's legs start apart and end touching (their surfaces meet)."""
    from scipy.spatial import cKDTree

    folder = SAMPLES / "crossing"
    if not (folder / "ground_truth.npz").exists():
        pytest.skip("samples/crossing not rendered")
    with np.load(folder / "ground_truth.npz") as z:
        V, part, names = z["vertices"], z["part"], list(z["part_names"])
    left, right = names.index("left_leg"), names.index("right_leg")
    gaps = []
    for X in V:
        A, B = X[part == left], X[part == right]
        A, B = A[A[:, 2] < 0.7], B[B[:, 2] < 0.7]  # below the hips, where they could only touch by crossing
        gaps.append(cKDTree(B).query(A)[0].min())
    assert gaps[0] > 0.05 and min(gaps) < 0.01, gaps
