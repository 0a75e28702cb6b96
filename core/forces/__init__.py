"""The six forces of the elastic mesh model (paper Sec. 2.2) and the types they share.

Each force lives in its own module as a pure function of the mesh state (arrays in, an
``(n, 3)`` force array out), so that it can be tested alone:

==============  =========================  ==========================================
force           module                     paper
==============  =========================  ==========================================
F_e photometric :mod:`.photometric`        Eq. (2), (3)
F_s silhouette  :mod:`.silhouette`         Eq. (4), (5)
F_i smoothness  :mod:`.smoothness`         Eq. (6)
F_d drift       :mod:`.drift`              Eq. (7)-(9)
F_n inertia     :mod:`.inertia`            Eq. (10), (11)
F_r repulsive   :mod:`.repulsive`          Eq. (12)
==============  =========================  ==========================================

and :func:`total_force` is Eq. (1): each force is scaled so that its largest magnitude is 1
(:func:`normalize_max`) and weighted by :class:`ForceWeights`.

Normalisation (a choice the paper leaves open). "Each force scaled so that its largest
magnitude is 1" is taken literally by :func:`normalize_max`. Applied afresh at every
iteration it keeps the largest vertex displacement constant for ever, so the mesh can never come
to rest. :class:`ForceNormalizer` therefore divides each force by the *running maximum* of its
largest magnitude over the iterations of one deformation: at the first iteration this is exactly
the paper's normalisation, and as the mesh approaches equilibrium the forces decay and the
displacement goes to zero, which is what the stopping rule (step 4.4) measures.

Robust maximum (a second choice). The literal largest magnitude is set by one outlier vertex
(for F_e, a vertex on a texture edge: on the synthetic textured sphere the median |F_e| is 0.17
of the largest), so the typical vertex barely moves. :class:`ForceNormalizer` therefore uses by
default the 95th percentile of the *non-zero* magnitudes as "the largest magnitude" and clips the
few larger vectors to length 1, so that every normalised force still has largest magnitude 1 (as
the paper asks) while the bulk is not crushed by outliers. ``percentile=100`` is the paper's
literal rule. Non-zero entries only: the sparse forces (F_s acts on contour generators, F_r on a
few pairs) keep their scale.

F_s afresh (a third choice, while tracking). The tracker normalises F_s afresh at every
iteration (``fresh``; the integrator's ``fresh_scale``), not by its running maximum. Its raw size is the distance of the
contour generators' projections from the observed contour: pixels at the start of a frame, a
fraction of a pixel once the mesh fits. Against the running maximum it faded to a small part of
its weight after the first iterations and stopped pulling while F_e's noise did not fade, so
the mesh settled a few pixels off the silhouettes. Afresh it pulls with its full weight on every
contour generator still outside the tolerance (0.75 px), and is zero, not amplified, on those
within it. The price: contour generators near the tolerance keep moving by a few hundredths
of an edge length, so the displacement rule is not met (frame 0, which stops by it or by the
energy rule, keeps the running maximum; there it made no difference). On the small captures (10 frames, from the same
frame-0 mesh) it lowered the worst mean drift from 0.84 to 0.80 % (sample), kept it at 1.60 %
(kimono) and lowered it from 1.40 to 1.16 % (crossing); the smallest IoU rose from 0.972 to
0.974, 0.916 to 0.920 and 0.864 to 0.881. On the full-size captures (same frame-0 mesh, the
60-iteration one of the time) it lowered crossing-full's worst drift from 3.66 to 2.60 % (IoU
0.802 to 0.856) and raised kimono-full's from 1.35 to 1.42 % (IoU 0.925 to 0.905): a net
gain, not a free one. BENCHMARKS.md: the ablation row "F_s running scale".
"""
from __future__ import annotations

from dataclasses import dataclass, field, fields
from typing import Mapping, Sequence

import numpy as np

from ..capture import Camera
from ..rowops import row_norms

__all__ = ["View", "Frame", "ForceWeights", "ForceNormalizer", "normalize_max", "total_force",
           "FORCE_NAMES", "ForceInputError"]

#: The force names used as keys everywhere (dicts of forces, weights, diagnostics).
FORCE_NAMES = ("photometric", "silhouette", "smoothness", "drift", "inertia", "repulsive")


class ForceInputError(ValueError):
    """Inputs to a force with the wrong shape or content; the message names what is wrong."""


#: Pixels around the observed contour's bounding box within which the silhouette force's
#: nearest-contour lookup is exact (beyond, the nearest of the box's border pixel is used). A
#: contour generator's projection is rarely more than a frame's motion from the contour.
CONTOUR_MARGIN = 96


@dataclass(eq=False)
class View:
    """One camera's observation at one frame.

    Parameters
    ----------
    camera : Camera
    image : (H, W, 3) float32
        RGB in [0, 1], at the camera's resolution, distortion NOT removed (projection with
        :meth:`Camera.project` includes distortion, so the raw image is sampled directly).
    mask : (H, W) bool
        The observed silhouette S_o,c.

    Derived data are computed on first use and cached: :attr:`gray`, :attr:`gradient`
    (image-gradient magnitude, for Eq. (13)), :attr:`contour_distance` and
    :attr:`contour_nearest` (for the silhouette force; from
    :func:`core.silhouettes.distance_to_contour`, whose contour is the inner boundary with
    8-neighbours, exact within :data:`CONTOUR_MARGIN` pixels of the contour's bounding box;
    a mask with no contour (empty or full) gives infinite distances).
    """

    camera: Camera
    image: np.ndarray
    mask: np.ndarray
    _cache: dict = field(default_factory=dict, repr=False)

    def __post_init__(self):
        cam = self.camera
        img = np.asarray(self.image)
        if img.ndim == 2:
            img = np.repeat(img[..., None], 3, axis=2)
        if img.ndim != 3 or img.shape[2] != 3:
            raise ForceInputError(f"camera {cam.name!r}: image must be (H, W, 3) RGB, got {img.shape}")
        if img.shape[:2] != (cam.height, cam.width):
            raise ForceInputError(f"camera {cam.name!r}: image is {img.shape[1]}x{img.shape[0]} "
                                  f"but the camera is {cam.width}x{cam.height}")
        mask = np.asarray(self.mask).astype(bool)
        if mask.shape != (cam.height, cam.width):
            raise ForceInputError(f"camera {cam.name!r}: mask is {mask.shape[1]}x{mask.shape[0]} "
                                  f"but the camera is {cam.width}x{cam.height}")
        self.image = np.ascontiguousarray(img, dtype=np.float32)
        self.mask = mask

    def has_cached(self, key) -> bool:
        """Whether the derived image ``key`` (``"contour"``, ``"gradient"``, ...) is built."""
        return key in self._cache

    def _cached(self, key, fn):
        if key not in self._cache:
            self._cache[key] = fn()
        return self._cache[key]

    @property
    def gray(self) -> np.ndarray:
        """(H, W) float32 luminance (Rec. 601 weights)."""
        return self._cached("gray", lambda: np.ascontiguousarray(
            self.image @ np.array([0.299, 0.587, 0.114], np.float32)))

    @property
    def gradient(self) -> np.ndarray:
        """(H, W) float32 magnitude of the luminance gradient (Sobel / 8: intensity per pixel)."""
        import cv2

        def f():
            g = self.gray
            gx = cv2.Sobel(g, cv2.CV_32F, 1, 0, ksize=3) / 8.0
            gy = cv2.Sobel(g, cv2.CV_32F, 0, 1, ksize=3) / 8.0
            return np.hypot(gx, gy)
        return self._cached("gradient", f)

    @property
    def contour_lookup(self):
        """The silhouette force's contour lookup ``(dist, nearest, (x0, y0))``: distances and
        nearest contour pixels over the contour's box grown by :data:`CONTOUR_MARGIN`, and the
        box's origin (a 1 x 1 box of infinite distance when the mask has no contour)."""
        def f():
            from ..silhouettes import SilhouetteError, distance_to_contour

            try:
                return distance_to_contour(self.mask, camera=self.camera.name,
                                           margin=CONTOUR_MARGIN, crop=True)
            except SilhouetteError:  # no contour at all (an empty or full mask)
                return (np.full((1, 1), np.inf, np.float32), np.full((1, 1, 2), np.nan, np.float32),
                        (0, 0))
        return self._cached("contour", f)

    def contour_at(self, px, py):
        """Nearest observed-contour pixel ``(x, y)`` (k, 2) float64 and the distance to it (k,)
        for integer pixels ``px``, ``py`` (k,) inside the image (clamped into the lookup's box,
        see :data:`CONTOUR_MARGIN`)."""
        dist, near, (x0, y0) = self.contour_lookup
        h, w = dist.shape
        iy = np.clip(np.asarray(py) - y0, 0, h - 1)
        ix = np.clip(np.asarray(px) - x0, 0, w - 1)
        return near[iy, ix].astype(np.float64), dist[iy, ix]

    def _contour_full(self, k):
        def f():
            from ..silhouettes import full_size_lookup

            dist, near, origin = self.contour_lookup
            if not np.isfinite(dist).any():      # no contour
                H, W = self.mask.shape
                return np.full((H, W), np.inf, np.float32), np.full((H, W, 2), np.nan, np.float32)
            d, n = full_size_lookup(near, origin, self.mask.shape)
            return d, n.astype(np.float32)
        return self._cached("contour_full", f)[k]

    @property
    def contour_distance(self) -> np.ndarray:
        """(H, W) float32: pixels from each pixel centre to the observed contour of S_o,c."""
        return self._contour_full(0)

    @property
    def contour_nearest(self) -> np.ndarray:
        """(H, W, 2) float32: ``(x, y)`` of the nearest observed-contour pixel."""
        return self._contour_full(1)


@dataclass
class Frame:
    """The observations of one frame: its number and the views of the cameras available then.

    A camera missing a frame (or with an empty mask) is simply absent from ``views``.
    """

    number: int
    views: list

    @property
    def cameras(self) -> list:
        return [v.camera for v in self.views]

    def __len__(self) -> int:
        return len(self.views)


@dataclass
class ForceWeights:
    """The coefficients of Eq. (1); the paper's values by default (Sec. 3). Any may be 0
    (ablation): a force with weight 0 is not even evaluated by the integrator."""

    alpha: float = 0.2     # photometric F_e
    beta: float = 0.15     # silhouette F_s
    gamma: float = 0.15    # smoothness F_i
    delta: float = 0.2     # drift F_d
    epsilon: float = 0.1   # inertia F_n
    zeta: float = 0.2      # repulsive F_r

    def as_dict(self) -> dict:
        """``{force name: weight}`` in :data:`FORCE_NAMES` order."""
        return dict(zip(FORCE_NAMES, (getattr(self, f.name) for f in fields(self))))

    @classmethod
    def intra_frame(cls, alpha=0.2, beta=0.15, gamma=0.15) -> "ForceWeights":
        """Only F_e, F_s and F_i (the frame-and-skin model of [1], used for frame 0)."""
        return cls(alpha, beta, gamma, 0.0, 0.0, 0.0)


def normalize_max(f, scale: float | None = None) -> np.ndarray:
    """Scale a force field so its largest vertex magnitude is 1.

    Parameters
    ----------
    f : (n, 3) array_like
    scale : float, optional
        Divide by this instead of ``f``'s own largest magnitude (see :class:`ForceNormalizer`).

    Returns
    -------
    (n, 3) float64
        ``f / max_v |f_v|``; a force that is zero everywhere (or a zero scale) stays zero.
    """
    f = np.asarray(f, dtype=np.float64)
    if f.ndim != 2 or f.shape[1] != 3:
        raise ForceInputError(f"a force must be an (n, 3) array, got shape {f.shape}")
    if scale is None:
        scale = float(np.sqrt((f * f).sum(1).max())) if len(f) else 0.0
    if not (scale > 0) or not np.isfinite(scale):
        return np.zeros_like(f)
    return f / scale


class ForceNormalizer:
    """Per-force normalisation by the running maximum of a robust largest magnitude (see the
    module docstring). Call it with ``(name, force)`` at every iteration; call :meth:`reset`
    when a new deformation (a new frame) starts.

    Parameters
    ----------
    percentile : float
        Which percentile of the non-zero magnitudes counts as "the largest" (100: the maximum,
        the paper's literal rule). Vectors longer than the scale are clipped to length 1.
    running : bool
        Keep the running maximum of the scale over calls (default); False renormalises afresh
        at every call.
    fresh : iterable of str or comma-separated str
        Forces renormalised afresh at every call even when ``running`` (see the module
        docstring: F_s).
    """

    def __init__(self, percentile: float = 95.0, running: bool = True, fresh=()):
        if not 0 < percentile <= 100:
            raise ValueError(f"percentile must be in (0, 100], got {percentile}")
        self.percentile = float(percentile)
        self.running = bool(running)
        self.fresh = set(fresh.split(",") if isinstance(fresh, str) else fresh) - {""}
        self.scales: dict[str, float] = {}

    def reset(self):
        self.scales.clear()

    def scale_of(self, f, magnitudes=None) -> float:
        """The robust largest magnitude of ``f`` (0 for a zero force); ``magnitudes``: its
        vectors' lengths when the caller has them."""
        mag = row_norms(np.asarray(f, np.float64)) if magnitudes is None else magnitudes
        mag = mag[mag > 0]
        if mag.size == 0:
            return 0.0
        return float(mag.max() if self.percentile >= 100 else np.percentile(mag, self.percentile))

    def __call__(self, name: str, f) -> np.ndarray:
        f = np.asarray(f, dtype=np.float64)
        mag = row_norms(f)
        m = self.scale_of(f, mag)
        if np.isfinite(m):
            run = self.running and name not in self.fresh
            self.scales[name] = max(self.scales.get(name, 0.0), m) if run else m
        scale = self.scales.get(name, 0.0)
        g = normalize_max(f, scale)
        # Clip to length 1. Only a vector at least about as long as the scale can come out
        # longer than 1 (the division's rounding is ~1e-16 relative), so only those are
        # measured again: the same vectors clipped as when every one is.
        near = np.flatnonzero(mag >= scale * (1.0 - 1e-9)) if scale > 0 else mag[:0]
        if near.size:
            gm = row_norms(g[near])
            over = gm > 1.0
            if over.any():
                g[near[over]] /= gm[over, None]
        return g


def total_force(forces: Mapping[str, np.ndarray], weights: ForceWeights | Mapping[str, float] | None = None,
                normalizer: ForceNormalizer | None = None) -> np.ndarray:
    """Eq. (1): ``F = alpha F_e + beta F_s + gamma F_i + delta F_d + epsilon F_n + zeta F_r``.

    Parameters
    ----------
    forces : mapping name -> (n, 3) array
        Raw (unnormalised) forces keyed by :data:`FORCE_NAMES`; missing ones count as zero.
    weights : ForceWeights or mapping, optional
        Default: the paper's values.
    normalizer : ForceNormalizer, optional
        When given, each force is divided by its running maximum magnitude; otherwise by its
        own largest magnitude (:func:`normalize_max`, the paper's literal rule).

    Returns
    -------
    (n, 3) float64
    """
    w = (weights or ForceWeights())
    w = w.as_dict() if isinstance(w, ForceWeights) else dict(w)
    unknown = set(forces) - set(FORCE_NAMES)
    if unknown:
        raise ForceInputError(f"unknown force name(s) {sorted(unknown)}; expected {FORCE_NAMES}")
    total = None
    for name, f in forces.items():
        if f is None:
            continue
        f = np.asarray(f, np.float64)
        if total is None:
            total = np.zeros_like(f)
        elif f.shape != total.shape:
            raise ForceInputError(f"force {name!r} has shape {f.shape}, others {total.shape}")
        k = float(w.get(name, 0.0))
        if k == 0.0:
            continue
        total += k * (normalizer(name, f) if normalizer is not None else normalize_max(f))
    if total is None:
        raise ForceInputError("total_force needs at least one force")
    return total
