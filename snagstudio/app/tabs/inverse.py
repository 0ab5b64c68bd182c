"""inverse.py
------------
The Inverse tab: an inverse-design run (:class:`snagstudio.app.ga.GARun`, which runs
:func:`snagstudio.design_run.run_design`) on the current weave, material and target. The method is the
library's default (:data:`solver.design.search.DEFAULT_METHOD`) unless another is chosen; the paper's GA is one option
away with the paper's settings (:class:`solver.design.state.GAOptions`). The descent can start from the pattern
painted on the board (``SearchOptions(start=...)``: it refines that pattern first). A solve budget bounds the run
(cache hits are free); progress shows best L and solves used, and a plot shows best L against solves. The run's best pattern
so far is solved on its own worker and drawn behind the board.

:class:`InverseTab` is one part of :class:`snagstudio.app.server.SnagStudioApp`.
"""

from __future__ import annotations

import logging
import threading
import time

import numpy as np

from solver.design.fitness import DEFAULT_LAMBDA
from solver.design.state import GAOptions
from solver.design.search import DEFAULT_METHOD, METHODS

from .. import overlay as ov
from ..ga import default_workers
from ..solving import SolveResult, solve_design
from ..state import Design
from ..view import layout_of
from ..widgets import _assign_changed, duration_text

log = logging.getLogger("snagstudio.app")

#: the solve budget a run opens with (cache hits are free); the paper's GA opens without one
DEFAULT_BUDGET = 1500
#: (input, label, step, initial value) of every method's settings (λ: the paper's)
RUN_FIELDS = (
    ("max_solves", "Solve budget (0 = none: paper GA only)", 100, DEFAULT_BUDGET),
    ("lam", "λ (per snag, mm²)", 0.05, DEFAULT_LAMBDA),
    ("seed", "Seed", 1, 0),
    ("workers", "Workers (0 = all cores)", 1, 0),
)
#: (input, label, step) of the paper GA's settings (their initial values are GAOptions' defaults)
GA_FIELDS = (
    ("population", "Population", 1),
    ("generations", "Generations", 1),
    ("elites", "Elites", 1),
    ("crossover_fraction", "Crossover fraction", 0.05),
    ("mutation_rate", "Mutation rate", 0.05),
)
GA_OPTION_OF = {
    "population": "population_size",
    "generations": "max_generations",
    "elites": "elite_count",
    "crossover_fraction": "crossover_fraction",
    "mutation_rate": "mutation_rate",
}
WHOLE_FIELDS = ("max_solves", "seed", "workers", "population", "generations", "elites")
METHOD_HINT = (
    "descent: single-cell flips ranked by each snag's effect, flip sets predicted from them, snag blocks "
    "and rows, restarts; paper-ga: the paper's genetic algorithm and settings"
)
FROM_BOARD_LABEL = "Start from the board's pattern"
FROM_BOARD_HINT = (
    "descent only: the first descent refines the snags painted on the board (on the current weave), then the search "
    "goes on as usual; paper-ga starts from the paper's population and does not use the board"
)
PLOT_TITLE = "best L against solves"
GA_BEST_OFFSET = np.array([-1.3, 1.2, 0.0])  # the run's best shape sits behind the board (target: behind the shape)


class InverseTab:
    """Builder and controller of the Inverse tab."""

    def _build_inverse_tab(self, gui) -> None:
        """The Inverse tab: method, solve budget and settings, start / stop / resume, progress, the plot of best L
        against solves, and the best pattern into the editor."""
        import viser.uplot as uplot

        g = self._guard
        gui.add_markdown(
            "Inverse design (paper section 5): find the pattern whose rest shape fits the target, on the current weave and material."
        )
        self.ga_method = gui.add_dropdown("Method", options=METHODS, initial_value=DEFAULT_METHOD, hint=METHOD_HINT)
        self.ga_from_board = gui.add_checkbox(FROM_BOARD_LABEL, False, hint=FROM_BOARD_HINT, disabled=DEFAULT_METHOD == "paper-ga")
        self.ga_inputs = {}
        for name, label, step, value in RUN_FIELDS:
            self.ga_inputs[name] = gui.add_number(label, value, step=step, min=0)
        o = GAOptions()
        with gui.add_folder("Paper GA settings (paper-ga)", expand_by_default=False):
            for name, label, step in GA_FIELDS:
                self.ga_inputs[name] = gui.add_number(label, getattr(o, GA_OPTION_OF[name]), step=step, min=0)
        self.ga_estimate_md = gui.add_markdown("")
        self.ga_start_btn = gui.add_button("Start search")
        self.ga_stop_btn = gui.add_button("Stop", disabled=True)
        self.ga_resume_btn = gui.add_button(
            "Resume last run", disabled=True, hint="continues the newest run; a larger solve budget goes on further"
        )
        self.ga_apply_btn = gui.add_button("Apply best pattern to the editor", disabled=True)
        self.ga_best_cb = gui.add_checkbox("Show the best shape (behind the board)", True)
        self.ga_progress = gui.add_progress_bar(0.0, animated=False)
        self.ga_md = gui.add_markdown("no run yet")
        self.ga_plot = gui.add_uplot(
            data=(np.zeros(1), np.ones(1)),
            series=(uplot.Series(label="solves"), uplot.Series(label="best L", stroke="black", width=2)),
            scales={"x": uplot.Scale(time=False, auto=True), "y": uplot.Scale(distr=3, log=10)},
            title=PLOT_TITLE,
            aspect=1.4,
            visible=False,
        )

        def off_the_callback(ev, job, title: str, what: str) -> None:
            # starting may load the run's target (a scan and its search trees): not on a callback thread
            def run() -> None:
                try:
                    job()
                    self.notify(title, f"{what} {self.ga.status().out}", client=ev.client, seconds=3.0)
                except (Exception, SystemExit) as exc:
                    self._report(exc, ev)

            threading.Thread(target=run, name="snagstudio-run-start", daemon=True).start()

        @self.ga_start_btn.on_click
        @g
        def _(ev) -> None:
            off_the_callback(ev, self.start_ga, "Search started", "run folder")

        @self.ga_stop_btn.on_click
        @g
        def _(_) -> None:
            self.stop_ga()

        @self.ga_resume_btn.on_click
        @g
        def _(ev) -> None:
            off_the_callback(ev, self.resume_ga, "Search resumed", "from")

        @self.ga_apply_btn.on_click
        @g
        def _(_) -> None:
            self.apply_ga_best()

        @self.ga_method.on_update
        @g
        def _(_) -> None:
            self._on_method_change()

        for h in (*self.ga_inputs.values(), self.ga_from_board):
            h.on_update(lambda _: self._show_ga_estimate())

        @self.ga_best_cb.on_update
        @g
        def _(_) -> None:
            self._show_ga_best()

    def _on_method_change(self) -> None:
        """The paper's GA runs to its generations (no budget: the paper's settings); the other methods need one."""
        budget = self.ga_inputs["max_solves"]
        if self.ga_method.value == "paper-ga":
            if budget.value == DEFAULT_BUDGET:
                budget.value = 0
        elif not budget.value:
            budget.value = DEFAULT_BUDGET
        self.ga_from_board.disabled = self.ga_method.value == "paper-ga"
        self._show_ga_estimate()

    def _from_board(self) -> bool:
        """The box "Start from the board's pattern" is ticked (only the descent uses it)."""
        h = getattr(self, "ga_from_board", None)
        return h is not None and bool(h.value)

    @staticmethod
    def board_start(design: Design) -> tuple[int, ...]:
        """The snag cells of ``design`` as the search's cell indices (a sheet's cell (i, j) is ``i * N + j``, a 3D
        weave's its face cell), sorted; ValueError on a board with no snags (the descent would start from the bare
        sheet, which it does anyway: the box would do nothing)."""
        cells = tuple(int(c) for c in np.flatnonzero(design.theta))
        if not cells:
            raise ValueError(f'the board has no snags to start from: paint a pattern, or untick "{FROM_BOARD_LABEL}"')
        return cells

    def run_settings(self, design: Design | None = None) -> dict:
        """The Inverse tab's run: ``method``, ``options`` (the library's :class:`solver.design.state.GAOptions` or
        :class:`solver.design.search.SearchOptions`), ``lam``, ``workers`` and ``max_solves`` (None: no budget), as
        :meth:`GARun.start` takes them. ValueError naming a bad setting.

        With "Start from the board's pattern" ticked the descent's options hold ``start``, the snag cells of
        ``design`` (default: the editor's), the design whose weave the run is on (:meth:`board_start`)."""
        from solver.design.search import SearchOptions

        vals = {}
        for name, label, *_ in RUN_FIELDS + GA_FIELDS:
            v = self.ga_inputs[name].value
            if name in WHOLE_FIELDS:
                if v is None or float(v) != int(v) or v < 0:
                    raise ValueError(f"{label} must be a whole number >= 0, got {v!r}")
                v = int(v)
            else:
                v = float(v)
            vals[name] = v
        method = self.ga_method.value
        if method == "paper-ga":
            # the seeded rows stay derived from the population by the library's rule (paper_proportions)
            options = GAOptions().replace(**{GA_OPTION_OF[k]: vals[k] for k, *_ in GA_FIELDS}, seed=vals["seed"])
        else:
            start = self.board_start(design or self.state.design) if self._from_board() else None
            options = SearchOptions(method=method, seed=vals["seed"], start=start)
        settings = dict(method=method, options=options, lam=vals["lam"], workers=vals["workers"], max_solves=vals["max_solves"] or None)
        from ..ga import check_run

        check_run(**settings)
        return settings

    def ga_estimate(self, settings: dict | None = None) -> tuple[int, float | None]:
        """(solves, seconds) a run needs at most: the budget, or for the paper's GA (if less) its generation 0 (the
        whole population) and all but the elites of each later one (the cache of repeated patterns only lowers
        this); seconds from the last final solve and deviation of the design on the same weave, shared among the
        workers (None before one)."""
        s = settings or self.run_settings()
        solves = s["max_solves"]
        if s["method"] == "paper-ga":
            o = s["options"]
            ga = o.population_size + o.max_generations * max(o.population_size - o.elite_count, 0)
            solves = ga if solves is None else min(solves, ga)
        fs = self._final_seconds
        if fs is None or fs[0] != self.state.design.weave_key:
            return solves, None
        workers = s["workers"] or default_workers()
        if s["method"] == "paper-ga":
            workers = min(workers, s["options"].population_size)
        return solves, solves * fs[1] / max(1, workers)

    def _show_ga_estimate(self) -> None:
        if self.server is None or not hasattr(self, "ga_estimate_md"):
            return
        try:
            s = self.run_settings()
            solves, secs = self.ga_estimate(s)
        except ValueError as exc:
            text = f"**check the settings**: {exc}"
        else:
            board = ""
            if self._from_board():
                start = getattr(s["options"], "start", None)
                if start is None:
                    board = "; paper-ga starts from the paper's population, not from the board"
                else:
                    board = f"; the first descent refines the board's {len(start)} snag{'s' if len(start) != 1 else ''}"
            workers = s["workers"] or default_workers()
            text = f"Estimate: at most {solves:,} solves".replace(",", " ")
            if secs is None:
                text += " (time: once this weave's rest shape has settled)"
            else:
                text += (
                    f", about {duration_text(secs)} with {workers} worker{'s' if workers != 1 else ''} "
                    f"({self._final_seconds[1]:.2g} s per solve and fit on the current design)"
                )
            text += board
        _assign_changed(self.ga_estimate_md, "content", text)

    def start_ga(self, settings: dict | None = None):
        """Start a run for the current weave, material and target (ValueError: nothing started).

        ``settings`` as :meth:`run_settings` returns them (default: the Inverse tab's, read from the same design
        as the run's weave, material and target, so a start pattern is on the run's weave)."""
        design = self.state.design
        settings = settings or self.run_settings(design)
        start = getattr(settings["options"], "start", None)
        if start and max(start) >= design.n_cells:
            raise ValueError(f"the start pattern names cell {max(start)}, the {design.describe()} has {design.n_cells} cells")
        if design.target is None:
            raise ValueError("choose or upload a target first: the search fits the pattern to it")
        target = self._get_target(design.target)
        self._ga_best_key = None
        out = self.ga.start(design.target, (target.vertices, target.faces), design.material, design.weave_spec, **settings)
        self._show_ga_status(self.ga.status())
        return out

    def stop_ga(self) -> None:
        self.ga.stop()
        if self.server is not None:
            self.ga_md.content = self.ga_md.content.split("\n\n**stopping**")[0] + "\n\n**stopping** after this step…"

    def resume_ga(self):
        """Continue the newest run; the Inverse tab's generations (paper GA) and solve budget extend it."""
        gens, budget = None, None
        if hasattr(self, "ga_inputs"):
            gens = int(self.ga_inputs["generations"].value)
            budget = int(self.ga_inputs["max_solves"].value) or None
        out = self.ga.resume(self._get_target, generations=gens, max_solves=budget)
        self._ga_best_key = None
        self._show_ga_status(self.ga.status())
        return out

    def apply_ga_best(self) -> bool:
        """Put the run's best pattern into the editor (one undo step); ValueError if it does not fit."""
        st = self.ga.status()
        pattern = st.best_pattern
        if pattern is None:
            raise ValueError("the search has no best pattern yet")
        with self.state.lock:
            d = self.state.design
            run = self._ga_design(st, pattern)
            if run.weave_key != d.weave_key:
                what = "sheet size" if run.is_sheet and d.is_sheet else "weave"
                raise ValueError(f"the run's pattern is for the {run.describe()}, the editor has the {d.describe()}; set the {what} first")
            return self.state.set_pattern(pattern, reason="ga")

    def _ga_design(self, st, pattern) -> Design:
        """The run's pattern as a design on the run's weave (the editor's material)."""
        spec = st.weave_spec or {"kind": "sheet", "M": pattern.shape[0], "N": pattern.shape[1]}
        return Design(spec, pattern, material=self.state.design.material)

    def _on_ga_generation(self, status) -> None:
        """Run thread, after every generation or search step: progress, plot, and a solve of the best pattern if it changed."""
        self._show_ga_status(status)
        pattern = status.best_pattern
        if pattern is not None:
            key = pattern.tobytes()
            if key != self._ga_best_key:
                self._ga_best_key = key
                self._ga_best_version += 1
                self.ga_best_worker.submit(self._ga_design(status, pattern), self._ga_best_version)

    def _on_ga_finish(self, status) -> None:
        self._show_ga_status(status)
        if status.error:
            self.notify("Search failed", status.error, color="red", seconds=8.0)
        else:
            self.notify("Search finished", f"{status.reason}; best L {status.fitness or status.best_score:.4g}", color="green")
        self._on_ga_generation(status)

    def _show_ga_status(self, st) -> None:
        if self.server is None:
            return
        h = st.history
        running = st.running
        self.ga_start_btn.disabled = running
        self.ga_stop_btn.disabled = not running
        self.ga_resume_btn.disabled = running or self.ga.latest_run() is None
        self.ga_apply_btn.disabled = st.best_pattern is None
        self.ga_progress.value = st.progress
        if h.get("evaluations"):
            self.ga_plot.data = (np.asarray(h["evaluations"], dtype=np.float64), np.asarray(h["best"], dtype=np.float64))
            self.ga_plot.visible = True
        lines = []
        if st.out is not None:
            state = "running" if running else (st.reason or "not finished")
            budget = f" of {st.max_solves}" if st.max_solves else ""
            head = f"**{state}**, {st.method}: {st.solves} solves{budget}"
            if st.start:
                head += f", from a pattern of {len(st.start)} snag{'s' if len(st.start) != 1 else ''}"
            if st.method == "paper-ga":
                head += f", generation {max(st.generation, 0)} of {st.max_generations}"
            lines.append(head)
            if h.get("best"):
                solves, req = h["evaluations"][-1], h["requests"][-1]
                hit = 1.0 - solves / req if req else 0.0
                lines.append(f"best L {h['best'][-1]:.4g} after {solves} solves, cache hits {hit:.0%}, {h['time'][-1]:.0f} s")
            if st.fitness is not None:
                lines.append(f"final pattern: L = {st.fitness:.4g} (re-solved, final preset)")
            if st.error:
                lines.append(f"**failed**: {st.error}")
            lines.append(f"`{st.out}`")
        else:
            lines.append(f"no run yet ({default_workers()} cores for workers)")
        self.ga_md.content = "\n\n".join(lines)

    def _sync_inverse_tab(self, design: Design, put) -> None:
        """After an edit: the estimate names the board's snags while the descent is to start from them."""
        if self._from_board():
            self._show_ga_estimate()

    def _show_ga_best(self) -> None:
        """The GA's best shape is shown while the box is ticked and the editor has the run's weave
        (on another weave it would stand behind a board it does not belong to)."""
        if self._ga_best_handle is None:
            return
        visible = bool(self.ga_best_cb.value) and self._ga_best_weave == self.state.design.weave_key
        with self._scene_lock:
            _assign_changed(self._ga_best_handle, "visible", visible)
            _assign_changed(self._ga_best_label, "visible", visible)

    def _on_ga_best_shape(self, res: SolveResult) -> None:
        """Best-shape worker: draw the run's best pattern so far behind the board."""
        if res.error is not None or res.shape is None or self.server is None:
            return
        self.ga_best_shape = res.shape
        shape = res.shape
        layout = layout_of(res.design)
        nodes = np.asarray(shape.nodes)
        s, off = layout.surface_transform(nodes, np.asarray(shape.node_kind))
        verts = (s * nodes + off + GA_BEST_OFFSET).astype(np.float32)
        faces = np.asarray(shape.triangles, dtype=np.int32)
        self._ga_best_weave = res.design.weave_key
        visible = bool(self.ga_best_cb.value) and self._ga_best_weave == self.state.design.weave_key
        with self._scene_lock, self.server.atomic():
            if self._ga_best_handle is None:
                self._ga_best_handle = self.server.scene.add_mesh_simple(
                    "/ga/best",
                    vertices=verts,
                    faces=faces,
                    color=(150, 120, 200),
                    side="double",
                    cast_shadow=self.shadows,
                    receive_shadow=self.shadows,
                    visible=visible,
                )
                self._ga_best_label = self.server.scene.add_label(
                    "/ga/label", "best found", anchor="center-center", font_screen_scale=0.8, visible=visible
                )
            else:
                self._ga_best_handle.vertices = verts
                self._ga_best_handle.faces = faces
                _assign_changed(self._ga_best_handle, "visible", visible)
                _assign_changed(self._ga_best_label, "visible", visible)
            top = verts.max(axis=0)
            self._ga_best_label.position = (float(verts[:, 0].mean()), float(verts[:, 1].mean()), float(top[2]) + 0.08)
            st = self.ga.status()
            self._ga_best_label.text = f"best found ({int(res.design.pattern.sum())} snags, L = {st.best_score:.3g})"

    @staticmethod
    def _ga_unit_key_of(design: Design | None):
        if design is None:
            return None
        return design.weave_key, design.material, ov.ref_key(design.target)

    def _time_ga_unit(self) -> None:
        """Time what one evaluation of a run does, a final solve from scratch and its fit to the target, on the design
        shown: once per weave, material and target (the pattern changes it less than the weave does)."""
        design, target = self._shape_design, self.target
        key = self._ga_unit_key_of(design)
        if key is None or target is None or key == self._ga_unit_key or self._shape_preset != self.worker.final:
            return
        t0 = time.perf_counter()
        shape = solve_design(design, "final")  # what a run solves (never the editor's stand-in solver of a test)
        ov.compute_overlay(shape, target, lam=self._lam())
        self._final_seconds = (design.weave_key, time.perf_counter() - t0)
        self._ga_unit_key = key
        self._show_ga_estimate()
