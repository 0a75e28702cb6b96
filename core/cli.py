"""The tracker's command line, with no Blender: ``python -m core track ...`` (and ``./emc track``).

Usage (run from the repository root, where ``core`` is a top-level package)::

    python -m core track --calibration PATH --images PATTERN [--masks PATTERN]
        [--camera-offset N] [--mask-camera-offset N] --frames A-B --out track.npz
        [--vertices N] [--init MESH] [--silhouettes auto|masks|chroma|background|median]
        [--max-iterations N] [--initial-iterations N] [--hull-resolution N]
        [--bounds X0 Y0 Z0 X1 Y1 Z1] [--weights alpha=0.2,beta=0.15,...] [--no-resume] [--restart-if-changed]
    python -m core track --capture DIR [--frames A-B] --out track.npz ...

``--capture DIR`` (a folder holding ``capture.json``, or the file itself) replaces the
calibration and footage flags. With ``--calibration``/``--images`` the patterns and the
calibration path are relative to the current directory. ``--frames`` defaults to the capture's
whole range.

Output: ``track.npz`` (:mod:`core.track_io`), ``<stem>.diagnostics.json`` beside it, and a
checkpoint folder ``<stem>.checkpoint/`` written after every frame. A rerun with the same
parameters resumes after the last finished frame (``--no-resume`` starts over; a checkpoint of
other parameters is an error, or discarded with ``--restart-if-changed``); once every frame is
done the checkpoint is kept, so a rerun finishes at once and rewrites the same track.

Progress goes to stderr: one log line per frame (frame, iterations, the smallest silhouette IoU
over the cameras, seconds) and a text bar (frames done / total, seconds per frame, ETA),
redrawn in place on a terminal and printed as a line otherwise. Cameras dropped from a frame
(missing image, empty silhouette) are reported as warnings. The final summary goes to stdout.

Exit codes (:data:`EXIT_CODES`)
-------------------------------
0
    Every requested frame is done.
1
    Bad input, found before tracking starts: a missing or malformed file, a frame range beyond
    the footage, no way to obtain silhouettes, a checkpoint of other parameters. The message
    names the file, camera or frame.
2
    Command-line usage error (argparse's message).
3
    Tracking failed midway (a frame that cannot be observed, a visual hull that fails, a
    diverging deformation, an internal error). The frames done are kept in the track file and
    the checkpoint; the message says how to resume.
130 / 143
    Interrupted by Ctrl-C (SIGINT) / terminated (SIGTERM). The checkpoint is kept (and the frames
    done are written to the track file); the message says how to resume.

The pieces (:func:`add_input_arguments`, :func:`add_tracking_arguments`,
:func:`settings_from_args`, :func:`check_frames`, :func:`track_capture`, :func:`guarded`) are
shared with the Blender command's ``track`` verb (``addon/cli.py``), so both behave alike.
"""
from __future__ import annotations

import argparse
import dataclasses
import math
import os
import signal
import sys
import time
import traceback
from dataclasses import fields
from pathlib import Path

import numpy as np

__all__ = ["EXIT_OK", "EXIT_BAD_INPUT", "EXIT_USAGE", "EXIT_FAILED", "EXIT_INTERRUPTED",
           "EXIT_TERMINATED", "InputError", "TrackingFailed", "Interrupted", "ProgressBar",
           "parse_weights", "parse_setting", "apply_settings", "add_input_arguments", "add_tracking_arguments",
           "settings_from_args", "capture_from_namespace", "resolve_frames", "check_frames",
           "read_template", "track_capture", "guarded", "build_parser", "main"]

EXIT_OK = 0
EXIT_BAD_INPUT = 1
EXIT_USAGE = 2
EXIT_FAILED = 3
EXIT_INTERRUPTED = 130
EXIT_TERMINATED = 143

SILHOUETTE_METHODS = ("auto", "masks", "chroma", "background", "median")


class InputError(ValueError):
    """Bad input found before tracking starts (exit code 1)."""


class TrackingFailed(RuntimeError):
    """Tracking stopped midway (exit code 3); the message says what is kept and how to resume."""


class Interrupted(KeyboardInterrupt):
    """SIGTERM, turned into an exception so the checkpoint message can be printed (exit 143)."""


# --------------------------------------------------------------------------- progress display

def _hms(seconds: float) -> str:
    if seconds is None or not math.isfinite(seconds):
        return "--:--"
    s = int(round(seconds))
    h, s = divmod(s, 3600)
    m, s = divmod(s, 60)
    return f"{h}:{m:02d}:{s:02d}" if h else f"{m:02d}:{s:02d}"


class ProgressBar:
    """A text progress bar on a stream, updated once per frame (no tqdm).

    Parameters
    ----------
    total : int
        Frames to do in this run (frames already done by a resumed run count as done).
    stream : file, optional
        Default ``sys.stderr``.
    width : int
        Characters of the bar itself.
    tty : bool, optional
        Redraw in place with ``\\r`` (default: whether ``stream`` is a terminal). Otherwise each
        update is printed as its own line, so logs stay readable.

    Notes
    -----
    Seconds per frame are measured over the frames finished *in this run* (wall time since
    :meth:`start` over their count), so a resumed run's estimate is not skewed by the frames it
    skipped; the ETA is that times the frames left.
    """

    def __init__(self, total: int, stream=None, width: int = 30, tty: bool | None = None):
        self.total = int(total)
        self.stream = stream if stream is not None else sys.stderr
        self.width = int(width)
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)()) if tty is None else tty
        self.done = 0
        self.new = 0
        self.t0 = time.monotonic()
        self._shown = False

    def start(self, done: int = 0):
        """Begin timing with ``done`` frames already finished (by an earlier run)."""
        self.done = self.base = int(done)
        self.new = 0
        self.t0 = time.monotonic()

    @property
    def seconds_per_frame(self) -> float | None:
        return (time.monotonic() - self.t0) / self.new if self.new else None

    def line(self) -> str:
        """The bar as text: ``[######......] 3/10 frames  12.3 s/frame  ETA 01:26``."""
        frac = self.done / self.total if self.total else 1.0
        n = int(round(frac * self.width))
        spf = self.seconds_per_frame
        eta = spf * (self.total - self.done) if spf is not None else None
        s = f"[{'#' * n}{'.' * (self.width - n)}] {self.done}/{self.total} frames"
        s += f"  {spf:.1f} s/frame" if spf is not None else "  -- s/frame"
        return s + f"  ETA {_hms(eta)}"

    def update(self, done: int):
        """Record ``done`` frames finished in all and redraw."""
        self.new += max(0, int(done) - self.done)
        self.done = int(done)
        self._draw()

    def _draw(self):
        if self.tty:
            self.stream.write("\r" + self.line() + "\x1b[K")
            self._shown = True
        else:
            self.stream.write(self.line() + "\n")
        self.stream.flush()

    def message(self, text: str):
        """Print a line of text above the bar (the bar is redrawn after it on a terminal)."""
        if self.tty and self._shown:
            self.stream.write("\r\x1b[K")
        self.stream.write(text + "\n")
        if self.tty and self._shown:
            self.stream.write(self.line())
        self.stream.flush()

    def close(self):
        if self.tty and self._shown:
            self.stream.write("\n")
            self.stream.flush()
            self._shown = False


def frame_line(result) -> str:
    """One log line for a finished frame (a :class:`core.tracker.FrameResult`)."""
    d = result.diagnostics or {}
    iou = d.get("silhouette_iou") or {}
    vals = [v for v in iou.values() if v is not None]
    worst = min(vals) if vals else float("nan")
    cam = min(iou, key=lambda k: iou[k] if iou[k] is not None else 2.0) if vals else "-"
    stage = " (initial mesh)" if d.get("stage") == "initial" else ""
    conv = "" if d.get("converged", True) else ", not converged"
    return (f"frame {result.frame}{stage}: {d.get('iterations', 0)} iterations{conv}, "
            f"min silhouette IoU {worst:.3f} ({cam}), {d.get('seconds', float('nan')):.1f} s")


# --------------------------------------------------------------------------- arguments

def parse_weights(text: str) -> dict:
    """``"alpha=0.2,beta=0"`` to ``{"alpha": 0.2, "beta": 0.0}`` (names of ForceWeights).

    Raises
    ------
    argparse.ArgumentTypeError
        On an unknown name, a missing ``=`` or a value that is not a number >= 0.
    """
    from .forces import ForceWeights

    known = [f.name for f in fields(ForceWeights)]
    out = {}
    for part in filter(None, (p.strip() for p in str(text).split(","))):
        if "=" not in part:
            raise argparse.ArgumentTypeError(f"{part!r}: expected NAME=VALUE (names: {', '.join(known)})")
        k, v = (s.strip() for s in part.split("=", 1))
        if k not in known:
            raise argparse.ArgumentTypeError(f"unknown force weight {k!r} (names: {', '.join(known)})")
        try:
            x = float(v)
        except ValueError:
            raise argparse.ArgumentTypeError(f"weight {k}={v!r} is not a number") from None
        if not (x >= 0 and math.isfinite(x)):
            raise argparse.ArgumentTypeError(f"weight {k}={v!r} must be a finite number >= 0")
        out[k] = x
    return out


def _setting_fields():
    """``{dotted name: (owner path, field)}`` of every scalar field of TrackerSettings and its
    two IntegratorSettings."""
    from .tracker import TrackerSettings

    s = TrackerSettings()
    out = {}
    for f in fields(s):
        v = getattr(s, f.name)
        if dataclasses.is_dataclass(v):
            if f.name == "weights":
                continue                                  # --weights has them
            for g in fields(v):
                out[f"{f.name}.{g.name}"] = (f.name, g.name, type(getattr(v, g.name)))
        elif isinstance(v, (bool, int, float, str)):
            out[f.name] = (None, f.name, type(v))
    return out


def parse_setting(text: str) -> tuple:
    """``"flow_support=0"`` or ``"integrator.fresh_scale="`` to ``(name, value)``, the value of
    the field's type (booleans: true/false, on/off, yes/no, 1/0).

    Raises
    ------
    argparse.ArgumentTypeError
        On a missing ``=``, an unknown name (the message lists the known ones) or a value
        that is not of the field's type.
    """
    if "=" not in str(text):
        raise argparse.ArgumentTypeError(f"{text!r}: expected NAME=VALUE")
    k, v = (x.strip() for x in str(text).split("=", 1))
    known = _setting_fields()
    if k not in known:
        raise argparse.ArgumentTypeError(f"unknown tracker setting {k!r} (settings: {', '.join(sorted(known))})")
    kind = known[k][2]
    try:
        if kind is bool:
            low = v.lower()
            if low not in ("true", "false", "on", "off", "yes", "no", "1", "0"):
                raise ValueError(v)
            val = low in ("true", "on", "yes", "1")
        elif kind is str:
            val = v
        else:
            val = kind(v)
            if not math.isfinite(val):
                raise ValueError(v)
    except ValueError:
        raise argparse.ArgumentTypeError(f"setting {k}={v!r} is not a valid {kind.__name__}") from None
    # the settings' own checks (warm_start's choices, collision_release's force names, ...)
    from .tracker import TrackerSettings
    owner, name = known[k][0], known[k][1]
    base = TrackerSettings() if owner is None else getattr(TrackerSettings(), owner)
    try:
        dataclasses.replace(base, **{name: val})
    except ValueError as e:
        prefix = "" if owner is None else owner + "."
        raise argparse.ArgumentTypeError(f"setting {prefix}{e}") from None
    return k, val


def _positive_int(text):
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if n <= 0:
        raise argparse.ArgumentTypeError(f"{text!r} must be a positive integer")
    return n


def add_input_arguments(p: argparse.ArgumentParser):
    """``--capture`` or ``--calibration``/``--images``/``--masks`` and the camera offsets."""
    g = p.add_argument_group("input (either --capture, or --calibration and --images)")
    g.add_argument("--capture", metavar="DIR", help="capture folder holding capture.json (or the file)")
    g.add_argument("--calibration", metavar="PATH", help="calibration file (any format core reads)")
    g.add_argument("--images", metavar="PATTERN",
                   help="footage pattern with {camera} and {frame}, e.g. images/{camera}/{frame:04d}.png")
    g.add_argument("--masks", metavar="PATTERN", help="silhouette pattern, like --images")
    g.add_argument("--camera-offset", type=int, default=0, metavar="N",
                   help="added to integer camera names in the patterns")
    g.add_argument("--mask-camera-offset", type=int, default=None, metavar="N",
                   help="camera offset for the masks pattern (default: --camera-offset)")


def add_tracking_arguments(p: argparse.ArgumentParser, default_vertices: int | None = None):
    """The tracker's parameters (shared by ``python -m core track`` and the Blender verb)."""
    g = p.add_argument_group("tracking")
    g.add_argument("--frames", metavar="A-B", help="inclusive frame range (default: the capture's)")
    g.add_argument("--vertices", type=_positive_int, default=default_vertices, metavar="N",
                   help="vertex count of the frame-0 mesh (default: the tracker's, "
                        f"{_default_settings().vertices})")
    g.add_argument("--init", metavar="MESH", help="template mesh (.ply/.obj) fitted at the first "
                                                  "frame instead of the visual hull")
    g.add_argument("--silhouettes", choices=SILHOUETTE_METHODS, default="auto",
                   help="how silhouettes are obtained (auto: masks if given, else background plates)")
    g.add_argument("--max-iterations", type=_positive_int, metavar="N",
                   help="deformation iterations per frame at most")
    g.add_argument("--initial-iterations", type=_positive_int, metavar="N",
                   help="iterations of the frame-0 mesh fit at most")
    g.add_argument("--hull-resolution", type=_positive_int, metavar="N",
                   help="voxels along the frame-0 visual hull's longest side")
    g.add_argument("--bounds", type=float, nargs=6, metavar=("X0", "Y0", "Z0", "X1", "Y1", "Z1"),
                   help="capture volume (world units, the calibration's) that clips the visual "
                        "hulls, e.g. a floor: default found from the silhouettes")
    g.add_argument("--weights", type=parse_weights, default={}, metavar="alpha=..,beta=..",
                   help="force weights (alpha photometric, beta silhouette, gamma smoothness, "
                        "delta drift, epsilon inertia, zeta repulsive); 0 turns a force off")
    g.add_argument("--set", type=parse_setting, action="append", default=[], metavar="NAME=VALUE",
                   help="any other tracker setting (core.tracker.TrackerSettings; integrator.NAME "
                        "and initial_integrator.NAME for the deformation's), e.g. --set "
                        "flow_support=0 --set integrator.fresh_scale= ; repeatable, applied last")
    g.add_argument("--no-resume", action="store_true",
                   help="start over, discarding a checkpoint of an earlier run")
    g.add_argument("--restart-if-changed", action="store_true",
                   help="when the checkpoint was written with other parameters (or another "
                        "tracker version), start over instead of failing")


def _default_settings():
    from .tracker import TrackerSettings

    return TrackerSettings()


def settings_from_args(args):
    """A :class:`core.tracker.TrackerSettings` from parsed tracking arguments."""
    s = _default_settings()
    if getattr(args, "vertices", None):
        s.vertices = int(args.vertices)
    if getattr(args, "max_iterations", None):
        s.integrator = dataclasses.replace(s.integrator, max_iterations=int(args.max_iterations))
    if getattr(args, "initial_iterations", None):
        s.initial_integrator = dataclasses.replace(s.initial_integrator,
                                                   max_iterations=int(args.initial_iterations))
    if getattr(args, "hull_resolution", None):
        s.hull_resolution = int(args.hull_resolution)
    if getattr(args, "bounds", None):
        b = [float(x) for x in args.bounds]
        lo, hi = b[:3], b[3:]
        if not all(h > l for l, h in zip(lo, hi)):
            raise InputError(f"--bounds {' '.join(map(str, b))}: each of X1 Y1 Z1 must exceed "
                             "X0 Y0 Z0")
        s.hull_bounds = [lo, hi]
    if getattr(args, "weights", None):
        s.weights = dataclasses.replace(s.weights, **args.weights)
    return apply_settings(s, getattr(args, "set", None) or [])


def apply_settings(settings, pairs):
    """``settings`` (a TrackerSettings, changed in place and returned) with the ``(name,
    value)`` pairs of :func:`parse_setting` applied in order."""
    known = _setting_fields()
    for name, value in pairs:
        owner, field_name, _ = known[name]
        if owner is None:
            setattr(settings, field_name, value)
        else:
            setattr(settings, owner, dataclasses.replace(getattr(settings, owner), **{field_name: value}))
    return settings


def capture_from_namespace(args):
    """The :class:`core.capture_file.Capture` named by ``--capture`` or the calibration flags.

    Raises
    ------
    InputError, CaptureError, CalibrationError
        A missing file (named in the message) or a malformed description.
    """
    from .capture_file import capture_from_args, load_capture

    if args.capture:
        p = Path(args.capture)
        if not p.exists():
            raise InputError(f"--capture {str(p)!r}: no such file or folder")
        return load_capture(p)
    return capture_from_args(calibration=args.calibration, images=args.images, masks=args.masks,
                             camera_offset=args.camera_offset,
                             mask_camera_offset=args.mask_camera_offset, root=".",
                             name=Path(args.calibration).stem, where="--calibration")


def resolve_frames(capture, text) -> list[int]:
    """The frame numbers of ``--frames`` (default: the capture's whole range)."""
    from .capture_file import parse_frame_range

    if capture.frame_range is None:  # stills: one instant
        if text:
            a, b = parse_frame_range(text)
            if (a, b) != (0, 0):
                raise InputError(f"capture {capture.name!r} ({capture.root}) is a single instant "
                                 f"(one still per camera): --frames {text} must be 0")
        return [0]
    if not text:
        return capture.frame_numbers
    a, b = parse_frame_range(text)
    return list(range(a, b + 1))


def check_frames(capture, frames, method: str) -> None:
    """Check that every frame of ``frames`` has footage (and masks, for ``method == "masks"``)
    in at least one camera, before any tracking.

    Raises
    ------
    InputError
        Naming the first frame that no camera has, and the footage's range.
    """
    key = capture.frame_key
    names = [c.name for c in capture.rig]
    sources = [("images", capture.images)]
    if method == "masks":
        sources.append(("masks", capture.masks))
    for what, src in sources:
        have = np.zeros(len(frames), bool)
        for cam in names:
            have |= np.fromiter((src.has(cam, key(f)) for f in frames), bool, len(frames))
        if not have.all():
            bad = [f for f, h in zip(frames, have) if not h]
            found = sorted({f for cam in names for f in _frames_or_empty(src, cam)})
            span = f"{found[0]}-{found[-1]}" if found else "none"
            raise InputError(
                f"frame {bad[0]} is beyond the footage: no camera has {what} for it "
                f"({len(bad)} of the {len(frames)} requested frames missing; {what} frames "
                f"found: {span}; pattern {src.pattern!r} in {capture.root})")


def _frames_or_empty(src, cam):
    try:
        return src.frames(cam)
    except ValueError:
        return []


def read_template(path):
    """``(V, F)`` of ``--init`` (None when not given)."""
    if not path:
        return None
    from .mesh_io import read_mesh

    if not Path(path).is_file():
        raise InputError(f"--init {str(path)!r}: no such file")
    return read_mesh(path)


# --------------------------------------------------------------------------- running

def _last_checkpoint_frame(ck_dir: Path):
    p = Path(ck_dir) / "state.npz"
    if not p.is_file():
        return None
    try:
        with np.load(p, allow_pickle=False) as z:
            return int(z["frame"]), [int(f) for f in z["frames_done"]], str(z["params_hash"])
    except Exception:
        return None


def salvage_track(out) -> list[int]:
    """Write the frames a checkpoint holds to the track file ``out``; return them.

    Used after an interruption or an unexpected error, so the finished frames are in the track
    file as well as in the checkpoint (``core.tracker.run`` does this itself for TrackError).
    """
    from . import track_io

    ck_dir = track_io.checkpoint_dir(out)
    info = _last_checkpoint_frame(ck_dir)
    if info is None:
        return []
    st = track_io.read_checkpoint(ck_dir, info[2])
    track_io.save_track(out, st.faces, st.load_vertices(), st.frames_done)
    return [int(f) for f in st.frames_done]


class _Loader:
    """``get_frame`` for the tracker: a FrameLoader whose unobservable frames become TrackError."""

    def __init__(self, loader):
        self.loader = loader

    def __call__(self, number):
        from .observations import ObservationError
        from .tracker import TrackError

        try:
            return self.loader.frame(number)
        except ObservationError as e:
            raise TrackError(str(e), int(number)) from e


def prepare(capture, frames, silhouettes: str = "auto", warn=None):
    """Resolve the silhouette method and check the frames; return the FrameLoader.

    Raises
    ------
    ObservationError
        No way to obtain silhouettes (e.g. no masks and no background plates with ``auto``).
    InputError
        A frame beyond the footage.
    """
    from .observations import FrameLoader, SilhouetteSettings

    for w in capture.check():  # raises when a camera has no footage at all
        if warn is not None:
            warn(w)
    loader = FrameLoader(capture, SilhouetteSettings(method=silhouettes), warn=warn)
    check_frames(capture, frames, loader.method)
    return loader


def track_capture(capture, frames, out, settings=None, silhouettes: str = "auto", template=None,
                  resume: bool = True, stream=None, on_frame=None, loader=None,
                  bar: ProgressBar | None = None, restart_if_changed: bool = False) -> dict:
    """Track ``frames`` of ``capture`` into ``out`` with progress on ``stream``.

    Parameters
    ----------
    capture : Capture
    frames : list of int
    out : path
        The track file (``.npz``); diagnostics and checkpoint go beside it.
    settings : TrackerSettings, optional
    silhouettes : str
        :class:`core.observations.SilhouetteSettings` method.
    template : (V, F), optional
    resume : bool
        Resume from a checkpoint of the same parameters (else start over).
    stream : file, optional
        Where progress, per-frame lines and warnings go (default stderr).
    on_frame : callable, optional
        ``on_frame(FrameResult)`` after each frame.
    loader : FrameLoader, optional
        From :func:`prepare` (made here otherwise, its warnings printed above the bar).
    bar : ProgressBar, optional
        The bar to draw (give the one ``loader``'s warnings print through).
    restart_if_changed : bool
        A checkpoint written with other parameters is discarded (the run starts over) instead
        of raising.

    Returns
    -------
    dict
        :func:`core.tracker.run`'s result plus ``"seconds"``.

    Raises
    ------
    TrackingFailed
        Tracking stopped midway (the message says what is kept and how to resume).
    KeyboardInterrupt
        Ctrl-C or SIGTERM (the caller, :func:`guarded`, writes the finished frames).
    ValueError
        Bad input found before tracking (a checkpoint of other parameters, ...).
    """
    from .track_io import CheckpointMismatch, TrackFileError
    from .tracker import TrackError, TrackerSettings, run

    stream = stream if stream is not None else sys.stderr
    settings = settings or TrackerSettings()
    out = Path(out)
    bar = bar if bar is not None else ProgressBar(len(frames), stream)
    bar.total = len(frames)
    if loader is None:
        loader = prepare(capture, frames, silhouettes, warn=lambda m: bar.message(f"warning: {m}"))
    started = []

    def log(msg):
        bar.message(msg)
        if msg.startswith("resuming after frame"):
            bar.start(_done_in_checkpoint(out))

    def progress(done, total, res):
        started.append(res.frame)
        bar.message(frame_line(res))
        bar.update(done)
        if on_frame is not None:
            on_frame(res)

    bar.message(f"tracking {len(frames)} frames ({frames[0]}-{frames[-1]}) of {capture.name!r}: "
                f"{len(capture.rig)} cameras, {settings.vertices} vertices, silhouettes from "
                f"{loader.method} -> {out}")
    t0 = time.monotonic()
    bar.start(0)
    try:
        try:
            result = run(_Loader(loader), frames, out, settings, template, resume=resume,
                         progress=progress, log=log)
        except CheckpointMismatch:
            if not restart_if_changed or started:
                raise
            bar.message(f"the checkpoint {_ck(out)} was written with other parameters: "
                        "starting over")
            result = run(_Loader(loader), frames, out, settings, template, resume=False,
                         progress=progress, log=log)
    except TrackError as e:
        bar.close()
        raise TrackingFailed(_failed_message(str(e), out, list(e.done))) from e
    except KeyboardInterrupt:
        bar.close()
        raise
    except TrackFileError as e:
        bar.close()
        if started:
            raise TrackingFailed(_failed_message(f"cannot write the track ({e})", out,
                                                 _salvage_quietly(out))) from e
        if isinstance(e, CheckpointMismatch):
            raise InputError(f"{e} (or pass --no-resume)") from None
        raise  # an unreadable checkpoint: bad input, nothing tracked
    except Exception as e:
        bar.close()
        traceback.print_exc(file=stream)
        done = _salvage_quietly(out)
        raise TrackingFailed(_failed_message(f"internal error: {e!r}", out, done)) from e
    bar.close()
    result["seconds"] = time.monotonic() - t0
    # A finished checkpoint of a longer range also covers a shorter one with the same start.
    result["complete"] = set(frames) <= set(result["frames"])
    if not result["complete"]:
        raise TrackingFailed(_failed_message("not every frame was tracked", out, result["frames"]))
    return result


def _ck(out):
    from .track_io import checkpoint_dir

    return checkpoint_dir(out)


def _done_in_checkpoint(out) -> int:
    info = _last_checkpoint_frame(_ck(out))
    return len(info[1]) if info else 0


def _salvage_quietly(out) -> list[int]:
    try:
        return salvage_track(out)
    except Exception:
        return []


def _resume_hint(out, done) -> str:
    ck = _ck(out)
    if not done:
        return f"no frame was finished (checkpoint folder {ck})"
    return (f"{len(done)} frames done ({done[0]}-{done[-1]}) are kept in {out} and the "
            f"checkpoint {ck}; rerun the same command (same parameters) to resume after frame "
            f"{done[-1]}, or add --no-resume to start over")


def _failed_message(reason: str, out, done) -> str:
    return f"tracking failed: {reason}. {_resume_hint(out, done)}"


def _on_sigterm(signum, frame):
    raise Interrupted(f"terminated by signal {signum}")


def guarded(fn, prog: str, out=None, stream=None) -> int:
    """Call ``fn()`` and turn its outcome into an exit code, printing the reason.

    ``out`` (a callable returning the track path or None) names the track whose checkpoint an
    interruption keeps. SIGTERM is handled like Ctrl-C while ``fn`` runs (exit 143).
    """
    from .tracker import TrackError

    stream = stream if stream is not None else sys.stderr
    old = None
    try:
        old = signal.signal(signal.SIGTERM, _on_sigterm)
    except (ValueError, OSError):  # not the main thread
        old = None
    try:
        return int(fn() or 0)
    except TrackingFailed as e:
        print(f"{prog}: {e}", file=stream)
        return EXIT_FAILED
    except TrackError as e:
        print(f"{prog}: tracking failed: {e}", file=stream)
        return EXIT_FAILED
    except KeyboardInterrupt as e:
        path = out() if out is not None else None
        done = _salvage_quietly(path) if path is not None else []
        what = "terminated" if isinstance(e, Interrupted) else "interrupted"
        hint = _resume_hint(path, done) if path is not None else "nothing was written"
        print(f"\n{prog}: {what}. {hint}", file=stream)
        return EXIT_TERMINATED if isinstance(e, Interrupted) else EXIT_INTERRUPTED
    except (ValueError, OSError, KeyError) as e:
        msg = str(e) if not isinstance(e, KeyError) else str(e.args[0] if e.args else e)
        print(f"{prog}: error: {msg}", file=stream)
        return EXIT_BAD_INPUT
    finally:
        if old is not None:
            signal.signal(signal.SIGTERM, old)


# --------------------------------------------------------------------------- the command

def build_parser(prog: str = "python -m core") -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog=prog, description="Elastic Mesh Capture core, no Blender.")
    sub = parser.add_subparsers(dest="verb", required=True, metavar="VERB")
    p = sub.add_parser("track", help="track a capture into track.npz",
                       description="Track a mesh through a capture's frames into a track file "
                                   "(exit codes: 0 done, 1 bad input, 2 usage, 3 failed midway, "
                                   "130 interrupted; see core/cli.py).")
    add_input_arguments(p)
    p.add_argument("--out", required=True, metavar="track.npz", help="track file to write")
    add_tracking_arguments(p)
    return parser


def _run_track(args, prog) -> int:
    out = Path(args.out)
    if out.suffix.lower() != ".npz":
        raise InputError(f"--out {args.out!r}: the track file must end in .npz")
    capture = capture_from_namespace(args)
    frames = resolve_frames(capture, args.frames)
    settings = settings_from_args(args)
    template = read_template(args.init)
    bar = ProgressBar(len(frames), sys.stderr)
    loader = prepare(capture, frames, args.silhouettes, warn=lambda m: bar.message(f"warning: {m}"))
    res = track_capture(capture, frames, out, settings, args.silhouettes, template,
                        resume=not args.no_resume, loader=loader, bar=bar,
                        restart_if_changed=args.restart_if_changed)
    n = len(loader.warnings)
    print(f"wrote {res['track']} ({len(res['frames'])} frames), {res['diagnostics']}; "
          f"checkpoint {res['checkpoint']}; {res['seconds']:.1f} s"
          + (f"; {n} camera-frame warnings" if n else ""))
    return EXIT_OK


def main(argv=None, prog: str = "python -m core") -> int:
    """Run ``python -m core VERB ...``; returns the exit code (see the module docstring)."""
    parser = build_parser(prog)
    argv = list(sys.argv[1:] if argv is None else argv)
    try:
        args = parser.parse_args(argv)
    except SystemExit as e:
        return e.code if isinstance(e.code, int) else EXIT_USAGE
    if args.verb == "track":
        has_cal = bool(args.calibration or args.images)
        sub = f"{prog} track"
        if args.capture and has_cal:
            return _usage(sub, "give either --capture or --calibration/--images, not both")
        if not args.capture and not (args.calibration and args.images):
            return _usage(sub, "give --capture DIR, or both --calibration PATH and --images PATTERN")
        return guarded(lambda: _run_track(args, sub), sub, out=lambda: Path(args.out))
    return _usage(prog, f"unknown verb {args.verb!r}")


def _usage(prog: str, message: str) -> int:
    print(f"{prog}: error: {message} (see {prog} --help)", file=sys.stderr)
    return EXIT_USAGE
