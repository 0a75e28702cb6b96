"""The modal tracking operator's queue and writer, driven headless: a fake core producer runs in
a worker thread, the test drains the queue like the modal timer does."""
import threading
import time

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

from _track_scene import deforming_sphere, evaluated_positions, fresh_scene  # noqa: E402
from elastic_mesh_capture.addon import shape_keys as sk  # noqa: E402
from elastic_mesh_capture.addon.track_queue import FrameQueue, Progress, drain, start_worker  # noqa: E402

TRACK = deforming_sphere(range(1, 41))


def fake_tracker(frames, cancel, delay=0.01, fail_at=None, log=None):
    """Stands in for the core tracker: one frame per ``delay`` seconds, checking ``cancel``."""
    for f in frames:
        if cancel.is_set():
            return
        time.sleep(delay)
        if log is not None:
            log.append((f, threading.get_ident()))
        if f == fail_at:
            raise RuntimeError(f"no silhouette in camera cam3 at frame {f}")
        i = int(np.flatnonzero(TRACK.frames == f)[0])
        yield f, TRACK.vertices[i], {"iou": {"cam0": 0.9 + 0.001 * f}, "iterations": int(f)}


def _setup(frames):
    bpy, scene, root = fresh_scene()
    first = int(np.flatnonzero(TRACK.frames == frames[0])[0])
    obj = sk.create_mesh_object("Result", TRACK.faces, TRACK.vertices[first], scene.collection, root)
    return obj


def _timer_loop(q, obj, progress, until=None, timeout=20.0):
    t0 = time.monotonic()
    ticks = 0
    while not progress.finished:
        drain(q, obj, progress)
        ticks += 1
        if until is not None and until(progress):
            return ticks
        assert time.monotonic() - t0 < timeout, "the worker never finished"
        time.sleep(0.005)  # the modal timer's interval
    return ticks


def test_all_frames_arrive_as_shape_keys():
    frames = list(range(1, 11))
    obj = _setup(frames)
    q = FrameQueue()
    log = []
    worker = start_worker(fake_tracker, q, frames, log=log)
    progress = Progress(total=len(frames))
    ticks = _timer_loop(q, obj, progress)
    assert worker.join(2.0)
    assert ticks > 1  # frames arrived over several timer ticks, not all at once
    assert progress.done == frames and progress.error is None and not progress.cancelled
    assert progress.fraction == 1.0 and progress.seconds_per_frame > 0
    assert "10/10 frames" in progress.status_text() and "done" in progress.status_text()
    assert all(tid != threading.get_ident() for _, tid in log)  # produced off the main thread
    assert sk.tracked_frames(obj) == frames
    for f in frames:
        assert np.abs(evaluated_positions(bpy, obj, f) - TRACK.vertices[f - 1]).max() <= 1e-6
    d = sk.load_diagnostics(obj)
    assert sorted(d) == frames and d[7]["iterations"] == 7
    print(f"main thread wrote {len(frames)} frames in {progress.write_seconds * 1e3:.1f} ms")


def test_cancel_stops_the_producer_and_keeps_done_frames():
    frames = list(range(1, 41))
    obj = _setup(frames)
    q = FrameQueue()
    log = []
    worker = start_worker(fake_tracker, q, frames, delay=0.02, log=log)
    progress = Progress(total=len(frames))
    _timer_loop(q, obj, progress, until=lambda p: p.done_count >= 3)
    worker.cancel()  # ESC
    _timer_loop(q, obj, progress)
    assert worker.join(2.0)
    assert progress.cancelled and progress.error is None
    produced = [f for f, _ in log]
    assert 3 <= len(produced) < len(frames)  # the producer stopped early
    assert progress.done == produced  # every finished frame was kept and written
    assert sk.tracked_frames(obj) == produced
    assert "cancelled" in progress.status_text()


def test_producer_error_is_reported_and_done_frames_kept():
    frames = list(range(1, 8))
    obj = _setup(frames)
    q = FrameQueue()
    worker = start_worker(fake_tracker, q, frames, delay=0.0, fail_at=4)
    progress = Progress(total=len(frames))
    _timer_loop(q, obj, progress)
    assert worker.join(2.0)
    assert "RuntimeError: no silhouette in camera cam3 at frame 4" in progress.error
    assert progress.done == [1, 2, 3] and sk.tracked_frames(obj) == [1, 2, 3]


def test_write_error_is_reported():
    obj = _setup([1])
    q = FrameQueue()
    q.put_frame(1, TRACK.vertices[0])
    q.put_frame(2, TRACK.vertices[1][:-5])  # wrong vertex count
    q.put_frame(3, TRACK.vertices[2])
    q.put_done()
    p = drain(q, obj, budget=10.0)
    assert p.finished and p.done == [1] and "writing frame 2" in p.error and "vertices" in p.error
    assert q.empty()


def test_budget_bounds_one_tick():
    obj = _setup([1])
    q = FrameQueue()
    for f in TRACK.frames:
        q.put_frame(int(f), TRACK.vertices[f - 1])
    q.put_done()
    slow = lambda o, f, V, off: time.sleep(0.01) or sk.write_frame(o, f, V, off)  # noqa: E731
    p = drain(q, obj, budget=0.03, write=slow)
    assert 1 <= p.done_count < len(TRACK.frames) and not p.finished
    while not p.finished:
        drain(q, obj, p, budget=0.03, write=slow)
    assert p.done == list(TRACK.frames)
