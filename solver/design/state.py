"""state.py
--------
What a genetic search is given and what it keeps: :class:`GAOptions` (the paper's MATLAB ``ga`` settings and
the choices where the paper is ambiguous, see :mod:`solver.design.ga`), :class:`FitnessRecord` (one evaluation),
:class:`GAState` (population, scores, the random generator's state and the cache of evaluated patterns, saved
after every generation so a run resumes bit for bit) and :class:`GAResult`. Patterns are keyed by
:func:`pack` (``np.packbits(theta).tobytes()``).
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field, replace

import numpy as np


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
        (:mod:`solver.design.search`) predicts flips from them. The GA ignores them.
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
            raise ValueError(f"GA checkpoint population has shape {population.shape}, expected ({options.population_size}, {n_genes})")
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

    @classmethod
    def of(cls, state) -> "GAResult":
        """The result a finished run's ``state`` (a GAState or SearchState) holds: its best pattern, why it
        stopped and its cumulative counts (0 before any evaluation)."""
        h = state.history
        return cls(
            best_theta=state.best_theta.copy(),
            best_score=state.best_score,
            state=state,
            reason=state.done,
            n_evaluations=h["evaluations"][-1] if h["evaluations"] else 0,
            n_requests=h["requests"][-1] if h["requests"] else 0,
        )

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
