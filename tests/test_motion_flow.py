"""Motion flow (Eq. 7): Burr-style registration of the mesh at t to the visual hull at t+1."""
import time

import numpy as np
import pytest
from scipy.spatial import cKDTree

from elastic_mesh_capture.core.mesh import icosphere
from elastic_mesh_capture.core.motion_flow import (FlowTarget, MotionFlowError, flow_target,
                                                    hull_support, motion_flow, point_normals,
                                                    point_spacing)


def _surface(n, rng):
    """Random samples of a closed bumpy ellipsoid (shape features at several scales)."""
    u = rng.normal(size=(n, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    return u * _radius(u)[:, None] * [0.5, 0.35, 1.0]


def _radius(u):
    return (1 + 0.12 * np.sin(4 * u[:, 0] + 1) * np.cos(3 * u[:, 1])
            + 0.1 * np.sin(5 * u[:, 2] + 2 * u[:, 0]) + 0.08 * u[:, 0] ** 3)


def _rot(axis, deg):
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    t = np.deg2rad(deg)
    return np.eye(3) + np.sin(t) * K + (1 - np.cos(t)) * K @ K


def _rigid(P):
    return P @ _rot([0.3, 1, 0.2], 6).T + [0.03, -0.02, 0.04]


def _bend(P):
    out = P.copy()
    out[:, 0] += 0.06 * np.sin(2.5 * P[:, 2])
    out[:, 1] += 0.04 * np.cos(2 * P[:, 0] + P[:, 2])
    return out


@pytest.fixture(scope="module")
def clouds():
    rng = np.random.default_rng(1)
    X = _surface(6000, rng)
    Ys = _surface(6000, rng)            # sampled independently: no point corresponds
    dense = _surface(100000, rng)
    return X, Ys, dense, point_spacing(X)


@pytest.mark.parametrize("name, warp, rel", [
    ("rigid", _rigid, 0.2),
    ("bend", _bend, 0.3),
    ("rigid+bend", lambda P: _bend(_rigid(P)), 0.25),
])
def test_recovers_known_motion(clouds, name, warp, rel):
    X, Ys, dense, h = clouds
    Y, truth = warp(Ys), warp(X)
    starts, ends, info = motion_flow(X, Y)
    assert np.array_equal(starts, X)
    err = np.linalg.norm(ends - truth, axis=1)
    motion = np.linalg.norm(truth - X, axis=1)
    assert motion.mean() > 4 * h                          # the motion is not trivial
    assert err.mean() < rel * motion.mean(), (name, err.mean() / motion.mean())
    # no point moves wildly: worst error well below the worst motion, no overshoot
    assert err.max() < 0.8 * motion.max()
    assert np.linalg.norm(ends - starts, axis=1).max() < 1.3 * motion.max()
    # the ends lie on the target surface (to a fraction of the sampling)
    on_surface = cKDTree(warp(dense)).query(ends)[0]
    assert on_surface.mean() < 0.5 * h
    assert info["residual"][-1] < info["residual"][0]


def test_no_motion_stays_put(clouds):
    X, Ys, dense, h = clouds
    _, ends, _ = motion_flow(X, Ys)                         # same surface, other samples
    assert np.linalg.norm(ends - X, axis=1).mean() < 0.5 * h


def test_scale_invariant(clouds):
    X, Ys, _, _ = clouds
    Y = _rigid(Ys)
    _, e1, _ = motion_flow(X, Y)
    _, e2, info = motion_flow(X * 1000.0, Y * 1000.0)
    assert info["spacing"] == pytest.approx(1000 * point_spacing(X))
    np.testing.assert_allclose(e2 / 1000.0, e1, atol=1e-6 * np.ptp(X))


def test_mesh_graph_smoothing_and_different_counts():
    """With faces, the fine smoothing runs on the mesh's edges; M != N works."""
    V, F = icosphere(4)
    V = V * [0.6, 0.4, 1.0]
    rng = np.random.default_rng(3)
    Y = rng.normal(size=(4000, 3))
    Y /= np.linalg.norm(Y, axis=1, keepdims=True)
    t = np.array([0.03, 0.02, -0.02])
    Y = Y * [0.6, 0.4, 1.0] + t
    _, ends, _ = motion_flow(V, Y, F)
    d = (ends - V).mean(axis=0)
    assert np.linalg.norm(d - t) < 0.25 * np.linalg.norm(t), d


def test_point_normals_of_a_sphere():
    V, _ = icosphere(3)
    n = point_normals(V)
    np.testing.assert_allclose(np.abs(np.einsum("ij,ij->i", n, V)), 1.0, atol=1e-2)


def test_bad_input_is_named():
    with pytest.raises(MotionFlowError, match="X must be an"):
        motion_flow(np.zeros((5, 2)), np.zeros((5, 3)))
    with pytest.raises(MotionFlowError, match="Y holds non-finite"):
        motion_flow(np.random.rand(50, 3), np.full((50, 3), np.nan))
    V, F = icosphere(1)
    with pytest.raises(MotionFlowError, match="face indices"):
        motion_flow(V, V, F + 100)


def _dented(V, F):
    """An ellipsoid mesh with a dent on its +x side (a concavity the hull bridges) and the
    ellipsoid without it (the hull)."""
    r = np.linalg.norm(V, axis=1, keepdims=True)
    U = V / r
    hull = U * [0.6, 0.4, 1.0]
    dent = np.clip((U[:, 0] - 0.8) / 0.2, 0, 1) ** 2           # 0 outside the cap around +x
    return hull * (1 - 0.25 * dent)[:, None], dent > 0.05, hull


def test_support_lets_concave_points_move_with_their_neighbours():
    """Registered to a translated hull that bridges their dent, unsupported points move with
    the translation; with plain registration they are dragged onto the bridge."""
    V, F = icosphere(4)
    X, in_dent, hull = _dented(V, F)
    t = np.array([0.0, 0.03, 0.02])
    Y = hull + t                                                 # the hull of t+1: no dent
    sup, frac = hull_support(X, hull, F, tolerance=0.2 * point_spacing(X),
                             inside=np.ones(len(X), bool))
    off = sup == 0
    deep = np.linalg.norm(X - hull, axis=1) > 0.5 * np.linalg.norm(X - hull, axis=1).max()
    assert np.all(in_dent[off]) and np.all(off[deep])           # the dent, and all its floor
    assert 0.8 < frac < 1.0
    _, e_plain, _ = motion_flow(X, Y, F)
    _, e_sup, _ = motion_flow(X, Y, F, support=sup)
    err_plain = np.linalg.norm(e_plain[off] - (X[off] + t), axis=1).mean()
    err_sup = np.linalg.norm(e_sup[off] - (X[off] + t), axis=1).mean()
    assert err_sup < 0.5 * err_plain, (err_sup, err_plain)
    assert err_sup < 0.5 * np.linalg.norm(t)
    # the supported points are registered as well as before
    on = ~off
    assert np.linalg.norm(e_sup[on] - (X[on] + t), axis=1).mean() < 0.3 * np.linalg.norm(t)


def test_hull_support_keeps_points_outside_the_hull():
    """A point outside the hull contradicts a silhouette: it keeps its matches however far it
    is; a point deep inside loses them; too few supported points turn the support off."""
    V, F = icosphere(3)
    X = np.vstack([V * 1.0, V[:5] * 0.5, V[:5] * 1.5])           # on, inside, outside
    inside = np.r_[np.ones(len(V) + 5, bool), np.zeros(5, bool)]
    sup, frac = hull_support(X, V, F, tolerance=0.01, inside=inside)
    assert np.all(sup[:len(V)] == 1) and np.all(sup[len(V):len(V) + 5] == 0)
    assert np.all(sup[len(V) + 5:] == 1)
    assert frac == pytest.approx((len(V) + 5) / len(X))
    none, frac = hull_support(V * 0.5, V, F, tolerance=0.01)
    assert none is None and frac == 0.0
    with pytest.raises(MotionFlowError, match="tolerance must be > 0"):
        hull_support(X, V, F, tolerance=0.0)
    with pytest.raises(MotionFlowError, match="support must be a finite"):
        motion_flow(V, V, F, support=np.ones(3))
    with pytest.raises(MotionFlowError, match="zero for every point"):
        motion_flow(V, V, F, support=np.zeros(len(V)))


def test_a_target_built_ahead_gives_the_same_flow(clouds):
    """The tracker builds the target's tree and normals while reading the frame ahead
    (flow_target): the flow and its support are those from the plain arrays, bit for bit."""
    from elastic_mesh_capture.core.metrics import triangle_index

    X, Ys, _, _ = clouds
    Y = _bend(Ys)
    target = flow_target(Y)
    assert isinstance(target, FlowTarget) and target.points.shape == Y.shape
    np.testing.assert_array_equal(target.normals, point_normals(Y))
    s0, e0, i0 = motion_flow(X, Y, iterations=6)
    s1, e1, i1 = motion_flow(X, target, iterations=6)
    assert np.array_equal(s0, s1) and np.array_equal(e0, e1) and i0["residual"] == i1["residual"]
    assert np.abs(e0 - s0).max() > 0.01                        # the flow does move points
    V, F = icosphere(3)
    X2 = np.vstack([V, V[:5] * 0.5])
    plain = hull_support(X2, V, F, tolerance=0.01)
    kept = hull_support(X2, V, F, tolerance=0.01, index=triangle_index(V, F))
    assert np.array_equal(plain[0], kept[0]) and plain[1] == kept[1] and plain[0].min() == 0


def test_scales_to_35k_points():
    """35,000 x 35,000 points with no dense matrix; see the report for the median timing."""
    rng = np.random.default_rng(5)
    X = _surface(35000, rng)
    Y = _rigid(_surface(35000, rng))
    t = time.perf_counter()
    _, ends, info = motion_flow(X, Y)
    elapsed = time.perf_counter() - t
    assert np.all(np.isfinite(ends))
    err = np.linalg.norm(ends - _rigid(X), axis=1).mean()
    assert err < 0.2 * np.linalg.norm(_rigid(X) - X, axis=1).mean()
    assert elapsed < 30.0          # generous: the shared 2-core test machine is often loaded


def test_more_damping_recovers_less_of_a_rotation(clouds):
    """``damping`` (the tracker's ``flow_damping``) shrinks the coarse rigid increments in weakly
    constrained directions, and with them some of a real rotation: what its docstring says."""
    X, Ys, _, _ = clouds
    Y, truth = _rigid(Ys), _rigid(X)
    rel = {}
    for d in (0.05, 0.5):
        ends = motion_flow(X, Y, damping=d)[1]
        rel[d] = np.linalg.norm(ends - truth, axis=1).mean() / np.linalg.norm(truth - X, axis=1).mean()
    assert rel[0.05] < 0.2 and rel[0.5] > 1.5 * rel[0.05], rel
