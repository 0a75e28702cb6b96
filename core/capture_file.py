"""A capture: a calibrated rig plus its footage, described by ``capture.json``.

``capture.json`` sits in the capture folder; relative paths in it are relative to that folder::

    {
      "calibration": "calibration.yaml",          # any format core.calibration detects
      "images": "images/{camera}/{frame:04d}.png", # or "videos/{camera}.mp4", or {"cam0": ...}
      "masks": "masks/{camera}/{frame:04d}.png",   # optional
      "backgrounds": "plates/{camera}.png",        # optional background plates
      "camera_offset": 0,                          # optional, added to integer camera names
      "mask_camera_offset": 0,                     # optional, for masks/backgrounds numbered
      "background_camera_offset": 0,               #   differently (default: camera_offset)
      "frames": [0, 9],                            # optional inclusive range; else from images
      "fps": 24,                                   # optional
      "ground_truth": "ground_truth.npz"           # optional, synthetic captures only
    }

The same fields can be given on the command line instead (``--calibration``, ``--images``,
``--masks``, ...), see :func:`capture_from_args`.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

from .capture import Rig
from .frames import FootageError, FrameSource

__all__ = ["Capture", "CaptureError", "load_capture", "parse_frame_range"]

CAPTURE_FILE = "capture.json"


class CaptureError(ValueError):
    """A capture description that is missing, malformed or inconsistent."""


def parse_frame_range(text) -> tuple[int, int]:
    """``"A-B"``, ``"A:B"``, ``"A"`` or ``[A, B]`` to an inclusive ``(A, B)``.

    Examples
    --------
    >>> parse_frame_range("3-7")
    (3, 7)
    """
    if isinstance(text, (list, tuple)):
        if len(text) != 2:
            raise CaptureError(f"frame range {text!r}: expected [first, last]")
        a, b = text
    else:
        s = str(text).strip()
        for sep in ("..", ":", "-"):
            if sep in s[1:]:
                i = s.index(sep, 1)
                a, b = s[:i], s[i + len(sep):]
                break
        else:
            a = b = s
    try:
        a, b = int(a), int(b)
    except (TypeError, ValueError):
        raise CaptureError(f"frame range {text!r}: expected A-B with integers A <= B") from None
    if b < a:
        raise CaptureError(f"frame range {text!r}: last frame {b} is before first frame {a}")
    return a, b


@dataclass
class Capture:
    """A calibrated rig and where its frames come from.

    Attributes
    ----------
    rig : Rig
    images : FrameSource
    masks, backgrounds : FrameSource or None
    frame_range : (int, int) or None
        Inclusive; None for a single instant (stills).
    fps : float
    root : Path
        The capture folder.
    ground_truth : Path or None
    """

    rig: Rig
    images: FrameSource
    masks: FrameSource | None = None
    backgrounds: FrameSource | None = None
    frame_range: tuple[int, int] | None = None
    fps: float = 25.0
    root: Path = field(default_factory=Path)
    ground_truth: Path | None = None
    name: str = "capture"

    def __post_init__(self):
        if self.frame_range is None:
            self.frame_range = self._discover_range()

    def _discover_range(self):
        frames = None
        for cam in self.rig:
            try:
                f = self.images.frames(cam.name)
            except FootageError:
                continue
            if f:
                frames = (min(f), max(f)) if frames is None else (min(frames[0], min(f)),
                                                                 max(frames[1], max(f)))
        return frames

    @property
    def frame_numbers(self) -> list[int]:
        if self.frame_range is None:
            return [0]
        return list(range(self.frame_range[0], self.frame_range[1] + 1))

    def frame_key(self, frame: int):
        """The frame argument for FrameSource reads (None for a single-instant capture)."""
        return None if self.frame_range is None else int(frame)

    def check(self) -> list[str]:
        """Validate the footage against the rig; return warnings, raise CaptureError on errors.

        Every camera must have footage; a camera missing some frames is a warning (the tracker
        skips it on those frames).
        """
        warnings = []
        missing = []
        for cam in self.rig:
            try:
                kind = self.images.kind_of(cam.name)
            except FootageError as e:
                missing.append(str(e))
                continue
            if kind == "images" and self.frame_range is not None:
                have = set(self.images.frames(cam.name))
                lost = [f for f in self.frame_numbers if f not in have]
                if lost:
                    warnings.append(f"camera {cam.name!r}: {len(lost)} of {len(self.frame_numbers)}"
                                    f" frames missing (first: {lost[0]})")
        if missing:
            raise CaptureError("; ".join(missing))
        return warnings


def _load_rig(path: Path) -> Rig:
    from .calibration import load_rig

    return load_rig(path)


def load_capture(path) -> Capture:
    """Read a capture folder (or its ``capture.json``).

    Raises
    ------
    CaptureError
        When the file is missing or malformed; the message names the file and the field.
    """
    p = Path(path)
    cfile = p / CAPTURE_FILE if p.is_dir() else p
    if not cfile.exists():
        raise CaptureError(f"{cfile}: no capture description here (expected {CAPTURE_FILE} "
                           "in the capture folder)")
    try:
        spec = json.loads(cfile.read_text())
    except json.JSONDecodeError as e:
        raise CaptureError(f"{cfile}: line {e.lineno}: not valid JSON ({e.msg})") from None
    if not isinstance(spec, dict):
        raise CaptureError(f"{cfile}: expected a JSON object")
    root = cfile.parent
    known = {"calibration", "images", "masks", "backgrounds", "camera_offset", "frames", "fps",
             "ground_truth", "name", "video_start", "mask_camera_offset",
             "background_camera_offset"}
    unknown = sorted(set(spec) - known)
    if unknown:
        raise CaptureError(f"{cfile}: unknown field(s) {', '.join(unknown)} "
                           f"(known: {', '.join(sorted(known))})")
    for req in ("calibration", "images"):
        if req not in spec:
            raise CaptureError(f"{cfile}: field {req!r} is required")
    return capture_from_args(
        calibration=spec["calibration"], images=spec["images"], masks=spec.get("masks"),
        backgrounds=spec.get("backgrounds"), camera_offset=spec.get("camera_offset", 0),
        mask_camera_offset=spec.get("mask_camera_offset"),
        background_camera_offset=spec.get("background_camera_offset"),
        frames=spec.get("frames"), fps=spec.get("fps", 25.0), root=root,
        ground_truth=spec.get("ground_truth"), name=spec.get("name", root.name),
        video_start=spec.get("video_start", 0), where=str(cfile))


def capture_from_args(calibration, images, masks=None, backgrounds=None, camera_offset=0,
                      frames=None, fps=25.0, root=".", ground_truth=None, name=None,
                      video_start=0, where="command line", mask_camera_offset=None,
                      background_camera_offset=None) -> Capture:
    """Build a :class:`Capture` from explicit fields (the command line's flags).

    ``mask_camera_offset`` and ``background_camera_offset`` default to ``camera_offset``; give
    them when masks are numbered differently from images (dome-lkB: images from 1, masks from 0).
    """
    root = Path(root)
    cal = Path(calibration)
    if not cal.is_absolute():
        cal = root / cal
    if not cal.exists():
        raise CaptureError(f"{where}: calibration {str(cal)!r} does not exist")
    rig = _load_rig(cal)

    def src(pattern, kind, offset):
        if pattern is None:
            return None
        offset = camera_offset if offset is None else offset
        return FrameSource(pattern, root=root, camera_offset=int(offset),
                           video_start=int(video_start), kind=kind)

    cap = Capture(rig=rig, images=src(images, "images", camera_offset),
                  masks=src(masks, "masks", mask_camera_offset),
                  backgrounds=src(backgrounds, "backgrounds", background_camera_offset),
                  frame_range=parse_frame_range(frames) if frames is not None else None,
                  fps=float(fps), root=root,
                  ground_truth=(root / ground_truth) if ground_truth else None,
                  name=name or root.name or "capture")
    return cap
