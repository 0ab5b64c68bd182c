"""Curvature measures on substrate grids of known curvature (solver/measure/curvature.py)."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from solver.measure.curvature import (
    MEASURES,
    align_substrate,
    all_curvatures,
    fit_circle,
    menger_curvature,
    profiles,
    sheet_curvature,
    snag_corner_mask,
)
from oracles import fit_circle_reference, menger_curvature_reference

A = 10.5  # pitch, mm


def lattice(M, N=None):
    N = M if N is None else N
    i, j = np.meshgrid(np.arange(M + 1), np.arange(N + 1), indexing="ij")
    x, y = (i - M / 2) * A, (j - N / 2) * A
    return x, y


def cylinder_grid(M, R, N=None, sign=1.0):
    """Lattice bent onto a cylinder of radius R with axis along y (arc length preserved).
    sign=+1: centre of curvature at +z (edges lifted toward +z)."""
    x, y = lattice(M, N)
    X = R * np.sin(x / R)
    Z = sign * R * (1 - np.cos(x / R))
    return np.stack([X, y, Z], axis=2)


def sphere_grid(M, R, sign=1.0):
    x, y = lattice(M)
    Z = sign * (R - np.sqrt(R * R - x * x - y * y))
    return np.stack([x, y, Z], axis=2)


def centre_hole(g, n):
    """NaN at the lattice points strictly inside a centred n x n block."""
    g = g.copy()
    M, N = g.shape[0] - 1, g.shape[1] - 1
    i0, j0 = (M - n) // 2, (N - n) // 2
    g[i0 + 1 : i0 + n, j0 + 1 : j0 + n] = np.nan
    return g


def random_pose(g, seed):
    rng = np.random.default_rng(seed)
    rot = Rotation.random(random_state=seed).as_matrix()
    return g @ rot.T + rng.normal(scale=50.0, size=3)


@pytest.mark.parametrize("M", [9, 10])
@pytest.mark.parametrize("measure", ["circle", "local", "local-all"])
def test_cylinder_known_radius(M, measure):
    R = 80.0
    g = random_pose(centre_hole(cylinder_grid(M, R), 3 if M % 2 else 4), seed=M)  # symmetric hole
    kx, ky = sheet_curvature(g, measure)
    assert ky == pytest.approx(1 / R, rel=1e-7)
    assert abs(kx) < 1e-9


def test_cylinder_sign_flips_for_a_dome():
    g = centre_hole(cylinder_grid(9, 60.0, sign=-1.0), 3)
    for m in MEASURES:
        kx, ky = sheet_curvature(g, m)
        assert ky < 0, m


def test_sphere_known_radius_even_and_odd():
    R = 120.0
    # even M: the mid-line is a lattice line, a great circle of radius R
    g = random_pose(centre_hole(sphere_grid(10, R), 4), seed=3)
    for m in ("circle", "local"):
        kx, ky = sheet_curvature(g, m)
        assert kx == pytest.approx(1 / R, rel=1e-7), m
        assert ky == pytest.approx(1 / R, rel=1e-7), m
    # odd M: the mid-line samples are midpoints of edges at y = +-a/2 -> circle radius sqrt(R^2 - a^2/4)
    g = random_pose(centre_hole(sphere_grid(9, R), 3), seed=4)
    want = 1 / np.sqrt(R * R - A * A / 4)
    for m in ("circle", "local"):
        kx, ky = sheet_curvature(g, m)
        assert kx == pytest.approx(want, rel=1e-6), m
        assert ky == pytest.approx(want, rel=1e-6), m


def test_parabola_known_curvature():
    k = 1 / 90.0
    x, y = lattice(10)
    g = np.stack([x, y, 0.5 * k * x * x], axis=2)  # not isometric, but z(x) is an exact parabola
    kx, ky = sheet_curvature(centre_hole(g, 4), "parabola")
    assert ky == pytest.approx(k, rel=1e-9)
    assert abs(kx) < 1e-12
    # the circle fit of the same samples is close to, but not, the vertex curvature
    assert sheet_curvature(g, "circle")[1] == pytest.approx(k, rel=0.2)


def test_flat_sheet_gives_zero():
    g = random_pose(centre_hole(cylinder_grid(7, 1e30), 3), seed=1)
    for m, (kx, ky) in all_curvatures(g).items():
        assert abs(kx) < 1e-9 and abs(ky) < 1e-9, m


def test_transposed_sheet_swaps_kx_ky():
    rng = np.random.default_rng(0)
    x, y = lattice(9)
    g = np.stack([x, y, 0.003 * x * x - 0.001 * y * y + rng.normal(scale=0.05, size=x.shape)], axis=2)
    g = centre_hole(g, 3)
    gt = np.swapaxes(g, 0, 1)[:, :, [1, 0, 2]]
    for m in MEASURES:
        kx, ky = sheet_curvature(g, m)
        tx, ty = sheet_curvature(gt, m)
        assert (tx, ty) == pytest.approx((ky, kx), rel=1e-9, abs=1e-12), m
        assert kx != pytest.approx(ky, rel=1e-3), m  # the test shape is not symmetric


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 10_000))
def test_rigid_pose_invariance(seed):
    rng = np.random.default_rng(seed)
    x, y = lattice(8)
    g = np.stack([x, y, 0.004 * x * x + 0.002 * y * y + 0.0001 * x * x * y + rng.normal(scale=0.02, size=x.shape)], 2)
    g = centre_hole(g, 2)
    ref = all_curvatures(g)
    moved = all_curvatures(random_pose(g, seed))
    for m in MEASURES:
        assert moved[m] == pytest.approx(ref[m], rel=1e-7, abs=1e-12), m


def test_alignment_keeps_outward_side():
    """Snag side = +z of the lattice frame; a pose with the sheet upside down must be undone."""
    g = cylinder_grid(8, 70.0)
    flipped = g @ Rotation.from_euler("x", 180, degrees=True).as_matrix().T
    a = align_substrate(flipped)
    assert np.allclose(a[..., 2] - a[..., 2].mean(), g[..., 2] - g[..., 2].mean(), atol=1e-9)
    assert sheet_curvature(flipped, "circle")[1] > 0


def test_menger_fast_matches_reference():
    rng = np.random.default_rng(5)
    lines = rng.normal(size=(6, 11, 2))
    lines[..., 0] = np.cumsum(np.abs(lines[..., 0]) + 0.1, axis=1)
    lines[2, 4] = np.nan
    fast = menger_curvature(lines)
    for k in range(len(lines)):
        np.testing.assert_allclose(fast[k], menger_curvature_reference(lines[k]), rtol=1e-12, equal_nan=True)


@pytest.mark.parametrize("seed", range(5))
def test_circle_fit_matches_reference(seed):
    rng = np.random.default_rng(seed)
    R = rng.uniform(30, 200)
    t = np.linspace(-0.6, 0.6, 12) + rng.normal(scale=0.01, size=12)
    sign = rng.choice([-1, 1])
    prof = np.stack([R * np.sin(t), sign * R * (1 - np.cos(t))], 1) + rng.normal(scale=0.3, size=(12, 2))
    assert fit_circle(prof) == pytest.approx(fit_circle_reference(prof), rel=1e-5)


def test_exclude_snag_corners_drops_wall_feet():
    M, n = 9, 3
    pattern = np.zeros((M, M), bool)
    pattern[3:6, 3:6] = True
    mask = snag_corner_mask(pattern)
    assert mask.sum() == (n + 1) ** 2
    g = centre_hole(cylinder_grid(M, 50.0), n)
    # wreck the wall feet: with exclude they must not matter
    wrecked = g.copy()
    wrecked[mask & np.isfinite(g[..., 0])] += np.array([0.0, 0.0, 7.0])
    for m in MEASURES:
        assert sheet_curvature(wrecked, m, exclude=mask) == pytest.approx(sheet_curvature(g, m, exclude=mask), rel=1e-6, abs=1e-9)
        assert sheet_curvature(wrecked, m) != pytest.approx(sheet_curvature(g, m), rel=1e-3)
    p = profiles(g, exclude=mask)["y"]
    assert np.isnan(p[3:7]).all() and np.isfinite(p[:3]).all()


def test_bad_input_is_refused():
    g = cylinder_grid(5, 40.0)
    with pytest.raises(ValueError, match="unknown curvature measure"):
        sheet_curvature(g, "gauss")
    with pytest.raises(ValueError, match=r"\(M\+1, N\+1, 3\)"):
        sheet_curvature(g[..., :2])
    bad = g.copy()
    bad[2, 3, 1] = np.nan
    with pytest.raises(ValueError, match=r"node \(2, 3\) is partly NaN"):
        sheet_curvature(bad)
    with pytest.raises(ValueError, match="exclude mask has shape"):
        sheet_curvature(g, exclude=np.zeros((3, 3), bool))
    holey = g.copy()
    holey[:, 1:] = np.nan
    with pytest.raises(ValueError):
        sheet_curvature(holey, "circle")
    with pytest.raises(ValueError, match="no lattice grid"):
        sheet_curvature(type("S", (), {"grid": None})())
    before = g.copy()
    sheet_curvature(g, "circle")
    assert np.array_equal(g, before)


def test_curvature_of_a_3d_weave_is_a_clear_error():
    import solver
    from solver.measure.curvature import sheet_curvature
    from solver.model.weaves3d import cone

    w = cone(3)
    shape = solver.solve(np.zeros(w.n_cells), weave=w, preset="preview")
    with pytest.raises(ValueError, match="flat sheets"):
        sheet_curvature(shape, "circle")
