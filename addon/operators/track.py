"""``emc.track``: track a frame range from the result object, one shape key per frame.

Two ways to run, the same code underneath (:class:`TrackJob`):

* **From the sidebar** (``invoke``): modal. :func:`core.tracker.track` runs in a worker thread
  (:func:`..track_queue.start_worker`) that only ever sees core objects prepared on the main
  thread (the capture's frame loader, the settings, the start state) and never touches bpy. A
  window-manager timer (0.1 s) drains the queue on the main thread, writing each arrived
  frame's shape key and diagnostics (:func:`..track_queue.drain`, within a 50 ms budget per
  tick, so the UI stays responsive); the window manager's progress bar and the status bar
  show frames done and seconds per frame. ESC sets the cancel event: the frame being deformed
  stops at its next iteration, no new frame starts, and every finished frame stays written.
* **From a script or ``blender -b``** (``execute``; invoke/modal cannot run without a window):
  the same job, drained in a loop until the worker ends.

The result is undoable: the operator returns ``{'FINISHED'}`` (Blender pushes the undo step)
whenever at least one frame was written, also after ESC or an error, so "keep what is done"
and undo agree; it returns ``{'CANCELLED'}`` only when nothing changed.

Where tracking starts. Frame ``A`` of the range continues from the state at ``A - 1`` (which
must be tracked already), or from the initial mesh when ``A`` is its frame
(:func:`.stages.track_start`). The start state's previous positions (for inertia) are frame
``A - 2``'s when tracked, else the start positions again; the springs' natural lengths are the
initial mesh's (the Basis shape key). Re-tracking a range overwrites those frames' keys only.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import bpy
import numpy as np

from .. import shape_keys
from ..track_queue import FrameQueue, Progress, drain, start_worker
from . import stages


def tracker_producer(get_frame, frames, settings, resume, cancel):
    """Core's tracking loop as ``(frame, V, diagnostics)`` items (runs in the worker; no bpy)."""
    from ...core.tracker import track

    for res in track(get_frame, frames, settings, resume=resume, cancel=cancel):
        yield res.frame, res.V, res.diagnostics


def _faces(obj) -> np.ndarray:
    me = obj.data
    totals = np.empty(len(me.polygons), np.int32)
    me.polygons.foreach_get("loop_total", totals)
    if totals.size == 0 or (totals != 3).any():
        raise ValueError(f"object {obj.name!r}: the tracker needs a triangle mesh "
                         f"({int((totals != 3).sum())} of {totals.size} polygons are not triangles)")
    loops = np.empty(len(me.loops), np.int32)
    me.loops.foreach_get("vertex_index", loops)
    return loops.reshape(-1, 3)


def _rest(obj) -> np.ndarray:
    key = obj.data.shape_keys
    src = key.reference_key.data if key is not None else obj.data.vertices
    co = np.empty(len(src) * 3, np.float32)
    src.foreach_get("co", co)
    return co.reshape(-1, 3).astype(np.float64)


@dataclass
class TrackJob:
    """One tracking run: everything the worker needs, prepared on the main thread.

    Attributes
    ----------
    object_name : str
        The result object written onto (looked up by name at every drain, so an undo or a
        deletion while tracking is reported instead of writing freed memory).
    start : int
        The frame whose state the tracking continues from.
    frames : list of int
        The frames the worker produces (after ``start``).
    """

    object_name: str
    start: int
    frames: list
    loader: object
    settings: object
    resume: dict
    queue: FrameQueue = field(default_factory=FrameQueue)
    worker: object = None
    progress: Progress = None

    def start_worker(self, producer=tracker_producer):
        """Start the worker thread (see :func:`..track_queue.start_worker`)."""
        self.progress = Progress(total=len(self.frames))
        self.worker = start_worker(producer, self.queue, self.loader.frame, self.frames,
                                   self.settings, self.resume)
        return self.worker

    def target(self):
        return bpy.data.objects.get(self.object_name)

    def drain(self, budget: float = 0.05) -> Progress:
        """Write what has arrived (main thread: the modal timer, or :meth:`run`)."""
        obj = self.target()
        if obj is None:
            self.progress.error = self.progress.error or (
                f"object {self.object_name!r} no longer exists; tracking stopped")
            self.worker.cancel()
            obj = None
        drain(self.queue, obj, self.progress, budget=budget)
        if self.progress.error and self.worker.is_alive():
            self.worker.cancel()
        return self.progress

    def run(self, poll: float = 0.02, on_progress=None) -> Progress:
        """Start the worker and drain until it ends (the synchronous, headless path)."""
        if self.worker is None:
            self.start_worker()
        while True:
            p = self.drain(budget=1.0)
            if on_progress is not None:
                on_progress(p)
            if p.finished and self.queue.empty():
                return p
            time.sleep(poll)


def prepare(context) -> TrackJob:
    """A :class:`TrackJob` for the sidebar's settings (raises ValueError with the reason)."""
    from ...core.observations import FrameLoader
    from ..properties import silhouette_settings, track_frames, tracker_settings

    r = stages.track_reason(context)
    if r:
        raise ValueError(r)
    scene = context.scene
    obj = stages.result_object(context)
    a, b = track_frames(scene)
    start = stages.track_start(obj, a)
    done = set(shape_keys.tracked_frames(obj))
    rest = _rest(obj)
    V = shape_keys.read_frame(obj, start) if start in done else rest
    V_prev = shape_keys.read_frame(obj, start - 1) if start - 1 in done else V
    resume = {"frame": start, "V": V, "V_prev": V_prev, "faces": _faces(obj), "rest": rest}
    cap = stages.scene_capture(scene)
    loader = FrameLoader(cap, silhouette_settings(scene.emc))
    return TrackJob(obj.name, start, list(range(start + 1, b + 1)), loader,
                    tracker_settings(scene.emc, stages.capture_root(scene)), resume)


def summary(job: TrackJob) -> tuple[set, str, str]:
    """(report type, message, return set) after a job ended."""
    p = job.progress
    n = p.done_count
    frames = f"{p.done[0]}-{p.done[-1]}" if n else "none"
    spf = p.seconds_per_frame
    rate = f", {spf:.2f} s/frame" if spf else ""
    if p.error:
        msg = f"Tracking stopped: {p.error} (kept {n} frame(s): {frames})"
        return {'ERROR'}, msg, {'FINISHED'} if n else {'CANCELLED'}
    if p.cancelled:
        return ({'WARNING'}, f"Tracking cancelled: kept {n} frame(s): {frames}{rate}",
                {'FINISHED'} if n else {'CANCELLED'})
    return {'INFO'}, f"Tracked {n} frame(s) ({frames}) onto {job.object_name!r}{rate}", {'FINISHED'}


_RUNNING = [None]   # the job of the modal run in progress (one at a time)


def running_job():
    """The :class:`TrackJob` of the modal run in progress, or None."""
    return _RUNNING[0]


def can_run_modal(context) -> bool:
    """A modal run needs a window (and its event loop); background Blender has neither."""
    return not bpy.app.background and getattr(context, "window", None) is not None


class EMC_OT_track(bpy.types.Operator):
    """Track the frame range from the initial mesh (or the last tracked frame before it): one shape key per frame, in the background; ESC cancels and keeps the frames done"""

    bl_idname = "emc.track"
    bl_label = "Track"
    bl_options = {'REGISTER', 'UNDO'}

    @classmethod
    def poll(cls, context):
        if running_job() is not None:
            cls.poll_message_set("Tracking is already running (ESC cancels it)")
            return False
        return stages.poll_reason(cls, stages.capture_reason(context.scene))

    def _prepare(self, context):
        try:
            return prepare(context)
        except (ValueError, OSError) as e:
            self.report({'ERROR'}, str(e))
            return None

    def execute(self, context):
        job = self._prepare(context)
        if job is None:
            return {'CANCELLED'}
        job.run(on_progress=lambda p: None)
        kind, msg, ret = summary(job)
        print(f"emc.track: {msg}")
        self.report(kind, msg)
        return ret

    def invoke(self, context, event):
        if not can_run_modal(context):
            return self.execute(context)
        job = self._prepare(context)
        if job is None:
            return {'CANCELLED'}
        job.start_worker()
        wm = context.window_manager
        self._job = job
        self._timer = wm.event_timer_add(0.1, window=context.window)
        wm.progress_begin(0, max(1, len(job.frames)))
        _RUNNING[0] = job
        wm.modal_handler_add(self)
        self._status(context, f"Tracking: 0/{len(job.frames)} frames (ESC cancels)")
        return {'RUNNING_MODAL'}

    def _status(self, context, text):
        ws = getattr(context, "workspace", None)
        if ws is not None:
            ws.status_text_set(text)
        screen = getattr(context, "screen", None)
        for area in (screen.areas if screen is not None else ()):
            if area.type == 'VIEW_3D':
                area.tag_redraw()

    def modal(self, context, event):
        job = self._job
        if event.type == 'ESC' and event.value == 'PRESS':
            job.worker.cancel()
            self._status(context, job.progress.status_text() + " - cancelling...")
            return {'RUNNING_MODAL'}
        if event.type != 'TIMER' or event.timer is not self._timer:
            return {'PASS_THROUGH'}
        p = job.drain()
        context.window_manager.progress_update(p.done_count)
        text = p.status_text()
        if job.worker.cancel_event.is_set() and not p.finished:
            text += " - cancelling..."
        self._status(context, text + ("" if p.finished else " (ESC cancels)"))
        if p.finished and job.queue.empty():
            return self._finish(context)
        return {'PASS_THROUGH'}

    def _cleanup(self, context):
        wm = context.window_manager
        if getattr(self, "_timer", None) is not None:
            wm.event_timer_remove(self._timer)
            self._timer = None
        wm.progress_end()
        self._status(context, None)
        _RUNNING[0] = None

    def _finish(self, context):
        self._cleanup(context)
        kind, msg, ret = summary(self._job)
        self.report(kind, msg)
        return ret

    def cancel(self, context):
        """Blender ends the modal run (a file is loaded, the window closes): stop the worker."""
        job = getattr(self, "_job", None)
        if job is not None and job.worker is not None:
            job.worker.cancel()
            job.worker.join(5.0)
        self._cleanup(context)


classes = (EMC_OT_track,)


register, unregister = bpy.utils.register_classes_factory(classes)
