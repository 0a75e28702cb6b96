"""UV atlas and texture baking for the frame-0 mesh, from the calibrated cameras.

Two steps, both on plain arrays (no Blender, so farm nodes and tests get the same result):

1. :func:`uv_atlas` cuts the mesh into charts, flattens each chart by an orthographic
   projection and packs the charts into the unit square.
2. :func:`bake_texture` fills a texture for that atlas from the camera images: every texel
   inside a triangle is mapped to its 3D point, which is projected into every camera that sees
   it; the colours are blended with weights that strongly favour the camera that sees the
   point best, and fade smoothly where the best camera changes.

UV convention
-------------
Per-corner UVs ``uv`` (m, 3, 2) lie in [0, 1]^2 with Blender's (and OpenGL's) orientation:
``u`` to the right, ``v`` *up*. Texture arrays are stored as images are, row 0 at the top, so
texel ``(row, col)`` of a ``size x size`` texture has its centre at
``u = (col + 0.5) / size``, ``v = 1 - (row + 0.5) / size``. (Blender's image pixel buffer has
row 0 at the bottom; the addon flips the rows when it writes the image. glTF's ``v`` points
down; Blender's glTF exporter converts.) Each triangle's UV corners are counter-clockwise,
like its 3D corners seen from outside, so UV areas are positive.

Choices the paper leaves open (it textures by per-vertex colour), decided here
------------------------------------------------------------------------------
* **Charts** (:func:`uv_atlas`): each face is labelled with the closest of the six axis
  directions (+-x, +-y, +-z) to its normal; labels are smoothed by a few majority votes over
  the faces' edge neighbours (a face only moves to a label whose axis it still faces, cosine
  >= ``min_cos``, so the projection never folds it over); charts are the connected components
  of equal labels. A chart is projected orthographically along its area-weighted mean normal
  (along its axis when some face would meet the mean-normal plane at a too-grazing angle).
  Orthographic projection of a connected patch can still overlap itself (a hand resting on
  the belly seen along the body's forward axis, a spiral ramp): every chart is rasterised at
  the expected texel size and charts in which two faces cover the same texel are split in two
  at the median depth along the projection axis (or their longest extent if that fails), then
  into connected components again, until no chart overlaps itself. Overlaps thinner than a
  texel are not detected (they cannot be seen in the texture either).
* **Scale**: one world-to-texel scale for all charts (uniform texel density over the surface),
  the largest at which the packing fits.
* **Packing**: each chart is rotated to its minimum-area bounding rectangle (OpenCV's
  ``minAreaRect``), turned so that it is wider than tall, padded by ``margin`` texels on each
  side (so charts are at least ``2 * margin`` texels apart) and shelf-packed (tallest first,
  left to right, bottom to top). The scale is found by bisection.
* **Degenerate faces** (zero 3D area) get their own chart, a one-texel right triangle, so every
  face has positive UV area.
* **Visibility** (:func:`bake_texture`): a texel's point ``X`` is seen by camera ``c`` when it
  projects into the image in front of the camera, its camera depth is at most the mesh's own
  depth map (:func:`core.visibility.render`) at the nearest pixel plus a tolerance (as in
  :func:`core.visibility.visible_vertices`: ``tolerance`` mean edge lengths plus the depth a
  45-degree surface spans in one depth-map pixel), the smooth (barycentric) normal faces the
  camera with cosine >= ``min_cos``, and, if masks are given, the pixel is foreground.
* **Quality** of camera ``c`` at ``X``: ``q_c = cos(theta_c) * f_c * s_c / z_c``, the cosine
  between the normal and the direction to the camera times the image's pixels per world unit
  at that depth (``f_c`` focal length in pixels, ``s_c`` the scale of the given image, ``z_c``
  the depth), i.e. how densely the camera samples the surface there.
* **Best camera, blended seams**: weights ``w_c = (q_c / q_max) ** power * feather_c``, a soft
  maximum over the cameras that see the texel (``power`` -> infinity is a hard pick of the
  best camera; the default 8 gives a camera 0.9 as good as the best 43 % of its weight and one
  0.7 as good 6 %). Because ``q_c`` varies continuously over the surface, the colour changes
  continuously where the best camera changes. Visibility itself changes abruptly at occluding
  contours and at the silhouette, where calibration error also makes the images least
  reliable; ``feather_c`` ramps linearly from 0 to 1 over ``feather`` pixels away from the
  depth discontinuities of camera ``c``'s depth map (pixels next to an empty pixel or to one
  deeper or shallower by more than ``depth_jump`` mean edge lengths), so those seams blend as
  well. A feathered-out camera keeps a weight of 1e-3, so a texel seen only near a contour
  still gets a colour.
* **Sampling**: bilinear (``cv2.remap``) at the projected point, distortion included
  (:meth:`Camera.project`). Images may be uniformly scaled copies of the camera's resolution.
* **Unseen texels** (inside a chart, no camera sees them: soles, armpits, the gap between the
  legs) are inpainted over the *surface*, not in the texture (the nearest texel in the texture
  can belong to another chart, i.e. another part of the body): the seen texels give their
  triangles' vertices colours, uncoloured vertices take, ring by ring, the mean of their
  coloured neighbours (the colour of the nearest seen surface along the mesh), and unseen
  texels interpolate their triangle's vertex colours. Vertex colours are only as fine as the
  mesh, so within ``inpaint_radius`` texels of the seen region an unseen texel blends (weight
  ``1 - d / inpaint_radius``) towards the nearest seen texel in the texture, provided that
  texel is also near in 3D (at most 3 times the texture distance, in world units: the same
  surface patch, not a neighbouring chart). (A k-d tree query of the nearest seen
  texel in 3D was tried first: it costs ~30 microseconds per texel when the seen surface is
  far, tens of seconds for a 1024^2 texture, and it jumps across thin gaps.)
* **Gutter**: texels outside every triangle take the colour of the nearest chart texel in the
  texture (Euclidean distance transform), so bilinear filtering and mip-mapping do not pull in
  a background colour. By default every such texel is filled; ``gutter=k`` fills only the
  texels within ``k`` texels of a chart and leaves ``background`` beyond.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np
from scipy import ndimage
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from .capture import Camera
from .mesh import _as_F, _as_V, edge_faces, vertex_normals
from .visibility import pixel_coordinates, render
from .rowops import cross3, row_norms

__all__ = ["TextureError", "uv_atlas", "rasterize_uv", "bake_texture", "sample_texture",
           "uv_face_areas", "UNSEEN", "SEEN", "OUTSIDE"]

#: Values of the coverage map returned by :func:`bake_texture`.
OUTSIDE, UNSEEN, SEEN = 0, 1, 2

_AXES = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], float)
_BUDGET = 1 << 21           # candidate texels per vectorised rasterisation batch


class TextureError(ValueError):
    """Bad input to the atlas or the bake (shapes, image sizes, camera/image counts)."""


# --------------------------------------------------------------------------- UV rasterisation

def _as_uv(uv, m: int) -> np.ndarray:
    uv = np.asarray(uv, dtype=np.float64)
    if uv.shape != (m, 3, 2):
        raise TextureError(f"uv must be per-corner UVs of shape ({m}, 3, 2) for {m} faces, "
                           f"got {uv.shape}")
    if not np.all(np.isfinite(uv)):
        raise TextureError("uv holds NaN or infinite values")
    return uv


def uv_face_areas(uv) -> np.ndarray:
    """Signed UV areas (m,) of per-corner UVs ``uv`` (m, 3, 2); positive = counter-clockwise."""
    uv = np.asarray(uv, dtype=np.float64)
    e1, e2 = uv[:, 1] - uv[:, 0], uv[:, 2] - uv[:, 0]
    return 0.5 * (e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])


def rasterize_uv(uv, size: int, strict: bool = False, eps: float = 1e-7):
    """Texels whose centres lie inside each triangle in UV space.

    Parameters
    ----------
    uv : (m, 3, 2) array
        Per-corner UVs (see the module's UV convention).
    size : int
        Texture size in texels (square).
    strict : bool
        Count a texel only when its centre is strictly inside (barycentrics > ``eps``), so
        triangles that merely share an edge never claim the same texel (overlap tests).
        Otherwise centres on an edge (barycentrics >= -``eps``) go to every triangle on it
        (no cracks).
    eps : float
        Tolerance on the barycentric coordinates.

    Returns
    -------
    texel : (k,) int64
        Flat texel index ``row * size + col`` (row 0 at the top).
    face : (k,) int64
        The triangle covering it.
    bary : (k, 3) float64
        Barycentric coordinates of the texel centre in that triangle.
    """
    size = int(size)
    uv = np.asarray(uv, dtype=np.float64)
    P = uv * size                                       # texel units, y up
    m = len(P)
    if m == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, 3))
    x0 = np.maximum(np.ceil(P[:, :, 0].min(1) - 0.5), 0).astype(np.int64)
    x1 = np.minimum(np.floor(P[:, :, 0].max(1) - 0.5), size - 1).astype(np.int64)
    y0 = np.maximum(np.ceil(P[:, :, 1].min(1) - 0.5), 0).astype(np.int64)
    y1 = np.minimum(np.floor(P[:, :, 1].max(1) - 0.5), size - 1).astype(np.int64)
    nx, ny = np.maximum(x1 - x0 + 1, 0), np.maximum(y1 - y0 + 1, 0)
    area = nx * ny
    faces = np.flatnonzero(area > 0)
    out_t, out_f, out_b = [], [], []
    if faces.size == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, 3))
    cum = np.cumsum(area[faces])
    cuts = np.searchsorted(cum, np.arange(_BUDGET, cum[-1] + _BUDGET, _BUDGET), side="right")
    bounds = np.unique(np.concatenate([[0], np.minimum(cuts, faces.size), [faces.size]]))
    # barycentrics are affine in the texel centre: l_i = ax_i * x + ay_i * y + a0_i
    a, b, c = P[:, 0], P[:, 1], P[:, 2]
    den = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (c[:, 0] - a[:, 0]) * (b[:, 1] - a[:, 1])
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = np.where(den != 0, 1.0 / den, 0.0)
    ax1, ay1 = (c[:, 1] - a[:, 1]) * inv, -(c[:, 0] - a[:, 0]) * inv
    ax2, ay2 = -(b[:, 1] - a[:, 1]) * inv, (b[:, 0] - a[:, 0]) * inv
    a01 = -(ax1 * a[:, 0] + ay1 * a[:, 1])
    a02 = -(ax2 * a[:, 0] + ay2 * a[:, 1])
    lo_ok = eps if strict else -eps
    for s0, s1 in zip(bounds[:-1], bounds[1:]):
        if s1 <= s0:
            continue
        fb = faces[s0:s1]
        fb = fb[den[fb] != 0]
        if fb.size == 0:
            continue
        cnt = area[fb]
        tot = int(cnt.sum())
        first = np.cumsum(cnt) - cnt
        k = np.arange(tot) - np.repeat(first, cnt)
        w = np.repeat(nx[fb], cnt)
        cy = k // w
        cx = k - cy * w + np.repeat(x0[fb], cnt)
        cy += np.repeat(y0[fb], cnt)
        px, py = cx + 0.5, cy + 0.5

        def rep(arr):
            return np.repeat(arr[fb], cnt)

        l1 = rep(ax1) * px + rep(ay1) * py + rep(a01)
        l2 = rep(ax2) * px + rep(ay2) * py + rep(a02)
        l0 = 1.0 - l1 - l2
        if strict:
            ok = (l0 > lo_ok) & (l1 > lo_ok) & (l2 > lo_ok)
        else:
            ok = (l0 >= lo_ok) & (l1 >= lo_ok) & (l2 >= lo_ok)
        sel = np.flatnonzero(ok)
        out_t.append((size - 1 - cy[sel]) * size + cx[sel])
        out_f.append(np.repeat(fb, cnt)[sel])
        out_b.append(np.stack([l0[sel], l1[sel], l2[sel]], axis=1))
    if not out_t:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, 3))
    return np.concatenate(out_t), np.concatenate(out_f), np.concatenate(out_b)


# --------------------------------------------------------------------------- UV atlas

def _face_neighbours(F: np.ndarray) -> np.ndarray:
    """(m, 3) faces across each face's edges (-1 at boundaries); manifold edges only."""
    _, ef, _, counts = edge_faces(F)
    two = ef[counts == 2]
    src = np.concatenate([two[:, 0], two[:, 1]])
    dst = np.concatenate([two[:, 1], two[:, 0]])
    order = np.argsort(src, kind="stable")
    src, dst = src[order], dst[order]
    start = np.searchsorted(src, src, side="left")
    slot = np.arange(src.size) - start
    nb = np.full((len(F), 3), -1, dtype=np.int64)
    keep = slot < 3
    nb[src[keep], slot[keep]] = dst[keep]
    return nb


def _components(faces: np.ndarray, nb: np.ndarray, key: np.ndarray, m: int) -> np.ndarray:
    """Connected components of ``faces`` (subset of 0..m-1) linked when neighbours share ``key``."""
    sub = np.full(m, -1, dtype=np.int64)
    sub[faces] = np.arange(faces.size)
    a = np.repeat(faces, 3)
    b = nb[faces].ravel()
    ok = b >= 0
    a, b = a[ok], b[ok]
    ok = (sub[b] >= 0) & (key[a] == key[b])
    A = coo_matrix((np.ones(int(ok.sum())), (sub[a[ok]], sub[b[ok]])), shape=(faces.size,) * 2)
    return connected_components(A, directed=False)[1]


def _basis(n: np.ndarray):
    """Orthonormal (e1, e2) with e1 x e2 = n (so projected CCW faces stay CCW)."""
    helper = np.array([0.0, 0.0, 1.0]) if abs(n[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    e1 = cross3(helper, n)
    e1 /= np.linalg.norm(e1)
    return e1, cross3(n, e1)


def _shelf_pack(w: np.ndarray, h: np.ndarray, width: float):
    """Shelf packing of rectangles (sorted tallest first by the caller) into a strip.

    Returns the lower-left corners (x, y) and the total height used.
    """
    n = w.size
    xs = np.empty(n)
    ys = np.empty(n)
    x = y = shelf = 0.0
    for i in range(n):          # a loop over charts (hundreds), not over vertices or texels
        if x + w[i] > width and x > 0:
            y += shelf
            x = shelf = 0.0
        xs[i], ys[i] = x, y
        x += w[i]
        shelf = max(shelf, h[i])
    return xs, ys, y + shelf


def uv_atlas(V, F, size: int = 1024, margin: int = 2, smooth_iterations: int = 4,
             min_cos: float = 0.2, max_splits: int = 12):
    """An automatic UV atlas: charts by normal direction, orthographic flattening, shelf packing.

    See the module docstring for the method and the choices it makes.

    Parameters
    ----------
    V : (n, 3) float64
        Vertices.
    F : (m, 3) int32
        Faces (counter-clockwise seen from outside).
    size : int
        The texture resolution the atlas is made for (texels per side); margins and the overlap
        test are measured in its texels.
    margin : int
        Empty texels kept around every chart (charts are >= ``2 * margin`` texels apart), room
        for the bake's gutter so neighbouring charts do not bleed into each other when the
        texture is filtered.
    smooth_iterations : int
        Majority-vote passes over the face labels before charts are formed (fewer, larger
        charts; 0 keeps the raw nearest-axis labels).
    min_cos : float
        A face may only take a label whose axis makes a cosine >= ``min_cos`` with its normal,
        and a chart is projected along its mean normal only if all its faces make at least
        this cosine with it (else along its axis).
    max_splits : int
        Rounds of splitting self-overlapping charts before giving up (each round halves them).

    Returns
    -------
    uv : (m, 3, 2) float64
        Per-corner UVs in [0, 1], counter-clockwise.
    charts : (m,) int32
        Chart index of every face (0 .. n_charts - 1).

    Raises
    ------
    TextureError
        When the mesh is empty or the charts cannot be packed (too many for ``size`` and
        ``margin``) or still overlap after ``max_splits`` rounds.
    """
    import cv2

    V = _as_V(V)
    F = _as_F(F, len(V)).astype(np.int64)
    m = len(F)
    size, margin = int(size), int(margin)
    if m == 0:
        raise TextureError("uv_atlas: the mesh has no faces")
    if size < 8 or margin < 0:
        raise TextureError(f"uv_atlas: size must be >= 8 and margin >= 0, got {size}, {margin}")
    corners = V[F]                                               # (m, 3, 3)
    cr = cross3(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    dbl = row_norms(cr)
    total = 0.5 * dbl.sum()
    degenerate = dbl <= 1e-12 * max(total, 1e-300) * 2
    normals = np.where(degenerate[:, None], 0.0, cr / np.where(dbl > 0, dbl, 1.0)[:, None])

    # -- labels: nearest axis, then majority smoothing
    cos = normals @ _AXES.T                                      # (m, 6)
    label = np.argmax(cos, axis=1)
    label[degenerate] = -1
    nb = _face_neighbours(F)
    rows = np.arange(m)
    for _ in range(int(smooth_iterations)):
        nl = np.where(nb >= 0, label[np.maximum(nb, 0)], -1)
        votes = np.zeros((m, 6), dtype=np.int64)
        for j in range(3):
            ok = nl[:, j] >= 0
            np.add.at(votes, (rows[ok], nl[ok, j]), 1)
        cand = np.argmax(votes, axis=1)
        switch = ((votes[rows, cand] >= 2) & (cand != label) & (cos[rows, cand] >= min_cos)
                  & ~degenerate)
        if not switch.any():
            break
        label = np.where(switch, cand, label)

    # -- charts: connected components per label
    good = np.flatnonzero(~degenerate)
    chart = np.full(m, -1, dtype=np.int64)
    chart[good] = _components(good, nb, label, m)
    n_charts = int(chart.max()) + 1 if good.size else 0
    # world units per texel if the packing filled half the square (the overlap test's grid)
    texel = np.sqrt(max(total, 1e-300) / (0.5 * size * size))

    # -- flatten; split charts that overlap themselves
    P = np.zeros((m, 3, 2))
    axis_of = np.zeros((max(n_charts, 1), 3))
    for _round in range(int(max_splits) + 1):
        order = np.argsort(chart[good], kind="stable")
        gs = good[order]
        cs = chart[gs]
        starts = np.searchsorted(cs, np.arange(n_charts))
        ends = np.searchsorted(cs, np.arange(n_charts), side="right")
        axis_of = np.zeros((n_charts, 3))
        for c in range(n_charts):
            fc = gs[starts[c]:ends[c]]
            n_mean = (cr[fc]).sum(axis=0)
            nn = np.linalg.norm(n_mean)
            ax = n_mean / nn if nn > 0 else _AXES[label[fc[0]]]
            if (normals[fc] @ ax).min() < min_cos:
                ax = _AXES[label[fc[0]]]
            axis_of[c] = ax
            e1, e2 = _basis(ax)
            q = corners[fc] @ np.stack([e1, e2], axis=1)         # (k, 3, 2)
            P[fc] = q - q.reshape(-1, 2).min(axis=0)
        # overlap test: rasterise every chart in its own frame at the expected texel size
        Q = P[good] / texel
        ext = np.ceil(Q.reshape(len(good), -1).max(axis=1)).astype(np.int64) + 2
        big = int(ext.max()) if ext.size else 1
        t, f, _ = _rasterize_local(Q, big)
        key = chart[good][f] * (big * big) + t
        uk, cnt = np.unique(key, return_counts=True)
        bad_charts = np.unique(uk[cnt > 1] // (big * big))
        if bad_charts.size == 0:
            break
        if _round == max_splits:
            raise TextureError(f"uv_atlas: {bad_charts.size} charts still overlap themselves "
                               f"after {max_splits} splitting rounds")
        for c in bad_charts:
            fc = gs[starts[c]:ends[c]]
            cent = corners[fc].mean(axis=1)
            d = cent @ axis_of[c]
            split = d > np.median(d)
            if split.all() or not split.any():
                spread = cent - cent.mean(axis=0)
                u = np.linalg.svd(spread, full_matrices=False)[2][0]
                pr = spread @ u
                split = pr > np.median(pr)
                if split.all() or not split.any():
                    split = np.arange(fc.size) >= fc.size // 2
            key2 = np.zeros(m, dtype=np.int64)
            key2[fc[split]] = 1
            comp = _components(fc, nb, key2, m)
            chart[fc] = np.where(comp == 0, c, n_charts + comp - 1)
            n_charts += int(comp.max())

    # -- rotate every chart to its minimum-area rectangle, wider than tall
    order = np.argsort(chart[good], kind="stable")
    gs = good[order]
    cs = chart[gs]
    starts = np.searchsorted(cs, np.arange(n_charts))
    ends = np.searchsorted(cs, np.arange(n_charts), side="right")
    W = np.zeros(n_charts + int(degenerate.sum()))
    H = np.zeros_like(W)
    for c in range(n_charts):
        fc = gs[starts[c]:ends[c]]
        pts = P[fc].reshape(-1, 2)
        (_, _), (rw, rh), ang = cv2.minAreaRect(pts.astype(np.float32))
        a = np.deg2rad(ang)
        if rh > rw:
            a += np.pi / 2
        Rm = np.array([[np.cos(a), np.sin(a)], [-np.sin(a), np.cos(a)]])  # rotate by -a
        q = pts @ Rm.T
        q -= q.min(axis=0)
        if q[:, 1].max() > q[:, 0].max():                       # float32 rect rounding
            q = np.stack([q[:, 1].max() - q[:, 1], q[:, 0]], axis=1)
        P[fc] = q.reshape(-1, 3, 2)
        W[c], H[c] = q.max(axis=0)
    dfaces = np.flatnonzero(degenerate)
    dchart = n_charts + np.arange(dfaces.size)
    chart[dfaces] = dchart
    # a degenerate face becomes a one-texel right triangle (sized in texels after scaling)
    n_all = n_charts + dfaces.size

    # -- pack: bisection on the scale (texels per world unit)
    pad = 2 * margin
    is_deg = np.zeros(n_all, dtype=bool)
    is_deg[n_charts:] = True

    def dims(s):
        w = np.where(is_deg, 1.0, np.ceil(W * s + 1e-9)) + pad
        h = np.where(is_deg, 1.0, np.ceil(H * s + 1e-9)) + pad
        return w, h

    order_h = np.lexsort((-W, -H))
    hi_s = (size - pad) / max(W.max(), H.max(), 1e-300)
    lo_s = 0.0
    w0, h0 = dims(0.0)
    if _shelf_pack(w0[order_h], h0[order_h], size)[2] > size or w0.max() > size:
        raise TextureError(f"uv_atlas: {n_all} charts with a {margin}-texel margin do not fit "
                           f"in a {size}x{size} texture; use a larger size or a smaller margin")
    for _ in range(40):
        s = 0.5 * (lo_s + hi_s)
        w, h = dims(s)
        fits = w.max() <= size and _shelf_pack(w[order_h], h[order_h], size)[2] <= size
        lo_s, hi_s = (s, hi_s) if fits else (lo_s, s)
        if hi_s - lo_s <= 1e-4 * hi_s:
            break
    s = lo_s
    w, h = dims(s)
    xs, ys, _ = _shelf_pack(w[order_h], h[order_h], size)
    ox = np.empty(n_all)
    oy = np.empty(n_all)
    ox[order_h], oy[order_h] = xs + margin, ys + margin
    uv = np.empty((m, 3, 2))
    uv[good] = (P[good] * s + np.stack([ox[chart[good]], oy[chart[good]]], axis=1)[:, None, :])
    if dfaces.size:
        tri = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
        uv[dfaces] = tri[None] + np.stack([ox[dchart], oy[dchart]], axis=1)[:, None, :]
    uv /= size
    return np.clip(uv, 0.0, 1.0), chart.astype(np.int32)


def _rasterize_local(Q, big):
    """Strict rasterisation of triangles ``Q`` (k, 3, 2) in texel units into a big x big grid."""
    return rasterize_uv(Q / big, big, strict=True, eps=1e-6)


# --------------------------------------------------------------------------- baking

def _as_images(images, cameras, what, channels):
    if len(images) != len(cameras):
        raise TextureError(f"{len(images)} {what} given for {len(cameras)} cameras")
    out = []
    for cam, img in zip(cameras, images):
        a = np.asarray(img)
        if channels and (a.ndim != 3 or a.shape[2] != 3):
            raise TextureError(f"camera {cam.name!r}: image must be (H, W, 3), got {a.shape}")
        if not channels and a.ndim != 2:
            raise TextureError(f"camera {cam.name!r}: mask must be (H, W), got {a.shape}")
        h, w = a.shape[:2]
        sx, sy = w / cam.width, h / cam.height
        if abs(sx - sy) > max(1.0 / cam.width, 1.0 / cam.height) * 1.01:
            raise TextureError(f"camera {cam.name!r}: a {w}x{h} {what[:-1]} is not a uniformly "
                               f"scaled copy of the camera's {cam.width}x{cam.height} image")
        out.append(a)
    return out


def _to_float(img: np.ndarray) -> np.ndarray:
    if img.dtype == np.uint8:
        return img.astype(np.float32) / 255.0
    if img.dtype == np.uint16:
        return img.astype(np.float32) / 65535.0
    return img.astype(np.float32)


def _remap(img: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Bilinear samples (k, C) of ``img`` at pixel coordinates ``xy`` (k, 2)."""
    import cv2

    k = len(xy)
    cols = 1024
    rows = max(1, -(-k // cols))
    mx = np.zeros(rows * cols, np.float32)
    my = np.zeros(rows * cols, np.float32)
    mx[:k], my[:k] = xy[:, 0], xy[:, 1]
    out = cv2.remap(img, mx.reshape(rows, cols), my.reshape(rows, cols), cv2.INTER_LINEAR,
                    borderMode=cv2.BORDER_REPLICATE)
    return out.reshape(rows * cols, -1)[:k]


def _discontinuities(D: np.ndarray, jump: float) -> np.ndarray:
    """Pixels of a depth map next to an empty pixel or a depth jump > ``jump`` (3x3)."""
    import cv2

    Dm = np.where(np.isfinite(D), D, np.float32(3e38)).astype(np.float32)
    k = np.ones((3, 3), np.uint8)
    hi = cv2.dilate(Dm, k, borderType=cv2.BORDER_REPLICATE)
    lo = cv2.erode(Dm, k, borderType=cv2.BORDER_REPLICATE)
    return np.isfinite(D) & ((hi - lo) > jump)


def _propagate_vertex_colours(n, F, corner_vertices, bary, colours):
    """Per-vertex colours from seen texels, spread over the mesh to the vertices none touches.

    Each seen texel adds its colour to its triangle's three vertices with its barycentric
    weights. Then, ring by ring, every uncoloured vertex next to a coloured one takes the mean
    of its coloured neighbours (a breadth-first fill over the mesh's edges: the colour of the
    nearest seen part of the surface, measured along the surface). Components of the mesh with
    no seen texel at all get the mean seen colour.
    """
    acc = np.zeros((n, 3))
    wsum = np.zeros(n)
    for j in range(3):
        np.add.at(wsum, corner_vertices[:, j], bary[:, j])
        np.add.at(acc, corner_vertices[:, j], bary[:, j, None] * colours)
    known = wsum > 1e-9
    vcol = np.zeros((n, 3))
    vcol[known] = acc[known] / wsum[known, None]
    E = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
    A = coo_matrix((np.ones(2 * len(E)), (np.r_[E[:, 0], E[:, 1]], np.r_[E[:, 1], E[:, 0]])),
                   shape=(n, n)).tocsr()
    A.data[:] = 1.0                                       # duplicate edges count once
    while not known.all():
        k = known.astype(np.float64)
        cnt = A @ k
        front = ~known & (cnt > 0)
        if not front.any():
            break
        vcol[front] = (A @ (vcol * k[:, None]))[front] / cnt[front, None]
        known |= front
    vcol[~known] = colours.mean(axis=0)
    return vcol


def bake_texture(V, F, uv, cameras: Sequence[Camera], images, size: int = 1024, masks=None,
                 power: float = 8.0, feather: float = 3.0, depth_jump: float = 4.0,
                 tolerance: float = 1.0, min_cos: float = 0.05, depth_scale: float | None = None,
                 gutter: int | None = None, background=(0, 0, 0), cull_backfaces: bool = False,
                 inpaint_radius: float = 8.0):
    """Bake a texture for the atlas ``uv`` from calibrated images of the mesh.

    Each texel inside a triangle takes the colour of its 3D point seen by the cameras, blended
    with weights that favour the camera that sees it best and fade where the best camera (or
    visibility) changes; see the module docstring for the exact rule.

    Parameters
    ----------
    V : (n, 3) float64
        Vertices (world / calibration coordinates).
    F : (m, 3) int32
        Faces.
    uv : (m, 3, 2) array
        Per-corner UVs in [0, 1] (e.g. from :func:`uv_atlas`).
    cameras : sequence of Camera (a Rig works)
    images : sequence of (H, W, 3) arrays
        One image per camera, uint8, uint16 or float in [0, 1], of the camera's resolution or a
        uniformly scaled copy. The channel order is kept (BGR in, BGR out).
    size : int
        Texture size (texels per side); use the ``size`` the atlas was made for.
    masks : sequence of (H, W) arrays, optional
        Foreground masks (non-zero = performer); a camera does not colour texels that fall on
        its background.
    power : float
        Exponent of the soft maximum over camera quality (larger: sharper choice of the best
        camera, narrower blends).
    feather : float
        Width in camera pixels (full resolution) of the weight ramp away from occluding
        contours and the silhouette in each camera; 0 disables feathering.
    depth_jump : float
        Depth step, in mean edge lengths, that counts as an occluding contour for feathering.
    tolerance : float
        Depth-test tolerance in mean edge lengths (see :func:`core.visibility.visible_vertices`).
    min_cos : float
        A camera must see the surface at a cosine >= ``min_cos`` (0: anything front-facing).
    depth_scale : float, optional
        Scale of the depth maps rendered for the visibility test (< 1 is faster, coarser). By
        default each camera's map is at most 640 pixels on its long side (full resolution for
        smaller cameras): the depth test has a tolerance of a depth-map pixel's depth span and
        the feathering hides the coarser occlusion boundaries.
    gutter : int or None
        Texels beyond the charts to fill from the nearest chart texel; None fills all of them.
    background : 3 numbers
        Colour (0..255) of texels beyond the gutter.
    cull_backfaces : bool
        Passed to :func:`core.visibility.render` (closed outward meshes only; faster).
    inpaint_radius : float
        Unseen texels within this many texels of a seen one blend towards it (see the module
        docstring); 0 uses the surface (vertex) fill alone.

    Returns
    -------
    texture : (size, size, 3) uint8
        Row 0 at the top (see the module's UV convention).
    coverage : (size, size) uint8
        :data:`SEEN` (2) where a camera saw the texel, :data:`UNSEEN` (1) inside a chart but
        seen by no camera (inpainted over the surface), :data:`OUTSIDE` (0) in
        the gutter and beyond.

    Raises
    ------
    TextureError
        Mismatched shapes or counts (the message names the camera), or no camera sees the mesh.
    """
    V = _as_V(V)
    F = _as_F(F, len(V)).astype(np.int64)
    uv = _as_uv(uv, len(F))
    cameras = list(cameras)
    size = int(size)
    if not cameras:
        raise TextureError("bake_texture: no cameras given")
    if size < 1:
        raise TextureError(f"bake_texture: size must be positive, got {size}")
    images = _as_images(images, cameras, "images", True)
    if masks is not None:
        masks = _as_images(masks, cameras, "masks", False)

    texel, face, bary = rasterize_uv(uv, size)
    texel, first = np.unique(texel, return_index=True)          # one triangle per texel
    face, bary = face[first], bary[first]
    N = texel.size
    corners = V[F[face]]                                         # (N, 3, 3)
    X = np.einsum("ki,kij->kj", bary, corners)
    vn = vertex_normals(V, F)
    nrm = np.einsum("ki,kij->kj", bary, vn[F[face]])
    nl = row_norms(nrm, keepdims=True)
    nrm = nrm / np.where(nl > 0, nl, 1.0)
    E = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
    mean_edge = float(row_norms(V[E[:, 0]] - V[E[:, 1]]).mean())

    import cv2

    F32 = F.astype(np.int32)
    per_cam = []
    qmax = np.zeros(N, dtype=np.float32)
    for ci, cam in enumerate(cameras):
        # facing test first: only texels facing the camera are projected
        to_c = cam.center - X
        cos_all = np.einsum("ij,ij->i", nrm, to_c) / row_norms(to_c)
        cand = np.flatnonzero(cos_all >= min_cos)
        ds = depth_scale if depth_scale is not None else min(1.0, 640.0 / max(cam.width, cam.height))
        D, _ = render(V, F32, cam, ds, cull_backfaces, face_ids=False)
        h, w = D.shape
        Xc = X[cand]
        z = cam.depth(Xc)
        pix = cam.project(Xc)
        dp = pixel_coordinates(pix, cam, D.shape)
        with np.errstate(invalid="ignore"):
            px, py = np.rint(dp[:, 0]), np.rint(dp[:, 1])
            ok = (z > 0) & (px >= 0) & (px <= w - 1) & (py >= 0) & (py <= h - 1)
        loc = np.flatnonzero(ok)
        pxi, pyi = px[loc].astype(np.int64), py[loc].astype(np.int64)
        z, pix = z[loc], pix[loc]
        s_d = w / cam.width
        tol = tolerance * mean_edge + z / (min(cam.fx, cam.fy) * s_d)
        vis = z <= D[pyi, pxi] + tol
        img = images[ci]
        ih, iw = img.shape[:2]
        s_i = iw / cam.width
        ip = pixel_coordinates(pix, cam, img.shape)
        vis &= (ip[:, 0] >= -0.5) & (ip[:, 0] <= iw - 0.5) & (ip[:, 1] >= -0.5) & (ip[:, 1] <= ih - 0.5)
        if masks is not None:
            mk = masks[ci]
            mp = pixel_coordinates(pix, cam, mk.shape)
            mx = np.clip(np.rint(mp[:, 0]), 0, mk.shape[1] - 1).astype(np.int64)
            my = np.clip(np.rint(mp[:, 1]), 0, mk.shape[0] - 1).astype(np.int64)
            vis &= mk[my, mx] != 0
        sel = np.flatnonzero(vis)
        tsel = cand[loc[sel]]                    # distinct texels within one camera
        q = (cos_all[tsel] * (min(cam.fx, cam.fy) * s_i / z[sel])).astype(np.float32)
        fw = np.ones(sel.size, np.float32)
        if feather > 0:
            edge = _discontinuities(D, depth_jump * mean_edge)
            dt = cv2.distanceTransform((~edge).astype(np.uint8), cv2.DIST_L2, 3) / s_d
            fw = np.clip(dt[pyi[sel], pxi[sel]] / feather, 1e-3, 1.0).astype(np.float32)
        qmax[tsel] = np.maximum(qmax[tsel], q)
        per_cam.append((tsel, q, fw, ip[sel].astype(np.float32)))

    num = np.zeros((N, 3), dtype=np.float64)
    den = np.zeros(N, dtype=np.float64)
    for ci, (tsel, q, fw, ip) in enumerate(per_cam):
        if tsel.size == 0:
            continue
        wgt = (q / qmax[tsel]) ** np.float32(power) * fw
        col = _remap(_to_float(images[ci]), ip)
        den[tsel] += wgt
        num[tsel] += wgt[:, None] * col
    seen = den > 0
    if not seen.any():
        raise TextureError("bake_texture: no camera sees any part of the mesh (check that the "
                           "cameras and the mesh are in the same coordinates)")
    colour = np.zeros((N, 3))
    colour[seen] = num[seen] / den[seen, None]
    if not seen.all():
        vcol = _propagate_vertex_colours(len(V), F, F[face[seen]], bary[seen], colour[seen])
        us = np.flatnonzero(~seen)
        colour[us] = np.einsum("ki,kij->kj", bary[us], vcol[F[face[us]]])
        # near the seen region, blend towards the nearest seen texel of the same surface patch
        # (vertex colours are only as fine as the mesh)
        seen_img = np.zeros(size * size, dtype=bool)
        seen_img[texel[seen]] = True
        d_uv, (iy, ix) = ndimage.distance_transform_edt(~seen_img.reshape(size, size),
                                                         return_indices=True)
        tf = texel[us]
        r, c = np.divmod(tf, size)
        pos = np.searchsorted(texel, iy[r, c].astype(np.int64) * size + ix[r, c])
        duv = d_uv[r, c]
        a3 = 0.5 * row_norms(cross3(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])).sum()
        auv = np.abs(uv_face_areas(uv)).sum() * size * size
        world_per_texel = np.sqrt(a3 / max(auv, 1e-300))
        same_patch = row_norms(X[us] - X[pos]) <= 3.0 * duv * world_per_texel
        a = np.where(same_patch, np.clip(1.0 - duv / inpaint_radius, 0.0, 1.0), 0.0) \
            if inpaint_radius > 0 else np.zeros(us.size)
        colour[us] = a[:, None] * colour[pos] + (1.0 - a[:, None]) * colour[us]

    tex = np.zeros((size * size, 3))
    cov = np.zeros(size * size, dtype=np.uint8)
    tex[texel] = colour
    cov[texel] = np.where(seen, SEEN, UNSEEN)
    tex = tex.reshape(size, size, 3)
    cov = cov.reshape(size, size)
    inside = cov > 0
    if not inside.all():
        dist, (iy, ix) = ndimage.distance_transform_edt(~inside, return_indices=True)
        fill = ~inside if gutter is None else (~inside & (dist <= gutter))
        tex[fill] = tex[iy[fill], ix[fill]]
        rest = ~inside & ~fill
        tex[rest] = np.asarray(background, float)[:3] / 255.0
    out = np.clip(np.rint(tex * 255.0), 0, 255).astype(np.uint8)
    return out, cov


def sample_texture(texture, uv) -> np.ndarray:
    """Bilinear texture lookup at UV points (k, 2) (module convention), as float in [0, 1].

    Parameters
    ----------
    texture : (size, size, C) array
        uint8 (scaled to [0, 1]) or float.
    uv : (k, 2) array

    Returns
    -------
    (k, C) float32
    """
    t = _to_float(np.asarray(texture))
    hgt, wid = t.shape[:2]
    uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
    xy = np.stack([uv[:, 0] * wid - 0.5, (1.0 - uv[:, 1]) * hgt - 0.5], axis=1)
    return _remap(t, xy)
