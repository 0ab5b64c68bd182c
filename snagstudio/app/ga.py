"""ga.py
--------
Inverse-design runs inside the app server, with no viser in sight.

A :class:`GARun` runs :func:`snagstudio.design_run.run_design` (the search of ``solver.design.search`` on the
paper's fitness, ``solver.design.fitness``: ``descent`` by default, or the paper's GA) on its own
thread, so a run lives in the server and survives a closed browser tab. The run writes a checkpoint after
every generation or search step into its folder; a stopped run (or one cut short by a server restart) is
resumed from it with :meth:`GARun.resume`. The app reads :meth:`GARun.status` (a snapshot copied under a
lock) to draw the progress bar, the plot of best L against solves and the best shape so far.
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

from snagstudio.design import TargetRef, build_weave, check_weave_spec, parse_weave_spec
from solver.design.search import DEFAULT_METHOD, METHODS

log = logging.getLogger("snagstudio.app")

APP_RUN = "app-run.json"  # what the app needs to resume: the target reference (run.json holds the rest)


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
    method : str
        Search method (:data:`solver.design.search.METHODS`).
    max_solves : int or None
        The run's solve budget (cache hits free); None: none (the paper's GA ends by its generations).
    start : tuple of int or None
        Cells of the pattern the descent started from (``SearchOptions.start``, e.g. the board's); None: none.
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
    method: str = DEFAULT_METHOD
    max_solves: int | None = None
    start: tuple | None = None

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
    def solves(self) -> int:
        """Solves made so far (cache hits are free)."""
        ev = self.history.get("evaluations") or [0]
        return int(ev[-1])

    @property
    def progress(self) -> float:
        """0..100: solves against the budget, or (the paper's GA without one) generations against its maximum."""
        parts = []
        if self.max_solves:
            parts.append(self.solves / self.max_solves)
        if self.method == "paper-ga" and self.max_generations > 0:
            parts.append((self.generation + 1) / (self.max_generations + 1))
        if not parts:
            return 100.0 if self.generation >= 0 and not self.running else 0.0
        done = 1.0 if (not self.running and self.reason and self.reason != "stopped") else max(parts)
        return float(np.clip(100.0 * done, 0.0, 100.0))


def _empty_history() -> dict:
    return {k: [] for k in ("generation", "best", "mean", "evaluations", "requests", "time")}


class GARun:
    """One inverse-design run at a time, on a background thread, with its files under ``root``.

    Parameters
    ----------
    root : path
        Folder holding one sub-folder per run (``run-YYYYmmdd-HHMMSS``).
    on_generation : callable(GAStatus), optional
        Called on the run's thread after every generation or search step (checkpoint already written).
    on_finish : callable(GAStatus), optional
        Called on the run's thread when the run ends (finished, stopped or failed).
    """

    def __init__(self, root: str | Path, on_generation: Callable | None = None, on_finish: Callable | None = None) -> None:
        self.root = Path(root)
        self.on_generation = on_generation
        self.on_finish = on_finish
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._done = threading.Event()  # set whenever no run is going (joining a thread could race its start)
        self._done.set()
        self._thread: threading.Thread | None = None
        self._status = GAStatus()
        self.last_result = None
        latest = self.latest_run()
        if latest is not None:  # a run made before this server started can be looked at and resumed
            try:
                self._status = self.read_status(latest)
            except (OSError, ValueError, KeyError) as exc:
                log.warning("cannot read the design run in %s: %s", latest, exc)

    # -- reading
    def status(self) -> GAStatus:
        with self._lock:
            s = self._status
            return replace(
                s,
                history={k: list(v) for k, v in s.history.items()},
                best_theta=None if s.best_theta is None else s.best_theta.copy(),
                pattern=None if s.pattern is None else s.pattern.copy(),
            )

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
        from solver.design.search import load_state, method_of

        with np.load(out / "checkpoint.npz") as z:
            st = load_state(z)
        info = json.loads((out / "run.json").read_text(encoding="utf-8"))
        app_info = _app_info(out)
        spec = _run_weave(out, info)
        method = method_of(st)
        size = (spec["M"], spec["N"]) if spec["kind"] == "sheet" else None
        status = GAStatus(
            running=False,
            generation=st.generation,
            max_generations=st.options.max_generations if method == "paper-ga" else 0,
            history={k: list(v) for k, v in st.history.items()},
            best_theta=st.best_theta.copy(),
            best_score=st.best_score,
            size=size,
            reason=st.done,
            out=out,
            weave_spec=spec,
            method=method,
            max_solves=app_info.get("max_solves"),
            start=getattr(st.options, "start", None),  # the checkpoint's: a resume retraces it
        )
        best = out / "best.txt"
        if (out / "summary.json").is_file() and best.is_file():
            summary = json.loads((out / "summary.json").read_text(encoding="utf-8"))
            text = best.read_text(encoding="utf-8")
            if size is not None:
                from snagstudio.patterns import parse_pattern_text

                status.pattern = np.asarray(parse_pattern_text(text), dtype=bool)
            else:
                from snagstudio.patterns3d import parse_face_pattern

                status.pattern = np.asarray(parse_face_pattern(text, build_weave(spec), source=str(best)), dtype=bool)
            status.fitness = float(summary["best_fitness"])
            status.reason = summary.get("reason", status.reason)
        return status

    # -- control
    def start(
        self,
        target_ref,
        target_arrays,
        material,
        weave: dict,
        *,
        method: str = DEFAULT_METHOD,
        options=None,
        lam: float | None = None,
        workers: int = 0,
        max_solves: int | None = None,
        preset: str = "final",
    ) -> Path:
        """Start a new run in a new folder; ValueError (nothing started) on bad settings or a running run.

        Parameters
        ----------
        target_ref : snagstudio.design.TargetRef or None
            The design's target reference, kept in ``app-run.json`` so the run can be resumed later.
        target_arrays : (vertices (m, 3) float mm, faces (f, 3) int)
        material : solver.Material
        weave : dict
            The weave as a design file's weave object (``{"kind": "sheet", "M": 9, "N": 9}``, ``{"kind": "cone",
            "n": 4}``).
        method : str
            One of :data:`solver.design.search.METHODS`.
        options : solver.design.state.GAOptions (paper-ga) or solver.design.search.SearchOptions (descent), optional
            The library's settings of the method (defaults: the paper's GA, ``SearchOptions(method)``).
        lam : float, optional
            Sparsity weight λ, mm² per snag (default :data:`solver.design.fitness.DEFAULT_LAMBDA`, the paper's 0.3).
        workers : int
            Worker processes; 0: every core, 1: in the server process.
        max_solves : int, optional
            Solve budget (cache hits free); required by ``descent``, which otherwise goes on.
        preset : str
            Solver preset of the search.
        """
        from solver.design.fitness import DEFAULT_LAMBDA

        if self.running:
            raise ValueError("a design run is already going; stop it first")
        lam = DEFAULT_LAMBDA if lam is None else lam
        check_run(method, options, lam, workers, max_solves)
        spec = check_weave_spec(weave, defaults=True)
        stamp = time.strftime("%Y%m%d-%H%M%S")
        out = self.root / f"run-{stamp}"
        k = 1
        while out.exists():
            k += 1
            out = self.root / f"run-{stamp}-{k}"
        out.mkdir(parents=True)
        from snagstudio.patterns import write_atomic

        ref = TargetRef.of(target_ref)
        write_atomic(
            out / APP_RUN,
            json.dumps(
                {"target": None if ref is None else ref.to_dict(), "weave": spec, "workers": int(workers), "max_solves": max_solves},
                indent=2,
            )
            + "\n",
        )
        kwargs = dict(
            method=method,
            lam=float(lam),
            workers=int(workers) or None,
            preset=preset,
            material=material,
            max_solves=max_solves,
            resume=False,
        )
        if method == "paper-ga":
            kwargs["ga_options"] = options
        else:
            kwargs["search_options"] = options
        gens = options.max_generations if method == "paper-ga" and options is not None else (100 if method == "paper-ga" else 0)
        size = (spec["M"], spec["N"]) if spec["kind"] == "sheet" else None
        self._launch(
            target_arrays,
            spec,
            out,
            kwargs,
            GAStatus(
                running=True,
                max_generations=gens,
                history=_empty_history(),
                size=size,
                out=out,
                weave_spec=spec,
                method=method,
                max_solves=max_solves,
                start=getattr(options, "start", None),
            ),
        )
        return out

    def resume(self, load_target: Callable[[dict], object], generations: int | None = None, max_solves: int | None = None) -> Path:
        """Continue the newest run from its checkpoint (after a stop or a server restart).

        Parameters
        ----------
        load_target : callable(TargetRef) -> Target
            Loads the run's target reference (from ``app-run.json``).
        generations : int, optional
            The paper's GA: raise the run's maximum generations (extends a finished run).
        max_solves : int, optional
            Raise the run's solve budget (counted over the whole run; the run's own budget when None).
        """
        if self.running:
            raise ValueError("the design run is still going")
        out = self.latest_run()
        if out is None:
            raise ValueError("there is no design run with a checkpoint to resume")
        from solver.model.material import Material

        info = json.loads((out / "run.json").read_text(encoding="utf-8"))
        app_info = _app_info(out)
        ref = app_info.get("target")
        if ref is None:
            raise ValueError(f"{out}: the run does not record its target file, it cannot be resumed here")
        target = load_target(TargetRef.of(ref))
        old = self.read_status(out)
        budget = max_solves if max_solves is not None else old.max_solves
        if budget is not None and old.max_solves is not None:
            budget = max(int(budget), int(old.max_solves))
        kwargs = dict(
            lam=float(info["lam"]),
            workers=int(app_info.get("workers", 0)) or None,
            preset=info["preset"],
            material=Material.from_dict(info["material"]),
            max_solves=budget,
            resume=True,
        )
        gens = 0
        if old.method == "paper-ga":
            gens = max(int(generations or 0), old.max_generations)
            kwargs["generations"] = gens
        elif budget is None:
            raise ValueError(f"{out}: a {old.method} run needs a solve budget to go on")
        if budget != old.max_solves:
            from snagstudio.patterns import write_atomic

            write_atomic(out / APP_RUN, json.dumps({**app_info, "max_solves": budget}, indent=2) + "\n")
        status = replace(old, running=True, max_generations=gens, max_solves=budget, pattern=None, fitness=None, reason=None, error=None)
        self._launch((target.vertices, target.faces), old.weave_spec, out, kwargs, status)
        return out

    def stop(self) -> None:
        """Ask the run to stop after the current generation or step (it keeps its checkpoint)."""
        self._stop.set()

    def wait(self, timeout: float | None = None) -> bool:
        """Wait for the run to end; True if it did (or none was going)."""
        return self._done.wait(timeout)

    # -- thread
    def _launch(self, target_arrays, spec: dict, out: Path, kwargs: dict, status: GAStatus) -> None:
        from snagstudio.design_run import run_design

        with self._lock:
            if not self._done.is_set():
                raise ValueError("a design run is already going; stop it first")
            self._done.clear()
            self._stop.clear()
            self._status = status

        def on_state(state) -> None:
            with self._lock:
                s = self._status
                s.generation = int(state.generation)
                if s.method == "paper-ga":
                    s.max_generations = int(state.options.max_generations)
                s.history = {k: list(v) for k, v in state.history.items()}
                if state.best_theta is not None:
                    s.best_theta = np.asarray(state.best_theta, dtype=bool).copy()
                s.best_score = float(state.best_score)
            if self.on_generation is not None:
                try:
                    self.on_generation(self.status())
                except Exception:  # the GUI's trouble must not end the run
                    log.exception("design run progress update failed")

        def run() -> None:
            try:
                res = run_design(
                    (np.asarray(target_arrays[0]), np.asarray(target_arrays[1])),
                    out=out,
                    weave=dict(spec),
                    progress=False,
                    callback=on_state,
                    should_stop=self._stop.is_set,
                    **kwargs,
                )
                self.last_result = res
                with self._lock:
                    s = self._status
                    s.reason = res.ga.reason
                    s.pattern = np.asarray(res.pattern, dtype=bool).copy()
                    s.fitness = float(res.fitness)
            except Exception as exc:  # reported to the user; the checkpoint of the last generation stays
                log.exception("design run in %s failed", out)
                with self._lock:
                    self._status.error = f"{type(exc).__name__}: {exc}"
            finally:
                with self._lock:
                    self._status.running = False
                if self.on_finish is not None:
                    try:
                        self.on_finish(self.status())
                    except Exception:
                        log.exception("design run finish update failed")
                self._done.set()  # after the GUI shows the end, so wait() means "all done"

        self._thread = threading.Thread(target=run, name="snagstudio-ga", daemon=True)
        self._thread.start()


def check_run(method: str, options, lam, workers, max_solves) -> None:
    """ValueError naming the first bad setting of a run (before any folder is made)."""
    from solver.design.state import GAOptions
    from solver.design.search import SearchOptions

    if method not in METHODS:
        raise ValueError(f"search method must be one of {', '.join(METHODS)}, got {method!r}")
    want = GAOptions if method == "paper-ga" else SearchOptions
    if options is not None and not isinstance(options, want):
        raise ValueError(f"the settings of {method} are a {want.__name__}, got {type(options).__name__}")
    if not (isinstance(lam, (int, float)) and not isinstance(lam, bool) and math.isfinite(lam) and lam >= 0):
        raise ValueError(f"λ must be a finite number >= 0, got {lam!r}")
    if isinstance(workers, bool) or not isinstance(workers, (int, np.integer)) or workers < 0:
        raise ValueError(f"workers must be an integer >= 0 (0 = every core), got {workers!r}")
    if max_solves is not None and (isinstance(max_solves, bool) or not isinstance(max_solves, (int, np.integer)) or max_solves < 1):
        raise ValueError(f"the solve budget must be a positive whole number, got {max_solves!r}")
    if method != "paper-ga" and max_solves is None:
        raise ValueError(f"{method} searches until its budget ends: give a solve budget")
    if method == "paper-ga" and max_solves is not None:
        population = (options or GAOptions()).population_size
        if max_solves < population:
            raise ValueError(f"a solve budget of {max_solves} is smaller than the GA's first generation ({population} patterns)")


def _app_info(out: Path) -> dict:
    f = out / APP_RUN
    return json.loads(f.read_text(encoding="utf-8")) if f.is_file() else {}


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
    return parse_weave_spec(info["weave"])  # runs started by `snagstudio design --weave`


def default_workers() -> int:
    """Worker processes a run uses with ``workers = 0``."""
    return os.cpu_count() or 1
