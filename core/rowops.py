"""Reductions along the short axis of narrow arrays, such as (n, 3) points, done column by column.

numpy reduces an (n, 3) array along either axis with an inner loop three elements long, which
is several times slower than reducing its columns: at 35,000 points, ``np.linalg.norm(x,
axis=1)`` took 0.87 ms against 0.15 ms summed by columns, ``(hi - lo).max(axis=1)`` on 68,000
faces 3.3 against 0.19 ms, and ``lo.min(axis=0)`` 2.4 against 0.13 ms (one thread, AMD EPYC
host, numpy 1.26). The tracker makes thousands of these calls per frame, most of them on the
main thread.

Each function gives the same values as the numpy call it replaces, bit for bit. Minima,
maxima and logical reductions are exact whatever the order. ``np.add.reduce`` along a row of
up to seven elements adds them from left to right, ``((x0 + x1) + x2) ...``. Pairwise
summation starts at eight, so the sums here fall back to numpy for wider rows.
``tests/test_rowops.py`` checks all of this against numpy.
"""

from __future__ import annotations

import numpy as np

#: widest row summed column by column (numpy's pairwise summation starts at 8 elements)
_MAX_SEQUENTIAL = 7


def row_sq(x) -> np.ndarray:
    """``np.sum(x * x, axis=1)`` of a 2-D array, bit for bit."""
    x = np.asarray(x)
    if x.ndim != 2 or x.shape[1] > _MAX_SEQUENTIAL or x.shape[1] == 0:
        return np.add.reduce(x * x, axis=1)
    c = x[:, 0]
    s = c * c
    for j in range(1, x.shape[1]):
        c = x[:, j]
        s += c * c
    return s


def row_norms(x, keepdims: bool = False) -> np.ndarray:
    """``np.linalg.norm(x, axis=1)`` of a real 2-D array, bit for bit."""
    n = np.sqrt(row_sq(x))
    return n[:, None] if keepdims else n


def _row_fold(x, op, reduce, dtype=None) -> np.ndarray:
    """``reduce(x, axis=1)`` of a 2-D array as ``op`` folded over its columns, left to right
    (numpy's own reduction for anything else, and for rows without columns)."""
    x = np.asarray(x)
    if x.ndim != 2 or x.shape[1] == 0:
        return reduce(x, axis=1)
    out = x[:, 0].astype(x.dtype if dtype is None else dtype)      # a copy
    for j in range(1, x.shape[1]):
        op(out, x[:, j], out=out)
    return out


def row_max(x) -> np.ndarray:
    """``x.max(axis=1)`` of a 2-D array."""
    return _row_fold(x, np.maximum, np.max)


def row_min(x) -> np.ndarray:
    """``x.min(axis=1)`` of a 2-D array."""
    return _row_fold(x, np.minimum, np.min)


def row_all(b) -> np.ndarray:
    """``b.all(axis=1)`` of a 2-D array."""
    return _row_fold(b, np.logical_and, np.all, bool)


def row_any(b) -> np.ndarray:
    """``b.any(axis=1)`` of a 2-D array."""
    return _row_fold(b, np.logical_or, np.any, bool)


def column_min(x) -> np.ndarray:
    """``x.min(axis=0)`` of a 2-D array with at least one row."""
    x = np.asarray(x)
    if x.ndim != 2 or len(x) == 0:
        return x.min(axis=0)
    return np.array([x[:, j].min() for j in range(x.shape[1])], dtype=x.dtype)


def column_max(x) -> np.ndarray:
    """``x.max(axis=0)`` of a 2-D array with at least one row."""
    x = np.asarray(x)
    if x.ndim != 2 or len(x) == 0:
        return x.max(axis=0)
    return np.array([x[:, j].max() for j in range(x.shape[1])], dtype=x.dtype)


def cross3(a, b) -> np.ndarray:
    """``np.cross(a, b)`` of vectors along the last axis, bit for bit.

    With three components on both sides the same products and differences as numpy's (``a1 b2
    - a2 b1``, ...), written into the output's columns without numpy's axis moves and
    temporaries: 0.15 ms against 1.07 ms for 20,000 pairs. Other shapes go to ``np.cross``."""
    a = np.asarray(a)
    b = np.asarray(b)
    if a.ndim == 0 or b.ndim == 0 or a.shape[-1] != 3 or b.shape[-1] != 3:
        return np.cross(a, b)
    out = np.empty(np.broadcast_shapes(a.shape, b.shape), np.promote_types(a.dtype, b.dtype))
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    np.multiply(a1, b2, out=out[..., 0])
    out[..., 0] -= a2 * b1
    np.multiply(a2, b0, out=out[..., 1])
    out[..., 1] -= a0 * b2
    np.multiply(a0, b1, out=out[..., 2])
    out[..., 2] -= a1 * b0
    return out


def _row_op(op, x, c) -> np.ndarray:
    x = np.asarray(x)
    c = np.asarray(c)
    if x.ndim != 2 or c.ndim != 1 or len(c) != len(x):
        return op(x, c[:, None])
    out = np.empty(x.shape, np.result_type(x, c))
    for j in range(x.shape[1]):
        op(x[:, j], c, out=out[:, j])
    return out


def scale_rows(x, c) -> np.ndarray:
    """``x * c[:, None]``: each row of a 2-D ``x`` times its entry of ``c`` (n,), bit for bit.

    A column at a time; the broadcast's inner loop is a row long (0.74 against 0.11 ms at
    35,000 rows of 3)."""
    return _row_op(np.multiply, x, c)


def divide_rows(x, c) -> np.ndarray:
    """``x / c[:, None]``: each row of a 2-D ``x`` divided by its entry of ``c`` (n,), bit
    for bit (a column at a time, as :func:`scale_rows`). Division by zero gives numpy's inf
    or nan, with numpy's warnings."""
    return _row_op(np.divide, x, c)


def zero_rows(x, rows) -> np.ndarray:
    """``np.where(rows[:, None], 0.0, x)`` for a 2-D float ``x`` and a boolean ``rows`` (n,):
    a copy of ``x`` with those rows zero."""
    out = np.array(x, dtype=np.result_type(np.asarray(x), 0.0))
    out[np.asarray(rows, bool)] = 0.0
    return out


def unit_rows(x) -> np.ndarray:
    """The rows of a 2-D ``x`` divided by their lengths, zero where the length is not positive
    (``np.where(norm > 0, x / norm, 0.0)`` bit for bit, a column at a time)."""
    norm = row_norms(x)
    with np.errstate(invalid="ignore", divide="ignore"):
        out = divide_rows(x, norm)
    out[~(norm > 0)] = 0.0
    return out


def repeat_index(counts) -> np.ndarray:
    """``np.repeat(np.arange(len(counts)), counts)``: index ``i`` repeated ``counts[i]`` times.

    ``counts`` are whole numbers of at least 0. ``np.repeat`` copies element by element with
    the GIL held, so on the thread pool the other threads wait for it. Here one count of the
    segments ending at each position (``np.bincount``) and its running sum give the same
    indices with the GIL released: another thread kept 0.95 of its pace beside a loop of
    these against 0.05 beside ``np.repeat`` (40,000 counts of 0 to 7, AMD EPYC host), at
    about the same single-threaded speed. ``values[repeat_index(counts)]`` is
    ``np.repeat(values, counts, axis=0)``.

    Examples
    --------
    >>> repeat_index([2, 0, 1, 3]).tolist()
    [0, 0, 2, 3, 3, 3]
    """
    counts = np.asarray(counts)
    if counts.ndim != 1:
        raise ValueError(f"counts must be 1-D, got shape {counts.shape}")
    if len(counts) == 0:
        return np.zeros(0, np.intp)
    if counts.min() < 0:
        raise ValueError("counts must not be negative")
    ends = np.cumsum(counts, dtype=np.intp)
    total = int(ends[-1])
    if total == 0:
        return np.zeros(0, np.intp)
    return np.cumsum(np.bincount(ends[:-1], minlength=total)[:total])
