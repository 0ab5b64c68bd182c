"""Self-morphing solver: physics invariants, path following, reference figures, bad input."""

from pathlib import Path

import numpy as np
import pytest

import solver
from solver.geometry.align import aligned_distance


def pattern(M, cells):
    p = np.zeros((M, M), dtype=int)
    for c in cells:
        p[c] = 1
    return p


def centre_block(M, a, b):
    p = np.zeros((M, M), dtype=int)
    i0, j0 = (M - a) // 2, (M - b) // 2
    p[i0 : i0 + a, j0 : j0 + b] = 1
    return p


def substrate_height_spread(shape):
    """docs/model.md "Reference figures": spread of substrate heights after aligning the substrate nodes to the flat sheet."""
    g = shape.grid.reshape(-1, 3)
    flat = np.asarray(shape.weave.points) * shape.material.a
    ok = np.isfinite(g[:, 0])
    from solver.geometry.align import rigid_align

    R, t = rigid_align(g[ok], flat[ok])
    z = (g[ok] @ R.T + t)[:, 2]
    return z.max() - z.min()


@pytest.fixture(scope="module")
def reference_shapes():
    return {
        "centre": solver.solve(centre_block(9, 1, 1), tol=1e-10),
        "3x3": solver.solve(centre_block(9, 3, 3), tol=1e-10),
        "strip": solver.solve(centre_block(9, 1, 5), tol=1e-10),
    }


@pytest.fixture(scope="module")
def path_end_shapes():
    """The same designs with the path only followed (``stable=False``): where the symmetric branch ends."""
    return {
        "centre": solver.solve(centre_block(9, 1, 1), tol=1e-10, stable=False),
        "3x3": solver.solve(centre_block(9, 3, 3), tol=1e-10, stable=False),
        "strip": solver.solve(centre_block(9, 1, 5), tol=1e-10, stable=False),
    }


# docs/model.md "Reference figures": substrate height spread (mm) and Π (N·mm) of the stable state and of the
# symmetric path end (None: the same state, the path end is stable)
REFERENCE = {"centre": (5.7, 933.652, 4.5, 933.837), "3x3": (15.6, 1870.141, 9.3, 1873.912), "strip": (38.0, None, 38.0, None)}


@pytest.mark.parametrize("name", sorted(REFERENCE))
def test_model_reference_figures(reference_shapes, path_end_shapes, name):
    spread, energy, path_spread, path_energy = REFERENCE[name]
    stable, path_end = reference_shapes[name], path_end_shapes[name]
    assert substrate_height_spread(stable) == pytest.approx(spread, rel=0.02)
    assert substrate_height_spread(path_end) == pytest.approx(path_spread, rel=0.02)
    assert stable.stats["stable"]
    if energy is not None:
        assert stable.energy == pytest.approx(energy, abs=1.5e-3)
        assert path_end.energy == pytest.approx(path_energy, abs=1.5e-3)
        assert not path_end.stats["stable"] and len(stable.stats["switches"]) >= 1
    else:
        assert path_end.stats["stable"] and stable.stats["switches"] == []
        assert np.array_equal(stable.nodes, path_end.nodes)


def test_sheet_bows_toward_the_snags(reference_shapes):
    s = reference_shapes["centre"]
    g = s.grid
    # the sheet bows to the side the snag is pulled to: the centre rises above the corners
    corners = g[[0, 0, -1, -1], [0, -1, 0, -1], 2].mean()
    assert np.nanmean(g[3:7, 3:7, 2]) > corners
    top = s.nodes[s.node_kind == solver.TOP]
    assert top[:, 2].min() > np.nanmax(g[:, :, 2]) - 1e-9 or top[:, 2].mean() > corners


def test_result_is_converged_and_reported(reference_shapes):
    s = reference_shapes["3x3"]
    st = s.stats
    assert st["relative_residual"] <= 1e-10
    assert np.isfinite(s.nodes).all()
    for key in ("increments", "iterations", "residual_history", "time", "n_dof"):
        assert key in st
    assert s.energy == pytest.approx(s.energies["bending"] + s.energies["stretching"])
    assert s.grid.shape == (10, 10, 3)
    assert np.isnan(s.grid[4, 4]).all() and np.isfinite(s.grid[3, 3]).all()  # inside vs on the block boundary


def test_no_snags_stays_flat_with_zero_energy():
    s = solver.solve(np.zeros((6, 5)))
    np.testing.assert_array_equal(s.nodes, s.trivial_nodes)
    assert s.energy == 0.0
    assert s.grid.shape == (7, 6, 3)


def test_energy_scales_with_E_but_shape_does_not():
    p = pattern(7, [(3, 3), (1, 4)])
    a = solver.solve(p, tol=1e-11)
    b = solver.solve(p, material=solver.Material(E=31000.0), tol=1e-11)
    assert b.energy == pytest.approx(10 * a.energy, rel=1e-6)
    assert np.max(np.abs(a.nodes - b.nodes)) < 1e-6


def test_thickness_changes_the_shape():
    p = centre_block(7, 1, 1)
    a = solver.solve(p)
    b = solver.solve(p, material=solver.Material(t=0.3))
    assert np.max(np.abs(a.nodes - b.nodes)) > 0.1


@pytest.mark.parametrize(
    "cells",
    [
        [(3, 3)],
        [(1, 3), (5, 3)],  # mirror about x = M/2
        [(2, 1), (2, 2), (2, 3), (2, 4), (2, 5)],  # a strip, mirror about y = N/2
    ],
)
def test_mirror_symmetric_patterns_give_mirror_symmetric_shapes(cells):
    p = pattern(7, cells)
    s = solver.solve(p, tol=1e-11)
    g = s.grid
    for axis in (0, 1):
        if (np.flip(p, axis) == p).all():
            mirrored = np.flip(g, axis).reshape(-1, 3)
            d = aligned_distance(g.reshape(-1, 3), mirrored, allow_reflection=True)
            assert np.nanmax(d) < 1e-5


def test_rest_shape_does_not_depend_on_the_support():
    p = pattern(7, [(2, 2), (4, 5)])
    a = solver.solve(p, tol=1e-11)
    sub = np.flatnonzero(a.trivial.quad_kind == solver.SUBSTRATE)
    other = int(sub[0]) if int(sub[0]) != a.stats["support_quad"] else int(sub[-1])
    b = solver.solve(p, tol=1e-11, support=other)
    assert b.stats["support_quad"] == other
    assert np.max(aligned_distance(a.nodes, b.nodes)) < 1e-5


@pytest.mark.parametrize("preset", ["final", "preview"])
@pytest.mark.parametrize("seed", range(3))
def test_default_solve_agrees_with_fine_ramp(seed, preset):
    rng = np.random.default_rng(seed)
    p = np.zeros(49, dtype=int)
    p[rng.choice(49, 3, replace=False)] = 1  # docs/model.md "Self-morphing": 7 x 7 with three single-cell snags
    p = p.reshape(7, 7)
    default = solver.solve(p, preset=preset)
    fine = solver.solve(p, preset="reference")
    assert np.max(aligned_distance(default.nodes, fine.nodes)) < 1e-3


def test_seeded_random_9x9_with_20_snags_follows_the_path():
    rng = np.random.default_rng(7)
    p = np.zeros(81, dtype=int)
    p[rng.choice(81, 20, replace=False)] = 1
    p = p.reshape(9, 9)
    default = solver.solve(p)
    fine = solver.solve(p, initial_step=0.02, max_step=0.02, tol_increment=1e-6)
    assert np.max(aligned_distance(default.nodes, fine.nodes)) < 1e-3


@pytest.mark.parametrize(
    "name, p",
    [
        ("all snag", np.ones((4, 4), int)),
        ("checkerboard", (np.indices((5, 5)).sum(axis=0) % 2).astype(int)),
        ("corners", pattern(5, [(0, 0), (0, 4), (4, 0), (4, 4)])),
        ("border", pattern(5, [(0, 2), (2, 0), (4, 2)])),
        ("ring with a hole", np.pad(np.pad(np.zeros((1, 1), int), 1, constant_values=1), 2)),
    ],
)
def test_hard_but_valid_patterns_solve(name, p):
    s = solver.solve(p)
    assert np.isfinite(s.nodes).all()
    assert s.stats["relative_residual"] <= 1e-8


def test_pinched_block_gets_separate_top_corners():
    # one block that touches itself only at lattice point (2, 2): cells (1, 1) and (2, 2)
    p = np.array(
        [
            [1, 1, 1, 1],
            [1, 1, 0, 1],
            [1, 0, 1, 1],
            [1, 1, 1, 1],
        ]
    )
    w = solver.sheet(4)
    _, n = solver.snag_blocks(w, p)
    assert n == 1
    t = solver.trivial_shape(w, p, 10.5)
    top = t.nodes[t.node_kind == solver.TOP]
    at_pinch = np.all(np.isclose(top[:, :2], [21.0, 21.0]), axis=1)
    assert at_pinch.sum() == 2  # the circumferential ribbon passes between the two corners
    s = solver.solve(p)
    assert np.isfinite(s.nodes).all() and s.stats["relative_residual"] <= 1e-8


def test_snag_blocks_are_4_connected_and_numbered_by_first_cell():
    p = np.array(
        [
            [1, 0, 0, 1],
            [0, 1, 0, 1],
            [0, 1, 0, 0],
            [0, 0, 0, 0],
        ]
    )
    block, n = solver.snag_blocks(solver.sheet(4), p)
    assert n == 3
    b = block.reshape(4, 4)
    assert b[0, 0] == 0 and b[0, 3] == 1 and b[1, 3] == 1 and b[1, 1] == 2 and b[2, 1] == 2
    assert (b[p == 0] == -1).all()


def test_trivial_shape_counts():
    p = centre_block(5, 2, 3)
    t = solver.trivial_shape(solver.sheet(5), p, 10.5)
    assert (t.quad_kind == solver.WALL).sum() == 2 * (2 + 3)
    assert (t.quad_kind == solver.TOP).sum() == 6
    assert (t.node_kind == solver.TOP).sum() == 3 * 4
    assert (t.node_kind == solver.SUBSTRATE).sum() == 36 - 2  # two lattice points inside the block
    top = t.nodes[t.node_kind == solver.TOP]
    np.testing.assert_allclose(top[:, 2], 10.5)


@pytest.mark.parametrize(
    "bad, message",
    [
        (np.array([[0, 2], [0, 0]]), "cell (0, 1)"),
        (np.zeros((0, 3)), "empty"),
        (np.zeros(5), "2D"),
        (np.array([["a", "b"]]), "0/1"),
        (np.array([[0.5, 0]]), "0/1"),
    ],
)
def test_bad_patterns_are_named(bad, message):
    with pytest.raises(ValueError, match=message.replace("(", r"\(").replace(")", r"\)")):
        solver.solve(bad)


@pytest.mark.parametrize(
    "field, value", [("t", 0.0), ("t", -1.0), ("nu", 0.5), ("nu", -1.0), ("E", float("nan")), ("w", 0.0), ("d", -0.1), ("C_B", 0.0)]
)
def test_non_physical_material_is_refused(field, value):
    with pytest.raises(ValueError, match=f"Material.{field}"):
        solver.Material(**{field: value})


def test_unknown_preset_and_option_are_refused():
    with pytest.raises(ValueError, match="preset"):
        solver.solve(np.zeros((3, 3)), preset="fast")
    with pytest.raises(ValueError, match="option"):
        solver.solve(np.zeros((3, 3)), tolerance=1)


def test_solver_failure_raises_with_diagnostics_not_nan():
    with pytest.raises(solver.SolverError) as info:
        solver.solve(centre_block(7, 3, 3), max_iter=1, final_iter=1, min_step=0.05, max_snaps=0)
    d = info.value.diagnostics
    assert d["rejected"] > 0 and "reason" in d and len(d["residual_history"]) > 0


@pytest.mark.parametrize(
    "option",
    [
        dict(tol=0.0),
        dict(tol=-1e-8),
        dict(initial_step=2.0),
        dict(max_iter=0),
        dict(min_step=float("nan")),
        dict(snap_after=-1),
        dict(increment_dof=0),
        dict(grow_delay=1.5),
        dict(mixed=1),
        dict(hold="yes"),
        dict(mixed_until=2.0),
        dict(snap_window=-0.1),
        dict(post_snap_step=2.0),
        dict(final_hold=1),
    ],
)
def test_bad_solver_options_are_refused(option):
    with pytest.raises(ValueError, match="solver option"):
        solver.solve(np.zeros((3, 3)), **option)


def test_early_snap_lands_where_cutting_to_min_step_lands():
    # the 1 x 5 strip meets a limit point near λ = 0.855 when its path is followed with small steps; trying the
    # snap increment after 3 failed cuts must land on the same rest shape as halving down to min_step
    from solver.geometry.align import aligned_distance

    p = np.zeros((9, 9), dtype=bool)
    p[4, 2:7] = True
    # the plain tangent meets the limit point; no snap window (it would snap early in both solves)
    kw = dict(initial_step=0.05, max_step=0.05, mixed=False, snap_window=0.0)
    late = solver.solve(p, snap_after=0, **kw)
    early = solver.solve(p, snap_after=3, **kw)
    assert late.stats["snaps"] and early.stats["snaps"]
    assert early.stats["factorizations"] <= late.stats["factorizations"]
    assert np.max(aligned_distance(early.nodes, late.nodes)) < 1e-4


def _ga_pattern(hexkey):
    from solver.design.state import unpack

    return unpack(bytes.fromhex(hexkey), 81).reshape(9, 9)


# the presets' step control without their fold rules, for comparison with the presets'
_NO_FOLD_RULES = dict(snap_window=0.0, post_snap_step=0.0, final_hold=False)


@pytest.mark.parametrize("preset", ["final", "preview"])
def test_snap_window_lands_where_halving_to_min_step_lands(preset):
    # a 4-snag pattern of a GA run whose path meets a fold at λ ≈ 0.730: halving towards it down to min_step
    # failed 13 increments before the snap; the snap window snaps as soon as the fold is bracketed within
    # 0.004, and the shape after the snap and the rest of the path is the same
    from solver.geometry.align import aligned_distance

    p = _ga_pattern("0000040000108004000000")
    late = solver.solve(p, preset=preset, **_NO_FOLD_RULES)
    early = solver.solve(p, preset=preset)
    # (halving on, the path creeps past the fold onto an unstable equilibrium, and the branch switch that leaves it
    # lands where the snap does)
    assert early.stats["snaps"] and (late.stats["snaps"] or late.stats["switches"])
    assert early.stats["rejected"] < late.stats["rejected"]
    assert early.stats["factorizations"] < late.stats["factorizations"]
    assert np.max(aligned_distance(early.nodes, late.nodes)) < (1e-4 if preset == "final" else 0.05)


@pytest.mark.parametrize("preset", ["final", "preview"])
def test_fused_line_search_trial_changes_no_bit(monkeypatch, preset):
    # SelfMorphing.fused_trial (the full-step trial also assembles the next iterate, its energy a by-product) only saves
    # a pass over the elements per accepted full step: the same iterates, counts and histories as separate energy
    # and assembly passes, here through a fold's snap (GA pattern), a last increment that jumps and a hand-over
    # to the plain tangent (the centre cell)
    from collections import Counter

    from solver import backend
    from solver.numerics import kernels
    from solver.morph import SelfMorphing

    if backend.default() != "c":
        pytest.skip("the fused trial needs the C backend")
    # (the assembly's energies are its own, the backtracking trials' the energy kernel's: the same to roundoff,
    # which moves no Armijo decision on these patterns)
    centre = np.zeros((9, 9), bool)
    centre[4, 4] = True
    calls = Counter()

    def counted(name, f):
        def g(*args, **kw):
            calls[name] += 1
            return f(*args, **kw)

        return g

    for name in ("energy", "trial_energy", "assemble", "trial_assemble"):
        monkeypatch.setattr(kernels.FusedSystem, name, counted(name, getattr(kernels.FusedSystem, name)))
    seen = set()
    for p in (_ga_pattern("0000040000108004000000"), _ga_pattern("a0941500151097f6374e00"), centre):
        runs = {}
        for fused in (True, False):
            monkeypatch.setattr(SelfMorphing, "fused_trial", fused)
            calls.clear()
            runs[fused] = (solver.solve(p, preset=preset), Counter(calls))
        (a, ca), (b, cb) = runs[True], runs[False]
        assert np.array_equal(a.nodes, b.nodes) and a.energy == b.energy
        for key in (
            "factorizations",
            "iterations",
            "attempts",
            "reasons",
            "snaps",
            "residual_history",
            "energy_history",
            "relative_residual",
            "plain_increments",
            "mixed_dropped_at",
        ):
            if key == "energy_history":  # (Π from the assembly or from the energy kernel: roundoff apart)
                ea, eb = a.stats[key], b.stats[key]
                assert [(lam, len(e)) for lam, e in ea] == [(lam, len(e)) for lam, e in eb]
                assert np.allclose(np.concatenate([e for _, e in ea]), np.concatenate([e for _, e in eb]), rtol=1e-13, atol=0)
                continue
            assert a.stats[key] == b.stats[key], key
        assert ca["trial_assemble"] > 0 and cb["trial_assemble"] == 0
        assert ca["trial_energy"] + ca["trial_assemble"] == cb["trial_energy"]  # every trial, one way or the other
        assert (
            ca["assemble"] + ca["energy"] + ca["trial_energy"] + ca["trial_assemble"] < cb["assemble"] + cb["energy"] + cb["trial_energy"]
        )
        seen |= {"snap"} if a.stats["snaps"] else set()
        seen |= {"plain"} if a.stats["plain_increments"] else set()
        seen |= {"final jump"} if any(r.startswith("λ=1:") and "jump" in r for r in a.stats["reasons"]) else set()
        seen |= {"too many iterations"} if any("too many iterations" in r for r in a.stats["reasons"]) else set()
    assert seen == {"snap", "plain", "final jump", "too many iterations"}


def test_final_hold_stops_retrying_a_jumping_last_increment():
    # this GA pattern's last increment (to λ = 1) jumps to another branch from λ = 0.81 up to 0.99 (a fold at
    # λ ≈ 0.997 lies before it): without final_hold it is retried, 20-odd iterations each time, after every
    # easy increment; with it the path approaches λ = 1 in halves and ends on the same shape
    from solver.geometry.align import aligned_distance

    p = _ga_pattern("a0941500151097f6374e00")
    retry = solver.solve(p, final_hold=False)
    hold = solver.solve(p)

    def jumps(shape):
        return sum(1 for r in shape.stats["reasons"] if r.startswith("λ=1:") and "jump" in r)

    assert jumps(retry) >= 3 and jumps(hold) < jumps(retry)
    assert hold.stats["factorizations"] < retry.stats["factorizations"]
    assert np.max(aligned_distance(hold.nodes, retry.nodes)) < 1e-4


def test_big_weaves_tighten_intermediate_increments():
    # increment_dof scales tol_increment by sqrt(increment_dof / n_free) below 1; a huge increment_dof turns it off
    p = np.zeros((9, 9), dtype=bool)
    p[4, 4] = True
    a = solver.solve(p, increment_dof=10**9)
    b = solver.solve(p, increment_dof=5)  # tighter on this small sheet: at least as many iterations, same shape
    assert b.stats["iterations"] >= a.stats["iterations"]
    assert np.abs(a.nodes - b.nodes).max() < 1e-4


def test_should_stop_cancels_a_solve_and_changes_nothing():
    p = np.zeros((9, 9), dtype=bool)
    p[4, 2:7] = True
    calls = []

    def stop():
        calls.append(1)
        return len(calls) > 5

    with pytest.raises(solver.SolveCancelled) as info:
        solver.solve(p, should_stop=stop)
    assert isinstance(info.value, solver.SolverError) and info.value.diagnostics["reason"] == "cancelled"
    assert len(calls) == 6
    # never asked to stop: the same answer as without the callback
    a = solver.solve(p, should_stop=lambda: False)
    b = solver.solve(p)
    assert np.array_equal(a.nodes, b.nodes)


def test_mixed_bar_forces_are_the_linearised_step():
    # step_taken(x, dx) predicts N(x + dx) to first order: the error of N + K_A u·Δ shrinks as |Δ|²
    from solver.morph import SelfMorphing, prepare

    p = np.zeros((5, 5), dtype=bool)
    p[2, 2] = True
    _, mesh, fixed, _, asm = prepare(solver.sheet(5, 5), p.reshape(-1), solver.Material(), None)
    model = SelfMorphing(mesh, fixed, asm)
    model.mixed = True
    rng = np.random.default_rng(2)
    x = mesh.X0 + rng.normal(scale=0.3, size=mesh.X0.shape)
    dx = rng.normal(size=x.shape)

    def N(y):
        return mesh.K_A * (np.linalg.norm(y[mesh.bars[:, 1]] - y[mesh.bars[:, 0]], axis=1) - mesh.L0)

    errs = []
    for eps in (1e-2, 1e-3):
        model.step_taken(x, eps * dx)
        errs.append(np.abs(model.bar_force - N(x + eps * dx)).max())
    assert errs[1] < errs[0] / 50
    model.step_taken(x, None)
    assert model.bar_force is None


@pytest.mark.parametrize("mixed", [True, False])
def test_newton_converging_at_its_last_iterate_leaves_that_tangent(mixed):
    # the last allowed iterate gets its residual without the tangent; when it has converged the tangent is taken
    # there after all, as the predictor of the next increment needs it: the same as with iterations to spare
    from solver.morph import SelfMorphing, newton, prepare
    from solver.morph.newton import norm

    p = np.zeros((5, 5), dtype=bool)
    p[2, 2] = True
    _, mesh, fixed, _, asm = prepare(solver.sheet(5, 5), p.reshape(-1), solver.Material(), None)

    def run(max_iter):
        model = SelfMorphing(mesh, fixed, asm)
        model.mixed = mixed
        x0 = mesh.X0.copy()
        tol = 1e-8 * norm(model.residual(x0, 1.0, stiffness=False)[0])
        return model, newton(model, x0, 0.3, tol, max_iter, [])

    free, (x, ok, its, _) = run(30)
    assert ok and its >= 2
    tight, (x1, ok1, its1, reason1) = run(its)
    assert ok1 and its1 == its and np.array_equal(x1, x)
    for model in (free, tight):
        xt, lt, K = model.last_tangent
        assert xt is x1 or np.array_equal(xt, x1)
        assert lt == 0.3 and K is not None
    assert np.array_equal(tight.last_tangent[2].data, free.last_tangent[2].data)
    short, (_, ok2, its2, reason2) = run(its - 1)
    assert not ok2 and its2 == its - 1 and reason2 == "too many iterations"
    assert short.last_tangent[0] is not None and not np.array_equal(short.last_tangent[0], x)  # an earlier iterate's


@pytest.mark.parametrize("mixed", [True, False])
def test_newton_with_and_without_the_fused_trial_is_the_same_bit_for_bit(monkeypatch, mixed):
    # the fused full-step trial (SelfMorphing.fused_trial) against separate energy and assembly passes, newton by newton:
    # converging with iterations to spare, at the last allowed iterate (assembled without the tangent, then with
    # it), not converging; and steps that no trial accepts (inflated: the backtracking, the gradient fallback)
    from solver import backend
    from solver.morph import SelfMorphing, newton, prepare
    from solver.morph.newton import norm

    if backend.default() != "c":
        pytest.skip("the fused trial needs the C backend")
    p = np.zeros((5, 5), dtype=bool)
    p[2, 2] = True
    _, mesh, fixed, _, asm = prepare(solver.sheet(5, 5), p.reshape(-1), solver.Material(), None)

    def run(fused, max_iter, inflate=1.0):
        model = SelfMorphing(mesh, fixed, asm)
        model.fused_trial = fused
        model.mixed = mixed
        if inflate != 1.0:
            solve = model.solve
            model.solve = lambda K, r, shift=0.0: inflate * solve(K, r, shift)
        x0 = mesh.X0.copy()
        tol = 1e-8 * norm(model.residual(x0, 1.0, stiffness=False)[0])
        hist, energies = [], []
        out = newton(model, x0, 0.3, tol, max_iter, hist, energies)
        return out, hist, energies, model

    its = run(False, 30)[0][2]
    for max_iter, inflate in ((30, 1.0), (its, 1.0), (its - 1, 1.0), (8, 1e12)):
        (xa, *ra), ha, ea, ma = run(True, max_iter, inflate)
        (xb, *rb), hb, eb, mb = run(False, max_iter, inflate)
        # (Π from the assembly or from the energy kernel: roundoff apart)
        assert np.array_equal(xa, xb) and ra == rb and ha == hb and np.allclose(ea, eb, rtol=1e-13, atol=0)
        assert ma.n_factorizations == mb.n_factorizations
        assert np.array_equal(ma.last_tangent[0], mb.last_tangent[0]) and ma.last_tangent[1] == mb.last_tangent[1]
        assert np.array_equal(ma.last_tangent[2].data, mb.last_tangent[2].data)
        if inflate == 1.0:  # (with the bar forces the steps predicted for the mixed tangent)
            assert (ma.bar_force is None) == (mb.bar_force is None) == (not mixed)
            assert ma.bar_force is None or np.array_equal(ma.bar_force, mb.bar_force)
        else:  # no step taken
            assert ra[2] == "line search failed" and ma.bar_force is None and mb.bar_force is None


@pytest.mark.parametrize("case", ["strip", "random 9x9", "cone"])
def test_mixed_and_plain_tangents_reach_the_same_rest_shape(case):
    weave = None
    if case == "strip":
        p = np.zeros((9, 9), dtype=bool)
        p[4, 2:7] = True
    elif case == "random 9x9":
        p = np.random.default_rng(3).random((9, 9)) < 0.25
    else:
        from solver.model.weaves3d import cone

        weave = cone(5)
        p = np.zeros(weave.n_cells, bool)
        p[[12, 31, 68]] = True
    mixed = solver.solve(p, weave=weave, mixed=True)
    plain = solver.solve(p, weave=weave, mixed=False)
    assert np.max(aligned_distance(mixed.nodes, plain.nodes)) < 1e-4
    assert mixed.energy == pytest.approx(plain.energy, rel=1e-9)


def test_mixed_tangent_needs_fewer_factorizations():
    # the point of it (docs/solver.md): counts, not times, so the test does not depend on machine load
    p = np.zeros((9, 9), dtype=bool)
    p[4, 3:6] = p[3:6, 4] = True
    p[1, 1] = p[7, 2] = p[2, 6:8] = True
    a = solver.solve(p, preset="preview")
    if a.stats["mixed_off"]:  # e.g. SuperLU alone, which does not report definiteness
        assert a.stats["mixed_dropped_at"] == 0.0 and a.stats["options"].mixed is False
        pytest.skip(f"the mixed tangent is not used here: {a.stats['mixed_off']}")
    b = solver.solve(p, preset="preview", mixed=False)
    assert a.stats["factorizations"] < 0.8 * b.stats["factorizations"]


def test_a_failed_increment_is_never_retried_at_the_same_target():
    # the step is cut from the failed increment, not from a step that reached beyond λ = 1 or beyond the λ
    # that failed before (both made the same increment be tried again, measured on these two with step *= 0.5)
    strip, two_strips = np.zeros((9, 9), bool), np.zeros((9, 9), bool)
    strip[4, 2:7] = True
    two_strips[2, 2:7] = two_strips[6, 2:7] = True  # the paper patterns strip_1x5 and two_strips
    for p in [strip, two_strips]:
        # (doubling steps, as when this was measured: with the presets' growth of 1.4 the strip fails no increment)
        s = solver.solve(p, max_step=0.5, mixed=True, hold=True, grow=2.0)
        failed = [a[:2] for a in s.stats["attempts"] if not a[2]]
        assert s.stats["rejected"] == len(failed) > 0
        assert len(set(failed)) == len(failed), failed


def test_near_a_limit_point_the_plain_tangent_lands_the_snap_where_the_reference_does():
    # a saddle with one snag in three of its four sectors meets a limit point near λ = 0.66 and snaps; with
    # the mixed tangent kept to the end (mixed_until=0) it landed 16 mm away, on another equilibrium
    from solver.model.weaves3d import saddle

    w = saddle(4)
    theta = np.zeros(w.n_cells, bool)
    theta[[5, 25, 38]] = True
    s = solver.solve(theta, weave=w, preset="preview")  # the preset with the mixed tangent
    ref = solver.solve(theta, weave=w, preset="reference")
    assert s.stats["snaps"] and s.stats["mixed_dropped_at"] is not None
    assert s.stats["mixed_dropped_at"] <= s.stats["snaps"][0]
    assert np.max(aligned_distance(s.nodes, ref.nodes)) < 0.1  # preview's tolerance: 0.03 mm here
    assert s.energy == pytest.approx(ref.energy, rel=1e-6)


@pytest.mark.parametrize("preset", ["final", "preview"])
def test_the_presets_follow_the_path_where_the_mixed_tangent_alone_jumps(preset):
    # a random 9 x 9 pattern whose path the mixed tangent alone leaves: it converges across a sharp turn and
    # ends 29 mm away; its iterates meet tangents that are not positive definite there, where the presets hand
    # over to the plain tangent, which fails to converge, cuts the step and stays on the path. (Found among 80
    # random 9 x 9 at the presets' intermediate tolerance of 1e-5; patterns that the mixed tangent alone takes
    # off the path at 1e-4 may stay on it at 1e-5.)
    rng = np.random.default_rng(77)
    p = [rng.random((9, 9)) < d for d in np.linspace(0.1, 0.6, 40)][6]
    ref = solver.solve(p, preset="reference")
    alone = solver.solve(p, preset=preset, plain_if_indefinite=False)
    assert np.max(aligned_distance(alone.nodes, ref.nodes)) > 10.0
    tol = 1e-3 if preset == "final" else 1e-2
    # the presets cut such an intermediate increment at once (indefinite_cuts)
    safe = solver.solve(p, preset=preset)
    assert any(solver.morph.INDEFINITE in r for r in safe.stats["reasons"])
    assert np.max(aligned_distance(safe.nodes, ref.nodes)) < tol
    # without the cut the plain tangent takes over, fails to converge and cuts the step: the same end, dearer
    handed = solver.solve(p, preset=preset, indefinite_cuts=0)
    assert handed.stats["plain_increments"] > 0
    assert not any(solver.morph.INDEFINITE in r for r in handed.stats["reasons"])
    assert np.max(aligned_distance(handed.nodes, ref.nodes)) < tol
    assert safe.stats["factorizations"] < handed.stats["factorizations"]


def test_indefinite_cuts_are_limited_where_the_mixed_tangent_stays_indefinite():
    # the app's default design: above λ ≈ 0.79 the mixed tangent is indefinite at every predictor, the plain one
    # converges there; cutting every such increment crawls up the path, so only the first two are cut
    p = np.zeros((9, 9), bool)
    p[4, 4] = True
    s = solver.solve(p)
    assert s.stats["indefinite_cuts"] == solver.PRESETS["final"].indefinite_cuts == 2
    assert s.stats["plain_increments"] > 0
    crawl = solver.solve(p, indefinite_cuts=100)
    assert crawl.stats["indefinite_cuts"] > 2
    assert crawl.stats["factorizations"] > s.stats["factorizations"]
    # (both leave the symmetric branch near λ ≈ 0.8 at slightly different states; the stable state they reach is
    # the same to the solver's tolerance, soft as the sheet is there)
    assert np.max(aligned_distance(s.nodes, crawl.nodes)) < 1e-5
    with pytest.raises(ValueError, match="indefinite_cuts"):
        solver.SolverOptions(indefinite_cuts=-1)


@pytest.mark.slow
def test_plain_if_indefinite_needs_a_solver_that_reports_definiteness(monkeypatch):
    """With SuperLU alone (no block LDLᵀ, CHOLMOD or QDLDL; SuperLU does not tell where K is indefinite) the
    mixed tangent could not hand over, so the solve takes the plain tangent with its own step control, as the
    stats say."""
    from solver.numerics import linsolve
    from solver import morph

    p = np.zeros((7, 7), dtype=bool)
    p[3, 2:5] = True
    monkeypatch.setattr(linsolve, "have_block", lambda: False)
    monkeypatch.setattr(linsolve, "have_qdldl", lambda: False)
    monkeypatch.setattr(linsolve, "CHOLMOD_MIN_DOF", 10**9)
    morph.clear_prepared()
    s = solver.solve(p)
    assert "superlu factorization does not report definiteness" in s.stats["mixed_off"]
    plain = solver.solve(p, mixed=False, **morph.PLAIN_STEPS)
    assert s.stats["factorizations"] == plain.stats["factorizations"]
    assert np.abs(s.nodes - plain.nodes).max() == 0.0
    morph.clear_prepared()


# ------------------------------------------------------------------ refine: preview carried on to final
def _refine_patterns():
    from snagstudio.patterns import read_pattern

    root = Path(__file__).resolve().parent.parent / "assets" / "patterns"
    out = {f.stem: read_pattern(f) for f in sorted(root.glob("*.txt"))}
    rng = np.random.default_rng(3)
    for i in range(4):
        out[f"random {i}"] = rng.random((9, 9)) < 0.3
    return out


@pytest.mark.parametrize("name", sorted(_refine_patterns()))
def test_refine_from_preview_matches_a_fresh_final_solve(name):
    from solver.geometry.align import aligned_distance

    p = _refine_patterns()[name]
    preview = solver.solve(p, preset="preview")
    refined = solver.refine(preview, "final")
    fresh = solver.solve(p, preset="final")
    assert refined.stats["relative_residual"] <= solver.PRESETS["final"].tol
    # (final's own distance to the fine-ramp reference is up to 2.9e-5 mm on the validation scenes)
    assert float(aligned_distance(refined.nodes, fresh.nodes).max()) < 1e-5
    assert np.abs(refined.nodes - fresh.nodes).max() < 1e-5  # same support: no rigid motion between them
    if refined.stats.get("refined_from") == "preview":
        assert refined.stats["factorizations"] - preview.stats["factorizations"] <= 5
        assert refined.stats["iterations"] >= preview.stats["iterations"]
        assert refined.energy == pytest.approx(fresh.energy, rel=1e-9)
    else:  # solved afresh: exactly the fresh solve
        np.testing.assert_array_equal(refined.nodes, fresh.nodes)


def test_refine_carries_on_only_where_it_is_the_same_computation():
    rng = np.random.default_rng(3)
    patterns = [rng.random((9, 9)) < 0.3 for _ in range(3)]
    # with steps doubling after easy increments (and intermediate increments to 1e-4) its preview's last
    # increment takes 44 iterations (no snap): final (30 at most) cuts it instead (with growth 1.4 and increments
    # to 1e-4, none of the 351 patterns drawn so with seeds 3-119 had one over 30 iterations without a snap)
    p = patterns[2]
    old = dict(grow=2.0, tol_increment=1e-4, indefinite_cuts=0)  # doubling steps, coarser increments, no cuts
    preview = solver.solve(p, preset="preview", **old)
    assert not preview.stats["last_increment"]["snap"]
    assert preview.stats["last_increment"]["iterations"] > solver.PRESETS["final"].final_iter
    refined = solver.refine(preview, **old)
    assert "refined_from" not in refined.stats
    np.testing.assert_array_equal(refined.nodes, solver.solve(p, preset="final", **old).nodes)
    q = np.zeros((7, 7), bool)
    q[3, 2:5] = True  # its preview's last increment takes 3 iterations and stops above final's tolerance
    # a preview on other step control is another path: solved afresh
    other = solver.solve(q, preset="preview", max_step=0.25)
    assert "refined_from" not in solver.refine(other).stats
    # too small an iteration budget for the last increment, or no margin to the jump check: afresh
    preview = solver.solve(q, preset="preview")
    assert solver.refine(preview).stats["refined_from"] == "preview"
    its = preview.stats["last_increment"]["iterations"]
    assert its >= 2 and preview.stats["relative_residual"] > solver.PRESETS["final"].tol
    assert "refined_from" not in solver.refine(preview, final_iter=its - 1).stats
    squeezed = solver.morph.RestShape(
        **{**preview.__dict__, "stats": {**preview.stats, "last_increment": {**preview.stats["last_increment"], "jump_margin": 0.0}}}
    )
    assert "refined_from" not in solver.refine(squeezed).stats
    # a final shape refined to final: already there, nothing iterated
    final = solver.solve(q)
    again = solver.refine(final)
    np.testing.assert_array_equal(again.nodes, final.nodes)
    assert again.stats["factorizations"] == final.stats["factorizations"] + 1  # (the stability check's)
    assert again.stats["stable"]


def test_refine_can_be_cancelled():
    p = np.zeros((7, 7), bool)
    p[2:5, 3] = True
    preview = solver.solve(p, preset="preview", tol=1e-3)
    with pytest.raises(solver.SolveCancelled):
        solver.refine(preview, "final", should_stop=lambda: True)


def test_refine_on_a_3d_weave_and_without_the_block_factorization(monkeypatch):
    from solver.numerics import linsolve
    from solver import morph
    from solver.model.weaves3d import cone

    w = cone(5)
    theta = np.zeros(w.n_cells, dtype=bool)
    theta[[3, 11]] = True
    preview = solver.solve(theta, weave=w, preset="preview")
    refined = solver.refine(preview)
    fresh = solver.solve(theta, weave=w)
    assert refined.stats["refined_from"] == "preview" and np.abs(refined.nodes - fresh.nodes).max() < 1e-5
    # SuperLU cannot report definiteness, so both presets fall back to the plain tangent with its steps: the
    # preview is still carried on, to the same shape as that fallback's fresh final solve
    p = np.zeros((7, 7), dtype=bool)
    p[3, 2:5] = True
    monkeypatch.setattr(linsolve, "have_block", lambda: False)
    monkeypatch.setattr(linsolve, "have_qdldl", lambda: False)
    monkeypatch.setattr(linsolve, "CHOLMOD_MIN_DOF", 10**9)
    morph.clear_prepared()
    try:
        preview = solver.solve(p, preset="preview")
        assert preview.stats["mixed_off"] is not None
        refined = solver.refine(preview)
        fresh = solver.solve(p)
        assert refined.stats["refined_from"] == "preview"
        assert np.abs(refined.nodes - fresh.nodes).max() < 1e-5
    finally:
        morph.clear_prepared()
