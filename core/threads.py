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

__all__ = ["blas_threads", "map_threads", "worker_count"]

#: BLAS threads used inside core's hot loops (see the module docstring).
DEFAULT_BLAS_THREADS = 1


_LIMITED = []          # limits in force from enclosing blas_threads blocks (outermost first)


@contextlib.contextmanager
def blas_threads(limit: int | None = DEFAULT_BLAS_THREADS):
    """Context manager limiting the BLAS thread pools to ``limit`` threads (None: no limit).

    Nested blocks with the same limit (a tracked frame, the deformation inside it) cost
    nothing: only the outermost one asks threadpoolctl, which inspects every loaded library.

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
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:  # optional: only a speed-up
        yield None
        return
    import scipy.linalg  # noqa: F401  (load scipy's own BLAS so that it is limited too)
    with threadpool_limits(limits=int(limit), user_api="blas") as ctl:
        _LIMITED.append(int(limit))
        try:
            yield ctl
        finally:
            _LIMITED.pop()


_POOL = None
_POOL_SIZE = 0


def worker_count() -> int:
    """Threads :func:`map_threads` uses: the ``EMC_THREADS`` environment variable, else the
    number of CPUs (at most 8)."""
    import os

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
    Exceptions propagate as from the loop (the first one, in item order).
    """
    global _POOL, _POOL_SIZE
    items = list(items)
    n = worker_count()
    if n <= 1 or len(items) <= 1:
        return [fn(x) for x in items]
    if _POOL is None or _POOL_SIZE != n:
        from concurrent.futures import ThreadPoolExecutor

        if _POOL is not None:
            _POOL.shutdown(wait=False)
        _POOL = ThreadPoolExecutor(max_workers=n, thread_name_prefix="emc-core")
        _POOL_SIZE = n
    return list(_POOL.map(fn, items))
