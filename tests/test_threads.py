"""core.threads: the BLAS thread limit and the per-camera thread pool."""
import threading

import numpy as np
import pytest

from elastic_mesh_capture.core import threads


def test_blas_threads_limits_every_loaded_blas_and_restores_it():
    threadpoolctl = pytest.importorskip("threadpoolctl")
    import scipy.linalg  # noqa: F401  (both numpy's and scipy's OpenBLAS are loaded)

    before = {i["filepath"]: i["num_threads"] for i in threadpoolctl.threadpool_info()
              if i["user_api"] == "blas"}
    assert before, "numpy/scipy should have loaded a BLAS library"
    with threads.blas_threads(1):
        inside = [i["num_threads"] for i in threadpoolctl.threadpool_info() if i["user_api"] == "blas"]
        assert inside and all(n == 1 for n in inside)
        assert float((np.ones((5, 3)) @ np.ones(3)).sum()) == 15.0
    after = {i["filepath"]: i["num_threads"] for i in threadpoolctl.threadpool_info()
             if i["user_api"] == "blas"}
    assert {k: after[k] for k in before} == before


def test_blas_threads_none_is_no_limit():
    with threads.blas_threads(None) as x:
        assert x is None


def test_map_threads_keeps_order_and_uses_several_threads(monkeypatch):
    monkeypatch.setenv("EMC_THREADS", "3")
    seen = set()
    barrier = threading.Barrier(3, timeout=10)

    def f(i):
        seen.add(threading.get_ident())
        if i < 3:
            barrier.wait()        # only passes if three items run at the same time
        return i * i

    assert threads.map_threads(f, range(7)) == [i * i for i in range(7)]
    assert len(seen) >= 3


def test_map_threads_runs_items_on_the_calling_thread_beside_the_helpers(monkeypatch):
    """With 2 workers: the caller and one helper, each taking the next item until none is
    left (the barrier passes only if two items run at once, one of them here)."""
    monkeypatch.setenv("EMC_THREADS", "2")
    me = threading.get_ident()
    barrier = threading.Barrier(2, timeout=10)
    where = {}

    def f(i):
        where[i] = threading.get_ident()
        if i < 2:
            barrier.wait()
        return -i

    assert threads.map_threads(f, range(9)) == [-i for i in range(9)]
    assert me in where.values() and len(set(where.values())) == 2


def test_map_threads_with_one_worker_is_a_loop_in_this_thread(monkeypatch):
    monkeypatch.setenv("EMC_THREADS", "1")
    me = threading.get_ident()
    assert threads.map_threads(lambda i: (i, threading.get_ident() == me), range(3)) == [
        (0, True), (1, True), (2, True)]


def test_map_threads_raises_the_first_error_in_item_order(monkeypatch):
    monkeypatch.setenv("EMC_THREADS", "2")

    def f(i):
        if i in (2, 4):
            raise ValueError(f"camera {i}: bad")
        return i

    with pytest.raises(ValueError, match="camera 2"):
        threads.map_threads(f, range(6))


def test_map_threads_nested_in_its_own_pool_runs_inline(monkeypatch):
    """A call from one of the pool's workers runs its items on that worker: queued on the pool
    instead, a worker would wait for work queued behind its own (for ever, once every worker
    does). Here the other worker is free, so a queued inner item would run there instead."""
    monkeypatch.setenv("EMC_THREADS", "2")

    def outer(i):
        if i == 1:
            return None
        me = threading.get_ident()
        return threads.map_threads(lambda j: (j, threading.get_ident() == me), range(4))

    assert threads.map_threads(outer, range(2)) == [[(j, True) for j in range(4)], None]


def test_nearest_flow_line_does_not_depend_on_the_thread_count(monkeypatch):
    from elastic_mesh_capture.core.forces.drift import FlowLines

    rng = np.random.default_rng(3)
    s = rng.uniform(-1, 1, (6000, 3))
    lines = FlowLines(s, s + rng.normal(scale=0.05, size=s.shape))
    q = s + rng.normal(scale=0.05, size=s.shape)
    out = []
    for n in ("1", "2", "5"):
        monkeypatch.setenv("EMC_THREADS", n)
        out.append(lines.nearest(q))
    assert np.array_equal(out[0], out[1]) and np.array_equal(out[0], out[2])
    # the nearest line by brute force, for a few points
    from elastic_mesh_capture.core.forces.drift import nearest_points_on_segments
    for i in range(0, 6000, 997):
        p, _ = nearest_points_on_segments(np.repeat(q[i:i + 1], len(s), 0), lines.starts, lines.ends)
        assert out[0][i] == np.argmin(np.sum((p - q[i]) ** 2, 1))


def test_bad_thread_count_is_named(monkeypatch):
    monkeypatch.setenv("EMC_THREADS", "two")
    with pytest.raises(ValueError, match="EMC_THREADS.*'two'"):
        threads.worker_count()


@pytest.mark.parametrize("gradient", ["analytic", "fd", "search"])
def test_photometric_force_does_not_depend_on_the_thread_count(monkeypatch, gradient):
    from _sphere_scene import sphere_frame
    from elastic_mesh_capture.core.forces.photometric import photometric_force, reference_textures
    from elastic_mesh_capture.core.mesh import icosphere, vertex_normals
    from elastic_mesh_capture.core.visibility import visible_vertices

    frame = sphere_frame(6, width=120, height=90)
    V, F = icosphere(3)
    N = vertex_normals(V, F)
    vis = visible_vertices(V, F, frame.cameras)
    ref = reference_textures(V, N, frame.views, vis, 0.1)
    out = []
    for n in ("1", "3"):
        monkeypatch.setenv("EMC_THREADS", n)
        out.append(photometric_force(1.03 * V, N, frame.views, vis, 0.1, reference=ref,
                                     gradient=gradient))
    assert np.abs(out[0][0]).max() > 0
    assert np.array_equal(out[0][0], out[1][0]) and np.array_equal(out[0][1], out[1][1])


def test_silhouette_force_does_not_depend_on_the_thread_count(monkeypatch):
    from _sphere_scene import sphere_frame
    from elastic_mesh_capture.core.forces.silhouette import silhouette_force
    from elastic_mesh_capture.core.mesh import icosphere, vertex_normals
    from elastic_mesh_capture.core.visibility import contour_generators, visible_vertices

    V, F = icosphere(3)
    V = 0.95 * V
    N = vertex_normals(V, F)
    out = []
    for n in ("1", "3"):
        monkeypatch.setenv("EMC_THREADS", n)
        frame = sphere_frame(6, width=120, height=90)     # fresh views: nothing cached yet
        vis = visible_vertices(V, F, frame.cameras)
        cg = np.stack([contour_generators(V, F, c) for c in frame.cameras], 1)
        out.append(silhouette_force(V, N, frame.views, cg, vis))
    assert np.abs(out[0]).max() > 0
    assert np.array_equal(out[0], out[1])


def test_nested_blas_threads_keep_the_limit_until_the_outermost_ends():
    threadpoolctl = pytest.importorskip("threadpoolctl")

    def counts():
        return [i["num_threads"] for i in threadpoolctl.threadpool_info() if i["user_api"] == "blas"]

    before = counts()
    with threads.blas_threads(1):
        with threads.blas_threads(1):
            assert all(n == 1 for n in counts())
        assert all(n == 1 for n in counts()), "the inner block must not lift the outer limit"
    assert counts() == before


def test_run_beside_runs_both_at_once_and_returns_in_order(monkeypatch):
    monkeypatch.setenv("EMC_THREADS", "2")
    barrier = threading.Barrier(2, timeout=10)      # only passes if both run at the same time
    me = threading.get_ident()

    def work(tag):
        barrier.wait()
        return tag, threading.get_ident() == me

    assert threads.run_beside(lambda: work("bg"), lambda: work("fg")) == (("bg", False), ("fg", True))


def test_run_beside_with_one_worker_runs_both_here(monkeypatch):
    monkeypatch.setenv("EMC_THREADS", "1")
    me = threading.get_ident()
    here = lambda: threading.get_ident() == me  # noqa: E731
    assert threads.run_beside(here, here) == (True, True)


def test_run_beside_raises_the_background_error_after_both_finished(monkeypatch):
    monkeypatch.setenv("EMC_THREADS", "2")
    done = []

    def bad():
        raise ValueError("camera 3: bad")

    def fg():
        done.append("fg")
        return 1

    with pytest.raises(ValueError, match="camera 3"):
        threads.run_beside(bad, fg)
    assert done == ["fg"]

    def fg_bad():
        raise KeyError("fg")

    with pytest.raises(KeyError):           # a foreground error alone is raised as it is
        threads.run_beside(lambda: 1, fg_bad)


def test_run_beside_nested_in_its_helper_does_not_deadlock(monkeypatch):
    monkeypatch.setenv("EMC_THREADS", "2")
    inner = lambda: threads.run_beside(lambda: "a", lambda: "b")  # noqa: E731
    assert threads.run_beside(inner, lambda: "c") == (("a", "b"), "c")


def test_prefetch_loads_the_next_item_while_the_caller_works(monkeypatch):
    monkeypatch.setenv("EMC_THREADS", "2")
    started = {i: threading.Event() for i in range(3)}
    me = threading.get_ident()

    def load(i):
        started[i].set()
        return i, threading.get_ident() == me

    with threads.Prefetch(load, [0, 1, 2]) as ahead:
        assert started[0].wait(10), "the first item starts loading on entry"
        assert ahead.get(0) == (0, False)
        assert started[1].wait(10), "getting item 0 starts item 1 before the caller asks for it"
        assert not started[2].is_set()
        assert ahead.get(1) == (1, False) and ahead.get(2) == (2, False)


def test_prefetch_raises_a_load_error_for_its_item_only(monkeypatch):
    monkeypatch.setenv("EMC_THREADS", "2")

    def load(i):
        if i == 1:
            raise ValueError("frame 1: camera 'cam03' has no image")
        return i

    with threads.Prefetch(load, [0, 1, 2]) as ahead:
        assert ahead.get(0) == 0
        with pytest.raises(ValueError, match="frame 1: camera 'cam03'"):
            ahead.get(1)
        assert ahead.get(2) == 2


def test_prefetch_with_one_worker_loads_on_demand_in_this_thread(monkeypatch):
    monkeypatch.setenv("EMC_THREADS", "1")
    me, calls = threading.get_ident(), []

    def load(i):
        calls.append((i, threading.get_ident() == me))
        return i

    with threads.Prefetch(load, [0, 1]) as ahead:
        assert calls == []
        assert ahead.get(1) == 1 and ahead.get(0) == 0
    assert calls == [(1, True), (0, True)]


def _count_scans(monkeypatch):
    """Make threads' BLAS controller afresh and record the thread of every library scan."""
    threadpoolctl = pytest.importorskip("threadpoolctl")
    scans = []

    class Counting(threadpoolctl.ThreadpoolController):
        def __init__(self):
            scans.append(threading.get_ident())
            super().__init__()

    monkeypatch.setattr(threadpoolctl, "ThreadpoolController", Counting)
    monkeypatch.setattr(threads, "_CONTROLLER", None)
    return scans


def test_the_blas_libraries_are_scanned_once_per_process(monkeypatch):
    threadpoolctl = pytest.importorskip("threadpoolctl")
    fresh = threadpoolctl.ThreadpoolController        # the check's own scans are not counted
    scans = _count_scans(monkeypatch)
    for _ in range(3):
        with threads.blas_threads(1):
            inside = [i["num_threads"] for i in fresh().info() if i["user_api"] == "blas"]
            assert inside and all(n == 1 for n in inside)
    assert len(scans) == 1
    assert threads.prepare_blas_control() is True and len(scans) == 1


def test_the_blender_worker_is_started_after_the_scan_on_the_calling_thread(monkeypatch):
    from elastic_mesh_capture.addon.track_queue import FrameQueue, start_worker

    scans = _count_scans(monkeypatch)
    seen = []

    def producer(cancel):
        seen.append(threading.get_ident())
        with threads.blas_threads(1):
            pass
        return []

    worker = start_worker(producer, FrameQueue())
    worker.thread.join(10)
    assert seen and seen[0] != threading.get_ident()
    assert scans == [threading.get_ident()], "the scan ran on the caller's thread, once"


def test_map_blocks_covers_the_rows_in_order_in_blocks_no_shorter_than_asked(monkeypatch):
    from elastic_mesh_capture.core.threads import map_blocks

    monkeypatch.setenv("EMC_THREADS", "3")
    assert map_blocks(lambda a, b: (a, b), 7, 4) == [(0, 7)]            # 7 // 4: one block
    assert map_blocks(lambda a, b: (a, b), 9, 4) == [(0, 4), (4, 9)]
    assert map_blocks(lambda a, b: (a, b), 100, 1) == [(0, 33), (33, 66), (66, 100)]
    assert map_blocks(lambda a, b: (a, b), 0, 5) == [(0, 0)]
    monkeypatch.setenv("EMC_THREADS", "1")
    assert map_blocks(lambda a, b: (a, b), 100, 1) == [(0, 100)]
