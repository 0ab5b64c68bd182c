"""3D plain weaves: construction, ribbons, snags on folds, self-morphing and symmetry."""

import numpy as np
import pytest
import trimesh

import solver
from solver.model import ribbons as R
from solver.model import weaves3d as W3
from snagstudio import patterns3d as P3

MAT = solver.Material()
A = MAT.a


# ----------------------------------------------------------------------------------------- helpers
def point_map(weave, linear, shift=(0, 0, 0)):
    """(V,) index of the image of every lattice point under x -> linear @ x + shift."""
    img = weave.points @ np.asarray(linear, float).T + np.asarray(shift, float)
    lookup = {tuple(p): i for i, p in enumerate(np.rint(weave.points).astype(int).tolist())}
    return np.array([lookup[tuple(p)] for p in np.rint(img).astype(int).tolist()])


def cell_map(weave, pmap):
    """(P,) image cell of every cell under a point map."""
    key = {tuple(sorted(c)): i for i, c in enumerate(weave.cells.tolist())}
    return np.array([key[tuple(sorted(pmap[c]))] for c in weave.cells])


def symmetry_error(shape, pmap):
    """RMS distance (mm) between the substrate points and their images after the best rigid motion."""
    X = shape.point_positions
    ok = ~np.isnan(X).any(axis=1) & ~np.isnan(X[pmap]).any(axis=1)
    _, _, cost = trimesh.registration.procrustes(X[ok], X[pmap][ok], reflection=False, scale=False)
    return float(np.sqrt(cost / ok.sum()))


def address_cell(weave, f, r, c):
    hit = np.flatnonzero((weave.address == (f, r, c)).all(axis=1))
    assert len(hit) == 1
    return int(hit[0])


def angle_sum(nodes, triangles, v):
    """Sum of triangle angles at node v."""
    t = triangles[(triangles == v).any(axis=1)]
    others = np.array([[b for b in tri if b != v] for tri in t])
    e1, e2 = nodes[others[:, 0]] - nodes[v], nodes[others[:, 1]] - nodes[v]
    cos = (e1 * e2).sum(1) / np.linalg.norm(e1, axis=1) / np.linalg.norm(e2, axis=1)
    return float(np.arccos(np.clip(cos, -1, 1)).sum())


def quadric_gauss_sign(points, centre, radius):
    """Sign of the Gaussian curvature of a quadric fitted to the points within radius of centre."""
    X = points[np.linalg.norm(points - centre, axis=1) < radius] - centre
    _, _, vt = np.linalg.svd(X - X.mean(0))
    u, v, n = X @ vt[0], X @ vt[1], X @ vt[2]
    G = np.column_stack([u * u, u * v, v * v, u, v, np.ones_like(u)])
    a, b, c = np.linalg.lstsq(G, n, rcond=None)[0][:3]
    return np.sign(4 * a * c - b * b)


# a three-fold turn x -> y -> z -> x maps cone sector k onto sector k + 1
TURN3 = np.array([[0, 0, 1], [1, 0, 0], [0, 1, 0]])


@pytest.fixture(scope="module")
def cone7():
    return W3.cone(7)


@pytest.fixture(scope="module")
def cone7_rest(cone7):
    return solver.solve(np.zeros(cone7.n_cells, bool), weave=cone7)


@pytest.fixture(scope="module")
def saddle7_rest():
    w = W3.saddle(7)
    return solver.solve(np.zeros(w.n_cells, bool), weave=w)


@pytest.fixture(scope="module")
def column_rest():
    w = W3.column(3, 3, 4)
    return solver.solve(np.zeros(w.n_cells, bool), weave=w)


# ------------------------------------------------------------------------------------ construction
@pytest.mark.parametrize(
    "make,n_cells,n_ribbons,lengths",
    [
        (lambda: W3.cone(7), 147, 21, {14}),
        (lambda: W3.saddle(7), 294, 42, {14}),
        (lambda: W3.column(3, 3, 5), 78, 11, {12, 16}),
        (lambda: W3.column(3, 3, 5, cover=False), 69, 11, {12, 13}),
    ],
)
def test_ribbon_counts(make, n_cells, n_ribbons, lengths):
    w = make()
    rb = R.ribbons(w)
    assert w.n_cells == n_cells
    assert rb.n_ribbons == n_ribbons
    assert set(rb.n_cells.tolist()) == lengths
    assert np.allclose(R.ribbon_lengths(w, np.zeros(w.n_cells), MAT), A * rb.n_cells)


def test_cone_ribbons_cross_one_fold(cone7):
    rb = R.ribbons(cone7)
    for r in range(rb.n_ribbons):
        sectors = cone7.address[rb.ribbon(r)[0], 0]
        assert len(set(sectors.tolist())) == 2
        assert (np.diff(sectors) != 0).sum() == 1


@pytest.mark.parametrize(
    "make",
    [
        lambda: W3.cone(3),
        lambda: W3.saddle(3),
        lambda: W3.column(2, 3, 2),
        lambda: W3.column(2, 2, 3, cover=False),
        lambda: W3.polycube_surface(np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [1, 1, 1]])),
    ],
)
def test_weave_is_a_merged_oriented_surface(make):
    w = make()
    # one lattice point per position, every point used
    assert len(np.unique(w.points, axis=0)) == len(w.points)
    assert np.array_equal(np.unique(w.cells), np.arange(len(w.points)))
    # unit squares, address unique
    c = w.points[w.cells]
    assert np.allclose(np.linalg.norm(np.roll(c, -1, axis=1) - c, axis=2), 1.0)
    assert len(np.unique(w.address, axis=0)) == w.n_cells
    # consistently oriented: neighbours run their shared edge in opposite directions
    m = trimesh.Trimesh(w.points, np.vstack([w.cells[:, [0, 1, 2]], w.cells[:, [0, 2, 3]]]), process=False)
    assert m.is_winding_consistent
    if m.is_watertight:
        assert m.volume > 0  # normals point out of the enclosed solid
    # Euler characteristic: a disc (cone, saddle, basket) or a sphere (closed column, polycube)
    E = len(w.edges[0])
    chi = len(w.points) - E + w.n_cells
    assert chi == (2 if m.is_watertight else 1)


def test_cone_outward_normals_and_threefold_map(cone7):
    n = 7
    centroid = cone7.points[cone7.cells].mean(axis=1)
    assert ((cone7.normals * (centroid + n / 2)).sum(1) > 0).all()  # away from the cube [-n, 0]^3
    pmap = point_map(cone7, TURN3)
    cmap = cell_map(cone7, pmap)
    f, r, c = cone7.address.T
    assert np.array_equal(cone7.address[cmap], np.column_stack([(f + 1) % 3, r, c]))


def test_lattice_weave_rows_and_corners_agree():
    rows = np.array([[0, 0, 0, 2, 1], [0, 0, 0, 0, 1], [1, 0, 0, 0, -1]])  # a U channel, normals inside
    w1 = W3.lattice_weave(rows)
    corners = W3._squares_from_rows(rows)
    w2 = W3.lattice_weave(corners)
    assert np.array_equal(w1.cells, w2.cells) and np.allclose(w1.points, w2.points)
    assert np.allclose(w1.normals, [[0, 0, 1], [1, 0, 0], [-1, 0, 0]])
    cube = W3.polycube_surface(np.array([[0, 0, 0]]))
    rb = R.ribbons(cube)
    assert cube.n_cells == 6 and len(cube.points) == 8
    assert rb.n_ribbons == 3 and rb.closed.all() and (rb.n_cells == 4).all()


@pytest.mark.parametrize(
    "squares,match",
    [
        (np.array([[0, 0, 0, 3, 1]]), "axis must be 0, 1 or 2"),
        (np.array([[0, 0, 0, 2, 0]]), "sign"),
        (np.array([[[0, 0, 0], [2, 0, 0], [2, 1, 0], [0, 1, 0]]]), "square 0 is not a unit lattice square"),
        (np.array([[[0, 0, 0], [0.5, 0, 0], [0.5, 1, 0], [0, 1, 0]]]), "square 0 has corners off the integer lattice"),
        (np.array([[0, 0, 0, 2, 1], [0, 0, 0, 2, -1]]), r"squares \[0, 1\] are the same square"),
        (np.array([[0, 0, 0, 2, 1], [1, 0, 0, 2, -1]]), "cells 0 and 1 are oriented against each other"),
        (np.array([[0, 0, 0, 2, 1], [0, 0, 0, 1, -1], [0, 0, -1, 1, 1], [0, -1, 0, 2, 1]]), "shared by 4 cells"),
        (np.zeros((0, 5)), "squares must be"),
    ],
)
def test_bad_squares_raise(squares, match):
    with pytest.raises(ValueError, match=match):
        W3.lattice_weave(squares)


def test_bad_constructor_arguments():
    with pytest.raises(ValueError, match="sector size n"):
        W3.cone(0)
    with pytest.raises(ValueError, match="column height h"):
        W3.column(3, 3, 1.5)
    with pytest.raises(ValueError, match="listed twice"):
        W3.polycube_surface(np.array([[0, 0, 0], [0, 0, 0]]))
    with pytest.raises(ValueError, match="shared by 4 cells"):  # two cubes sharing only an edge
        W3.polycube_surface(np.array([[0, 0, 0], [1, 1, 0]]))


# ------------------------------------------------------------------------------------------- snags
def test_snag_block_across_a_fold(cone7):
    # sector 0 cell (i, 0) and sector 2 cell (0, i) share an edge on the fold along ray -x
    p, q = address_cell(cone7, 0, 3, 0), address_cell(cone7, 2, 0, 3)
    th = np.zeros(cone7.n_cells, bool)
    th[[p, q]] = True
    block, nb = solver.snag_blocks(cone7, th)
    assert nb == 1 and block[p] == block[q] == 0
    triv = solver.trivial_shape(cone7, th, A)
    assert (triv.quad_kind == solver.WALL).sum() == 6
    assert np.allclose(R.circumferential_lengths(cone7, th, MAT), [6 * A])
    # the two fold corners of the block are shared top nodes lifted along both normals
    shared = np.intersect1d(cone7.cells[p], cone7.cells[q])
    tops = triv.quads[triv.quad_kind == solver.TOP]
    common = np.intersect1d(tops[0], tops[1])
    assert len(common) == 2
    expect = A * (cone7.points[shared] + cone7.normals[p] + cone7.normals[q])
    got = triv.nodes[common]
    assert np.allclose(np.sort(got, axis=0), np.sort(expect, axis=0))
    shape = solver.solve(th, weave=cone7)
    assert shape.stats["relative_residual"] < 1e-8
    # the snag stands on the outer side of the rest shape
    tri_top = shape.triangles[shape.triangle_kind == solver.TOP]
    x = shape.nodes
    nrm = np.cross(x[tri_top[:, 1]] - x[tri_top[:, 0]], x[tri_top[:, 2]] - x[tri_top[:, 0]]).sum(0)
    nrm /= np.linalg.norm(nrm)
    top_c = x[np.unique(tri_top)].mean(0)
    wall_sub = np.unique(triv.quads[triv.quad_kind == solver.WALL])
    wall_sub = wall_sub[triv.node_kind[wall_sub] == solver.SUBSTRATE]
    assert (top_c - x[wall_sub].mean(0)) @ nrm > 0.5 * A


def test_bad_3d_patterns_raise(cone7):
    with pytest.raises(ValueError, match="10 entries, the weave has 147 cells"):
        solver.solve(np.zeros(10), weave=cone7)
    with pytest.raises(ValueError, match="shape"):
        solver.solve(np.zeros((7, 21)), weave=cone7)
    bad = np.zeros(cone7.n_cells)
    bad[5] = 2
    with pytest.raises(ValueError, match="cell 5 holds"):
        R.ribbon_lengths(cone7, bad, MAT)


# ------------------------------------------------------------------------------- per-face patterns
def test_face_pattern_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    for w in (W3.cone(3), W3.column(2, 3, 2), W3.polycube_surface(np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0]]))):
        th = rng.random(w.n_cells) < 0.3
        text = P3.format_face_pattern(w, th, comment=f"{w.name}\nrandom")
        assert np.array_equal(P3.parse_face_pattern(text, w), th)
        f = tmp_path / f"{w.name}.txt"
        P3.write_face_pattern(f, w, th)
        assert np.array_equal(P3.read_face_pattern(f, w), th)
    # an L-shaped polycube face has holes in its bounding grid, written '-'
    assert "-" in P3.format_face_pattern(w, np.zeros(w.n_cells, bool))


def test_face_pattern_layout_matches_address():
    w = W3.cone(3)
    text = "[face 0]\n...\n..#\n...\n[face 1]\n...\n...\n...\n; comment\n\n[sector 2]\n#..\n...\n...\n"
    th = P3.parse_face_pattern(text, w)
    assert sorted(map(tuple, w.address[th].tolist())) == [(0, 1, 2), (2, 0, 0)]


@pytest.mark.parametrize(
    "text,match",
    [
        ("[face 0]\n...\n...\n...\n[face 1]\n...\n...\n...\n", "face 2 is missing"),
        ("[face 3]\n...\n", "has no face 3"),
        ("[face 0]\n...\n[face 0]\n", "face 0 appears twice"),
        ("...\n", "before any"),
        ("[face 0]\n...\n.x.\n...\n", r"line 3, column 2: 'x'"),
        ("[face 0]\n...\n....\n...\n", r"line 3 \(face 0, row 1\) has 4 cells"),
        ("[face 0]\n...\n...\n", "face 0 has 2 rows"),
        ("[face 0]\n...\n.-.\n...\n", "cell .* exists"),
        ("[fase 0]\n", "not a face header"),
    ],
)
def test_bad_face_patterns_name_the_problem(text, match):
    w = W3.cone(3)
    full = text
    if "missing" not in match and "appears" not in match and "has no face" not in match:
        full = text + "".join(f"[face {f}]\n...\n...\n...\n" for f in (1, 2))
    with pytest.raises(ValueError, match=match):
        P3.parse_face_pattern(full, w, source="cone.txt")


def test_snag_where_no_cell_is_refused():
    w = W3.polycube_surface(np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0]]))
    text = P3.format_face_pattern(w, np.zeros(w.n_cells, bool)).replace("-", "#", 1)
    with pytest.raises(ValueError, match="has no cell at row"):
        P3.parse_face_pattern(text, w)


# ---------------------------------------------------------------------------------- self-morphing
def test_cone_rest_shape_threefold_symmetric(cone7, cone7_rest):
    pmap = point_map(cone7, TURN3)
    err = symmetry_error(cone7_rest, pmap)
    moved = np.abs(cone7_rest.nodes - cone7_rest.trivial_nodes).max()
    assert moved > A  # it did morph away from the cube corner
    assert err < 1e-5 * A
    # the same snag in each sector keeps the symmetry; three sparse snags break it
    cmap = cell_map(cone7, pmap)
    th = np.zeros(cone7.n_cells, bool)
    th[address_cell(cone7, 0, 2, 3)] = True
    th[cmap] |= th
    th[cmap] |= th
    assert th.sum() == 3 and np.array_equal(th[cmap], th)
    assert symmetry_error(solver.solve(th, weave=cone7), pmap) < 1e-5 * A
    th = np.zeros(cone7.n_cells, bool)
    th[[address_cell(cone7, 0, 2, 2), address_cell(cone7, 1, 4, 1), address_cell(cone7, 2, 1, 5)]] = True
    assert symmetry_error(solver.solve(th, weave=cone7), pmap) > 1e-2 * A  # measured 0.14 mm


def test_gaussian_curvature_sign_at_centres(cone7, cone7_rest, saddle7_rest):
    apex = int(np.flatnonzero((cone7.points == 0).all(axis=1))[0])
    for shape, sign in ((cone7_rest, 1), (saddle7_rest, -1)):
        w = shape.weave
        v = int(shape.trivial.point_node[np.flatnonzero((w.points == 0).all(axis=1))[0]])
        deficit = 2 * np.pi - angle_sum(shape.nodes, shape.triangles, v)
        assert np.sign(deficit) == sign
        X = shape.point_positions
        assert quadric_gauss_sign(X, X[np.flatnonzero((w.points == 0).all(axis=1))[0]], 2.5 * A) == sign
    # the smooth cone is rounder than the cube corner: its apex angle sum moves towards 2π
    v = int(cone7_rest.trivial.point_node[apex])
    assert angle_sum(cone7_rest.trivial_nodes, cone7_rest.triangles, v) == pytest.approx(1.5 * np.pi)


def test_column_fourfold_symmetric_closed_and_rounded(column_rest):
    w = column_rest.weave
    quarter = np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1]])
    pmap = point_map(w, quarter, shift=(3, 0, 0))
    assert symmetry_error(column_rest, pmap) < 1e-5 * A
    # still a closed surface, no gaps, bars barely stretched
    m = trimesh.Trimesh(column_rest.nodes, column_rest.triangles, process=False)
    assert m.is_watertight and m.is_winding_consistent and m.volume > 0
    L0 = column_rest.mesh.L0
    bars = column_rest.mesh.bars
    L = np.linalg.norm(column_rest.nodes[bars[:, 0]] - column_rest.nodes[bars[:, 1]], axis=1)
    assert np.abs(L - L0).max() < 0.05 * A

    # rounder: the mid-height ring's radius varies less than on the square box
    def ring_ratio(points):
        ring = points[np.isclose(w.points[:, 2], 2)]
        centre = ring.mean(0)
        d = points[np.isclose(w.points[:, 2], 4)].mean(0) - centre
        d /= np.linalg.norm(d)
        rel = ring - centre
        radius = np.linalg.norm(rel - np.outer(rel @ d, d), axis=1)
        return radius.max() / radius.min()

    square = ring_ratio(A * w.points)
    assert square == pytest.approx(np.sqrt(1.5**2 * 2) / np.sqrt(1.5**2 + 0.5**2))
    assert ring_ratio(column_rest.point_positions) < 1 + 0.5 * (square - 1)  # measured 1.075 vs 1.342


def test_closed_column_with_snags_stays_closed():
    w = W3.column(3, 3, 4)
    th = np.zeros(w.n_cells, bool)
    th[[address_cell(w, 1, 1, 1), address_cell(w, 2, 0, 3), address_cell(w, 5, 1, 1)]] = True
    shape = solver.solve(th, weave=w)
    m = trimesh.Trimesh(shape.nodes, shape.triangles, process=False)
    assert m.is_watertight and m.is_winding_consistent and m.volume > 0
    quarter = np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1]])
    assert symmetry_error(shape, point_map(w, quarter, shift=(3, 0, 0))) > 1e-3 * A


def test_member_matches_naive():
    rng = np.random.default_rng(1)
    a, b = rng.integers(0, 3, (40, 3)), rng.integers(0, 3, (15, 3))
    naive = np.array([any((row == other).all() for other in b) for row in a])
    assert np.array_equal(W3._member(a, b), naive)


def test_block_across_a_concave_fold_has_no_trivial_shape_and_says_so():
    """On the saddle, two marked cells on either side of a concave fold lift their tops onto each other: a
    clear error naming the block and its cells (it used to end in a division by zero in the kernels), which
    the GA scores with its penalty instead of stopping."""
    import solver
    from solver.design.fitness import SnagFitness
    from solver.model.weaves3d import saddle

    w = saddle(4)
    th = np.zeros(w.n_cells, dtype=bool)
    th[[35, 60]] = True  # cell 35 (normal -y) and cell 60 (normal +z) meet at a concave fold
    with pytest.raises(solver.NoTrivialShape, match=r"snag block 0 \(cells \[35, 60\]\) turns across a concave fold"):
        solver.solve(th, weave=w)
    th[60] = False
    solver.solve(th, weave=w, preset="preview")  # either cell alone is fine
    # across a convex fold (the cone's cube corner) a block is fine: its top wraps round the corner
    from solver.model.weaves3d import cone

    c = cone(3)
    cen = c.points[c.cells].mean(axis=1)
    _, ce = c.edges
    pair = next(
        (i, j)
        for i in range(c.n_cells)
        for j in range(c.n_cells)
        if i < j and set(ce[i]) & set(ce[j]) and abs(c.normals[i] @ c.normals[j]) < 0.5
    )
    assert (cen[pair[1]] - cen[pair[0]]) @ c.normals[pair[0]] < 0  # convex
    tc = np.zeros(c.n_cells, dtype=bool)
    tc[list(pair)] = True
    solver.solve(tc, weave=c, preset="preview")
    # the GA's fitness gives the documented penalty
    flat = solver.solve(np.zeros(w.n_cells, dtype=bool), weave=w)
    fit = SnagFitness(flat.nodes, flat.triangles, w, lam=0.3, preset="preview")
    th[60] = True
    ev = fit.evaluate(th)
    assert ev.failed and "concave fold" in ev.failed
    assert ev.value == pytest.approx(fit.penalty + 0.3 * 2)
