"""F_e, the photometric force: ``F_e = -grad E_e`` (Eq. (2)) with the photo-consistency E_e of
Eq. (3),

    E_e(q_v) = [ sum_{c in C_v0} |p_{v0,c} - pbar|^2 + sum_{c in C_v} |p_{v,c} - pbar|^2 ]
               / (N(C_v0) + N(C_v)).

Choices (the paper leaves them open):

* **Texture p** is a ``size x size`` (default 3 x 3) grid of points on the tangent plane of the
  vertex, ``spacing`` apart (default 0.5 mean edge lengths, so the 3 x 3 patch spans one edge),
  projected into each camera with its full model (distortion included) and sampled bilinearly
  (``cv2.remap``) in **RGB**. The same 3D points are sampled in every camera, so the patches
  correspond point for point, foreshortening included. The tangent frame is
  ``t1 = normalise(n x a)``, ``t2 = n x t1`` with ``a`` the world x axis (y if ``n`` is nearly
  parallel to x); its rotation about ``n`` does not matter since all cameras share it.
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
* **Cost**: E_e is accumulated camera by camera from running sums (``N``, ``sum p``,
  ``sum |p|^2``; ``E = mean |p|^2 - |mean p|^2``), so memory is O(n) and one call costs three
  patch samplings per visible (vertex, camera) pair.
* The textures at ``t`` (``p_{v0,c}`` at the fixed ``q_v0``) are sampled once per frame with
  :func:`reference_textures` and passed in as ``reference``; without it (frame 0, the
  intra-frame deformation) only the C_v terms are used.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from . import ForceInputError, View

__all__ = ["TextureStats", "tangent_frames", "patch_offsets", "sample_patches",
           "reference_textures", "photometric_energy", "photometric_force"]

_EPS = 0.02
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
    t1 = np.cross(N, a)
    t1 /= np.maximum(np.linalg.norm(t1, axis=1, keepdims=True), 1e-300)
    t2 = np.cross(N, t1)
    return t1, t2


def patch_offsets(size: int = 3):
    """Grid coordinates (size^2, 2) in units of the spacing, centred on 0."""
    if size < 1:
        raise ForceInputError(f"patch size must be >= 1, got {size}")
    g = np.arange(size) - (size - 1) / 2.0
    a, b = np.meshgrid(g, g, indexing="ij")
    return np.stack([a.ravel(), b.ravel()], axis=1)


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
                   normal_offsets=(0.0,), normalize: str = "zncc"):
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
    t1, t2 = tangent_frames(n)
    g = (patch_offsets(size) * float(spacing)).astype(np.float32)      # (s, 2)
    h = np.asarray(normal_offsets, np.float32)
    if h.ndim == 1:
        h = np.stack([h, np.zeros_like(h), np.zeros_like(h)], axis=1)   # (m, 3)
    k, m, s = len(idx), len(h), len(g)
    # compose the samples in camera coordinates (float32): X = Q + h N + a T1 + b T2
    R = cam.R
    Qc = (q @ R.T + cam.t).astype(np.float32)
    Nc, T1c, T2c = ((x @ R.T).astype(np.float32) for x in (n, t1, t2))
    base = (Qc[:, None, :] + h[None, :, 0, None] * Nc[:, None, :]
            + h[None, :, 1, None] * T1c[:, None, :] + h[None, :, 2, None] * T2c[:, None, :])  # (k, m, 3)
    tang = g[None, :, 0, None] * T1c[:, None, :] + g[None, :, 1, None] * T2c[:, None, :]  # (k, s, 3)
    Xc = base[:, :, None, :] + tang[:, None, :, :]                    # (k, m, s, 3)
    Xc = Xc.reshape(-1, 3)
    z = Xc[:, 2]
    front = z > 1e-9
    with np.errstate(divide="ignore", invalid="ignore"):
        x = Xc[:, 0] / z
        y = Xc[:, 1] / z
    if cam.has_distortion:
        x, y = _distort(x.astype(np.float64), y.astype(np.float64), cam.dist)
    K = cam.K
    u = (K[0, 0] * x + K[0, 1] * y + K[0, 2]).astype(np.float32)
    v = (K[1, 1] * y + K[1, 2]).astype(np.float32)
    H, W = view.mask.shape
    inside = front & (u >= 0) & (u <= W - 1) & (v >= 0) & (v <= H - 1)
    u[~inside] = -10.0
    v[~inside] = -10.0
    ok = inside.reshape(k, m * s).all(1)
    val = _remap(view.image, u, v)
    tex = val.reshape(k, m, s, 3)
    if normalize == "zncc":
        tex = tex - tex.mean(axis=2, keepdims=True)
        rms = np.sqrt(np.mean(tex * tex, axis=(2, 3), keepdims=True) + np.float32(_EPS ** 2))
        tex = tex / rms
    return tex.reshape(k, m, s * 3).astype(np.float32, copy=False), ok


def _accumulate(V, normals, views, visible, spacing, size, offsets, normalize, min_cos):
    V = np.asarray(V, np.float64)
    visible = np.asarray(visible, bool)
    if visible.shape != (len(V), len(views)):
        raise ForceInputError(f"visibility has shape {visible.shape}, expected "
                              f"({len(V)}, {len(views)}) (vertices x views)")
    n, m, D = len(V), len(offsets), 3 * size * size
    count = np.zeros(n)
    S = np.zeros((m, n, D))
    Q = np.zeros((m, n))
    for c, view in enumerate(views):
        idx = np.flatnonzero(visible[:, c])
        if min_cos is not None and len(idx):
            to_cam = view.camera.center - V[idx]
            cos = np.einsum("ij,ij->i", np.asarray(normals)[idx], to_cam) / np.linalg.norm(to_cam, axis=1)
            idx = idx[cos >= min_cos]
        if len(idx) == 0:
            continue
        tex, ok = sample_patches(V, normals, view, idx, spacing, size, offsets, normalize)
        idx, tex = idx[ok], tex[ok].astype(np.float64)
        count[idx] += 1
        for j in range(m):
            S[j, idx] += tex[:, j]
            Q[j, idx] += np.einsum("ij,ij->i", tex[:, j], tex[:, j])
    return [TextureStats(count, S[j], Q[j]) for j in range(m)]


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
                      tangential: bool = True):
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

    Returns
    -------
    F : (n, 3) float64
        ``-grad E_e`` (normal component only without a reference), energy per world unit.
    E : (n,) float64
        E_e at the current positions.
    """
    h = float(delta) * float(edge_length)
    if not h > 0:
        raise ForceInputError(f"finite-difference step must be > 0 (edge_length {edge_length}, delta {delta})")
    normals = np.asarray(normals, np.float64)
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
