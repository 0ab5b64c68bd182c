"""ga.py
-----
Inverse design (paper section 5): a genetic algorithm over binary design vectors θ (one bit per cell,
1 = snag) that minimises a fitness callable, e.g. :class:`solver.design.fitness.SnagFitness` (paper eq. (4)).

The engine follows MATLAB ``ga`` with the paper's settings (population 200, at most 100 generations,
10 elites, crossover fraction 0.8, mutation probability 0.3, function tolerance 1e-6). One generation is
(MathWorks, "How the genetic algorithm works"):

1. rank scaling: the individual of rank n gets expectation ∝ 1/√n, summing to the number of parents;
2. stochastic uniform selection (``selectionstochunif``, i.e. stochastic universal sampling) of
   ``2·n_crossover + n_mutation`` parents, then a random shuffle of the parents (as ``stepGA`` does);
3. the ``elite_count`` best individuals are copied unchanged;
4. ``n_crossover = round(crossover_fraction · (population − elites))`` children by scattered crossover
   (each gene from either parent with probability 1/2);
5. the remaining children by mutation of one parent;
6. the children replace the population.

Choices where the paper is ambiguous (all are :class:`GAOptions` fields):

* **"mutation probability 0.3"** is read as the per-gene rate of MATLAB's ``{@mutationuniform, 0.3}``
  with ``PopulationType='bitstring'``, and a selected gene is *flipped* (our recollection of
  ``mutationuniform`` for bitstrings, not re-checked against MATLAB's source; a "replace by a random
  bit" reading would flip with probability 0.15 instead). So each mutation child flips each bit with
  probability 0.3 (``mutation_rate``). Mutation children are the 20 % non-crossover share.
* **Stall window**: MATLAB's default ``MaxStallGenerations = 50`` (``stall_generations``). The stop test
  is MATLAB's ``totalChange``: with ``f`` the best fitness per generation,
  ``|f[g-W] - f[g]| / (W · max(1, |f[g]|)) <= function_tolerance`` once ``g >= W``.
* **Initial population**: the all-zero vector plus 99 variants, each with a uniform random number
  ``k ∈ [1, P]`` of ones at random cells (``n_seeded = 100`` rows), topped up to the population size
  by MATLAB's bitstring creation function (each bit 0/1 with probability 1/2), as MATLAB does for a
  partial ``InitialPopulationMatrix``.

The algorithm draws every random number from one ``numpy.random.Generator`` in a fixed order and never
during evaluation, so a seeded run is reproducible bit for bit whatever evaluates the fitness (serial,
process pool, Dask). The generator state, population, scores and the cache go into a :class:`GAState`
after every generation; ``run_ga(..., resume=state)`` continues exactly as the uninterrupted run.

No wasted solves: fitness values are cached by pattern (``np.packbits(theta).tobytes()``) across
generations, so elites and repeated children are never evaluated twice.

This module does no file IO: the caller stores :meth:`GAState.to_arrays` (``snagstudio design`` writes
an ``.npz``).
"""

from __future__ import annotations

import logging
import math
import time
from typing import Any, Callable

import numpy as np

from .state import GAOptions, GAResult, GAState, pack, unpack
from .operators import initial_population, next_generation, stall_reached
from .executors import Evaluator, as_record

log = logging.getLogger(__name__)


# ----------------------------------------------------------------------------------------------
# driver
# ----------------------------------------------------------------------------------------------


def check_version(saved: str | None, current: str | None, what: str = "checkpoint") -> None:
    """ValueError unless a checkpoint's fitness values were made by the current fitness version.

    A cache filled by another solver version holds other rest shapes' fitness values: reusing them would
    mix two landscapes, so such a run is not resumed.
    """
    if current is None or saved == current:
        return
    made = f"by {saved!r}" if saved else "before fitness versions were recorded"
    raise ValueError(
        f"the {what}'s fitness values were computed {made}, this fitness is {current!r}: "
        "its cached values must not be reused; start a new run in a new folder"
    )


def store_scores(state: GAState, keys: list, records) -> None:
    """Put the fitness records of the packed patterns ``keys`` into ``state``'s cache (failures noted)."""
    for k, rec in zip(keys, records):
        v = float(rec.value)
        if not math.isfinite(v):
            raise ValueError(f"fitness returned {v} for pattern {unpack(k, state.n_genes).astype(int).tolist()}")
        state.cache[k] = v
        if rec.failed:
            state.failures[k] = str(rec.failed)
            log.warning("pattern %s could not be evaluated (%s); penalty fitness %g used", k.hex(), rec.failed, v)


def _score(population, state: GAState, evaluate) -> tuple[np.ndarray, int]:
    """Scores of a population through the cache; evaluates only unseen patterns, each once."""
    keys = [pack(row) for row in population]
    new = list(dict.fromkeys(k for k in keys if k not in state.cache))  # first-appearance order
    store_scores(state, new, evaluate(new))
    return np.array([state.cache[k] for k in keys], dtype=np.float64), len(new)


def _refine_best(population, scores, state: GAState, evaluate, rng, k) -> tuple[int, int]:
    """Batched bit-flip refinement of the best individual, in place. Returns (new solves, requests)."""
    P = state.n_genes
    i = int(np.argmin(scores))
    flips = rng.choice(P, size=min(k, P), replace=False)
    neighbours = population[i][None, :] ^ (np.arange(P)[None, :] == flips[:, None])
    ns, n_new = _score(neighbours, state, evaluate)
    j = int(np.argmin(ns))
    if ns[j] < scores[i]:
        population[i], scores[i] = neighbours[j], ns[j]
    return n_new, len(neighbours)


def _record(state: GAState, n_new: int, n_requests: int, elapsed: float) -> None:
    h = state.history
    i = int(np.argmin(state.scores))
    if state.scores[i] < state.best_score:
        state.best_score = float(state.scores[i])
        state.best_theta = state.population[i].copy()
    h["generation"].append(state.generation)
    h["best"].append(float(state.scores.min()))
    h["mean"].append(float(state.scores.mean()))
    h["evaluations"].append((h["evaluations"][-1] if h["evaluations"] else 0) + n_new)
    h["requests"].append((h["requests"][-1] if h["requests"] else 0) + n_requests)
    h["time"].append((h["time"][-1] if h["time"] else 0.0) + elapsed)


def run_ga(
    fitness: Callable[[np.ndarray], Any],
    n_genes: int,
    options: GAOptions | None = None,
    *,
    executor: Any = "process",
    n_workers: int | None = None,
    mp_context: str | None = None,
    resume: GAState | None = None,
    initial: np.ndarray | None = None,
    callback: Callable[[GAState], Any] | None = None,
    should_stop: Callable[[], bool] | None = None,
    max_solves: int | None = None,
    time_limit: float | None = None,
    stop_below: float | None = None,
) -> GAResult:
    """Minimise ``fitness`` over binary design vectors with the MATLAB-style GA.

    Parameters
    ----------
    fitness : callable (P,) bool -> float or FitnessRecord
        Must be picklable for the process pool and Dask back ends, deterministic, and return a
        finite value (unsolvable patterns return a penalty inside a :class:`FitnessRecord`). If it
        has a ``prepare()`` method, that runs once per worker before its first evaluation (build
        distance trees there, not in ``__init__``, so they are never pickled).
    n_genes : int
        Length P of the design vector (number of cells).
    options : GAOptions, optional
        Paper defaults when omitted. Ignored on resume (the checkpoint's options are used) except
        that ``max_generations`` may be raised with ``options.max_generations``.
    executor : "process" | "serial" | dask.distributed.Client
        ``"process"`` (default) uses a process pool on all local cores (``n_workers``);
        a Dask ``Client`` evaluates on its cluster.
    n_workers : int, optional
        Process-pool size (default ``os.cpu_count()``).
    mp_context : str, optional
        ``multiprocessing`` start method for the pool; default "forkserver" (see :func:`pool_context`:
        forking a process that runs threads is unsafe).
    resume : GAState, optional
        A checkpoint from ``callback``; the run continues bit for bit as the uninterrupted one.
    initial : (k, P) bool, optional
        Replace the paper's seeded rows by these (k <= population); topped up with random bits.
    callback : callable GAState -> bool or None, optional
        Called after every generation (including generation 0) with the live state; store
        ``state.to_arrays()`` to checkpoint. Returning True stops the run.
    should_stop : callable () -> bool, optional
        Polled after every generation (e.g. ``threading.Event().is_set``); True stops the run.
    max_solves : int, optional
        Budget of solves (cache hits are free), over the whole run including before a resume. A
        generation that would need more is not started (its draws are not kept, so a resume with a
        larger budget continues exactly); generation 0 must fit.
    time_limit : float, optional
        Seconds of search (the history's cumulative time); checked before each generation.
    stop_below : float, optional
        Stop once the best fitness is at most this.

    Returns
    -------
    GAResult
    """
    if isinstance(n_genes, bool) or not isinstance(n_genes, (int, np.integer)) or n_genes < 1:
        raise ValueError(f"n_genes must be a positive integer, got {n_genes!r}")
    n_genes = int(n_genes)
    if not callable(fitness):
        raise ValueError(f"fitness must be callable, got {type(fitness).__name__}")
    version = getattr(fitness, "version", None)
    version = None if version is None else str(version)

    if resume is not None:
        if resume.n_genes != n_genes:
            raise ValueError(f"checkpoint is for {resume.n_genes} cells, this run has {n_genes}")
        check_version(resume.fitness_version, version)
        state = resume
        if state.done in _RESUMABLE:
            state.done = None  # a stop request or a used-up budget is not an end of the run
        if options is not None and options.max_generations != state.options.max_generations:
            state.options = state.options.replace(max_generations=options.max_generations)
            if state.done and state.done.startswith("maximum number of generations"):
                state.done = None
        options = state.options
        rng = np.random.default_rng()
        rng.bit_generator.state = state.rng_state
    else:
        options = options or GAOptions()
        seed = options.seed if options.seed is not None else int(np.random.SeedSequence().entropy % (2**63))
        options = options.replace(seed=seed)
        rng = np.random.default_rng(seed)
        state = None
        if max_solves is not None and max_solves < options.population_size:
            raise ValueError(f"max_solves ({max_solves}) is smaller than the GA's first generation ({options.population_size} patterns)")

    with Evaluator(fitness, n_genes, executor, n_workers, mp_context) as evaluate:
        if state is None:
            t0 = time.perf_counter()
            pop = initial_population(n_genes, options, rng)
            if initial is not None:
                ini = np.asarray(initial, dtype=bool)
                if ini.ndim != 2 or ini.shape[1] != n_genes or len(ini) > options.population_size:
                    raise ValueError(f"initial population must be (k <= {options.population_size}, {n_genes}), got {ini.shape}")
                pop[: len(ini)] = ini
            state = GAState(
                options=options,
                n_genes=n_genes,
                generation=0,
                population=pop,
                scores=np.zeros(len(pop)),
                rng_state={},
                history={k: [] for k in ("generation", "best", "mean", "evaluations", "requests", "time")},
                cache={},
                failures={},
                best_theta=pop[0].copy(),
                best_score=math.inf,
                fitness_version=version,
            )
            state.scores, n_new = _score(pop, state, evaluate)
            n_req = len(pop)
            if options.local_search:
                a, b = _refine_best(state.population, state.scores, state, evaluate, rng, options.local_search)
                n_new, n_req = n_new + a, n_req + b
            state.rng_state = rng.bit_generator.state
            _record(state, n_new, n_req, time.perf_counter() - t0)
            if callback is not None and callback(state) is True:
                state.done = "stopped by callback"

        while state.done is None:
            if state.generation >= options.max_generations:
                state.done = "maximum number of generations reached"
                break
            if stall_reached(state.history["best"], options.stall_generations, options.function_tolerance):
                state.done = "average change in the fitness value less than function_tolerance"
                break
            if stop_below is not None and state.best_score <= stop_below:
                state.done = "fitness reached stop_below"
                break
            if time_limit is not None and state.history["time"][-1] >= time_limit:
                state.done = "time limit reached"
                break
            if should_stop is not None and should_stop():
                state.done = "stopped"
                break
            t0 = time.perf_counter()
            pop = next_generation(state.population, state.scores, options, rng)
            if max_solves is not None:
                unseen = len({k for k in map(pack, pop) if k not in state.cache})
                unseen += options.local_search  # at most this many more for the refinement
                if state.history["evaluations"][-1] + unseen > max_solves:
                    rng.bit_generator.state = state.rng_state  # undrawn: a resume goes on from here
                    state.done = "solve budget reached"
                    break
            scores, n_new = _score(pop, state, evaluate)
            n_req = len(pop)
            if options.local_search:
                a, b = _refine_best(pop, scores, state, evaluate, rng, options.local_search)
                n_new, n_req = n_new + a, n_req + b
            state.population, state.scores = pop, scores
            state.generation += 1
            state.rng_state = rng.bit_generator.state
            _record(state, n_new, n_req, time.perf_counter() - t0)
            if callback is not None and callback(state) is True:
                state.done = "stopped by callback"

    return GAResult.of(state)


#: reasons of an end that a resume continues from (a stop request or a budget, not convergence)
_RESUMABLE = ("stopped", "stopped by callback", "solve budget reached", "time limit reached", "fitness reached stop_below")


def brute_force(fitness: Callable[[np.ndarray], Any], n_genes: int) -> tuple[np.ndarray, np.ndarray]:
    """Exhaustive oracle: the fitness of all ``2**n_genes`` design vectors (n_genes <= 20).

    Returns
    -------
    thetas : (2**P, P) bool
        Row i is the binary expansion of i (gene 0 = most significant bit).
    values : (2**P,) float
    """
    if n_genes > 20:
        raise ValueError(f"brute force over {n_genes} cells is 2**{n_genes} evaluations; at most 20 allowed")
    idx = np.arange(2**n_genes)
    thetas = ((idx[:, None] >> np.arange(n_genes - 1, -1, -1)[None, :]) & 1).astype(bool)
    values = np.array([as_record(fitness(t)).value for t in thetas], dtype=np.float64)
    return thetas, values
