"""Vertex classification (Sec. 2.3): rigid clusters, Horn fits, texture significance, Eq. (14)."""
import time

import numpy as np
import pytest

from elastic_mesh_capture.core.classify import (ClassifyError, classify_motion, fit_rigid,
                                                min_gradient_strength, propagate_forces,
                                                propagation_plan, rigidify, stiffen_springs,
                                                surface_graph,
                                                texture_significance)
from elastic_mesh_capture.core.mesh import edges, geodesic_distances, icosphere


def _rot(axis, deg):
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    t = np.deg2rad(deg)
    return np.eye(3) + np.sin(t) * K + (1 - np.cos(t)) * K @ K


def _kabsch(P, Q):
    p, q = P.mean(0), Q.mean(0)
    U, _, Vt = np.linalg.svd((P - p).T @ (Q - q))
    D = np.diag([1, 1, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    return R, q - R @ p


# -- fit_rigid ---------------------------------------------------------------------------------
def test_horn_recovers_rotation_and_matches_kabsch():
    rng = np.random.default_rng(0)
    for trial in range(20):
        P = rng.normal(size=(30, 3))
        R0 = _rot(rng.normal(size=3), rng.uniform(0, 180))
        t0 = rng.normal(size=3)
        Q = P @ R0.T + t0
        R, t = fit_rigid(P, Q)
        np.testing.assert_allclose(R, R0, atol=1e-9)
        np.testing.assert_allclose(t, t0, atol=1e-9)
        Qn = Q + 0.05 * rng.normal(size=Q.shape)          # noisy: both optimal, must agree
        R1, t1 = fit_rigid(P, Qn)
        R2, t2 = _kabsch(P, Qn)
        np.testing.assert_allclose(R1, R2, atol=1e-8)
        np.testing.assert_allclose(t1, t2, atol=1e-8)


def test_horn_never_returns_a_reflection():
    rng = np.random.default_rng(1)
    P = rng.normal(size=(40, 3))
    Q = P * [1, 1, -1]                                     # a mirror image
    R, t = fit_rigid(P, Q)
    assert np.linalg.det(R) == pytest.approx(1.0)
    Rk, tk = _kabsch(P, Q)                                  # Kabsch with the det correction
    np.testing.assert_allclose(R, Rk, atol=1e-8)


def test_horn_weights():
    rng = np.random.default_rng(2)
    P = rng.normal(size=(20, 3))
    Q = P @ _rot([0, 0, 1], 30).T
    Q[:5] += 10.0                                           # outliers with zero weight
    w = np.ones(20)
    w[:5] = 0
    R, t = fit_rigid(P, Q, w)
    np.testing.assert_allclose(R, _rot([0, 0, 1], 30), atol=1e-9)
    with pytest.raises(ClassifyError):
        fit_rigid(P, Q, -w)


# -- classify_motion ------------------------------------------------------------------------
def _two_parts_scene():
    """A static torso (a grid), a rigidly rotating arm, a bending tail, all separated."""
    g = np.stack(np.meshgrid(np.arange(20), np.arange(20), [0.0]), -1).reshape(-1, 3) * 0.1
    torso = g.copy()
    arm = g[:150] + [3.0, 0, 0]
    tail = g[:200] + [0, 3.0, 0]
    starts = np.vstack([torso, arm, tail])
    R = _rot([0.2, 0.3, 1], 8)
    c = arm.mean(0)
    arm_end = (arm - c) @ R.T + c + [0.15, 0.1, 0.05]
    x = tail[:, 0] - tail[:, 0].min()
    tail_end = tail + np.stack([np.zeros_like(x), np.zeros_like(x), 0.3 * x ** 2], 1)
    ends = np.vstack([torso + 0.001, arm_end, tail_end])
    return starts, ends, len(torso), len(arm), len(tail)


def test_classify_finds_the_rigid_part_only():
    starts, ends, nt, na, nl = _two_parts_scene()
    labels, R, t = classify_motion(starts, ends, return_fits=True)
    assert np.all(labels[:nt] == -1)                         # too short: non-rigid
    arm = labels[nt:nt + na]
    assert np.all(arm == 0)                                  # one cluster, the biggest
    assert labels.max() == 0                                 # the bending tail is rejected
    assert np.all(labels[nt + na:] == -1)
    np.testing.assert_allclose(R[0], _rot([0.2, 0.3, 1], 8), atol=1e-9)


def test_classify_splits_by_direction_and_drops_small_clusters():
    g = np.stack(np.meshgrid(np.arange(20), np.arange(10), [0.0]), -1).reshape(-1, 3) * 0.1
    starts = g
    left = g[:, 0] < 0.95
    ends = starts + np.where(left[:, None], [0.3, 0, 0], [0, 0.3, 0])   # two directions, touching
    labels = classify_motion(starts, ends)
    assert len(np.unique(labels[left])) == 1 and len(np.unique(labels[~left])) == 1
    assert labels[left][0] != labels[~left][0] and labels.min() >= 0
    labels = classify_motion(starts, ends, min_cluster_size=150)
    assert np.all(labels == -1)


def test_rigidify_replaces_cluster_ends():
    starts, ends, nt, na, nl = _two_parts_scene()
    labels = classify_motion(starts, ends)
    rng = np.random.default_rng(4)
    noisy = ends + np.where((labels >= 0)[:, None], 0.01 * rng.normal(size=ends.shape), 0)
    out = rigidify(starts, noisy, labels)
    np.testing.assert_array_equal(out[labels < 0], noisy[labels < 0])
    arm = labels == 0
    R, t = fit_rigid(starts[arm], noisy[arm])
    np.testing.assert_allclose(out[arm], starts[arm] @ R.T + t, atol=1e-12)
    assert np.abs(out[arm] - ends[arm]).mean() < np.abs(noisy[arm] - ends[arm]).mean()


def test_stiffen_springs():
    labels = np.array([0, 0, 1, -1, -1])
    springs = np.array([[0, 1], [1, 2], [2, 3], [3, 4], [0, 0]])
    k = stiffen_springs(2.0, springs, labels, factor=10)
    np.testing.assert_array_equal(k, [20.0, 2.0, 2.0, 2.0, 20.0])
    k = stiffen_springs(np.arange(5.0), springs, labels)
    np.testing.assert_array_equal(k, [0.0, 1, 2, 3, 40])
    with pytest.raises(ClassifyError):
        stiffen_springs(1.0, springs + 10, labels)


# -- texture -------------------------------------------------------------------------------
def test_min_gradient_strength_and_significance():
    g = np.array([[5.0, 1.0, 9.0], [4.0, 8.0, 7.0], [3.0, 3.0, 3.0]])
    vis = np.array([[True, False, True], [True, True, True], [False, False, False]])
    np.testing.assert_array_equal(min_gradient_strength(g, vis), [5.0, 4.0, 0.0])
    g0 = np.array([[2.0], [9.0], [6.0]])
    v0 = np.array([[True], [True], [True]])
    np.testing.assert_array_equal(min_gradient_strength(g, vis, g0, v0), [2.0, 4.0, 6.0])
    sig = texture_significance([5.0, 4.0, 0.0], [0.0, 1.0, 0.0], 2.5)
    np.testing.assert_array_equal(sig, [True, False, False])
    assert not texture_significance([5.0], [np.nan], 0.0)[0]
    with pytest.raises(ClassifyError, match="same"):
        min_gradient_strength(g, vis[:, :2])


def test_propagate_forces_eq14():
    V, F = icosphere(3)
    n = len(V)
    rng = np.random.default_rng(0)
    Fp = rng.normal(size=(n, 3))
    sig = np.zeros(n, bool)
    sig[[0, 100]] = True
    mean_edge = np.linalg.norm(V[edges(F)[:, 0]] - V[edges(F)[:, 1]], axis=1).mean()
    radius = 3 * mean_edge
    out, src = propagate_forces(Fp, sig, V, F, radius, return_sources=True)
    D = geodesic_distances(V, F, [0, 100], max_distance=radius, method="edges")
    near = np.isfinite(D).any(0)
    np.testing.assert_array_equal(out[~near], Fp[~near])
    np.testing.assert_array_equal(out[[0, 100]], Fp[[0, 100]])
    j = np.flatnonzero(near & ~sig)
    s = np.where(D[0, j] <= D[1, j], 0, 100)
    np.testing.assert_array_equal(src[j], s)
    dg = np.minimum(D[0, j], D[1, j])
    w = np.exp(-dg / mean_edge)[:, None]
    np.testing.assert_allclose(out[j], w * Fp[s] + (1 - w) * Fp[j], atol=1e-12)
    # nothing significant: unchanged
    np.testing.assert_array_equal(propagate_forces(Fp, np.zeros(n, bool), V, F, radius), Fp)


def test_propagation_plan_reused_for_new_forces():
    """The tracker computes the plan once per significant set and reuses it while the forces
    change: the result equals propagating without a plan, bit for bit."""
    V, F = icosphere(3)
    n = len(V)
    rng = np.random.default_rng(2)
    sig = np.zeros(n, bool)
    sig[rng.choice(n, 40, replace=False)] = True
    G = surface_graph(V, F)
    radius = 3 * G.data.mean()
    plan = propagation_plan(sig, V, F, radius, graph=G)
    for _ in range(3):
        Fp = rng.normal(size=(n, 3))
        out, src = propagate_forces(Fp, sig, V, F, radius, graph=G, plan=plan, return_sources=True)
        ref, ref_src = propagate_forces(Fp, sig, V, F, radius, graph=G, return_sources=True)
        np.testing.assert_array_equal(out, ref)
        np.testing.assert_array_equal(src, ref_src)
        assert not np.array_equal(out, Fp)
    # radius 0: significant vertices lead only themselves, forces unchanged
    out0, src0 = propagate_forces(Fp, sig, V, F, 0.0, plan=propagation_plan(sig, V, F, 0.0),
                                  return_sources=True)
    np.testing.assert_array_equal(out0, Fp)
    np.testing.assert_array_equal(np.flatnonzero(src0 >= 0), np.flatnonzero(sig))
    # a plan made for a larger mesh is refused
    with pytest.raises(ClassifyError, match="plan reaches"):
        propagate_forces(Fp[:10], sig[:10], V[:10], F[:1], radius, plan=plan)
    with pytest.raises(ClassifyError, match="entries"):
        propagation_plan(sig[:5], V, F, radius)


def test_propagate_forces_is_fast_at_35k():
    V, F = icosphere(6)                                     # 40,962 vertices
    rng = np.random.default_rng(1)
    Fp = rng.normal(size=(len(V), 3))
    sig = np.zeros(len(V), bool)
    sig[rng.choice(len(V), 3000, replace=False)] = True
    G = surface_graph(V, F)
    radius = 3 * G.data.mean()
    t = time.perf_counter()
    out = propagate_forces(Fp, sig, V, F, radius, graph=G)
    dt = time.perf_counter() - t
    assert np.all(np.isfinite(out)) and not np.allclose(out, Fp)
    assert dt < 2.0, dt
