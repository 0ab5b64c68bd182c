"""solving.py
--------------
Turn a :class:`~snagstudio.app.state.Design` into a rest shape off the GUI threads.

:func:`solve_design` calls ``solver.solve`` (the lead's bar & hinge solver). While that does not
exist yet it falls back to :func:`trivial_rest_shape`, which returns the trivial shape in the
same arrays as a ``RestShape`` so the whole app can run. :class:`SolveWorker` runs solves on
one background thread: the newest edit wins, a solve whose edit has been superseded is
abandoned (its result dropped, nothing queued behind it), and once the user pauses for
``idle_seconds`` the last preview is re-solved with the ``final`` preset.
"""

from __future__ import annotations

import inspect
import logging
import threading
import time
import types
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from solver.model.snags import trivial_shape

from .state import Design

log = logging.getLogger("snagstudio.app")


def _solver_solve() -> Callable | None:
    """``solver.solve`` if the solver package provides it, else None (looked up at every call,
    so the app picks up the real solver as soon as it is importable)."""
    try:
        import solver
    except ImportError:  # pragma: no cover - solver is part of this repo
        return None
    return getattr(solver, "solve", None)


def trivial_rest_shape(design: Design):
    """Stand-in for ``solver.solve``: the trivial shape meshed like a RestShape (no mechanics).

    Returns
    -------
    types.SimpleNamespace with
        nodes, trivial_nodes : (n, 3) float, corner nodes (TrivialShape order) then one centre per quad
        triangles : (4 Q, 3) int, quad q -> triangles 4q..4q+3 = (c_k, c_k+1, centre_q)
        triangle_kind : (4 Q,) int8, 0 substrate / 1 top / 2 wall
        node_kind : (n,) int8
        theta : (P,) bool, weave, material, trivial, energy (0.0), stats (dict)
    """
    weave = design.weave
    theta = weave.pattern_to_theta(design.pattern)
    triv = trivial_shape(weave, theta, design.material.a)
    Q = len(triv.quads)
    n0 = len(triv.nodes)
    centres = triv.nodes[triv.quads].mean(axis=1)
    nodes = np.concatenate([triv.nodes, centres])
    k = np.arange(4)
    tri = np.stack([triv.quads[:, k], triv.quads[:, (k + 1) % 4], np.broadcast_to((n0 + np.arange(Q))[:, None], (Q, 4))], axis=2).reshape(
        -1, 3
    )
    tri_kind = np.repeat(triv.quad_kind.astype(np.int8), 4)
    centre_kind = np.where(triv.quad_kind == 2, 2, triv.quad_kind).astype(np.int8)
    return types.SimpleNamespace(
        weave=weave,
        material=design.material,
        theta=theta,
        trivial=triv,
        nodes=nodes,
        trivial_nodes=nodes.copy(),
        triangles=tri.astype(np.int64),
        triangle_kind=tri_kind,
        node_kind=np.concatenate([triv.node_kind.astype(np.int8), centre_kind]),
        energy=0.0,
        stats={"stand_in": True, "iterations": 0, "converged": True},
    )


def solve_design(design: Design, preset: str, should_stop: Callable[[], bool] | None = None, previous=None):
    """Rest shape of a design with the given solver preset ("preview" or "final").

    ``should_stop`` is passed on when the solver accepts a cancellation callback, so a superseded
    solve can end early instead of only having its result dropped. ``previous``, the same design's rest
    shape at a looser preset (the preview), lets ``solver.refine`` carry that solve on to ``preset`` in a
    few Newton iterations instead of following the whole path again (it solves afresh where that would
    not be the same computation).

    Raises whatever the solver raises (``solver.SolverError``, ValueError); the caller reports it.
    """
    solve = _solver_solve()
    if solve is None:
        return trivial_rest_shape(design)
    weave = design.weave
    if (
        previous is not None
        and isinstance(getattr(previous, "stats", None), dict)
        and "options" in previous.stats
        and previous.material == design.material
        and previous.weave.n_cells == weave.n_cells
        and np.array_equal(previous.theta, weave.pattern_to_theta(design.pattern))
    ):
        import solver

        return solver.refine(previous, preset, should_stop=should_stop)
    kwargs = {"weave": weave, "material": design.material, "preset": preset}
    if should_stop is not None:
        try:
            params = inspect.signature(solve).parameters
        except (TypeError, ValueError):
            params = {}
        for name in ("should_stop", "cancel"):
            if name in params:
                kwargs[name] = should_stop
                break
    return solve(design.pattern, **kwargs)


@dataclass
class SolveResult:
    """What the worker hands to the app.

    shape : RestShape-like or None (on failure); error : str or None; preset : str;
    version : int, the DesignState version it belongs to; seconds : float, wall time of the solve.
    """

    design: Design
    version: int
    preset: str
    shape: object | None
    error: str | None
    seconds: float


class _BackgroundThread:
    """One daemon thread with a condition variable; subclasses define ``idle()`` and ``_run()``."""

    name = "snagstudio-worker"

    def __init__(self) -> None:
        self._cv = threading.Condition()
        self._stop = False
        self._busy = False
        self._thread: threading.Thread | None = None

    def idle(self) -> bool:  # pragma: no cover - overridden
        raise NotImplementedError

    def _run(self) -> None:  # pragma: no cover - overridden
        raise NotImplementedError

    def wait_idle(self, timeout: float = 10.0) -> bool:
        t_end = time.monotonic() + timeout
        while time.monotonic() < t_end:
            if self.idle():
                return True
            time.sleep(0.01)
        return self.idle()

    def start(self) -> None:
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name=self.name, daemon=True)
            self._thread.start()

    def stop(self) -> None:
        with self._cv:
            self._stop = True
            self._cv.notify_all()
        if self._thread is not None:
            self._thread.join(timeout=10)
            self._thread = None


class SolveWorker(_BackgroundThread):
    """One background solver thread; the newest submitted edit wins.

    Parameters
    ----------
    on_result : callable(SolveResult)
        Called on the worker thread for every solve whose edit is still the newest (failures too).
    solve : callable(design, preset, should_stop) -> shape
        Defaults to :func:`solve_design`; tests pass slow or failing stand-ins. When it also takes
        ``previous``, the ``final`` solve gets the preview's shape there (see :func:`solve_design`).
    idle_seconds : float
        Pause after the last edit before the ``final`` solve starts.
    """

    def __init__(
        self,
        on_result: Callable[[SolveResult], None],
        solve: Callable | None = None,
        idle_seconds: float = 0.6,
        preview: str = "preview",
        final: str = "final",
    ) -> None:
        super().__init__()
        self.name = "snagstudio-solver"
        self.on_result = on_result
        self.solve = solve or solve_design
        try:
            self._takes_previous = "previous" in inspect.signature(self.solve).parameters
        except (TypeError, ValueError):
            self._takes_previous = False
        self.idle_seconds = float(idle_seconds)
        self.preview, self.final = preview, final
        self._pending: tuple[Design, int] | None = None
        self._latest = -1
        self._final_due: tuple[Design, int, float, object] | None = None  # (design, version, since, preview shape)
        self.abandoned = 0  # solves whose result was dropped because a newer edit came in
        self.completed = 0

    # -- API used by the app
    def submit(self, design: Design, version: int) -> None:
        """Ask for a preview solve of ``design``; replaces anything not yet started."""
        with self._cv:
            self._pending = (design, int(version))
            self._latest = max(self._latest, int(version))
            self._final_due = None
            self._cv.notify_all()

    def is_stale(self, version: int) -> bool:
        return version < self._latest

    def idle(self) -> bool:
        """True when nothing is running, pending or waiting for its final solve."""
        with self._cv:
            return not self._busy and self._pending is None and self._final_due is None

    # -- thread
    def _next_job(self) -> tuple[Design, int, str, object] | None:
        with self._cv:
            while not self._stop:
                if self._pending is not None:
                    design, version = self._pending
                    self._pending = None
                    self._busy = True
                    return design, version, self.preview, None
                if self._final_due is not None:
                    design, version, t0, previous = self._final_due
                    wait = t0 + self.idle_seconds - time.monotonic()
                    if wait <= 0:
                        self._final_due = None
                        self._busy = True
                        return design, version, self.final, previous
                    self._cv.wait(timeout=wait)
                else:
                    self._cv.wait()
            return None

    def _run(self) -> None:
        while True:
            job = self._next_job()
            if job is None:
                return
            design, version, preset, previous = job
            t0 = time.perf_counter()
            shape, error = None, None
            try:
                stop = lambda v=version: self.is_stale(v)  # noqa: E731
                if previous is not None and self._takes_previous:
                    shape = self.solve(design, preset, stop, previous=previous)
                else:
                    shape = self.solve(design, preset, stop)
            except Exception as exc:  # the solver's failure is a message for the user, never a dead thread
                error = f"{type(exc).__name__}: {exc}"
                if type(exc).__name__ == "SolveCancelled":  # superseded by a newer edit: dropped below
                    log.debug("solve (%s) abandoned: %s", preset, error)
                else:
                    log.warning("solve (%s) failed: %s", preset, error)
            seconds = time.perf_counter() - t0
            with self._cv:
                stale = self.is_stale(version) or self._pending is not None
                if not stale and preset == self.preview and error is None and self.final != self.preview:
                    self._final_due = (design, version, time.monotonic(), shape)
            if stale:
                self.abandoned += 1
            else:
                try:
                    self.on_result(SolveResult(design, version, preset, shape, error, seconds))
                except Exception:  # a broken scene update must not stop future solves
                    log.exception("publishing a solve result failed")
                self.completed += 1
            with self._cv:
                self._busy = False
                self._cv.notify_all()


class LatestWorker(_BackgroundThread):
    """One background thread running ``job()`` for the newest request only.

    :meth:`request` is cheap and never blocks: requests that arrive while a job runs collapse into one
    more run after it (the job reads the newest state itself), so bursts never queue up. Used for the
    deviation overlay, which follows the shapes the solver publishes.
    """

    def __init__(self, job: Callable[[], None], name: str = "snagstudio-worker") -> None:
        super().__init__()
        self.job = job
        self.name = name
        self._wanted = False
        self.runs = 0

    def request(self) -> None:
        with self._cv:
            self._wanted = True
            self._cv.notify_all()

    def idle(self) -> bool:
        with self._cv:
            return not self._wanted and not self._busy

    def _run(self) -> None:
        while True:
            with self._cv:
                while not self._wanted and not self._stop:
                    self._cv.wait()
                if self._stop:
                    return
                self._wanted = False
                self._busy = True
            try:
                self.job()
            except Exception:  # a failed job is logged; the next request runs again
                log.exception("%s job failed", self.name)
            finally:
                self.runs += 1
                with self._cv:
                    self._busy = False
                    self._cv.notify_all()
