"""Each force alone on a synthetic case with a known answer."""
import numpy as np
import pytest

from _sphere_scene import sphere_frame
from elastic_mesh_capture.core.forces import (ForceNormalizer, ForceWeights, View, normalize_max,
                                              total_force)
from elastic_mesh_capture.core.forces.drift import drift_force, line_potential, nearest_lines
from elastic_mesh_capture.core.forces.inertia import inertia_force, local_rotations, predict
from elastic_mesh_capture.core.forces.photometric import photometric_energy, photometric_force
from elastic_mesh_capture.core.forces.repulsive import repulsive_force, ring_neighbourhood
from elastic_mesh_capture.core.forces.silhouette import silhouette_force, silhouette_offsets
from elastic_mesh_capture.core.forces.smoothness import (smoothness_force, spring_energy,
                                                         springs_for_mesh)
from elastic_mesh_capture.core.mesh import edges, icosphere, vertex_normals
from elastic_mesh_capture.core.visibility import contour_generators, visible_vertices


@pytest.fixture(scope="module")
def scene():
    return sphere_frame(8, 1.0, width=200, height=150)


@pytest.fixture(scope="module")
def sphere3():
    return icosphere(3, 1.0)


# -- shared ----------------------------------------------------------------------------------
def test_normalize_max_and_total_force():
    f = np.array([[3.0, 4, 0], [0, 0, 1], [0, 0, 0]])
    g = normalize_max(f)
    assert np.isclose(np.linalg.norm(g, axis=1).max(), 1.0)
    assert np.allclose(g[1], [0, 0, 0.2])
    assert np.all(normalize_max(np.zeros((4, 3))) == 0)
    w = ForceWeights()
    assert w.as_dict()["photometric"] == 0.2 and w.as_dict()["repulsive"] == 0.2
    F = total_force({"photometric": f, "smoothness": 2 * f}, w)
    assert np.allclose(F, (0.2 + 0.15) * g)
    F0 = total_force({"photometric": f, "smoothness": f}, ForceWeights(alpha=0.0))
    assert np.allclose(F0, 0.15 * g)
    with pytest.raises(ValueError, match="unknown force"):
        total_force({"gravity": f})


def test_normalizer_robust_and_running():
    rng = np.random.default_rng(0)
    f = rng.normal(size=(1000, 3))
    f[0] *= 100                                             # an outlier
    nz = ForceNormalizer()
    g = nz("x", f)
    mag = np.linalg.norm(g, axis=1)
    assert np.isclose(mag.max(), 1.0) and np.median(mag) > 0.3   # bulk not crushed by the outlier
    assert np.isclose(ForceNormalizer(100)("x", f)[0] @ ForceNormalizer(100)("x", f)[0], 1.0)
    h = nz("x", f * 0.1)                                     # decays with the force (running max)
    keep = np.linalg.norm(g, axis=1) < 0.999            # not clipped
    assert np.allclose(h[keep], g[keep] * 0.1)


def test_normalizer_clips_exactly_the_vectors_longer_than_the_scale():
    rng = np.random.default_rng(4)
    for pct in (50.0, 95.0, 100.0):
        f = rng.normal(size=(2000, 3)) * rng.lognormal(0, 1, (2000, 1))
        f[:5] = 0.0
        nz = ForceNormalizer(pct)
        g = nz("x", f)
        s = nz.scales["x"]
        want = f / s
        mag = np.sqrt((want * want).sum(1))
        want[mag > 1] /= mag[mag > 1, None]
        assert np.array_equal(g, want), pct
        assert ((mag > 1).sum() == 0) if pct == 100 else ((mag > 1).sum() > 50)   # clipping exercised
    assert np.array_equal(ForceNormalizer()("x", np.zeros((4, 3))), np.zeros((4, 3)))


def test_rows_added_in_ranges_are_the_serial_sums():
    from elastic_mesh_capture.core.forces.photometric import _add_rows
    rng = np.random.default_rng(6)
    n = 1001
    terms = []
    for _ in range(7):
        idx = np.sort(rng.choice(n, rng.integers(1, n), replace=False))
        terms.append((idx, (1.0, rng.normal(size=(len(idx), 4)).astype(np.float32), rng.normal(size=len(idx)))))
    want = [np.zeros(n), np.zeros((n, 4)), np.zeros(n)]
    for idx, vals in terms:
        for t, x in zip(want, vals):
            t[idx] += x
    for parts in (1, 2, 5):
        got = [np.zeros(n), np.zeros((n, 4)), np.zeros(n)]
        _add_rows(got, terms, parts)
        assert all(np.array_equal(a, b) for a, b in zip(got, want)), parts


def test_view_contour_distance_labels(scene):
    m = np.zeros((40, 50), bool)
    m[10:30, 15:35] = True
    cam = scene.views[0].camera.with_(width=50, height=40)
    view = View(cam, np.zeros((40, 50, 3), np.float32), m)
    d, near = view.contour_distance, view.contour_nearest
    assert d[20, 25] == pytest.approx(9.0)                   # 9 px to row 29 / column 34
    assert tuple(near[20, 2]) == (15.0, 20.0)                # left of the box -> its left edge
    assert d[10, 20] == 0 and m[near[5, 5, 1].astype(int), near[5, 5, 0].astype(int)]


def test_view_rejects_bad_sizes(scene):
    cam = scene.views[0].camera
    with pytest.raises(ValueError, match="mask is"):
        View(cam, scene.views[0].image, np.zeros((10, 10), bool))


# -- smoothness ------------------------------------------------------------------------------
def test_smoothness_zero_at_rest_and_restoring(sphere3):
    V, F = sphere3
    S = springs_for_mesh(V, F)
    assert np.abs(smoothness_force(V, S)).max() < 1e-12
    assert spring_energy(V, S) == 0
    V2 = V.copy()
    V2[0] *= 1.2                                            # pull one vertex outwards
    f = smoothness_force(V2, S)
    assert f[0] @ V[0] < 0                                   # pulled back in
    # gradient check: F_i = -dE/dq for the spring part
    h = 1e-6
    for k in range(3):
        Vp = V2.copy(); Vp[0, k] += h
        Vm = V2.copy(); Vm[0, k] -= h
        assert np.isclose(-(spring_energy(Vp, S) - spring_energy(Vm, S)) / (2 * h), f[0, k], rtol=1e-4)
    # stiffer springs in a cluster: proportional force
    S2 = S.stiffened(np.ones(len(V), bool), 3.0)
    assert np.allclose(smoothness_force(V2, S2), 3 * f)
    assert S2.incidence(len(V)) is S.incidence(len(V))       # built once for both
    # damping term
    vel = np.zeros_like(V); vel[5] = [1, 0, 0]
    assert np.allclose(smoothness_force(V, S, vel, 0.5)[5], [-0.5, 0, 0])


# -- drift / inertia -------------------------------------------------------------------------
def test_line_potential_gradients_match_finite_differences():
    rng = np.random.default_rng(1)
    s = rng.normal(size=(50, 3)); e = s + rng.normal(size=(50, 3))
    q = s + 0.5 * (e - s) + 0.3 * rng.normal(size=(50, 3))
    for form in ("paper", "end"):
        E, g = line_potential(q, s, e, form)
        h = 1e-6
        for k in range(3):
            dq = np.zeros(3); dq[k] = h
            num = (line_potential(q + dq, s, e, form)[0] - line_potential(q - dq, s, e, form)[0]) / (2 * h)
            assert np.allclose(num, g[:, k], atol=1e-5)


def test_drift_moves_vertex_along_its_line_to_the_end():
    s = np.array([[0.0, 0, 0], [0, 5, 0]])
    e = np.array([[1.0, 0, 0], [0, 5, 1]])
    q = np.array([[0.2, 0.05, 0.0]])                          # near line 0, slightly off it
    assert nearest_lines(q, s, e)[0] == 0
    for form in ("end", "paper"):
        x = q.copy()
        for _ in range(200):
            f, lines = drift_force(x, s, e, form=form)
            x = x + 0.02 * f
        assert np.allclose(x, [[1.0, 0, 0]], atol=1e-3), form
    # the paper's literal potential is stationary exactly at the start; "end" is not
    f_paper, _ = drift_force(s[:1], s, e, form="paper")
    f_end, _ = drift_force(s[:1], s, e, form="end")
    assert np.allclose(f_paper, 0) and f_end[0, 0] > 0


def test_nearest_lines_exact_on_random_segments():
    rng = np.random.default_rng(2)
    s = rng.uniform(-1, 1, size=(300, 3)); e = s + 0.1 * rng.normal(size=(300, 3))
    q = rng.uniform(-1, 1, size=(200, 3))
    got = nearest_lines(q, s, e, spacing=0.02)
    from elastic_mesh_capture.core.forces.drift import nearest_points_on_segments
    d = np.stack([np.linalg.norm(q - nearest_points_on_segments(q, np.repeat(s[i:i + 1], 200, 0),
                                                                np.repeat(e[i:i + 1], 200, 0))[0], axis=1)
                  for i in range(300)], 1)
    best = d.min(1)
    assert np.allclose(d[np.arange(200), got], best, atol=1e-2)
    assert np.mean(got == d.argmin(1)) > 0.95


def test_nearest_line_reuse_gives_the_fresh_search_answer():
    """FlowLines.nearest(reuse=True) searches again only the points that moved past their
    margin, and answers as a fresh search does: over small moves (most points kept), a jump
    (most searched again) and points whose margin is not positive (searched every time)."""
    from elastic_mesh_capture.core.forces.drift import FlowLines
    rng = np.random.default_rng(0)
    s = rng.random((4000, 3)); e = s + 0.03 * rng.normal(size=(4000, 3))
    lines = FlowLines(s, e)
    q = rng.random((3000, 3))
    assert np.array_equal(lines.nearest(q, reuse=True), lines.nearest(q))
    margin = lines._held[2]
    assert (margin <= 0).any() and (margin > 0).mean() > 0.5
    kept = []
    for step in [0.002] * 6 + [0.05] + [0.002] * 3:
        q = q + step * rng.normal(size=q.shape)
        q0 = lines._held[0].copy()
        got = lines.nearest(q, reuse=True)
        kept.append(np.mean(np.all(lines._held[0] == q0, axis=1)))
        assert np.array_equal(got, lines.nearest(q))
    assert min(kept[:6]) > 0.2 and kept[6] < 0.1
    # another point count searches everything afresh
    assert np.array_equal(lines.nearest(q[:100], reuse=True), lines.nearest(q[:100]))


def test_inertia_pulls_towards_extrapolation():
    prev = np.array([[0.0, 0, 0], [1, 1, 1]])
    cur = np.array([[0.1, 0, 0], [1, 1, 1]])
    assert np.allclose(predict(cur, prev), [[0.2, 0, 0], [1, 1, 1]])
    f = inertia_force(cur, cur, prev)
    assert f[0, 0] > 0 and np.allclose(f[0, 1:], 0) and np.allclose(f[1], 0)
    x = cur.copy()
    for _ in range(100):
        x = x + 0.1 * inertia_force(x, cur, prev)
    assert np.allclose(x[0], [0.2, 0, 0], atol=1e-4)


def _rotation(axis, angle):
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


def test_rotated_prediction_follows_a_swing():
    """A limb swinging about a pivot: each point's velocity turned by the local rotation lands
    on the next position of the swing, where Eq. (10) overshoots outwards along the tangent."""
    V, F = icosphere(3)
    V = V * [0.2, 0.2, 1.0]                         # a limb hanging from a pivot above it
    pivot, R = np.array([0.0, 0.0, 1.5]), _rotation([1.0, 0.2, 0.0], 0.08)
    prev = V
    cur = (prev - pivot) @ R.T + pivot
    nxt = (cur - pivot) @ R.T + pivot
    Rs = local_rotations(cur, prev, ring_neighbourhood(edges(F), len(V), 2))
    assert np.allclose(Rs, R, atol=1e-9)
    assert np.allclose(predict(cur, prev, Rs), nxt, atol=1e-9)
    linear = np.linalg.norm(predict(cur, prev) - nxt, axis=1)
    assert linear.max() > 1e-2                       # Eq. (10) misses the arc
    # radially outwards: farther from the pivot than the swing goes
    assert np.all(np.linalg.norm(predict(cur, prev) - pivot, axis=1)
                  > np.linalg.norm(nxt - pivot, axis=1) - 1e-12)
    f = inertia_force(cur, cur, prev, rotations=Rs)
    assert np.allclose(f, 2 * (nxt - cur), atol=1e-9)


def test_force_model_hands_the_rotations_to_inertia(scene):
    from elastic_mesh_capture.core.deform import ForceModel

    V, F = icosphere(2)
    prev, cur = V, V * 1.01 + [0.02, 0.0, 0.0]
    Rs = np.repeat(_rotation([0, 0, 1], 0.3)[None], len(V), axis=0)
    w = ForceWeights(alpha=0.0, beta=0.0, gamma=0.0, delta=0.0, epsilon=0.1, zeta=0.0)
    for rot in (None, Rs):
        model = ForceModel(F, cur, scene, w, current=cur, previous=prev, inertia_rotations=rot)
        raw, _ = model.forces(cur, model.refresh(cur))
        np.testing.assert_allclose(raw["inertia"], 2 * (predict(cur, prev, rot) - cur), atol=1e-12)


def test_force_model_evaluates_f_e_at_its_rate(scene):
    """photometric_every = k: F_e is evaluated afresh at a refresh and then at every k-th
    call; the calls between return the last evaluation. The other forces are evaluated at
    every call."""
    from elastic_mesh_capture.core.deform import ForceModel

    V, F = icosphere(3, 1.02)
    V2 = V * 1.01 + [0.004, -0.003, 0.002]
    w = ForceWeights(alpha=0.2, beta=0.0, gamma=0.15, delta=0.0, epsilon=0.0, zeta=0.0)

    def fresh(Vq, state):
        raw, _ = ForceModel(F, V, scene, w).forces(Vq, state)
        return raw

    model = ForceModel(F, V, scene, w, photometric_every=2)
    st = model.refresh(V)
    first, _ = model.forces(V, st)
    second, _ = model.forces(V2, st)            # F_e reused: V's, not V2's
    third, _ = model.forces(V2, st)             # the rate's next evaluation
    at_v2 = fresh(V2, st)
    np.testing.assert_array_equal(second["photometric"], first["photometric"])
    assert not np.allclose(at_v2["photometric"], first["photometric"])
    np.testing.assert_allclose(second["smoothness"], at_v2["smoothness"], atol=1e-12)
    np.testing.assert_allclose(third["photometric"], at_v2["photometric"], atol=1e-12)
    st2 = model.refresh(V2)                     # a refresh evaluates afresh
    fourth, _ = model.forces(V2, st2)
    np.testing.assert_allclose(fourth["photometric"], fresh(V2, st2)["photometric"], atol=1e-12)
    every1 = ForceModel(F, V, scene, w)
    every1.forces(V, st)
    again, _ = every1.forces(V2, st)
    np.testing.assert_allclose(again["photometric"], at_v2["photometric"], atol=1e-12)
    with pytest.raises(ValueError, match="photometric_every=0: expected 1 or more"):
        ForceModel(F, V, scene, w, photometric_every=0)


def test_force_model_resamples_f_e_only_where_patches_moved(scene):
    """photometric_move > 0: an evaluation re-samples only the vertices whose patch moved
    more than the threshold (or whose visibility changed); their rows are the full
    evaluation's, the others keep their last F_e. A threshold no moved vertex stays under
    gives the full evaluation."""
    from elastic_mesh_capture.core.deform import ForceModel

    V, F = icosphere(3, 1.02)
    V2 = V.copy()
    rng = np.random.default_rng(3)
    moving = rng.random(len(V)) < 0.3
    V2[moving] += rng.normal(0.0, 0.01, (int(moving.sum()), 3))
    w = ForceWeights(alpha=0.2, beta=0.0, gamma=0.0, delta=0.0, epsilon=0.0, zeta=0.0)
    kw = dict(photometric_smoothing=0)

    def fresh(Vq, state):
        raw, extra = ForceModel(F, V, scene, w, **kw).forces(Vq, state)
        return raw["photometric"], extra["E_e"]

    st = ForceModel(F, V, scene, w).refresh(V)
    full, E_full = fresh(V2, st)
    # a patch's samples are float32 and BLAS may round a row differently in a smaller batch
    tol = dict(rtol=0, atol=1e-5 * np.abs(full).max())
    model = ForceModel(F, V, scene, w, photometric_move=0.05, **kw)
    first, _ = model.forces(V, st)
    second, _ = model.forces(V2, st)
    n_moved = model.photometric_resampled[1]
    assert model.photometric_resampled[0] == len(V) and 0 < n_moved < len(V)
    _, _, at, n_at, _ = model._pe_rows
    resampled = np.all(at == V2, axis=1) & np.all(n_at == vertex_normals(V2, F), axis=1)
    np.testing.assert_allclose(second["photometric"][resampled], full[resampled], **tol)
    np.testing.assert_array_equal(second["photometric"][~resampled], first["photometric"][~resampled])
    assert resampled.sum() >= n_moved
    # what was kept differs from a full evaluation where a vertex or its 1-ring moved
    assert not np.allclose(second["photometric"], full, **tol)
    touched = moving | _ring_of(F, moving)
    np.testing.assert_allclose(second["photometric"][~touched], full[~touched], **tol)
    # a threshold of 1e-12 re-samples everything that moved at all: the full evaluation
    tiny = ForceModel(F, V, scene, w, photometric_move=1e-12, **kw)
    tiny.forces(V, st)
    again, extra = tiny.forces(V2, st)
    np.testing.assert_allclose(again["photometric"], full, **tol)
    np.testing.assert_allclose(extra["E_e"], E_full, rtol=0, atol=1e-6 * E_full.max())
    # off (0): every evaluation samples every vertex, and the count says so
    off = ForceModel(F, V, scene, w, **kw)
    off.forces(V, st)
    off.forces(V2, st)
    assert off.photometric_resampled == [len(V), len(V)]
    with pytest.raises(ValueError, match="photometric_move=-1: expected 0 or more"):
        ForceModel(F, V, scene, w, photometric_move=-1)


def _ring_of(F, mask):
    """The vertices sharing a face with one in ``mask``."""
    out = np.zeros_like(mask)
    hit = mask[F].any(axis=1)
    out[F[hit].ravel()] = True
    return out


def test_local_rotations_of_a_translation_or_standstill_are_identity():
    V, F = icosphere(2)
    N2 = ring_neighbourhood(edges(F), len(V), 2)
    for cur in (V + [0.3, -0.1, 0.2], V):
        Rs = local_rotations(cur, V, N2)
        assert np.allclose(Rs, np.eye(3), atol=1e-9)
        assert np.allclose(predict(cur, V, Rs), predict(cur, V), atol=1e-12)
    with pytest.raises(Exception, match="rotations have shape"):
        predict(V, V, np.zeros((3, 3, 3)))
    with pytest.raises(ValueError, match="neighbourhood has shape"):
        local_rotations(V, V, ring_neighbourhood(edges(F), len(V) + 1, 2))


def test_local_rotations_are_proper_rotations_under_noise():
    rng = np.random.default_rng(0)
    V, F = icosphere(2)
    Rs = local_rotations(V + rng.normal(scale=0.05, size=V.shape), V,
                         ring_neighbourhood(edges(F), len(V), 2))
    assert np.allclose(np.einsum("nji,njk->nik", Rs, Rs), np.eye(3), atol=1e-9)
    assert np.allclose(np.linalg.det(Rs), 1.0)


# -- repulsive -------------------------------------------------------------------------------
def _sheet(n, z, offset=0):
    xs, ys = np.meshgrid(np.arange(n, dtype=float), np.arange(n, dtype=float))
    V = np.stack([xs.ravel(), ys.ravel(), np.full(n * n, z)], 1)
    i = np.arange(n - 1)
    a = (i[:, None] * n + i[None, :]).ravel()
    F = np.concatenate([np.stack([a, a + 1, a + n + 1], 1), np.stack([a, a + n + 1, a + n], 1)])
    return V, F + offset


def test_repulsion_pushes_close_sheets_apart():
    V1, F1 = _sheet(6, 0.0)
    V2, F2 = _sheet(6, 0.5, offset=36)
    V = np.vstack([V1, V2]); F = np.vstack([F1, F2])
    E = edges(F)
    empty = np.ones(len(V), bool)
    f, pairs = repulsive_force(V, empty, E)
    assert pairs > 0
    assert np.all(f[:36, 2] <= 0) and np.all(f[36:, 2] >= 0)        # sheets pushed apart
    assert f[:36, 2].min() < 0
    # nothing among vertices some camera sees
    f2, p2 = repulsive_force(V, np.zeros(len(V), bool), E)
    assert p2 == 0 and np.all(f2 == 0)
    # far sheets: nothing
    V[36:, 2] = 3.0
    assert repulsive_force(V, empty, E)[1] == 0


def test_repulsion_over_part_of_the_mesh_matches_eq_12_pair_by_pair():
    """V_empty a random part of two close sheets: the force is Eq. (12) summed over the pairs
    of V_empty nearer than l_min(v) and outside the 3-ring, computed here one pair at a time."""
    from elastic_mesh_capture.core.forces.repulsive import shortest_incident_edge

    V1, F1 = _sheet(6, 0.0)
    V2, F2 = _sheet(6, 0.5, offset=36)
    V = np.vstack([V1, V2]); F = np.vstack([F1, F2])
    V = V + np.random.default_rng(3).normal(0, 0.05, V.shape)
    E = edges(F)
    empty = np.random.default_rng(4).random(len(V)) < 0.6
    ring = ring_neighbourhood(E, len(V), 3).toarray() != 0
    lmin = shortest_incident_edge(V, E)
    want, n_pairs = np.zeros_like(V), 0
    for v in np.flatnonzero(empty):
        for w in np.flatnonzero(empty):
            d = V[w] - V[v]
            dist = np.linalg.norm(d)
            if 0 < dist < lmin[v] and not ring[v, w]:
                want[v] -= d / dist ** 3
                n_pairs += 1
    f, pairs = repulsive_force(V, empty, E)
    assert pairs == n_pairs > 10
    np.testing.assert_allclose(f, want, rtol=1e-12, atol=1e-12)


def test_repulsion_never_between_geodesic_neighbours():
    # a strip of 2 x 21 vertices (unit edges) folded into a hairpin at column 10: the two arms
    # lie 0.5 apart. Columns 9 and 11 are 2 rings apart across the bend and closer than l_min;
    # columns 5 and 15 are 10 rings apart.
    cols = np.arange(21)
    x = np.where(cols <= 10, cols, 20 - cols).astype(float)
    z = np.where(cols <= 10, 0.0, 0.5)
    V = np.array([[x[c], y, z[c]] for c in cols for y in (0.0, 1.0)])
    a = 2 * cols[:-1]
    F = np.concatenate([np.stack([a, a + 2, a + 3], 1), np.stack([a, a + 3, a + 1], 1)])
    E = edges(F)
    col = np.repeat(cols, 2)
    empty = np.ones(len(V), bool)
    f3, pairs3 = repulsive_force(V, empty, E, ring_neighbourhood(E, len(V), 3))
    f1, pairs1 = repulsive_force(V, empty, E, ring_neighbourhood(E, len(V), 1))
    assert pairs1 > pairs3 > 0
    bend = np.isin(col, [9, 10, 11])
    assert np.all(f3[bend] == 0)                                  # geodesic neighbours: no force
    assert np.abs(f1[col == 9]).max() > 0                         # would repel without the skip
    arm = col == 5
    assert np.all(f3[arm, 2] < 0) and np.all(f3[col == 15, 2] > 0)  # the arms are pushed apart


# -- silhouette ------------------------------------------------------------------------------
def test_silhouette_pushes_contour_generators_out_to_a_bigger_disk(scene, sphere3):
    V, F = sphere3
    V = 0.95 * V                                               # mesh smaller than the observed disks
    N = vertex_normals(V, F)
    vis = visible_vertices(V, F, scene.cameras)
    cg = np.stack([contour_generators(V, F, c) for c in scene.cameras], 1)
    f = silhouette_force(V, N, scene.views, cg, vis)
    on = (cg & vis).any(1)
    fn = np.einsum("ij,ij->i", f, N)
    assert on.sum() > 20
    assert np.all(np.abs(fn[~on]) == 0)                        # interior vertices get nothing
    assert np.mean(fn[on] > 0) > 0.95                          # contour generators pushed outwards
    # parallel to the normal
    assert np.allclose(np.linalg.norm(np.cross(f, N), axis=1), 0, atol=1e-12)
    # the push is about the 5% radius gap (summed over the cameras that see it as contour)
    per_cam = fn[on] / (cg & vis)[on].sum(1)
    assert 0.02 < np.median(per_cam) < 0.08
    # and inwards when the mesh is too big
    V2 = 1.05 * V / 0.95
    N2 = vertex_normals(V2, F)
    vis2 = visible_vertices(V2, F, scene.cameras)
    cg2 = np.stack([contour_generators(V2, F, c) for c in scene.cameras], 1)
    fn2 = np.einsum("ij,ij->i", silhouette_force(V2, N2, scene.views, cg2, vis2), N2)
    assert np.mean(fn2[(cg2 & vis2).any(1)] < 0) > 0.95


def test_silhouette_force_over_all_views_is_the_sum_of_each_views_offsets(sphere3):
    # silhouette_force works on every view's rows at once; each view's share must be what
    # silhouette_offsets gives for that view alone, bit for bit, with cameras of different
    # sizes and distortions (undistortion is done view by view)
    from _sphere_scene import render_sphere, ring_cameras
    from elastic_mesh_capture.core.capture import Camera

    cams = []
    for i, c in enumerate(ring_cameras(6, width=160, height=120)):
        w, h = (160, 120) if i % 2 else (200, 150)
        K = c.K.copy()
        K[0, 2], K[1, 2] = (w - 1) / 2, (h - 1) / 2
        dist = [0.0] * 5 if i % 3 == 0 else [-0.2 + 0.05 * i, 0.03, 0.001 * i, -0.002, 0.0]
        cams.append(Camera(c.name, w, h, K, dist, c.R, c.t))
    views = [View(c, *render_sphere(c, 1.0)) for c in cams]
    V, F = sphere3
    V = 0.95 * V
    N = vertex_normals(V, F)
    vis = visible_vertices(V, F, cams)
    cg = np.stack([contour_generators(V, F, c) for c in cams], 1)
    got = silhouette_force(V, N, views, cg, vis)
    want = np.zeros_like(V)
    for c, view in enumerate(views):
        idx = np.flatnonzero(cg[:, c] & vis[:, c])
        if len(idx):
            _, d = silhouette_offsets(V, view, idx)
            want[idx] += np.einsum("ij,ij->i", N[idx], d)[:, None] * N[idx]
    assert np.abs(want).max() > 0 and (cg & vis).any(0).sum() == len(views)
    assert np.array_equal(got, want)


# -- photometric -----------------------------------------------------------------------------
def test_photometric_points_inward_from_inflated_sphere(scene, sphere3):
    V, F = sphere3
    e = float(np.linalg.norm(V[edges(F)[:, 1]] - V[edges(F)[:, 0]], axis=1).mean())
    N = vertex_normals(V, F)
    vis = visible_vertices(V, F, scene.cameras)
    Fe, E = photometric_force(1.05 * V, N, scene.views, vis, e)
    fn = np.einsum("ij,ij->i", Fe, N)
    act = np.linalg.norm(Fe, axis=1) > 0
    assert act.mean() > 0.5
    assert np.mean(fn[act] < 0) > 0.8 and fn.mean() < 0
    # E_e decreases as the mesh moves to the true radius, and is near zero there
    Es = [photometric_energy(r * V, N, scene.views, vis, e).mean() for r in (1.05, 1.03, 1.01, 1.0)]
    assert Es[0] > Es[1] > Es[2] > Es[3] and Es[3] < 0.1 * Es[0]
    # reference textures (C_v0 terms) from the true surface keep the minimum at r
    from elastic_mesh_capture.core.forces.photometric import reference_textures
    ref = reference_textures(V, N, scene.views, vis, e)
    E_ref = [photometric_energy(r * V, N, scene.views, vis, e, reference=ref).mean() for r in (1.05, 1.0)]
    assert E_ref[1] < E_ref[0]


def test_sample_patches_with_the_callers_tangent_frames_gives_the_same_patches(scene, sphere3):
    """The frames a caller makes once for all vertices (``frames=``) are the frames made per
    call from the sampled rows: the same patches bit for bit, at one offset and at several."""
    from elastic_mesh_capture.core.forces.photometric import sample_patches, tangent_frames
    V, F = sphere3
    N = vertex_normals(V, F)
    idx = np.flatnonzero(visible_vertices(V, F, scene.cameras)[:, 2])
    frames = tangent_frames(N)
    for offsets in ((0.0,), np.linspace(-0.05, 0.05, 7), np.array([[0.0, 0.01, -0.02]])):
        tex, ok = sample_patches(V, N, scene.views[2], idx, 0.02, 3, offsets)
        tex_f, ok_f = sample_patches(V, N, scene.views[2], idx, 0.02, 3, offsets, frames=frames)
        assert 0 < ok.sum() < len(idx)        # patches that pass as well as ones that fail
        assert np.array_equal(ok, ok_f) and np.array_equal(tex, tex_f)


def test_first_frame_textures_pull_a_slid_surface_back(scene, sphere3):
    """TrackerSettings.anchor_weight: a mesh that slid over the (still) sphere between the
    first frame and t agrees with its own textures of t wherever it sits, so Eq. (3) alone
    has no tangential pull; the first frame's textures, sampled where the vertices were,
    pull them back along the surface."""
    from scipy.spatial.transform import Rotation

    from elastic_mesh_capture.core.forces.photometric import reference_textures

    V0, F = sphere3
    e = float(np.linalg.norm(V0[edges(F)[:, 1]] - V0[edges(F)[:, 0]], axis=1).mean())
    V = V0 @ Rotation.from_rotvec([0.0, 0.0, 0.03]).as_matrix().T     # slid ~0.3 edges about z
    N0, N = vertex_normals(V0, F), vertex_normals(V, F)
    vis0, vis = visible_vertices(V0, F, scene.cameras), visible_vertices(V, F, scene.cameras)
    ref_t = reference_textures(V, N, scene.views, vis, e)
    first = reference_textures(V0, N0, scene.views, vis0, e)
    back = -np.cross([0.0, 0.0, 1.0], V)                             # towards V0, along the surface
    back /= np.maximum(np.linalg.norm(back, axis=1, keepdims=True), 1e-12)
    band = np.abs(V[:, 2]) < 0.6                                      # where the slide is large
    F_t, _ = photometric_force(V, N, scene.views, vis, e, reference=ref_t)
    F_a, _ = photometric_force(V, N, scene.views, vis, e, reference=ref_t.combined(first))
    pull_t = np.einsum("ij,ij->i", F_t, back)[band]
    pull_a = np.einsum("ij,ij->i", F_a, back)[band]
    assert np.mean(pull_a > 0) > 0.8
    assert np.median(pull_a) > 5 * np.abs(np.median(pull_t))
    # counting the first frame's textures twice doubles their share of Eq. (3)
    two = first.scaled(2.0)
    np.testing.assert_allclose(two.count, 2 * first.count)
    both = first.combined(first)
    np.testing.assert_allclose(ref_t.energy(two), ref_t.energy(both))


def test_normal_search_finds_the_surface_an_edge_away(scene, sphere3):
    """gradient="search" (the frame-0 deformation's first pass): on a sphere 0.85 times too
    small (one edge inside) the offset along the normal is the true one to a fraction of the
    search's step, wherever it acts; a camera whose patch reaches the background at some
    offset is left out at all of them, so where every camera does (a sphere too big, searched
    three edges out) nothing moves."""
    V0, F = sphere3
    e = float(np.linalg.norm(V0[edges(F)[:, 1]] - V0[edges(F)[:, 0]], axis=1).mean())
    N = vertex_normals(V0, F)
    vis = visible_vertices(V0, F, scene.cameras)
    move, E = photometric_force(0.85 * V0, N, scene.views, vis, e, gradient="search",
                                search_range=2.0, search_steps=8)
    along = np.einsum("ij,ij->i", move, N)
    on = np.linalg.norm(move, axis=1) > 0
    assert on.mean() > 0.3
    assert np.allclose(np.linalg.norm(np.cross(move, N), axis=1), 0, atol=1e-12)   # along n
    err = np.abs(along[on] - 0.15)                                   # 0.15 outwards to radius 1
    assert np.median(err) < 0.1 * e and err.max() < 0.5 * e
    assert E.shape == (len(V0),) and np.all(E >= 0)
    far, _ = photometric_force(1.15 * V0, N, scene.views, vis, e, gradient="search",
                               search_range=3.0)
    assert not far.any()
    with pytest.raises(ValueError, match="search_steps >= 1"):
        photometric_force(V0, N, scene.views, vis, e, gradient="search", search_steps=0)


@pytest.mark.parametrize("with_reference", [False, True])
def test_normal_search_prefilter_changes_nothing(scene, sphere3, monkeypatch, with_reference):
    """The search samples its offsets only for the (vertex, camera) pairs that pass at the
    middle and the outermost offsets (``_search_cameras``); the result is bit for bit that of
    sampling every offset of every counted pair, while fewer pairs are summed."""
    from elastic_mesh_capture.core.forces import photometric as pe

    V0, F = sphere3
    e = float(np.linalg.norm(V0[edges(F)[:, 1]] - V0[edges(F)[:, 0]], axis=1).mean())
    N = vertex_normals(V0, F)
    vis = visible_vertices(V0, F, scene.cameras)
    ref = pe.reference_textures(V0, N, scene.views, vis, e) if with_reference else None
    V = 0.95 * V0
    summed = []
    accumulate = pe._accumulate

    def spy(V_, normals, views, visible, *a, **k):
        summed.append(int(np.asarray(visible).sum()))
        return accumulate(V_, normals, views, visible, *a, **k)

    monkeypatch.setattr(pe, "_accumulate", spy)
    fast = photometric_force(V, N, scene.views, vis, e, reference=ref, gradient="search")
    monkeypatch.setattr(pe, "_search_cameras", lambda V, n, views, visible, *a, **k: visible)
    full = photometric_force(V, N, scene.views, vis, e, reference=ref, gradient="search")
    assert np.array_equal(fast[0], full[0]) and np.array_equal(fast[1], full[1])
    assert np.linalg.norm(fast[0], axis=1).max() > 0.25 * e         # the search does act
    assert summed[0] < 0.9 * summed[1]                               # and fewer pairs are summed


def test_photometric_rejects_bad_visibility(scene, sphere3):
    V, F = sphere3
    with pytest.raises(ValueError, match="visibility has shape"):
        photometric_force(V, vertex_normals(V, F), scene.views, np.ones((len(V), 3), bool), 0.1)


def test_drift_dead_zone_silences_the_flow_near_its_end():
    from elastic_mesh_capture.core.forces.drift import drift_force

    s = np.zeros((3, 3))
    e = np.array([[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0]])
    V = np.array([[0.8, 0, 0], [0, 0.3, 0], [0, 0, 0.0]])     # 0.2, 0.7 and 1.0 from their ends
    lines = np.arange(3)
    g0, _ = drift_force(V, s, e, lines=lines)
    g, _ = drift_force(V, s, e, lines=lines, dead_zone=0.5)
    np.testing.assert_allclose(g[0], 0.0)                        # inside the dead zone
    # outside it the pull keeps its direction and loses exactly the dead zone's share
    for i, dist in ((1, 0.7), (2, 1.0)):
        np.testing.assert_allclose(g[i], g0[i] * (1 - 0.5 / dist), atol=1e-12)


def test_drift_dead_zone_with_normals_spares_the_pull_across_the_surface():
    """With normals, the dead zone takes only the tangential part: a vertex the flow sends
    across the surface by less than the dead zone still feels the whole pull."""
    from elastic_mesh_capture.core.forces.drift import drift_force

    s = np.zeros((3, 3))
    e = np.array([[0, 0, 0.3], [0.3, 0, 0], [0.3, 0, 0.3]])  # along n, along the surface, both
    V = np.zeros((3, 3))
    n = np.tile([0.0, 0.0, 1.0], (3, 1))
    lines = np.arange(3)
    g0, _ = drift_force(V, s, e, lines=lines)
    g_iso, _ = drift_force(V, s, e, lines=lines, dead_zone=0.5)
    g, _ = drift_force(V, s, e, lines=lines, dead_zone=0.5, normals=n)
    np.testing.assert_allclose(g_iso, 0.0)                     # all within the dead zone
    np.testing.assert_allclose(g[0], g0[0])                     # normal: untouched
    np.testing.assert_allclose(g[1], 0.0)                       # tangential: silenced
    np.testing.assert_allclose(g[2], [0.0, 0.0, g0[2, 2]])      # only its normal part is left
    # beyond the dead zone the tangential part loses the dead zone's share, as without normals
    far = np.array([[2.0, 0, 0.3]])
    g1, _ = drift_force(np.zeros((1, 3)), np.zeros((1, 3)), far, lines=[0], dead_zone=0.5,
                        normals=n[:1])
    np.testing.assert_allclose(g1[0], [2 * 2.0 * (1 - 0.5 / 2.0), 0.0, 2 * 0.3], atol=1e-12)


def test_normalizer_fresh_forces_are_rescaled_every_call():
    """A force listed in ``fresh`` is divided by its own current scale at every call; the
    others keep the running maximum."""
    from elastic_mesh_capture.core.forces import ForceNormalizer

    big, small = np.full((20, 3), 2.0), np.full((20, 3), 0.2)
    n = ForceNormalizer(100.0, fresh="silhouette")
    n("silhouette", big), n("photometric", big)
    s, p = n("silhouette", small), n("photometric", small)
    np.testing.assert_allclose(np.linalg.norm(s, axis=1), 1.0)
    np.testing.assert_allclose(np.linalg.norm(p, axis=1), 0.1)
    zero = n("silhouette", np.zeros((20, 3)))
    assert np.all(zero == 0)                         # nothing to amplify


@pytest.mark.parametrize("dist", [None, [-0.2, 0.05, 0.001, -0.002, 0.01]])
def test_projection_jacobian_matches_finite_differences_of_the_projection(dist):
    """F_e's chain rule starts from d uv / d X (photometric.projection_jacobian): against
    central differences of Camera.project, with skew, off-axis points and lens distortion."""
    from elastic_mesh_capture.core.capture import Camera
    from elastic_mesh_capture.core.forces.photometric import projection_jacobian

    c, s = np.cos(0.4), np.sin(0.4)
    R = np.array([[c, 0, -s], [0, 1, 0], [s, 0, c]]) @ np.array([[1, 0, 0], [0, c, s], [0, -s, c]])
    cam = Camera("cam", 640, 480, [[700, 3.0, 330], [0, 690, 245], [0, 0, 1]], dist, R, [0.1, -0.2, 4.0])
    X = np.random.default_rng(5).uniform(-1, 1, (50, 3))
    uv, J = projection_jacobian(cam, X)
    np.testing.assert_allclose(uv, cam.project(X), rtol=0, atol=1e-9)
    h = 1e-6
    for j in range(3):
        d = np.zeros(3); d[j] = h
        num = (cam.project(X + d) - cam.project(X - d)) / (2 * h)
        np.testing.assert_allclose(J[:, :, j], num, rtol=1e-5, atol=1e-3)


def test_force_model_refuses_the_topology_of_other_faces(scene):
    from elastic_mesh_capture.core.deform import ForceModel
    from elastic_mesh_capture.core.forces import ForceWeights
    from elastic_mesh_capture.core import mesh as M
    V, F = M.icosphere(2)
    other = M.MeshTopology(F[::-1], len(V))
    with pytest.raises(ValueError, match="not that of F"):
        ForceModel(F, V, scene, ForceWeights.intra_frame(), topology=other)
    model = ForceModel(F, V, scene, ForceWeights.intra_frame(), topology=M.MeshTopology(F, len(V)))
    assert np.array_equal(model.edges, M.edges(F))


def test_rgb_derivatives_are_the_image_and_its_sobel_over_the_silhouette_box():
    """F_e's 9-channel image: RGB, then its x and y Sobel derivatives / 8, over the mask's box
    grown by the crop margin, the same values as filtering the whole image."""
    import cv2

    from elastic_mesh_capture.core.capture import Camera
    from elastic_mesh_capture.core.forces import photometric as pe

    rng = np.random.default_rng(7)
    H, W = 120, 160
    cam = Camera("c", W, H, [[100, 0, W / 2], [0, 100, H / 2], [0, 0, 1]], t=[0, 0, 5])
    img = rng.random((H, W, 3)).astype(np.float32)
    for box in ((40, 80, 50, 100), (0, 30, 0, 40), (60, H, 100, W)):    # inside, at corners
        mask = np.zeros((H, W), bool)
        mask[box[0]:box[1], box[2]:box[3]] = True
        out, (x0, y0) = pe._rgb_derivatives(View(cam, img, mask))
        m = pe._CROP_MARGIN
        assert (x0, y0) == (max(0, box[2] - m), max(0, box[0] - m))
        h, w = out.shape[:2]
        assert (y0 + h, x0 + w) == (min(H, box[1] + m), min(W, box[3] + m))
        sob = [cv2.Sobel(img, cv2.CV_32F, dx, 1 - dx, ksize=3, scale=1.0 / 8.0,
                         borderType=cv2.BORDER_REPLICATE) for dx in (1, 0)]
        want = np.concatenate([img, sob[0], sob[1]], axis=2)[y0:y0 + h, x0:x0 + w]
        assert out.dtype == np.float32 and out.flags["C_CONTIGUOUS"]
        np.testing.assert_array_equal(out, want)
