"""ga.py
--------
Inverse-design runs inside the app server, with no viser in sight.

A :class:`GARun` runs :func:`snagstudio.cmd_design.design` (the GA of ``solver.inverse`` on the paper's
fitness, ``solver.fitness``) on its own thread, so a run lives in the server and survives a closed
browser tab. ``design`` writes a checkpoint after every generation into the run's folder; a stopped
run (or one cut short by a server restart) is resumed from it with :meth:`GARun.resume`. The app
reads :meth:`GARun.status` (a snapshot copied under a lock) to draw the progress bar, the
convergence plot and the best shape so far.
"""

from __future__ import annotations

import json
import logging
import math
import os
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

log = logging.getLogger("snagstudio.app")

APP_RUN = "app-run.json"  # what the app needs to resume: the target reference (run.json holds the rest)


@dataclass(frozen=True)
class GAParams:
    """The GA settings the app offers; defaults are the paper's (``solver.inverse.GAOptions``, λ = 0.3).

    The seeded rows keep the paper's share (100 of 200) for other population sizes: ``GAOptions`` derives them.
    """

    population: int = 200
    generations: int = 100
    elites: int = 10
    crossover_fraction: float = 0.8
    mutation_rate: float = 0.3
    lam: float = 0.3
    seed: int = 0
    workers: int = 0  # 0: every core; 1: in the server process
    preset: str = "final"

    @classmethod
    def paper(cls) -> "GAParams":
        """The defaults read from the core (so the app follows ``solver.inverse`` if they change)."""
        from solver.fitness import DEFAULT_LAMBDA
        from solver.inverse import GAOptions

        o = GAOptions()
        return cls(population=o.population_size, generations=o.max_generations, elites=o.elite_count,
                   crossover_fraction=o.crossover_fraction, mutation_rate=o.mutation_rate, lam=DEFAULT_LAMBDA,
                   seed=int(o.seed or 0))

    def ga_options(self):
        """As ``solver.inverse.GAOptions`` (which checks every value and names the bad one)."""
        from solver.inverse import GAOptions

        # the seeded rows stay derived from the population by the core's rule (solver.inverse.paper_proportions)
        return GAOptions().replace(population_size=int(self.population), max_generations=int(self.generations),
                                   elite_count=int(self.elites), crossover_fraction=float(self.crossover_fraction),
                                   mutation_rate=float(self.mutation_rate), seed=int(self.seed))

    def check(self) -> None:
        """ValueError naming the first bad setting."""
        self.ga_options()
        if not (isinstance(self.lam, (int, float)) and math.isfinite(self.lam) and self.lam >= 0):
            raise ValueError(f"GA setting λ must be a finite number >= 0, got {self.lam!r}")
        if isinstance(self.workers, bool) or not isinstance(self.workers, (int, np.integer)) or self.workers < 0:
            raise ValueError(f"GA setting workers must be an integer >= 0 (0 = every core), got {self.workers!r}")


@dataclass
class GAStatus:
    """Snapshot of a run for the GUI.

    Attributes
    ----------
    running : bool
    generation : int
        Last finished generation (-1 before generation 0 is scored).
    max_generations : int
    history : dict of lists
        ``generation``, ``best``, ``mean``, ``evaluations``, ``requests``, ``time`` per generation.
    best_theta : (P,) bool or None
        Best design vector so far.
    best_score : float
    size : (M, N) or None
        A sheet's size (None for a 3D weave).
    pattern : (M, N) bool, (P,) bool for a 3D weave, or None
        Best pattern after the final re-solve (when the run ended normally).
    fitness : float or None
        Its fitness at the final preset.
    reason : str or None
        Why the run stopped.
    error : str or None
        What went wrong, if the run failed.
    out : Path or None
        The run's folder.
    weave_spec : dict or None
        The run's weave, e.g. ``{"kind": "cone", "n": 4}`` (a design file's weave object).
    """

    running: bool = False
    generation: int = -1
    max_generations: int = 0
    history: dict = field(default_factory=dict)
    best_theta: np.ndarray | None = None
    best_score: float = math.inf
    size: tuple[int, int] | None = None
    pattern: np.ndarray | None = None
    fitness: float | None = None
    reason: str | None = None
    error: str | None = None
    out: Path | None = None
    weave_spec: dict | None = None

    @property
    def best_pattern(self) -> np.ndarray | None:
        """(M, N) bool (a sheet) or (P,) bool (a 3D weave): the final pattern if there is one, else the best so far."""
        if self.pattern is not None:
            return self.pattern
        if self.best_theta is None:
            return None
        theta = np.asarray(self.best_theta, dtype=bool)
        if self.size is None:
            return theta
        return theta.reshape(self.size)  # sheet cells are row-major (i, j)

    @property
    def progress(self) -> float:
        """0..100."""
        if self.max_generations <= 0:
            return 100.0 if self.generation >= 0 else 0.0
        return float(np.clip(100.0 * (self.generation + 1) / (self.max_generations + 1), 0.0, 100.0))


def _empty_history() -> dict:
    return {k: [] for k in ("generation", "best", "mean", "evaluations", "requests", "time")}


class GARun:
    """One GA run at a time, on a background thread, with its files under ``root``.

    Parameters
    ----------
    root : path
        Folder holding one sub-folder per run (``run-YYYYmmdd-HHMMSS``).
    on_generation : callable(GAStatus), optional
        Called on the GA thread after every generation (checkpoint already written).
    on_finish : callable(GAStatus), optional
        Called on the GA thread when the run ends (finished, stopped or failed).
    design : callable, optional
        Replaces :func:`snagstudio.cmd_design.design` (tests).
    """

    def __init__(self, root: str | Path, on_generation: Callable | None = None, on_finish: Callable | None = None,
                 design: Callable | None = None) -> None:
        self.root = Path(root)
        self.on_generation = on_generation
        self.on_finish = on_finish
        self._design = design
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._done = threading.Event()  # set whenever no run is going (joining a thread could race its start)
        self._done.set()
        self._thread: threading.Thread | None = None
        self._status = GAStatus()
        self.last_result = None
        latest = self.latest_run()
        if latest is not None:  # a run from an earlier session can be looked at and resumed
            try:
                self._status = self.read_status(latest)
            except (OSError, ValueError, KeyError) as exc:
                log.warning("cannot read the GA run in %s: %s", latest, exc)

    # -- reading
    def status(self) -> GAStatus:
        with self._lock:
            s = self._status
            return replace(s, history={k: list(v) for k, v in s.history.items()},
                           best_theta=None if s.best_theta is None else s.best_theta.copy(),
                           pattern=None if s.pattern is None else s.pattern.copy())

    @property
    def running(self) -> bool:
        return not self._done.is_set()

    def latest_run(self) -> Path | None:
        """Newest run folder with a checkpoint, or None."""
        if not self.root.is_dir():
            return None
        runs = sorted(p for p in self.root.glob("run-*") if (p / "checkpoint.npz").is_file())
        return runs[-1] if runs else None

    @staticmethod
    def read_status(out: Path) -> GAStatus:
        """Status of a run from its files (checkpoint, run.json, summary.json if it finished)."""
        from solver.inverse import GAState

        with np.load(out / "checkpoint.npz") as z:
            st = GAState.from_arrays(z)
        info = json.loads((out / "run.json").read_text(encoding="utf-8"))
        spec = _run_weave(out, info)
        size = tuple(int(v) for v in info["size"]) if info.get("size") is not None else None
        status = GAStatus(running=False, generation=st.generation, max_generations=st.options.max_generations,
                          history={k: list(v) for k, v in st.history.items()}, best_theta=st.best_theta.copy(),
                          best_score=st.best_score, size=size, reason=st.done, out=out, weave_spec=spec)
        best = out / "best.txt"
        if (out / "summary.json").is_file() and best.is_file():
            summary = json.loads((out / "summary.json").read_text(encoding="utf-8"))
            text = best.read_text(encoding="utf-8")
            if size is not None:
                from snagstudio.patterns import parse_pattern_text

                status.pattern = np.asarray(parse_pattern_text(text), dtype=bool)
            else:
                from snagstudio.design_file import build_weave
                from snagstudio.patterns3d import parse_face_pattern

                status.pattern = np.asarray(parse_face_pattern(text, build_weave(spec), source=str(best)), dtype=bool)
            status.fitness = float(summary["best_fitness"])
            status.reason = summary.get("reason", status.reason)
        return status

    # -- control
    def start(self, params: GAParams, target_ref: dict | None, target_arrays, material, size=None,
              weave: dict | None = None) -> Path:
        """Start a new run in a new folder; ValueError (nothing started) on bad settings or a running run.

        Parameters
        ----------
        params : GAParams
        target_ref : dict or None
            The design's target reference, kept in ``app-run.json`` so the run can be resumed later.
        target_arrays : (vertices (m, 3) float mm, faces (f, 3) int)
        material : solver.Material
        size : (M, N), optional
            A sheet's size (when ``weave`` is not given).
        weave : dict, optional
            Any weave as a design file's weave object (``{"kind": "cone", "n": 4}``); a sheet's gives ``size``.
        """
        if self.running:
            raise ValueError("a GA run is already going; stop it first")
        params.check()
        spec = _weave_spec(size, weave)
        stamp = time.strftime("%Y%m%d-%H%M%S")
        out = self.root / f"run-{stamp}"
        k = 1
        while out.exists():
            k += 1
            out = self.root / f"run-{stamp}-{k}"
        out.mkdir(parents=True)
        from snagstudio.patterns import write_atomic

        write_atomic(out / APP_RUN, json.dumps({"target": target_ref, "params": params.__dict__, "weave": spec},
                                               indent=2) + "\n")
        kwargs = dict(population=params.population, generations=params.generations, lam=params.lam,
                      seed=params.seed, workers=params.workers or None, preset=params.preset, material=material,
                      ga_options=params.ga_options(), resume=False)
        size = (spec["M"], spec["N"]) if spec["kind"] == "sheet" else None
        self._launch(target_arrays, spec, out, kwargs, GAStatus(running=True, max_generations=params.generations,
                                                                 history=_empty_history(), size=size, out=out,
                                                                 weave_spec=spec))
        return out

    def resume(self, load_target: Callable[[dict], object], generations: int | None = None) -> Path:
        """Continue the newest run from its checkpoint (after a stop or a server restart).

        Parameters
        ----------
        load_target : callable(dict) -> Target
            Loads the run's target reference (from ``app-run.json``).
        generations : int, optional
            Raise the run's maximum generations (extends a finished run).
        """
        if self.running:
            raise ValueError("the GA run is still going")
        out = self.latest_run()
        if out is None:
            raise ValueError("there is no GA run with a checkpoint to resume")
        from solver.material import Material

        info = json.loads((out / "run.json").read_text(encoding="utf-8"))
        app_info = json.loads((out / APP_RUN).read_text(encoding="utf-8")) if (out / APP_RUN).is_file() else {}
        ref = app_info.get("target")
        if ref is None:
            raise ValueError(f"{out}: the run does not record its target file, it cannot be resumed here")
        target = load_target(ref)
        params = app_info.get("params", {})
        old = self.read_status(out)
        gens = max(int(generations or 0), old.max_generations)
        kwargs = dict(population=int(info["ga"]["population_size"]), generations=gens, lam=float(info["lam"]),
                      seed=int(info["ga"]["seed"]), workers=int(params.get("workers", 0)) or None,
                      preset=info["preset"], material=Material.from_dict(info["material"]), resume=True)
        status = replace(old, running=True, max_generations=gens, pattern=None, fitness=None, reason=None, error=None)
        self._launch((target.vertices, target.faces), old.weave_spec, out, kwargs, status)
        return out

    def stop(self) -> None:
        """Ask the run to stop after the current generation (it keeps its checkpoint)."""
        self._stop.set()

    def wait(self, timeout: float | None = None) -> bool:
        """Wait for the run to end; True if it did (or none was going)."""
        return self._done.wait(timeout)

    # -- thread
    def _launch(self, target_arrays, spec: dict, out: Path, kwargs: dict, status: GAStatus) -> None:
        design = self._design
        if design is None:
            from snagstudio.cmd_design import design
        if spec["kind"] == "sheet":
            size = (spec["M"], spec["N"])
        else:
            import inspect

            if "weave" not in inspect.signature(design).parameters:
                raise ValueError("this snagstudio's inverse design works on sheets only (no 'weave' argument)")
            size, kwargs = None, dict(kwargs, weave=dict(spec))  # cmd_design.design takes a weave object
        with self._lock:
            if not self._done.is_set():
                raise ValueError("a GA run is already going; stop it first")
            self._done.clear()
            self._stop.clear()
            self._status = status

        def on_state(state) -> None:
            with self._lock:
                s = self._status
                s.generation = int(state.generation)
                s.max_generations = int(state.options.max_generations)
                s.history = {k: list(v) for k, v in state.history.items()}
                s.best_theta = np.asarray(state.best_theta, dtype=bool).copy()
                s.best_score = float(state.best_score)
            if self.on_generation is not None:
                try:
                    self.on_generation(self.status())
                except Exception:  # the GUI's trouble must not end the run
                    log.exception("GA progress update failed")

        def run() -> None:
            try:
                res = design((np.asarray(target_arrays[0]), np.asarray(target_arrays[1])), size, out,
                             progress=False, callback=on_state, should_stop=self._stop.is_set, **kwargs)
                self.last_result = res
                with self._lock:
                    s = self._status
                    s.reason = res.ga.reason
                    s.pattern = np.asarray(res.pattern, dtype=bool).copy()
                    s.fitness = float(res.fitness)
            except Exception as exc:  # reported to the user; the checkpoint of the last generation stays
                log.exception("GA run in %s failed", out)
                with self._lock:
                    self._status.error = f"{type(exc).__name__}: {exc}"
            finally:
                with self._lock:
                    self._status.running = False
                if self.on_finish is not None:
                    try:
                        self.on_finish(self.status())
                    except Exception:
                        log.exception("GA finish update failed")
                self._done.set()  # after the GUI shows the end, so wait() means "all done"

        self._thread = threading.Thread(target=run, name="snagstudio-ga", daemon=True)
        self._thread.start()


def _weave_spec(size, weave) -> dict:
    """A run's weave object from a sheet size or a weave object (checked by the app's weave rules)."""
    from .state import weave_params

    if weave is None:
        if size is None:
            raise ValueError("a GA run needs a sheet size or a weave")
        M, N = (int(v) for v in size)
        weave = {"kind": "sheet", "M": M, "N": N}
    kind = weave.get("kind")
    return {"kind": kind, **weave_params(kind, {k: v for k, v in weave.items() if k != "kind"})}


def _run_weave(out: Path, info: dict) -> dict:
    """The weave of a run folder: app-run.json's object, else run.json's spec text or its sheet size."""
    app_file = out / APP_RUN
    if app_file.is_file():
        spec = json.loads(app_file.read_text(encoding="utf-8")).get("weave")
        if isinstance(spec, dict):
            return spec
    if info.get("size") is not None:
        M, N = (int(v) for v in info["size"])
        return {"kind": "sheet", "M": M, "N": N}
    from snagstudio.patterns3d import parse_weave_spec  # runs started by `snagstudio design --weave`

    return parse_weave_spec(info["weave"])


def default_workers() -> int:
    """Worker processes a run uses with ``workers = 0``."""
    return os.cpu_count() or 1
