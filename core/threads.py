"""How many threads the BLAS libraries under numpy and scipy may use while core works.

Every matrix product in core is small (``(n, 3) @ (3, 3)``, a few dozen columns at most), so a
multi-threaded BLAS gains nothing and, on a machine whose cores are busy (a render farm node, a
laptop exporting video, our 2-core CI), loses a lot: OpenBLAS wakes its worker threads for each
call and waits for them. Measured on the 2-core benchmark machine with a Cycles render running
beside it: ``(15000, 3) @ (3,)`` took 7.0 ms with OpenBLAS's default threads and 0.02 ms with
one; one frame of tracking at 15,000 vertices (10 iterations) 12.3 s against 9.0 s.

:func:`blas_threads` limits the BLAS thread pools of the running process (through
``threadpoolctl``, which finds the OpenBLAS / MKL libraries numpy and scipy loaded, Blender's
own numpy included) for the duration of a ``with`` block. Without ``threadpoolctl`` installed it
does nothing.
"""
from __future__ import annotations

import contextlib
import itertools
import threading

__all__ = ["blas_threads", "prepare_blas_control", "map_threads", "map_blocks", "run_beside",
           "worker_count", "Prefetch"]

#: BLAS threads used inside core's hot loops (see the module docstring).
DEFAULT_BLAS_THREADS = 1


_LIMITED = []          # limits in force from enclosing blas_threads blocks (outermost first)


@contextlib.contextmanager
def blas_threads(limit: int | None = DEFAULT_BLAS_THREADS):
    """Context manager limiting the BLAS thread pools to ``limit`` threads (None: no limit).

    Nested blocks with the same limit (a tracked frame, the deformation inside it) cost
    nothing: only the outermost one sets the limit. threadpoolctl's inspection of the loaded
    libraries runs once per process (:func:`prepare_blas_control`).

    Examples
    --------
    >>> import numpy as np
    >>> with blas_threads(1):
    ...     float((np.ones((4, 3)) @ np.ones(3)).sum())
    12.0
    """
    if limit is None or (_LIMITED and _LIMITED[-1] == int(limit)):
        yield None
        return
    controller = _blas_controller()
    if controller is None:  # threadpoolctl is optional: only a speed-up
        yield None
        return
    with controller.limit(limits=int(limit), user_api="blas") as ctl:
        _LIMITED.append(int(limit))
        try:
            yield ctl
        finally:
            _LIMITED.pop()


_CONTROLLER = None
_CONTROLLER_LOCK = threading.Lock()


def _blas_controller():
    """threadpoolctl's controller of the loaded BLAS libraries (numpy's and scipy's), made on
    first use and kept; None without threadpoolctl."""
    global _CONTROLLER
    with _CONTROLLER_LOCK:
        if _CONTROLLER is None:
            try:
                from threadpoolctl import ThreadpoolController
            except ImportError:
                return None
            import scipy.linalg  # noqa: F401  (load scipy's own BLAS so that it is limited too)
            _CONTROLLER = ThreadpoolController()
        return _CONTROLLER


def prepare_blas_control() -> bool:
    """Inspect the loaded BLAS libraries now, on this thread, once per process.

    threadpoolctl finds the libraries with ``dl_iterate_phdr``, which holds the dynamic
    loader's lock while it calls back into Python. If another thread imports an extension
    module at that moment (``dlopen``, holding the GIL), both wait for ever. So the
    inspection is done once and kept, and a host that starts core on a worker thread (the
    Blender UI, :func:`addon.track_queue.start_worker`) calls this first, on its own thread,
    while nothing else of core runs. Returns False when threadpoolctl is not installed.
    """
    return _blas_controller() is not None


_POOL = None
_POOL_SIZE = 0


_LOCAL = threading.local()     # .inline: this thread runs run_beside's foreground


def worker_count() -> int:
    """Threads :func:`map_threads` uses: the ``EMC_THREADS`` environment variable, else the
    number of CPUs (at most 8); 1 on the thread running :func:`run_beside`'s foreground."""
    import os

    if getattr(_LOCAL, "inline", False):
        return 1
    env = os.environ.get("EMC_THREADS", "").strip()
    if env:
        try:
            return max(1, int(env))
        except ValueError:
            raise ValueError(f"EMC_THREADS must be a whole number, got {env!r}") from None
    return max(1, min(8, os.cpu_count() or 1))


def map_threads(fn, items) -> list:
    """``[fn(x) for x in items]``, evaluated on a shared thread pool, results in order.

    Core's per-camera work (rasterising a depth map, sampling the patches of one view) is
    numpy and OpenCV code that releases the GIL for most of its time, so cameras run in
    parallel on the machine's cores. With one worker (``EMC_THREADS=1``) it is a plain loop.
    Exceptions propagate as from the loop (the first one, in item order). Called from one of
    the pool's own threads, or from inside ``fn`` (nested), it is a plain loop too: the outer
    call's items already keep the workers busy, and a worker waiting for its own pool could
    wait for ever.

    The calling thread takes items too, beside ``worker_count() - 1`` of the pool's threads:
    each of them takes the next item not yet taken until none is left. That is one task per
    helper thread rather than one per item, and no thread that only waits: on the 2-core
    benchmark machine one call's cameras ran on two threads (the caller and one helper)
    instead of two helpers and a waiting caller, with fewer of the GIL's hand-overs between
    threads (docs/method.md has the measurement).
    """
    items = list(items)
    workers = worker_count()
    n = min(workers, len(items))
    if (n <= 1 or getattr(_LOCAL, "mapping", False)
            or threading.current_thread().name.startswith("emc-core")):
        return [fn(x) for x in items]
    pool = _pool(workers)
    results = [None] * len(items)
    failed = {}
    taken = itertools.count()          # next() on it is atomic under the GIL

    def drain():
        while not failed:
            i = next(taken)
            if i >= len(items):
                return
            try:
                results[i] = fn(items[i])
            except BaseException as e:   # noqa: BLE001  (re-raised below, in item order)
                failed[i] = e

    helpers = [pool.submit(drain) for _ in range(n - 1)]
    _LOCAL.mapping = True
    try:
        drain()
    finally:
        _LOCAL.mapping = False
        for h in helpers:
            h.result()
    if failed:
        # the plain loop would have raised the first failing item's error; items after it
        # may have run here, items before it all ran
        raise failed[min(failed)]
    return results


def _pool(n: int):
    """The shared pool of ``n`` threads (made again when ``n`` changes)."""
    global _POOL, _POOL_SIZE
    if _POOL is None or _POOL_SIZE != n:
        from concurrent.futures import ThreadPoolExecutor

        if _POOL is not None:
            _POOL.shutdown(wait=False)
        _POOL = ThreadPoolExecutor(max_workers=n, thread_name_prefix="emc-core")
        _POOL_SIZE = n
    return _POOL


def map_blocks(fn, n: int, min_block: int) -> list:
    """``fn(a, b)`` for contiguous ranges ``a:b`` covering ``range(n)`` in order, one range
    per worker thread (:func:`map_threads`) but none shorter than ``min_block`` (one range
    when ``n < 2 min_block``): for row-wise work whose rows do not depend on each other, so
    that the results concatenated in order are those of one call over all rows."""
    n = int(n)
    parts = max(1, min(worker_count(), n // max(1, int(min_block))))
    return map_threads(lambda k: fn(k * n // parts, (k + 1) * n // parts), range(parts))


_BESIDE = None


def run_beside(background, foreground):
    """``(background(), foreground())``, the first on a helper thread while the caller's
    thread runs the second (one after the other with one worker, ``EMC_THREADS=1``). The
    foreground runs single-threaded (:func:`worker_count` is 1 there); the background may
    spread over the shared pool.

    For two independent pieces of numpy / OpenCV work that each leave a core idle: the
    tracker runs a frame's motion flow beside the sampling of the textures of t. (F_e, spread
    over the cameras, beside the other forces was slower than one after the other: numpy's
    many short operations then contend for the GIL; docs/method.md has the figures.) An
    exception from either is raised once both have finished, the background's first.

    Examples
    --------
    >>> run_beside(lambda: 1 + 1, lambda: "b")
    (2, 'b')
    """
    global _BESIDE
    if worker_count() <= 1 or threading.current_thread().name.startswith("emc-beside"):
        return background(), foreground()      # (nested: the helper thread is busy with us)
    if _BESIDE is None:
        from concurrent.futures import ThreadPoolExecutor

        _BESIDE = ThreadPoolExecutor(max_workers=1, thread_name_prefix="emc-beside")
    fut = _BESIDE.submit(background)
    # the foreground keeps to this thread: its own map_threads calls would otherwise queue
    # behind the background's on the shared pool and wait for them
    _LOCAL.inline = True
    try:
        fg = foreground()
    except BaseException:
        fut.result()           # the background's own error first, else the foreground's
        raise
    finally:
        _LOCAL.inline = False
    return fut.result(), fg


class Prefetch:
    """``load(item)`` for each of ``items`` in order, one item ahead, on a background thread.

    The tracker reads and prepares the next frame (images, masks, its visual hull) while the
    current one deforms: that work is file decoding and OpenCV / numpy code that releases the
    GIL, and the deformation leaves part of the machine's cores idle. :meth:`get` returns the
    result for an item (waiting for it if needed; an exception raised by ``load`` is raised
    there, for that item only) and starts loading the item after it. With one worker
    (``EMC_THREADS=1``) nothing runs ahead: :meth:`get` calls ``load`` itself.

    Use as a context manager; leaving it drops a pending load without waiting for it.

    Examples
    --------
    >>> with Prefetch(lambda x: x * x, [1, 2, 3]) as ahead:
    ...     [ahead.get(x) for x in (1, 2, 3)]
    [1, 4, 9]
    """

    def __init__(self, load, items):
        self._load = load
        self._items = list(items)
        self._pending = {}
        self._pool = None
        if worker_count() > 1 and self._items:
            from concurrent.futures import ThreadPoolExecutor

            self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="emc-prefetch")

    def _submit(self, item):
        if self._pool is not None and item not in self._pending:
            self._pending[item] = self._pool.submit(self._load, item)

    def start(self):
        """Begin loading the first item (before the caller's own work on something else)."""
        if self._items:
            self._submit(self._items[0])
        return self

    def get(self, item):
        """The loaded ``item``; the next item of the sequence starts loading."""
        fut = self._pending.pop(item, None)
        try:
            pos = self._items.index(item)
        except ValueError:
            pos = -1
        if 0 <= pos < len(self._items) - 1:
            self._submit(self._items[pos + 1])
        return fut.result() if fut is not None else self._load(item)

    def close(self):
        if self._pool is not None:
            for fut in self._pending.values():
                fut.cancel()
            self._pending.clear()
            self._pool.shutdown(wait=False)
            self._pool = None

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.close()
        return False
