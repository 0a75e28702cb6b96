"""core.rowops gives numpy's own reductions bit for bit (the tracker's results depend on it)."""

import numpy as np
import pytest

from elastic_mesh_capture.core import rowops as R


def _wide_range(shape, dtype, seed):
    """Values over many orders of magnitude and both signs, so that a different order of
    addition would round differently somewhere."""
    rng = np.random.default_rng(seed)
    x = rng.standard_normal(shape) * np.exp(4.0 * rng.standard_normal(shape))
    return x.astype(dtype)


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
@pytest.mark.parametrize("cols", [1, 2, 3, 4, 7, 8, 9])
def test_row_sums_of_squares_and_norms_match_numpy_bit_for_bit(dtype, cols):
    x = _wide_range((20_000, cols), dtype, cols)
    assert np.array_equal(R.row_sq(x), np.sum(x ** 2, axis=1))
    assert np.array_equal(R.row_norms(x), np.linalg.norm(x, axis=1))
    assert np.array_equal(R.row_norms(x, keepdims=True), np.linalg.norm(x, axis=1, keepdims=True))
    # strided input (a column slice of a wider array), as the callers pass
    w = _wide_range((5_000, cols + 2), dtype, 100 + cols)[:, 1:cols + 1]
    assert np.array_equal(R.row_sq(w), np.add.reduce(w * w, axis=1))


def test_column_by_column_sums_are_not_pairwise_sums():
    """The left-to-right order the module relies on is what numpy does for short rows: the
    other grouping gives different bits on these values (so the test above can fail)."""
    x = _wide_range((20_000, 3), np.float64, 7)
    s = x * x
    right = s[:, 0] + (s[:, 1] + s[:, 2])
    assert not np.array_equal(right, np.add.reduce(s, axis=1))
    assert np.array_equal((s[:, 0] + s[:, 1]) + s[:, 2], np.add.reduce(s, axis=1))


def test_minima_maxima_and_logical_rows_match_numpy():
    x = _wide_range((3_000, 3), np.float64, 1)
    x[5, 1] = np.nan                              # NaN propagates as in numpy
    i = np.random.default_rng(2).integers(-50, 50, (3_000, 3))
    for a in (x, i):
        assert np.array_equal(R.row_max(a), a.max(axis=1), equal_nan=a.dtype.kind == "f")
        assert np.array_equal(R.row_min(a), a.min(axis=1), equal_nan=a.dtype.kind == "f")
        assert np.array_equal(R.column_max(a), a.max(axis=0), equal_nan=a.dtype.kind == "f")
        assert np.array_equal(R.column_min(a), a.min(axis=0), equal_nan=a.dtype.kind == "f")
        assert R.column_min(a).dtype == a.min(axis=0).dtype
    b = np.random.default_rng(3).random((3_000, 9)) > 0.1
    assert np.array_equal(R.row_all(b), b.all(axis=1))
    assert np.array_equal(R.row_any(b), b.any(axis=1))
    assert np.array_equal(R.row_any(~b), (~b).any(axis=1))
    assert R.row_all(b).sum() not in (0, len(b))      # both outcomes occur
    # no columns or no rows: numpy's own answer (or its error)
    assert np.array_equal(R.row_all(np.zeros((4, 0), bool)), np.ones(4, bool))
    with pytest.raises(ValueError):
        R.column_min(np.zeros((0, 3)))


def test_cross_matches_numpy_bit_for_bit():
    rng = np.random.default_rng(4)
    a, b = _wide_range((10_000, 3), np.float64, 5), _wide_range((10_000, 3), np.float64, 6)
    assert np.array_equal(R.cross3(a, b), np.cross(a, b))
    # broadcasting one vector, other batch shapes, float32, integers
    assert np.array_equal(R.cross3(a, b[0]), np.cross(a, b[0]))
    assert np.array_equal(R.cross3(a[:, None, :], b[None, :4, :]), np.cross(a[:, None, :], b[None, :4, :]))
    f = a.astype(np.float32)
    assert np.array_equal(R.cross3(f, b), np.cross(f, b)) and R.cross3(f, b).dtype == np.float64
    i, j = rng.integers(-9, 9, (50, 3)), rng.integers(-9, 9, (50, 3))
    assert np.array_equal(R.cross3(i, j), np.cross(i, j))
    # two-component vectors are numpy's business
    assert np.array_equal(R.cross3(a[:, :2], b[:, :2]), np.cross(a[:, :2], b[:, :2]))


def test_row_scaling_division_and_zeroing_match_the_broadcasts():
    x = _wide_range((8_000, 3), np.float64, 8)
    c = _wide_range((8_000,), np.float64, 9)
    c[:3] = [0.0, -0.0, np.nan]
    f = x.astype(np.float32)
    with np.errstate(divide="ignore", invalid="ignore"):
        for a in (x, f, x[:, :2]):
            assert np.array_equal(R.scale_rows(a, c), a * c[:, None], equal_nan=True)
            assert np.array_equal(R.divide_rows(a, c), a / c[:, None], equal_nan=True)
            assert R.divide_rows(a, c).dtype == (a / c[:, None]).dtype
    rows = c > 0
    z = R.zero_rows(x, rows)
    assert np.array_equal(z, np.where(rows[:, None], 0.0, x)) and z is not x
    assert np.signbit(R.zero_rows(-x, rows)[rows]).sum() == 0          # +0.0 as np.where gives
    i = np.arange(12).reshape(4, 3)
    assert np.array_equal(R.zero_rows(i, [True, False, True, False]),
                          np.where(np.array([True, False, True, False])[:, None], 0.0, i))


def test_unit_rows_match_the_where_form_and_zero_the_rows_without_length():
    x = _wide_range((6_000, 3), np.float64, 10)
    x[:3] = [[0.0, 0.0, 0.0], [np.nan, 1.0, 0.0], [-0.0, 0.0, 0.0]]
    norm = np.linalg.norm(x, axis=1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        ref = np.where(norm > 0, x / norm, 0.0)
    u = R.unit_rows(x)
    assert np.array_equal(u, ref) and not np.signbit(u[:3]).any()
    assert np.allclose(np.linalg.norm(u[3:], axis=1), 1.0)


@pytest.mark.parametrize("dtype", [np.int64, np.int32, np.uint8])
def test_repeat_index_is_numpys_repeat_of_the_positions(dtype):
    rng = np.random.default_rng(4)
    for n, hi in [(1, 3), (7, 2), (1_000, 5), (20_000, 9)]:
        c = rng.integers(0, hi, n).astype(dtype)
        c[:2] = 0                                   # leading and trailing empty segments
        c[-1] = 0
        ref = np.repeat(np.arange(n), c)
        got = R.repeat_index(c)
        assert np.array_equal(got, ref) and got.dtype == ref.dtype
        v = rng.standard_normal((n, 3))
        assert np.array_equal(v[got], np.repeat(v, c, axis=0))
    assert R.repeat_index([]).tolist() == [] and R.repeat_index([0, 0]).tolist() == []
    assert R.repeat_index([0, 0, 3, 0]).tolist() == [2, 2, 2]
    with pytest.raises(ValueError, match="negative"):
        R.repeat_index([2, -1, 1])
    with pytest.raises(ValueError, match="1-D"):
        R.repeat_index([[1, 2]])
