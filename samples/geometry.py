"""Numpy-only building blocks for the synthetic ground-truth subjects (no bpy here).

Every subject is a triangle mesh with a FIXED topology: faces ``F`` (m, 3) int32 and per-corner
texture coordinates ``UV`` (m, 3, 2) stay the same for the whole sequence, only the vertex
array ``V_t`` (n, 3) changes, so the texture sticks to the surface and moves with it.

Subjects are built from *tubes*: a ring of ``n_around`` vertices at each of ``n_along``
stations along an axis, closed by one pole vertex at each end (so each tube is a closed,
watertight, genus-0 surface). Faces are counter-clockwise seen from outside. Texture
coordinates are per corner so the seam where the angle wraps (u = 1 -> 0) and the poles get
their own UVs without duplicating vertices. A multi-part subject is the union of several
closed tubes (they may interpenetrate, e.g. an arm entering the torso); see
:func:`concatenate`.

Motion is linear blend skinning (:func:`skin`) of the rest mesh by a few bones, plus
procedural offsets applied before skinning (bulges, cloth sway), all deterministic functions
of time.

World axes: z up, units "metres" (the subjects are 1-2 units tall).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = ["Tube", "tube", "concatenate", "rotation", "look_at", "skin", "segment_weights",
           "noise_texture", "flat_texture", "atlas", "kabsch_residual"]


@dataclass
class Tube:
    """One closed tube in its rest pose.

    Attributes
    ----------
    V : (n, 3) float64
        Rest vertices: pole 0, rings (``n_along`` x ``n_around``, ring-major), pole 1.
    F : (m, 3) int32
    UV : (m, 3, 2) float64
        Per-corner texture coordinates inside the tube's atlas rectangle.
    s : (n,) float64
        Arc parameter in [0, 1] of each vertex along the tube (poles 0 and 1).
    theta : (n,) float64
        Angle around the axis, radians (poles 0).
    part : (n,) int32
        Part label of every vertex (what the subject calls this tube).
    """

    V: np.ndarray
    F: np.ndarray
    UV: np.ndarray
    s: np.ndarray
    theta: np.ndarray
    part: np.ndarray = field(default=None)


def tube_topology(n_along: int, n_around: int, uv_rect=(0.0, 0.0, 1.0, 1.0)):
    """Faces and per-corner UVs of a capped tube (pole, ``n_along`` rings, pole).

    Parameters
    ----------
    n_along, n_around : int
        Number of rings and vertices per ring (>= 2 and >= 3).
    uv_rect : (u0, v0, du, dv)
        Where the tube's texture lives in the atlas; u runs around, v along.

    Returns
    -------
    F : (m, 3) int32
        ``m = 2 n_around (n_along - 1) + 2 n_around``.
    UV : (m, 3, 2) float64
    """
    if n_along < 2 or n_around < 3:
        raise ValueError(f"tube needs >= 2 rings of >= 3 vertices, got {n_along} x {n_around}")
    u0, v0, du, dv = uv_rect
    i, k = np.meshgrid(np.arange(n_along - 1), np.arange(n_around), indexing="ij")
    i, k = i.ravel(), k.ravel()
    k1 = (k + 1) % n_around

    def vid(ring, col):
        return 1 + ring * n_around + col

    a, b, c, d = vid(i, k), vid(i, k1), vid(i + 1, k1), vid(i + 1, k)
    side = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    # texture coordinates: v at the rings spaced evenly, the last column repeats u = 1
    vr = v0 + dv * (np.arange(n_along) + 0.5) / n_along
    ua, ub = u0 + du * k / n_around, u0 + du * (k + 1) / n_around
    uva = np.stack([ua, vr[i]], 1)
    uvb = np.stack([ub, vr[i]], 1)
    uvc = np.stack([ub, vr[i + 1]], 1)
    uvd = np.stack([ua, vr[i + 1]], 1)
    side_uv = np.concatenate([np.stack([uva, uvb, uvc], 1), np.stack([uva, uvc, uvd], 1)])
    kk = np.arange(n_around)
    kk1 = (kk + 1) % n_around
    last = 1 + n_along * n_around
    cap0 = np.stack([np.zeros_like(kk), vid(0, kk1), vid(0, kk)], 1)
    cap1 = np.stack([np.full_like(kk, last), vid(n_along - 1, kk), vid(n_along - 1, kk1)], 1)
    um = u0 + du * (kk + 0.5) / n_around
    ua, ub = u0 + du * kk / n_around, u0 + du * (kk + 1) / n_around
    cap0_uv = np.stack([np.stack([um, np.full_like(um, v0)], 1), np.stack([ub, np.full_like(um, vr[0])], 1),
                        np.stack([ua, np.full_like(um, vr[0])], 1)], 1)
    cap1_uv = np.stack([np.stack([um, np.full_like(um, v0 + dv)], 1), np.stack([ua, np.full_like(um, vr[-1])], 1),
                        np.stack([ub, np.full_like(um, vr[-1])], 1)], 1)
    F = np.concatenate([cap0, side, cap1]).astype(np.int32)
    UV = np.concatenate([cap0_uv, side_uv, cap1_uv])
    return F, UV


def tube(start, end, radius, n_along: int, n_around: int, uv_rect=(0.0, 0.0, 1.0, 1.0),
         part: int = 0, squash=(1.0, 1.0), pole_inset: float = 0.0, up=(0.0, 0.0, 1.0)) -> Tube:
    """A straight capped tube from ``start`` to ``end`` with a radius profile.

    Parameters
    ----------
    start, end : (3,) array_like
        Axis end points (the poles lie on them).
    radius : callable or float
        ``radius(s)`` for s in (0, 1) (array in, array out), or a constant.
    n_along, n_around : int
    uv_rect : (u0, v0, du, dv)
    part : int
        Part label for every vertex.
    squash : (a, b)
        Elliptic cross-section: the radius is scaled by ``a`` along the first normal and
        ``b`` along the second.
    pole_inset : float
        Stations are ``s = (j + 0.5) / n_along`` warped towards the ends by a cosine law
        (``pole_inset`` in [0, 1]; 1 = full cosine spacing), which gives rounded caps more rings.
    up : (3,) array_like
        A direction not parallel to the axis; the first normal is the axis-perpendicular part
        of ``up`` x axis, so theta = 0 has a predictable place.

    Returns
    -------
    Tube
    """
    p0, p1 = np.asarray(start, float), np.asarray(end, float)
    axis = p1 - p0
    L = np.linalg.norm(axis)
    T = axis / L
    upv = np.asarray(up, float)
    N = np.cross(upv, T)
    if np.linalg.norm(N) < 1e-6:
        N = np.cross([1.0, 0.0, 0.0], T)
    N /= np.linalg.norm(N)
    B = np.cross(T, N)  # (N, B, T) right-handed, so faces come out counter-clockwise outside
    j = (np.arange(n_along) + 0.5) / n_along
    s = (1 - pole_inset) * j + pole_inset * (0.5 - 0.5 * np.cos(np.pi * j))
    th = 2 * np.pi * np.arange(n_around) / n_around
    r = radius(s) if callable(radius) else np.full_like(s, float(radius))
    ring = (np.cos(th)[None, :, None] * squash[0] * N + np.sin(th)[None, :, None] * squash[1] * B)
    Vr = p0 + s[:, None, None] * axis + r[:, None, None] * ring
    V = np.concatenate([p0[None], Vr.reshape(-1, 3), p1[None]])
    F, UV = tube_topology(n_along, n_around, uv_rect)
    S = np.concatenate([[0.0], np.repeat(s, n_around), [1.0]])
    TH = np.concatenate([[0.0], np.tile(th, n_along), [0.0]])
    return Tube(V, F, UV, S, TH, np.full(len(V), part, np.int32))


def concatenate(tubes) -> Tube:
    """Union of several tubes as one mesh (vertex indices offset, attributes stacked)."""
    off = np.cumsum([0] + [len(t.V) for t in tubes])[:-1]
    return Tube(np.concatenate([t.V for t in tubes]),
                np.concatenate([t.F + o for t, o in zip(tubes, off)]).astype(np.int32),
                np.concatenate([t.UV for t in tubes]),
                np.concatenate([t.s for t in tubes]), np.concatenate([t.theta for t in tubes]),
                np.concatenate([t.part for t in tubes]))


def rotation(axis, angle) -> np.ndarray:
    """Rotation matrix (3, 3) by ``angle`` radians about ``axis`` (Rodrigues)."""
    a = np.asarray(axis, float)
    a = a / np.linalg.norm(a)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


def look_at(center, target, up=(0.0, 0.0, 1.0)):
    """OpenCV world-to-camera ``R, t`` of a camera at ``center`` looking at ``target``.

    Camera +z points at the target, +y (image down) is as close to ``-up`` as possible.
    """
    C = np.asarray(center, float)
    z = np.asarray(target, float) - C
    z /= np.linalg.norm(z)
    x = np.cross(z, np.asarray(up, float))
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    return R, -R @ C


def segment_weights(V, segments, sharpness: float = 12.0, cutoff=None) -> np.ndarray:
    """Smooth skinning weights from distance to bone segments.

    Parameters
    ----------
    V : (n, 3) rest vertices.
    segments : (b, 2, 3) bone segments (head, tail) in the rest pose.
    sharpness : float
        Weights fall off as ``exp(-sharpness * d / d_min)``, d the distance to a bone and
        d_min the distance to the nearest bone, so the nearest bone dominates and blending
        happens where two bones are nearly equidistant (at joints).
    cutoff : (n, b) bool, optional
        Bones a vertex may not follow (False entries get weight 0).

    Returns
    -------
    (n, b) float64, rows sum to 1.
    """
    S = np.asarray(segments, float)
    a, b = S[:, 0], S[:, 1]
    ab = b - a
    t = np.einsum("nbk,bk->nb", V[:, None, :] - a[None], ab) / np.einsum("bk,bk->b", ab, ab)
    t = np.clip(t, 0, 1)
    P = a[None] + t[..., None] * ab[None]
    d = np.linalg.norm(V[:, None, :] - P, axis=2)
    if cutoff is not None:
        d = np.where(cutoff, d, np.inf)
    dmin = d.min(axis=1, keepdims=True) + 1e-3
    w = np.exp(-sharpness * (d / dmin - 1.0))
    return w / w.sum(axis=1, keepdims=True)


def skin(V, weights, rotations, translations) -> np.ndarray:
    """Linear blend skinning: ``sum_b w_b (R_b V + t_b)``.

    Parameters
    ----------
    V : (n, 3) rest vertices.
    weights : (n, b)
    rotations : (b, 3, 3), translations : (b, 3)
        Each bone's rest-to-posed rigid transform in world coordinates.

    Returns
    -------
    (n, 3) posed vertices.
    """
    X = np.einsum("bij,nj->nbi", rotations, V) + translations[None]
    return np.einsum("nb,nbi->ni", weights, X)


def chain_transforms(heads, local_rotations):
    """World transforms of a bone chain rotating about its joints.

    Parameters
    ----------
    heads : (b, 3) joint positions in the rest pose (bone i pivots at ``heads[i]``; bone i's
        parent is bone i - 1).
    local_rotations : (b, 3, 3) rotation of each bone relative to its parent, about its joint.

    Returns
    -------
    R : (b, 3, 3), t : (b, 3) rest-to-posed transforms.
    """
    b = len(heads)
    R = np.empty((b, 3, 3))
    t = np.empty((b, 3))
    Rp, tp = np.eye(3), np.zeros(3)
    for i in range(b):  # over bones (a handful), not vertices
        # pivot about the rest joint: x -> Rp (Rl (x - h) + h) + tp
        Ri = Rp @ local_rotations[i]
        ti = Rp @ (heads[i] - local_rotations[i] @ heads[i]) + tp
        R[i], t[i] = Ri, ti
        Rp, tp = Ri, ti
    return R, t


def _wrap_blur(img, sigma):
    """Periodic Gaussian blur (via the FFT), so blurred noise tiles seamlessly."""
    h, w = img.shape
    fy = np.fft.fftfreq(h)[:, None]
    fx = np.fft.rfftfreq(w)[None, :]
    g = np.exp(-2 * (np.pi * sigma) ** 2 * (fx ** 2 + fy ** 2))
    return np.fft.irfft2(np.fft.rfft2(img) * g, s=(h, w)).astype(np.float32)


def noise_texture(size: int, seed: int, scales=(24.0, 6.0), grid: int = 16,
                  saturation: float = 0.85) -> np.ndarray:
    """A colourful, tileable, high-contrast texture (for surfaces the tracker should follow).

    Hue from large-scale smooth noise, value from finer noise, with a faint grid of darker lines
    every ``size / grid`` pixels, so texture is strong at several scales.

    Returns
    -------
    (size, size, 3) float32 RGB in [0, 1], row 0 = top of the image (v = 1).
    """
    import cv2

    rng = np.random.default_rng(seed)
    h = _wrap_blur(rng.standard_normal((size, size)).astype(np.float32), scales[0])
    v = _wrap_blur(rng.standard_normal((size, size)).astype(np.float32), scales[1])
    h = (h - h.mean()) / (h.std() + 1e-9)
    v = (v - v.mean()) / (v.std() + 1e-9)
    hsv = np.empty((size, size, 3), np.float32)
    hsv[..., 0] = (h * 120.0) % 360.0
    hsv[..., 1] = saturation
    hsv[..., 2] = np.clip(0.72 + 0.22 * v, 0.25, 1.0)
    yy, xx = np.mgrid[0:size, 0:size]
    step = size // grid
    line = ((xx % step) < 2) | ((yy % step) < 2)
    hsv[..., 2] *= np.where(line, 0.35, 1.0)
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)


def flat_texture(size: int, rgb, seed: int = 0, amplitude: float = 0.03) -> np.ndarray:
    """A nearly uniform texture (skin, poorly textured legs): ``rgb`` with faint smooth noise."""
    rng = np.random.default_rng(seed)
    n = _wrap_blur(rng.standard_normal((size, size)).astype(np.float32), size / 8)
    n = n / (np.abs(n).max() + 1e-9)
    return np.clip(np.asarray(rgb, np.float32)[None, None] * (1 + amplitude * n[..., None]), 0, 1)


def atlas(tiles) -> np.ndarray:
    """Stack square tiles side by side into one atlas image (tile i spans u in [i/n, (i+1)/n])."""
    return np.concatenate(tiles, axis=1)


def kabsch_residual(A, B) -> float:
    """RMS distance left after the best rigid motion taking points A (n, 3) onto B (n, 3)."""
    A = np.asarray(A, float)
    B = np.asarray(B, float)
    a0, b0 = A.mean(0), B.mean(0)
    H = (A - a0).T @ (B - b0)
    U, _, Vt = np.linalg.svd(H)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    return float(np.sqrt(np.mean(np.sum(((A - a0) @ R.T - (B - b0)) ** 2, axis=1))))
