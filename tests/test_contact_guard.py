"""The integrator's contact guard (core.deform): colliding sheets stop at the contact."""
import numpy as np
import pytest

from elastic_mesh_capture.core.deform import IntegratorSettings, deform, guarded_move
from elastic_mesh_capture.core.forces import ForceWeights
from elastic_mesh_capture.core.mesh import edges, icosphere, self_intersections


class PushTogether:
    """A stand-in force model: the drift force pulls two unit spheres through each other
    (each towards the other's centre), nothing holds them apart."""

    def __init__(self, V, F, half):
        self.F = F
        self.edges = edges(F)
        self.edge_length = float(np.linalg.norm(V[self.edges[:, 1]] - V[self.edges[:, 0]], axis=1).mean())
        self.weights = ForceWeights(0, 0, 0, 1.0, 0, 0)
        self.timings = {}
        self.dir = np.where(np.arange(len(V))[:, None] < half, 1.0, -1.0) * np.array([1.0, 0, 0])

    def refresh(self, V):
        return None

    def forces(self, V, state):
        return {"drift": self.dir.copy()}, {}

    def _time(self, name, t0):          # the integrator times a force hook through the model
        pass


def two_spheres(gap=0.3):
    V1, F1 = icosphere(3)
    V = np.vstack([V1 - [1 + gap / 2, 0, 0], V1 + [1 + gap / 2, 0, 0]])
    F = np.vstack([F1, F1 + len(V1)]).astype(np.int32)
    return V, F, len(V1)


def test_sheets_pushed_together_stop_at_contact_with_no_intersections():
    V, F, half = two_spheres()
    model = PushTogether(V, F, half)
    s = IntegratorSettings(max_iterations=15, tol=0.0, fold_angle=180.0, divergence_travel=10.0,
                           collision_every=5)
    free = deform(V, model, IntegratorSettings(**{**s.__dict__, "collision_every": 0}))
    assert self_intersections(free.V, F) > 100, "without the guard the spheres pass through each other"
    res = deform(V, model, s)
    assert self_intersections(res.V, F) == 0
    c = res.contacts
    assert c["intersecting_pairs_found"] > 0 and c["vertices_held"] > 0 and c["checks"] == 3
    # they did move until they touched: the gap closed to under two edge lengths
    gap = res.V[half:, 0].min() - res.V[:half, 0].max()
    assert gap < 2 * model.edge_length
    # vertices far from the contact moved as far as the free run
    back = np.argmin(V[:half, 0])
    assert np.allclose(res.V[back], free.V[back])


def test_pairs_the_start_has_are_tolerated_and_no_new_ones_are_let_in():
    """A starting mesh that already intersects (a user template, say) keeps the guard on: its
    pairs are tolerated, new ones held back."""
    from elastic_mesh_capture.core.mesh import intersecting_pairs

    V, F, half = two_spheres(gap=-0.05)              # overlapping a little from the start
    start = {tuple(p) for p in intersecting_pairs(V, F)}
    assert 0 < len(start) < 200
    model = PushTogether(V, F, half)
    s = IntegratorSettings(max_iterations=15, tol=0.0, fold_angle=180.0, divergence_travel=10.0,
                           collision_every=5)
    free = deform(V, model, IntegratorSettings(**{**s.__dict__, "collision_every": 0}))
    assert self_intersections(free.V, F) > 3 * len(start), "unguarded, the overlap grows"
    res = deform(V, model, s)
    assert {tuple(p) for p in intersecting_pairs(res.V, F)} <= start
    c = res.contacts
    assert c["tolerated_pairs"] == len(start) and c["checks"] == 3
    assert c["intersecting_pairs_found"] > 0 and c["vertices_held"] > 0
    assert c["final_intersecting_pairs"] is None      # the caller counts what is left


def test_backing_off_by_halves_ends_closer_to_the_contact_than_a_full_revert():
    """collision_backoff=0.5 halves the colliding vertices' motion until the contact is clear;
    0 sends them all the way back to the last clean test. Both stay intersection-free."""
    V, F, half = two_spheres()
    model = PushTogether(V, F, half)
    base = dict(max_iterations=15, tol=0.0, fold_angle=180.0, divergence_travel=10.0,
                collision_every=5, collision_rings=0)
    gaps = {}
    for back in (0.0, 0.5):
        res = deform(V, model, IntegratorSettings(**base, collision_backoff=back))
        assert self_intersections(res.V, F) == 0, back
        gaps[back] = res.V[half:, 0].min() - res.V[:half, 0].max()
    assert 0 <= gaps[0.5] < gaps[0.0], gaps


def test_guarded_move_stops_two_spheres_at_contact_and_keeps_the_rest_of_the_move():
    """The warm start's move (core.deform.guarded_move): the spheres are moved right through
    each other in one go; the guard leaves no intersecting pair, and the vertices far from the
    contact get the whole move."""
    V, F, half = two_spheres(gap=0.3)
    shift = np.where(np.arange(len(V))[:, None] < half, 1.0, -1.0) * np.array([0.5, 0, 0])
    target = V + shift
    assert self_intersections(target, F) > 100, "the unguarded move passes the spheres through each other"
    moved, held = guarded_move(V, target, F, IntegratorSettings())
    assert self_intersections(moved, F) == 0
    assert 0 < held < len(V)
    back = np.argmin(V[:half, 0])
    assert np.allclose(moved[back], target[back])
    # those that were held stop between where they were and where they were sent
    t = np.einsum("ij,ij->i", moved - V, shift) / np.einsum("ij,ij->i", shift, shift)
    assert np.all((t >= -1e-12) & (t <= 1 + 1e-12))


def test_guarded_move_without_a_collision_is_the_move_itself():
    V, F, half = two_spheres(gap=0.3)
    target = V + np.array([0.1, -0.2, 0.05])
    moved, held = guarded_move(V, target, F)
    assert held == 0 and np.array_equal(moved, target)


def test_sliding_keeps_the_motion_along_the_contact():
    """collision_slide: the colliding vertices lose only the part of their motion that goes
    through the other sphere; their motion along it (here +y) is kept, where backing off by
    halves loses it with the rest."""
    V, F, half = two_spheres(gap=0.3)
    left = np.arange(len(V)) < half
    shift = np.where(left[:, None], [0.2, 0.3, 0.0], [-0.2, 0.0, 0.0])
    target = V + shift
    moved0, _ = guarded_move(V, target, F, IntegratorSettings(collision_slide=0))
    held = left & np.any(moved0 != target, axis=1)     # the left sphere's vertices in the contact
    assert held.sum() > 10
    kept = {}
    for slide in (0, 1):
        moved, _ = guarded_move(V, target, F, IntegratorSettings(collision_slide=slide))
        assert self_intersections(moved, F) == 0, slide
        kept[slide] = float(np.mean((moved - V)[held, 1]) / 0.3)
    assert kept[1] > 0.75 and kept[0] < 0.5, kept


def test_the_guard_s_held_vertices_lose_the_released_force():
    """collision_release='drift': F_d is zero at the vertices the latest check held, until
    the next check (the force hook sees the raw forces); without it F_d keeps pushing every
    vertex."""
    V, F, half = two_spheres()
    model = PushTogether(V, F, half)
    base = dict(max_iterations=12, tol=0.0, fold_angle=180.0, divergence_travel=10.0,
                collision_every=5)
    for release in ("", "drift"):
        zero_rows = []

        def hook(V, Ft, raw, state, extras):
            zero_rows.append(int(np.count_nonzero(~raw["drift"].any(axis=1))))
            return Ft

        res = deform(V, model, IntegratorSettings(**base, collision_release=release),
                     force_hook=hook)
        assert self_intersections(res.V, F) == 0, release
        assert res.contacts["vertices_held"] > 0
        if not release:
            assert zero_rows == [0] * 12
        else:
            assert zero_rows[:5] == [0] * 5               # before the first check (iteration 5)
            assert 0 < zero_rows[5] < len(V)
            assert len(set(zero_rows[5:10])) == 1         # the same vertices until the next check
            assert max(zero_rows) <= res.contacts["vertices_released"]


def test_collision_release_names_forces():
    with pytest.raises(ValueError, match="'drif' is not a force"):
        IntegratorSettings(collision_release="drif")
    assert IntegratorSettings(collision_release="drift+inertia").released_forces() == ("drift", "inertia")
    with pytest.raises(ValueError, match="collision_slide"):
        IntegratorSettings(collision_slide=-1)


def test_known_start_pairs_are_not_tested_again_and_change_nothing(monkeypatch):
    """start_pairs (what the tracker passes when the frame before left q^t clean): the guard
    skips its test of the start, and the result is the one the test would have given, for a
    clean start and for one with pairs to tolerate."""
    from elastic_mesh_capture.core import mesh

    real = mesh.intersecting_pairs
    full_tests = []
    monkeypatch.setattr(mesh, "intersecting_pairs",
                        lambda *a, **k: full_tests.append(k.get("active") is None) or real(*a, **k))
    s = IntegratorSettings(max_iterations=15, tol=0.0, fold_angle=180.0, divergence_travel=10.0,
                           collision_every=5)
    for gap in (0.3, -0.05):
        V, F, half = two_spheres(gap=gap)
        model = PushTogether(V, F, half)
        start = real(V, F)
        assert (len(start) > 0) == (gap < 0)
        full_tests.clear()
        tested = deform(V, model, s)
        n_tested = full_tests.count(True)
        full_tests.clear()
        known = deform(V, model, s, start_pairs=start)
        assert full_tests.count(True) == n_tested - 1, gap
        assert np.array_equal(known.V, tested.V), gap
        assert known.contacts["checks"] == tested.contacts["checks"] == 3
    V, F, half = two_spheres(gap=0.3)
    target = V + np.where(np.arange(len(V))[:, None] < half, 1.0, -1.0) * np.array([0.5, 0, 0])
    full_tests.clear()
    tested, held = guarded_move(V, target, F, IntegratorSettings())
    n_tested = full_tests.count(True)
    full_tests.clear()
    known, held_known = guarded_move(V, target, F, IntegratorSettings(), start_pairs=np.zeros((0, 2)))
    assert full_tests.count(True) == n_tested - 1
    assert np.array_equal(known, tested) and held_known == held > 0
