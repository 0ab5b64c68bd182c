"""Ribbons of any weave: vectorised finder against the naive walker, lengths and take-up."""

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

import solver
from solver.model import ribbons as R
from solver.model import weaves3d as W3

MAT = solver.Material()
A = MAT.a


def canonical(cells, enter, closed):
    """A ribbon as a comparable key: passages (cell, edge pair), up to reversal (and rotation if closed)."""
    seq = [(int(c), int(e) % 2) for c, e in zip(cells, enter)]
    cands = [seq, seq[::-1]]
    if closed:
        cands = [s[i:] + s[:i] for s in cands for i in range(len(s))]
    return (bool(closed), min(tuple(s) for s in cands))


def fast_vs_walker(weave):
    rb = R.ribbons(weave)
    fast = sorted(canonical(*rb.ribbon(r), rb.closed[r]) for r in range(rb.n_ribbons))
    slow = sorted(canonical(c, e, cl) for c, e, cl in R.walk_ribbons(weave))
    assert fast == slow
    return rb


def check_consistent(weave, rb):
    """Every passage once; consecutive cells are neighbours through exit -> entry edges."""
    P = weave.n_cells
    assert rb.offsets[-1] == 2 * P
    seen = np.zeros((P, 2), int)
    np.add.at(seen, (rb.cells, rb.enter % 2), 1)
    assert (seen == 1).all()
    nbr, nbr_edge = R.edge_neighbours(weave)
    for r in range(rb.n_ribbons):
        cells, enter = rb.ribbon(r)
        ex = (enter + 2) % 4
        assert (nbr[cells[:-1], ex[:-1]] == cells[1:]).all()
        assert (nbr_edge[cells[:-1], ex[:-1]] == enter[1:]).all()
        if rb.closed[r]:
            assert nbr[cells[-1], ex[-1]] == cells[0]
        else:
            assert nbr[cells[0], enter[0]] == -1 and nbr[cells[-1], ex[-1]] == -1
        assert (rb.cell_ribbon[cells, enter % 2] == r).all()
        assert (rb.cell_position[cells, enter % 2] == np.arange(len(cells))).all()


@pytest.mark.parametrize("M,N", [(1, 1), (1, 4), (3, 2), (9, 9)])
def test_sheet_ribbons_families(M, N):
    w = solver.sheet(M, N)
    rb = fast_vs_walker(w)
    check_consistent(w, rb)
    assert rb.n_ribbons == M + N
    assert not rb.closed.any()
    fam, idx = rb.family, rb.index
    assert (fam[:N] == R.ALONG_X).all() and (idx[:N] == np.arange(N)).all()
    assert (fam[N:] == R.ALONG_Y).all() and (idx[N:] == np.arange(M)).all()
    i, j = w.address[:, 1], w.address[:, 2]
    for r in range(rb.n_ribbons):
        cells, _ = rb.ribbon(r)
        if fam[r] == R.ALONG_X:  # constant j, i increasing
            assert (j[cells] == idx[r]).all() and (i[cells] == np.arange(M)).all()
        else:
            assert (i[cells] == idx[r]).all() and (j[cells] == np.arange(N)).all()


@pytest.mark.parametrize(
    "make,n_rib,n_closed",
    [
        (lambda: W3.cone(4), 12, 0),
        (lambda: W3.saddle(3), 18, 0),
        (lambda: W3.column(2, 3, 4), 4 + 2 + 3, 9),
        (lambda: W3.column(2, 3, 4, cover=False), 9, 4),
    ],
)
def test_3d_ribbons_match_walker(make, n_rib, n_closed):
    w = make()
    rb = fast_vs_walker(w)
    check_consistent(w, rb)
    assert rb.n_ribbons == n_rib
    assert rb.closed.sum() == n_closed
    assert (rb.family == -1).all()


@settings(max_examples=25, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 3), st.integers(0, 2), st.integers(0, 2)), min_size=1, max_size=8, unique=True))
def test_polycube_ribbons_match_walker(voxels):
    try:
        w = W3.polycube_surface(np.array(voxels))
    except ValueError:
        return  # cubes meeting only along an edge: not a surface, refused
    rb = fast_vs_walker(w)
    check_consistent(w, rb)
    assert rb.closed.all()  # a closed surface has no border


def test_lengths_without_snags_are_pitch_times_cells():
    w = solver.sheet(5, 3)
    L = R.ribbon_lengths(w, np.zeros((5, 3)), MAT)
    assert np.allclose(L, A * R.ribbons(w).n_cells)
    assert np.allclose(L[:3], 5 * A) and np.allclose(L[3:], 3 * A)
    L2 = R.ribbon_lengths(w, np.zeros((5, 3)), MAT, end_allowance=7.0)
    assert np.allclose(L2 - L, 14.0)
    assert R.circumferential_lengths(w, np.zeros((5, 3)), MAT).shape == (0,)


def test_single_snag_take_up():
    # the two ribbons through a single centre snag climb one wall and go down one: +2a each
    w = solver.sheet(5, 5)
    th = np.zeros((5, 5), bool)
    th[2, 2] = True
    rb = R.ribbons(w)
    L = R.ribbon_lengths(w, th, MAT)
    through = rb.index == 2
    assert np.allclose(L[through], 7 * A)
    assert np.allclose(L[~through], 5 * A)
    assert np.allclose(R.circumferential_lengths(w, th, MAT), [4 * A])
    assert R.mean_ribbon_length(w, th, MAT) == pytest.approx((8 * 5 * A + 2 * 7 * A + 4 * A) / 11)
    assert R.mean_ribbon_length(w, th, MAT, include_circumferential=False) == pytest.approx((8 * 5 + 2 * 7) * A / 10)


def test_snag_on_border_and_blocks():
    w = solver.sheet(4, 4)
    th = np.zeros((4, 4), bool)
    th[0, 0] = True  # corner: two walls on the border
    th[2:4, 1] = True  # 2 x 1 block touching the x border
    rb = R.ribbons(w)
    L = R.ribbon_lengths(w, th, MAT)
    n_walls = np.round((L - A * rb.n_cells) / A).astype(int)
    # along x, j = 0 passes (0,0): walls at x=0 border and x=1 -> 2
    # along x, j = 1 passes (2,1),(3,1): walls at x=2 and at the x=4 border -> 2
    # along y, i = 0 passes (0,0): 2; i = 2 and i = 3 each pass one block cell: 2 each
    assert n_walls.tolist() == [2, 2, 0, 0, 2, 0, 2, 2]
    circ = R.circumferential_lengths(w, th, MAT)
    assert np.allclose(circ, [4 * A, 6 * A])
    # every wall square is crossed by exactly one pulled ribbon
    assert n_walls.sum() == round(circ.sum() / A)


def test_take_up_equals_walls_of_trivial_shape_on_3d_weaves():
    rng = np.random.default_rng(3)
    for w in (W3.cone(4), W3.column(3, 3, 3), W3.saddle(3)):
        th = rng.random(w.n_cells) < 0.2
        L = R.ribbon_lengths(w, th, MAT)
        triv = solver.trivial_shape(w, th, A)
        n_wall = int((triv.quad_kind == solver.WALL).sum())
        assert round((L.sum() - A * 2 * w.n_cells) / A) == n_wall
        circ = R.circumferential_lengths(w, th, MAT)
        per_block = np.bincount(triv.quad_block[triv.quad_kind == solver.WALL], minlength=triv.n_blocks)
        assert np.allclose(circ, A * per_block)


def test_bad_inputs_raise():
    w = solver.sheet(3, 3)
    with pytest.raises(ValueError, match="end_allowance"):
        R.ribbon_lengths(w, np.zeros((3, 3)), MAT, end_allowance=-1)
    with pytest.raises(ValueError, match="shape"):
        R.ribbon_lengths(w, np.zeros((2, 3)), MAT)
    with pytest.raises(ValueError, match="Material"):
        R.ribbon_lengths(w, np.zeros((3, 3)), 10.5)
    with pytest.raises(ValueError, match="ribbon 6 does not exist"):
        R.ribbons(w).ribbon(6)
    # three squares on one edge: not a surface
    bad = solver.Weave(
        points=np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [1, 0, 1], [0, 0, 1], [1, -1, 0], [0, -1, 0]], float),
        cells=np.array([[0, 1, 2, 3], [0, 5, 4, 1], [0, 1, 6, 7]]),
        address=np.zeros((3, 3), int),
    )
    with pytest.raises(ValueError, match="shared by 3 cells"):
        R.ribbons(bad)
