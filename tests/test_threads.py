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


def test_bad_thread_count_is_named(monkeypatch):
    monkeypatch.setenv("EMC_THREADS", "two")
    with pytest.raises(ValueError, match="EMC_THREADS.*'two'"):
        threads.worker_count()


def test_photometric_force_does_not_depend_on_the_thread_count(monkeypatch):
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
        out.append(photometric_force(1.03 * V, N, frame.views, vis, 0.1, reference=ref))
    assert np.abs(out[0][0]).max() > 0
    assert np.array_equal(out[0][0], out[1][0]) and np.array_equal(out[0][1], out[1][1])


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
