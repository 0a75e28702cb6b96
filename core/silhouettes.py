"""Silhouettes: given masks, chroma key, statistical background subtraction, clean-up, checks,
and the distance transform to a silhouette's contour.

All masks are (H, W) bool arrays, True on the subject. Images are as :mod:`core.frames` reads
them: OpenCV channel order (BGR / BGRA) unless ``order="rgb"`` is given, any bit depth; values
are brought to [0, 1] by their dtype's range (uint8 / 255, uint16 / 65535; float images are
taken to be in [0, 1] already).

Errors: functions that see a single image raise :class:`SilhouetteError` saying what is wrong;
the ``camera`` / ``frame`` arguments, where offered, are only used to name the image in the
message. Callers that know the camera and frame should run :func:`check_mask` on every mask
before using it, so that nothing runs on an empty, full or wrongly sized silhouette.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["SilhouetteError", "to_float", "mask_from_image", "chroma_key", "BackgroundModel",
           "subtract_background", "median_plate", "clean_mask", "mask_bounds", "contour_pixels",
           "distance_to_contour", "full_size_lookup", "check_mask", "FOREGROUND", "BACKGROUND",
           "SHADOW", "HIGHLIGHT"]

FOREGROUND, BACKGROUND, SHADOW, HIGHLIGHT = 0, 1, 2, 3


class SilhouetteError(ValueError):
    """A mask or image that cannot be used; the message names the camera and frame if known."""


def _where(camera=None, frame=None) -> str:
    parts = []
    if camera is not None:
        parts.append(f"camera {getattr(camera, 'name', camera)!r}")
    if frame is not None:
        parts.append(f"frame {frame}")
    return (", ".join(parts) + ": ") if parts else ""


def to_float(image) -> np.ndarray:
    """An image as float32 in [0, 1], scaled by its dtype's range (bool -> 0/1)."""
    a = np.asarray(image)
    if a.dtype == bool:
        return a.astype(np.float32)
    if np.issubdtype(a.dtype, np.integer):
        out = a.astype(np.float32)
        out /= np.float32(np.iinfo(a.dtype).max)      # in place: one image-sized array, not two
        return out
    if np.issubdtype(a.dtype, np.floating):
        return a.astype(np.float32, copy=False)
    raise SilhouetteError(f"unsupported image dtype {a.dtype}")


def mask_from_image(image, threshold: float = 0.5, channel: int | None = None,
                    camera=None, frame=None) -> np.ndarray:
    """A given mask image (any bit depth, or an alpha channel) to a boolean silhouette.

    Parameters
    ----------
    image : (H, W) or (H, W, C) array
        uint8, uint16, float in [0, 1] or bool.
    threshold : float
        Fraction of the full range: foreground where the value is ``> threshold``.
    channel : int, optional
        Channel to threshold. Default: the image itself if single-channel, the alpha channel
        for 2 (grey + alpha) or 4 (BGRA) channels unless that alpha is constant (an opaque
        image: then the colour channels), the mean of the channels for 3.

    Returns
    -------
    (H, W) bool
    """
    a = np.asarray(image)
    if a.ndim == 3 and a.shape[2] == 1:
        a = a[..., 0]
    if a.ndim == 3:
        c = a.shape[2]
        if channel is not None:
            if not -c <= channel < c:
                raise SilhouetteError(f"{_where(camera, frame)}mask image has {c} channels, "
                                      f"channel {channel} asked for")
            a = a[..., channel]
        elif c in (2, 4) and a[..., c - 1].min() != a[..., c - 1].max():
            a = a[..., c - 1]
        elif c in (2, 3, 4):
            # colour (or grey) mask; a constant alpha (an opaque RGBA PNG, as camera 2 of
            # dome-lkB is) carries no silhouette, so the colour channels are used instead
            return to_float(a[..., : max(1, c - 1) if c != 3 else 3]).mean(axis=2) > threshold
        else:
            raise SilhouetteError(f"{_where(camera, frame)}mask image with {c} channels")
    elif a.ndim != 2:
        raise SilhouetteError(f"{_where(camera, frame)}mask image must be 2-D or 3-D, got shape {a.shape}")
    return to_float(a) > threshold


def _channels(image, order: str, camera=None, frame=None):
    f = to_float(image)
    if f.ndim != 3 or f.shape[2] < 3:
        raise SilhouetteError(f"{_where(camera, frame)}a colour image is needed, got shape {f.shape}")
    if order == "bgr":
        return f[..., 2], f[..., 1], f[..., 0]
    if order == "rgb":
        return f[..., 0], f[..., 1], f[..., 2]
    raise ValueError(f"order must be 'bgr' or 'rgb', got {order!r}")


def chroma_key(image, key: str = "green", threshold: float = 0.02, order: str = "bgr",
               camera=None, frame=None) -> np.ndarray:
    """Foreground of a green- or blue-screen image.

    A pixel is background when its key channel exceeds both other channels by more than
    ``threshold`` (``g - max(r, b) > threshold`` for green; ``b - max(r, g)`` for blue), in
    [0, 1] units. This difference is insensitive to the screen's shading (dark folds of the
    cloth stay keyed) and to grey or white objects (markers, lights), which are not "more green
    than anything else". Follow it with :func:`clean_mask` to drop specks such as markers.

    On ``dome-lkB`` (20 cameras) ``clean_mask(chroma_key(img), 2000, 100)`` reaches IoU 0.918
    to 0.93 with the supplied masks (median 0.928); see ``tests/test_silhouettes.py``.

    Parameters
    ----------
    image : (H, W, 3 or 4) array
    key : {"green", "blue"}
    threshold : float
        Key-channel excess that counts as screen, in [0, 1] units.
    order : {"bgr", "rgb"}
        Channel order of ``image`` (OpenCV reads BGR).

    Returns
    -------
    (H, W) bool
        True on the subject.
    """
    r, g, b = _channels(image, order, camera, frame)
    if key == "green":
        s = g - np.maximum(r, b)
    elif key == "blue":
        s = b - np.maximum(r, g)
    else:
        raise ValueError(f"key must be 'green' or 'blue', got {key!r}")
    return ~(s > threshold)


# -- Horprasert, Harwood & Davis 1999 ----------------------------------------------------------
@dataclass
class BackgroundModel:
    """Per-pixel statistical background model of Horprasert, Harwood & Davis (1999).

    "A statistical approach for real-time robust background subtraction and shadow detection"
    (ICCV Frame-Rate Workshop). For each pixel i, from background plates:

    * ``E`` (H, W, 3): the expected colour (mean), ``s`` (H, W, 3) its standard deviation per
      channel (floored at ``s_min`` so one plate, or a saturated pixel, still works);
    * for an image colour I, the brightness distortion ``alpha`` (the scale of E closest to I
      in the s-weighted norm) and the chromaticity distortion ``CD`` (the distance to that
      line)::

          alpha = sum_c(I_c E_c / s_c^2) / sum_c((E_c / s_c)^2)
          CD    = sqrt(sum_c(((I_c - alpha E_c) / s_c)^2))

    * ``a`` (H, W): RMS of ``alpha - 1`` and ``b`` (H, W): RMS of ``CD`` over the plates,
      floored at ``a_min`` / ``b_min`` (with a single plate both are 0 and the floors are the
      model: a relative brightness noise of ``a_min`` and a chromatic noise of ``b_min``
      standard deviations);
    * normalised ``alpha_hat = (alpha - 1) / a`` and ``CD_hat = CD / b``, classified as::

          foreground  if CD_hat > tau_CD or alpha_hat < tau_alpha_lo
          background  elif tau_alpha2 < alpha_hat < tau_alpha1
          shadow      elif alpha_hat < 0
          highlight   otherwise

    (``tau_alpha2 < 0 < tau_alpha1``; ``tau_alpha_lo`` < ``tau_alpha2`` stops very dark pixels,
    e.g. black clothes, passing as shadows). The paper picks thresholds from a detection rate
    on the training data; here they are fixed defaults in the same normalised units.

    Build it with :meth:`fit`.
    """

    E: np.ndarray
    s: np.ndarray
    a: np.ndarray
    b: np.ndarray
    tau_CD: float = 10.0
    tau_alpha1: float = 10.0
    tau_alpha2: float = -10.0
    tau_alpha_lo: float = -60.0

    @classmethod
    def fit(cls, plates, s_min: float = 2.0 / 255, a_min: float = 0.01, b_min: float = 1.0,
            **thresholds) -> "BackgroundModel":
        """Fit the model to one or more background plates.

        Parameters
        ----------
        plates : (H, W, 3) array or sequence of them / (N, H, W, 3) array
            Background images (colour, any bit depth).
        s_min, a_min, b_min : float
            Floors of the per-channel standard deviation ([0, 1] units), of ``a`` and ``b``.
        **thresholds
            ``tau_CD``, ``tau_alpha1``, ``tau_alpha2``, ``tau_alpha_lo``.
        """
        P = np.asarray(plates)
        if P.ndim == 3:
            P = P[None]
        if P.ndim != 4 or P.shape[3] < 3:
            raise SilhouetteError(f"background plates must be colour images, got shape {P.shape}")
        P = to_float(P[..., :3])
        E = P.mean(axis=0)
        s = np.maximum(P.std(axis=0), s_min)
        alpha, cd = _distortions(P, E, s)
        a = np.maximum(np.sqrt(np.mean((alpha - 1) ** 2, axis=0)), a_min)
        b = np.maximum(np.sqrt(np.mean(cd ** 2, axis=0)), b_min)
        return cls(E=E, s=s, a=a.astype(np.float32), b=b.astype(np.float32), **thresholds)

    @property
    def shape(self):
        return self.E.shape[:2]

    def distortions(self, image):
        """Normalised brightness and chromaticity distortions ``(alpha_hat, CD_hat)``, (H, W) each."""
        I = to_float(np.asarray(image)[..., :3])
        alpha, cd = _distortions(I, self.E, self.s)
        return (alpha - 1) / self.a, cd / self.b

    def classify(self, image, camera=None, frame=None) -> np.ndarray:
        """Per-pixel class (H, W) uint8: FOREGROUND 0, BACKGROUND 1, SHADOW 2, HIGHLIGHT 3."""
        image = np.asarray(image)
        if image.shape[:2] != self.shape or image.ndim != 3:
            raise SilhouetteError(f"{_where(camera, frame)}image of shape {image.shape} does not match "
                                  f"the {self.shape[1]}x{self.shape[0]} background model")
        ah, ch = self.distortions(image)
        out = np.full(ah.shape, HIGHLIGHT, dtype=np.uint8)
        out[ah < 0] = SHADOW
        out[(ah > self.tau_alpha2) & (ah < self.tau_alpha1)] = BACKGROUND
        out[(ch > self.tau_CD) | (ah < self.tau_alpha_lo)] = FOREGROUND
        return out


def _distortions(I, E, s):
    w = E / (s * s)
    num = np.sum(I * w, axis=-1)
    den = np.sum(E * w, axis=-1)
    alpha = num / np.maximum(den, 1e-12)
    r = (I - alpha[..., None] * E) / s
    return alpha, np.sqrt(np.sum(r * r, axis=-1))


def subtract_background(image, model: BackgroundModel, camera=None, frame=None) -> np.ndarray:
    """Foreground mask (H, W) bool: pixels that are neither background, shadow nor highlight."""
    return model.classify(image, camera, frame) == FOREGROUND


def median_plate(frames, camera=None) -> np.ndarray:
    """A background plate estimated from the footage itself: the per-pixel temporal median.

    Works when each pixel shows the background in more than half the frames (a moving
    subject); a subject standing still stays in the plate.

    Parameters
    ----------
    frames : sequence of (H, W[, C]) arrays or (T, H, W[, C]) array

    Returns
    -------
    (H, W[, C]) array of the frames' dtype
    """
    seq = list(frames) if not isinstance(frames, np.ndarray) else frames
    if len(seq) == 0:
        raise SilhouetteError(f"{_where(camera)}no frames to estimate a background plate from")
    shapes = {np.asarray(f).shape for f in seq}
    if len(shapes) != 1:
        raise SilhouetteError(f"{_where(camera)}frames differ in size: {sorted(shapes)}")
    stack = np.asarray(seq) if not isinstance(seq, np.ndarray) else seq
    dtype = stack.dtype
    out = np.empty(stack.shape[1:], dtype=np.float64)
    step = max(1, (1 << 24) // max(1, stack[0].size // stack.shape[1] * len(stack)))
    for r0 in range(0, stack.shape[1], step):                 # row blocks bound the memory
        out[r0:r0 + step] = np.median(stack[:, r0:r0 + step], axis=0)
    if np.issubdtype(dtype, np.integer):
        return np.rint(out).astype(dtype)
    return out.astype(dtype)


def clean_mask(mask, min_blob_area: int = 0, max_hole_area: int = 0, open_radius: int = 0,
               close_radius: int = 0, keep_largest: bool = False) -> np.ndarray:
    """Morphological clean-up of a silhouette: drop specks, fill small holes.

    Order: optional opening (radius ``open_radius``, elliptical), optional closing, then
    removal of foreground components (8-connected) smaller than ``min_blob_area`` pixels, then
    filling of background components (4-connected, the complement's connectivity) of at most
    ``max_hole_area`` pixels that do not touch the image border.

    Parameters
    ----------
    mask : (H, W) bool
    min_blob_area, max_hole_area : int
        Areas in pixels (0 disables).
    open_radius, close_radius : int
        Structuring-element radii in pixels (0 disables).
    keep_largest : bool
        Keep only the largest foreground component (one performer).

    Returns
    -------
    (H, W) bool
    """
    import cv2

    m = np.asarray(mask).astype(bool)
    if m.ndim != 2:
        raise SilhouetteError(f"mask must be 2-D, got shape {m.shape}")
    u = m.astype(np.uint8)
    if open_radius > 0:
        k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * open_radius + 1,) * 2)
        u = cv2.morphologyEx(u, cv2.MORPH_OPEN, k)
    if close_radius > 0:
        k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * close_radius + 1,) * 2)
        u = cv2.morphologyEx(u, cv2.MORPH_CLOSE, k, borderType=cv2.BORDER_REPLICATE)
    if not (min_blob_area > 0 or keep_largest or max_hole_area > 0):
        return u.astype(bool)
    # The components are labelled over the foreground's box grown by a pixel, not the whole
    # image; the result is the same. Every foreground component lies in the box. A background
    # component that reaches the box's edge reaches the background outside the box (the
    # ring of padding is all background), and each piece of that outside region touches the
    # image border, so it is not a hole either way; one that does not reach the edge is the
    # same component, of the same area, in the whole image. A subject filling a quarter of a
    # 1024x768 frame: 2.0 against 8.9 ms a mask (ad hoc, medians of 20).
    box = mask_bounds(u)
    if box is None:
        return u.astype(bool)
    H, W = u.shape
    x0, y0, x1, y1 = max(box[0] - 1, 0), max(box[1] - 1, 0), min(box[2] + 1, W), min(box[3] + 1, H)
    out = np.zeros((H, W), bool)
    out[y0:y1, x0:x1] = _clean_components(np.ascontiguousarray(u[y0:y1, x0:x1]), min_blob_area,
                                          max_hole_area, keep_largest)
    return out


def _clean_components(u, min_blob_area, max_hole_area, keep_largest) -> np.ndarray:
    """The component steps of :func:`clean_mask` on the 0/1 uint8 image ``u``, its border
    taken as the image border; (h, w) bool."""
    import cv2

    if min_blob_area > 0 or keep_largest:
        n, lab, st, _ = cv2.connectedComponentsWithStats(u, connectivity=8)
        area = st[:, cv2.CC_STAT_AREA]
        keep = area >= min_blob_area
        keep[0] = False
        if keep_largest and n > 1:
            keep[:] = False
            keep[1 + np.argmax(area[1:])] = True
        if not keep[1:].all():        # (all kept: the labelled pixels are u itself)
            u = keep[lab].astype(np.uint8)
    if max_hole_area > 0:
        n, lab, st, _ = cv2.connectedComponentsWithStats(1 - u, connectivity=4)
        H, W = u.shape
        x, y, w, h, area = (st[:, i] for i in range(5))
        border = (x == 0) | (y == 0) | (x + w == W) | (y + h == H)
        fill = (area <= max_hole_area) & ~border
        fill[0] = False           # label 0 is the foreground here
        if fill.any():
            u = u | fill[lab].astype(np.uint8)
    return u.astype(bool)


def mask_bounds(mask):
    """The box ``(x0, y0, x1, y1)`` (half-open: columns ``x0:x1``, rows ``y0:y1``) of a 2-D
    mask's nonzero pixels, or None when it has none.

    From the rows and the columns that hold one (``mask.any``): listing every pixel with
    ``np.nonzero`` costs more: 3.1 against 0.1 ms for a subject filling a quarter of a
    1024x768 frame (ad hoc, means of 50)."""
    m = np.asarray(mask)
    rows = np.flatnonzero(m.any(axis=1))
    if len(rows) == 0:
        return None
    cols = np.flatnonzero(m.any(axis=0))
    return int(cols[0]), int(rows[0]), int(cols[-1]) + 1, int(rows[-1]) + 1


def contour_pixels(mask) -> np.ndarray:
    """The contour of a silhouette: mask pixels with a background 8-neighbour,
    ``mask & ~erode(mask, 3x3)``. The image border is not a contour (outside the image the
    silhouette is unknown, taken to continue)."""
    import cv2

    u = np.asarray(mask).astype(np.uint8)
    return (u != 0) & (cv2.erode(u, np.ones((3, 3), np.uint8)) == 0)


def distance_to_contour(mask, exact: bool = False, camera=None, frame=None,
                        margin: int | None = None, crop: bool = False):
    """Distance from every pixel to the nearest contour pixel of a silhouette, and which one.

    The silhouette force needs, for a projected contour generator v', the shortest 2D vector
    from v' to the contour of the observed silhouette S_o; this gives it by a lookup at v'.

    Parameters
    ----------
    mask : (H, W) bool
        Observed silhouette.
    exact : bool
        False (default): ``cv2.distanceTransformWithLabels`` (5x5 chamfer, ``DIST_LABEL_PIXEL``)
        picks the nearest contour pixel (exact or within a hair of it), and the distance
        returned is then recomputed exactly to that pixel. True: the exact Euclidean transform
        of ``scipy.ndimage.distance_transform_edt`` (slower).
    margin : int, optional
        Compute the transform only over the contour's bounding box grown by ``margin``
        pixels (the silhouette force looks up vertices projected near the silhouette; a
        subject filling a third of the frame makes this ~3x cheaper). Pixels outside that box
        get the contour pixel found for the nearest pixel of the box, and the exact distance
        to it: an upper bound of the true distance there. None: the whole image.
    crop : bool
        With ``margin``, return only that box: ``(dist, nearest, (x0, y0))``, the box's arrays
        and its origin, for callers that clamp their lookups into it (a full-size result costs
        as much as the transform).

    Returns
    -------
    dist : (H, W) float32
        Euclidean distance (pixels) to ``nearest``; 0 on the contour.
    nearest : (H, W, 2) int32
        ``(x, y)`` pixel coordinates (column, row: the order of :meth:`Camera.project`) of the
        nearest contour pixel (see :func:`contour_pixels`).
    """
    c = contour_pixels(mask)
    if not c.any():
        raise SilhouetteError(f"{_where(camera, frame)}silhouette has no contour (empty or full mask)")
    H, W = c.shape
    if margin is not None:
        bx0, by0, bx1, by1 = mask_bounds(c)
        m = max(0, int(margin))
        x0, x1 = max(0, bx0 - m), min(W, bx1 + m)
        y0, y1 = max(0, by0 - m), min(H, by1 + m)
        if (x1 - x0) * (y1 - y0) < 0.8 * H * W:
            near = _nearest_contour_pixel(c[y0:y1, x0:x1], exact)
            near += np.array([x0, y0], np.int32)          # back in full-image coordinates
            if crop:
                return _offset_distance(near, x0, y0), near, (int(x0), int(y0))
            return full_size_lookup(near, (x0, y0), (H, W))
    nearest = _nearest_contour_pixel(c, exact)
    out = (_offset_distance(nearest), nearest)
    return out + ((0, 0),) if crop else out


def full_size_lookup(nearest, origin, shape):
    """A cropped :func:`distance_to_contour` result ``nearest`` (h, w, 2) whose pixel (0, 0) is
    image pixel ``origin`` ``(x0, y0)``, as the full-size ``(dist, nearest)`` of an image of
    ``shape`` ``(H, W)``: every pixel takes the contour pixel of the nearest pixel of the box
    (edge padding), at its exact distance."""
    (x0, y0), (H, W) = origin, shape
    h, w = nearest.shape[:2]
    full = np.pad(nearest, ((y0, H - y0 - h), (x0, W - x0 - w), (0, 0)), mode="edge")
    return _offset_distance(full), full


def _nearest_contour_pixel(c, exact):
    """(H, W, 2) int32 ``(x, y)`` of the contour pixel (of the non-empty ``c``) nearest each
    pixel."""
    import cv2

    if exact:
        from scipy.ndimage import distance_transform_edt

        _, (iy, ix) = distance_transform_edt(~c, return_indices=True)
        return np.stack([ix, iy], axis=-1).astype(np.int32)
    _, labels = cv2.distanceTransformWithLabels((~c).astype(np.uint8), cv2.DIST_L2, 5,
                                                labelType=cv2.DIST_LABEL_PIXEL)
    ys, xs = np.nonzero(c)
    lut = np.zeros((int(labels.max()) + 1, 2), dtype=np.int32)
    lut[labels[ys, xs]] = np.stack([xs, ys], axis=1)
    return lut[labels]


def _offset_distance(nearest, x0: int = 0, y0: int = 0):
    """Exact distance (H, W) float32 from each pixel (of an image whose pixel (0, 0) is
    ``(x0, y0)``) to its ``nearest`` (H, W, 2) pixel."""
    H, W = nearest.shape[:2]
    dx = (nearest[..., 0] - np.arange(x0, x0 + W, dtype=np.int32)[None, :]).astype(np.float32)
    dy = (nearest[..., 1] - np.arange(y0, y0 + H, dtype=np.int32)[:, None]).astype(np.float32)
    return np.sqrt(dx * dx + dy * dy)        # exact: integer offsets, float32 like the result


def check_mask(mask, camera=None, frame=None, shape=None) -> np.ndarray:
    """Validate a silhouette before anything runs on it; return it as (H, W) bool.

    Raises :class:`SilhouetteError` naming ``camera`` and ``frame`` when the mask is not 2-D,
    its size differs from the camera's image (``camera.width x camera.height``, or ``shape``
    ``(H, W)`` when given), it is empty (the camera sees no subject) or full (no background:
    a wrong threshold or an inverted mask).

    Parameters
    ----------
    mask : (H, W) array
    camera : Camera or str, optional
        A :class:`core.capture.Camera` (its size is checked) or just a name.
    frame : int or str, optional
    shape : (H, W), optional
        Expected size (e.g. the image's) when ``camera`` carries none.
    """
    m = np.asarray(mask)
    where = _where(camera, frame) or "mask: "
    if m.ndim != 2:
        raise SilhouetteError(f"{where}mask must be 2-D (H, W), got shape {m.shape}")
    if shape is None and hasattr(camera, "width"):
        shape = (camera.height, camera.width)
    if shape is not None and tuple(m.shape) != tuple(shape[:2]):
        raise SilhouetteError(f"{where}mask is {m.shape[1]}x{m.shape[0]} but the image is "
                              f"{shape[1]}x{shape[0]}")
    m = m.astype(bool)
    if not m.any():
        raise SilhouetteError(f"{where}mask is empty (no subject pixels)")
    if m.all():
        raise SilhouetteError(f"{where}mask is full (no background pixels): wrong threshold or inverted?")
    return m
