"""inverse.py
-------------
Inverse design (paper section 5): a genetic algorithm over binary design vectors θ (one bit per cell,
1 = snag) that minimises a fitness callable, e.g. :class:`solver.fitness.SnagFitness` (paper eq. (4)).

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

import json
import logging
import math
import os
import time
from dataclasses import asdict, dataclass, field, replace
from typing import Any, Callable, Sequence

import numpy as np

log = logging.getLogger(__name__)

__all__ = [
    "GAOptions",
    "paper_proportions",
    "GAState",
    "GAResult",
    "FitnessRecord",
    "run_ga",
    "pool_context",
    "brute_force",
    "initial_population",
    "rank_expectation",
    "select_stochastic_uniform",
    "crossover_scattered",
    "mutate_flip",
    "next_generation",
    "stall_reached",
    "pack",
    "unpack",
]


# ----------------------------------------------------------------------------------------------
# options, records, state
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class GAOptions:
    """Genetic-algorithm settings; the defaults are the paper's (section 5).

    Attributes
    ----------
    population_size : int
        Individuals per generation (paper: 200).
    max_generations : int
        Generations after the initial one (paper: 100; MATLAB ``MaxGenerations``).
    elite_count : int or None
        Best individuals copied unchanged into the next generation (paper: 10 = 5 %). ``None``
        (the default) derives it from the population size: ``max(1, ceil(0.05 · S))``, the paper's
        5 % (10 for S = 200). See :func:`paper_proportions`.
    crossover_fraction : float
        Share of the non-elite children made by crossover (paper: 0.8 → 152 of 190).
    mutation_rate : float
        Per-gene flip probability of a mutation child (paper: "probability of mutation 0.3").
    function_tolerance : float
        Relative-change stop tolerance (paper: 1e-6; MATLAB ``FunctionTolerance``).
    stall_generations : int
        Window W of the stall test (MATLAB default ``MaxStallGenerations = 50``; not in the paper).
    n_seeded : int or None
        Rows of the paper's seeded initial population (all-zero + ``n_seeded - 1`` variants); the
        rest of the first population is uniform random bits. ``None`` (the default) derives it
        from the population size: ``max(1, S // 2)``, the paper's share (100 of 200).

    Notes
    -----
    **Derived fields.** ``elite_count`` and ``n_seeded`` left at ``None`` are resolved in
    ``__post_init__`` from ``population_size`` by the rule above, and stay *derived*:
    :meth:`replace` with a new ``population_size`` derives them again (``GAOptions().replace(
    population_size=20)`` has 1 elite and 10 seeded rows, the same as ``GAOptions(population_size=20)``).
    A value given explicitly is kept as given; if it does not fit the population (``n_seeded >
    population_size``, ``elite_count >= population_size``) a ValueError names both values. The
    paper's options, ``GAOptions()``, resolve to exactly 10 elites and 100 seeded rows.
    seed : int or None
        Seed of the random generator; ``None`` draws one from the OS (then recorded in the state).
    local_search : int
        Beyond the paper (0 = off, the paper's GA): after scoring each generation, evaluate this many
        random single-cell flips of the best individual and let the best improving one replace it
        (a batched bit-flip refinement of the elite; Lamarckian).
    """

    population_size: int = 200
    max_generations: int = 100
    elite_count: int | None = None
    crossover_fraction: float = 0.8
    mutation_rate: float = 0.3
    function_tolerance: float = 1e-6
    stall_generations: int = 50
    n_seeded: int | None = None
    seed: int | None = 0
    local_search: int = 0
    # names of the fields derived from population_size (not compared: only the values matter)
    _derived: frozenset = field(default=frozenset(), init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        def _int(name, lo):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < lo:
                raise ValueError(f"GA option {name} must be an integer >= {lo}, got {v!r}")

        _int("population_size", 2)
        derived = paper_proportions(int(self.population_size))
        auto = frozenset(k for k in derived if getattr(self, k) is None)
        for k in auto:
            object.__setattr__(self, k, derived[k])
        object.__setattr__(self, "_derived", auto)
        _int("max_generations", 0)
        _int("elite_count", 0)
        _int("stall_generations", 1)
        _int("n_seeded", 0)
        _int("local_search", 0)
        if self.elite_count >= self.population_size:
            raise ValueError(
                f"GA option elite_count ({self.elite_count}) must be smaller than population_size ({self.population_size}); "
                f"leave elite_count unset to get the paper's 5 % ({paper_proportions(self.population_size)['elite_count']})"
            )
        if self.n_seeded > self.population_size:
            raise ValueError(
                f"GA option n_seeded ({self.n_seeded}) exceeds population_size ({self.population_size}); "
                f"leave n_seeded unset to get the paper's half ({paper_proportions(self.population_size)['n_seeded']})"
            )
        for name in ("crossover_fraction", "mutation_rate"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and 0.0 <= v <= 1.0):
                raise ValueError(f"GA option {name} must be in [0, 1], got {v!r}")
        if not (isinstance(self.function_tolerance, (int, float)) and self.function_tolerance >= 0):
            raise ValueError(f"GA option function_tolerance must be >= 0, got {self.function_tolerance!r}")
        if self.seed is not None and (isinstance(self.seed, bool) or not isinstance(self.seed, (int, np.integer))):
            raise ValueError(f"GA option seed must be an integer or None, got {self.seed!r}")

    @property
    def n_crossover(self) -> int:
        """Crossover children per generation (MATLAB: ``round(fraction · (pop − elites))``)."""
        return int(round(self.crossover_fraction * (self.population_size - self.elite_count)))

    @property
    def n_mutation(self) -> int:
        """Mutation children per generation."""
        return self.population_size - self.elite_count - self.n_crossover

    @property
    def n_parents(self) -> int:
        """Parents selected per generation: two per crossover child, one per mutation child."""
        return 2 * self.n_crossover + self.n_mutation

    def replace(self, **changes) -> "GAOptions":
        """A copy with ``changes``; fields derived from the population size are derived again."""
        for k in self._derived:
            changes.setdefault(k, None)
        return replace(self, **changes)

    def to_dict(self) -> dict:
        """Plain values of every option (derived ones resolved), JSON-ready."""
        d = asdict(self)
        d.pop("_derived", None)
        return d


def paper_proportions(population_size: int) -> dict[str, int]:
    """The paper's elite and seeded-row counts scaled to another population size.

    The paper has 10 elites ("5 % of the population size") and 100 seeded rows (the all-zero
    vector and its 99 variants) in a population of 200. For a population S this gives
    ``elite_count = max(1, ceil(0.05 · S))`` and ``n_seeded = max(1, S // 2)``; for S = 200
    exactly the paper's 10 and 100.

    Returns
    -------
    dict
        ``{"elite_count": int, "n_seeded": int}``.
    """
    S = int(population_size)
    # ceil(S / 20) in integers: float 0.05 * S is not exact for every S
    return {"elite_count": max(1, -(-S // 20)), "n_seeded": max(1, S // 2)}


@dataclass(frozen=True)
class FitnessRecord:
    """What a fitness callable may return instead of a bare float.

    Attributes
    ----------
    value : float
        The fitness (smaller is better).
    failed : str or None
        Why the pattern could not be evaluated (e.g. the solver did not converge); ``value`` then
        holds the fitness's documented penalty. The GA logs it and keeps going.
    points : (V, 3) float or None
        The rest shape's lattice points as registered on the target, mm (NaN where a lattice point has no
        substrate node), if the fitness gives them: the descent's linearised step
        (:mod:`solver.search`) predicts flips from them. The GA ignores them.
    """

    value: float
    failed: str | None = None
    points: np.ndarray | None = None


def pack(theta: np.ndarray) -> bytes:
    """Cache key of a design vector: ``np.packbits`` bytes. theta : (P,) bool."""
    return np.packbits(np.asarray(theta, dtype=bool)).tobytes()


def unpack(key: bytes, n_genes: int) -> np.ndarray:
    """Inverse of :func:`pack`; returns (n_genes,) bool."""
    return np.unpackbits(np.frombuffer(key, dtype=np.uint8), count=n_genes).astype(bool)


@dataclass
class GAState:
    """Everything needed to continue a run exactly: a checkpoint.

    Attributes
    ----------
    options : GAOptions
    n_genes : int
        Length P of the design vector.
    generation : int
        Generation of ``population`` (0 = initial population).
    population : (S, P) bool
        Current population, S = ``options.population_size``.
    scores : (S,) float
        Fitness of each individual.
    rng_state : dict
        ``numpy`` bit-generator state after this generation's draws.
    history : dict of lists
        Per generation: ``generation``, ``best``, ``mean``, ``evaluations`` (cumulative fitness
        evaluations, i.e. solves), ``requests`` (cumulative look-ups), ``time`` (cumulative s).
    cache : dict bytes -> float
        Fitness by packed pattern.
    failures : dict bytes -> str
        Patterns that could not be evaluated, with the reason.
    best_theta : (P,) bool
    best_score : float
    done : str or None
        Why the run stopped (``None`` while it can continue).
    fitness_version : str or None
        What computed the cached values (the fitness's ``version``: the solver's rest-shape rule); a
        resume with another version is refused, so no cached value of another solver is reused.
    """

    options: GAOptions
    n_genes: int
    generation: int
    population: np.ndarray
    scores: np.ndarray
    rng_state: dict
    history: dict
    cache: dict
    failures: dict
    best_theta: np.ndarray
    best_score: float
    done: str | None = None
    fitness_version: str | None = None

    def to_arrays(self) -> dict[str, np.ndarray]:
        """Serialise to plain numpy arrays (for ``np.savez``; no pickles needed to load).

        Returns
        -------
        dict of str -> ndarray
            ``meta`` (0-d str, JSON), ``population`` (S, P) bool, ``scores`` (S,) float,
            ``cache_keys`` (K, B) uint8, ``cache_values`` (K,) float, ``failure_keys`` (F, B) uint8,
            ``failure_messages`` (F,) str, ``best_theta`` (P,) bool.
        """
        nbytes = (self.n_genes + 7) // 8
        keys = list(self.cache)
        fkeys = list(self.failures)
        meta = {
            "format": "snagstudio-ga-state/1",
            "options": self.options.to_dict(),
            "n_genes": self.n_genes,
            "generation": self.generation,
            "rng_state": self.rng_state,
            "history": self.history,
            "best_score": self.best_score,
            "done": self.done,
            "fitness_version": self.fitness_version,
        }
        return {
            "meta": np.array(json.dumps(meta)),
            "population": np.asarray(self.population, dtype=bool),
            "scores": np.asarray(self.scores, dtype=np.float64),
            "cache_keys": np.frombuffer(b"".join(keys), dtype=np.uint8).reshape(len(keys), nbytes),
            "cache_values": np.array([self.cache[k] for k in keys], dtype=np.float64),
            "failure_keys": np.frombuffer(b"".join(fkeys), dtype=np.uint8).reshape(len(fkeys), nbytes),
            "failure_messages": np.array([self.failures[k] for k in fkeys], dtype=str),
            "best_theta": np.asarray(self.best_theta, dtype=bool),
        }

    @classmethod
    def from_arrays(cls, arrays) -> "GAState":
        """Inverse of :meth:`to_arrays`; ``arrays`` is a mapping such as an ``np.load`` result."""
        try:
            meta = json.loads(str(arrays["meta"][()]))
        except (KeyError, ValueError, TypeError) as exc:
            raise ValueError(f"not a GA checkpoint (bad or missing 'meta'): {exc}") from exc
        if meta.get("format") != "snagstudio-ga-state/1":
            raise ValueError(f"not a GA checkpoint: format {meta.get('format')!r}")
        options = GAOptions(**meta["options"])
        ck = np.asarray(arrays["cache_keys"], dtype=np.uint8)
        fk = np.asarray(arrays["failure_keys"], dtype=np.uint8)
        fm = np.asarray(arrays["failure_messages"])
        cache = {bytes(k): float(v) for k, v in zip(ck, np.asarray(arrays["cache_values"], dtype=np.float64))}
        failures = {bytes(k): str(m) for k, m in zip(fk, fm)}
        population = np.asarray(arrays["population"], dtype=bool)
        n_genes = int(meta["n_genes"])
        if population.shape != (options.population_size, n_genes):
            raise ValueError(
                f"GA checkpoint population has shape {population.shape}, expected "
                f"({options.population_size}, {n_genes})"
            )
        return cls(
            options=options,
            n_genes=n_genes,
            generation=int(meta["generation"]),
            population=population,
            scores=np.asarray(arrays["scores"], dtype=np.float64),
            rng_state=meta["rng_state"],
            history={k: list(v) for k, v in meta["history"].items()},
            cache=cache,
            failures=failures,
            best_theta=np.asarray(arrays["best_theta"], dtype=bool),
            best_score=float(meta["best_score"]),
            done=meta["done"],
            fitness_version=meta.get("fitness_version"),
        )


@dataclass
class GAResult:
    """Outcome of :func:`run_ga`.

    Attributes
    ----------
    best_theta : (P,) bool
        Best design vector found.
    best_score : float
    state : GAState
        Final state (can be resumed with larger ``max_generations``).
    reason : str
        Why the run stopped.
    n_evaluations : int
        Fitness evaluations (solves) made, over the whole run including before a resume.
    n_requests : int
        Fitness look-ups (population members scored); ``1 - n_evaluations / n_requests`` is the
        cache hit rate.
    """

    best_theta: np.ndarray
    best_score: float
    state: GAState
    reason: str
    n_evaluations: int
    n_requests: int

    @property
    def cache_hit_rate(self) -> float:
        return 1.0 - self.n_evaluations / self.n_requests if self.n_requests else 0.0

    def top(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        """The k best distinct patterns ever evaluated: ((k, P) bool, (k,) float), best first."""
        keys = list(self.state.cache)
        vals = np.array([self.state.cache[c] for c in keys], dtype=np.float64)
        order = np.argsort(vals, kind="stable")[:k]
        thetas = np.array([unpack(keys[i], self.state.n_genes) for i in order], dtype=bool).reshape(-1, self.state.n_genes)
        return thetas, vals[order]


# ----------------------------------------------------------------------------------------------
# operators (fast batched versions, each with its slow obvious reference)
# ----------------------------------------------------------------------------------------------


def initial_population(n_genes: int, options: GAOptions, rng: np.random.Generator) -> np.ndarray:
    """The paper's initial population, topped up MATLAB-style.

    Row 0 is all zero; rows 1 .. n_seeded-1 each get ``k ~ U{1..P}`` ones at distinct random cells;
    the remaining rows are uniform random bits (MATLAB's bitstring creation function).

    Returns
    -------
    (S, P) bool
    """
    S, P = options.population_size, n_genes
    pop = np.zeros((S, P), dtype=bool)
    n_var = max(options.n_seeded - 1, 0)
    if n_var:
        k = rng.integers(1, P + 1, size=n_var)
        # a random permutation per row; its first k entries are the ones
        ranks = np.argsort(rng.random((n_var, P)), axis=1)
        pop[1 : 1 + n_var] = ranks < k[:, None]
    first_random = options.n_seeded  # n_seeded = 0: no all-zero row either
    pop[first_random:] = rng.random((S - first_random, P)) < 0.5
    return pop


def rank_expectation(scores: np.ndarray, n_parents: int) -> np.ndarray:
    """MATLAB ``fitscalingrank``: expectation ∝ 1/√rank, summing to ``n_parents``.

    Parameters
    ----------
    scores : (S,) float
        Raw fitness (smaller is better). Ties are ranked in index order (stable sort).
    n_parents : int

    Returns
    -------
    (S,) float
    """
    scores = np.asarray(scores, dtype=np.float64)
    order = np.argsort(scores, kind="stable")
    expectation = np.zeros(len(scores))
    expectation[order] = 1.0 / np.sqrt(np.arange(1, len(scores) + 1))
    return n_parents * expectation / expectation.sum()


def _rank_expectation_reference(scores, n_parents):
    """Slow reference for :func:`rank_expectation` (explicit rank counting)."""
    scores = list(map(float, scores))
    S = len(scores)
    raw = []
    for i in range(S):
        # rank = 1 + number of strictly better + number of equal ones before i
        rank = 1 + sum(1 for j in range(S) if scores[j] < scores[i] or (scores[j] == scores[i] and j < i))
        raw.append(1.0 / math.sqrt(rank))
    total = sum(raw)
    return np.array([n_parents * r / total for r in raw])


def select_stochastic_uniform(expectation: np.ndarray, n_parents: int, rng: np.random.Generator) -> np.ndarray:
    """MATLAB ``selectionstochunif`` (stochastic universal sampling).

    Lays the individuals on a line, each section as long as its expectation, and steps along it in
    equal steps of ``1/n_parents`` from a uniform random start below one step.

    Parameters
    ----------
    expectation : (S,) float
    n_parents : int
    rng : numpy.random.Generator
        One uniform number is drawn.

    Returns
    -------
    (n_parents,) int
        Indices of the selected parents, in line order.
    """
    start = rng.random()
    return _sus_positions(expectation, n_parents, start)


def _sus_positions(expectation, n_parents, start):
    wheel = np.cumsum(expectation) / np.sum(expectation)
    step = 1.0 / n_parents
    positions = start * step + step * np.arange(n_parents)
    # first section whose right end lies beyond the position (MATLAB: position < wheel(j))
    idx = np.searchsorted(wheel, positions, side="right")
    return np.minimum(idx, len(wheel) - 1)


def _select_stochastic_uniform_reference(expectation, n_parents, start):
    """Slow reference: MATLAB's double loop, given the start draw."""
    wheel = np.cumsum(expectation) / np.sum(expectation)
    step = 1.0 / n_parents
    position = start * step
    lowest = 0
    parents = []
    for _ in range(n_parents):
        for j in range(lowest, len(wheel)):
            if position < wheel[j] or j == len(wheel) - 1:
                parents.append(j)
                lowest = j
                break
        position += step
    return np.array(parents, dtype=np.int64)


def crossover_scattered(first: np.ndarray, second: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """MATLAB ``crossoverscattered``: each gene from the first parent where a coin says so.

    Parameters
    ----------
    first, second : (C, P) bool
        Parent pairs.
    rng : numpy.random.Generator
        Draws a (C, P) uniform array.

    Returns
    -------
    (C, P) bool
    """
    take_first = rng.random(first.shape) < 0.5
    return np.where(take_first, first, second)


def _crossover_scattered_reference(first, second, coins):
    """Slow reference given the (C, P) coin array."""
    child = np.zeros(first.shape, dtype=bool)
    for c in range(first.shape[0]):
        for g in range(first.shape[1]):
            child[c, g] = first[c, g] if coins[c, g] < 0.5 else second[c, g]
    return child


def mutate_flip(parents: np.ndarray, rate: float, rng: np.random.Generator) -> np.ndarray:
    """Bitstring ``mutationuniform``: flip each gene with probability ``rate``.

    Parameters
    ----------
    parents : (C, P) bool
    rate : float
    rng : numpy.random.Generator
        Draws a (C, P) uniform array.

    Returns
    -------
    (C, P) bool
    """
    return parents ^ (rng.random(parents.shape) < rate)


def next_generation(population: np.ndarray, scores: np.ndarray, options: GAOptions, rng: np.random.Generator) -> np.ndarray:
    """One MATLAB ``stepGA``: elites, crossover children, mutation children (in that row order).

    Parameters
    ----------
    population : (S, P) bool
    scores : (S,) float
    options : GAOptions
    rng : numpy.random.Generator

    Returns
    -------
    (S, P) bool
        The next population; rows 0 .. E-1 are the elites, best first.
    """
    E, C = options.elite_count, options.n_crossover
    n_parents = options.n_parents
    expectation = rank_expectation(scores, n_parents)
    parents = select_stochastic_uniform(expectation, n_parents, rng)
    # stepGA shuffles: the selection is in line order, which would pair neighbours of similar rank
    parents = parents[rng.permutation(n_parents)]
    elites = population[np.argsort(scores, kind="stable")[:E]]
    pairs = parents[: 2 * C].reshape(C, 2)
    xover = crossover_scattered(population[pairs[:, 0]], population[pairs[:, 1]], rng)
    mutants = mutate_flip(population[parents[2 * C :]], options.mutation_rate, rng)
    return np.concatenate([elites, xover, mutants], axis=0)


def stall_reached(best: Sequence[float], window: int, tolerance: float) -> bool:
    """MATLAB's ``totalChange`` stall test on the per-generation best fitness.

    ``|best[-1-W] - best[-1]| / (W · max(1, |best[-1]|)) <= tolerance`` (False while fewer than W+1
    values exist). Note the ``max(1, ·)``: below 1 the test is on absolute change per generation.
    """
    if len(best) <= window:
        return False
    old, new = float(best[-1 - window]), float(best[-1])
    return abs(old - new) / (window * max(1.0, abs(new))) <= tolerance


# ----------------------------------------------------------------------------------------------
# evaluation back ends
# ----------------------------------------------------------------------------------------------


def _as_record(out) -> FitnessRecord:
    if isinstance(out, FitnessRecord):
        return out
    return FitnessRecord(float(out))


def _prepare(fitness) -> None:
    """Build per-process acceleration structures once (fitness.prepare, if it has one)."""
    if not getattr(fitness, "_inverse_prepared", False):
        prep = getattr(fitness, "prepare", None)
        if callable(prep):
            prep()
        try:
            fitness._inverse_prepared = True
        except AttributeError:  # e.g. a plain function with __slots__-like restrictions
            pass


_WORKER_FITNESS = None  # the fitness of this pool worker, set once by the initializer

#: Start method of the local process pool. Not "fork": forking a parent that runs threads (the app's
#: server, a Dask client, BLAS pools) can copy a lock held by another thread into the child and hang it.
#: "forkserver" forks workers from a small clean server process; with the solver preloaded there, a
#: worker starts in milliseconds instead of re-importing numpy/scipy as "spawn" does.
DEFAULT_START_METHOD = "forkserver"
#: modules the fork server imports once, so that every worker forked from it has them ready
FORKSERVER_PRELOAD = ("numpy", "scipy.sparse", "scipy.spatial", "solver.fitness", "solver.morph")


def pool_context(method: str | None = None):
    """The ``multiprocessing`` context of the GA's process pool.

    Parameters
    ----------
    method : str, optional
        "forkserver" (default, :data:`DEFAULT_START_METHOD`), "spawn" or "fork". Where the platform
        has no fork server (Windows) the default falls back to "spawn".

    Returns
    -------
    multiprocessing.context.BaseContext
    """
    import multiprocessing

    available = multiprocessing.get_all_start_methods()
    if method is None:
        method = DEFAULT_START_METHOD if DEFAULT_START_METHOD in available else "spawn"
    if method not in available:
        raise ValueError(f"process start method {method!r} is not available here (choose from {available})")
    ctx = multiprocessing.get_context(method)
    if method == "forkserver":
        # only takes effect before the fork server first starts; later calls are harmless
        ctx.set_forkserver_preload(list(FORKSERVER_PRELOAD))
    return ctx


def _one_thread_per_worker() -> None:
    # the workers already fill the cores: a second factorization thread in each would only contend
    from . import backend

    backend.set_default_threads(1)


def _exit_with_parent(parent_pid: int) -> None:
    """End this worker when the process that owns the pool is gone (also after ``kill -9`` of it,
    when no shutdown runs): a daemon thread waits on the parent's pidfd (Linux) or polls its pid."""
    import threading

    def wait_pidfd(fd):
        import select

        select.select([fd], [], [])
        os._exit(1)

    def poll():
        while True:
            time.sleep(1.0)
            try:
                os.kill(parent_pid, 0)
            except ProcessLookupError:
                os._exit(1)
            except PermissionError:  # alive, owned by someone else (cannot be our parent): keep going
                pass

    try:
        fd = os.pidfd_open(parent_pid)
        target, args = wait_pidfd, (fd,)
    except (AttributeError, OSError):  # no pidfd (not Linux >= 5.3)
        target, args = poll, ()
    threading.Thread(target=target, args=args, daemon=True, name="exit-with-parent").start()


def _pool_init(fitness, parent_pid: int | None = None) -> None:
    global _WORKER_FITNESS
    import signal

    # Ctrl-C reaches the whole process group: the pool's owner decides, a worker must not die mid-task
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    if parent_pid is not None:
        _exit_with_parent(parent_pid)
    _WORKER_FITNESS = fitness
    _one_thread_per_worker()
    _prepare(fitness)


def _pool_eval(key: bytes, n_genes: int) -> FitnessRecord:
    return _as_record(_WORKER_FITNESS(unpack(key, n_genes)))


def _dask_eval(key: bytes, n_genes: int, fitness) -> FitnessRecord:
    # ``fitness`` is the scattered object kept in the worker's memory: prepared once per worker
    _one_thread_per_worker()
    _prepare(fitness)
    return _as_record(fitness(unpack(key, n_genes)))


def _terminate_pool(pool) -> None:
    """Terminate the worker processes of a ``ProcessPoolExecutor`` and wait for them (2 s each at most).

    ``shutdown(cancel_futures=True)`` cancels only the tasks not yet started; a worker in the middle
    of a solve would run on (and keep the fork server and resource tracker alive) after its owner
    has stopped.
    """
    procs = list((getattr(pool, "_processes", None) or {}).values())
    for p in procs:
        try:
            p.terminate()
        except (OSError, ValueError, AttributeError):  # already gone or closed
            pass
    for p in procs:
        try:
            p.join(2.0)
            if p.is_alive():
                p.kill()
                p.join(2.0)
        except (OSError, ValueError, AttributeError, AssertionError):
            pass


class _Evaluator:
    """Maps packed patterns to fitness records on the chosen back end (context manager)."""

    def __init__(self, fitness, n_genes, executor, n_workers, mp_context):
        self.fitness, self.n_genes = fitness, n_genes
        self.executor, self.n_workers, self.mp_context = executor, n_workers, mp_context
        self._pool = None
        self._client = None
        self._remote = None

    def __enter__(self):
        ex = self.executor
        if ex == "serial":
            _prepare(self.fitness)
        elif ex == "process":
            from concurrent.futures import ProcessPoolExecutor

            n = self.n_workers or os.cpu_count() or 1
            ctx = pool_context(self.mp_context)
            # the fitness (with its target) goes to each worker once, via the initializer
            self._pool = ProcessPoolExecutor(max_workers=n, mp_context=ctx, initializer=_pool_init,
                                             initargs=(self.fitness, os.getpid()))
            self.n_workers = n
        elif hasattr(ex, "scatter") and hasattr(ex, "map") and hasattr(ex, "gather"):
            self._client = ex
            # broadcast once; every task then refers to the copy already in worker memory
            self._remote = ex.scatter(self.fitness, broadcast=True, hash=False)
        else:
            raise ValueError(f"executor must be 'serial', 'process' or a dask.distributed.Client, got {ex!r}")
        return self

    def __exit__(self, exc_type, exc, tb):
        if self._pool is not None:
            if exc_type is not None:
                # on Ctrl-C, SIGTERM or an error do not wait for the workers' current solves: end them
                # (the pool then fails the waiting futures with BrokenProcessPool; nobody waits on them)
                _terminate_pool(self._pool)
            self._pool.shutdown(wait=True)
        if self._client is not None and self._remote is not None:
            try:
                self._client.cancel(self._remote)
            except Exception:  # cluster may already be gone; nothing to release then
                pass
        return False

    def __call__(self, keys: list[bytes]) -> list[FitnessRecord]:
        if not keys:
            return []
        n = self.n_genes
        if self._pool is not None:
            # one task per pattern: a solve costs far more than the hand-off, and an interrupt
            # then waits for at most one solve per worker
            # submit, not map: map cancels its futures when interrupted, and the pool's manager thread
            # then fails on them (InvalidStateError) while the workers are ended in __exit__
            futures = [self._pool.submit(_pool_eval, k, n) for k in keys]
            return [f.result() for f in futures]
        if self._client is not None:
            futs = self._client.map(_dask_eval, keys, [n] * len(keys), fitness=self._remote, pure=False)
            return self._client.gather(futs)
        return [_as_record(self.fitness(unpack(k, n))) for k in keys]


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
    raise ValueError(f"the {what}'s fitness values were computed {made}, this fitness is {current!r}: "
                     "its cached values must not be reused; start a new run in a new folder")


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
            raise ValueError(f"max_solves ({max_solves}) is smaller than the GA's first generation "
                             f"({options.population_size} patterns)")

    with _Evaluator(fitness, n_genes, executor, n_workers, mp_context) as evaluate:
        if state is None:
            t0 = time.perf_counter()
            pop = initial_population(n_genes, options, rng)
            if initial is not None:
                ini = np.asarray(initial, dtype=bool)
                if ini.ndim != 2 or ini.shape[1] != n_genes or len(ini) > options.population_size:
                    raise ValueError(
                        f"initial population must be (k <= {options.population_size}, {n_genes}), got {ini.shape}"
                    )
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

    h = state.history
    return GAResult(
        best_theta=state.best_theta.copy(),
        best_score=state.best_score,
        state=state,
        reason=state.done,
        n_evaluations=h["evaluations"][-1],
        n_requests=h["requests"][-1],
    )


#: reasons of an end that a resume continues from (a stop request or a budget, not convergence)
_RESUMABLE = ("stopped", "stopped by callback", "solve budget reached", "time limit reached",
              "fitness reached stop_below")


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
    values = np.array([_as_record(fitness(t)).value for t in thetas], dtype=np.float64)
    return thetas, values
