"""Tests of the inverse-design GA (solver/design/ga.py), its fitness (solver/design/fitness.py) and the
``snagstudio design`` command. The GA is checked against a brute-force oracle over all 512 patterns
of a 3x3 sheet with cheap synthetic fitness functions; the real fitness on tiny sheets."""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np
import pytest

from solver.design import ga, operators, state
from solver.design.state import GAOptions, GAState
from solver.design.ga import run_ga
import oracles
from known_targets import known_target


# ---------------------------------------------------------------------------------------------
# synthetic fitness functions (module level so that worker processes can unpickle them)
# ---------------------------------------------------------------------------------------------


class PatternMatch:
    """Synthetic fitness on a 3x3 sheet: squared deviation from a hidden pattern's "shape" plus λ Σθ.

    The "shape" is a blurred pattern (each cell plus a quarter of its 4-neighbours), so cells interact
    and the landscape has several local minima, like a real rest shape.
    """

    def __init__(self, hidden, lam=0.3, log_dir=None):
        self.hidden = np.asarray(hidden, dtype=bool).reshape(3, 3)
        self.lam = lam
        self.log_dir = log_dir
        self.target = self._shape(self.hidden.ravel())

    @staticmethod
    def _shape(theta):
        t = np.asarray(theta, dtype=float).reshape(3, 3)
        p = np.pad(t, 1)
        return t + 0.25 * (p[:-2, 1:-1] + p[2:, 1:-1] + p[1:-1, :-2] + p[1:-1, 2:])

    def prepare(self):
        # record which process prepared a copy: must happen once per worker, not per evaluation
        if self.log_dir is not None:
            with open(Path(self.log_dir) / f"prepare-{os.getpid()}-{id(self)}", "w") as fh:
                fh.write("x")

    def __call__(self, theta):
        theta = np.asarray(theta, dtype=bool)
        dev = np.mean((self._shape(theta) - self.target) ** 2) * 10.0
        return float(dev + self.lam * theta.sum() / 9.0)


class CountingFitness:
    """Serial-only wrapper that records every pattern it evaluates."""

    def __init__(self, inner):
        self.inner = inner
        self.seen = []

    def __call__(self, theta):
        self.seen.append(state.pack(theta))
        return self.inner(theta)


class FailingSome:
    """Returns a penalty record for patterns with a snag in the centre cell (like a failed solve)."""

    def __init__(self, inner, penalty=100.0):
        self.inner, self.penalty = inner, penalty

    def __call__(self, theta):
        if theta[4]:
            return state.FitnessRecord(self.penalty + float(theta.sum()), failed="did not converge")
        return self.inner(theta)


def onemax(theta):
    return float(np.sum(~np.asarray(theta, dtype=bool)))


HIDDEN = [[0, 1, 0], [0, 1, 1], [0, 0, 0]]
SMALL = GAOptions(population_size=24, max_generations=25, elite_count=2, n_seeded=12, stall_generations=8, seed=3)


def history_without_time(state: GAState):
    return {k: v for k, v in state.history.items() if k != "time"}


# ---------------------------------------------------------------------------------------------
# operators against their slow references and MATLAB's counts
# ---------------------------------------------------------------------------------------------


def test_paper_counts():
    o = GAOptions()
    assert (o.population_size, o.max_generations, o.elite_count) == (200, 100, 10)
    assert (o.n_crossover, o.n_mutation, o.n_parents) == (152, 38, 342)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_rank_expectation_matches_reference(seed):
    rng = np.random.default_rng(seed)
    scores = rng.integers(0, 6, size=30).astype(float)  # many ties
    fast = operators.rank_expectation(scores, 50)
    slow = oracles.rank_expectation_reference(scores, 50)
    np.testing.assert_allclose(fast, slow, rtol=1e-12)
    assert math.isclose(fast.sum(), 50.0)
    best = np.argsort(scores, kind="stable")
    np.testing.assert_allclose(fast[best[0]] / fast[best[3]], 2.0)  # 1/√1 : 1/√4


@pytest.mark.parametrize("seed", range(5))
def test_stochastic_uniform_matches_reference(seed):
    rng = np.random.default_rng(seed)
    expectation = operators.rank_expectation(rng.random(40), 70)
    for start in (0.0, rng.random(), 0.999999):
        fast = operators._sus_positions(expectation, 70, start)
        slow = oracles.select_stochastic_uniform_reference(expectation, 70, start)
        np.testing.assert_array_equal(fast, slow)
    # SUS property: each individual is selected floor or ceil of its expectation times
    counts = np.bincount(operators.select_stochastic_uniform(expectation, 70, rng), minlength=40)
    assert np.all(counts >= np.floor(expectation) - 1e-9) and np.all(counts <= np.ceil(expectation) + 1e-9)


def test_crossover_and_mutation_match_reference():
    rng = np.random.default_rng(5)
    a, b = rng.random((7, 9)) < 0.5, rng.random((7, 9)) < 0.5
    coins = np.random.default_rng(11).random((7, 9))
    fast = operators.crossover_scattered(a, b, np.random.default_rng(11))
    np.testing.assert_array_equal(fast, oracles.crossover_scattered_reference(a, b, coins))
    flips = operators.mutate_flip(np.zeros((2000, 9), bool), 0.3, np.random.default_rng(1))
    assert abs(flips.mean() - 0.3) < 0.01


def test_initial_population_paper_and_top_up():
    o = GAOptions()
    pop = operators.initial_population(81, o, np.random.default_rng(0))
    assert pop.shape == (200, 81) and pop.dtype == bool
    assert not pop[0].any()
    ones = pop[1:100].sum(axis=1)
    assert ones.min() >= 1 and ones.max() <= 81 and len(np.unique(ones)) > 30  # random counts
    assert abs(pop[100:].mean() - 0.5) < 0.05  # top-up: uniform bits


def test_next_generation_keeps_elites():
    o = GAOptions(population_size=20, elite_count=3, n_seeded=5)
    rng = np.random.default_rng(0)
    pop = operators.initial_population(9, o, rng)
    scores = np.array([onemax(p) for p in pop])
    nxt = operators.next_generation(pop, scores, o, rng)
    assert nxt.shape == pop.shape
    np.testing.assert_array_equal(nxt[:3], pop[np.argsort(scores, kind="stable")[:3]])


def test_stall_rule_matches_matlab_formula():
    best = [5.0] * 3 + [2.0 - 1e-9 * i for i in range(10)]
    W = 4
    for g in range(len(best)):
        got = operators.stall_reached(best[: g + 1], W, 1e-6)
        if g < W:
            assert not got
        else:
            f = best[: g + 1]
            want = abs(f[-1 - W] - f[-1]) / (W * max(1, abs(f[-1]))) <= 1e-6
            assert got == want
    assert operators.stall_reached([2.0] * 5, 4, 1e-6) and not operators.stall_reached([3.0, 2.0, 2.0, 2.0, 2.0], 4, 1e-6)


def test_bad_options_raise():
    with pytest.raises(ValueError, match="elite_count"):
        GAOptions(population_size=10, elite_count=10)
    with pytest.raises(ValueError, match="mutation_rate"):
        GAOptions(mutation_rate=1.5)
    with pytest.raises(ValueError, match="n_genes"):
        run_ga(onemax, 0, SMALL, executor="serial")
    with pytest.raises(ValueError, match="executor"):
        run_ga(onemax, 9, SMALL, executor="threads")


# ---------------------------------------------------------------------------------------------
# the GA against the brute-force oracle (3x3 sheet, 512 patterns)
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("hidden", [HIDDEN, [[1, 0, 0], [0, 0, 0], [0, 0, 1]], [[1, 1, 1], [1, 0, 1], [1, 1, 1]]])
def test_ga_finds_brute_force_optimum(hidden):
    fit = PatternMatch(hidden)
    thetas, values = ga.brute_force(fit, 9)
    assert thetas.shape == (512, 9) and len(np.unique(thetas, axis=0)) == 512
    opt = values.min()
    res = run_ga(fit, 9, SMALL, executor="serial")
    # the GA cannot beat the oracle, and on this small problem it must reach it
    assert res.best_score >= opt - 1e-12
    assert math.isclose(res.best_score, opt, rel_tol=0, abs_tol=1e-12)
    assert math.isclose(fit(res.best_theta), res.best_score)
    # elitism: the best never gets worse
    assert np.all(np.diff(res.state.history["best"]) <= 0)


def test_cache_never_evaluates_a_pattern_twice():
    fit = CountingFitness(PatternMatch(HIDDEN))
    res = run_ga(fit, 9, SMALL, executor="serial")
    assert len(fit.seen) == len(set(fit.seen)) == res.n_evaluations <= 512
    assert res.n_requests == SMALL.population_size * (res.state.generation + 1)
    assert 0 < res.cache_hit_rate < 1
    top, vals = res.top(3)
    assert np.all(np.diff(vals) >= 0) and math.isclose(vals[0], res.best_score)


def test_seeded_runs_are_reproducible_and_seeds_differ():
    a = run_ga(PatternMatch(HIDDEN), 9, SMALL, executor="serial")
    b = run_ga(PatternMatch(HIDDEN), 9, SMALL, executor="serial")
    c = run_ga(PatternMatch(HIDDEN), 9, SMALL.replace(seed=4), executor="serial")
    np.testing.assert_array_equal(a.state.population, b.state.population)
    assert history_without_time(a.state) == history_without_time(b.state)
    assert not np.array_equal(a.state.population, c.state.population)


def test_failures_are_penalised_and_logged(caplog):
    fit = FailingSome(PatternMatch(HIDDEN))
    with caplog.at_level("WARNING", logger="solver.design.ga"):
        res = run_ga(fit, 9, SMALL, executor="serial")
    assert len(res.state.failures) > 0
    assert all(state.unpack(k, 9)[4] for k in res.state.failures)
    assert "could not be evaluated" in caplog.text
    assert not res.best_theta[4]


def test_stop_callback_and_should_stop():
    calls = []
    res = run_ga(PatternMatch(HIDDEN), 9, SMALL, executor="serial", callback=lambda s: calls.append(s.generation) or s.generation == 3)
    assert calls == [0, 1, 2, 3] and res.reason == "stopped by callback" and res.state.generation == 3
    res = run_ga(PatternMatch(HIDDEN), 9, SMALL, executor="serial", should_stop=lambda: True)
    assert res.state.generation == 0 and res.reason == "stopped"


def test_stall_stops_run():
    # OneMax on 9 bits is solved quickly; then the best stays put and the stall test fires
    res = run_ga(onemax, 9, SMALL.replace(max_generations=100), executor="serial")
    assert res.best_score == 0.0
    assert res.reason.startswith("average change")
    assert res.state.generation < 100


# ---------------------------------------------------------------------------------------------
# checkpoint / resume
# ---------------------------------------------------------------------------------------------


def test_resume_from_checkpoint_equals_uninterrupted_run(tmp_path):
    full = run_ga(PatternMatch(HIDDEN), 9, SMALL, executor="serial")
    saved = {}

    def checkpoint(state):
        # write and read through a real .npz as the CLI does
        path = tmp_path / "ga.npz"
        np.savez(path, **state.to_arrays())
        saved["g"] = state.generation
        if state.generation == 5:
            raise KeyboardInterrupt  # a Ctrl-C mid-run

    with pytest.raises(KeyboardInterrupt):
        run_ga(PatternMatch(HIDDEN), 9, SMALL, executor="serial", callback=checkpoint)
    assert saved["g"] == 5
    with np.load(tmp_path / "ga.npz") as z:
        state = GAState.from_arrays(z)
    assert state.generation == 5
    resumed = run_ga(PatternMatch(HIDDEN), 9, executor="serial", resume=state)
    np.testing.assert_array_equal(resumed.state.population, full.state.population)
    np.testing.assert_array_equal(resumed.best_theta, full.best_theta)
    assert resumed.best_score == full.best_score and resumed.reason == full.reason
    assert history_without_time(resumed.state) == history_without_time(full.state)
    assert resumed.n_evaluations == full.n_evaluations


def test_checkpoint_roundtrip_and_bad_checkpoint():
    res = run_ga(FailingSome(PatternMatch(HIDDEN)), 9, SMALL.replace(max_generations=3), executor="serial")
    back = GAState.from_arrays(res.state.to_arrays())
    assert back.cache == res.state.cache and back.failures == res.state.failures
    assert back.rng_state == res.state.rng_state and back.options == res.state.options
    with pytest.raises(ValueError, match="checkpoint"):
        GAState.from_arrays({"meta": np.array("{}")})
    with pytest.raises(ValueError, match="cells"):
        run_ga(onemax, 16, resume=back, executor="serial")


# ---------------------------------------------------------------------------------------------
# parallel back ends give the serial result; the fitness reaches each worker once
# ---------------------------------------------------------------------------------------------


def _prepared_files(d):
    return sorted(p.name for p in Path(d).iterdir() if p.name.startswith("prepare-"))


def test_process_pool_matches_serial(tmp_path):
    serial = run_ga(PatternMatch(HIDDEN), 9, SMALL, executor="serial")
    fit = PatternMatch(HIDDEN, log_dir=str(tmp_path))
    pooled = run_ga(fit, 9, SMALL, executor="process", n_workers=2)
    np.testing.assert_array_equal(pooled.state.population, serial.state.population)
    assert history_without_time(pooled.state) == history_without_time(serial.state)
    files = _prepared_files(tmp_path)
    assert 1 <= len(files) <= 2, files  # once per worker, not once per evaluation
    assert pooled.n_evaluations > 10 * len(files)


@pytest.mark.slow
def test_dask_local_cluster_matches_local(tmp_path):
    distributed = pytest.importorskip("distributed")
    serial = run_ga(PatternMatch(HIDDEN), 9, SMALL, executor="serial")
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
        with distributed.Client(cluster) as client:
            fit = PatternMatch(HIDDEN, log_dir=str(tmp_path))
            res = run_ga(fit, 9, SMALL, executor=client)
    np.testing.assert_array_equal(res.state.population, serial.state.population)
    assert history_without_time(res.state) == history_without_time(serial.state)
    files = _prepared_files(tmp_path)
    assert 1 <= len(files) <= 2, files


def test_local_search_option_reaches_optimum_and_resumes(tmp_path):
    fit = PatternMatch([[1, 1, 1], [1, 0, 1], [1, 1, 1]])
    _, values = ga.brute_force(fit, 9)
    opts = SMALL.replace(local_search=4)
    full = run_ga(fit, 9, opts, executor="serial")
    assert math.isclose(full.best_score, values.min(), abs_tol=1e-12)
    # the refinement's extra look-ups are counted
    assert full.n_requests == (opts.population_size + 4) * (full.state.generation + 1)
    stash = {}

    def stop_at_2(state):
        stash["arrays"] = state.to_arrays()
        return state.generation == 2

    run_ga(fit, 9, opts, executor="serial", callback=stop_at_2)
    resumed = run_ga(fit, 9, executor="serial", resume=GAState.from_arrays(stash["arrays"]))
    assert history_without_time(resumed.state) == history_without_time(full.state)


# ---------------------------------------------------------------------------------------------
# the real fitness (paper eq. 3) on tiny sheets: targets made from known patterns
# ---------------------------------------------------------------------------------------------


KNOWN3 = np.array([[0, 0, 0], [0, 1, 0], [0, 0, 0]], bool)
TINY = GAOptions(population_size=12, max_generations=4, elite_count=1, n_seeded=6, stall_generations=2, seed=0)


@pytest.fixture(scope="module")
def fitness3():
    import solver
    from solver.design.fitness import SnagFitness

    V, F = known_target(KNOWN3)
    return SnagFitness(V, F, solver.sheet(3), lam=0.3, preset="preview")


def test_real_fitness_parts_and_penalty(fitness3, caplog):
    ev = fitness3.evaluate(KNOWN3)
    assert ev.failed is None and ev.sparsity == 1
    assert math.isclose(ev.value, ev.deviation + 0.3 * 1)
    assert ev.deviation < 0.05 and ev.hausdorff < 0.5  # noise 0.05 mm: the known shape fits
    flat = fitness3.evaluate(np.zeros((3, 3), bool))
    assert flat.value > ev.value  # the flat sheet does not fit the snagged target
    rec = fitness3(KNOWN3)
    assert isinstance(rec, state.FitnessRecord) and rec.value == ev.value
    with caplog.at_level("INFO", logger="solver.design.fitness"):
        full = fitness3.evaluate(np.ones((3, 3), bool))  # no substrate left to compare
    assert full.failed and math.isclose(full.value, fitness3.penalty + 0.3 * 9)
    assert "penalty" in caplog.text
    with pytest.raises(ValueError, match="cell"):
        fitness3.evaluate(np.full((3, 3), 2))


def test_real_fitness_solver_failure_is_penalised(fitness3, monkeypatch):
    import solver.morph as morph

    def boom(*a, **k):
        raise morph.SolverError("did not converge", {"reason": "test"})

    monkeypatch.setattr(morph, "solve", boom)
    ev = fitness3.evaluate(KNOWN3)
    assert ev.failed.startswith("SolverError") and math.isclose(ev.value, fitness3.penalty + 0.3)


@pytest.mark.slow
def test_searches_on_a_known_pattern_target(fitness3):
    """The inverse design's validation on a 3 x 3 sheet whose target is the known centre snag's rest shape.

    That rest shape is stable, not symmetric: it bends about one axis, as a single edge snag does, so an edge
    snag (L about 1.41 against the known 0.30) is a local minimum under every single flip, and the paper's GA
    with a small budget seldom leaves it (1 of these 10 seeds reaches the known pattern, and that one had it in
    its initial population). What the GA must do: beat the flat sheet on every seed, report the score its
    pattern really has, and improve on its initial population for most seeds (7 of 10 when measured; a GA
    whose selection, crossover, mutation or local search is broken improves on none). The default search
    (descent: the best single snags first, then flips and two-cell moves) must find the known pattern on every
    seed within 60 solves.
    """
    from solver.design.search import SearchOptions, run_search
    import solver

    known = fitness3.evaluate(KNOWN3).value
    flat = fitness3.evaluate(np.zeros((3, 3), bool)).value
    # Tolerance: the only legitimate gap is floating-point noise between evaluating the same pattern twice
    # (~1e-12 relative); another snag count changes L by a multiple of λ = 0.3, and the nearest other 1-snag
    # patterns are worse by more than 0.01 mm² (checked first).
    tol = 1e-9 * max(1.0, abs(known))
    neighbours = [fitness3.evaluate(np.roll(KNOWN3.ravel(), k)).value for k in (1, 3)]
    assert min(neighbours) > known + 0.01 and flat > known + 0.3
    opts = GAOptions(population_size=12, max_generations=1, stall_generations=10, local_search=9)
    improved = 0
    for seed in range(10):
        res = run_ga(fitness3, 9, opts.replace(seed=seed), executor="serial")
        assert res.best_score < flat, (seed, res.best_score, flat)
        assert math.isclose(fitness3(res.best_theta).value, res.best_score, rel_tol=1e-9)
        pop0 = operators.initial_population(9, opts.replace(seed=seed), np.random.default_rng(seed))
        start = min(fitness3(row).value for row in pop0)
        assert res.best_score <= start + tol
        improved += res.best_score < start - 1e-6
    assert improved >= 5, f"the GA improved on its initial population for only {improved} of 10 seeds"
    for seed in range(5):
        res = run_search(fitness3, 9, "descent", options=SearchOptions(seed=seed), weave=solver.sheet(3), max_solves=60, executor="serial")
        assert res.best_score <= known + tol, (seed, res.best_score, known)
        assert np.array_equal(res.best_theta.reshape(3, 3), KNOWN3)


def test_design_api_writes_outputs_and_resumes(tmp_path, fitness3):
    from snagstudio.cmd_design import design, parse_size
    from snagstudio.patterns import read_pattern

    V, F = fitness3.target.vertices, fitness3.target.faces
    kw = dict(population=4, generations=2, seed=1, workers=1, progress=False, top_k=1)
    full = design((V, F), (3, 3), tmp_path / "full", **kw)
    for name in ("best.txt", "best_shape.ply", "history.csv", "convergence.png", "summary.json", "checkpoint.npz", "run.json"):
        assert (tmp_path / "full" / name).is_file(), name
    np.testing.assert_array_equal(read_pattern(tmp_path / "full" / "best.txt"), full.pattern)
    lines = (tmp_path / "full" / "history.csv").read_text().splitlines()
    assert lines[0] == "generation,best,mean,evaluations,requests,time" and len(lines) == 1 + full.ga.state.generation + 1
    # interrupted after generation 1, then resumed: same history and best as the full run
    design((V, F), (3, 3), tmp_path / "cut", callback=lambda s: s.generation == 1, **kw)
    resumed = design((V, F), (3, 3), tmp_path / "cut", resume=True, **kw)
    assert history_without_time(resumed.ga.state) == history_without_time(full.ga.state)
    np.testing.assert_array_equal(resumed.pattern, full.pattern)
    with pytest.raises(ValueError, match="different run"):
        design((V, F), (3, 3), tmp_path / "cut", resume=True, **{**kw, "seed": 1}, lam=0.5)
    with pytest.raises(ValueError, match="size"):
        parse_size("9by9")


def test_cli_design_with_target_file(tmp_path, fitness3, capsys):
    import trimesh

    from snagstudio.cli import main

    target = tmp_path / "target.ply"
    trimesh.Trimesh(fitness3.target.vertices, fitness3.target.faces, process=False).export(target)
    out = tmp_path / "run"
    args = ["design", "--target", str(target), "--size", "3x3", "--out", str(out)]
    args += "--population 6 --generations 1 --workers 1 --top 1 --quiet".split()
    assert main(args) == 0
    assert "best fitness" in capsys.readouterr().out
    assert (out / "best.txt").is_file() and (out / "checkpoint.npz").is_file()
    # the run's design file: the best pattern with its weave and target, ready for export (with the deviation)
    from snagstudio.design_file import load_design
    from snagstudio.patterns import read_pattern

    d = load_design(out / "design.json")
    np.testing.assert_array_equal(d.theta, np.asarray(read_pattern(out / "best.txt"), bool).ravel())
    assert d.weave_spec == {"kind": "sheet", "M": 3, "N": 3} and d.target.path.resolve() == target.resolve()
    assert main(["export", str(out / "design.json"), "--out", str(tmp_path / "fab"), "--shape-formats", "npz"]) == 0
    assert (tmp_path / "fab" / "deviation.csv").is_file()
    capsys.readouterr()
    assert main(["design", "--target", str(tmp_path / "missing.ply"), "--out", str(out), "--overwrite"]) == 3
    assert "missing.ply" in capsys.readouterr().err
    assert main(args[:4] + ["3by3"] + args[5:]) == 2


def test_real_fitness_matches_shape_deviation_reference(fitness3):
    """The fitness skips the mean ribbon length (unused by eq. 3) but must give exactly the value of the
    plain path through :func:`solver.measure.deviation.shape_deviation`, also with registration options."""
    import solver
    from solver.measure.deviation import shape_deviation
    from solver.design.fitness import SnagFitness

    rng = np.random.default_rng(3)
    patterns = [KNOWN3, np.zeros((3, 3), bool)] + [rng.random((3, 3)) < 0.3 for _ in range(3)]
    reg = {"coarse_iterations": 4, "max_iterations": 5}
    loose = SnagFitness(fitness3.target, None, solver.sheet(3), lam=0.3, preset="preview", register_options=reg)
    for fit in (fitness3, loose):
        for p in patterns:
            ev = fit.evaluate(p)
            if ev.failed:
                continue
            ref = shape_deviation(ev.shape, fit.target, **fit.register_options)
            assert ev.value == float(ref.mean_squared) + 0.3 * int(np.sum(p))
            np.testing.assert_array_equal(ev.distance, ref.distance)
    # the options reach the registration: capped iterations change the measurement of some pattern
    assert any(loose(p).value != fitness3(p).value for p in patterns)


def test_ga_speed_benchmark_split_matches_fitness(fitness3):
    """benchmarks/ga_speed.py times the steps of SnagFitness.evaluate one by one; its values must be the
    fitness's own (same steps, same order), including the penalty of a pattern without substrate."""
    from benchmark_modules import load_benchmark

    mod = load_benchmark("ga_speed")
    rng = np.random.default_rng(5)
    pats = np.concatenate([KNOWN3.reshape(1, 9), np.ones((1, 9), bool), rng.random((3, 9)) < 0.4])
    s = mod.time_split(fitness3, pats)
    np.testing.assert_array_equal(s["value"], [fitness3(p).value for p in pats])
    np.testing.assert_array_equal(s["snags"], pats.sum(axis=1))
    parts = s["solve"] + s["smooth"] + s["register"] + s["fitness"]
    np.testing.assert_allclose(parts, s["total"], rtol=1e-9, atol=1e-12)
    assert (s["solve"] > 0).all() and (s["register"][:1] > 0).all()
