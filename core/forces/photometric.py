"""F_e, the photometric force: ``F_e = -grad E_e`` (Eq. (2)) with the photo-consistency E_e of
Eq. (3),

    E_e(q_v) = [ sum_{c in C_v0} |p_{v0,c} - pbar|^2 + sum_{c in C_v} |p_{v,c} - pbar|^2 ]
               / (N(C_v0) + N(C_v)).

Choices (the paper leaves them open):

* **Texture p** is a ``size x size`` (default 3 x 3) grid of points on the tangent plane of the
  vertex, ``spacing`` apart (default 0.5 mean edge lengths, so the 3 x 3 patch spans one edge),
  projected into each camera with its full model (distortion included) and sampled bilinearly
  (``cv2.remap``) in **RGB**. The same 3D points are sampled in every camera, so the patches
  correspond point for point, foreshortening included. Luminance alone would sample a third
  of the channels, but it tracked worse: with the tracker fed grey images (ad hoc at
  82821bb), kimono-full's worst-frame drift was 1.04 % against 0.89 % (docs/method.md). A
  patch twice as wide reaches farther but places less precisely: tracked with spacing 1.0
  (the patches of t+1 and the references alike), kimono-full's worst-frame drift went from
  1.01 to 1.14 % and crossing-full's from 0.92 to 1.37 % (ad hoc at commit 318d097 on an AMD
  EPYC host, from the report's unjittered frame-0 meshes). The tangent frame is
  ``t1 = normalise(n x a)``, ``t2 = n x t1`` with ``a`` the world x axis (y if ``n`` is nearly
  parallel to x); its rotation about ``n`` does not matter among the cameras of one frame,
  which share it. Between ``t`` and ``t+1`` it does where the surface turns about its normal
  (a patch facing x on a limb that swings about x keeps its world-axis frame while the texture
  under it turns). A frame attached to the surface instead (``t1`` towards a fixed neighbour
  vertex, at ``t`` for the reference and at ``t+1`` for the patch) was tried ad hoc at commit
  a4a5998: worst-frame mean drift 1.22 % on kimono-full against 1.14 % (worse by more than its
  noise), 1.31 % against 1.35 % on crossing-full (within its noise). The frame then moves
  with the vertex being placed and with its neighbour's errors, and the analytic gradient
  below assumes a fixed frame.
* **Normalisation** (``normalize="zncc"``, default): each patch has its per-channel mean removed
  and is divided by ``sqrt(mean square + eps^2)`` (``eps = 0.02``, i.e. 5 of 256 levels), so
  that gain and offset differences between cameras do not count as inconsistency and flat,
  textureless patches (all values near 0) carry little weight. ``normalize="none"`` uses the raw
  RGB values in [0, 1].
* **A camera counts** (is in C_v) when ``visible[v, c]``, the vertex normal makes an angle
  with the direction to the camera whose cosine is at least ``min_cos`` (default 0.3, about 73
  degrees: grazing views sample a strongly foreshortened, blurred patch; on the synthetic
  textured sphere they raise E_e at the true surface from ~0.01 to ~3.7), and every sample of the patch, at every
  offset of the finite difference, falls inside its image. A vertex with fewer than two
  textures in all has E_e = 0 and no force.
* **grad E_e** by central finite differences (``delta = 0.25`` mean edge lengths). Along the
  **normal** always: E_e is evaluated with the patch moved to ``q +- delta n``. Along the two
  **tangents** too when the textures of ``t`` are given (``reference``, i.e. while tracking,
  ``tangential=True``): the patch of ``t+1`` then moves over the surface while the textures of
  ``t`` stay where they were sampled, so E_e changes when the vertex slides, and its tangential
  gradient is what stops textures from sliding (the paper's alpha = 0 ablation). Without a
  reference (frame 0, the intra-frame deformation of [1]) all cameras see the same surface
  point wherever the vertex slides, the tangential gradient carries no information, and only
  the normal is used (as in [1]'s search along the normal). Visibility is not recomputed for
  the offsets.
* **Analytic gradient** (``gradient="analytic"``, the default): instead of re-sampling the
  patch at the offsets, grad E_e is computed by the chain rule. With ``N`` textures and mean
  ``pbar`` (both including the C_v0 terms, which are fixed),
  ``grad E_e = 2/N sum_{c in C_v} J_c^T M_c^T (p_c - pbar)``, where ``J_c`` (2 x 3) is the
  projection's Jacobian at the vertex (distortion included) and ``M_c = dp_c/duv`` (D x 2)
  the derivative of the normalised patch with respect to a shift of all its samples in the
  image, from the x/y derivatives of each RGB channel (Sobel / 8, sampled bilinearly with the
  values in one 9-channel ``cv2.remap``) through the ZNCC normalisation
  (``dp = (dc - p mean(p . dc)) / rms``). This is the derivative of what the finite
  differences approximate (a translation of the whole patch with a fixed tangent frame),
  restricted to the normal without a reference, exactly as they are. Approximations, measured
  on the synthetic sphere (tests/_sphere_scene.py, tools/bench_speed.py): the patch samples
  are placed by the first-order expansion of the projection about the vertex
  (``uv_i = uv(q) + J (a_i t1 + b_i t2)``, second order below 0.05 px for a patch one edge
  wide), and the derivative is local where the finite difference averages over +- 0.25
  edges; per-vertex directions agree with the finite differences (median cosine 0.99-1.0;
  > 0.95 of the vertices within 90 degrees). One patch sampling per (vertex, camera) pair
  instead of three (normal) or seven (with tangents): 2.4x faster on 41k vertices and 15
  cameras with tangents. ``gradient="fd"`` keeps the finite differences.
* **Search along the normal** (``gradient="search"``), as in [1]: E_e is evaluated at
  ``2 search_steps + 1`` offsets spread evenly over ``+- search_range`` mean edge lengths
  along the normal (default 3 edges in steps of a quarter edge), and the force is the offset
  to the lowest, refined to a fraction of a step by the parabola through it and its two
  neighbours (zero where no offset is lower than the vertex itself). Unlike the gradient,
  whose reach is about the patch's half width, it finds a surface an edge or more away; its
  minimum is only as precise as the step and it follows noise where E_e is flat, so the
  tracker uses it only to start the frame-0 deformation, which the gradient then finishes
  (:class:`core.tracker.TrackerSettings` ``initial_search``). Since a camera must pass at
  every offset, the middle offset and then the outermost two are sampled first and the
  rest only for the pairs that passed them (:func:`_search_cameras`): the same result
  for far less work where textures are scarce.
* **Cost** (finite differences): E_e is accumulated camera by camera from running sums (``N``, ``sum p``,
  ``sum |p|^2``; ``E = mean |p|^2 - |mean p|^2``), so memory is O(n) and one call costs three
  patch samplings per visible (vertex, camera) pair.
* The textures at ``t`` (``p_{v0,c}`` at the fixed ``q_v0``) are sampled once per frame with
  :func:`reference_textures` and passed in as ``reference``; without it (frame 0, the
  intra-frame deformation) only the C_v terms are used. The tracker adds the first frame's
  textures to them (:meth:`TextureStats.combined`, ``TrackerSettings.anchor_weight``).
"""
from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from ..rowops import cross3, divide_rows, row_all, row_any, row_norms, scale_rows
from ..silhouettes import mask_bounds
from ..threads import map_threads, worker_count
from . import ForceInputError, View

__all__ = ["TextureStats", "tangent_frames", "patch_offsets", "sample_patches",
           "reference_textures", "photometric_energy", "photometric_force", "prepare_view"]

_EPS = 0.02
#: A (vertex, camera) texture whose RMS contrast (per channel, values in [0, 1]) is below this
#: is left out of C_v: photo-consistency is undefined on a flat patch, and its normalised values
#: are image noise. Without the gate, the near-uniform legs of the `crossing` capture turn F_e
#: into noise that crumples the frame-0 mesh (measured in BENCHMARKS.md). 0.04 is 10 grey levels.
MIN_CONTRAST = 0.04
#: how :func:`photometric_force` differentiates E_e when not told: "analytic" or "fd"
DEFAULT_GRADIENT = "analytic"
_COLS = 4096          # cv2.remap map width (maps must stay below 32767 in each dimension)


@dataclass
class TextureStats:
    """Running sums over the cameras that see each vertex, for Eq. (3).

    Attributes
    ----------
    count : (n,) float64
        Number of textures.
    sum : (n, D) float64
        Sum of texture vectors (``D = 3 size^2``).
    sumsq : (n,) float64
        Sum of squared norms.
    """

    count: np.ndarray
    sum: np.ndarray
    sumsq: np.ndarray

    @classmethod
    def zeros(cls, n: int, D: int) -> "TextureStats":
        return cls(np.zeros(n), np.zeros((n, D)), np.zeros(n))

    def scaled(self, weight: float) -> "TextureStats":
        """These textures, each counted ``weight`` times."""
        w = float(weight)
        return TextureStats(self.count * w, self.sum * w, self.sumsq * w)

    def rows(self, idx) -> "TextureStats":
        """The sums of the vertices ``idx`` only (an index or boolean array)."""
        return TextureStats(self.count[idx], self.sum[idx], self.sumsq[idx])

    def combined(self, other: "TextureStats") -> "TextureStats":
        """The textures of both (per vertex)."""
        return TextureStats(self.count + other.count, self.sum + other.sum,
                            self.sumsq + other.sumsq)

    def energy(self, other: "TextureStats | None" = None) -> np.ndarray:
        """E_e (n,) of these textures (plus ``other``'s): mean squared distance to the mean;
        0 where fewer than two textures."""
        N, S, Q = self.count, self.sum, self.sumsq
        if other is not None:
            N, S, Q = N + other.count, S + other.sum, Q + other.sumsq
        with np.errstate(invalid="ignore", divide="ignore"):
            E = Q / N - np.sum(S * S, axis=1) / (N * N)
        return np.where(N >= 2, np.maximum(E, 0.0), 0.0)


def tangent_frames(normals):
    """Two unit tangent vectors (n, 3) each, orthogonal to ``normals`` and to each other."""
    N = np.asarray(normals, np.float64)
    a = np.zeros_like(N)
    use_y = np.abs(N[:, 0]) > 0.9
    a[~use_y, 0] = 1.0
    a[use_y, 1] = 1.0
    t1 = cross3(N, a)
    t1 = divide_rows(t1, np.maximum(row_norms(t1), 1e-300))
    t2 = cross3(N, t1)
    return t1, t2


def patch_offsets(size: int = 3):
    """Grid coordinates (size^2, 2) in units of the spacing, centred on 0."""
    return _patch_offsets(int(size)).copy()


@functools.lru_cache(maxsize=8)
def _patch_offsets(size: int):
    if size < 1:
        raise ForceInputError(f"patch size must be >= 1, got {size}")
    g = np.arange(size) - (size - 1) / 2.0
    a, b = np.meshgrid(g, g, indexing="ij")
    out = np.stack([a.ravel(), b.ravel()], axis=1)
    out.flags.writeable = False
    return out


@functools.lru_cache(maxsize=8)
def _patch_mean_matrix(s: int):
    """(9 s, 9) float32: the per-channel mean over the ``s`` samples of a (k, s, 9) patch of
    values and derivatives, as one matrix product."""
    out = np.tile(np.eye(9, dtype=np.float32) / np.float32(s), (s, 1))
    out.flags.writeable = False
    return out


def _distort(x, y, d):
    """OpenCV's distortion of normalised coordinates (the model of :mod:`core.capture`)."""
    from ..capture import _distort_normalized
    return _distort_normalized(x, y, d)


def _remap(image, u, v):
    import cv2

    P = len(u)
    rows = -(-P // _COLS)
    mu = np.full(rows * _COLS, -10.0, np.float32)
    mv = np.full(rows * _COLS, -10.0, np.float32)
    mu[:P], mv[:P] = u, v
    out = cv2.remap(image, mu.reshape(rows, _COLS), mv.reshape(rows, _COLS), cv2.INTER_LINEAR,
                    borderMode=cv2.BORDER_REPLICATE)
    return out.reshape(-1, image.shape[2] if image.ndim == 3 else 1)[:P]


def sample_patches(V, normals, view: View, idx, spacing: float, size: int = 3,
                   normal_offsets=(0.0,), normalize: str = "zncc", frames=None):
    """Texture vectors of vertices ``idx`` in one view.

    Parameters
    ----------
    V, normals : (n, 3)
    view : View
    idx : (k,) int
        Vertices to sample.
    spacing : float
        Patch sample spacing, world units.
    size : int
        Patch is ``size x size`` samples.
    normal_offsets : sequence of float, or (m, 3) array
        World-unit offsets at which to sample the whole patch: along the normal (floats), or
        as ``(along n, along t1, along t2)`` rows (t1, t2 from :func:`tangent_frames`).
    normalize : {"zncc", "none"}
    frames : (t1, t2), optional
        :func:`tangent_frames` of all of ``normals``, when the caller samples several views
        (the same frames as made here from the rows ``idx``).

    Returns
    -------
    tex : (k, m, 3 size^2) float32
        ``m = len(normal_offsets)``.
    ok : (k,) bool
        All samples of all offsets inside the image and in front of the camera.
    """
    if normalize not in ("zncc", "none"):
        raise ForceInputError(f"normalize must be 'zncc' or 'none', got {normalize!r}")
    cam = view.camera
    q = np.asarray(V, np.float64)[idx]
    n = np.asarray(normals, np.float64)[idx]
    t1, t2 = tangent_frames(n) if frames is None else (frames[0][idx], frames[1][idx])
    g = (patch_offsets(size) * float(spacing)).astype(np.float32)      # (s, 2)
    h = np.asarray(normal_offsets, np.float32)
    if h.ndim == 1:
        h = np.stack([h, np.zeros_like(h), np.zeros_like(h)], axis=1)   # (m, 3)
    k, m, s = len(idx), len(h), len(g)
    # compose the samples in camera coordinates (float32): X = Q + h N + a T1 + b T2, one
    # coordinate at a time (the same sums as broadcasting over (k, m, s, 3), whose inner loop
    # three elements long took twice as long: 1.4 s of dome-lkB's frame 0)
    R = cam.R
    Qc = (q @ R.T + cam.t).astype(np.float32)
    Nc, T1c, T2c = ((x @ R.T).astype(np.float32) for x in (n, t1, t2))
    X = []
    for a in range(3):
        base = (Qc[:, None, a] + h[None, :, 0] * Nc[:, None, a]
                + h[None, :, 1] * T1c[:, None, a] + h[None, :, 2] * T2c[:, None, a])   # (k, m)
        tang = g[None, :, 0] * T1c[:, None, a] + g[None, :, 1] * T2c[:, None, a]      # (k, s)
        X.append((base[:, :, None] + tang[:, None, :]).ravel())                      # (k m s,)
    z = X[2]
    front = z > 1e-9
    with np.errstate(divide="ignore", invalid="ignore"):
        x = X[0] / z
        y = X[1] / z
    if cam.has_distortion:
        x, y = _distort(x.astype(np.float64), y.astype(np.float64), cam.dist)
    K = cam.K
    u = (K[0, 0] * x + K[0, 1] * y + K[0, 2]).astype(np.float32)
    v = (K[1, 1] * y + K[1, 2]).astype(np.float32)
    H, W = view.mask.shape
    inside = front & (u >= 0) & (u <= W - 1) & (v >= 0) & (v <= H - 1)
    u[~inside] = -10.0
    v[~inside] = -10.0
    ok = row_all(inside.reshape(k, m * s))
    val = _remap(view.image, u, v)
    tex = val.reshape(k * m, s, 3)
    centred = (tex - _sample_mean(tex)[:, None, :]).reshape(k, m, s, 3)
    contrast = np.sqrt(np.mean(centred * centred, axis=(2, 3)))          # (k, m)
    ok &= row_all(contrast >= np.float32(MIN_CONTRAST))
    if normalize == "zncc":
        rms = np.sqrt(contrast[:, :, None, None] ** 2 + np.float32(_EPS ** 2))
        tex = centred / rms
    return tex.reshape(k, m, s * 3).astype(np.float32, copy=False), ok


def _sample_mean(tex):
    """``tex.mean(axis=1)`` of (n, s, 3) float32 patches, bit for bit: numpy adds the ``s``
    samples from first to last and divides by ``s``, and so does this, a sample at a time
    (14 ms against 28 ms at 25 offsets of 6,000 vertices, ad hoc)."""
    acc = tex[:, 0, :].copy()
    for j in range(1, tex.shape[1]):
        acc += tex[:, j, :]
    acc /= np.float32(tex.shape[1])
    return acc


def _visibility_matrix(visible, V, views) -> np.ndarray:
    """C_v as a (vertices x views) bool array, or :class:`ForceInputError` when its shape
    does not match."""
    visible = np.asarray(visible, bool)
    if visible.shape != (len(V), len(views)):
        raise ForceInputError(f"visibility has shape {visible.shape}, expected "
                              f"({len(V)}, {len(views)}) (vertices x views)")
    return visible


def _counted(V, normals, view: View, visible_c, min_cos):
    """Vertices whose texture in ``view`` may count: visible there and, unless ``min_cos`` is
    None, seen at least that squarely (the grazing-view rule of the module docstring)."""
    idx = np.flatnonzero(visible_c)
    if min_cos is not None and len(idx):
        to_cam = view.camera.center - V[idx]
        cos = np.einsum("ij,ij->i", np.asarray(normals)[idx], to_cam) / row_norms(to_cam)
        idx = idx[cos >= min_cos]
    return idx


def _accumulate(V, normals, views, visible, spacing, size, offsets, normalize, min_cos):
    """The texture sums of Eq. (3) over the views, one :class:`TextureStats` per offset.

    The views' patches are sampled on the shared thread pool (:func:`core.threads.map_threads`,
    a few views at a time, so that no more than that many views' patches are held at once) and
    summed on this thread in view order, so the result does not depend on the threads."""
    V = np.asarray(V, np.float64)
    visible = _visibility_matrix(visible, V, views)
    n, m, D = len(V), len(offsets), 3 * size * size

    frames = tangent_frames(normals)

    def one_view(c):
        idx = _counted(V, normals, views[c], visible[:, c], min_cos)
        if len(idx) == 0:
            return None
        tex, ok = sample_patches(V, normals, views[c], idx, spacing, size, offsets, normalize,
                                 frames)
        return idx[ok], tex[ok]

    count = np.zeros(n)
    S = np.zeros((n, m, D))
    Q = np.zeros((n, m))
    batch = 2 * worker_count()
    for start in range(0, len(views), batch):
        for sampled in map_threads(one_view, range(start, min(start + batch, len(views)))):
            if sampled is None:
                continue
            idx, tex = sampled
            tex = tex.astype(np.float64)
            count[idx] += 1
            S[idx] += tex
            Q[idx] += np.einsum("ijk,ijk->ij", tex, tex)
    return [TextureStats(count, S[:, j], Q[:, j]) for j in range(m)]


# -- analytic gradient -----------------------------------------------------------------------
_CROP_MARGIN = 32     # pixels around the silhouette's bounding box kept by _rgb_derivatives


def _rgb_derivatives(view: View):
    """RGB and its x/y derivatives (Sobel / 8, per pixel) as one (h, w, 9) float32 image over
    the silhouette's bounding box widened by ``_CROP_MARGIN`` pixels, and the crop's origin
    ``(x0, y0)``; cached on the view, so one ``cv2.remap`` samples values and gradients
    together. The crop (about a third of a 1024x768 frame on dome-lkB) makes building it
    ~3x cheaper; samples outside it count as outside the image (see
    :func:`_patch_values_and_jacobian`)."""
    import cv2

    def f():
        H, W = view.mask.shape
        box = mask_bounds(view.mask)
        if box is not None:
            x0, x1 = max(0, box[0] - _CROP_MARGIN), min(W, box[2] + _CROP_MARGIN)
            y0, y1 = max(0, box[1] - _CROP_MARGIN), min(H, box[3] + _CROP_MARGIN)
        else:
            x0, x1, y0, y1 = 0, W, 0, H
        # one pixel more on each side so the Sobel derivatives at the crop's edge are exact
        px0, py0 = max(0, x0 - 1), max(0, y0 - 1)
        im = np.ascontiguousarray(view.image[py0:min(H, y1 + 1), px0:min(W, x1 + 1)])
        gx = cv2.Sobel(im, cv2.CV_32F, 1, 0, ksize=3, scale=1.0 / 8.0, borderType=cv2.BORDER_REPLICATE)
        gy = cv2.Sobel(im, cv2.CV_32F, 0, 1, ksize=3, scale=1.0 / 8.0, borderType=cv2.BORDER_REPLICATE)
        sl = (slice(y0 - py0, y0 - py0 + (y1 - y0)), slice(x0 - px0, x0 - px0 + (x1 - x0)))
        # interleaved by OpenCV (numpy's copies into every third channel have an inner loop
        # three elements long: 4.1 against 1.3 ms for a 700 x 420 crop, the same values)
        out = cv2.merge([np.ascontiguousarray(a[sl]) for a in (im, gx, gy)])
        return out, (x0, y0)
    return view._cached("photometric_rgb_derivatives", f)


def prepare_view(view: View) -> None:
    """Build and cache on ``view`` the image the analytic gradient samples (its RGB and their
    derivatives over the silhouette's box), ahead of the first force evaluation: the tracker
    does it while reading a frame ahead, beside the frame before it."""
    _rgb_derivatives(view)


def projection_jacobian(camera, X):
    """Pixel coordinates (k, 2) of world points ``X`` (k, 3) and their Jacobian
    ``d uv / d X`` (k, 2, 3), distortion included (its 2x2 Jacobian by forward differences in
    normalised coordinates, step 1e-7)."""
    R, t = camera.R, camera.t
    Xc = X @ R.T + t
    z = Xc[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        x, y = Xc[:, 0] / z, Xc[:, 1] / z
        iz = 1.0 / z
    # d(x, y) / d X = d(x, y) / d Xc  R, with d x / d Xc = (1/z, 0, -x/z) and likewise for y:
    # row 0 is iz R0 - (x iz) R2, row 1 iz R1 - (y iz) R2, so both rows of every point are one
    # (k, 3) @ (3, 6) product of its coefficients (iz, x iz, y iz) with the camera's rows.
    # Filling A's strided rows one by one, and J's below, took 4.1 ms for the 12,370 points of
    # one camera on the scale capture; the two products take 1.8 ms (same values to 2e-16)
    C = np.stack([iz, x * iz, y * iz], axis=1)
    # B = [[R0, R1], [-R2, 0], [0, -R2]], filled in place (np.r_ and np.block cost ~0.1 ms a
    # call with the GIL held, a few per cent of a camera's F_e on the pool)
    B = np.zeros((3, 6))
    B[0, :3], B[0, 3:], B[1, :3], B[2, 3:] = R[0], R[1], -R[2], -R[2]
    A = (C @ B).reshape(len(X), 2, 3)
    if camera.has_distortion:
        eps = 1e-7
        xd, yd = _distort(x, y, camera.dist)
        xa, ya = _distort(x + eps, y, camera.dist)
        xb, yb = _distort(x, y + eps, camera.dist)
        d00, d10 = (xa - xd) / eps, (ya - yd) / eps
        d01, d11 = (xb - xd) / eps, (yb - yd) / eps
        A0 = d00[:, None] * A[:, 0] + d01[:, None] * A[:, 1]
        A[:, 1] = d10[:, None] * A[:, 0] + d11[:, None] * A[:, 1]
        A[:, 0] = A0
        x, y = xd, yd
    K = camera.K
    uv = np.stack([K[0, 0] * x + K[0, 1] * y + K[0, 2], K[1, 1] * y + K[1, 2]], axis=1)
    # J = K2 A with K2 = [[fx, skew], [0, fy]]: on A's rows flattened to (k, 6), one product
    # with the (6, 6) matrix that mixes them
    I3 = np.eye(3)
    M = np.zeros((6, 6))
    M[:3, :3], M[3:, :3], M[3:, 3:] = K[0, 0] * I3, K[0, 1] * I3, K[1, 1] * I3
    J = (A.reshape(len(X), 6) @ M).reshape(len(X), 2, 3)
    return uv, J


def _patch_values_and_jacobian(V, frames, view: View, idx, spacing, size, normalize):
    """Patches of vertices ``idx`` in one view and what their derivative with respect to a
    translation of the vertex (the whole patch moving with it, as in the finite differences)
    is made of.

    The patch samples are placed by the first-order expansion of the projection about the
    vertex, ``uv_i = uv(q) + J (a_i t1 + b_i t2)`` (the patch spans one mean edge, a few
    pixels; the second-order term is below 0.01 px, measured by tools/bench_speed.py), and
    the same ``J`` maps every sample's translation to pixels, so
    ``dp/dq = M J`` with ``M = dp/d(uv)`` (D, 2) from the image derivatives. ``M`` itself is
    not formed: with ZNCC, ``M = (dc - p dr^T) / r`` (``dc`` the centred image derivatives,
    ``dr = mean(p . dc)``), so ``w^T M = (w^T dc - (w . p) dr^T) / r`` is contracted from
    ``dc``, ``dr`` and ``r`` (:func:`_contract`).

    ``frames`` is :func:`tangent_frames` of all the vertices' normals.

    Returns
    -------
    p : (k, D) float32
        Texture vectors (normalised as ``normalize``), ``D = 3 size^2``, ordered sample-major
        (RGB of sample 0, then of sample 1, ...).
    dc : (k, s, 6) float32
        Per sample, the x derivatives of R, G, B then the y derivatives (centred over the
        patch with ZNCC).
    dr : (k, 2) float32
        ``d r / d uv`` (zeros without normalisation).
    r : (k,) float32
        The patch's normaliser (ones without normalisation).
    J : (k, 2, 3) float64
        ``d uv / d q`` at the vertex.
    ok : (k,) bool
        Vertex in front of the camera and every sample inside the image, and inside the
        silhouette's bounding box widened by ``_CROP_MARGIN`` (32) pixels (a patch farther
        than that from the observed silhouette sees only background), and the patch's
        contrast at least :data:`MIN_CONTRAST`.
    """
    cam = view.camera
    q = np.asarray(V, np.float64)[idx]
    t1, t2 = frames[0][idx], frames[1][idx]      # tangent frames of all vertices, made once
    g = (_patch_offsets(size) * float(spacing)).astype(np.float32)    # (s, 2)
    uv0, J = projection_jacobian(cam, q)                              # (k, 2), (k, 2, 3)
    Jt1 = np.einsum("kab,kb->ak", J, t1).astype(np.float32)          # (2, k)
    Jt2 = np.einsum("kab,kb->ak", J, t2).astype(np.float32)
    img, (x0, y0) = _rgb_derivatives(view)
    h, w = img.shape[:2]
    k, s = len(idx), len(g)
    uv0 = uv0.astype(np.float32)
    u = (uv0[:, 0, None] - np.float32(x0)) + Jt1[0][:, None] * g[:, 0] + Jt2[0][:, None] * g[:, 1]
    v = (uv0[:, 1, None] - np.float32(y0)) + Jt1[1][:, None] * g[:, 0] + Jt2[1][:, None] * g[:, 1]
    front = cam.depth(q) > 1e-9
    with np.errstate(invalid="ignore"):
        inside = (u >= 0) & (u <= w - 1) & (v >= 0) & (v <= h - 1)
    inside &= front[:, None]
    u[~inside] = -10.0
    v[~inside] = -10.0
    ok = row_all(inside)
    val = _remap(img, u.ravel(), v.ravel()).reshape(k, s, 9)
    if normalize == "zncc":
        # centre values and derivatives over the patch: the mean as one BLAS product, then
        # subtracted in place, broadcast over the samples (the same float32 differences as
        # subtracting it np.tile'd per sample; np.tile's repeat holds the GIL and copies:
        # 0.70 against 2.4 ms for 5,000 patches of 3 x 3, one thread, interleaved medians)
        val -= (val.reshape(k, s * 9) @ _patch_mean_matrix(s))[:, None, :]
    c = val[..., :3]                                                  # (k, s, 3)
    contrast = np.sqrt(np.einsum("ksc,ksc->k", c, c) / np.float32(3 * s))   # (k,)
    ok &= contrast >= np.float32(MIN_CONTRAST)
    dc = val[..., 3:]                                                 # (k, s, 6)
    if normalize == "zncc":
        r = np.sqrt(contrast ** 2 + np.float32(_EPS ** 2))           # (k,)
        # c / r a channel at a time (c is a strided view: the broadcast's inner loop would be
        # 3 long; 0.74 against 1.42 ms at 12k vertices)
        p = np.empty((k, s, 3), np.float32)
        for ch in range(3):
            np.divide(c[:, :, ch], r[:, None], out=p[:, :, ch])
        # d r / d uv = mean(p . dc)
        dr = np.stack([np.einsum("ksc,ksc->k", p, dc[..., 0:3]),
                       np.einsum("ksc,ksc->k", p, dc[..., 3:6])], axis=1) / np.float32(3 * s)
        p = p.reshape(k, 3 * s)
    else:
        p = np.ascontiguousarray(c).reshape(k, 3 * s)
        r, dr = np.ones(k, np.float32), np.zeros((k, 2), np.float32)
    return p, dc, dr, r, J, ok


def _contract(wv, p, dc, dr, r):
    """``w^T M`` (k, 2) for residuals ``wv`` (k, D): see :func:`_patch_values_and_jacobian`."""
    k = len(wv)
    w3 = wv.reshape(k, dc.shape[1], 3)
    wp = np.einsum("kd,kd->k", wv, p)
    gx = np.einsum("ksc,ksc->k", w3, dc[..., 0:3])
    gy = np.einsum("ksc,ksc->k", w3, dc[..., 3:6])
    return (np.stack([gx, gy], axis=1) - wp[:, None] * dr) / r[:, None]


def _add_rows(targets, terms, parts: int = 2):
    """``for idx, values in terms: target[idx] += value`` for each target and value, in the
    order of ``terms`` (so the sums do not depend on the threads), with the rows split into
    ``parts`` ranges summed on the shared thread pool. Each ``idx`` is sorted and unique (a
    view's vertices); a value is an array with a row per index or a scalar."""
    n = len(targets[0])
    cuts = np.linspace(0, n, parts + 1).astype(np.int64)

    def one_range(j):
        lo, hi = cuts[j], cuts[j + 1]
        for idx, values in terms:
            a, b = np.searchsorted(idx, (lo, hi))
            if b > a:
                rows = idx[a:b]
                for t, x in zip(targets, values):
                    t[rows] += x if np.ndim(x) == 0 else x[a:b]

    map_threads(one_range, range(parts))


def _analytic_gradient(V, normals, views, visible, spacing, size, normalize, min_cos, reference):
    """E_e (n,) and grad E_e (n, 3) with image derivatives (see :func:`photometric_force`).

    ``grad E = 2/N sum_{c in C_v} J_c^T M_c^T (p_c - pbar)`` (the C_v0 textures are fixed).
    Two passes over the cameras: the first samples the patches and accumulates the sums of
    Eq. (3), the second contracts with ``p_c - pbar`` (per pair: the patch's D values and
    2 D derivatives kept, float32).
    """
    V = np.asarray(V, np.float64)
    visible = _visibility_matrix(visible, V, views)
    n, D = len(V), 3 * size * size
    count = np.zeros(n)
    S = np.zeros((n, D))
    Q = np.zeros(n)
    normals = np.asarray(normals, np.float64)
    frames = tangent_frames(normals)

    def one_view(c):
        view = views[c]
        idx = _counted(V, normals, view, visible[:, c], min_cos)
        if len(idx) == 0:
            return None
        p, dc, dr, r, J, ok = _patch_values_and_jacobian(V, frames, view, idx, spacing, size,
                                                         normalize)
        if not ok.all():
            idx, p, dc, dr, r, J = idx[ok], p[ok], dc[ok], dr[ok], r[ok], J[ok]
        return idx, p, dc, dr, r, J, np.einsum("ij,ij->i", p, p, dtype=np.float64)

    def one_gradient(kept_view):
        idx, p, dc, dr, r, J = kept_view[:6]
        gu = _contract(p - pbar[idx], p, dc, dr, r).astype(np.float64)   # (k, 2)
        # gu_x J_x + gu_y J_y, one coordinate at a time (the same products as broadcasting
        # over (k, 3), without its inner loop 3 long)
        g = np.empty((len(idx), 3))
        for a in range(3):
            np.add(gu[:, 0] * J[:, 0, a], gu[:, 1] * J[:, 1, a], out=g[:, a])
        return idx, g

    # cameras in parallel (sampling, then each camera's gradient terms), summed in camera
    # order: the result does not depend on the threads
    kept = [k for k in map_threads(one_view, range(len(views))) if k is not None]
    _add_rows([count, S, Q], [(k[0], (1.0, k[1], k[6])) for k in kept])
    E = TextureStats(count, S, Q).energy(reference)
    N, St = count, S
    if reference is not None:
        N, St = N + reference.count, S + reference.sum
    with np.errstate(invalid="ignore", divide="ignore"):
        pbar = (St / N[:, None]).astype(np.float32)
    grad = np.zeros((n, 3))
    _add_rows([grad], [(idx, (g,)) for idx, g in map_threads(one_gradient, kept)])
    with np.errstate(invalid="ignore", divide="ignore"):
        grad = scale_rows(grad, 2.0 / N)
    grad[~(N >= 2)] = 0.0
    return E, grad


def _search_cameras(V, normals, views, visible, spacing, size, groups, normalize, ref_count=None):
    """The counted pairs ``visible`` (n, n_views) bool (C_v after the grazing-view rule)
    reduced to what the search along the normal can use.

    The search needs a (vertex, camera) pair to pass at every offset (inside the image, with
    contrast; :func:`_normal_search`), and a vertex to keep two textures or more
    (``ref_count``, the reference's, included). ``groups`` are tuples of offsets tried in
    turn: after each, the pairs that failed at one of its offsets and the vertices left with
    fewer than two textures are dropped, so the next group (and finally all the offsets) is
    sampled only for what may pass. The result is the same as sampling every offset of every
    pair, for a fraction of the work where textures are scarce: on dome-lkB's raw visual hull
    (a red skirt of little texture, 20 cameras, 20k vertices) the middle offset keeps 24,633
    of the 160,244 pairs and the two outermost 7,747, of which 4,601 pass at all 25 offsets,
    and one search took 0.17 times as long as sampling every offset of every pair (measured
    ad hoc, both in one process, same result bit for bit; BENCHMARKS.md's issue-3 section
    times the whole frame 0)."""
    kept = np.array(visible, bool)
    frames = tangent_frames(normals)
    for offsets in groups:
        def one_view(c, offsets=offsets):
            idx = np.flatnonzero(kept[:, c])
            if len(idx) == 0:
                return idx
            _, ok = sample_patches(V, normals, views[c], idx, spacing, size, offsets, normalize,
                                   frames)
            return idx[~ok]

        for c, idx in enumerate(map_threads(one_view, range(len(views)))):
            kept[idx, c] = False
        n_tex = kept.sum(axis=1) + (0.0 if ref_count is None else ref_count)
        kept[n_tex < 2] = False
    return kept


def _normal_search(V, normals, views, visible, edge_length, reference, size, spacing,
                   normalize, min_cos, search_range, search_steps):
    """The search along the normal (``gradient="search"``, see the module docstring): the
    offset (n, 3) to the lowest E_e among ``2 search_steps + 1`` offsets within
    ``+- search_range`` edge lengths, refined by a parabola; E_e (n,) at the vertex."""
    k = int(search_steps)
    if k < 1 or not search_range > 0:
        raise ForceInputError(f"normal search needs search_steps >= 1 and search_range > 0, "
                              f"got {search_steps} and {search_range}")
    V = np.asarray(V, np.float64)
    normals = np.asarray(normals, np.float64)
    vis_in = _visibility_matrix(visible, V, views)
    offs = np.linspace(-1.0, 1.0, 2 * k + 1) * float(search_range) * edge_length
    # every offset with the same cameras, so that the energies compare: a camera counts for
    # the vertex only where its patch is inside the image and has contrast at every offset
    # (one that reaches the background at some offset is left out at all of them)
    ref_count = reference.count if reference is not None else None
    visible = np.zeros_like(vis_in)
    counted = map_threads(lambda c: _counted(V, normals, views[c], vis_in[:, c], min_cos),
                          range(len(views)))
    for c, idx in enumerate(counted):
        visible[idx, c] = True
    # the middle offset first, then the outermost two, where most pairs that fail do
    visible = _search_cameras(V, normals, views, visible, spacing * edge_length, size,
                              [(offs[k],), (offs[0], offs[-1])], normalize, ref_count)
    # the 2k + 1 offsets are sampled and summed only at the vertices that can have a search
    # or an E_e (with a reference, a vertex whose every camera failed still has the
    # reference's textures: its E_e is theirs, the same at every offset)
    has = row_any(visible)
    if ref_count is not None:
        has |= ref_count >= 2
    sub = np.flatnonzero(has)
    ref = reference
    if reference is not None:
        ref = TextureStats(reference.count[sub], reference.sum[sub], reference.sumsq[sub])
    stats = _accumulate(V[sub], normals[sub], views, visible[sub], spacing * edge_length, size,
                        offs, normalize, None)          # (the grazing-view rule is applied above)
    E = np.full((len(V), len(offs)), np.inf)
    if len(sub):
        E[sub] = np.stack([st.energy(ref) for st in stats], axis=1)       # (n, 2k + 1)
        n_tex = stats[0].count + (ref.count if ref is not None else 0.0)
        E[sub[n_tex < 2]] = np.inf
    rows = np.arange(len(E))
    best = np.argmin(E, axis=1)
    E0, Emin = E[:, k], E[rows, best]
    # sub-step: the vertex of the parabola through the lowest offset and its neighbours
    b = np.clip(best, 1, 2 * k - 1)
    em, ep = E[rows, b - 1], E[rows, b + 1]
    fit = (best == b) & np.isfinite(em) & np.isfinite(ep) & np.isfinite(Emin)
    em, ep, ec = (np.where(fit, x, 0.0) for x in (em, ep, Emin))
    curv = em - 2.0 * ec + ep
    with np.errstate(invalid="ignore", divide="ignore"):
        frac = np.where(fit & (curv > 0), 0.5 * (em - ep) / curv, 0.0)
    move = offs[best] + np.clip(frac, -0.5, 0.5) * (offs[1] - offs[0])
    move = np.where(np.isfinite(Emin) & (Emin < E0), move, 0.0)
    return move[:, None] * normals, np.where(np.isfinite(E0), E0, 0.0)


def reference_textures(V0, normals0, views0: Sequence[View], visible0, edge_length: float,
                       size: int = 3, spacing: float = 0.5, normalize: str = "zncc",
                       min_cos: float | None = 0.3) -> TextureStats:
    """The C_v0 terms of Eq. (3): textures ``p_{v0,c}`` at ``t``, sampled at the fixed ``q_v0``.

    ``spacing`` is in units of ``edge_length`` (the mesh's mean edge length).
    """
    return _accumulate(V0, normals0, views0, visible0, spacing * edge_length, size, (0.0,),
                       normalize, min_cos)[0]


def photometric_energy(V, normals, views: Sequence[View], visible, edge_length: float,
                       reference: TextureStats | None = None, size: int = 3, spacing: float = 0.5,
                       normalize: str = "zncc", min_cos: float | None = 0.3) -> np.ndarray:
    """E_e (n,), Eq. (3), at the current positions (parameters as :func:`photometric_force`)."""
    st = _accumulate(V, normals, views, visible, spacing * edge_length, size, (0.0,), normalize,
                     min_cos)[0]
    return st.energy(reference)


def photometric_force(V, normals, views: Sequence[View], visible, edge_length: float,
                      reference: TextureStats | None = None, size: int = 3, spacing: float = 0.5,
                      delta: float = 0.25, normalize: str = "zncc", min_cos: float | None = 0.3,
                      tangential: bool = True, gradient: str | None = None,
                      search_range: float = 3.0, search_steps: int = 12):
    """Eq. (2): ``F_e = -grad E_e``, by central differences (see the module docstring).

    Parameters
    ----------
    V : (n, 3) float64
        Current positions ``q_v`` (at ``t+1``).
    normals : (n, 3) float64
        Unit outward vertex normals.
    views : sequence of View
        Observations at ``t+1``.
    visible : (n, n_views) bool
        C_v.
    edge_length : float
        The mesh's mean edge length (world units); ``spacing`` and ``delta`` are in its units.
    reference : TextureStats, optional
        The C_v0 terms from :func:`reference_textures` (None at frame 0).
    size : int
        Patch size (samples per side).
    spacing, delta : float
        Patch spacing and finite-difference step along the normal, in mean edge lengths.
    normalize : {"zncc", "none"}
    min_cos : float or None
        Grazing-view threshold (see the module docstring); None keeps every visible camera.
    tangential : bool
        Also differentiate along the tangent plane when ``reference`` is given.
    gradient : {"analytic", "fd", "search"}, optional
        Default :data:`DEFAULT_GRADIENT` (``"analytic"``): the chain rule through the image derivatives, the projection
        and the normalisation, with one patch sampling per (vertex, camera) pair (see the
        module docstring); ``"fd"``: central differences with step ``delta`` (three or seven
        samplings per pair); ``"search"``: the search along the normal of [1] (module
        docstring), ``2 search_steps + 1`` samplings per pair.
    search_range, search_steps : float, int
        The search's reach along each side of the normal (mean edge lengths) and its steps
        on each side.

    Returns
    -------
    F : (n, 3) float64
        ``-grad E_e`` (normal component only without a reference), energy per world unit;
        with ``gradient="search"`` the offset along the normal to the lowest E_e found
        (world units).
    E : (n,) float64
        E_e at the current positions.
    """
    gradient = DEFAULT_GRADIENT if gradient is None else gradient
    if gradient == "search":
        return _normal_search(V, normals, views, visible, edge_length, reference, size, spacing,
                              normalize, min_cos, search_range, search_steps)
    if gradient not in ("analytic", "fd"):
        raise ForceInputError(f"gradient must be 'analytic' or 'fd', got {gradient!r}")
    if normalize not in ("zncc", "none"):
        raise ForceInputError(f"normalize must be 'zncc' or 'none', got {normalize!r}")
    h = float(delta) * float(edge_length)
    if not h > 0:
        raise ForceInputError(f"finite-difference step must be > 0 (edge_length {edge_length}, delta {delta})")
    normals = np.asarray(normals, np.float64)
    if gradient == "analytic":
        E, grad = _analytic_gradient(V, normals, views, visible, spacing * edge_length, size,
                                     normalize, min_cos, reference)
        if not (tangential and reference is not None):
            grad = np.einsum("ij,ij->i", grad, normals)[:, None] * normals
        return -grad, E
    axes = [normals]
    if tangential and reference is not None:
        axes += list(tangent_frames(normals))
    offsets = [(0.0, 0.0, 0.0)]
    for a in range(len(axes)):
        for sign in (-h, h):
            o = [0.0, 0.0, 0.0]
            o[a] = sign
            offsets.append(tuple(o))
    stats = _accumulate(V, normals, views, visible, spacing * edge_length, size,
                        np.array(offsets), normalize, min_cos)
    E = [st.energy(reference) for st in stats]
    F = np.zeros_like(normals)
    for a, axis in enumerate(axes):
        dE = (E[2 + 2 * a] - E[1 + 2 * a]) / (2.0 * h)
        F -= dE[:, None] * axis
    return F, E[0]
