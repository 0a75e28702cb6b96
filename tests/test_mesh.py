import numpy as np
import pytest

from elastic_mesh_capture.core import mesh as M


def _cube():
    V = np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], dtype=np.float64)
    # vertex index = 4x + 2y + z; outward counter-clockwise faces
    F = np.array([[0, 1, 3], [0, 3, 2],       # x = 0
                  [4, 6, 7], [4, 7, 5],       # x = 1
                  [0, 4, 5], [0, 5, 1],       # y = 0
                  [2, 3, 7], [2, 7, 6],       # y = 1
                  [0, 2, 6], [0, 6, 4],       # z = 0
                  [1, 5, 7], [1, 7, 3]],      # z = 1
                 dtype=np.int32)
    return V, F


def test_icosphere_counts_and_radius():
    for s in range(4):
        V, F = M.icosphere(s, radius=2.0)
        assert V.shape == (10 * 4 ** s + 2, 3) and F.shape == (20 * 4 ** s, 3)
        assert F.dtype == np.int32
        np.testing.assert_allclose(np.linalg.norm(V, axis=1), 2.0)
        assert M.euler_characteristic(F) == 2
        assert len(M.edges(F)) == 3 * len(F) // 2


def test_edges_unique_sorted():
    V, F = M.icosphere(2)
    E = M.edges(F)
    assert E.dtype == np.int32 and np.all(E[:, 0] < E[:, 1])
    assert len(np.unique(E, axis=0)) == len(E)
    A = M.vertex_adjacency(F, len(V))
    assert A.shape == (len(V), len(V)) and A.nnz == 2 * len(E)
    assert (A != A.T).nnz == 0
    deg = np.asarray(A.sum(axis=1)).ravel()
    assert sorted(set(deg)) == [5, 6] and np.sum(deg == 5) == 12


def test_cube_normals_and_areas():
    V, F = _cube()
    fn = M.face_normals(V, F)
    centre = V[F].mean(axis=1) - 0.5
    expected = np.round(centre * 2 * (np.abs(centre) == np.abs(centre).max(1, keepdims=True)))
    np.testing.assert_allclose(fn, expected, atol=1e-12)
    np.testing.assert_allclose(M.face_areas(V, F), 0.5)
    vn = M.vertex_normals(V, F)
    np.testing.assert_allclose(np.linalg.norm(vn, axis=1), 1.0)
    # each corner's normal points along its diagonal, but not exactly (triangulation weights)
    diag = (V - 0.5) / np.linalg.norm(V - 0.5, axis=1, keepdims=True)
    assert np.all(np.einsum("ij,ij->i", vn, diag) > 0.9)
    assert M.mesh_volume(V, F) == pytest.approx(1.0)
    assert M.is_manifold(F) and M.is_watertight(F)


def test_icosphere_normals_radial():
    V, F = M.icosphere(3)
    vn = M.vertex_normals(V, F)
    assert np.min(np.einsum("ij,ij->i", vn, V)) > 0.9999
    assert M.mesh_volume(V, F) == pytest.approx(4 / 3 * np.pi, rel=0.01)
    lo, hi = M.bounding_box(V)
    np.testing.assert_allclose(lo, -1, atol=1e-9)
    np.testing.assert_allclose(hi, 1, atol=1e-9)


def test_watertight_manifold_checks():
    V, F = M.icosphere(2)
    assert M.is_watertight(F) and M.is_manifold(F)
    G = F[1:]
    assert not M.is_watertight(G) and not M.is_manifold(G)
    assert M.is_manifold(G, allow_boundary=True)
    # flipped face: orientation inconsistent
    H = F.copy()
    H[0] = H[0, ::-1]
    assert M.is_watertight(H) and not M.is_manifold(H)
    # two spheres glued at one vertex: edges fine, but that vertex's link is two fans
    V2 = V + [2.0, 0, 0]
    F2 = F + len(V)
    F2[F2 == len(V)] = 0          # vertex 0 of the second sphere is vertex 0 of the first
    both = np.vstack([F, F2])
    assert M.is_watertight(both)
    assert not M.is_manifold(both)
    # a fin: three faces on one edge
    fin = np.vstack([F, [[F[0, 0], F[0, 1], len(V)]]])
    assert not M.is_watertight(fin) and not M.is_manifold(fin)


def test_springs():
    V, F = M.icosphere(1)
    S = M.structural_springs(F)
    np.testing.assert_array_equal(S, M.edges(F))
    fl = M.flex_springs(F)
    assert len(fl) == len(S)                  # closed mesh: one per edge
    # a flex spring joins two vertices two edges apart that are not neighbours
    A = M.vertex_adjacency(F, len(V)).tocsr()
    assert not np.any(np.asarray(A[fl[:, 0], fl[:, 1]]).ravel())
    assert np.all((A @ A)[fl[:, 0], fl[:, 1]] > 0)
    # two triangles sharing an edge: one flex spring, between the far corners
    T = np.array([[0, 1, 2], [1, 0, 3]], dtype=np.int32)
    np.testing.assert_array_equal(M.flex_springs(T), [[2, 3]])
    L = M.spring_lengths(V, fl)
    assert L.shape == (len(fl),) and np.all(L > M.edge_lengths(V, F).max())


def test_geodesic_on_sphere():
    V, F = M.icosphere(4)
    src = [0, 100]
    true = np.arccos(np.clip(V[src] @ V.T, -1, 1))         # great-circle distance, unit sphere
    far = true > 0.3
    D = {}
    # measured on this mesh: unfolded median 1.5%, max 4.6%; edges median 7%, max 22%
    for method, med, worst in (("unfolded", 0.025, 0.06), ("edges", 0.10, 0.25)):
        D[method] = M.geodesic_distances(V, F, src, method=method)
        assert D[method].shape == (2, len(V))
        rel = D[method][far] / true[far] - 1
        # upper bound of the inscribed polyhedron's geodesic (a hair shorter than the sphere's)
        assert rel.min() > -0.01, method
        assert np.median(rel) < med and rel.max() < worst, (method, np.median(rel), rel.max())
    assert np.all(D["unfolded"] <= D["edges"] + 1e-12)
    Dl = M.geodesic_distances(V, F, src, max_distance=0.5)
    assert np.all(np.isinf(Dl[true > 0.6]))
    S = M.geodesic_distances(V, F, src, max_distance=0.5, sparse=True)
    dense = np.where(np.isfinite(Dl), Dl, 0)
    np.testing.assert_allclose(S.toarray(), dense)


def test_self_intersections_known_cases():
    V, F = M.icosphere(3)
    assert M.self_intersections(V, F) == 0
    # two interpenetrating spheres in one mesh
    V2 = np.vstack([V, V + [1.0, 0.0, 0.0]])
    F2 = np.vstack([F, F + len(V)])
    n = M.self_intersections(V2, F2)
    assert n > 0
    P = M.intersecting_pairs(V2, F2)
    assert np.all((P[:, 0] < len(F)) & (P[:, 1] >= len(F)))   # only across the two spheres
    # the intersection circle (x = 0.5, radius sqrt(3)/2) is crossed by every pair found
    cen = V2[F2[P]].mean(axis=2)
    assert np.all(np.abs(cen[..., 0] - 0.5) < 0.2)
    # two separated spheres: none
    V3 = np.vstack([V, V + [2.5, 0.0, 0.0]])
    assert M.self_intersections(V3, F2) == 0


def test_intersecting_pairs_with_active_faces_is_the_full_test_restricted_to_them():
    V, F = M.icosphere(3)
    rng = np.random.default_rng(3)
    V2 = np.vstack([V, V * 0.9 + [1.2, 0.1, 0.0], V * 1.1 + [0.3, 1.4, 0.2]])
    F2 = np.vstack([F, F + len(V), F + 2 * len(V)])
    V2 = V2 + rng.normal(0, 0.01, V2.shape)
    full = {tuple(p) for p in M.intersecting_pairs(V2, F2)}
    assert len(full) > 50
    for frac in (0.0, 0.02, 0.3, 1.0):
        act = rng.random(len(F2)) < frac
        got = {tuple(p) for p in M.intersecting_pairs(V2, F2, active=act)}
        assert got == {p for p in full if act[p[0]] or act[p[1]]}, frac
    # a large triangle through the first sphere spans many grid cells: it pairs with the
    # active faces it cuts though it is not active itself, and so does a clustered set
    n = len(V2)
    V4 = np.vstack([V2, [[-2.0, -2.0, 0.05], [2.0, -2.0, 0.05], [0.0, 2.5, 0.05]]])
    F4 = np.vstack([F2, [[n, n + 1, n + 2]]]).astype(np.int32)
    full = {tuple(p) for p in M.intersecting_pairs(V4, F4)}
    big = len(F4) - 1
    assert sum(big in p for p in full) > 10
    near = np.linalg.norm(V4[F4].mean(1) - V4[F4[0]].mean(0), axis=1) < 0.6
    for act in (near, rng.random(len(F4)) < 0.02):
        act = act.copy()
        act[big] = False
        got = {tuple(p) for p in M.intersecting_pairs(V4, F4, active=act)}
        want = {p for p in full if act[p[0]] or act[p[1]]}
        assert got == want and any(big in p for p in want)
    with pytest.raises(M.MeshError, match="active has 3 entries"):
        M.intersecting_pairs(V2, F2, active=np.ones(3, bool))



def test_face_boxes_updated_for_moved_faces_give_the_fresh_test():
    V, F = M.icosphere(3)
    rng = np.random.default_rng(5)
    V2 = np.vstack([V, V * 0.9 + [1.2, 0.1, 0.0]])
    F2 = np.vstack([F, F + len(V)]).astype(np.int32)
    boxes = M.FaceBoxes(V2, F2)
    # move a few vertices: only the faces that use them are recomputed
    W = V2.copy()
    moved_v = rng.choice(len(W), 30, replace=False)
    W[moved_v] += rng.normal(0, 0.2, (30, 3))
    moved_f = np.isin(F2, moved_v).any(axis=1)
    boxes.update(W, moved_f)
    fresh = M.FaceBoxes(W, F2)
    for a in range(3):
        assert np.array_equal(boxes.lo[a], fresh.lo[a]) and np.array_equal(boxes.hi[a], fresh.hi[a])
        assert np.array_equal(boxes.lo[a], W[F2][:, :, a].min(axis=1))
    # the stale boxes differ, so the update did something
    assert not np.array_equal(M.FaceBoxes(V2, F2).lo[0], boxes.lo[0])
    want = M.intersecting_pairs(W, F2)
    assert len(want) > 0
    assert np.array_equal(M.intersecting_pairs(W, F2, boxes=boxes), want)
    act = moved_f
    assert np.array_equal(M.intersecting_pairs(W, F2, active=act, boxes=boxes),
                          M.intersecting_pairs(W, F2, active=act))
    with pytest.raises(M.MeshError, match="boxes are of"):
        M.intersecting_pairs(V, F, boxes=boxes)

def test_self_intersections_hand_made():
    # two triangles crossing like links of a chain -> exactly one pair
    V = np.array([[0, 0, 0], [2, 0, 0], [0, 2, 0],
                  [0.5, 0.5, -1], [0.5, 0.5, 1], [3, 3, 0.2]], dtype=np.float64)
    F = np.array([[0, 1, 2], [3, 4, 5]], dtype=np.int32)
    assert M.self_intersections(V, F) == 1
    # moved away: none
    assert M.self_intersections(V + np.array([[0, 0, 0]] * 3 + [[5, 0, 0]] * 3), F) == 0
    # pairs that share a vertex are excluded even when they cross
    G = np.array([[0, 1, 2], [0, 4, 3]], dtype=np.int32)
    assert M.self_intersections(V, G) == 0
    # a third triangle crossing both -> 2 more pairs (3 in all)
    W = np.vstack([V, [[1.0, -1, 0.5], [1.0, 3, 0.5], [1.0, 1, -3]]])
    H = np.array([[0, 1, 2], [3, 4, 5], [6, 7, 8]], dtype=np.int32)
    assert M.self_intersections(W, H) == 3


def test_remove_unreferenced_and_errors():
    V, F = M.icosphere(1)
    V2 = np.vstack([V, [[9, 9, 9]]])
    F2 = F[::-1] + 0
    W, G, kept = M.remove_unreferenced(np.vstack([[[5, 5, 5]], V2]), F2 + 1)
    np.testing.assert_allclose(W, V)
    np.testing.assert_array_equal(G, F2)
    assert np.array_equal(kept, np.arange(1, len(V) + 1))
    with pytest.raises(M.MeshError, match="shape"):
        M.face_normals(V, F[:, :2])
    with pytest.raises(M.MeshError, match="indices"):
        M.face_normals(V[:10], F)


def _pierced_sphere(depth=-1.2):
    """An icosphere with vertex 0 pushed through the far side (its fan crosses the surface)."""
    V, F = M.icosphere(2)
    W = V.copy()
    W[0] = depth * V[0]
    assert M.self_intersections(W, F) > 0
    return V, W, F


def test_untangle_backs_off_only_the_vertices_of_the_pairs():
    V, W, F = _pierced_sphere()
    pairs = M.intersecting_pairs(W, F)
    U, st = M.untangle(W, F, V_safe=V, return_stats=True)
    assert M.self_intersections(U, F) == 0
    assert st["pairs_before"] == len(pairs) and st["pairs_after"] == 0
    # Only vertices of faces in a pair moved, and all the others are bit-for-bit unchanged.
    touched = np.zeros(len(V), bool)
    touched[F[pairs.ravel()].ravel()] = True
    moved = np.any(U != W, axis=1)
    assert moved[0] and not np.any(moved & ~touched)
    assert st["vertices_moved"] >= moved.sum()
    # The pushed vertex backed off by halves along its move: it is on the segment from its
    # safe position, a power of 1/2 of the way.
    frac = np.dot(U[0] - V[0], W[0] - V[0]) / np.dot(W[0] - V[0], W[0] - V[0])
    assert np.allclose(U[0], V[0] + frac * (W[0] - V[0]))
    assert frac in (0.5, 0.25, 0.125, 0.0625, 0.0)


def test_untangle_smooths_when_there_is_no_safe_position():
    V, W, F = _pierced_sphere(-1.5)
    for safe in (None, W):                  # no safe positions, or "safe" ones that intersect
        U, st = M.untangle(W, F, V_safe=safe, return_stats=True)
        assert M.self_intersections(U, F) == 0 and st["pairs_after"] == 0
        assert np.linalg.norm(U[0]) < 1.0       # pulled back inside the sphere


def test_untangle_leaves_a_clean_mesh_and_checks_shapes():
    V, F = M.icosphere(2)
    U, st = M.untangle(V, F, V_safe=V * 0.9, return_stats=True)
    assert np.array_equal(U, V) and U is not V
    assert st == {"pairs_before": 0, "pairs_after": 0, "vertices_moved": 0, "rounds": 0}
    with pytest.raises(M.MeshError, match="V_safe has shape"):
        M.untangle(V, F, V_safe=V[:-1])


def test_untangle_backs_off_all_the_way_when_halving_is_not_enough():
    V, W, F = _pierced_sphere(-4.0)          # half way back is still through the far side
    U, st = M.untangle(W, F, V_safe=V, halvings=1, smoothing_rounds=0, return_stats=True)
    assert st["pairs_after"] == 0 and M.self_intersections(U, F) == 0
    np.testing.assert_array_equal(U[0], V[0])
    assert st["rounds"] == 2


def test_shared_geometry_helpers_match_the_plain_computations_bit_for_bit():
    rng = np.random.default_rng(5)
    V, F = M.icosphere(3)
    V = V + rng.normal(0, 0.05, V.shape)
    c = M.face_cross(V, F)
    assert np.array_equal(c, np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]]))
    assert np.array_equal(M.row_norms(c), np.linalg.norm(c, axis=1))
    assert np.array_equal(M.face_normals(V, F, cross=c), M.face_normals(V, F))
    assert np.array_equal(M.vertex_normals(V, F, cross=c), M.vertex_normals(V, F))
    want = c / np.linalg.norm(c, axis=1, keepdims=True)
    assert np.array_equal(M.face_normals(V, F), want)


def test_stable_order_is_numpys_stable_argsort():
    rng = np.random.default_rng(2)
    for n, k in ((0, 5), (1, 1), (1000, 50), (5000, 20000), (3000, 10 ** 9)):
        keys = rng.integers(0, k, n)
        got = M._stable_order(keys, k)
        assert np.array_equal(got, np.argsort(keys, kind="stable")), (n, k)
    keys = np.array([3, 1, 3, 0, 1, 3])
    assert M._stable_order(keys, 4).tolist() == [3, 1, 4, 0, 2, 5]


def test_mesh_topology_keeps_what_the_functions_compute():
    V, F = M.icosphere(2)
    top = M.MeshTopology(F, len(V))
    assert np.array_equal(top.edges(), M.edges(F)) and top.edges() is top.edges()
    assert (top.adjacency() != M.vertex_adjacency(F, len(V))).nnz == 0
    assert (top.rings(2) != M.ring_neighbourhood(M.edges(F), len(V), 2)).nnz == 0
    assert all(np.array_equal(a, b) for a, b in zip(top.edge_faces(), M.edge_faces(F)))
    R = top.ring_mean()
    assert np.allclose(np.asarray(R.sum(axis=1)).ravel(), 1.0) and R[0, 0] == pytest.approx(1 / 6)
    assert top.matches(F, len(V)) and not top.matches(F[::-1], len(V)) and not top.matches(F, len(V) + 1)
    with pytest.raises(ValueError):
        top.F[0, 0] = 1                      # shared, read-only



def test_intersecting_pairs_in_blocks_on_threads_are_the_one_block_result(monkeypatch):
    V, F = M.icosphere(3)
    rng = np.random.default_rng(8)
    V2 = np.vstack([V, V * 0.9 + [1.2, 0.1, 0.0], V * 1.1 + [0.3, 1.4, 0.2]]) + rng.normal(0, 0.01, (3 * len(V), 3))
    F2 = np.vstack([F, F + len(V), F + 2 * len(V)]).astype(np.int32)
    act = rng.random(len(F2)) < 0.2
    monkeypatch.setenv("EMC_THREADS", "1")
    one = [M.intersecting_pairs(V2, F2), M.intersecting_pairs(V2, F2, active=act)]
    monkeypatch.setenv("EMC_THREADS", "3")
    monkeypatch.setattr(M, "_MIN_ENTRIES", 100)
    assert M._parts(10_000) == 3
    cells = np.sort(rng.integers(0, 50, 1000))
    blocks = M._cell_blocks(cells, 3)
    assert blocks[0][0] == 0 and blocks[-1][1] == 1000 and len(blocks) == 3
    assert all(a[1] == b[0] and cells[b[0] - 1] != cells[b[0]] for a, b in zip(blocks, blocks[1:]))
    many = [M.intersecting_pairs(V2, F2), M.intersecting_pairs(V2, F2, active=act)]
    assert len(one[0]) > 50 and all(np.array_equal(a, b) for a, b in zip(one, many))
