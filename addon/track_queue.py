"""Frames from a worker thread to the main thread: the headless half of the modal tracking operator.

The tracker runs in a worker thread and must never touch ``bpy`` (Blender's data is not
thread safe). It puts each finished frame on a :class:`FrameQueue`; the modal operator's timer
calls :func:`drain` on the main thread, which writes the arrived frames as shape keys
(:func:`.shape_keys.write_frame`) within a small time budget, so the UI stays responsive, and
returns a :class:`Progress` for the progress bar and status text.

Protocol (tagged tuples on a ``queue.Queue``)::

    ("frame", frame, V, diagnostics, t)   # V (n, 3) float, diagnostics dict or None,
                                          # t = time.monotonic() when the worker finished it
    ("error", message)                    # the producer raised; the worker stops
    ("done", cancelled)                   # always the last message

Cancel: :meth:`Worker.cancel` sets a ``threading.Event`` that the producer receives as its
``cancel`` keyword argument and should poll (``cancel.is_set()``) between iterations; the
runner also stops asking for frames once it is set. Frames already finished are delivered and
written, so ESC keeps what is done.

Typical modal operator (the ``bpy`` side, not in this module)::

    def execute(self, context):
        self._queue = FrameQueue()
        self._worker = start_worker(core_track, self._queue, capture, frames=...)
        self._progress = Progress(total=len(frames))
        self._timer = context.window_manager.event_timer_add(0.1, window=context.window)
        context.window_manager.modal_handler_add(self)
        return {'RUNNING_MODAL'}

    def modal(self, context, event):
        if event.type == 'ESC':
            self._worker.cancel()
        if event.type == 'TIMER':
            p = drain(self._queue, obj, self._progress)
            context.window_manager.progress_update(p.done_count)
            context.workspace.status_text_set(p.status_text())
            if p.error:
                self._worker.cancel()
            if p.finished:
                ...  # remove timer, clear status, report p.error / cancelled
                return {'FINISHED'} if not p.error else {'CANCELLED'}
        return {'PASS_THROUGH'}
"""
from __future__ import annotations

import queue as _queue
import threading
import time
import traceback
from dataclasses import dataclass, field

import numpy as np


class FrameQueue:
    """Thread-safe queue of the worker's messages (see the module docstring)."""

    def __init__(self):
        self._q = _queue.Queue()

    def put_frame(self, frame: int, V, diagnostics=None):
        """Queue one finished frame (``V`` is copied, so the producer may reuse its buffer)."""
        self._q.put(("frame", int(frame), np.array(V, dtype=np.float64, copy=True),
                     diagnostics, time.monotonic()))

    def put_error(self, message: str):
        self._q.put(("error", str(message)))

    def put_done(self, cancelled: bool = False):
        self._q.put(("done", bool(cancelled)))

    def get_nowait(self):
        """The next message, or None when the queue is empty."""
        try:
            return self._q.get_nowait()
        except _queue.Empty:
            return None

    def empty(self) -> bool:
        return self._q.empty()


@dataclass
class Progress:
    """What :func:`drain` has written so far.

    Attributes
    ----------
    total : int or None
        Number of frames expected (for the progress fraction), if known.
    done : list of int
        Frames written, in arrival order.
    error : str or None
        The producer's (or a write's) error message.
    finished : bool
        The worker sent its last message (it has stopped).
    cancelled : bool
        The worker stopped because it was cancelled.
    started : float
        ``time.monotonic()`` when the progress began.
    last_arrival : float or None
        When the worker finished the latest frame.
    write_seconds : float
        Main-thread time spent writing shape keys (all drains).
    """

    total: int | None = None
    done: list = field(default_factory=list)
    error: str | None = None
    finished: bool = False
    cancelled: bool = False
    started: float = field(default_factory=time.monotonic)
    last_arrival: float | None = None
    write_seconds: float = 0.0

    @property
    def done_count(self) -> int:
        return len(self.done)

    @property
    def fraction(self) -> float:
        """Frames done over total (0 when the total is unknown)."""
        return len(self.done) / self.total if self.total else 0.0

    @property
    def seconds_per_frame(self) -> float | None:
        """Mean wall time per finished frame, or None before the first one."""
        if not self.done or self.last_arrival is None:
            return None
        return (self.last_arrival - self.started) / len(self.done)

    def status_text(self) -> str:
        """One line for the status bar: ``Tracking: 3/10 frames, 1.20 s/frame (last 7)``."""
        n = f"{len(self.done)}/{self.total}" if self.total else f"{len(self.done)}"
        s = f"Tracking: {n} frames"
        spf = self.seconds_per_frame
        if spf is not None:
            s += f", {spf:.2f} s/frame (last {self.done[-1]})"
        if self.error:
            s += f" - error: {self.error}"
        elif self.finished:
            s += " - cancelled" if self.cancelled else " - done"
        return s


def drain(queue: FrameQueue, obj, progress: Progress | None = None, budget: float = 0.05,
          write=None, store_diagnostics=None, frame_offset: int = 0) -> Progress:
    """Write the frames that have arrived; call from the main thread (the modal timer).

    Parameters
    ----------
    queue : FrameQueue
    obj : bpy.types.Object
        The result mesh object the frames are written onto.
    progress : Progress, optional
        Carried between calls; a new one is made if None.
    budget : float
        Seconds after which to return even if more frames are queued (at least one message is
        always handled), so one timer tick never freezes the UI for long.
    write : callable, optional
        ``write(obj, frame, V, frame_offset)``; default :func:`.shape_keys.write_frame`.
    store_diagnostics : callable, optional
        ``store(obj, {frame: diagnostics})``; default :func:`.shape_keys.store_diagnostics`.
    frame_offset : int
        Scene frame = capture frame + this.

    Returns
    -------
    Progress
        Updated ``progress``. A failing write sets ``progress.error`` (the caller should then
        cancel the worker); messages after a failure are still consumed.
    """
    if write is None or store_diagnostics is None:
        from . import shape_keys

        write = write or shape_keys.write_frame
        store_diagnostics = store_diagnostics or shape_keys.store_diagnostics
    progress = progress if progress is not None else Progress()
    t0 = time.monotonic()
    while True:
        msg = queue.get_nowait()
        if msg is None:
            break
        tag = msg[0]
        if tag == "frame":
            _, frame, V, diag, t = msg
            if progress.error is None:
                w0 = time.monotonic()
                try:
                    write(obj, frame, V, frame_offset)
                    if diag:
                        store_diagnostics(obj, {frame: diag})
                except Exception as ex:  # noqa: BLE001 - reported to the user, not swallowed
                    progress.error = f"writing frame {frame}: {ex}"
                else:
                    progress.done.append(frame)
                    progress.last_arrival = t
                progress.write_seconds += time.monotonic() - w0
        elif tag == "error":
            progress.error = progress.error or msg[1]
        elif tag == "done":
            progress.finished = True
            progress.cancelled = msg[1]
        if time.monotonic() - t0 > budget:
            break
    return progress


class Worker:
    """A running producer: ``cancel()``, ``join()``, ``is_alive()``."""

    def __init__(self, thread: threading.Thread, cancel_event: threading.Event, queue: FrameQueue):
        self.thread = thread
        self.cancel_event = cancel_event
        self.queue = queue

    def cancel(self):
        """Ask the producer to stop; frames already finished are still delivered."""
        self.cancel_event.set()

    def join(self, timeout: float | None = None) -> bool:
        """Wait for the thread; True when it has ended."""
        self.thread.join(timeout)
        return not self.thread.is_alive()

    def is_alive(self) -> bool:
        return self.thread.is_alive()


def start_worker(fn, queue: FrameQueue, *args, **kwargs) -> Worker:
    """Run ``fn(*args, cancel=event, **kwargs)`` in a daemon thread, queueing what it yields.

    Parameters
    ----------
    fn : callable
        A core producer that never touches ``bpy``: returns an iterable of
        ``(frame, V, diagnostics)`` (``diagnostics`` a JSON-serialisable dict or None) and
        should check ``cancel.is_set()`` between (and, if long, inside) frames.
    queue : FrameQueue
        Receives one ``frame`` message per item, then ``error`` if ``fn`` raised, then
        ``done`` (always last).

    Returns
    -------
    Worker
    """
    from ..core.threads import prepare_blas_control

    prepare_blas_control()      # threadpoolctl's library scan here, never beside the worker
    cancel = threading.Event()
    thread = threading.Thread(target=_run, args=(fn, queue, cancel, args, kwargs),
                              name="emc-track-worker", daemon=True)
    thread.start()
    return Worker(thread, cancel, queue)


def _run(fn, queue, cancel, args, kwargs):
    it = None
    try:
        it = iter(fn(*args, cancel=cancel, **kwargs))
        for item in it:
            try:
                frame, V, diagnostics = item
            except (TypeError, ValueError):
                raise ValueError(f"the producer must yield (frame, V, diagnostics), got {type(item).__name__}") from None
            queue.put_frame(frame, V, diagnostics)
            if cancel.is_set():
                break
    except Exception as ex:  # noqa: BLE001 - forwarded to the main thread
        last = traceback.extract_tb(ex.__traceback__)[-1:]
        where = f" ({last[0].filename}:{last[0].lineno})" if last else ""
        queue.put_error(f"{type(ex).__name__}: {ex}{where}")
    finally:
        close = getattr(it, "close", None)
        if close is not None:
            try:
                close()
            except Exception:  # noqa: BLE001 - closing after cancel; the result stands
                pass
        queue.put_done(cancelled=cancel.is_set())
