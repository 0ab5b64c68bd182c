"""Exact point-to-surface distance, registration and deviation."""

import math
import pickle
import types

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import solver
from solver.geometry import targets as st
from solver.geometry.target import Target
from solver.geometry.triangles import closest_point_naive, closest_point_on_triangles
from solver.measure.deviation import deviation, normalized_deviation, shape_deviation
from solver.geometry.registration import register, rotation_matrix
from solver.geometry.smooth import smoothed_surface
from solver import backend as _backend
from oracles import register_reference

needs_c = pytest.mark.skipif(_backend.extension("_cgeometry") is None, reason="solver._cgeometry not built")


# ----------------------------------------------------------------------------------- helpers
def bumpy(n=41, size=100.0):
    """A generic curved patch (no symmetry) as a Target, and the function z(x, y)."""
    f = lambda x, y: x**2 / 120 - y**2 / 300 + 3 * np.sin(x / 15) + 0.02 * x * y / 10
    s = np.linspace(-size / 2, size / 2, n)
    X, Y = np.meshgrid(s, s, indexing="ij")
    P = np.stack([X, Y, f(X, Y)], axis=-1).reshape(-1, 3)
    return Target(P, st.grid_faces(n, n), name="bumpy"), f


def stand_in_shape(pattern, radius=60.0, a=10.5):
    """A rest-shape stand-in with the RestShape contract: trivial shape nodes + one centre node per quad,
    4 triangles per quad, then bent onto a cylinder of ``radius`` (a smooth, curved 'rest shape')."""
    pattern = np.asarray(pattern)
    w = solver.sheet(*pattern.shape)
    theta = w.pattern_to_theta(pattern)
    tv = solver.trivial_shape(w, theta, a)
    corners = tv.nodes
    centres = corners[tv.quads].mean(axis=1)
    X = np.vstack([corners, centres])
    Q = len(tv.quads)
    c = len(corners) + np.arange(Q)
    q = tv.quads
    tri = np.stack([q, np.roll(q, -1, axis=1), np.repeat(c[:, None], 4, axis=1)], axis=2).reshape(-1, 3)
    kind = np.repeat(tv.quad_kind, 4).astype(np.int8)
    # bend: x -> arc on a cylinder about the y axis; z is the offset along the normal
    x0 = X[:, 0] - X[:, 0].mean()
    phi = x0 / radius
    r = radius + X[:, 2]
    nodes = np.stack([r * np.sin(phi), X[:, 1], r * np.cos(phi) - radius], axis=1)
    pp = np.full((len(w.points), 3), np.nan)
    pp[tv.point_node >= 0] = nodes[tv.point_node[tv.point_node >= 0]]
    return types.SimpleNamespace(
        weave=w, theta=theta, trivial=tv, nodes=nodes, triangles=tri, triangle_kind=kind, point_positions=pp, material=solver.Material()
    )


def rest_shape(pattern):
    """The real solver's rest shape when it works, else the stand-in (the solver is another issue)."""
    try:
        return solver.solve(np.asarray(pattern), preset="preview")
    except Exception:  # noqa: BLE001 - the solver being unfinished must not hide these tests
        return stand_in_shape(pattern)


# --------------------------------------------------------------------------- exact distances
def test_kernel_matches_reference_on_random_triangles():
    rng = np.random.default_rng(0)
    V = rng.normal(size=(30, 3))
    F = rng.integers(0, 30, size=(25, 3))
    F = F[(F[:, 0] != F[:, 1]) & (F[:, 1] != F[:, 2]) & (F[:, 0] != F[:, 2])]
    P = rng.normal(scale=2.0, size=(40, 3))
    T = Target(V, F)
    d, c, f = T.closest(P)
    d0, c0, f0 = closest_point_naive(P, V, T.faces)
    np.testing.assert_allclose(d, d0, atol=1e-12)
    np.testing.assert_allclose(c, c0, atol=1e-10)
    # the kernel itself, every point against every triangle, pairwise
    tris = V[T.faces]
    pr = np.repeat(P, len(tris), axis=0)
    tr = np.tile(tris, (len(P), 1, 1))
    x = closest_point_on_triangles(pr, tr[:, 0], tr[:, 1] - tr[:, 0], tr[:, 2] - tr[:, 0])
    np.testing.assert_allclose(np.linalg.norm(pr - x, axis=1).reshape(len(P), -1).min(axis=1), d0, atol=1e-12)


@pytest.mark.slow
def test_fast_equals_naive_with_mixed_face_sizes_and_far_points():
    # a fine grid with a few huge triangles attached: size classes and retries must keep it exact
    T0, _ = bumpy(n=25)
    V = np.vstack([T0.vertices, [[-300, -300, 40], [300, -300, 40], [0, 300, 40]]])
    n = len(T0.vertices)
    F = np.vstack([T0.faces, [[n, n + 1, n + 2], [0, n, n + 1]]])
    T = Target(V, F)
    assert len(T._classes) > 1
    rng = np.random.default_rng(3)
    P = np.vstack([rng.normal(scale=30, size=(60, 3)), rng.normal(scale=400, size=(20, 3))])
    np.testing.assert_allclose(T.distance(P), closest_point_naive(P, V, T.faces)[0], atol=1e-10)


def test_agrees_with_trimesh():
    trimesh = pytest.importorskip("trimesh")
    m = trimesh.creation.icosphere(subdivisions=3, radius=40.0)
    T = Target(m.vertices, m.faces)
    P = m.sample(100, seed=2) + np.random.default_rng(2).normal(scale=3.0, size=(100, 3))
    _, dt, _ = trimesh.proximity.closest_point(m, P)
    np.testing.assert_allclose(T.distance(P), dt, atol=1e-9)


def test_known_distances_plane():
    T = st.plane(size=100.0, resolution=6)
    rng = np.random.default_rng(1)
    xy = rng.uniform(-40, 40, size=(50, 2))
    h = rng.uniform(-20, 20, size=50)
    d = T.distance(np.column_stack([xy, h]))
    np.testing.assert_allclose(d, np.abs(h), atol=1e-12)
    # beyond the edge: distance to the edge line
    d = T.distance([[70.0, 0.0, 0.0], [50.0 + 3.0, 50.0 + 4.0, 0.0]])
    np.testing.assert_allclose(d, [20.0, 5.0], atol=1e-12)


def test_known_distances_sphere_polyhedron_and_analytic():
    trimesh = pytest.importorskip("trimesh")
    R = 50.0
    m = trimesh.creation.icosphere(subdivisions=4, radius=R)
    T = Target(m.vertices, m.faces)
    rng = np.random.default_rng(4)
    f = rng.choice(T.n_faces, 40, replace=False)
    cen = T.vertices[T.faces[f]].mean(axis=1)
    delta = rng.uniform(0.1, 10.0, 40)
    # outside a convex polyhedron, straight out of a face's interior: the distance is exactly delta
    np.testing.assert_allclose(T.distance(cen + delta[:, None] * T.normals[f]), delta, atol=1e-9)
    # inside a convex polyhedron the distance is the smallest distance to a face plane
    P = rng.normal(size=(30, 3)) * 15
    plane_d = ((T.vertices[T.faces[:, 0]][None] - P[:, None]) * T.normals[None]).sum(-1)
    np.testing.assert_allclose(T.distance(P), np.abs(plane_d).min(axis=1), atol=1e-9)
    # against the analytic sphere, within the chord error of the mesh
    u = rng.normal(size=(30, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    r = rng.uniform(R - 20, R + 20, 30)
    sag = R * (1 - math.cos(np.max(np.linalg.norm(T.vertices[T.faces[:, 0]] - T.vertices[T.faces[:, 1]], axis=1)) / R))
    np.testing.assert_allclose(T.distance(u * r[:, None]), np.abs(r - R), atol=sag + 1e-9)


def test_known_distances_cylinder():
    R = 50.0
    T = st.cylinder(radius=R, size=120.0, length=100.0, resolution=121)
    rng = np.random.default_rng(5)
    phi = rng.uniform(-0.8, 0.8, 40)
    y = rng.uniform(-40, 40, 40)
    r = rng.uniform(R - 15, R + 15, 40)
    P = np.column_stack([r * np.sin(phi), y, r * np.cos(phi) - R])
    h = 120.0 / 120
    sag = R * (1 - math.cos(h / R / 2))
    np.testing.assert_allclose(T.distance(P), np.abs(r - R), atol=sag + 1e-9)


def test_target_pickles_with_trees():
    T, _ = bumpy(n=21)
    P = np.random.default_rng(6).normal(scale=30, size=(50, 3))
    T2 = pickle.loads(pickle.dumps(T))
    assert T2._classes[0][1] is not None
    for a, b in zip(T.closest(P), T2.closest(P)):
        np.testing.assert_array_equal(a, b)


def test_bad_target_input():
    with pytest.raises(ValueError, match="non-finite"):
        Target([[0, 0, 0], [1, 0, 0], [np.nan, 1, 0]], [[0, 1, 2]])
    with pytest.raises(ValueError, match="empty"):
        Target(np.zeros((0, 3)), np.zeros((0, 3), int))
    with pytest.raises(ValueError, match="outside"):
        Target([[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, 1, 3]])
    with pytest.raises(ValueError, match="zero area"):
        Target([[0, 0, 0], [1, 0, 0], [2, 0, 0]], [[0, 1, 2]])
    T = st.plane(resolution=3)
    with pytest.raises(ValueError, match=r"\(n, 3\)"):
        T.distance(np.zeros((4, 2)))
    with pytest.raises(ValueError, match="row 1"):
        T.distance([[0, 0, 0], [0, np.inf, 0]])


# ------------------------------------------------------------------------------ registration
@pytest.mark.parametrize("seed", range(8))
def test_registration_recovers_rigid_motion(seed):
    T, f = bumpy(n=61)
    s = np.linspace(-42, 42, 12)
    X, Y = np.meshgrid(s, s, indexing="ij")
    sim = np.stack([X, Y, f(X, Y)], axis=-1).reshape(-1, 3)
    rng = np.random.default_rng(seed)
    # random rotations; even seeds also turned upside down
    Rm = Rotation.random(random_state=seed).as_matrix()
    if seed % 2 == 0:
        Rm = Rm @ rotation_matrix([math.pi, 0.0, 0.0])
    tm = rng.normal(scale=200.0, size=3)
    moved = sim @ Rm.T + tm
    reg = register(moved, T)
    # the registration must undo the motion: rotation @ Rm = I, and the points land back on sim
    np.testing.assert_allclose(reg.rotation @ Rm, np.eye(3), atol=2e-3)
    np.testing.assert_allclose(reg.points, sim, atol=0.1)
    assert reg.rms < 0.05  # the mesh is piecewise flat; the true surface is not
    assert np.isclose(np.linalg.det(reg.rotation), 1.0)


def test_registration_is_deterministic_and_matches_reference():
    T, f = bumpy(n=17)
    s = np.linspace(-40, 40, 6)
    X, Y = np.meshgrid(s, s, indexing="ij")
    sim = np.stack([X, Y, f(X, Y) + 0.8 * np.cos(X / 20)], axis=-1).reshape(-1, 3)  # not an exact fit
    moved = sim @ Rotation.from_euler("xyz", [2.5, 0.4, -1.0]).as_matrix().T + [10, -30, 5]
    a, b = register(moved, T), register(moved, T)
    np.testing.assert_array_equal(a.rotation, b.rotation)
    np.testing.assert_array_equal(a.distance, b.distance)
    R, t, ms_ref = register_reference(moved, T, n_starts=8, iterations=40)
    # the fast path reaches at least the plain reference's optimum
    assert a.rms**2 <= ms_ref * (1 + 1e-3) + 1e-9


def test_registration_bad_input():
    T = st.plane(resolution=3)
    with pytest.raises(ValueError, match="at least 3"):
        register([[0, 0, 0], [1, 0, 0]], T)
    with pytest.raises(ValueError, match="Target"):
        register(np.zeros((5, 3)), "not a target")
    with pytest.raises(ValueError, match="proper rotation"):
        register(np.random.default_rng(0).normal(size=(5, 3)), T, initial=(-np.eye(3), np.zeros(3)))


# --------------------------------------------------------------------------------- deviation
def _target_from(surface):
    return Target(surface.nodes, surface.triangles, name="self")


def test_rest_shape_against_itself_has_zero_deviation():
    pattern = np.zeros((7, 7), int)
    pattern[3, 2:5] = 1
    shape = rest_shape(pattern)
    surf = smoothed_surface(shape)
    dev = shape_deviation(shape, _target_from(surf))
    assert dev.hausdorff < 1e-6
    assert dev.mean_squared < 1e-12
    assert len(dev.distance) == len(surf.nodes)


def test_deviation_invariant_to_rigid_motion_of_the_shape():
    pattern = np.zeros((9, 9), int)
    pattern[4, 4] = 1
    shape = stand_in_shape(pattern, radius=70.0)
    target = st.cylinder(radius=55.0, size=110.0, resolution=81)
    d0 = shape_deviation(shape, target)
    Rm = Rotation.from_euler("zyx", [1.0, 2.8, -0.5]).as_matrix()
    moved = types.SimpleNamespace(**vars(shape))
    moved.nodes = shape.nodes @ Rm.T + [100.0, -20.0, 300.0]
    d1 = shape_deviation(moved, target)
    assert d0.mean_squared > 0.1  # a real mismatch (R 70 on R 55), so the test can fail
    np.testing.assert_allclose(d1.distance, d0.distance, atol=1e-4)
    assert math.isclose(d1.mean_squared, d0.mean_squared, rel_tol=1e-5)
    assert d0.hausdorff == d0.distance.max()


def test_normalized_deviation_uses_mean_ribbon_length():
    from solver.model.ribbons import mean_ribbon_length

    M, N = 9, 9
    w = solver.sheet(M, N)
    L = mean_ribbon_length(w, np.zeros(M * N, bool), solver.Material())
    a = solver.Material().a
    assert math.isclose(L, a * (M * N + N * M) / (M + N))
    shape = stand_in_shape(np.zeros((M, N), int), radius=60.0)
    shape.theta = np.zeros(M * N, bool)
    dev = shape_deviation(shape, st.cylinder(radius=50.0, size=110.0, resolution=61))
    assert dev.mean_ribbon_length == pytest.approx(L)
    np.testing.assert_allclose(dev.normalized, dev.distance / L)
    with pytest.raises(ValueError, match="positive"):
        normalized_deviation(dev.distance, 0.0)


def test_deviation_without_registration_and_options():
    T = st.plane(size=100.0, resolution=5)
    P = np.array([[0.0, 0.0, 2.0], [10.0, 5.0, -1.0], [20.0, -3.0, 0.5]])
    dev = deviation(P, T, register=False)
    np.testing.assert_allclose(dev.distance, [2.0, 1.0, 0.5])
    assert math.isclose(dev.mean_squared, (4 + 1 + 0.25) / 3)
    assert dev.hausdorff == 2.0
    with pytest.raises(ValueError, match="register=False"):
        deviation(P, T, register=False, initial=(np.eye(3), np.zeros(3)))
    reg = deviation(P, T)  # three points can always be laid onto a plane
    assert reg.hausdorff < 1e-6


# ------------------------------------------------------------------------------- fast search internals
def test_bounding_spheres_contain_and_are_smallest():
    from solver.geometry.triangles import bounding_spheres

    rng = np.random.default_rng(11)
    tris = rng.normal(size=(300, 3, 3))
    c, r = bounding_spheres(tris)
    assert (np.linalg.norm(tris - c[:, None], axis=2) <= r[:, None] * (1 + 1e-9)).all()
    # never larger than the centroid sphere, and the centre lies in the triangle's plane
    cen = tris.mean(axis=1)
    assert (r <= np.linalg.norm(tris - cen[:, None], axis=2).max(axis=1) * (1 + 1e-12)).all()
    nrm = np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0])
    np.testing.assert_allclose(np.einsum("ij,ij->i", c - tris[:, 0], nrm), 0.0, atol=1e-9)
    # known answers: a right triangle (midpoint of the hypotenuse) and an equilateral one (its centre)
    c, r = bounding_spheres(np.array([[[0, 0, 0], [4, 0, 0], [0, 3, 0]], [[0, 0, 0], [2, 0, 0], [1, math.sqrt(3), 0]]], float))
    np.testing.assert_allclose(c, [[2, 1.5, 0], [1, 1 / math.sqrt(3), 0]], atol=1e-12)
    np.testing.assert_allclose(r, [2.5, 2 / math.sqrt(3)], atol=1e-12)


@pytest.mark.parametrize("far_faces, budget", [(4000, 1_000_000), (5, 1_000_000), (10**9, 50)])
def test_closest_paths_agree_with_naive(monkeypatch, far_faces, budget):
    # near points (ball search), far points (k-nearest-centroid search) and tiny chunks must all be exact
    import solver.geometry.target as gtarget
    import solver.geometry.trackers as gtrack

    monkeypatch.setattr(gtarget, "_FAR_FACES", far_faces)
    monkeypatch.setattr(gtrack, "_FAR_FACES", far_faces)
    monkeypatch.setattr(gtarget, "_PAIR_BUDGET", budget)
    T, f = bumpy(n=15)
    rng = np.random.default_rng(12)
    xy = rng.uniform(-60, 60, size=(40, 2))
    P = np.column_stack([xy, f(xy[:, 0], xy[:, 1]) + rng.normal(scale=6.0, size=40)])
    P = np.vstack([P, rng.normal(scale=300.0, size=(6, 3))])
    d0, c0, f0 = closest_point_naive(P, T.vertices, T.faces)
    d, c, face = T.closest(P)
    np.testing.assert_allclose(d, d0, atol=1e-10)
    np.testing.assert_allclose(c, c0, atol=1e-8)
    # any hint, even a poor one, gives the same answer
    d2, c2, f2 = T.closest(P, hint=rng.integers(0, T.n_faces, size=len(P)))
    np.testing.assert_array_equal(d2, d)
    np.testing.assert_array_equal(f2, face)
    with pytest.raises(ValueError, match="hint"):
        T.closest(P, hint=np.full(len(P), T.n_faces))


def test_tracker_equals_fresh_queries_along_a_path():
    T, f = bumpy(n=21)
    rng = np.random.default_rng(13)
    xy = rng.uniform(-45, 45, size=(60, 2))
    P = np.column_stack([xy, f(xy[:, 0], xy[:, 1]) + rng.normal(scale=3.0, size=60)])
    tr = T.tracker()
    searched = []
    for step in range(8):
        # small moves (the ICP case: mostly answered from the cache), then one big jump (all searched)
        Rm = rotation_matrix([0.0, 0.0, 0.002 * step]) if step != 5 else rotation_matrix([0.3, 0.0, 0.0])
        Q = P @ Rm.T + (0.01 * step if step != 5 else 20.0)
        before = tr.n_searched
        d, c, face = tr.closest(Q)
        searched.append(tr.n_searched - before)
        d0, c0, f0 = T.closest(Q)
        np.testing.assert_array_equal(d, d0)
        np.testing.assert_array_equal(face, f0)
        if step in (1, 6):  # the oracle is slow: two of the steps
            np.testing.assert_allclose(d[::4], closest_point_naive(Q[::4], T.vertices, T.faces)[0], atol=1e-10)
        P = Q if step == 5 else P
    assert searched[0] == len(P) and searched[5] == len(P)
    assert min(searched[1:5]) < len(P)  # the cache did answer some points


# ------------------------------------------------ compiled box-tree search and tracker
def _assert_same_closest(a, b, atol=1e-10):
    """Exact answers agree: distances and points; faces too, except where two faces tie (a shared edge
    or vertex, where rounding may pick either)."""
    np.testing.assert_allclose(a[0], b[0], atol=atol)
    np.testing.assert_allclose(a[1], b[1], atol=1e2 * atol)
    differ = a[2] != b[2]
    assert np.all(np.abs(a[0][differ] - b[0][differ]) <= atol)


def _mixed_points(T, f, seed, n=50):
    rng = np.random.default_rng(seed)
    xy = rng.uniform(-60, 60, size=(n, 2))
    P = np.column_stack([xy, f(xy[:, 0], xy[:, 1]) + rng.normal(scale=6.0, size=n)])
    return np.vstack([P, rng.normal(scale=300.0, size=(6, 3)), T.vertices[::37]])  # near, far, on vertices


def test_box_tree_covers_every_face_once_and_nests():
    from solver.geometry.boxtree import build_bvh

    T, _ = bumpy(n=23)
    b = T._bvh
    leaves = np.flatnonzero(b["child"][:, 0] < 0)
    assert (b["count"][leaves] > 0).all()
    listed = np.concatenate([b["order"][s : s + c] for s, c in zip(b["start"][leaves], b["count"][leaves])])
    np.testing.assert_array_equal(np.sort(listed), np.arange(T.n_faces))
    tris = T.vertices[T.faces]
    for node in leaves:  # a leaf's box holds its faces
        fs = b["order"][b["start"][node] : b["start"][node] + b["count"][node]]
        assert (tris[fs].min(axis=(0, 1)) >= b["lo"][node]).all() and (tris[fs].max(axis=(0, 1)) <= b["hi"][node]).all()
    inner = np.flatnonzero(b["child"][:, 0] >= 0)
    assert (b["count"][inner] == 0).all()
    for k in (0, 1):  # an inner node's box holds its children's
        ch = b["child"][inner, k]
        ok = ch >= 0
        assert (b["lo"][ch[ok]] >= b["lo"][inner[ok]]).all() and (b["hi"][ch[ok]] <= b["hi"][inner[ok]]).all()
    # leaf size 1 and an odd face count: one empty leaf, with an empty box; searches stay exact
    small = Target(T.vertices, T.faces[:7])
    small._bvh = build_bvh(T.vertices[small.faces], small._centroids, leaf=1)
    assert (small._bvh["count"] > 0).sum() == 7 and np.isinf(small._bvh["lo"]).any()
    P = np.random.default_rng(2).normal(scale=40.0, size=(30, 3))
    _assert_same_closest(small.closest_fast(P), closest_point_naive(P, small.vertices, small.faces))


@pytest.mark.parametrize("seed", [0, 1])
def test_closest_fast_equals_naive_and_numpy(seed):
    T, f = bumpy(n=15)
    P = _mixed_points(T, f, seed)
    naive = closest_point_naive(P, T.vertices, T.faces)
    fast = T.closest_fast(P)
    _assert_same_closest(fast, naive)
    _assert_same_closest(fast, T.closest(P))
    # any hint gives the same answer
    hinted = T.closest_fast(P, hint=np.random.default_rng(seed).integers(0, T.n_faces, size=len(P)))
    np.testing.assert_array_equal(hinted[0], fast[0])
    with pytest.raises(ValueError, match="hint"):
        T.closest_fast(P, hint=np.full(len(P), T.n_faces))
    with pytest.raises(ValueError, match="row 2"):
        T.closest_fast(np.vstack([P[:2], [np.nan, 0, 0]]))


@needs_c
def test_plain_python_walk_equals_compiled():
    # the C walk is a translation of the plain Python one: the same bits, hinted or not, pruned or not
    import solver.backend as gback
    import solver.geometry.boxtree as gbox

    T, f = bumpy(n=9)
    P = _mixed_points(T, f, 3, n=20)
    hint = np.random.default_rng(3).integers(0, T.n_faces, size=len(P))
    for h in (None, hint):
        for prune in (True, False):
            _same_bits(T._walk(gbox._closest_kernel, P, h, prune), T._walk(gback.cgeometry().bvh_closest, P, h, prune))
    _same_bits(T._walk(gbox._closest_kernel, P), T.closest_fast(P, backend="c"))


def test_bvh_tracker_equals_fresh_queries_along_a_path():
    from solver.geometry.trackers import BVHTracker

    T, f = bumpy(n=21)
    if type(T.fast_tracker()) is not BVHTracker:
        pytest.skip("the numpy backend: fast_tracker is ClosestTracker")
    rng = np.random.default_rng(14)
    xy = rng.uniform(-45, 45, size=(60, 2))
    P = np.column_stack([xy, f(xy[:, 0], xy[:, 1]) + rng.normal(scale=3.0, size=60)])
    for capacity in (128, 2):  # 2: most points overflow their frontier and are walked every time
        tr = BVHTracker(T, capacity=capacity)
        searched = []
        for step in range(8):
            Rm = rotation_matrix([0.0, 0.0, 0.002 * step]) if step != 5 else rotation_matrix([0.3, 0.0, 0.0])
            Q = P @ Rm.T + (0.01 * step if step != 5 else 20.0)
            before = tr.n_searched
            got = tr.closest(Q, hint=rng.integers(0, T.n_faces, size=len(Q)) if step == 0 else None)
            searched.append(tr.n_searched - before)
            _assert_same_closest(got, T.closest(Q))
            if step in (1, 6) and capacity == 128:  # the oracle is slow: two steps, a quarter of the points
                _assert_same_closest(tuple(a[::4] for a in got), closest_point_naive(Q[::4], T.vertices, T.faces))
        assert searched[0] == len(P)
        if capacity == 128:  # the frontiers answered every later query, the big move (step 5) too
            assert max(searched[1:]) < len(P) // 10
        else:
            assert min(searched[1:]) > len(P) // 2
    with pytest.raises(ValueError, match="capacity"):
        BVHTracker(T, capacity=0)
    with pytest.raises(ValueError, match="margin"):
        BVHTracker(T, margin=-1.0)
    with pytest.raises(ValueError, match="hint"):
        BVHTracker(T).closest(P, hint=np.full(len(P), -1))


def _same_bits(a, b):
    for u, v in zip(a, b):
        np.testing.assert_array_equal(u, v)


def _tracker_path(T, P, rng, steps):
    """Point sets along a path: small random moves, a few large jumps (rotation about the patch and
    translation), then small moves again."""
    out = [P]
    for step in range(1, steps):
        if step % 7 == 3:  # a jump: far beyond any kept bound
            R = Rotation.from_rotvec(rng.normal(scale=0.2, size=3)).as_matrix()
            out.append((out[-1] - out[-1].mean(axis=0)) @ R.T + out[-1].mean(axis=0) + rng.normal(scale=8.0, size=3))
        else:
            out.append(out[-1] + rng.normal(scale=rng.choice([0.01, 0.3, 1.5]), size=P.shape))
    return out


@pytest.mark.slow
@pytest.mark.parametrize("capacity, margin", [(128, None), (8, None), (2, None), (128, 0.0), (128, 50.0)])
def test_bvh_tracker_equals_closest_fast_bit_for_bit(capacity, margin):
    # the tracker's answers (distance, closest point, face) are exactly those of one walk per query, with
    # or without its pruning bounds, along paths of small and large moves; every bound of the tracker is
    # checked by the unpruned reference (every face of every leaf within the best evaluated)
    import solver.backend as gback
    import solver.geometry.trackers as gtrack

    T, f = bumpy(n=17)
    if type(T.fast_tracker()) is not gtrack.BVHTracker:
        pytest.skip("the numpy backend: fast_tracker is ClosestTracker")
    kernel = gback.cgeometry().bvh_closest
    rng = np.random.default_rng(capacity + (7 if margin is None else int(margin)))
    P = _mixed_points(T, f, 11, n=40)
    path = _tracker_path(T, P, rng, 16)
    for hinted in (False, True):
        tr, ref = gtrack.BVHTracker(T, margin=margin, capacity=capacity), gtrack.BVHTracker(T, margin=margin, capacity=capacity)
        ref._prune = False
        for k, Q in enumerate(path):
            hint = rng.integers(0, T.n_faces, size=len(Q)) if hinted and k == 0 else None
            got = tr.closest(Q, hint=hint)
            _same_bits(got, ref.closest(Q, hint=hint))
            _same_bits(got, T.closest_fast(Q))
            _same_bits(got, T._walk(kernel, Q, prune=False))  # the walk without disk bounds
            _assert_same_closest(got, T.closest(Q))
            if k in (4, 11):  # after a jump and after small moves: the slow oracle, a third of the points
                _assert_same_closest(tuple(a[::3] for a in got), closest_point_naive(Q[::3], T.vertices, T.faces))
        assert tr.n_searched == ref.n_searched >= len(P)
        if capacity == 2:  # every frontier overflows: every point is walked every time
            assert tr.n_searched == len(P) * len(path)


def test_bvh_tracker_ties_go_to_the_lowest_face():
    # points right above grid vertices and edge midpoints of a flat, exactly representable grid are
    # equidistant (bit for bit, above a vertex) from several faces: every query must pick what one walk
    # picks, the lowest index among the nearest, also after moves that keep the ties exact
    import solver.geometry.trackers as gtrack

    n = 9
    s = np.arange(n, dtype=float) * 4.0
    X, Y = np.meshgrid(s, s, indexing="ij")
    T = Target(np.stack([X, Y, np.zeros_like(X)], axis=-1).reshape(-1, 3), st.grid_faces(n, n))
    if type(T.fast_tracker()) is not gtrack.BVHTracker:
        pytest.skip("the numpy backend: fast_tracker is ClosestTracker")
    ij = np.array([(i, j) for i in range(2, n - 2) for j in range(2, n - 2)])
    above_vertex = np.column_stack([4.0 * ij, np.full(len(ij), 3.0)])
    above_edge = above_vertex + [2.0, 0.0, 0.0]
    P = np.vstack([above_vertex, above_edge, above_vertex[:5] * [1, 1, -1]])
    naive = closest_point_naive(above_vertex, T.vertices, T.faces)
    for margin in (None, 0.0):
        tr = gtrack.BVHTracker(T, margin=margin)
        for shift in ([0, 0, 0], [4, 0, 0], [4, 4, 1], [-8, 4, 0.5], [0, 0, 0], [4, -4, 0]):
            Q = P + shift
            got = tr.closest(Q)
            _same_bits(got, T.closest_fast(Q))
            if shift == [0, 0, 0]:  # above a vertex: 6 faces at exactly 3 mm, the lowest index wins
                np.testing.assert_array_equal(got[0][: len(ij)], 3.0)
                np.testing.assert_array_equal(got[2][: len(ij)], naive[2])
                for v, face in zip(ij, got[2][: len(ij)]):
                    vid = v[0] * n + v[1]
                    assert face == np.flatnonzero((T.faces == vid).any(axis=1)).min()


@needs_c
@pytest.mark.parametrize("capacity, prune", [(16, True), (3, True), (16, False)])
def test_plain_python_tracked_kernel_equals_compiled(capacity, prune):
    # the C tracked kernel is a translation of the plain Python one: the same bits, the same frontiers
    import solver.geometry.boxtree as gbox
    import solver.geometry.trackers as gtrack

    T, f = bumpy(n=9)
    P = _mixed_points(T, f, 4, n=12)
    path = _tracker_path(T, P, np.random.default_rng(5 + capacity), 6)
    compiled, plain = gtrack.BVHTracker(T, capacity=capacity, backend="c"), gtrack.BVHTracker(T, capacity=capacity, backend="c")
    plain._kernel = gbox._tracked_kernel
    compiled._prune = plain._prune = prune
    for k, Q in enumerate(path):
        hint = np.random.default_rng(k).integers(0, T.n_faces, size=len(Q)) if k == 0 else None
        _same_bits(plain.closest(Q, hint=hint), compiled.closest(Q, hint=hint))
        for a in ("_p0", "_boxes", "_bkey", "_nbox"):
            np.testing.assert_array_equal(getattr(plain, a), getattr(compiled, a))
    assert plain.n_searched == compiled.n_searched


def test_disk_bounds_hold_for_slivers():
    # a sliver's normal is ill-determined: its vertices lie up to ~1e5 tiny off the plane of its
    # enclosing disk. Points 1 mm from a sliver's vertex along that normal, with a second face 1 + half
    # that offset away: the disk bound must not drop the sliver (the half-thickness keeps it a bound)
    import solver.backend as gback

    if gback.geometry_backend() != "c":
        pytest.skip("the numpy backend: closest_fast is Target.closest")
    kernel = gback.cgeometry().bvh_closest
    rng = np.random.default_rng(1)
    tested = dropped = 0
    while tested < 20:
        a = rng.normal(size=3)
        a /= np.linalg.norm(a)
        b = np.cross(a, rng.normal(size=3))
        b /= np.linalg.norm(b)
        o = rng.normal(size=3) * 10
        sl = np.array([o, o + 100.0 * a, o + 50.0 * a + 10 ** rng.uniform(-9.6, -8.5) * b])
        try:
            alone = Target(np.vstack([sl, sl + 300 * b]), np.array([[0, 1, 2], [3, 4, 5]]))
        except ValueError:  # the sliver and its partner both dropped as degenerate
            continue
        if alone.n_faces < 2:
            continue
        N, C = alone.normals[0], alone._centroids[0]
        off = (sl - C) @ N
        k = int(np.argmax(np.abs(off)))
        sgn = np.sign(off[k])
        P = sl[k] + sgn * N
        u = np.cross(N, a)
        u /= np.linalg.norm(u)
        q = P - sgn * N * (1.0 + 0.5 * abs(off[k]))
        T = Target(
            np.vstack([sl, q - 500 * a - 500 * u, q + 500 * a - 500 * u, q + 500 * u]), np.array([[3, 4, 5], [0, 1, 2]])
        )  # the sliver last: the other face sets the bound first
        if T.n_faces < 2:
            continue
        tested += 1
        got = T.closest_fast(P[None])
        _same_bits(got, T._walk(kernel, P[None], prune=False))
        assert got[2][0] == 1 and got[2][0] == closest_point_naive(P[None], T.vertices, T.faces)[2][0]
        assert T.closest(P[None])[2][0] == 1  # (the numpy search, whose ball pairs take the half-thickness too)
        T._thick = np.zeros_like(T._thick)  # without it the bound would drop the sliver
        dropped += T.closest_fast(P[None])[2][0] != 1
    assert dropped > 0


def test_target_pickles_with_box_tree_and_old_pickles_rebuild_it():
    T, f = bumpy(n=13)
    P = _mixed_points(T, f, 5, n=10)
    ref = T.closest_fast(P)
    T2 = pickle.loads(pickle.dumps(T))
    np.testing.assert_array_equal(T2.closest_fast(P)[0], ref[0])
    # a Target pickled before it had a box tree gets one on loading
    T3 = pickle.loads(pickle.dumps(T))
    state = dict(vars(T3))
    del state["_bvh"], state["_vertex_face"], state["_thick"]
    T4 = Target.__new__(Target)
    T4.__setstate__(state)
    np.testing.assert_array_equal(T4.closest_fast(P)[0], ref[0])
    np.testing.assert_array_equal(T4._vertex_face, T._vertex_face)
    np.testing.assert_array_equal(T4._thick, T._thick)


def test_vertex_faces_hold_their_vertex():
    T, _ = bumpy(n=11)
    for v in np.unique(T.faces)[::7]:  # the lowest-index face holding the vertex, found the slow way
        assert T._vertex_face[v] == np.flatnonzero((T.faces == v).any(axis=1))[0]
    P = T.vertices[::5] + 0.01
    d, c, nrm, face = T.nearest_vertex_face(P)
    d0, c0, _ = T.nearest_vertex(P)
    np.testing.assert_array_equal(c, c0)
    tri = T.vertices[T.faces[face]]  # (n, 3, 3): the hint face has the nearest vertex as a corner
    assert (np.abs(tri - c[:, None, :]).max(axis=2) == 0).any(axis=1).all()


@needs_c
@pytest.mark.parametrize("beta", [0.0, 0.1])
def test_compiled_normal_equations_match_numpy(beta):
    # the C pass against the batched numpy formulas (to rounding: another summation order) and against
    # its plain Python reference (bit for bit)
    import solver.geometry.icp as rg

    rng = np.random.default_rng(int(beta * 10))
    y = rng.normal(scale=30.0, size=(5, 40, 3))
    c = y + rng.normal(size=y.shape)
    n = rng.normal(size=y.shape)
    n /= np.linalg.norm(n, axis=2, keepdims=True)
    got = rg.normal_equations(y, c, n, beta, backend="c")
    for a, b in zip(got, rg.normal_equations(y, c, n, beta, backend="numpy")):
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-9)
    plain = np.empty((5, 3)), np.empty((5, 6, 6)), np.empty((5, 6)), np.empty(5)
    rg._normal_equations_loop(y, c, n, beta, *plain)
    _same_bits(got, plain)


@needs_c
@pytest.mark.parametrize("beta, damping", [(0.0, 1e-9), (0.1, 1e-9), (0.03, 1e-3), (0.5, 16.0)])
def test_compiled_steps_match_numpy(beta, damping):
    # the compiled Gauss-Newton step with its pose update (coarse and middle stages) and the exact stage's
    # step (normals from the closest points) against the numpy functions they replace
    import solver.geometry.icp as rg

    rng = np.random.default_rng(int(beta * 100) + 7)
    B, m = 5, 40
    y = rng.normal(scale=30.0, size=(B, m, 3))
    c = y + rng.normal(size=y.shape)
    n = rng.normal(size=y.shape)
    n /= np.linalg.norm(n, axis=2, keepdims=True)
    R = rotation_matrix(rng.normal(size=(B, 3)))
    t = rng.normal(scale=10.0, size=(B, 3))
    x = rng.normal(scale=25.0, size=(m, 3))
    d = np.abs(rng.normal(size=m)) + 0.1
    d[3] = 0.0  # a node on the surface: no normal
    cx = x @ R[0].T + t[0] + rng.normal(size=(m, 3))
    fast = rg.step_and_compose(y, c, n, R, t, beta, damping, points=x, backend="c")
    fast_exact = rg.exact_step(x, R[0], t[0], d, cx, beta, damping, backend="c")
    slow = rg.step_and_compose(y, c, n, R, t, beta, damping, points=x, backend="numpy")
    slow_exact = rg.exact_step(x, R[0], t[0], d, cx, beta, damping, backend="numpy")
    for a, b in zip(fast, slow):
        np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-10)
    for a, b in zip(fast_exact, slow_exact):
        np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-10)
    assert np.all(np.abs(fast[0][0] - R[0]) > 0) and fast_exact[3] > 0  # the steps are not trivial
    # and bit for bit their plain Python references
    B = len(R)
    out = np.empty((B, 3, 3)), np.empty((B, 3)), np.empty(B), np.empty(B), np.empty(B)
    moved = np.empty((B, m, 3))
    rg._step_compose_loop(y, c, n, beta, damping, R, t, *out, x, moved)
    _same_bits(fast, out + (moved,))
    Ro, to, yo = np.empty((3, 3)), np.empty(3), np.empty((m, 3))
    gwt = rg._exact_step_loop(x, R[0], t[0], d, cx, beta, damping, Ro, to, yo)
    _same_bits(fast_exact, (Ro, to, yo) + tuple(gwt))


@needs_c
def test_registration_on_numpy_matches():
    # the numpy paths (closest, ClosestTracker, numpy normal equations) are kept as the fallback and oracle
    import solver.geometry.trackers as gtrack

    T, f = bumpy(n=41)
    s = np.linspace(-40, 40, 10)
    X, Y = np.meshgrid(s, s, indexing="ij")
    sim = np.stack([X, Y, f(X, Y) + 2.0 * np.cos(X / 17) * np.sin(Y / 23)], axis=-1).reshape(-1, 3)
    moved = sim @ Rotation.from_euler("xyz", [2.0, -0.7, 0.4]).as_matrix().T + [40, 10, -25]
    fast = register(moved, T, backend="c")
    assert type(T.fast_tracker(backend="numpy")) is gtrack.ClosestTracker
    slow = register(moved, T, backend="numpy")  # nearest vertices from the k-d trees
    T2 = Target(T.vertices, T.faces, backend="numpy")
    same = register(moved, T2)  # the target's backend is the default
    _same_bits((same.rotation, same.translation, same.distance, same.face), (slow.rotation, slow.translation, slow.distance, slow.face))
    np.testing.assert_allclose(fast.rotation, slow.rotation, atol=1e-6)
    np.testing.assert_allclose(fast.distance, slow.distance, atol=1e-6)
    assert fast.rms > 0.3  # not an exact fit, so the optimum is a real compromise


def test_without_the_extension_geometry_runs_on_numpy():
    # as where no C compiler built solver._cgeometry (and numba is absent): "auto" is numpy, distances,
    # trackers and registration answer, and backend='c' is one clear error
    import os
    import subprocess
    import sys

    code = (
        "import sys; sys.modules['solver._cgeometry'] = None; sys.modules['numba'] = None\n"
        "import numpy as np\n"
        "from solver.geometry import targets as st\n"
        "from solver.geometry.target import Target\n"
        "from solver.geometry.triangles import closest_point_naive\n"
        "from solver.backend import geometry_backend\n"
        "from solver.geometry.registration import register, rotation_matrix\n"
        "T = st.plane(resolution=9)\n"
        "P = np.random.default_rng(0).normal(scale=20.0, size=(30, 3))\n"
        "d, _, _ = T.closest_fast(P)\n"
        "dt, _, _ = T.fast_tracker().closest(P)\n"
        "V = T.vertices[::7] @ rotation_matrix([0.1, -0.2, 0.3]).T + [3.0, -2.0, 1.0]\n"
        "reg = register(V, T)\n"
        "print(geometry_backend(), T.backend, type(T.fast_tracker()).__name__,\n"
        "      np.allclose(d, closest_point_naive(P, T.vertices, T.faces)[0], atol=1e-10),\n"
        "      np.array_equal(d, dt), reg.rms < 1e-6,\n"
        "      'numba' in [m.split('.')[0] for m in sys.modules if sys.modules[m] is not None])\n"
        "Target(T.vertices, T.faces, backend='c')"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, env=dict(os.environ))
    assert out.stdout.split() == ["numpy", "numpy", "ClosestTracker", "True", "True", "True", "False"], out.stderr
    assert out.returncode != 0 and "backend='c' asked for, but the C extension solver._cgeometry was not built" in out.stderr


@pytest.mark.parametrize("patch", ["calf_9x9", "knee_9x9"])
def test_registration_on_scans_finds_the_same_optimum_from_any_pose(patch):
    # real scan patches and a real rest shape: random rigid motions (some upside down) all end at the
    # pose found from the unmoved shape, and no worse than the plain reference
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "assets" / "targets" / f"{patch}.ply"
    if not path.is_file():
        pytest.skip(f"{path} not shipped")
    from snagstudio.targets import load_target

    T = load_target(path)
    pattern = np.zeros((9, 9), int)
    pattern[4, 4] = 1
    x = smoothed_surface(rest_shape(pattern)).nodes
    base = register(x, T)
    for seed in range(4):
        Rm = Rotation.random(random_state=100 + seed).as_matrix()
        if seed % 2:
            Rm = Rm @ rotation_matrix([0.0, math.pi, 0.0])
        moved = x @ Rm.T + np.random.default_rng(seed).normal(scale=150.0, size=3)
        reg = register(moved, T)
        assert reg.rms**2 <= base.rms**2 * (1 + 2e-3), (seed, reg.rms, base.rms)
    _, _, ms_ref = register_reference(x, T, n_starts=4, iterations=15)
    assert base.rms**2 <= ms_ref * (1 + 1e-3) + 1e-9
