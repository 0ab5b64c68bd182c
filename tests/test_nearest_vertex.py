"""Exact nearest-point grids (solver.geometry.pointgrid.build_point_grid / nearest_point) and the Target's
nearest-vertex queries built on them: the same answers as scipy's cKDTree."""

import pickle
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree

import solver.geometry.pointgrid as ggrid
from solver.geometry import targets as st
from solver.geometry.target import Target
from solver.geometry.pointgrid import build_point_grid, nearest_point

from solver import backend as _backend

CALF = Path(__file__).resolve().parents[1] / "assets" / "targets" / "calf_9x9.ply"

HAS_C = _backend.extension("_cgeometry") is not None
needs_c = pytest.mark.skipif(not HAS_C, reason="solver._cgeometry not built: the k-d trees answer")


# ----------------------------------------------------------------------------------- helpers
def expected(pts, Q, ids=None):
    """cKDTree's distances, and the smallest label among the equidistant nearest points (checked to be
    fewer than k)."""
    ids = np.arange(len(pts)) if ids is None else np.asarray(ids)
    k = min(16, len(pts))
    d, i = cKDTree(pts).query(Q, k=k)
    d, i = d.reshape(len(Q), k), i.reshape(len(Q), k)
    tied = d == d[:, :1]
    assert k == len(pts) or not tied[:, -1].any(), "too many ties for the oracle"
    lab = np.where(tied, ids[i], np.iinfo(np.int64).max).min(axis=1)
    return d[:, 0], lab, tied.sum(axis=1) > 1


def assert_same_as_tree(pts, Q, grid=None, ids=None, kernel=None):
    """The grid's answers equal cKDTree's: the distances bit for bit, the labels exactly (the smallest
    label where the nearest point is not unique). Returns the grid."""
    if grid is None:
        grid = build_point_grid(pts, ids=ids)
    d_ref, lab_ref, tie = expected(pts, Q, ids)
    if kernel is None:
        d, lab = nearest_point(grid, Q)
    else:
        d, lab = ggrid.grid_query(grid, Q, kernel=kernel)[:2]
    np.testing.assert_array_equal(d, d_ref)
    np.testing.assert_array_equal(lab, lab_ref)
    # where the nearest point is unique, the tree's own index too
    t_lab = (np.arange(len(pts)) if ids is None else np.asarray(ids))[cKDTree(pts).query(Q)[1]]
    np.testing.assert_array_equal(lab[~tie], t_lab[~tie])
    return grid


def queries(pts, rng, n=300):
    """Points around a point set: inside its box, near its points, on them, far outside (1000 times its
    size away, in every direction), and just outside the list grid's margin."""
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    size = max(float(np.max(hi - lo)), 1.0)
    centre = 0.5 * (lo + hi)
    box = rng.uniform(lo - 0.3 * size, hi + 0.3 * size, size=(n, 3))
    near = pts[rng.integers(0, len(pts), n)] + rng.normal(scale=0.05 * size, size=(n, 3))
    on = pts[rng.integers(0, len(pts), n // 3)]
    u = rng.normal(size=(n // 3, 3))
    far = centre + 1000.0 * size * u / np.linalg.norm(u, axis=1, keepdims=True)
    axis_far = centre + np.repeat(np.eye(3), 2, axis=0) * np.tile([1000.0 * size, -1000.0 * size], 3)[:, None]
    return np.vstack([box, near, on, far, axis_far])


def random_sets():
    rng = np.random.default_rng(3)
    s = np.linspace(-40, 40, 23)
    X, Y = np.meshgrid(s, s, indexing="ij")
    sheet = np.stack([X, Y, X**2 / 100 - Y**2 / 150 + 3 * np.sin(X / 9)], axis=-1).reshape(-1, 3)
    u = rng.normal(size=(800, 3))
    sphere = 30.0 * u / np.linalg.norm(u, axis=1, keepdims=True)
    return {
        "cube": rng.uniform(-50, 50, size=(700, 3)),
        "sheet": sheet + rng.normal(scale=0.3, size=sheet.shape),
        "sphere": sphere,  # its centre is equidistant from all points: the longest lists
        "thin": rng.normal(size=(400, 3)) * [60.0, 5.0, 0.01],
        "clusters": np.repeat(rng.uniform(-80, 80, size=(6, 3)), 50, axis=0) + rng.normal(size=(300, 3)),
        "few": rng.uniform(-5, 5, size=(7, 3)),
        "offset": rng.uniform(-20, 20, size=(300, 3)) + [1e6, -2e6, 5e5],  # rounding of large coordinates
    }


# ------------------------------------------------------------------------------- point sets
@pytest.mark.parametrize("name", list(random_sets()))
@pytest.mark.parametrize("lists", [True, False])
def test_equals_kdtree_on_random_point_sets(name, lists):
    pts = random_sets()[name]
    rng = np.random.default_rng(len(pts))
    Q = queries(pts, rng)
    g = build_point_grid(pts, lists=lists)
    assert g["list_shape"].any() == lists
    assert_same_as_tree(pts, Q, grid=g)


def test_lattice_points_and_queries_tie_to_the_smallest_label():
    # every query on the lattice's points, edge midpoints, face and cell centres: many exact ties
    s = np.arange(6.0)
    pts = np.stack(np.meshgrid(s, s, s, indexing="ij"), axis=-1).reshape(-1, 3)
    pts = pts[np.random.default_rng(0).permutation(len(pts))]
    h = np.arange(-1.0, 6.5, 0.5)
    Q = np.stack(np.meshgrid(h, h, h, indexing="ij"), axis=-1).reshape(-1, 3)
    for lists in (True, False):
        g = build_point_grid(pts, lists=lists)
        assert_same_as_tree(pts, Q, grid=g)
        # and with labels in another order than the rows
        ids = np.random.default_rng(1).permutation(len(pts)) * 3 + 5
        assert_same_as_tree(pts, Q, grid=build_point_grid(pts, ids=ids, lists=lists), ids=ids)
    d, _, tie = expected(pts, Q)
    assert tie.sum() > len(Q) // 2  # the test did see ties


def test_duplicate_points_go_to_the_smallest_index():
    rng = np.random.default_rng(5)
    base = rng.uniform(-10, 10, size=(60, 3))
    pts = np.vstack([base, base[::-1], base[:20]])  # every point two or three times
    Q = np.vstack([queries(base, rng, n=150), base])
    for lists in (True, False):
        g = build_point_grid(pts, lists=lists)
        d, lab = nearest_point(g, Q)
        d_ref, lab_ref, tie = expected(pts, Q)
        np.testing.assert_array_equal(d, d_ref)
        np.testing.assert_array_equal(lab, lab_ref)
        assert tie.all() and (lab < 60).all()  # the first copy wins


def test_degenerate_sets_flat_line_single_point():
    rng = np.random.default_rng(8)
    flat = np.column_stack([rng.uniform(-30, 30, size=(200, 2)), np.full(200, 4.25)])
    line = np.column_stack([np.linspace(0, 10, 50), np.full(50, 1.0), np.full(50, -2.0)])
    single = np.array([[1.5, -2.0, 3.0]])
    same = np.repeat(single, 4, axis=0)
    for pts in (flat, line, single, same):
        Q = queries(pts, rng, n=100)
        for lists in (True, False):
            g = build_point_grid(pts, lists=lists)
            assert (g["geo"][2, 0] > 0) and np.isfinite(g["geo"]).all()
            assert_same_as_tree(pts, Q, grid=g)
    g = build_point_grid(single)
    assert np.prod(g["shape"][0]) == 1 and not g["list_shape"].any()  # one cell; no list grid
    d, lab = nearest_point(g, [[1.5, -2.0, 4.0]])
    assert d[0] == 1.0 and lab[0] == 0


def test_queries_on_cell_boundaries_and_list_box_edges():
    rng = np.random.default_rng(11)
    pts = rng.uniform(-20, 20, size=(300, 3))
    g = build_point_grid(pts)
    lo, (h, _, _) = g["geo"][0], g["geo"][2]
    axes = g["shape"][1]
    # point-grid cell boundaries (in the grid's axes order) and list-grid cell boundaries
    Q = rng.uniform(-25, 25, size=(600, 3))
    j = rng.integers(0, 3, size=600)
    Q[np.arange(600), axes[j]] = lo[j] + h * rng.integers(0, 8, size=600)
    if g["list_shape"].any():
        llo, lh = g["list_geo"][0], g["list_geo"][1, 0]
        R = rng.uniform(-25, 25, size=(600, 3))
        j = rng.integers(0, 3, size=600)
        R[np.arange(600), j] = llo[j] + lh * rng.integers(0, g["list_shape"][j] + 1)
        Q = np.vstack([Q, R, llo, llo + lh * g["list_shape"]])  # the list box's corners
    for q in (Q, np.nextafter(Q, np.inf), np.nextafter(Q, -np.inf)):
        assert_same_as_tree(pts, q, grid=g)


def test_lists_hold_every_nearest_point_of_their_cell():
    # the bisector tests only drop points nearer to none of the cell's points: random queries in a few
    # cells find their brute-force nearest (and every tied one) in the cell's list
    rng = np.random.default_rng(2)
    pts = random_sets()["sheet"]
    g = build_point_grid(pts, lists=True)
    llo, lh, dims = g["list_geo"][0], g["list_geo"][1, 0], g["list_shape"]
    for cell in rng.integers(0, np.prod(dims), size=40):
        i = np.array(np.unravel_index(cell, dims))
        q = llo + (i + rng.uniform(0, 1, size=(50, 3))) * lh
        listed = set(g["ids"][g["list"][g["list_start"][cell] : g["list_start"][cell + 1]]])
        d2 = ((q[:, None, :] - pts[None]) ** 2).sum(axis=2)
        for row in d2:
            assert set(np.flatnonzero(row == row.min())) <= listed
    lengths = np.diff(g["list_start"])
    assert (lengths >= 1).all() and np.median(lengths) < 20  # short lists: the point of the grid


@needs_c
def test_plain_python_loops_equal_compiled():
    # the C loops are translations of the plain Python ones: the same lists, the same answers
    rng = np.random.default_rng(4)
    xy = rng.uniform(-20, 20, size=(90, 2))
    pts = np.column_stack([xy, 0.02 * xy[:, 0] ** 2 + np.sin(xy[:, 1] / 5)])
    g = build_point_grid(pts, lists=False)
    plain = ggrid._list_grid(g, ggrid._grid_list_kernel)
    compiled = ggrid._list_grid(g, ggrid._c_list_kernel)
    for k in plain:
        np.testing.assert_array_equal(plain[k], compiled[k])
    g.update(compiled)
    Q = queries(pts, rng, n=60)
    V, N = rng.normal(size=(90, 3)), rng.normal(size=(90, 3))
    for grid in (g, build_point_grid(pts, lists=False)):  # the lists, and the rings alone
        a = ggrid.grid_query(grid, Q, V, N, kernel=ggrid._grid_kernel)
        b = ggrid.grid_query(grid, Q, V, N)
        for x, y in zip(a, b):
            np.testing.assert_array_equal(x, y)
        assert_same_as_tree(pts, Q, grid=grid, kernel=ggrid._grid_kernel)


def test_list_grid_over_budget_is_dropped_and_the_rings_answer():
    pts = random_sets()["sphere"]
    g = build_point_grid(pts, lists=False)
    kernel = ggrid._c_list_kernel if HAS_C else ggrid._grid_list_kernel
    small = ggrid._list_grid(g, lambda lgeo, dims, levels, budget, p, lstart: kernel(lgeo, dims, levels, 50, p, lstart))
    assert not small["list_shape"].any() and len(small["list"]) == 0
    g.update(small)
    assert_same_as_tree(pts, queries(pts, np.random.default_rng(6), n=100), grid=g)


def test_bad_input():
    with pytest.raises(ValueError, match="points"):
        build_point_grid(np.zeros((0, 3)))
    with pytest.raises(ValueError, match="row 1"):
        build_point_grid([[0, 0, 0], [np.nan, 0, 0]])
    with pytest.raises(ValueError, match="ids"):
        build_point_grid(np.zeros((3, 3)), ids=[0, 1])
    with pytest.raises(ValueError, match="occupancy"):
        build_point_grid(np.zeros((3, 3)), occupancy=0.0)
    g = build_point_grid(np.eye(3))
    with pytest.raises(ValueError, match="row 0"):
        nearest_point(g, [[np.inf, 0, 0]])
    for kernel in (None, ggrid._grid_kernel) if HAS_C else (ggrid._grid_kernel,):
        assert ggrid.grid_query(g, [[np.nan, 0, 0]], kernel=kernel) is None  # the Target then asks its k-d tree
        assert ggrid.grid_query(g, [1.0, 2.0, 3.0], kernel=kernel) is None  # not (n, 3): likewise
    d, lab = nearest_point(g, [0.2, 0.9, 0.0])
    assert lab.shape == (1,) and lab[0] == 1


# ----------------------------------------------------------------------------------- Target
def calf():
    trimesh = pytest.importorskip("trimesh")
    if not CALF.is_file():
        pytest.skip(f"{CALF} not shipped")
    return Target.from_trimesh(trimesh.load(CALF, process=False), name="calf_9x9")


def bumpy(n=41, size=100.0):
    f = lambda x, y: x**2 / 120 - y**2 / 300 + 3 * np.sin(x / 15) + 0.02 * x * y / 10
    s = np.linspace(-size / 2, size / 2, n)
    X, Y = np.meshgrid(s, s, indexing="ij")
    P = np.stack([X, Y, f(X, Y)], axis=-1).reshape(-1, 3)
    return Target(P, st.grid_faces(n, n), name="bumpy")


def tree_answers(T, P):
    """The k-d tree versions of the three queries (Target's code before the grids)."""
    d, i = T._vertex_tree.query(P)
    v = T._used[i]
    dc, ic = T._coarse_tree.query(P)
    c = T._coarse[ic]
    return (
        (d, T.vertices[v], T.vertex_normals[v]),
        (d, T.vertices[v], T.vertex_normals[v], T._vertex_face[v]),
        (dc, T.vertices[c], T.vertex_normals[c]),
    )


def target_queries(T, rng):
    v = T.vertices[T._used]
    size = float(np.ptp(v, axis=0).max())
    f = rng.integers(0, T.n_faces, 400)
    w = rng.dirichlet([1, 1, 1], 400)
    on_faces = np.einsum("fij,fi->fj", T.vertices[T.faces[f]], w)
    return np.vstack(
        [
            v[rng.integers(0, len(v), 1024)] + rng.normal(scale=5.0, size=(1024, 3)),  # the registration's kind
            on_faces + T.normals[f] * rng.normal(scale=0.5, size=(400, 1)),  # near the surface
            v[::3],  # exactly on vertices
            queries(v, rng, n=200),  # around, and 1000 sizes away
            T.centroid + 1000.0 * size * np.eye(3),
        ]
    )


def assert_target_same_as_trees(T, P):
    d_ref, lab_ref, tie = expected(T.vertices[T._used], P, T._used)
    got = (T.nearest_vertex(P), T.nearest_vertex_face(P), T.nearest_coarse_vertex(P))
    ref = tree_answers(T, P)
    for g, r in zip(got, ref):
        np.testing.assert_array_equal(g[0], r[0])  # distances: the same bits
        for a, b in zip(g[1:], r[1:]):  # positions, normals, faces: the same where the nearest is unique
            np.testing.assert_array_equal(a[~tie], b[~tie])
    np.testing.assert_array_equal(got[0][1], T.vertices[lab_ref])  # ties: the lowest vertex index
    np.testing.assert_array_equal(got[1][3], T._vertex_face[lab_ref])
    return got


def test_calf_target_equals_kdtree():
    T = calf()
    assert T._coarse_grid is T._vertex_grid  # 885 vertices: the coarse set is all of them
    rng = np.random.default_rng(9)
    P = target_queries(T, rng)
    assert_target_same_as_trees(T, P)
    if T.backend == "c":
        assert T._vertex_grid["list_shape"].any()
        # most queries were answered from the lists, the far ones by the rings
        g = T._vertex_grid
        f = (P - g["list_geo"][0]) * g["list_geo"][1, 1]
        inside = ((f >= 0) & (f < g["list_shape"])).all(axis=1)
        assert 0.9 < inside.mean() < 1.0


def test_target_with_a_thinned_coarse_set():
    T = bumpy(n=61)  # 3721 vertices: the coarse set is thinned to about 2000
    assert len(T._coarse) < len(T._used) and T._coarse_grid is not T._vertex_grid
    rng = np.random.default_rng(10)
    P = target_queries(T, rng)
    assert_target_same_as_trees(T, P)
    d_ref, lab_ref, _ = expected(T.vertices[T._coarse], P, T._coarse)
    d, x, _ = T.nearest_coarse_vertex(P)
    np.testing.assert_array_equal(d, d_ref)
    np.testing.assert_array_equal(x, T.vertices[lab_ref])


@needs_c
def test_target_on_numpy_uses_the_trees():
    T = bumpy(n=21)
    T.backend = "c"
    P = target_queries(T, np.random.default_rng(12))
    fast = (T.nearest_vertex(P), T.nearest_vertex_face(P), T.nearest_coarse_vertex(P))
    slow = (T.nearest_vertex(P, backend="numpy"), T.nearest_vertex_face(P, backend="numpy"), T.nearest_coarse_vertex(P, backend="numpy"))
    tree = tree_answers(T, P)
    for a, b, c in zip(fast, slow, tree):
        for y, z in zip(b, c):
            np.testing.assert_array_equal(y, z)  # numpy: the k-d trees' answers
        np.testing.assert_array_equal(a[0], b[0])  # C: the same distance bits
    T2 = Target(T.vertices, T.faces, backend="numpy")  # built on numpy: no list grid, and the trees answer
    assert T2.backend == "numpy" and not T2._vertex_grid["list_shape"].any()
    np.testing.assert_array_equal(T2.nearest_vertex(P)[0], fast[0][0])
    with pytest.raises(ValueError, match="backend"):
        Target(T.vertices, T.faces, backend="numba")


def test_target_single_point_and_other_shapes_behave_as_before():
    T = bumpy(n=11)
    p = T.vertices[7] + 0.3
    d, x, nrm = T.nearest_vertex(p)  # a (3,) point: the tree's scalar answer, as before
    d0, i0 = T._vertex_tree.query(p)
    assert np.ndim(d) == 0 and d == d0 and np.array_equal(x, T.vertices[T._used[i0]])
    d, x, nrm = T.nearest_vertex([p])
    assert d.shape == (1,) and x.shape == (1, 3) and d[0] == d0
    d, x, nrm = T.nearest_vertex(np.zeros((0, 3)))
    assert d.shape == (0,) and x.shape == (0, 3)
    P32 = (T.vertices[::4] + 0.25).astype(np.float32)
    np.testing.assert_array_equal(T.nearest_vertex(P32)[0], T._vertex_tree.query(P32)[0])


def test_target_pickles_with_grids_and_old_pickles_rebuild_them():
    T = calf()
    P = target_queries(T, np.random.default_rng(13))
    ref = assert_target_same_as_trees(T, P)
    T2 = pickle.loads(pickle.dumps(T))
    assert T2._coarse_grid is T2._vertex_grid  # shared, not copied
    for a, b in zip(ref, (T2.nearest_vertex(P), T2.nearest_vertex_face(P), T2.nearest_coarse_vertex(P))):
        for x, y in zip(a, b):
            np.testing.assert_array_equal(x, y)
    # a Target pickled before the grids existed gets them on loading
    state = dict(vars(pickle.loads(pickle.dumps(T))))
    del state["_vertex_grid"], state["_coarse_grid"]
    T3 = Target.__new__(Target)
    T3.__setstate__(state)
    for k, v in T._vertex_grid.items():
        np.testing.assert_array_equal(T3._vertex_grid[k], v)
    for a, b in zip(ref, (T3.nearest_vertex(P), T3.nearest_vertex_face(P), T3.nearest_coarse_vertex(P))):
        for x, y in zip(a, b):
            np.testing.assert_array_equal(x, y)
    # ... also when it lacks the older additions too
    del state["_bvh"], state["_vertex_face"]
    T4 = Target.__new__(Target)
    T4.__setstate__(state)
    np.testing.assert_array_equal(T4.nearest_vertex_face(P)[3], ref[1][3])
