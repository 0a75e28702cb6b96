"""From a capture on disk to the in-memory observations of one frame (:class:`core.forces.Frame`).

This is the only place where the solver's inputs are read from files; the tracker itself is
handed frames. Per camera and frame it reads the image, obtains the silhouette by the method
chosen for the capture, validates it, and drops that camera for that frame with a warning when
its image is missing or its silhouette is empty (the paper's C_v simply loses that camera).

Silhouette methods (:class:`SilhouetteSettings.method`):

``"masks"``
    The capture's mask images (any bit depth, or alpha), thresholded.
``"chroma"``
    Green- or blue-screen keying of the image (:func:`core.silhouettes.chroma_key`).
``"background"``
    Statistical background subtraction against the capture's background plates, after
    Horprasert et al. (:class:`core.silhouettes.BackgroundModel`).
``"median"``
    The same, against a plate estimated from the footage by a temporal median.
``"auto"``
    ``masks`` when the capture has masks, else ``background`` when it has plates, else fails.

Every method is followed by the morphological clean-up (:func:`core.silhouettes.clean_mask`).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .capture_file import Capture
from .forces import Frame, View
from .frames import FootageError
from .silhouettes import (BackgroundModel, SilhouetteError, chroma_key, check_mask, clean_mask,
                          mask_from_image, median_plate, subtract_background, to_float)

__all__ = ["SilhouetteSettings", "ObservationError", "FrameLoader", "silhouette_method"]


class ObservationError(ValueError):
    """A frame that cannot be observed at all (no camera left), or no way to get silhouettes."""


@dataclass
class SilhouetteSettings:
    """How silhouettes are obtained and cleaned (see the module docstring)."""

    method: str = "auto"
    threshold: float = 0.5          # masks: fraction of the full range
    key: str = "green"              # chroma: "green" or "blue"
    key_threshold: float = 0.02     # chroma: key-channel excess counting as screen
    min_blob_fraction: float = 2e-4  # clean-up: specks smaller than this fraction of the image go
    max_hole_fraction: float = 1e-4  # clean-up: holes up to this fraction of the image are filled
    median_frames: int = 15          # median: frames sampled evenly over the range


def silhouette_method(capture: Capture, settings: SilhouetteSettings) -> str:
    """The method ``settings`` resolves to for ``capture``; raise when none is possible."""
    m = settings.method
    if m == "auto":
        if capture.masks is not None:
            return "masks"
        if capture.backgrounds is not None:
            return "background"
        raise ObservationError(
            f"capture {capture.name!r} ({capture.root}) has no masks and no background plates: "
            "choose a silhouette method (chroma for a green or blue screen, or median to "
            "estimate a background plate from the footage)")
    if m == "masks" and capture.masks is None:
        raise ObservationError(f"capture {capture.name!r}: silhouette method 'masks' but the "
                               "capture gives no masks pattern")
    if m == "background" and capture.backgrounds is None:
        raise ObservationError(f"capture {capture.name!r}: silhouette method 'background' but "
                               "the capture gives no background plates")
    if m not in ("masks", "chroma", "background", "median"):
        raise ObservationError(f"unknown silhouette method {m!r} "
                               "(masks, chroma, background, median or auto)")
    return m


class FrameLoader:
    """Reads frames of a capture as :class:`core.forces.Frame` objects.

    Parameters
    ----------
    capture : Capture
    settings : SilhouetteSettings, optional
    warn : callable, optional
        Called with a message for every camera dropped from a frame (default: collected in
        :attr:`warnings`).

    Examples
    --------
    >>> loader = FrameLoader(load_capture("samples/sample"))  # doctest: +SKIP
    >>> frame = loader.frame(0)                                # doctest: +SKIP
    """

    def __init__(self, capture: Capture, settings: SilhouetteSettings | None = None, warn=None):
        self.capture = capture
        self.settings = settings or SilhouetteSettings()
        self.method = silhouette_method(capture, self.settings)
        self.warnings: list[str] = []
        self._warn = warn
        self._models: dict[str, BackgroundModel] = {}

    def _warning(self, msg: str):
        self.warnings.append(msg)
        if self._warn is not None:
            self._warn(msg)

    def _background_model(self, cam) -> BackgroundModel:
        if cam.name not in self._models:
            cap = self.capture
            if self.method == "background":
                plate = cap.backgrounds.read(cam.name, None if cap.backgrounds.kind_of(cam.name) != "images"
                                             else cap.backgrounds.frames(cam.name)[0], rgb=True)
                plates = [plate]
            else:
                nums = cap.frame_numbers
                pick = np.unique(np.linspace(0, len(nums) - 1, min(len(nums), self.settings.median_frames))
                                 .round().astype(int))
                stack = [cap.images.read(cam.name, cap.frame_key(nums[i]), rgb=True) for i in pick
                         if cap.images.has(cam.name, cap.frame_key(nums[i]))]
                if not stack:
                    raise ObservationError(f"camera {cam.name!r}: no frames to estimate a median plate from")
                plates = [median_plate(stack, camera=cam.name)]
            self._models[cam.name] = BackgroundModel.fit([to_float(p[..., :3]) for p in plates])
        return self._models[cam.name]

    def silhouette(self, cam, frame: int, image_rgb: np.ndarray) -> np.ndarray:
        """The cleaned silhouette of camera ``cam`` at ``frame`` (raises SilhouetteError/FootageError)."""
        cap, s = self.capture, self.settings
        key = cap.frame_key(frame)
        if self.method == "masks":
            raw = cap.masks.read(cam.name, key)
            m = mask_from_image(raw, s.threshold, camera=cam.name, frame=frame)
        elif self.method == "chroma":
            m = chroma_key(image_rgb, s.key, s.key_threshold, order="rgb", camera=cam.name, frame=frame)
        else:
            m = subtract_background(to_float(image_rgb[..., :3]), self._background_model(cam),
                                    camera=cam.name, frame=frame)
        area = cam.width * cam.height
        m = clean_mask(m, int(s.min_blob_fraction * area), int(s.max_hole_fraction * area))
        return check_mask(m, cam, frame)

    def frame(self, number: int) -> Frame:
        """All usable views of frame ``number``.

        Raises
        ------
        ObservationError
            When no camera is left for this frame.
        """
        cap = self.capture
        views = []
        for cam in cap.rig:
            key = cap.frame_key(number)
            try:
                if not cap.images.has(cam.name, key):
                    raise FootageError(f"images for camera {cam.name!r}: frame {number} is missing")
                img = cap.images.read(cam.name, key, rgb=True)
                if img.shape[:2] != (cam.height, cam.width):
                    raise FootageError(
                        f"images for camera {cam.name!r}, frame {number}: "
                        f"{cap.images.path(cam.name, key)!r} is {img.shape[1]}x{img.shape[0]} but "
                        f"the calibration says {cam.width}x{cam.height}")
                rgb = to_float(img[..., :3] if img.ndim == 3 else img)
                mask = self.silhouette(cam, number, img)
            except (FootageError, SilhouetteError) as e:
                self._warning(f"frame {number}: camera {cam.name!r} skipped: {e}")
                continue
            views.append(View(cam, rgb, mask))
        if not views:
            raise ObservationError(f"frame {number}: no camera has both an image and a "
                                   f"non-empty silhouette ({cap.name!r}, {cap.root})")
        return Frame(int(number), views)
