"""Footage per camera: image sequences given by a path pattern, or one video file per camera.

A pattern is a path with ``{camera}`` and ``{frame}`` fields, each optionally with a Python
format spec: ``images/{camera}/{frame:05d}.png``, ``cam{camera:02d}.mp4``. ``{camera}`` expands
to the camera's name (after ``camera_offset`` is added when the name is an integer), or a
per-camera dict of patterns can be given instead. Matching is by *value*, not text, so
inconsistent zero padding on disk (``lkB_0009.png`` next to ``lkB_00010.png``) is tolerated:
integer fields match any run of digits and are compared as numbers.

A pattern whose file is a video (by extension, or because it has no ``{frame}`` field and the
file is not an image) is read with ``cv2.VideoCapture``; frame numbers are then 0-based video
frame indices plus ``video_start`` (default 0).

Images are returned as numpy arrays as OpenCV reads them (BGR/BGRA, any bit depth), unless
``rgb=True`` is asked for.
"""
from __future__ import annotations

import os
import re
import string
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping

import numpy as np

__all__ = ["FrameSource", "FootageError", "expand_pattern", "VIDEO_EXTENSIONS"]

VIDEO_EXTENSIONS = {".mp4", ".mov", ".avi", ".mkv", ".webm", ".m4v", ".mpg", ".mpeg", ".mxf"}
_INT_SPEC = re.compile(r"^0?\d*d$")


class FootageError(ValueError):
    """Footage that is missing or unreadable; the message names the camera, frame and file."""


def _fields(pattern: str):
    return [(lit, name, spec) for lit, name, spec, _ in string.Formatter().parse(pattern)]


def _is_int_name(name: str) -> bool:
    return re.fullmatch(r"[+-]?\d+", str(name)) is not None


def _camera_value(name: str, offset: int):
    return int(name) + offset if _is_int_name(name) else name


def expand_pattern(pattern: str, camera: str | None = None, frame: int | None = None,
                   camera_offset: int = 0) -> str:
    """Fill a pattern's fields; fields left as None stay as they are.

    Examples
    --------
    >>> expand_pattern("img/{camera}/{frame:04d}.png", "3", 12, camera_offset=1)
    'img/4/0012.png'
    """
    out = []
    for lit, name, spec in _fields(pattern):
        out.append(lit)
        if name is None:
            continue
        if name == "camera" and camera is not None:
            out.append(format(_camera_value(camera, camera_offset), spec or ""))
        elif name == "frame" and frame is not None:
            out.append(format(int(frame), spec or ""))
        elif name in ("camera", "frame"):
            out.append("{" + name + (":" + spec if spec else "") + "}")
        else:
            raise FootageError(f"pattern {pattern!r}: unknown field {{{name}}} "
                               "(only {camera} and {frame} are understood)")
    return "".join(out)


def _regex_for(pattern: str, camera_value) -> re.Pattern:
    """A regex for a pattern's basename (or whole path) where {frame} is a captured integer."""
    parts = []
    for lit, name, spec in _fields(pattern):
        parts.append(re.escape(lit))
        if name == "frame":
            parts.append(r"(?P<frame>[+-]?\d+)")
        elif name == "camera":
            if isinstance(camera_value, int):
                parts.append(r"0*" + re.escape(str(camera_value)) if camera_value >= 0
                             else re.escape(str(camera_value)))
            else:
                parts.append(re.escape(format(camera_value, spec or "")))
    return re.compile("".join(parts) + r"\Z")


@dataclass
class _Resolved:
    kind: str            # "images" | "video" | "still"
    files: dict          # frame -> path (images); {None: path} for video/still


class FrameSource:
    """Per-camera frames from image sequences or videos.

    Parameters
    ----------
    pattern : str or mapping of camera name -> str
        Path pattern with ``{camera}`` / ``{frame}`` fields, or one pattern per camera. Relative
        patterns are taken relative to ``root``.
    root : path, optional
        Base folder for relative patterns.
    camera_offset : int
        Added to integer camera names before they fill ``{camera}`` (dome-lkB numbers its
        cameras from 0 and its images from 1: offset 1).
    video_start : int
        Frame number of a video's first frame.
    kind : str
        What these frames are, for messages ("images", "masks", "backgrounds").

    Examples
    --------
    >>> src = FrameSource("images/lkB_{camera:05d}.png", root="dome-lkB", camera_offset=1)  # doctest: +SKIP
    >>> src.read("0")  # the single still of camera 0  # doctest: +SKIP
    """

    def __init__(self, pattern, root=".", camera_offset: int = 0, video_start: int = 0,
                 kind: str = "images"):
        self.pattern = pattern
        self.root = Path(root)
        self.camera_offset = int(camera_offset)
        self.video_start = int(video_start)
        self.kind = kind
        self._cache: dict[str, _Resolved] = {}
        self._videos: dict[str, object] = {}
        self._lock = threading.Lock()

    # -- resolution ----------------------------------------------------------------------
    def pattern_for(self, camera: str) -> str:
        if isinstance(self.pattern, Mapping):
            if str(camera) not in self.pattern:
                raise FootageError(f"{self.kind}: no pattern given for camera {camera!r}")
            p = self.pattern[str(camera)]
        else:
            p = self.pattern
        p = str(p)
        return p if os.path.isabs(p) else str(self.root / p)

    def _resolve(self, camera: str) -> _Resolved:
        camera = str(camera)
        if camera in self._cache:
            return self._cache[camera]
        pat = self.pattern_for(camera)
        cval = _camera_value(camera, self.camera_offset)
        has_frame = any(name == "frame" for _, name, _ in _fields(pat))
        directory_pat, base_pat = os.path.split(pat)
        if any(n is not None for _, n, _ in _fields(directory_pat)):
            # Fields in directory names: expand the camera, the frame must be in the basename.
            if any(n == "frame" for _, n, _ in _fields(directory_pat)):
                raise FootageError(f"{self.kind} pattern {pat!r}: {{frame}} must be in the file name")
            directory = self._match_directory(directory_pat, cval, camera)
        else:
            directory = directory_pat or "."
        rx = _regex_for(base_pat, cval)
        try:
            names = os.listdir(directory)
        except OSError as e:
            raise FootageError(f"{self.kind} for camera {camera!r}: folder {directory!r} "
                               f"cannot be read ({e.strerror})") from None
        files = {}
        for n in names:
            m = rx.match(n)
            if not m:
                continue
            f = int(m.group("frame")) if has_frame else None
            if f in files:
                raise FootageError(
                    f"{self.kind} for camera {camera!r}: both {files[f]!r} and "
                    f"{os.path.join(directory, n)!r} match frame {f} of pattern {pat!r}")
            files[f] = os.path.join(directory, n)
        if not files:
            raise FootageError(f"{self.kind} for camera {camera!r}: no file in {directory!r} "
                               f"matches {base_pat!r} (pattern {pat!r})")
        if has_frame:
            kind = "images"
        else:
            path = files[None]
            kind = "video" if Path(path).suffix.lower() in VIDEO_EXTENSIONS else "still"
        res = _Resolved(kind, files)
        self._cache[camera] = res
        return res

    def _match_directory(self, directory_pat: str, cval, camera: str) -> str:
        # Walk component by component so padded and unpadded folder names both match.
        parts = Path(directory_pat).parts
        cur = parts[0] if os.path.isabs(directory_pat) else "."
        start = 1 if os.path.isabs(directory_pat) else 0
        for comp in parts[start:]:
            if not any(n is not None for _, n, _ in _fields(comp)):
                cur = os.path.join(cur, comp)
                continue
            rx = _regex_for(comp, cval)
            try:
                hits = sorted(n for n in os.listdir(cur) if rx.match(n))
            except OSError as e:
                raise FootageError(f"{self.kind} for camera {camera!r}: folder {cur!r} cannot "
                                   f"be read ({e.strerror})") from None
            if len(hits) != 1:
                what = "no folder" if not hits else f"{len(hits)} folders ({', '.join(hits)})"
                raise FootageError(f"{self.kind} for camera {camera!r}: {what} in {cur!r} "
                                   f"match {comp!r}")
            cur = os.path.join(cur, hits[0])
        return cur

    # -- queries -------------------------------------------------------------------------
    def kind_of(self, camera: str) -> str:
        """``'images'``, ``'video'`` or ``'still'`` (one image for every frame)."""
        return self._resolve(camera).kind

    def frames(self, camera: str) -> list[int]:
        """Frame numbers available for ``camera`` (sorted). A still has none of its own."""
        r = self._resolve(camera)
        if r.kind == "images":
            return sorted(r.files)
        if r.kind == "video":
            n = self._video_length(camera)
            return list(range(self.video_start, self.video_start + n))
        return []

    def path(self, camera: str, frame: int | None = None) -> str:
        """The file holding ``camera``'s ``frame`` (the video or still itself when not a sequence)."""
        r = self._resolve(camera)
        if r.kind != "images":
            return r.files[None]
        if frame is None:
            raise FootageError(f"{self.kind} for camera {camera!r}: a frame number is needed")
        if int(frame) not in r.files:
            have = sorted(r.files)
            raise FootageError(f"{self.kind} for camera {camera!r}: frame {frame} is missing "
                               f"(pattern {self.pattern_for(camera)!r}; frames found "
                               f"{have[0]}..{have[-1]}, {len(have)} in all)")
        return r.files[int(frame)]

    def has(self, camera: str, frame: int | None) -> bool:
        try:
            r = self._resolve(camera)
        except FootageError:
            return False
        if r.kind == "images":
            return frame is not None and int(frame) in r.files
        if r.kind == "video":
            return frame is not None and int(frame) in self.frames(camera)
        return True

    def read(self, camera: str, frame: int | None = None, rgb: bool = False,
             flags: int | None = None) -> np.ndarray:
        """Read one frame of one camera.

        Returns
        -------
        ndarray
            (H, W) or (H, W, C) as decoded (BGR order unless ``rgb``), dtype as stored.
        """
        import cv2

        r = self._resolve(camera)
        if r.kind == "video":
            img = self._read_video(camera, int(frame) if frame is not None else self.video_start)
        else:
            p = self.path(camera, frame)
            img = cv2.imread(p, cv2.IMREAD_UNCHANGED if flags is None else flags)
            if img is None:
                raise FootageError(f"{self.kind} for camera {camera!r}, frame {frame}: "
                                   f"{p!r} is not a readable image")
        if rgb and img.ndim == 3 and img.shape[2] in (3, 4):
            img = _bgr_to_rgb(img)
        return img

    # -- video ---------------------------------------------------------------------------
    def _capture(self, camera: str):
        import cv2

        if camera not in self._videos:
            p = self._resolve(camera).files[None]
            cap = cv2.VideoCapture(p)
            if not cap.isOpened():
                raise FootageError(f"{self.kind} for camera {camera!r}: video {p!r} cannot be opened")
            self._videos[camera] = cap
        return self._videos[camera]

    def _video_length(self, camera: str) -> int:
        import cv2

        with self._lock:
            return int(self._capture(camera).get(cv2.CAP_PROP_FRAME_COUNT))

    def _read_video(self, camera: str, frame: int) -> np.ndarray:
        import cv2

        idx = frame - self.video_start
        with self._lock:
            cap = self._capture(camera)
            n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
            if not 0 <= idx < n:
                raise FootageError(f"{self.kind} for camera {camera!r}: frame {frame} is outside "
                                   f"the video ({n} frames from {self.video_start}): "
                                   f"{self._resolve(camera).files[None]!r}")
            if int(cap.get(cv2.CAP_PROP_POS_FRAMES)) != idx:
                cap.set(cv2.CAP_PROP_POS_FRAMES, idx)
            ok, img = cap.read()
        if not ok or img is None:
            raise FootageError(f"{self.kind} for camera {camera!r}: frame {frame} of "
                               f"{self._resolve(camera).files[None]!r} cannot be decoded")
        return img

    def close(self):
        for cap in self._videos.values():
            cap.release()
        self._videos.clear()

    def __del__(self):
        try:
            self.close()
        except Exception:
            pass


def _bgr_to_rgb(img: np.ndarray) -> np.ndarray:
    """BGR(A) (H, W, 3 or 4) to RGB(A), C-contiguous. OpenCV swaps the channels of 8- and
    16-bit and float32 images (0.07 ms at 1024x768 against 2 ms for numpy's gather over the
    last axis, which also leaves the channels planar: every later copy of the image then
    costs several times as much); other dtypes are gathered and made contiguous."""
    import cv2

    if img.dtype in (np.uint8, np.uint16, np.float32):
        code = cv2.COLOR_BGR2RGB if img.shape[2] == 3 else cv2.COLOR_BGRA2RGBA
        return cv2.cvtColor(np.ascontiguousarray(img), code)
    return np.ascontiguousarray(img[..., [2, 1, 0, 3][: img.shape[2]]])
