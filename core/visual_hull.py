"""Visual hull of one frame: coarse-to-fine carving of a silhouette-distance field, then a
watertight, manifold iso-surface.

Choices the paper leaves open (it cites [1]: volume intersection and discrete marching cubes),
made here:

* **The field.** Instead of a binary occupancy, every sample point X gets, per camera c, the
  signed distance (pixels, positive inside) from its projection to the silhouette contour,
  read bilinearly from a Euclidean distance transform of the mask, and converted to world
  units at X's depth (``d_px * z / f``). The hull's field is the (k+1)-th smallest of these
  over the cameras (k = ``tolerance``; k = 0 is the minimum, i.e. the plain intersection of
  the silhouette cones). Its zero set is the visual hull's surface and, unlike an occupancy,
  it varies linearly across a voxel, so the iso-surface sits within a small fraction of a
  voxel of the true hull instead of on a staircase.
* **Outside the image means no information.** A camera into whose image X does not project
  (or which has X behind it) abstains: it neither rejects nor accepts X. A point seen by no
  camera at all is outside. With the automatic bounds every hull point projects into every
  image, so this only matters for user-given bounds.
* **Tolerance.** A point survives when at most ``tolerance`` of the cameras that see it reject
  it (a bad mask can then not carve away a limb).
* **Bounds.** Found automatically: the silhouette's bounding box in each camera (undistorted)
  gives a convex pyramid containing the cone; the bounding box of the intersection of the
  pyramids is found exactly by 6 linear programs. With tolerance k > 0 the union of these
  boxes over all subsets leaving out k cameras is used. A coarse carve (about 32 cells along
  the longest side) then shrinks the box to the hull's, and ``resolution`` refers to that
  box's longest side (about the subject's height for a standing person). A user's box (a
  studio's capture volume, a floor, the box a data set supplies) is also a constraint: the
  field is clipped by the box's signed distance, so the hull ends at its faces. A carve
  cannot remove what every camera sees only behind the subject (under the feet when all the
  cameras look down, say); a box is how such space is cut away.
* **Coarse-to-fine.** Octree-like on a dense array: cells of 2^L fine steps are classified as
  certainly outside, certainly inside or unknown with a conservative test (the whole cell's
  ball, projected, must lie on one side of the contour: the distance at the centre must exceed
  the ball's projected radius times 1.2, for lens distortion and perspective, plus 1 pixel);
  only unknown cells are split. At the finest level the field is evaluated exactly at the
  points of unknown cells, and then at any other point where the sign of the field changes
  between neighbours, until the sign boundary is everywhere evaluated exactly. Points known
  to be inside or outside get +-1 voxel, which only their sign matters for.
* **Surface.** :func:`.marching_cubes.marching_tetrahedra` at level 0 (closed, manifold by
  construction). Components smaller than ``min_component`` of the total area are dropped
  (specks from mask noise); all larger ones are kept, since two people are two components.
"""
from __future__ import annotations

import itertools
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np
import scipy.ndimage as ndi
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

from .capture import Camera, Rig
from .marching_cubes import marching_tetrahedra
from .rowops import cross3, row_all, row_norms
from .silhouettes import mask_bounds

__all__ = ["HullError", "HullVolume", "silhouette_distance", "hull_bounds", "visual_hull",
           "hull_mesh", "visual_hull_mesh"]

#: Safety factor on a cell's projected radius in the conservative test (perspective + distortion).
_RADIUS_FACTOR = 1.2
#: Extra pixels in the conservative test (bilinear lookup, pixel discretisation).
_RADIUS_PIXELS = 1.0
#: Cells along the longest side in the coarse pass that tightens the bounds.
_COARSE_CELLS = 32
_CHUNK = 200_000
#: Outside-silhouette distances are clipped here (pixels): the distance transform is computed
#: only in the silhouette's box grown by this much. Clipping only makes the coarse test more
#: conservative, and the exact field's sign is unaffected.
_MAX_DISTANCE = 48.0


class HullError(ValueError):
    """Bad input to the visual hull, or an empty hull; the message names the camera/frame."""


class _NoAutomaticBounds(HullError):
    """The silhouettes give no finite box (too few cameras, too many subsets): pass bounds=."""


@dataclass
class HullVolume:
    """A carved visual hull on a regular grid.

    Attributes
    ----------
    field : (nx, ny, nz) float32
        Silhouette-distance field in world units, positive inside; exact near the surface,
        +-``voxel_size`` elsewhere (only the sign is meaningful there).
    origin : (3,) float64
        World position of sample ``[0, 0, 0]``.
    voxel_size : float
        Grid step (world units).
    tolerance : int
        How many cameras may reject a surviving point.
    exact : (nx, ny, nz) bool
        Where ``field`` was evaluated exactly.
    stats : dict
        Counts of evaluated points per level, for diagnostics.
    """

    field: np.ndarray
    origin: np.ndarray
    voxel_size: float
    tolerance: int = 0
    exact: np.ndarray | None = None
    stats: dict = field(default_factory=dict)

    @property
    def occupancy(self) -> np.ndarray:
        """(nx, ny, nz) bool, points inside the hull."""
        return self.field > 0

    @property
    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """World bounding box of the grid's sample points, ``(lo, hi)``."""
        hi = self.origin + self.voxel_size * (np.array(self.field.shape) - 1)
        return self.origin.copy(), hi

    def points(self, index) -> np.ndarray:
        """World positions of grid indices (n, 3)."""
        return self.origin + self.voxel_size * np.asarray(index, dtype=np.float64)

    def mesh(self, min_component: float = 0.01):
        """Iso-surface of the field; see :func:`hull_mesh`."""
        return hull_mesh(self, min_component=min_component)


# -- masks -----------------------------------------------------------------------------------
def _where(camera: Camera, frame) -> str:
    return f"camera {camera.name!r}" + (f", frame {frame}" if frame is not None else "")


def _check_masks(masks, rig: Rig, frame=None) -> list[np.ndarray]:
    masks = list(masks)
    if len(masks) != len(rig):
        raise HullError(f"{len(masks)} masks given for {len(rig)} cameras"
                        + (f" (frame {frame})" if frame is not None else ""))
    out = []
    for m, cam in zip(masks, rig):
        m = np.asarray(m)
        if m.ndim == 3 and m.shape[2] == 1:
            m = m[..., 0]
        if m.ndim != 2:
            raise HullError(f"{_where(cam, frame)}: mask must be a 2D (H, W) array, got shape {m.shape}")
        if m.shape != (cam.height, cam.width):
            raise HullError(f"{_where(cam, frame)}: mask is {m.shape[1]}x{m.shape[0]} but the "
                            f"camera's image is {cam.width}x{cam.height}")
        m = m.astype(bool)
        if not m.any():
            raise HullError(f"{_where(cam, frame)}: the mask is empty (no silhouette pixel)")
        out.append(m)
    return out


def silhouette_distance(mask, max_distance: float | None = None, crop: bool = False):
    """Signed Euclidean distance (pixels) to a silhouette's contour, positive inside.

    Parameters
    ----------
    mask : (H, W) bool
        Silhouette.
    max_distance : float, optional
        Outside distances are clipped to ``-max_distance``; the transform is then computed only
        in the silhouette's bounding box grown by that much (much faster for a small subject).
    crop : bool
        Return only that box and its offset instead of a full image.

    Returns
    -------
    D : (H, W) float32, or the cropped (h, w) float32 when ``crop``
        ``d - 0.5`` inside (d: distance to the nearest background pixel centre) and
        ``-(d - 0.5)`` outside, so that bilinear interpolation crosses 0 half-way between a
        silhouette pixel and a background pixel. Pixels beyond the image border are not
        background: the contour is only where the mask itself changes.
    offset : (int, int)
        ``(x0, y0)`` of the crop's top-left pixel; only returned when ``crop``.
    """
    m = np.asarray(mask, dtype=bool)
    H, W = m.shape
    x0, y0, x1, y1 = 0, 0, W, H
    box = mask_bounds(m) if max_distance is not None else None
    if box is not None:
        g = int(np.ceil(max_distance)) + 2
        x0, x1 = max(box[0] - g, 0), min(box[2] + g, W)
        y0, y1 = max(box[1] - g, 0), min(box[3] + g, H)
    c = m[y0:y1, x0:x1].astype(np.uint8)
    din, dout = _exact_distance(c), _exact_distance(1 - c)
    D = np.where(c > 0, din - 0.5, 0.5 - dout).astype(np.float32)
    if max_distance is not None:
        np.maximum(D, -np.float32(max_distance), out=D)
    if crop:
        return D, (x0, y0)
    if (x0, y0, x1, y1) == (0, 0, W, H):
        return D
    full = np.full((H, W), -np.float32(max_distance), dtype=np.float32)
    full[y0:y1, x0:x1] = D
    return full


def _exact_distance(c: np.ndarray) -> np.ndarray:
    """Euclidean distance (float32) of each pixel of ``c`` (uint8) to its nearest 0 pixel,
    the same whatever OpenCV's thread count.

    ``cv2.distanceTransform(..., DIST_MASK_PRECISE)`` is exact in its algorithm but not in its
    last bit: with one OpenCV thread (a machine or container with one CPU, or
    ``cv2.setNumThreads(1)``) 13.6 % of the pixels of the scale capture's 1024x768 masks came
    out 1 ulp away from the correctly rounded ``sqrt`` of the integer squared distance, while
    with 2, 4 or 8 threads every pixel was correctly rounded, the same as
    ``scipy.ndimage.distance_transform_edt`` (measured ad hoc on OpenCV 4.11, AMD EPYC; the
    sample's 320x240 masks came out the same either way, likely because OpenCV splits only
    larger images among its threads). Those ulps moved the visual hulls, so a track depended
    on the CPUs of the machine that ran it. Squaring, rounding to the integer and taking the
    root again gives the correctly rounded distance from either (the squared distances are
    integers, and a 1-ulp error moves them by far less than 0.5), for 0.3 ms on top of
    OpenCV's 1.1 ms for a 631 x 215 crop (scipy's exact transform alone took 4.2 ms).
    """
    import cv2

    d = cv2.distanceTransform(c, cv2.DIST_L2, cv2.DIST_MASK_PRECISE).astype(np.float64)
    np.multiply(d, d, out=d)
    np.rint(d, out=d)
    np.sqrt(d, out=d)
    return d.astype(np.float32)


def _bilinear(img: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    h, w = img.shape
    u = np.clip(u, 0, w - 1)
    v = np.clip(v, 0, h - 1)
    u0 = np.minimum(np.floor(u).astype(np.int64), w - 2)
    v0 = np.minimum(np.floor(v).astype(np.int64), h - 2)
    a, b = u - u0, v - v0
    i = v0 * w + u0
    f = img.ravel()
    return ((f[i] * (1 - a) + f[i + 1] * a) * (1 - b)
            + (f[i + w] * (1 - a) + f[i + w + 1] * a) * b)


class _Views:
    """Per-camera distance images and the per-point, per-camera signed distances."""

    def __init__(self, masks, rig: Rig, max_distance: float = _MAX_DISTANCE):
        self.rig = rig
        self.max_distance = float(max_distance)
        self.dist = [silhouette_distance(m, max_distance, crop=True) for m in masks]
        self.f = np.array([np.sqrt(c.fx * c.fy) for c in rig])
        self.fmax = np.array([max(c.fx, c.fy) for c in rig])

    def terms(self, X: np.ndarray):
        """Signed pixel distance d (n, C), depth z (n, C) and seen (n, C) for points X (n, 3)."""
        n, C = len(X), len(self.rig)
        d = np.zeros((n, C))
        z = np.zeros((n, C))
        seen = np.zeros((n, C), dtype=bool)
        for j, cam in enumerate(self.rig):
            uv = cam.project(X)
            zj = cam.depth(X)
            ok = (zj > 0) & row_all(np.isfinite(uv))
            ok &= (uv[:, 0] >= -0.5) & (uv[:, 0] <= cam.width - 0.5)
            ok &= (uv[:, 1] >= -0.5) & (uv[:, 1] <= cam.height - 0.5)
            D, (x0, y0) = self.dist[j]
            u, v = uv[:, 0] - x0, uv[:, 1] - y0
            in_crop = ok & (u >= 0) & (u <= D.shape[1] - 1) & (v >= 0) & (v <= D.shape[0] - 1)
            dj = np.full(n, -self.max_distance)
            dj[in_crop] = _bilinear(D, u[in_crop], v[in_crop])
            d[:, j], z[:, j], seen[:, j] = dj, zj, ok
        return d, z, seen

    def field(self, X: np.ndarray, k: int) -> np.ndarray:
        """The hull field (world units, positive inside) at points X (n, 3)."""
        out = np.empty(len(X))
        for s in range(0, len(X), _CHUNK):
            d, z, seen = self.terms(X[s:s + _CHUNK])
            w = np.where(seen, d * z / self.f, np.inf)
            kk = min(k, w.shape[1] - 1)
            val = np.partition(w, kk, axis=1)[:, kk]
            val[~seen.any(1)] = -np.inf
            out[s:s + _CHUNK] = val
        return out

    def classify(self, X: np.ndarray, radius: float, k: int) -> np.ndarray:
        """Conservative class of balls (centre X, radius): -1 all outside, +1 all inside, 0 unknown."""
        out = np.empty(len(X), dtype=np.int8)
        for s in range(0, len(X), _CHUNK):
            d, z, seen = self.terms(X[s:s + _CHUNK])
            with np.errstate(divide="ignore", invalid="ignore"):
                r_px = _RADIUS_FACTOR * radius * self.fmax / (z - radius) + _RADIUS_PIXELS
            near = z > radius
            # Distance of the projected centre from the image rectangle, to know whether the
            # whole ball is inside the image (then the camera's verdict is certain) or wholly
            # outside it (the camera certainly abstains).
            margin = self._image_margin(X[s:s + _CHUNK])
            inside_img = near & (margin > r_px)
            unseen = (near & (margin < -r_px)) | (z < -radius)    # the camera surely abstains
            sure_rej = inside_img & (d < -r_px)
            sure_acc = inside_img & (d > r_px)
            n_cam = d.shape[1]
            cls = np.zeros(len(d), dtype=np.int8)
            cls[(sure_rej.sum(1) > k) | unseen.all(1)] = -1
            sure_in = ((n_cam - (sure_acc | unseen).sum(1)) <= k) & sure_acc.any(1)
            cls[sure_in & (cls == 0)] = 1
            out[s:s + _CHUNK] = cls
        return out

    def _image_margin(self, X):
        """(n, C) signed pixel distance of projections from the image border (positive inside)."""
        m = np.full((len(X), len(self.rig)), -np.inf)
        for j, cam in enumerate(self.rig):
            uv = cam.project(X)
            mj = np.minimum.reduce([uv[:, 0] + 0.5, cam.width - 0.5 - uv[:, 0],
                                    uv[:, 1] + 0.5, cam.height - 0.5 - uv[:, 1]])
            m[:, j] = np.where(np.isfinite(mj), mj, -np.inf)
        return m


# -- bounds ----------------------------------------------------------------------------------
def _frustum_halfspaces(mask: np.ndarray, cam: Camera):
    """Half-spaces ``A X <= b`` (world) of the pyramid over the mask's undistorted bounding box."""
    import cv2

    contours, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    pts = np.concatenate([c.reshape(-1, 2) for c in contours]).astype(np.float64)
    pts = np.concatenate([pts + o for o in ((-0.5, -0.5), (0.5, -0.5), (-0.5, 0.5), (0.5, 0.5))])
    xn = cam.ray_directions(pts) @ cam.R.T            # camera-frame rays
    xn = xn[:, :2] / xn[:, 2:3]
    pad = 1.0 / min(cam.fx, cam.fy)
    (x0, y0), (x1, y1) = xn.min(0) - pad, xn.max(0) + pad
    R, t = cam.R, cam.t
    A = np.array([R[0] - x1 * R[2], x0 * R[2] - R[0], R[1] - y1 * R[2], y0 * R[2] - R[1]])
    b = -np.array([t[0] - x1 * t[2], x0 * t[2] - t[0], t[1] - y1 * t[2], y0 * t[2] - t[1]])
    return A, b


def _lp_box(A, b):
    """Bounding box of the polytope ``A X <= b``, or None when empty; raises when unbounded."""
    from scipy.optimize import linprog

    lo, hi = np.empty(3), np.empty(3)
    for axis in range(3):
        for sign in (1.0, -1.0):
            c = np.zeros(3)
            c[axis] = sign
            r = linprog(c, A_ub=A, b_ub=b, bounds=[(None, None)] * 3, method="highs")
            if r.status == 2:
                return None
            if r.status == 3:
                raise _NoAutomaticBounds("the silhouette cones do not bound a finite volume "
                                         "(cameras too few or parallel); pass bounds=")
            if r.status != 0:
                raise HullError(f"bounding-volume linear program failed: {r.message}")
            (lo if sign > 0 else hi)[axis] = r.x[axis]
    return lo, hi


def hull_bounds(masks, rig: Rig, tolerance: int = 0, frame=None):
    """Bounding box of the intersection of the silhouettes' bounding pyramids.

    Parameters
    ----------
    masks : sequence of (H, W) bool
        One silhouette per camera of ``rig``.
    rig : Rig
    tolerance : int
        Number of cameras allowed to reject a point; the box then covers every intersection
        that leaves out ``tolerance`` cameras.
    frame : int, optional
        Only used in messages.

    Returns
    -------
    lo, hi : (3,) float64
        World-space box containing the visual hull.

    Raises
    ------
    HullError
        Bad masks, or pyramids that do not intersect (naming the camera whose removal makes
        them intersect, when there is one).
    """
    masks = _check_masks(masks, rig, frame)
    k = int(tolerance)
    hs = [_frustum_halfspaces(m, c) for m, c in zip(masks, rig)]
    n = len(rig)
    if k >= n:
        raise HullError(f"tolerance {k} must be smaller than the number of cameras ({n})")
    from math import comb

    if comb(n, k) > 500:
        raise _NoAutomaticBounds(f"tolerance {k} with {n} cameras: too many camera subsets for "
                                 "automatic bounds; pass bounds=")
    lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
    for left_out in itertools.combinations(range(n), k):
        use = [i for i in range(n) if i not in left_out]
        box = _lp_box(np.concatenate([hs[i][0] for i in use]), np.concatenate([hs[i][1] for i in use]))
        if box is not None:
            lo, hi = np.minimum(lo, box[0]), np.maximum(hi, box[1])
    if not np.all(np.isfinite(lo)):
        culprit = ""
        if k == 0 and n > 2:
            for i in range(n):
                use = [j for j in range(n) if j != i]
                if _lp_box(np.concatenate([hs[j][0] for j in use]),
                           np.concatenate([hs[j][1] for j in use])) is not None:
                    culprit = f"; without {_where(rig[i], None)} they do (its mask or calibration is wrong?)"
                    break
        raise HullError("empty visual hull: the silhouette cones do not intersect"
                        + (f" (frame {frame})" if frame is not None else "") + culprit)
    return lo, hi


# -- carving ---------------------------------------------------------------------------------
def _grid_points(origin, step, shape):
    idx = np.indices(shape).reshape(3, -1).T
    return idx, origin + step * idx


def _coarse_box(views: _Views, lo, hi, k: int, rig: Rig, frame):
    """Shrink ``(lo, hi)`` to the cells a coarse conservative carve keeps."""
    ext = hi - lo
    step = ext.max() / _COARSE_CELLS
    shape = np.maximum(np.ceil(ext / step).astype(int), 1)
    origin = lo + step / 2
    idx, X = _grid_points(origin, step, shape)
    cls = views.classify(X, step * np.sqrt(3) / 2, k)
    keep = cls >= 0
    if not keep.any():
        raise HullError("empty visual hull: no part of the bounding volume survives carving"
                        + (f" (frame {frame})" if frame is not None else ""))
    # Every camera must see some of what survives.
    for j, cam in enumerate(rig):
        uv = cam.project(X[keep])
        ok = row_all(np.isfinite(uv)) & (uv[:, 0] >= -0.5) & (uv[:, 0] <= cam.width - 0.5) \
            & (uv[:, 1] >= -0.5) & (uv[:, 1] <= cam.height - 0.5)
        if not ok.any():
            raise HullError(f"{_where(cam, frame)} sees nothing: the hull's volume projects "
                            "outside its image")
    kx = X[keep]
    return kx.min(0) - step, kx.max(0) + step


def visual_hull(masks, rig: Rig, voxel_size: float | None = None, resolution: int = 100,
                tolerance: int = 0, bounds=None, frame=None) -> HullVolume:
    """Carve the visual hull of one frame's silhouettes, coarse to fine.

    Parameters
    ----------
    masks : sequence of (H, W) array_like
        One silhouette per camera of ``rig`` (non-zero = subject), of that camera's image size.
    rig : Rig
        Calibrated cameras; projection includes their lens distortion.
    voxel_size : float, optional
        Fine grid step in world units. Default: the longest side of the hull's bounding box
        divided by ``resolution``.
    resolution : int
        Fine voxels along the longest side of the hull's bounding box when ``voxel_size`` is
        not given (100: 1% of a standing subject's height).
    tolerance : int
        A point survives when at most this many cameras reject it.
    bounds : ((3,), (3,)) array_like, optional
        World box ``(lo, hi)`` that clips the hull (a constraint: the carve runs in its
        intersection with the automatic box, or in it alone when that cannot be found).
        Default: found from the silhouette cones (:func:`hull_bounds`); either way then
        tightened by a coarse carve.
    frame : int, optional
        Frame number, only used in error messages.

    Returns
    -------
    HullVolume

    Raises
    ------
    HullError
        Mask count or size mismatch, an empty mask, a camera that sees none of the volume, or
        an empty hull; the message names the camera (and frame).
    """
    masks = _check_masks(masks, rig, frame)
    k = int(tolerance)
    if not 0 <= k < len(rig):
        raise HullError(f"tolerance must be in [0, {len(rig) - 1}], got {tolerance}")
    box = None
    if bounds is None:
        lo, hi = hull_bounds(masks, rig, k, frame)
    else:
        lo, hi = (np.asarray(b, dtype=np.float64).reshape(3) for b in bounds)
        if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi)) and np.all(hi > lo)):
            raise HullError(f"bounds must be finite with lo < hi, got {lo.tolist()} {hi.tolist()}")
        box = (lo.copy(), hi.copy())
        # a constraint, not a replacement: carve in its intersection with the cones' box (a
        # generous box, or one that only sets the floor, then works as well as a tight one)
        try:
            alo, ahi = hull_bounds(masks, rig, k, frame)
        except _NoAutomaticBounds:
            alo, ahi = lo, hi
        lo, hi = np.maximum(lo, alo), np.minimum(hi, ahi)
        if not np.all(hi > lo):
            raise HullError(f"empty visual hull: the given bounds {box[0].tolist()} - "
                            f"{box[1].tolist()} miss the silhouette cones' box {alo.tolist()} - "
                            f"{ahi.tolist()}" + (f" (frame {frame})" if frame is not None else ""))
    views = _Views(masks, rig)
    lo, hi = _coarse_box(views, lo, hi, k, rig, frame)
    if voxel_size is None:
        if int(resolution) < 4:
            raise HullError(f"resolution must be at least 4, got {resolution}")
        voxel_size = float((hi - lo).max() - 2 * (hi - lo).max() / (_COARSE_CELLS + 2)) / int(resolution)
    s = float(voxel_size)
    if not s > 0:
        raise HullError(f"voxel_size must be positive, got {voxel_size}")

    n_fine = np.ceil((hi - lo) / s).astype(int) + 1
    levels = max(0, int(np.floor(np.log2(max(n_fine.max() / 8, 1)))))
    cell = 1 << levels
    shape = (np.ceil(n_fine / cell).astype(int)) * cell
    origin = (lo + hi) / 2 - s * (shape - 1) / 2
    stats = {"levels": levels, "shape": tuple(int(x) for x in shape)}

    label = np.zeros(tuple(shape), dtype=np.int8)     # fine-point labels from coarse cells
    # Octree descent on cell indices at each level.
    cells = np.indices(tuple(shape // cell)).reshape(3, -1).T
    for lev in range(levels, 0, -1):
        size = 1 << lev
        centre = origin + s * (cells * size + (size - 1) / 2)
        radius = s * (size - 1) * np.sqrt(3) / 2
        cls = views.classify(centre, radius, k)
        stats[f"level{lev}"] = int(len(cells))
        for c, val in ((cells[cls == 1], 1), (cells[cls == -1], -1)):
            if len(c):
                _fill_blocks(label, c, size, val)
        unknown = cells[cls == 0]
        cells = (unknown[:, None, :] * 2 + np.array(list(itertools.product((0, 1), repeat=3)))[None]
                 ).reshape(-1, 3)
    # Finest level: exact field at the points of unknown cells.
    fieldv = (label.astype(np.float32) * np.float32(s))
    exact = np.zeros(tuple(shape), dtype=bool)
    todo = cells
    n_exact = 0
    for _ in range(50):
        if len(todo) == 0:
            break
        vals = views.field(origin + s * todo, k)
        fieldv[tuple(todo.T)] = np.clip(vals, -1e30, 1e30)
        exact[tuple(todo.T)] = True
        n_exact += len(todo)
        sign = fieldv > 0
        fp = np.ones((3, 3, 3), dtype=bool)
        boundary = ndi.binary_dilation(sign, fp) & ndi.binary_dilation(~sign, fp)
        todo = np.argwhere(boundary & ~exact)
    stats["exact"] = n_exact
    if box is not None:
        _clip_to_box(fieldv, origin, s, *box)
    if not (fieldv > 0).any():
        raise HullError("empty visual hull: no voxel survives carving"
                        + (f" (frame {frame})" if frame is not None else ""))
    return HullVolume(fieldv, origin, s, k, exact, stats)


def _clip_to_box(fieldv, origin, step, lo, hi):
    """``field <- min(field, box SDF)`` in place (the box's signed distance, positive inside;
    exact inside and on the faces' outer side, which is all the iso-surface needs)."""
    axes = [origin[a] + step * np.arange(fieldv.shape[a]) for a in range(3)]
    d = [np.minimum(x - lo[a], hi[a] - x).astype(np.float32) for a, x in enumerate(axes)]
    sdf = np.minimum(np.minimum(d[0][:, None, None], d[1][None, :, None]), d[2][None, None, :])
    np.minimum(fieldv, sdf, out=fieldv)


def _fill_blocks(label, cells, size, val):
    """Set the fine-point blocks of ``cells`` (at block size ``size``) to ``val``."""
    off = np.indices((size,) * 3).reshape(3, -1).T
    pts = (cells[:, None, :] * size + off[None]).reshape(-1, 3)
    label[tuple(pts.T)] = val


# -- surface ---------------------------------------------------------------------------------
def _components(F, n):
    E = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
    A = sp.coo_matrix((np.ones(len(E)), (E[:, 0], E[:, 1])), shape=(n, n))
    return connected_components(A, directed=False)[1]


def hull_mesh(volume: HullVolume, min_component: float = 0.01):
    """Watertight, manifold surface of a carved hull.

    Parameters
    ----------
    volume : HullVolume
    min_component : float
        Connected components with less than this fraction of the total surface area are
        dropped (specks); all others are kept.

    Returns
    -------
    V : (n, 3) float64
    F : (m, 3) int32
        Closed, manifold, counter-clockwise seen from outside; possibly several components.
    """
    V, F = marching_tetrahedra(volume.field, 0.0, volume.voxel_size, volume.origin)
    if len(F) == 0:
        raise HullError("empty visual hull: nothing to mesh")
    lab = _components(F, len(V))
    area = 0.5 * row_norms(cross3(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]]))
    comp_area = np.bincount(lab[F[:, 0]], weights=area, minlength=lab.max() + 1)
    keep_c = comp_area >= min_component * comp_area.sum()
    F = F[keep_c[lab[F[:, 0]]]]
    used = np.unique(F)
    remap = np.full(len(V), -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    return V[used], remap[F].astype(np.int32)


def visual_hull_mesh(masks, rig: Rig, target_vertices: int | None = 20000, voxel_size=None,
                     resolution: int = 100, tolerance: int = 0, bounds=None, frame=None,
                     min_component: float = 0.01, remesh_iterations: int = 5,
                     return_stats: bool = False):
    """Visual hull mesh of one frame, optionally remeshed to near-uniform edges.

    Parameters are those of :func:`visual_hull` and :func:`hull_mesh`, plus
    ``target_vertices`` (None: return the raw iso-surface), ``remesh_iterations``
    (see :func:`.remesh.isotropic_remesh`) and ``return_stats``.

    Returns
    -------
    V : (n, 3) float64
    F : (m, 3) int32
        Watertight, manifold, outward oriented.
    stats : dict, only with ``return_stats``
        The remesher's (:func:`.remesh.isotropic_remesh`); empty without remeshing.
    """
    vol = visual_hull(masks, rig, voxel_size=voxel_size, resolution=resolution,
                      tolerance=tolerance, bounds=bounds, frame=frame)
    V, F = hull_mesh(vol, min_component=min_component)
    stats = {}
    if target_vertices is not None:
        from .remesh import isotropic_remesh

        V, F, stats = isotropic_remesh(V, F, target_vertices=target_vertices,
                                       iterations=remesh_iterations, return_stats=True)
    return (V, F, stats) if return_stats else (V, F)
