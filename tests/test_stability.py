"""Numerical stability: random, special and extreme-parameter cases end converged (or in a clear error)."""

import numpy as np
import pytest

import solver
from stability_cases import check, extreme_materials, random_pattern, random_weave, special_patterns


@pytest.mark.parametrize(
    "M, density, seed",
    [
        (5, 0.1, 0),
        (5, 0.3, 1),
        (5, 0.6, 2),
        (7, 0.15, 3),
        (7, 0.4, 4),
        (9, 0.25, 5),
        (9, 0.5, 6),
    ],
)
def test_random_patterns_converge(M, density, seed):
    outcome, message = check(random_pattern(M, density, seed))
    assert outcome == "converged", message


@pytest.mark.parametrize("name", sorted(special_patterns()))
def test_special_patterns_converge(name):
    outcome, message = check(special_patterns()[name])
    assert outcome == "converged", message


@pytest.mark.parametrize("name", sorted(extreme_materials()))
def test_extreme_physical_parameters_converge(name):
    p = np.zeros((7, 7), bool)
    p[3, 2:5] = True
    p[1, 1] = True
    outcome, message = check(p, extreme_materials()[name])
    assert outcome == "converged", message


def test_thickest_ribbons_end_converged_or_in_a_clear_error():
    # t = 2 mm on a 10.5 mm pitch (t/a = 0.19): the snag top is crushed (bar strains about ±25 %) and
    # the path meets an instability near λ ≈ 0.77-0.92; the solver may not get past it, but it must
    # say so with diagnostics, never return a bad shape (see docs/solver.md, 'Ribbons too thick for their pitch')
    m = solver.Material(t=2.0)
    p = np.zeros((9, 9), bool)
    p[3:6, 3:6] = True
    outcome, message = check(p, m)
    assert outcome == "converged", message  # this one gets through
    p = np.zeros((7, 7), bool)
    p[3, 2:5] = True
    outcome, message = check(p, m, max_iter=6, final_iter=20, snap_iter=60)
    assert outcome in ("converged", "error")
    if outcome == "error":  # (it is one: a wall of the strip is crushed, and the message says where)
        assert "λ =" in message and "Newton iterations" in message
        assert "the weave crushes" in message and "snag block 0" in message


def test_about_20_snag_cells_on_9x9_need_no_tuning():
    # some such patterns fail with a handful of fixed increments; the default must not
    rng = np.random.default_rng(11)
    for _ in range(3):
        p = np.zeros(81, bool)
        p[rng.choice(81, 20, replace=False)] = True
        outcome, message = check(p.reshape(9, 9))
        assert outcome == "converged", message


@pytest.mark.slow
@pytest.mark.parametrize("M", [30, 40])
def test_large_sheets_converge(M):
    p = np.zeros((M, M), bool)
    c = M // 2
    p[c - 1 : c + 2, c - 1 : c + 2] = True
    p[M // 4, M // 4] = True
    outcome, message = check(p, preset="preview")
    assert outcome == "converged", message


def test_failure_is_an_error_with_diagnostics_never_nan():
    outcome, message = check(np.eye(5, dtype=bool), max_iter=1, final_iter=1, min_step=0.3, max_snaps=0)
    assert outcome == "error" and "self-morphing failed" in message


# ------------------------------------------------------------------ ribbons too thick for their pitch
def _triangle_area(X, tri):
    a, b, c = (np.asarray(X[i], dtype=float) for i in tri)
    u, v = b - a, c - a
    n = [u[1] * v[2] - u[2] * v[1], u[2] * v[0] - u[0] * v[2], u[0] * v[1] - u[1] * v[0]]
    return 0.5 * float(np.sqrt(sum(k * k for k in n)))


def test_a_crushing_weave_fails_with_the_crushed_square_named():
    # t / a = 0.3: a single snag's walls are crushed before λ = 1 (every one of the 26 failures of the random
    # all-parameter stress run, t / a >= 0.086, ended this way; docs/solver.md)
    p = np.zeros((5, 5), bool)
    p[2, 2] = True
    m = solver.Material(t=1.2, w=3.6, d=0.4)
    with pytest.raises(solver.SolverError) as info:
        solver.solve(p, material=m)
    msg, d = str(info.value), info.value.diagnostics
    assert "crushes" in msg and "cell 12 (row 2, column 2)" in msg and "t / a = 0.3" in msg
    crushed = d["crushed"]
    assert crushed["kind"] == "wall" and crushed["block"] == 0 and crushed["cell"] == 12
    # independently: that triangle of the last iterate has (almost) no area left, and it is one of the
    # square's four; the strain quoted is that of the last equilibrium
    shape_mesh = solver.morph.prepare_all(solver.sheet(5, 5), solver.sheet(5, 5).pattern_to_theta(p), m, None)[1]
    tri = shape_mesh.triangles[crushed["triangle"]]
    assert crushed["triangle"] // 4 == crushed["square"]
    ratio = _triangle_area(d["last_iterate"], tri) / _triangle_area(shape_mesh.X0, tri)
    assert ratio < solver.morph.CRUSHED_AREA and ratio == pytest.approx(crushed["area_ratio"], rel=1e-6)
    L = [np.linalg.norm(d["last_equilibrium"][j] - d["last_equilibrium"][i]) for i, j in shape_mesh.bars]
    assert d["max_bar_strain"] == pytest.approx(max(abs(l / l0 - 1) for l, l0 in zip(L, shape_mesh.L0)))
    assert d["max_bar_strain"] > solver.morph.LARGE_STRAIN
    assert np.all(np.isfinite(d["last_equilibrium"]))


def test_crushed_square_finds_a_collapsed_triangle_and_nothing_in_a_rest_shape():
    from solver.morph import crushed_square

    p = np.zeros((5, 5), bool)
    p[1, 3] = True
    shape = solver.solve(p)
    assert crushed_square(shape.mesh, shape.trivial, shape.weave, shape.nodes) is None
    # move the centre node of a substrate square onto the midpoint of one of its triangles' edges
    q = int(np.flatnonzero((shape.trivial.quad_kind == 0) & (shape.trivial.quad_cell == 7))[0])
    i, j, centre = shape.mesh.triangles[4 * q + 2]
    x = shape.nodes.copy()
    x[centre] = 0.5 * (x[i] + x[j])
    out = crushed_square(shape.mesh, shape.trivial, shape.weave, x)
    assert out is not None and out["square"] == q and out["kind"] == "substrate" and out["block"] == -1
    assert out["cell"] == 7 and out["label"] == "cell 7 (row 1, column 2)" and out["area_ratio"] < 1e-12
    assert crushed_square(shape.mesh, shape.trivial, shape.weave, np.full_like(x, np.nan)) is None


def test_max_bar_strain_is_reported_and_large_for_thick_ribbons():
    p = np.zeros((9, 9), bool)
    p[4, 4] = True
    shape = solver.solve(p)
    X, m = shape.nodes, shape.mesh
    by_loop = max(abs(np.linalg.norm(X[j] - X[i]) / L0 - 1) for (i, j), L0 in zip(m.bars, m.L0))
    assert shape.stats["max_bar_strain"] == pytest.approx(by_loop, rel=1e-12)
    assert shape.stats["max_bar_strain"] < 0.04  # the paper's Mylar
    p[3:6, 3:6] = True
    thick = solver.solve(p, material=solver.Material(t=1.0))
    assert thick.stats["max_bar_strain"] > solver.morph.LARGE_STRAIN


@pytest.mark.parametrize("seed", [2, 3])
def test_random_materials_with_thin_ribbons_converge(seed):
    # the stress benchmark's ranges of t, E, ν and pitch, with t / a <= 0.05: 400 of 400 such weaves converged in
    # benchmarks/results/stability.md; these 12 per seed take under a second
    rng = np.random.default_rng(seed)
    for _ in range(12):
        pattern, m = random_weave(rng, thin_max=0.05)
        outcome, message = check(pattern, m)
        assert outcome == "converged", f"{pattern.shape} {m}: {message}"


@pytest.mark.slow
def test_random_materials_with_thick_ribbons_end_converged_or_crushed():
    # t / a >= 0.2: all 26 failures of the all-range set in benchmarks/results/stability.md were diagnosed as
    # crushing; every outcome here must be a rest shape or that diagnosis, never an unexplained error
    rng = np.random.default_rng(2)
    for _ in range(2):
        pattern, m = random_weave(rng)
        while m.t / m.a < 0.2:
            pattern, m = random_weave(rng)
        try:
            shape = solver.solve(pattern, material=m)
        except solver.SolverError as exc:
            assert "crushed" in exc.diagnostics and "the weave crushes" in str(exc), str(exc)
            continue
        assert np.isfinite(shape.nodes).all() and shape.stats["relative_residual"] <= solver.PRESETS["final"].tol
