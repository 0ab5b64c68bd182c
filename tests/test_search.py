"""Search methods of solver.design.search: budgets, resume by replay, the solver-version key of checkpoints, and
that the methods find a brute-forced optimum. A cheap analytic fitness stands in for the rest-shape solve."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

import solver
from solver.design.state import GAOptions, GAState
from solver.design.ga import brute_force, run_ga
from solver.design.search import (
    DEFAULT_METHOD,
    METHODS,
    SearchOptions,
    SearchState,
    best_flip_sets,
    cell_groups,
    cell_lines,
    cell_neighbours,
    descend,
    first_starts,
    load_state,
    run_search,
)


class Linear:
    """L(θ) = |A θ - b|² / m + λ Σθ with b = A θ*: a response superposition with a known optimum.

    Counts its calls (serial executor) so tests can check that cache hits are free.
    """

    def __init__(self, M=4, N=4, seed=0, known=(5, 6, 9, 10), version="test 1", lam=0.3, delay=0.0):
        rng = np.random.default_rng(seed)
        self.P = M * N
        self.A = rng.normal(size=(3 * self.P, self.P))
        self.known = np.zeros(self.P, bool)
        self.known[list(known)] = True
        self.b = self.A @ self.known
        self.version, self.lam, self.delay = version, lam, delay
        self.calls = 0

    def __call__(self, theta):
        self.calls += 1
        if self.delay:
            time.sleep(self.delay)
        r = self.A @ np.asarray(theta, float) - self.b
        return float(r @ r / len(r) + self.lam * np.sum(theta))


def _history(state):
    return {k: v for k, v in state.history.items() if k != "time"}


def test_neighbours_and_lines_of_a_sheet():
    w = solver.sheet(3, 4)
    nb = cell_neighbours(w)
    counts = sorted(len(n) for n in nb)
    # 4 corners (3), 6 edge cells (5), 2 inner cells (8)
    assert counts == [3] * 4 + [5] * 6 + [8] * 2
    assert all(i not in n for i, n in enumerate(nb))
    assert all(i in nb[j] for i, n in enumerate(nb) for j in n)  # symmetric
    lines = cell_lines(w)
    assert len(lines) == 3 + 4  # rows and columns
    assert sorted(len(line) for line in lines) == [3] * 4 + [4] * 3
    pairs = {tuple(sorted(p)) for line in lines for p in zip(line[:-1], line[1:])}
    assert len(pairs) == 3 * 3 + 2 * 4  # orthogonally adjacent cell pairs
    groups = cell_groups(w, lines)
    # runs of three: 3 rows x 2 + 4 columns x 1; runs of four: 3 rows; 2 x 2 blocks: 2 x 3;
    # 2 x 3: 2 x 2; 3 x 2: 1 x 3; 3 x 3: 1 x 2
    assert sorted(len(g) for g in groups) == [3] * 10 + [4] * (3 + 6) + [6] * (4 + 3) + [9] * 2
    for g in groups:
        rows, cols = g // 4, g % 4
        assert len(g) == (np.ptp(rows) + 1) * (np.ptp(cols) + 1)  # a full rectangle
    assert len({tuple(g) for g in groups}) == len(groups)


@pytest.mark.parametrize("method", ["descent"])
def test_methods_find_the_brute_forced_optimum(method):
    fit = Linear()
    _, values = brute_force(fit, fit.P)
    best = float(values.min())
    assert math.isclose(best, fit(fit.known), rel_tol=1e-12)
    w = solver.sheet(4, 4)
    for seed in range(3):
        fit.calls = 0
        res = run_search(
            fit,
            fit.P,
            method,
            options=SearchOptions(method=method, seed=seed),
            weave=w,
            max_solves=400,
            stop_below=best + 1e-9,
            executor="serial",
        )
        assert res.best_score <= best + 1e-9, (seed, res.best_score, best)
        np.testing.assert_array_equal(res.best_theta, fit.known)
        assert res.reason == "fitness reached stop_below"
        assert fit.calls == res.n_evaluations <= 400  # every solve counted once, cache hits free


@pytest.mark.parametrize("start", [None, (2, 7, 13)])
def test_budget_then_resume_equals_one_longer_run(start):
    method = "descent"
    w = solver.sheet(4, 4)
    opts = SearchOptions(method=method, seed=2, start=start)
    full_fit = Linear(known=(0, 3, 5, 10, 15))
    full = run_search(full_fit, 16, method, options=opts, weave=w, max_solves=90, executor="serial")
    assert full.reason == "solve budget reached" and full.n_evaluations == 90 == full_fit.calls

    cut_fit = Linear(known=(0, 3, 5, 10, 15))
    cut = run_search(cut_fit, 16, method, options=opts, weave=w, max_solves=35, executor="serial")
    assert cut.reason == "solve budget reached" and cut.n_evaluations == 35 == cut_fit.calls
    saved = SearchState.from_arrays(cut.state.to_arrays())  # through the checkpoint format
    assert saved.cache == cut.state.cache and saved.fitness_version == "test 1"
    cut_fit.calls = 0
    resumed = run_search(cut_fit, 16, method, weave=w, max_solves=90, resume=saved, executor="serial")
    assert cut_fit.calls == 90 - 35  # the replayed part came from the cache
    assert _history(resumed.state) == _history(full.state)
    assert resumed.best_score == full.best_score
    np.testing.assert_array_equal(resumed.best_theta, full.best_theta)
    assert list(resumed.state.cache) == list(full.state.cache)
    assert resumed.state.options == opts  # the start pattern is part of the checkpoint's options


def test_a_start_pattern_is_refined_first():
    # from the known pattern with one snag removed the first descent finds it: the start, then its single flips
    w = solver.sheet(4, 4)
    fit = Linear(known=(0, 3, 5, 10, 15))
    target = fit(fit.known) + 1e-9
    start = (0, 3, 10, 15)
    res = run_search(fit, 16, "descent", options=SearchOptions(start=start), weave=w, stop_below=target, max_solves=500, executor="serial")
    np.testing.assert_array_equal(res.best_theta, fit.known)
    assert res.n_evaluations <= 1 + 16
    first = np.zeros(16, bool)
    first[list(start)] = True
    from solver.design.state import pack

    assert next(iter(res.state.cache)) == pack(first)  # the first pattern solved is the start
    # without it the sweep of single snags and groups comes first and costs more than that
    plain = run_search(Linear(known=(0, 3, 5, 10, 15)), 16, "descent", weave=w, stop_below=target, max_solves=500, executor="serial")
    assert plain.n_evaluations > res.n_evaluations
    # the options keep one canonical form, and bad starts are refused naming the cell
    assert SearchOptions(start=[15, 3, 3, np.int64(0)]).start == (0, 3, 15)
    for bad, msg in (((-1,), "cell indices >= 0, got -1"), ((True,), "got True"), ((1.5,), "got 1.5")):
        with pytest.raises(ValueError, match=msg):
            SearchOptions(start=bad)
    with pytest.raises(ValueError, match="start names cell 16, the search has 16 cells"):
        run_search(fit, 16, "descent", options=SearchOptions(start=(1, 16)), max_solves=5, executor="serial")


def test_checkpoint_of_another_solver_version_is_refused():
    w = solver.sheet(4, 4)
    old = run_search(Linear(version="solver 1"), 16, "descent", weave=w, max_solves=20, executor="serial")
    with pytest.raises(ValueError, match="solver 1"):
        run_search(Linear(version="solver 2"), 16, "descent", weave=w, max_solves=40, resume=old.state, executor="serial")
    unversioned = SearchState.from_arrays(old.state.to_arrays())
    unversioned.fitness_version = None
    with pytest.raises(ValueError, match="before fitness versions were recorded"):
        run_search(Linear(version="solver 2"), 16, "descent", weave=w, resume=unversioned, executor="serial")
    # the paper's GA keys its checkpoint the same way
    ga = run_ga(Linear(version="solver 1"), 16, GAOptions(population_size=6, max_generations=1), executor="serial")
    assert GAState.from_arrays(ga.state.to_arrays()).fitness_version == "solver 1"
    with pytest.raises(ValueError, match="solver 1"):
        run_ga(Linear(version="solver 2"), 16, GAOptions(population_size=6, max_generations=3), executor="serial", resume=ga.state)
    # and the real fitness names the solver version
    from solver.design.fitness import SOLVER_VERSION, SnagFitness
    from solver.geometry.targets import plane

    t = plane(60.0, resolution=5)
    assert SOLVER_VERSION in SnagFitness(t.vertices, t.faces, solver.sheet(2)).version


def test_time_limit_and_stop_request_end_cleanly():
    w = solver.sheet(4, 4)
    fit = Linear(delay=0.01)
    t0 = time.perf_counter()
    res = run_search(fit, 16, "descent", weave=w, time_limit=0.3, executor="serial")
    assert res.reason == "time limit reached"
    assert time.perf_counter() - t0 < 3.0 and 0 < res.n_evaluations < 300
    assert res.state.history["time"][-1] >= 0.3 - 1e-9 or res.n_evaluations == fit.calls
    seen = []
    res = run_search(
        Linear(),
        16,
        "descent",
        weave=w,
        executor="serial",
        should_stop=lambda: len(seen) > 0,
        callback=lambda s: seen.append(s.history["evaluations"][-1]),
    )
    assert res.reason == "stopped" and res.n_evaluations > 0
    assert np.isfinite(res.best_score) and res.best_theta.shape == (16,)


def test_paper_ga_through_run_search_is_run_ga():
    opts = GAOptions(population_size=10, max_generations=4, seed=3)
    a = run_ga(Linear(), 16, opts, executor="serial")
    b = run_search(Linear(), 16, "paper-ga", options=opts, executor="serial")
    assert _history(a.state) == _history(b.state) and a.best_score == b.best_score
    # a solve budget stops before a generation that would exceed it, and a resume goes on exactly
    cut = run_search(Linear(), 16, "paper-ga", options=opts, max_solves=25, executor="serial")
    assert cut.reason == "solve budget reached" and cut.n_evaluations <= 25
    again = run_search(Linear(), 16, "paper-ga", options=opts, resume=GAState.from_arrays(cut.state.to_arrays()), executor="serial")
    assert _history(again.state) == _history(a.state)
    with pytest.raises(ValueError, match="smaller than the GA's first generation"):
        run_search(Linear(), 16, "paper-ga", options=opts, max_solves=5, executor="serial")


def test_bad_arguments_name_the_problem():
    fit = Linear()
    with pytest.raises(ValueError, match="unknown search method 'annealing'"):
        run_search(fit, 16, "annealing")
    with pytest.raises(ValueError, match="max_solves must be a positive integer"):
        run_search(fit, 16, "descent", max_solves=0)
    with pytest.raises(ValueError, match="time_limit"):
        run_search(fit, 16, "descent", time_limit=-1)
    with pytest.raises(ValueError, match="perturb"):
        SearchOptions(perturb=1)
    done = run_search(fit, 16, "descent", max_solves=10, executor="serial")
    with pytest.raises(ValueError, match="method 'descent', not 'paper-ga'"):
        run_search(fit, 16, "paper-ga", resume=done.state, executor="serial")
    with pytest.raises(ValueError, match="unknown search method 'memetic'"):
        run_search(fit, 16, "memetic")
    with pytest.raises(ValueError, match="not a design checkpoint"):
        load_state({})
    assert DEFAULT_METHOD in METHODS and "paper-ga" in METHODS


class Superposed:
    """Registered points y(θ) = y0 + Σ_p θ_p D_p (along z) against a target plane field z*, with
    L = mean((y_z - z*)²) + λ Σθ: the linearised step's model is exact here.

    Cells ``pair`` respond with u + e and -u + e and z* = 2e: each alone makes L worse (by |u|²), both
    together fit the target exactly. Every other cell responds weakly and at random.
    """

    def __init__(self, M=5, N=5, pair=(0, 24), seed=1, lam=0.3):
        rng = np.random.default_rng(seed)
        self.P, V = M * N, 40
        self.D = rng.normal(scale=0.3, size=(self.P, V))
        u, e = 3.0 * rng.normal(size=V), rng.normal(size=V)
        self.D[pair[0]], self.D[pair[1]] = u + e, -u + e
        self.zt = 2.0 * e
        self.xy = rng.normal(size=(V, 2))
        self.known = np.zeros(self.P, bool)
        self.known[list(pair)] = True
        self.lam, self.version, self.calls = lam, "test 1", 0

    def points(self, theta):
        z = np.asarray(theta, float) @ self.D
        return np.column_stack([self.xy, z])

    def __call__(self, theta):
        from solver.design.state import FitnessRecord

        self.calls += 1
        y = self.points(theta)
        return FitnessRecord(float(np.mean((y[:, 2] - self.zt) ** 2) + self.lam * np.sum(theta)), None, y)

    def signed_residual(self, points):
        return points[:, 2] - self.zt, np.tile([0.0, 0.0, 1.0], (len(points), 1))


def test_linearised_step_finds_flips_that_only_work_together():
    fit = Superposed()
    P = fit.P
    bare = np.zeros(P, bool)
    eye = np.eye(P, dtype=bool)
    f0 = fit(bare).value
    # the premise: every single flip of the bare sheet and of the pair's halves makes L worse
    assert all(fit(eye[p]).value > f0 for p in range(P))
    assert fit(fit.known).value < f0 - 2
    w = solver.sheet(5, 5)
    found = {}
    for lin in (True, False):
        fit.calls = 0
        res = run_search(
            fit,
            P,
            "descent",
            options=SearchOptions(linearised=lin),
            weave=w,
            max_solves=300,
            stop_below=fit(fit.known).value + 1e-9,
            executor="serial",
        )
        found[lin] = (bool(np.array_equal(res.best_theta, fit.known)), res.n_evaluations)
    assert found[True][0], found
    assert not found[False][0], found  # the two-cell steps, groups and restarts miss it on this budget


def test_descend_ends_at_a_local_optimum_and_shares_its_cache():
    # one descent alone: from the bare sheet every single flip makes L worse, the linearised step finds the pair;
    # the end is checked by brute force over all single flips, and a second call with the state solves nothing
    fit = Superposed()
    P, w = fit.P, solver.sheet(5, 5)
    bare = np.zeros(P, bool)
    res = descend(fit, bare, weave=w)
    assert np.array_equal(res.best_theta, fit.known)
    assert np.array_equal(res.state.population[0], fit.known) and res.state.done == "local optimum"
    end = res.best_score
    assert end == pytest.approx(fit(fit.known).value)
    assert all(fit(res.best_theta ^ np.eye(P, dtype=bool)[p]).value >= end for p in range(P))
    assert res.n_evaluations == len(res.state.cache)
    fit.calls = 0
    again = descend(fit, bare, weave=w, state=res.state)
    assert fit.calls == 0 and np.array_equal(again.best_theta, fit.known)
    # without the linearised step the descent misses the pair (each half alone makes L worse) and still ends where
    # no single flip improves
    plain = descend(fit, bare, weave=w, options=SearchOptions(linearised=False))
    assert not np.array_equal(plain.best_theta, fit.known)
    assert all(fit(plain.best_theta ^ np.eye(P, dtype=bool)[p]).value >= plain.best_score for p in range(P))
    with pytest.raises(ValueError, match="the state is for 25 cells, the pattern has 16"):
        descend(fit, np.zeros(16, bool), state=res.state)


class Additive(Superposed):
    """Superposed with the target made by six cells that each help alone: every flip's response is the same
    at every pattern, so responses measured at one pattern predict the flips at the next exactly."""

    def __init__(self, known=(1, 7, 8, 12, 17, 23), seed=2, lam=0.01):
        rng = np.random.default_rng(seed)
        self.P, V = 25, 60
        self.D = rng.normal(size=(self.P, V))
        self.known = np.zeros(self.P, bool)
        self.known[list(known)] = True
        self.zt = self.known @ self.D
        self.xy = rng.normal(size=(V, 2))
        self.lam, self.version, self.calls = lam, "test 1", 0


def test_model_steps_reuse_the_responses_of_the_last_full_step():
    # oracle: which solved patterns had every single flip solved too. A full model step measures a pattern's
    # responses that way; a step on reused responses solves only its best-predicted flips and sets. The descent
    # goes bare -> three known cells -> the known six: the second step must reuse the first one's responses
    # (exact here), so of the patterns on the path only the start and the end (where no step improves) are swept.
    from solver.design.state import pack, unpack

    fit = Additive()
    P, w = fit.P, solver.sheet(5, 5)
    res = descend(fit, np.zeros(P, bool), weave=w)
    assert np.array_equal(res.best_theta, fit.known)
    keys = set(res.state.cache)
    solved = [unpack(k, P) for k in keys]
    eye = np.eye(P, dtype=bool)
    swept = [x for x in solved if all(pack(x ^ e) in keys for e in eye)]
    assert sorted(int(x.sum()) for x in swept) == [0, 6]
    assert any(np.array_equal(x, fit.known) for x in swept)
    halfway = [x for x in solved if x.sum() == 3 and not (x & ~fit.known).any()]
    assert halfway and not any(all(pack(x ^ e) in keys for e in eye) for x in halfway)


def test_weave_symmetries_of_sheets_and_weaves():
    from solver.design.state import pack
    from solver.design.symmetry import weave_symmetries
    from solver.model.weaves3d import cone

    s = weave_symmetries(solver.sheet(7, 7))
    assert len(s.maps) == 3 and len(s.cell_maps) == 7  # rotations by 90, 180, 270 degrees pass, reflections fail
    # images: the pattern and its three quarter turns (as index grids, turned with numpy), the pattern first
    L = np.zeros((7, 7), bool)
    L[1, 1:4] = L[2, 1] = True
    imgs = s.images(L.ravel())
    assert imgs.shape == (4, 49) and np.array_equal(imgs[0], L.ravel())
    assert {pack(i) for i in imgs} == {pack(np.rot90(L, k).ravel()) for k in range(4)}
    s = weave_symmetries(solver.sheet(7, 5))
    assert len(s.maps) == 1 and len(s.cell_maps) == 3  # the half turn
    assert {pack(i) for i in s.images(np.eye(7, 5, dtype=bool).ravel())} == {
        pack(np.eye(7, 5, dtype=bool).ravel()),
        pack(np.rot90(np.eye(7, 5, dtype=bool), 2).ravel()),
    }
    s = weave_symmetries(cone(5))
    assert s.maps == [] and len(s.cell_maps) == 0


def test_symmetric_rest_shapes_give_equal_fitness_and_reflections_do_not():
    """Oracle of another kind: the fitness of each image solved and registered on its own."""
    from solver.design.fitness import SnagFitness
    from solver.geometry.smooth import filled_surface
    from solver.design.symmetry import plane_transforms

    w = solver.sheet(7, 7)
    known = np.zeros(w.n_cells, bool)
    known[[1, 10, 13, 24, 40]] = True
    surf = filled_surface(solver.solve(known, weave=w))
    fit = SnagFitness(surf.nodes, surf.triangles, w)
    sym = fit.symmetries()
    physical = {tuple(c) for c, _ in sym.maps}
    base = fit(known).value
    n_reflections = 0
    for cmap, _ in plane_transforms(w):
        image = np.zeros_like(known)
        image[cmap] = known
        v = fit(image).value
        if tuple(cmap) in physical:
            assert math.isclose(v, base, rel_tol=1e-6, abs_tol=1e-6), (v, base)
        else:
            n_reflections += 1
            assert v > base + 0.5, (v, base)  # a mirror image does not fit: the check can tell
    assert n_reflections == 4
    # patterns a transform maps onto themselves keep their own key (their stable branch is not equivariant)
    block = np.zeros(w.n_cells, bool)
    block[[16, 17, 23, 24]] = True  # 2 x 2 block on the diagonal: the reflection in it maps it onto itself
    keys, which = sym.canonical(np.array([block, known]))
    assert which[0] == 0 and keys[0] == solver.design.state.pack(block)


def test_search_solves_one_pattern_per_orbit():
    from solver.design.fitness import SnagFitness
    from solver.design.state import pack, unpack
    from solver.geometry.smooth import filled_surface

    w = solver.sheet(5, 5)
    known = np.zeros(w.n_cells, bool)
    known[[1, 8]] = True
    surf = filled_surface(solver.solve(known, weave=w))
    fit = SnagFitness(surf.nodes, surf.triangles, w)
    sym = fit.symmetries()
    res = run_search(fit, w.n_cells, "descent", weave=w, max_solves=60, executor="serial")
    keys = list(res.state.cache)
    solved = np.array([unpack(k, w.n_cells) for k in keys])
    canon, _ = sym.canonical(solved)
    assert canon == keys  # every solved pattern is its orbit's key: no two in one orbit
    off = run_search(fit, w.n_cells, "descent", weave=w, max_solves=60, executor="serial", options=SearchOptions(symmetry=False))
    off_keys = [unpack(k, w.n_cells) for k in off.state.cache]
    assert len(set(sym.canonical(np.array(off_keys))[0])) < len(off_keys)  # without it, orbits are solved twice
    # the best pattern is returned as the search asked for it: started from a quarter turn of the known pattern
    # that is not its orbit's key, the run keeps that frame
    turned = [t for t in (np.rot90(known.reshape(5, 5), r).ravel() for r in (1, 2, 3)) if pack(t) != sym.canonical(t[None])[0][0]]
    start = tuple(np.flatnonzero(turned[0]))
    mine = run_search(fit, w.n_cells, "descent", weave=w, max_solves=3, executor="serial", options=SearchOptions(start=start))
    np.testing.assert_array_equal(mine.best_theta, turned[0])


def test_fitness_points_are_the_registered_lattice_points():
    """The points SnagFitness returns lie on the target when the pattern is the target's own, and their
    point-to-plane residual matches the exact distance there (oracle: Target.closest, brute force)."""
    from solver.geometry.triangles import closest_point_naive
    from solver.design.fitness import SnagFitness
    from solver.geometry.registration import rotation_matrix
    from solver.geometry.smooth import filled_surface

    w = solver.sheet(5, 5)
    known = np.zeros(w.n_cells, bool)
    known[[7, 13]] = True
    surf = filled_surface(solver.solve(known, weave=w))
    R = rotation_matrix(np.array([0.3, -0.2, 0.9]))
    V = surf.nodes @ R.T + [5.0, -3.0, 2.0]
    fit = SnagFitness(V, surf.triangles, w)
    rec = fit(known)
    y = rec.points
    assert y.shape == (len(w.points), 3)
    ok = np.all(np.isfinite(y), axis=1)
    assert ok.sum() >= len(w.points) - 4 * known.sum()
    d, _, _ = closest_point_naive(y[ok], V, surf.triangles)
    assert d.max() < 1e-3  # mm: the registered lattice points sit on their own target
    s, n = fit.signed_residual(y)
    np.testing.assert_allclose(np.abs(s[ok]), d, atol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(n[ok], axis=1), 1.0)
    other = fit(np.eye(w.n_cells, dtype=bool)[12])
    d2, _, _ = closest_point_naive(other.points[np.all(np.isfinite(other.points), axis=1)], V, surf.triangles)
    assert d2.max() > 0.1  # another pattern's points do not: the check can fail


@pytest.mark.parametrize("budget", [1, 7, 16, 23, 40])
def test_cache_hit_rate_is_a_fraction_when_the_budget_ends_inside_a_step(budget):
    # the first sweep asks for all 16 single snags and then every group at once: a budget ending inside
    # such a step must still count the look-ups it answered (a hit rate below 0 once read "-143.9 %")
    w = solver.sheet(4, 4)
    res = run_search(Linear(), 16, "descent", weave=w, max_solves=budget, executor="serial")
    assert res.n_evaluations == budget
    assert res.n_requests >= res.n_evaluations
    assert 0.0 <= res.cache_hit_rate < 1.0
    h = res.state.history
    assert all(r >= e for r, e in zip(h["requests"], h["evaluations"]))


def _naive_flip_sets(Q, lin, sizes, flips):
    """Every set, its E(S) summed term by term from the model's definition: the oracle of best_flip_sets."""
    from itertools import combinations

    out = []
    for r in sizes:
        for S in combinations(sorted(flips), r):
            if all(np.isfinite(lin[p]) for p in S):
                out.append((sum(lin[p] for p in S) + sum(Q[p, q] for p in S for q in S), S))
    return sorted(out, key=lambda e: e[0])


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_best_flip_sets_are_the_brute_forced_best(seed):
    rng = np.random.default_rng(seed)
    P = 11
    A = rng.normal(size=(P, 6))
    Q = A @ A.T
    lin = rng.normal(size=P) * 3
    lin[rng.integers(P)] = np.inf  # a flip that may not be taken
    flips = rng.choice(P, size=9, replace=False)
    sets, vals = best_flip_sets(Q, lin, 7, (2, 3), flips)
    want = _naive_flip_sets(Q, lin, (2, 3), flips)[:7]
    np.testing.assert_allclose(vals, [v for v, _ in want], rtol=1e-12, atol=1e-12)
    assert [tuple(int(c) for c in S) for S in sets] == [S for _, S in want]
    sets, vals = best_flip_sets(Q, lin, 5, (2,), flips[:1])  # one cell: no pair
    assert sets == [] and len(vals) == 0


def test_first_starts_alternate_singles_and_groups_one_per_orbit():
    from solver.design.symmetry import weave_symmetries

    w = solver.sheet(3, 3)
    sym = weave_symmetries(w)
    P = 9
    eye = np.eye(P, dtype=bool)
    groups = [[0, 1, 2], [3, 4, 5], [0, 3, 6], [0, 1, 3, 4]]  # [0, 3, 6] is [0, 1, 2] turned a quarter
    patterns = np.concatenate([eye, np.array([eye[g].any(axis=0) for g in groups])])
    # corner 0 best, corner 2 (its quarter turn) second, then the edge cell 1, the centre 4, ...
    single = np.array([1.0, 3.0, 2.0, 6.0, 4.0, 8.0, 7.0, 9.0, 5.0])
    group = np.array([0.5, 0.7, 0.6, 0.9])
    values = np.concatenate([single, group])
    order = first_starts(patterns, values, P, 10, sym)
    # single 0, group [0,1,2], single 1 (corner 2 is an image of 0), group [3,4,5] ([0,3,6] is an image of
    # [0,1,2]), the centre 4, the block; the corners 8, 6 and the edges 3, 5, 7 are images of earlier starts
    assert order == [0, P + 0, 1, P + 1, 4, P + 3]
    assert first_starts(patterns, values, P, 3, sym) == [0, P + 0, 1]
    assert first_starts(patterns, values, P, 10, None)[:4] == [0, P + 0, 2, P + 2]  # no symmetries: all kept
    assert first_starts(eye, single, P, 4, sym) == [0, 1, 4]  # no groups: the singles alone
