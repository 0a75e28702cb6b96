"""The frame-0 intra-frame deformation on a synthetic textured sphere, and mesh file I/O."""
import numpy as np
import pytest
from scipy.spatial import cKDTree

from _sphere_scene import sphere_frame
from elastic_mesh_capture.core.deform import (DivergenceError, ForceModel, IntegratorSettings,
                                              deform)
from elastic_mesh_capture.core.forces import ForceWeights, Frame, View
from elastic_mesh_capture.core.forces.photometric import photometric_energy
from elastic_mesh_capture.core.initial_mesh import InitialMeshError, fit_template, initial_mesh
from elastic_mesh_capture.core.mesh import edges, icosphere, vertex_normals
from elastic_mesh_capture.core.mesh_io import MeshFileError, read_mesh, write_mesh
from elastic_mesh_capture.core.visibility import visible_vertices


@pytest.fixture(scope="module")
def scene():
    return sphere_frame(8, 1.0, width=200, height=150)


def _two_sided(V, F, r=1.0):
    """Two-sided distance to the sphere of radius r: vertices to sphere, and dense sphere
    samples to the vertices (a mesh-side proxy)."""
    d1 = np.abs(np.linalg.norm(V, axis=1) - r)
    S, _ = icosphere(5, r)
    d2, _ = cKDTree(V).query(S)
    return float(d1.mean()), float(d2.mean())


def _summed_Ee(V, F, frame):
    N = vertex_normals(V, F)
    vis = visible_vertices(V, F, frame.cameras)
    e = float(np.linalg.norm(V[edges(F)[:, 1]] - V[edges(F)[:, 0]], axis=1).mean())
    return float(photometric_energy(V, N, frame.views, vis, e).sum())


def test_initial_mesh_converges_onto_the_sphere(scene):
    V0, F = icosphere(3, 1.0)
    rng = np.random.default_rng(0)
    V0 = V0 * (1.06 + 0.01 * rng.standard_normal((len(V0), 1)))   # inflated, slightly rough
    V, F2, diag = initial_mesh(V0, F, scene, iterations=120)
    assert diag["converged"] and diag["iterations"] < 120
    assert np.array_equal(F2, F)
    before, after = _two_sided(V0, F), _two_sided(V, F)
    assert after[0] < 0.25 * before[0] and after[1] < before[1]
    assert after[0] < 0.015                                          # 1.5% of the radius
    assert _summed_Ee(V, F, scene) < 0.5 * _summed_Ee(V0, F, scene)
    assert diag["displacement_percentile"][-1] < 0.01
    assert set(diag["timings"]) >= {"photometric", "silhouette", "smoothness", "refresh"}


def test_energy_rule_stops_and_returns_the_best_iterate(scene):
    """With energy_patience, the deformation stops once mean E_e has made no new low for that
    many iterations, and hands back the positions at which it was lowest."""
    V0, F = icosphere(3, 1.0)
    rng = np.random.default_rng(0)
    V0 = V0 * (1.06 + 0.01 * rng.standard_normal((len(V0), 1)))
    seen = [V0.copy()]
    s = IntegratorSettings(energy_patience=3, energy_tol=0.002, tol=0.0)   # no other rule
    V, _, diag = initial_mesh(V0, F, scene, iterations=200, settings=s,
                              callback=lambda i, X, d: seen.append(X.copy()) and False)
    E, b = np.array(diag["energy"]), diag["best_iteration"]
    assert diag["stopped_by"] == "energy" and diag["converged"] and diag["iterations"] < 200
    assert len(E) == diag["iterations"] + 1 and b == len(E) - 4      # 3 without a new low
    assert np.all(E[b + 1:] >= E[b] * (1 - 0.002)) and E[b] <= E.min() * (1 + 0.002)
    assert E[b] < 0.5 * E[0]
    np.testing.assert_array_equal(V, seen[b])          # the iterate E_e was measured at
    after = _two_sided(V, F)
    assert after[0] < 0.25 * _two_sided(V0, F)[0]


def test_energy_rule_with_f_e_reused_judges_fresh_evaluations_only(scene):
    """With F_e evaluated at every second iteration, the reused E_e (of an earlier iterate)
    is neither recorded nor judged: the returned iterate is one E_e was measured at."""
    V0, F = icosphere(3, 1.0)
    rng = np.random.default_rng(0)
    V0 = V0 * (1.06 + 0.01 * rng.standard_normal((len(V0), 1)))
    seen = [V0.copy()]
    s = IntegratorSettings(energy_patience=3, energy_tol=0.002, tol=0.0)
    V, _, diag = initial_mesh(V0, F, scene, iterations=200, settings=s, photometric_every=2,
                              callback=lambda i, X, d: seen.append(X.copy()) and False)
    E, b = np.array(diag["energy"]), diag["best_iteration"]
    assert diag["stopped_by"] == "energy" and diag["iterations"] < 200
    # about one evaluation per two iterations (every refresh evaluates afresh too)
    assert diag["iterations"] // 2 <= len(E) < diag["iterations"]
    assert np.all(E[-3:] >= E[:-3].min() * (1 - 0.002))        # 3 fresh ones without a new low
    np.testing.assert_array_equal(V, seen[b])
    assert _two_sided(V, F)[0] < 0.25 * _two_sided(V0, F)[0]


def test_plateau_rule_stops_when_a_block_of_steps_no_longer_falls(scene):
    """With plateau_window, the deformation stops at the end of the first block whose mean
    99th-percentile step has not fallen by plateau_tol below every earlier block's, and the
    stop is that block's last iterate (nothing is rolled back)."""
    V0, F = icosphere(3, 1.0)
    rng = np.random.default_rng(0)
    V0 = V0 * (1.06 + 0.01 * rng.standard_normal((len(V0), 1)))
    seen = []
    s = IntegratorSettings(plateau_window=5, plateau_tol=0.1, tol=0.0)      # no other rule
    V, _, diag = initial_mesh(V0, F, scene, iterations=200, settings=s,
                              callback=lambda i, X, d: seen.append(X.copy()) and False)
    n = diag["iterations"]
    assert diag["stopped_by"] == "plateau" and diag["converged"] and n < 200 and n % 5 == 0
    blocks = np.array(diag["displacement_percentile"]).reshape(-1, 5).mean(axis=1)
    assert blocks[-1] > 0.9 * blocks[:-1].min()                 # the last block did not fall
    assert np.all(blocks[1:-1] <= 0.9 * np.minimum.accumulate(blocks[:-2]))  # every other did
    np.testing.assert_array_equal(V, seen[-1])
    assert _two_sided(V, F)[0] < 0.25 * _two_sided(V0, F)[0]
    with pytest.raises(ValueError, match="plateau_tol"):
        IntegratorSettings(plateau_window=5, plateau_tol=1.0)


def test_fit_template_from_a_shrunken_mesh(scene):
    V0, F = icosphere(3, 0.95)
    V, _, diag = fit_template(V0, F, scene, iterations=120)
    r = np.linalg.norm(V, axis=1)
    assert abs(r.mean() - 1.0) < abs(0.95 - 1.0) / 3


def test_each_force_alone_is_stable(scene):
    """Silhouette alone and photometric alone also move the inflated sphere inwards."""
    V0, F = icosphere(3, 1.05)
    for w in (ForceWeights.intra_frame(0.0, 0.15, 0.15), ForceWeights.intra_frame(0.2, 0.0, 0.15)):
        V, _, d = initial_mesh(V0, F, scene, weights=w, iterations=60)
        assert np.linalg.norm(V, axis=1).mean() < 1.03, w


def test_divergence_is_detected(scene):
    V0, F = icosphere(2, 1.05)
    model = ForceModel(F, V0, scene, ForceWeights.intra_frame())

    class Exploding(ForceModel):
        def forces(self, V, state, velocity=None):
            raw, extra = super().forces(V, state)
            raw["smoothness"] = raw["smoothness"] + np.nan
            return raw, extra

    bad = Exploding(F, V0, scene, ForceWeights.intra_frame())
    with pytest.raises(DivergenceError, match="iteration 0: non-finite values in the raw force.s. smoothness"):
        deform(V0, bad, IntegratorSettings(max_iterations=5))
    with pytest.raises(DivergenceError, match="stretched"):
        deform(V0, model, IntegratorSettings(max_iterations=50, step=50.0, max_step=50.0, momentum=0.9,
                                              divergence_stretch=1.5))


def test_bad_input_is_rejected(scene):
    V0, F = icosphere(2, 1.0)
    with pytest.raises(InitialMeshError, match="no camera views"):
        initial_mesh(V0, F, Frame(0, []))
    v = scene.views[0]
    empty = Frame(3, [View(v.camera, v.image, np.zeros_like(v.mask))])
    with pytest.raises(InitialMeshError, match="empty mask at frame 3"):
        initial_mesh(V0, F, empty)
    with pytest.raises(InitialMeshError, match="NaN"):
        initial_mesh(V0 * np.nan, F, scene)


@pytest.mark.parametrize("name,kw", [("m.ply", {"binary": True}), ("m.ply", {"binary": False}),
                                     ("m.obj", {})])
def test_mesh_io_roundtrip(tmp_path, name, kw):
    V, F = icosphere(2, 1.5)
    p = tmp_path / name
    write_mesh(p, V, F, **kw)
    V2, F2 = read_mesh(p)
    assert np.allclose(V2, V) and np.array_equal(F2, F) and F2.dtype == np.int32


def test_mesh_io_triangulates_polygons_and_reports_errors(tmp_path):
    p = tmp_path / "quad.obj"
    p.write_text("v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nf 1/1 2/2 3/3 4/4\n")
    V, F = read_mesh(p)
    assert F.tolist() == [[0, 1, 2], [0, 2, 3]]
    q = tmp_path / "quad.ply"
    q.write_text("ply\nformat ascii 1.0\nelement vertex 4\nproperty float x\nproperty float y\n"
                 "property float z\nelement face 1\nproperty list uchar int vertex_indices\n"
                 "end_header\n0 0 0\n1 0 0\n1 1 0\n0 1 0\n4 0 1 2 3\n")
    assert read_mesh(q)[1].tolist() == [[0, 1, 2], [0, 2, 3]]
    b = tmp_path / "bad.obj"
    b.write_text("v 0 0 0\nf 1 2 3\n")
    with pytest.raises(MeshFileError, match="out of range"):
        read_mesh(b)
    with pytest.raises(MeshFileError, match="unknown mesh format"):
        (tmp_path / "x.stl").write_text("solid")
        read_mesh(tmp_path / "x.stl")
