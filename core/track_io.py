"""The tracker's outputs: the track file, its diagnostics and the per-frame checkpoint.

Track file (``track.npz``, NumPy ``.npz``, no pickles)
------------------------------------------------------
``faces``     (F, 3) int32    the fixed topology, counter-clockwise seen from outside
``vertices``  (T, V, 3) float32  vertex positions per frame, in the calibration's world units
``frames``    (T,) int32      the capture frame number of each row of ``vertices``, increasing
plus any extra arrays given to :func:`save_track` (e.g. ``rigid_labels`` (T, V)). Each
vertex's displacement between two rows is its motion.

Diagnostics (``<name>.diagnostics.json`` beside ``<name>.npz``)
---------------------------------------------------------------
``{"format": "emc-diagnostics", "version": 1, "meta": {...}, "frames": [{...}, ...]}``; one
dict per frame, with at least ``frame`` (int). The tracker writes ``iterations``,
``seconds``, ``force_mean`` (``{"photometric": .., "silhouette": .., ...}``),
``silhouette_iou`` (``{camera: iou}``), ``rigid_clusters``, ``textured_vertices``,
``repulsion_pairs``. Non-finite numbers are written as ``null`` (strict JSON).

Checkpoint (``<name>.checkpoint/`` beside ``<name>.npz``)
---------------------------------------------------------
``state.npz`` holds what a run needs to resume after its last finished frame (vertices at
t and t-1, velocities, the frame number, the faces, the list of finished frames and the hash
of the parameters), and ``vertices/<frame>.npy`` the (V, 3) float32 result of every finished
frame. Every file is written to a temporary file in the same directory and moved into place
with ``os.replace`` (atomic on POSIX and Windows), and ``state.npz`` is written last, so a
crash at any moment leaves the previous checkpoint readable: a frame file without a state
that lists it is ignored.
"""
from __future__ import annotations

import hashlib
import json
import math
import os
import tempfile
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

__all__ = ["TrackFileError", "CheckpointMismatch", "Track", "save_track", "load_track",
           "diagnostics_path", "save_diagnostics", "load_diagnostics", "checkpoint_dir",
           "params_hash", "CheckpointState", "write_checkpoint", "read_checkpoint",
           "clear_checkpoint"]

_RESERVED = ("faces", "vertices", "frames")


class TrackFileError(ValueError):
    """A track, diagnostics or checkpoint file that is missing pieces or malformed."""


class CheckpointMismatch(TrackFileError):
    """A checkpoint written with other parameters than the current run's."""


# -- atomic writes -----------------------------------------------------------------------------
def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _atomic_write(path: Path, write) -> None:
    """Call ``write(fileobj)`` on a temporary file beside ``path``, then ``os.replace`` it."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        # mkstemp makes the file owner-only; give it the permissions a plain open() would
        # (farm nodes often read results as another user of the same group)
        os.chmod(tmp, 0o666 & ~_umask())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise


def _savez(path: Path, arrays: dict) -> None:
    _atomic_write(path, lambda f: np.savez(f, **arrays))


def _loadz(path: Path, what: str) -> dict:
    path = Path(path)
    if not path.is_file():
        raise TrackFileError(f"{what} {path}: no such file")
    try:
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except (zipfile.BadZipFile, ValueError, OSError, EOFError) as e:
        raise TrackFileError(f"{what} {path}: not a readable .npz file ({e})") from None


# -- track -------------------------------------------------------------------------------------
@dataclass
class Track:
    """A tracked mesh sequence.

    Attributes
    ----------
    faces : (F, 3) int32
    vertices : (T, V, 3) float32
        World units of the calibration.
    frames : (T,) int32
        Capture frame numbers, strictly increasing.
    extra : dict of str -> ndarray
        Any other arrays stored in the file.
    path : Path or None
        Where it was loaded from.
    """

    faces: np.ndarray
    vertices: np.ndarray
    frames: np.ndarray
    extra: dict = field(default_factory=dict)
    path: Path | None = None

    @property
    def n_frames(self) -> int:
        return int(self.vertices.shape[0])

    @property
    def n_vertices(self) -> int:
        return int(self.vertices.shape[1])

    def frame(self, number: int) -> np.ndarray:
        """The (V, 3) vertices of capture frame ``number``."""
        hit = np.flatnonzero(self.frames == int(number))
        if hit.size == 0:
            raise KeyError(f"frame {number} is not in the track "
                           f"(frames {self.frames.min()}..{self.frames.max()})")
        return self.vertices[hit[0]]


def _check_track(faces, vertices, frames, where: str):
    F = np.asarray(faces)
    Vt = np.asarray(vertices)
    fr = np.asarray(frames)
    if F.ndim != 2 or F.shape[1] != 3 or not np.issubdtype(F.dtype, np.integer):
        raise TrackFileError(f"{where}: 'faces' must be an (F, 3) integer array, got shape "
                             f"{F.shape} dtype {F.dtype}")
    if Vt.ndim != 3 or Vt.shape[2] != 3 or not np.issubdtype(Vt.dtype, np.floating):
        raise TrackFileError(f"{where}: 'vertices' must be a (T, V, 3) float array, got shape "
                             f"{Vt.shape} dtype {Vt.dtype}")
    if fr.ndim != 1 or not np.issubdtype(fr.dtype, np.integer):
        raise TrackFileError(f"{where}: 'frames' must be a (T,) integer array, got shape "
                             f"{fr.shape} dtype {fr.dtype}")
    if len(fr) != Vt.shape[0]:
        raise TrackFileError(f"{where}: {len(fr)} frame numbers for {Vt.shape[0]} vertex frames")
    if len(fr) > 1 and np.any(np.diff(fr.astype(np.int64)) <= 0):
        raise TrackFileError(f"{where}: 'frames' must be strictly increasing")
    if F.size and (F.min() < 0 or F.max() >= Vt.shape[1]):
        raise TrackFileError(f"{where}: face indices must lie in [0, {Vt.shape[1]}), got range "
                             f"[{F.min()}, {F.max()}]")
    if not np.all(np.isfinite(Vt)):
        bad = np.flatnonzero(~np.isfinite(Vt).all(axis=(1, 2)))
        raise TrackFileError(f"{where}: non-finite vertex coordinates at frame(s) "
                             f"{fr[bad[:5]].tolist()}")
    return F.astype(np.int32), Vt.astype(np.float32), fr.astype(np.int32)


def save_track(path, faces, vertices, frames, **extra) -> Path:
    """Write a track file atomically (temporary file + ``os.replace``).

    Parameters
    ----------
    path : str or Path
        Destination, usually ``track.npz`` (written as given: no suffix is added).
    faces : (F, 3) int array
    vertices : (T, V, 3) float array
        Stored as float32.
    frames : (T,) int array
        Strictly increasing capture frame numbers.
    **extra : array_like
        Other arrays to store (names other than faces/vertices/frames; no object arrays).

    Returns
    -------
    Path
    """
    path = Path(path)
    F, Vt, fr = _check_track(faces, vertices, frames, f"track {path}")
    arrays = {"faces": F, "vertices": Vt, "frames": fr}
    for k, v in extra.items():
        if k in _RESERVED:
            raise TrackFileError(f"track {path}: extra array name {k!r} is reserved")
        a = np.asarray(v)
        if a.dtype == object:
            raise TrackFileError(f"track {path}: extra array {k!r} has dtype object")
        arrays[k] = a
    _savez(path, arrays)
    return path


def load_track(path) -> Track:
    """Read and validate a track file.

    Raises
    ------
    TrackFileError
        Naming the file, when it is missing, not an ``.npz``, lacks an array, or has wrong
        shapes/dtypes or face indices out of range.
    """
    path = Path(path)
    z = _loadz(path, "track")
    missing = [k for k in _RESERVED if k not in z]
    if missing:
        raise TrackFileError(f"track {path}: missing array(s) {missing} "
                             f"(has {sorted(z)})")
    F, Vt, fr = _check_track(z["faces"], z["vertices"], z["frames"], f"track {path}")
    extra = {k: v for k, v in z.items() if k not in _RESERVED}
    return Track(F, Vt, fr, extra, path)


# -- diagnostics -------------------------------------------------------------------------------
def diagnostics_path(track_path) -> Path:
    """``<dir>/<name>.diagnostics.json`` for ``<dir>/<name>.npz``."""
    p = Path(track_path)
    return p.with_name(p.stem + ".diagnostics.json")


def _jsonable(x, where):
    if isinstance(x, dict):
        return {str(k): _jsonable(v, where) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v, where) for v in x]
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist(), where)
    if isinstance(x, (np.bool_, bool)):
        return bool(x)
    if isinstance(x, (np.integer, int)):
        return int(x)
    if isinstance(x, (np.floating, float)):
        return float(x) if math.isfinite(float(x)) else None
    if x is None or isinstance(x, str):
        return x
    if isinstance(x, Path):
        return str(x)
    raise TrackFileError(f"{where}: cannot store a {type(x).__name__} in JSON")


def save_diagnostics(path, frames, meta=None) -> Path:
    """Write per-frame diagnostics as JSON, atomically.

    Parameters
    ----------
    path : str or Path
        Usually :func:`diagnostics_path` of the track.
    frames : list of dict
        One dict per finished frame, each with an int ``frame``; values are numbers, strings,
        lists or dicts (NumPy scalars/arrays are converted; NaN/inf become ``null``).
    meta : dict, optional
        Run-level information (parameters, versions, input paths).
    """
    path = Path(path)
    where = f"diagnostics {path}"
    if not isinstance(frames, (list, tuple)) or not all(isinstance(f, dict) for f in frames):
        raise TrackFileError(f"{where}: frames must be a list of dicts")
    for i, f in enumerate(frames):
        if "frame" not in f:
            raise TrackFileError(f"{where}: entry {i} has no 'frame'")
    doc = {"format": "emc-diagnostics", "version": 1, "meta": _jsonable(meta or {}, where),
           "frames": _jsonable(list(frames), where)}
    text = json.dumps(doc, indent=1, allow_nan=False).encode("utf-8")
    _atomic_write(path, lambda f: f.write(text))
    return path


def load_diagnostics(path) -> dict:
    """Read diagnostics written by :func:`save_diagnostics`: ``{"meta": .., "frames": [..]}``."""
    path = Path(path)
    where = f"diagnostics {path}"
    if not path.is_file():
        raise TrackFileError(f"{where}: no such file")
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise TrackFileError(f"{where}: not valid JSON ({e})") from None
    if not isinstance(doc, dict) or doc.get("format") != "emc-diagnostics":
        raise TrackFileError(f"{where}: not an emc-diagnostics file")
    if not isinstance(doc.get("frames"), list):
        raise TrackFileError(f"{where}: 'frames' must be a list")
    return {"meta": doc.get("meta", {}), "frames": doc["frames"], "version": doc.get("version")}


# -- checkpoints -------------------------------------------------------------------------------
def checkpoint_dir(track_path) -> Path:
    """``<dir>/<name>.checkpoint`` for ``<dir>/<name>.npz``."""
    p = Path(track_path)
    return p.with_name(p.stem + ".checkpoint")


def params_hash(params) -> str:
    """SHA-256 (hex) of the canonical JSON of a parameter dict (sorted keys; NumPy values
    converted). Two runs resume each other only when their hashes agree."""
    doc = json.dumps(_jsonable(params, "parameters"), sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(doc.encode("utf-8")).hexdigest()


@dataclass
class CheckpointState:
    """What a run needs to resume after its last finished frame.

    Attributes
    ----------
    frame : int
        The last finished capture frame.
    V : (V, 3) float64
        Vertices at ``frame``.
    V_prev : (V, 3) float64
        Vertices at the frame before (for the inertia prediction, Eq. 10); equal to ``V`` at
        the first frame.
    velocities : (V, 3) float64
        The integrator's velocities at the end of ``frame``.
    faces : (F, 3) int32
    frames_done : (T,) int32
        Every finished frame, increasing (the rows of the track so far).
    params_hash : str
    extra : dict of str -> ndarray
    directory : Path
    """

    frame: int
    V: np.ndarray
    V_prev: np.ndarray
    velocities: np.ndarray
    faces: np.ndarray
    frames_done: np.ndarray
    params_hash: str
    extra: dict = field(default_factory=dict)
    directory: Path | None = None

    def load_vertices(self) -> np.ndarray:
        """The (T, V, 3) float32 results of ``frames_done``, read from the checkpoint."""
        out = np.empty((len(self.frames_done), len(self.V), 3), dtype=np.float32)
        for i, f in enumerate(self.frames_done):
            p = Path(self.directory) / "vertices" / f"{int(f):08d}.npy"
            try:
                a = np.load(p, allow_pickle=False)
            except (OSError, ValueError, EOFError) as e:
                raise TrackFileError(f"checkpoint {p}: frame {int(f)} unreadable ({e})") from None
            if a.shape != (len(self.V), 3):
                raise TrackFileError(f"checkpoint {p}: shape {a.shape}, expected "
                                     f"({len(self.V)}, 3)")
            out[i] = a
        return out


def write_checkpoint(directory, frame: int, V, V_prev, velocities, faces, params_hash: str,
                     frames_done=None, **extra) -> Path:
    """Record a finished frame (call after every frame).

    Writes ``vertices/<frame>.npy`` then ``state.npz``, each atomically, so the previous
    checkpoint stays valid until the new one is complete.

    Parameters
    ----------
    directory : str or Path
        Usually :func:`checkpoint_dir` of the output track.
    frame : int
        The frame just finished.
    V, V_prev, velocities : (V, 3) float arrays
    faces : (F, 3) int array
    params_hash : str
        From :func:`params_hash` of the run's parameters.
    frames_done : (T,) int array, optional
        All finished frames including ``frame``. Default: the previous state's list plus
        ``frame``.
    **extra : array_like
        Other arrays to keep with the state.

    Returns
    -------
    Path
        The state file.
    """
    d = Path(directory)
    where = f"checkpoint {d}"
    V = np.asarray(V, dtype=np.float64)
    n = len(V)
    arrs = {"V": V, "V_prev": np.asarray(V_prev, dtype=np.float64),
            "velocities": np.asarray(velocities, dtype=np.float64)}
    for k, a in arrs.items():
        if a.shape != (n, 3) or not np.all(np.isfinite(a)):
            raise TrackFileError(f"{where}: {k} must be a finite ({n}, 3) array, got {a.shape}")
    F = np.asarray(faces)
    if F.ndim != 2 or F.shape[1] != 3 or (F.size and (F.min() < 0 or F.max() >= n)):
        raise TrackFileError(f"{where}: faces must be (F, 3) indices into {n} vertices")
    if frames_done is None:
        prev = _read_state(d) if (d / "state.npz").exists() else None
        done = [] if prev is None else [int(x) for x in prev["frames_done"] if int(x) < int(frame)]
        frames_done = done + [int(frame)]
    frames_done = np.asarray(frames_done, dtype=np.int32).reshape(-1)
    if frames_done.size == 0 or int(frames_done[-1]) != int(frame):
        raise TrackFileError(f"{where}: frames_done must end with the frame just finished ({frame})")
    (d / "vertices").mkdir(parents=True, exist_ok=True)
    vf = d / "vertices" / f"{int(frame):08d}.npy"
    _atomic_write(vf, lambda f: np.save(f, V.astype(np.float32)))
    state = dict(arrs, faces=F.astype(np.int32), frame=np.int64(frame), frames_done=frames_done,
                 params_hash=np.array(str(params_hash)), format=np.array("emc-checkpoint-1"))
    for k, v in extra.items():
        if k in state:
            raise TrackFileError(f"{where}: extra name {k!r} is reserved")
        state["x_" + k] = np.asarray(v)
    _savez(d / "state.npz", state)
    return d / "state.npz"


def _read_state(d: Path) -> dict:
    z = _loadz(d / "state.npz", "checkpoint")
    need = ("V", "V_prev", "velocities", "faces", "frame", "frames_done", "params_hash")
    missing = [k for k in need if k not in z]
    if missing:
        raise TrackFileError(f"checkpoint {d / 'state.npz'}: missing {missing}")
    return z


def read_checkpoint(directory, params_hash: str) -> CheckpointState | None:
    """The checkpoint to resume from, or None when there is none.

    Parameters
    ----------
    directory : str or Path
    params_hash : str
        The current run's :func:`params_hash`.

    Returns
    -------
    CheckpointState or None
        None when the directory or its ``state.npz`` does not exist (nothing to resume).
        Leftover temporary files of an interrupted write are ignored.

    Raises
    ------
    CheckpointMismatch
        When the checkpoint was written with different parameters: resuming would mix two
        runs. The message names the directory and says how to proceed.
    TrackFileError
        When ``state.npz`` exists but is unreadable or inconsistent.
    """
    d = Path(directory)
    if not (d / "state.npz").is_file():
        return None
    z = _read_state(d)
    where = f"checkpoint {d / 'state.npz'}"
    h = str(z["params_hash"])
    if h != str(params_hash):
        raise CheckpointMismatch(
            f"{where} was written with different parameters (hash {h[:12]}..., this run "
            f"{str(params_hash)[:12]}...); rerun with the same parameters to resume, or delete "
            f"{d} to start over")
    V = z["V"]
    n = len(V)
    for k in ("V", "V_prev", "velocities"):
        if z[k].shape != (n, 3):
            raise TrackFileError(f"{where}: {k} has shape {z[k].shape}, expected ({n}, 3)")
    F = z["faces"]
    if F.ndim != 2 or F.shape[1] != 3 or (F.size and (F.min() < 0 or F.max() >= n)):
        raise TrackFileError(f"{where}: faces out of range for {n} vertices")
    extra = {k[2:]: v for k, v in z.items() if k.startswith("x_")}
    return CheckpointState(int(z["frame"]), V.astype(np.float64), z["V_prev"].astype(np.float64),
                           z["velocities"].astype(np.float64), F.astype(np.int32),
                           z["frames_done"].astype(np.int32), h, extra, d)


def clear_checkpoint(directory) -> None:
    """Delete a checkpoint directory's own files (after a run finished and wrote its track).

    Only ``state.npz``, ``vertices/*.npy`` and leftover ``.*.tmp`` files are removed, then the
    (empty) directories; anything else placed there is left alone.
    """
    d = Path(directory)
    if not d.is_dir():
        return
    vd = d / "vertices"
    if vd.is_dir():
        for p in list(vd.glob("*.npy")) + list(vd.glob(".*.tmp")):
            p.unlink()
        try:
            vd.rmdir()
        except OSError:
            pass
    for p in [d / "state.npz"] + list(d.glob(".*.tmp")):
        if p.exists():
            p.unlink()
    try:
        d.rmdir()
    except OSError:
        pass
