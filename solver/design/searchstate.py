"""searchstate.py
--------------
What the searches of :mod:`solver.design.search` are given and keep: :class:`SearchOptions` (settings of
``descent``), :class:`SearchState` (the checkpoint: method, seed, the cache of evaluated
patterns with their values, history; :func:`load_state` reads it back) and the
budgeted, cached evaluation every method goes through (``BudgetedFitness``: solve count, ``max_solves``,
``time_limit``, ``stop_below``, the callback, and one solve per orbit of the fitness's symmetries).
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, dataclass, field, fields

import numpy as np

from .ga import store_scores
from .state import GAState, pack


#: search methods by name; ``paper-ga`` is solver.design.ga.run_ga with the paper's settings
METHODS = ("descent", "paper-ga")
DEFAULT_METHOD = "descent"

STATE_FORMAT = "snagstudio-search-state/1"
#: patterns evaluated together in a descent step (fixed: results must not depend on the worker count)
DEFAULT_CHUNK = 8
#: candidates of one neighbourhood tried, best-ranked first, before the descent moves on to the next one
DEFAULT_SCAN = 24
HISTORY_KEYS = ("generation", "best", "mean", "evaluations", "requests", "time")
#: registered lattice points kept for the linearised step (a few kB each)
POINTS_KEPT = 2048
#: linearised step: flip sets of at most this many cells; descents of the model from this many best pairs
LINEAR_DEPTH = 6
LINEAR_BEAM = 16
#: model step: the MODEL_SETS best-predicted sets of MODEL_SET_SIZES flips are solved at every step, chosen
#: among the MODEL_FLIPS flips the model ranks best alone (every flip on weaves of up to that many cells)
MODEL_SETS = 16
MODEL_SET_SIZES = (2, 3)
MODEL_FLIPS = 120
#: a model step on responses measured at an earlier pattern solves this many best-predicted single flips too
MODEL_SINGLES = 8


@dataclass(frozen=True)
class SearchOptions:
    """Settings of the ``descent`` method.

    Attributes
    ----------
    method : str
        ``"descent"``.
    seed : int
        Seed of the one ``numpy.random.Generator`` the method draws from.
    chunk : int
        Patterns evaluated together in a descent step; the best improving one of the first chunk with an
        improvement is taken. Fixed, not tied to the number of workers, so results do not depend on them.
    perturb : int
        Flips of a restart are 2 .. ``perturb`` (descent).
    scan : int or None
        At most this many candidates of the two-cell and the group neighbourhoods are tried, in the order of
        their learned change in L, before the descent counts the pattern as a local optimum of it (None: all;
        every single flip is always tried: a flip that was bad alone may be the one that completes a group). Keeps
        a local optimum cheap to reach, so the budget pays for more restarts.
    starts : int
        Descent: the first descents start from this many of the best patterns of one snag and of one group,
        the two kinds in turn, one pattern per orbit (:func:`solver.design.search.first_starts`).
    linearised : bool
        Use the quadratic model of L built from the single flips' responses: the model steps' flip sets and
        the linearised step (:meth:`_Descent._model`), when the fitness gives registered points and a residual
        (:class:`solver.design.fitness.SnagFitness` does). False: model steps solve the single flips alone.
    symmetry : bool
        Solve one pattern of each orbit of the symmetries the fitness is invariant under (its
        ``symmetries()``, :func:`solver.design.symmetry.weave_symmetries` for :class:`solver.design.fitness.SnagFitness`):
        a pattern rotated onto a solved one takes its fitness from the cache.
    start : tuple of int or None
        Cells of a pattern (a designer's own, or an earlier result) the first descent starts from, before the
        sweep of single snags and groups: the search refines it first. None: no such descent.
    """

    method: str = DEFAULT_METHOD
    seed: int = 0
    chunk: int | None = None
    perturb: int = 3
    scan: int | None = DEFAULT_SCAN
    starts: int = 10
    linearised: bool = True
    symmetry: bool = True
    start: tuple | None = None

    def __post_init__(self) -> None:
        if self.method != "descent":
            raise ValueError(f"search method must be 'descent' here, got {self.method!r}")
        for name, lo in (("seed", 0), ("perturb", 2), ("starts", 0)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < lo:
                raise ValueError(f"search option {name} must be an integer >= {lo}, got {v!r}")
        for name in ("linearised", "symmetry"):
            if not isinstance(getattr(self, name), (bool, np.bool_)):
                raise ValueError(f"search option {name} must be True or False, got {getattr(self, name)!r}")
        v = self.chunk
        if v is not None and (isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1):
            raise ValueError(f"search option chunk must be an integer >= 1 or None, got {v!r}")
        v = self.scan
        if v is not None and (isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1):
            raise ValueError(f"search option scan must be an integer >= 1 or None, got {v!r}")
        if self.start is not None:
            cells = list(np.ravel(np.asarray(self.start, dtype=object)))
            bad = [c for c in cells if isinstance(c, bool) or not isinstance(c, (int, np.integer)) or c < 0]
            if bad:
                raise ValueError(f"search option start must list cell indices >= 0, got {bad[0]!r}")
            # one canonical form (sorted, distinct, plain ints): options compare, hash and save alike
            object.__setattr__(self, "start", tuple(sorted({int(c) for c in cells})))

    def to_dict(self) -> dict:
        return asdict(self)


def fitness_version_of(fitness) -> str | None:
    """The fitness's ``version`` attribute (what made its values; stored in checkpoints), or None."""
    v = getattr(fitness, "version", None)
    return None if v is None else str(v)


#: fields a checkpoint's options may set (older checkpoints may carry others, which are left out)
_OPTION_NAMES = frozenset(f.name for f in fields(SearchOptions))


@dataclass
class SearchState:
    """Checkpoint of a ``descent`` run (resumed by replay, see the module docstring).

    Attributes
    ----------
    options : SearchOptions
    n_genes : int
    fitness_version : str or None
    generation : int
        Descent steps or GA generations made (the ``generation`` column of the history).
    history : dict of lists
        Per step: ``generation``, ``best`` (best L so far), ``mean`` (mean L of the step's patterns),
        ``evaluations`` (cumulative solves), ``requests`` (cumulative look-ups), ``time`` (cumulative s).
    cache : dict bytes -> float
        Fitness by packed pattern, in the order the patterns were solved.
    failures : dict bytes -> str
    best_theta : (P,) bool
    best_score : float
    population : (S, P) bool
        The current pattern (S = 1).
    scores : (S,) float
    done : str or None
    points : dict bytes -> (V, 3) float or None
        Registered lattice points of the most recently solved patterns, for the linearised step; not in the
        checkpoint (a resumed run evaluates them again on demand, which costs no solve of its budget).
    """

    options: SearchOptions
    n_genes: int
    fitness_version: str | None
    generation: int = 0
    history: dict = field(default_factory=lambda: {k: [] for k in HISTORY_KEYS})
    cache: dict = field(default_factory=dict)
    failures: dict = field(default_factory=dict)
    best_theta: np.ndarray | None = None
    best_score: float = math.inf
    population: np.ndarray | None = None
    scores: np.ndarray | None = None
    done: str | None = None
    points: dict = field(default_factory=dict, repr=False, compare=False)

    @property
    def method(self) -> str:
        return self.options.method

    def to_arrays(self) -> dict[str, np.ndarray]:
        """Plain numpy arrays for ``np.savez`` (no pickles), like :meth:`GAState.to_arrays`."""
        nbytes = (self.n_genes + 7) // 8
        keys, fkeys = list(self.cache), list(self.failures)
        P = self.n_genes
        pop = np.zeros((0, P), bool) if self.population is None else np.asarray(self.population, bool)
        meta = {
            "format": STATE_FORMAT,
            "options": self.options.to_dict(),
            "n_genes": P,
            "fitness_version": self.fitness_version,
            "generation": self.generation,
            "history": self.history,
            "best_score": self.best_score if math.isfinite(self.best_score) else None,
            "done": self.done,
        }
        return {
            "meta": np.array(json.dumps(meta)),
            "cache_keys": np.frombuffer(b"".join(keys), dtype=np.uint8).reshape(len(keys), nbytes),
            "cache_values": np.array([self.cache[k] for k in keys], dtype=np.float64),
            "failure_keys": np.frombuffer(b"".join(fkeys), dtype=np.uint8).reshape(len(fkeys), nbytes),
            "failure_messages": np.array([self.failures[k] for k in fkeys], dtype=str),
            "best_theta": np.zeros(P, bool) if self.best_theta is None else np.asarray(self.best_theta, bool),
            "population": pop,
            "scores": np.zeros(len(pop)) if self.scores is None else np.asarray(self.scores, np.float64),
        }

    @classmethod
    def from_arrays(cls, arrays) -> "SearchState":
        meta = json.loads(str(arrays["meta"][()]))
        if meta.get("format") != STATE_FORMAT:
            raise ValueError(f"not a search checkpoint: format {meta.get('format')!r}")
        P = int(meta["n_genes"])
        ck = np.asarray(arrays["cache_keys"], dtype=np.uint8)
        fk = np.asarray(arrays["failure_keys"], dtype=np.uint8)
        best = meta["best_score"]
        return cls(
            options=SearchOptions(**{k: v for k, v in meta["options"].items() if k in _OPTION_NAMES}),
            n_genes=P,
            fitness_version=meta.get("fitness_version"),
            generation=int(meta["generation"]),
            history={k: list(v) for k, v in meta["history"].items()},
            cache={bytes(k): float(v) for k, v in zip(ck, np.asarray(arrays["cache_values"], np.float64))},
            failures={bytes(k): str(m) for k, m in zip(fk, np.asarray(arrays["failure_messages"]))},
            best_theta=np.asarray(arrays["best_theta"], bool),
            best_score=math.inf if best is None else float(best),
            population=np.asarray(arrays["population"], bool),
            scores=np.asarray(arrays["scores"], np.float64),
            done=meta["done"],
        )


def load_state(arrays):
    """A checkpoint of any method: :class:`GAState` (paper GA) or :class:`SearchState`."""
    try:
        fmt = json.loads(str(arrays["meta"][()])).get("format")
    except (KeyError, ValueError, TypeError) as exc:
        raise ValueError(f"not a design checkpoint (bad or missing 'meta'): {exc}") from exc
    if fmt == STATE_FORMAT:
        return SearchState.from_arrays(arrays)
    return GAState.from_arrays(arrays)


def method_of(state) -> str:
    """``paper-ga`` for a :class:`GAState`, else the search state's method."""
    return state.method if isinstance(state, SearchState) else "paper-ga"


# ----------------------------------------------------------------------------------------------
# budgeted, cached evaluation
# ----------------------------------------------------------------------------------------------


class SearchStopped(Exception):
    """Unwinds a method when its budget ends (the reason is the message)."""


class BudgetedFitness:
    """Cache, solve count, budget and history of a replayed run.

    ``seen`` are the patterns this run has requested so far, in order: the solves of the run (on a
    replay most of them come from the checkpoint's cache). The budget is on ``len(seen)``.
    """

    def __init__(
        self, evaluate, state: SearchState, max_solves, time_limit, stop_below, should_stop, callback, saved_history, symmetries=None
    ):
        self.evaluate, self.state = evaluate, state
        # the fitness's symmetries (solver.design.symmetry.Symmetries) or None: one pattern per orbit is solved
        self.sym = symmetries
        self.max_solves, self.time_limit, self.stop_below = max_solves, time_limit, stop_below
        self.should_stop, self.callback = should_stop, callback
        self.saved = saved_history  # history of the checkpoint: its times are kept on replay
        self.seen: dict[bytes, None] = {}
        self.requests = 0
        self.t0 = time.perf_counter()
        self.time_offset = float(saved_history["time"][-1]) if saved_history["time"] else 0.0
        self.last_callback = -math.inf
        self.best_key = None
        self.points: dict[bytes, np.ndarray | None] = state.points  # registered lattice points of recent patterns

    def _keep_points(self, key: bytes, points) -> None:
        self.points[key] = None if points is None else np.asarray(points, dtype=np.float64)
        if len(self.points) > max(POINTS_KEPT, 2 * self.state.n_genes + 2):  # oldest first (insertion order)
            del self.points[next(iter(self.points))]

    def points_of(self, thetas: np.ndarray) -> list:
        """Registered lattice points ((V, 3) float or None) of the rows of ``thetas`` ((B, P) bool), patterns
        already scored in this run (a pattern's points are those of its orbit's solved pattern, relabelled).

        A pattern whose points are not kept (scored from a resumed checkpoint's cache, or evicted) is
        evaluated again for them: that costs time but no solve of the budget (its fitness is known), and
        gives the same points, so a resumed run still retraces its path.
        """
        keys, which = self.canonical(np.asarray(thetas, dtype=bool))
        missing = [k for k in dict.fromkeys(keys) if k not in self.points]
        if missing:
            for k, rec in zip(missing, self.evaluate(missing)):
                self._keep_points(k, getattr(rec, "points", None))
        out = []
        for k, g in zip(keys, which):
            y = self.points.get(k)
            out.append(y if (y is None or g == 0) else y[self.sym.maps[g - 1][1]])
        return out

    def elapsed(self) -> float:
        return self.time_offset + time.perf_counter() - self.t0

    def canonical(self, thetas: np.ndarray) -> tuple[list[bytes], np.ndarray]:
        """Cache keys of the rows of ``thetas`` ((B, P) bool), one per orbit of the fitness's symmetries
        (:meth:`solver.design.symmetry.Symmetries.canonical`), and which symmetry gives each."""
        if self.sym is None:
            return [pack(t) for t in thetas], np.zeros(len(thetas), dtype=np.int64)
        return self.sym.canonical(thetas)

    def score(self, thetas: np.ndarray) -> np.ndarray:
        """Fitness of each row of ``thetas`` ((B, P) bool) through the cache; (B,) float.

        Raises SearchStopped when the budget ends; the patterns that fit in it are evaluated first.
        """
        st = self.state
        thetas = np.asarray(thetas, dtype=bool).reshape(-1, st.n_genes)
        keys = self.canonical(thetas)[0]
        unseen = list(dict.fromkeys(k for k in keys if k not in self.seen))
        must_solve = any(k not in st.cache for k in unseen)
        if must_solve:  # replayed steps (everything cached) never stop on time or on request
            if self.time_limit is not None and self.elapsed() >= self.time_limit:
                raise SearchStopped("time limit reached")
            if self.should_stop is not None and self.should_stop():
                raise SearchStopped("stopped")
        over = False
        if self.max_solves is not None and len(self.seen) + len(unseen) > self.max_solves:
            unseen = unseen[: max(self.max_solves - len(self.seen), 0)]
            over = True
        new = [k for k in unseen if k not in st.cache]
        records = self.evaluate(new)
        store_scores(st, new, records)
        for k, rec in zip(new, records):
            self._keep_points(k, getattr(rec, "points", None))
        row = {}
        for i, k in enumerate(keys):
            row.setdefault(k, i)
        for k in unseen:
            self.seen[k] = None
            v = st.cache[k]
            if v < st.best_score:
                # the pattern as the method asked for it, not its orbit's key: a start's frame is kept
                st.best_score, self.best_key = v, k
                st.best_theta = thetas[row[k]].copy()
        # look-ups answered (at the budget's end only those that fit in it): requests >= solves, always
        self.requests += sum(k in self.seen for k in keys) if over else len(keys)
        self._record(keys, bool(new))
        if over:
            raise SearchStopped("solve budget reached")
        if self.stop_below is not None and st.best_score <= self.stop_below:
            raise SearchStopped("fitness reached stop_below")
        return np.array([st.cache[k] for k in keys], dtype=np.float64)

    def _record(self, keys, solved: bool) -> None:
        st = self.state
        h = st.history
        i = len(h["generation"])
        h["generation"].append(i)
        h["best"].append(float(st.best_score))
        vals = [st.cache[k] for k in keys if k in st.cache]
        h["mean"].append(float(np.mean(vals)) if vals else float(st.best_score))
        h["evaluations"].append(len(self.seen))
        h["requests"].append(self.requests)
        saved_t = self.saved["time"]
        h["time"].append(float(saved_t[i]) if (i < len(saved_t) and not solved) else self.elapsed())
        st.generation = i + 1
        if solved and self.callback is not None and time.perf_counter() - self.last_callback >= 0.5:
            self.last_callback = time.perf_counter()
            if self.callback(st) is True:
                raise SearchStopped("stopped by callback")
