"""server.py
-------------
The Snag Studio web app on viser: pattern board and live rest shape side by side.

Structure follows viser's examples: GUI controls return handles, callbacks are registered with
``@handle.on_update`` / ``@handle.on_click``, scene handles are updated inside
``server.atomic()``, and heavy work (the solver) runs on :class:`~snagstudio.app.solving.SolveWorker`,
never on a callback thread. Every callback is wrapped so an exception becomes a notification and
a log entry instead of reaching viser. All tabs share one :class:`~snagstudio.app.state.DesignState`,
so every tab shows the same design and edits are serialised under its lock.
"""

from __future__ import annotations

import functools
import inspect
import logging
import os
import queue
import re
import threading
import time
from pathlib import Path

import numpy as np

from snagstudio.patterns import format_pattern_text

from . import clicks
from . import overlay as ov
from . import scene as sc
from .ga import GAParams, GARun, default_workers
from .solving import LatestWorker, SolveResult, SolveWorker, solve_design
from .state import (
    DEFAULT_WEAVE_PARAMS,
    MATERIAL_PRESETS,
    MAX_SHEET,
    MIRRORS,
    WEAVE_KINDS,
    WEAVE_PARAMS,
    Autosaver,
    Design,
    DesignState,
    _weave_for,
    design_from_json,
    design_to_json,
    line_ids,
)

log = logging.getLogger("snagstudio.app")

TOOLS = ("Toggle", "Paint snags", "Erase snags", "Rectangle", "Line")
MATERIAL_FIELDS = (("E", "E (MPa)"), ("nu", "ν"), ("t", "thickness t (mm)"), ("w", "ribbon width w (mm)"),
                   ("d", "gap d (mm)"), ("C_B", "C_B"), ("C_A", "C_A"))
DESIGN_UPLOAD_LIMIT = 1 << 20  # 1 MB: a 60 x 60 design is ~10 KB
TARGET_UPLOAD_LIMIT = ov.TARGET_UPLOAD_LIMIT
EXPORT_FORMATS = ("stl", "obj", "ply", "vtu", "glb")
TARGET_VIEWS = ("through the shape", "beside the shape", "hidden")
NO_TARGET = "(none)"
UPLOADED = "(uploaded or cut)"
TARGET_HINT = "shipped targets (assets/targets); scans are cut by clicking"
GA_FIELDS = (("population", "Population", 1), ("generations", "Generations", 1), ("elites", "Elites", 1),
             ("crossover_fraction", "Crossover fraction", 0.05), ("mutation_rate", "Mutation rate", 0.05),
             ("lam", "λ (per snag, mm²)", 0.05), ("seed", "Seed", 1), ("workers", "Workers (0 = all cores)", 1))
GA_BEST_OFFSET = np.array([-1.3, 1.2, 0.0])  # the GA's best shape sits behind the board (target: behind the shape)
TARGET_CACHE = 4  # loaded targets kept (switching back and forth is instant)
WEAVE_LABELS = {"M": "Cells M (x)", "N": "Cells N (y)", "n": "Cells per sector side n", "a": "Base a (cells)",
                "b": "Base b (cells)", "h": "Height h (cells)"}
WEAVE_HINTS = {"sheet": "flat M x N sheet", "cone": "three n x n sectors around a cube corner (n = 7: the paper's "
               "21 ribbons)", "saddle": "six n x n sectors around a valence-6 vertex (n = 7: 42 ribbons)",
               "column": "surface of an a x b x h box, closed by its cover or open at the top"}
MIRROR_HINT = "x: flip across the mid-line along x (i), y: along y (j)"
MIRROR_HINT_3D = "on a 3D weave: flips within the clicked face (x: its rows, y: its columns)"
TOOL_HINT_3D = "Rectangle and Line work within one face of a 3D weave (a fold has no straight line on the board)"


def _assign(handle, attr: str, value) -> None:
    """``setattr`` on a viser handle (viser drops unchanged values, after casting them by type hint)."""
    setattr(handle, attr, value)


def _assign_changed(handle, attr: str, value) -> bool:
    """Assign only when the handle holds something else; returns True if it did.

    viser itself sends nothing for an unchanged value, but only after casting it through the prop's
    type hints (~0.1 ms each); comparing first keeps a click's GUI sync to a few microseconds.
    """
    old = getattr(handle, attr)
    if isinstance(old, np.ndarray) or isinstance(value, np.ndarray):
        same = np.array_equal(np.asarray(old), np.asarray(value))
    else:
        same = type(old) is type(value) and old == value
    if not same:
        setattr(handle, attr, value)
    return not same


@functools.lru_cache(maxsize=8)
def _layout_for(weave_key: tuple, pitch: float) -> sc.Layout:
    """Board and surface layout of a weave (built once per weave and pitch)."""
    return sc.Layout.for_weave(_weave_for(weave_key), pitch)


def layout_of(design: Design) -> sc.Layout:
    return _layout_for(design.weave_key, float(design.material.a))


def default_autosave_path() -> Path:
    base = os.environ.get("XDG_STATE_HOME") or str(Path.home() / ".local" / "state")
    return Path(base) / "snagstudio" / "autosave.json"


#: height of a block number on the board, in cells
BLOCK_LABEL_HEIGHT = 0.45
#: the framed view looks along this direction (from the front, above: the start view's)
FRAME_DIRECTION = np.array([0.0, 1.0, -1.6])
#: part of the canvas's width the GUI panel covers (viser's "medium" panel on a 1280 px page)
FRAME_PANEL_FRACTION = 0.25
#: room around the scene's bounding sphere
FRAME_MARGIN = 1.08


def _duration(seconds: float) -> str:
    """'40 s', '12 min', '3 h 10 min'."""
    if seconds < 90:
        return f"{seconds:.0f} s"
    if seconds < 5400:
        return f"{seconds / 60:.0f} min"
    h, m = divmod(int(round(seconds / 60)), 60)
    return f"{h} h {m} min"


class _UploadAcksToUploader:
    """The GUI API's message interface (viser's server-wide one), except that an upload's progress acks
    (``FileTransferPartAck``) go to the page that sends the file rather than to every page."""

    def __init__(self, gui, server) -> None:
        self._inner, self._gui, self._server = gui._websock_interface, gui, server

    def queue_message(self, message) -> None:
        import viser._messages as vm

        if isinstance(message, vm.FileTransferPartAck):
            state = self._gui._current_file_upload_states.get(message.transfer_uuid)
            client = self._server.get_clients().get(state["client_id"]) if state is not None else None
            if client is not None:
                client._websock_connection.queue_message(message)
            return
        self._inner.queue_message(message)

    def __getattr__(self, name):
        return getattr(self._inner, name)


class SnagStudioApp:
    """The app: one viser server, one design, one solver worker.

    Parameters
    ----------
    design : Design or None
        Design to open (default: 9 x 9 Mylar sheet with a centre snag).
    host, port : where the server listens (127.0.0.1:8080 by default; port 0 picks a free one).
    autosave_path : path or None
        Where the design is autosaved (atomic writes); None turns autosave off.
    shadows : bool
        Shadows cost ~30x frame time in software GL; tests turn them off.
    idle_seconds : float
        Pause after an edit before the ``final`` solve.
    solve : callable or None
        Replace :func:`~snagstudio.app.solving.solve_design` (tests).
    work_dir : path or None
        Where uploaded targets, cut patches and GA runs are kept (default: the autosave file's folder,
        or a fresh temporary folder without autosave, removed at :meth:`stop` if it is still empty).
    """

    def __init__(self, design: Design | None = None, host: str = "127.0.0.1", port: int = 8080,
                 autosave_path: str | Path | None = None, shadows: bool = True, idle_seconds: float = 0.6,
                 solve=None, work_dir: str | Path | None = None) -> None:
        self.state = DesignState(design)
        # a temporary folder made here is removed at stop() if nothing was put in it (uploads and GA runs stay)
        self._own_work_dir = work_dir is None and autosave_path is None
        if work_dir is None:
            import tempfile

            work_dir = Path(autosave_path).parent if autosave_path is not None else \
                Path(tempfile.mkdtemp(prefix="snagstudio-"))
        self.work_dir = Path(work_dir)
        self.host, self.port = host, int(port)
        self.shadows = bool(shadows)
        self.autosaver = Autosaver(self.state, autosave_path) if autosave_path is not None else None
        self.worker = SolveWorker(self._on_solve_result, solve=solve or solve_design, idle_seconds=idle_seconds)
        self.server = None
        self.shape = None  # last good rest shape
        self.shape_version = -1
        self._shape_preset = None
        self.last_result: SolveResult | None = None
        self.timings: dict[str, float] = {}
        self.trace = None  # optional callable(event, info): latency hooks for benchmarks (see _emit)
        self.results_published = 0
        self._scene_lock = threading.RLock()
        self._syncing = False  # True while the app writes GUI values (their on_update must not edit)
        self._drag: dict[int, dict] = {}
        self._click_pages: dict[int, str] = {}  # client id -> page id of its click script (see clicks.py)
        self._click_queue: queue.Queue = queue.Queue()
        self._click_thread: threading.Thread | None = None
        self.clicks_applied = 0  # clicks from the click script that reached click_at_ray
        self.upload_refusals = 0  # uploads refused for their size before the transfer
        self._board_key: tuple | None = None  # weave the board squares were built for
        self._board_drawn: tuple | None = None  # (weave, pitch, pattern) the board shows
        self._outline = None  # (S, 2, 2) block outline segments drawn
        self._blocks_cache: dict = {}
        self._shipped_keys = None  # shipped targets by ref_key, built on first use
        self._face_labels: list = []
        self._shape_design: Design | None = None  # design of the shape shown
        self._surface_faces: dict[str, np.ndarray] = {}
        self._surface: dict[str, object] = {}
        self._labels: list = []
        self._morph_stop = threading.Event()
        # target comparison: loaded targets by reference, the overlay of the shape shown, the cut mode
        self.target = None  # solver.deviation.Target of the design's target reference, once loaded
        self.target_error: str | None = None
        self._target_key = None  # ref_key of self.target (or of the reference that failed to load)
        self._targets: dict = {}  # ref_key -> Target, newest last
        self.overlay = None  # ov.Overlay of self.shape against self.target
        self._overlay_for = (None, None)  # (shape, target key) the overlay belongs to
        self._pose = None  # (weave key, material, target key, R, t) of the last registration
        self.warm_registration = True  # previews start from the last pose (False: always a global search)
        self.kernels_warm = False  # the compiled deviation kernels have run once in this process
        self._target_handle = None
        self._overlay_handle = None
        self._legend_vmax = None  # colour scale the legend shows
        self._scan_handle = None
        self._scan_xf = (1.0, np.zeros(3))
        self.cut_mode = False
        self._cut_after_load = False
        self.overlay_worker = LatestWorker(self._overlay_job, name="snagstudio-overlay")
        # other stable states of a settled shape (solver.RestShape.alternatives: extra solves, so only for
        # the final shape and off the callback threads)
        self.alternatives_worker = LatestWorker(self._background_job, name="snagstudio-alternatives")
        self._ga_unit_key = None  # (weave, material, target) the GA's unit of work was timed for
        self.alternatives: tuple = (None, [])  # (shape, list of solver.morph.Alternative) shown in the note
        self._alt_view = 0  # index of the alternative drawn on the surface (0: the rest shape)
        self._framed_weave = None  # weave key the view was last framed for
        self._fit_for, self._fit_text = None, ""  # (target, weave, pitch) of the fit warning, its text
        self._final_seconds = None  # (weave key, s): one GA evaluation (a fresh final solve and its fit), timed
        self.frames = 0  # frame_view calls
        # inverse design: one GA run living in the server, its best shape solved on its own worker
        self.ga = GARun(self.work_dir / "ga", on_generation=self._on_ga_generation, on_finish=self._on_ga_finish)
        self.ga_best_worker = SolveWorker(self._on_ga_best_shape, solve=solve or solve_design, idle_seconds=0.0,
                                          preview="final", final="final")
        self._ga_best_key = None
        self._ga_best_version = 0
        self._ga_best_handle = None
        self._ga_best_label = None
        self._ga_best_weave = None  # weave key of the shape drawn
        self.ga_best_shape = None
        self.state.listeners.append(self._on_design_change)
        if self.autosaver is not None:
            self.state.listeners.append(self.autosaver.mark)

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> "SnagStudioApp":
        import viser

        self.server = viser.ViserServer(host=self.host, port=self.port, label="Snag Studio", verbose=False)
        self.port = self.server.get_port()
        self.server.scene.set_up_direction("+z")
        self.server.scene.configure_default_lights(cast_shadow=self.shadows)
        # board left, shape right; the target ("beside") and the GA's best shape sit behind them
        self.server.initial_camera.position = (-0.3, -1.2, 1.6)
        self.server.initial_camera.look_at = (-0.3, 0.35, 0.0)
        self.server.initial_camera.up = (0.0, 0.0, 1.0)
        self._build_gui()
        self._rebuild_board()
        self._click_thread = threading.Thread(target=self._click_loop, name="snagstudio-clicks", daemon=True)
        self._click_thread.start()
        self.worker.start()
        self.overlay_worker.start()
        self.alternatives_worker.start()
        self.ga_best_worker.start()
        if self.autosaver is not None:
            self.autosaver.start()
        self.worker.submit(self.state.design, self.state.version)
        self.overlay_worker.request()  # loads the design's target (if any) off the main thread
        self._show_ga_status(self.ga.status())
        self._show_ga_estimate()
        log.info("Snag Studio at http://%s:%d", self.host, self.port)
        return self

    def wait_ready(self, timeout: float = 300.0) -> bool:
        """Block until the opening design's first rest shape is in the scene (or its solve failed) and the
        overlay worker has loaded the target and run the deviation kernels once.

        A process's first solve and first registration pay for imports and first-use setup (the kernels are
        the prebuilt C extensions, nothing compiles at run time): :meth:`start` already sets both going off the
        callback threads, and :func:`main` waits here before it reports the address, so the first click is not
        the slow one.
        """
        t_end = time.monotonic() + timeout
        while time.monotonic() < t_end:
            res = self.last_result
            if res is not None and (res.error is not None or self.kernels_warm) and self.overlay_worker.idle():
                return True
            time.sleep(0.05)
        return False

    def stop(self) -> None:
        self._morph_stop.set()
        self._click_queue.put(None)
        self.ga.stop()  # the run keeps its checkpoint and can be resumed next time
        self.ga.wait(5.0)
        self.worker.stop()
        self.overlay_worker.stop()
        self.alternatives_worker.stop()
        self.ga_best_worker.stop()
        if self.autosaver is not None:
            self.autosaver.stop()
        if self.server is not None:
            self.server.stop()
        if self._own_work_dir:
            try:
                self.work_dir.rmdir()  # only while empty: never deletes what the user made
            except OSError:
                pass

    @property
    def url(self) -> str:
        return f"http://{self.host}:{self.port}"

    def _emit(self, event: str, **info) -> None:
        """Report a timing event to :attr:`trace` (one attribute test when nobody listens).

        Events: ``"shape"`` (a rest shape is in the scene: version, preset, solve_s, scene_s),
        ``"overlay"`` (colormap and numbers updated: version and preset of the shape measured,
        compute_s, scene_s, warm), ``"board"`` (board redrawn after an edit: version, seconds).
        ``info["t"]`` is the ``time.perf_counter()`` when the event happened.
        """
        fn = self.trace
        if fn is not None:
            info["t"] = time.perf_counter()
            fn(event, info)

    # ------------------------------------------------------------------ error handling
    def notify(self, title: str, body: str, client=None, color: str | None = None,
               seconds: float | None = 4.0) -> None:
        """Show a notification to one client, or to every client when ``client`` is None
        (``seconds=None``: until the user closes it)."""
        if self.server is None:
            return
        clients = [client] if client is not None else list(self.server.get_clients().values())
        for c in clients:
            try:
                c.add_notification(title=title, body=body, auto_close_seconds=seconds, color=color)
            except Exception:  # a tab that just closed must not break the others
                log.debug("notification to a client failed", exc_info=True)

    def _guard(self, fn):
        """Wrap a viser callback: exceptions become a log entry and a red notification."""
        if inspect.iscoroutinefunction(fn):
            @functools.wraps(fn)
            async def async_wrapper(event):
                try:
                    return await fn(event)
                except (Exception, SystemExit) as exc:  # SystemExit: a library that exits on bad input
                    self._report(exc, event)
            return async_wrapper

        @functools.wraps(fn)
        def wrapper(event):
            try:
                return fn(event)
            except (Exception, SystemExit) as exc:  # SystemExit: a library that exits on bad input
                self._report(exc, event)
        return wrapper

    def _report(self, exc: BaseException, event) -> None:
        log.exception("callback failed")
        title = "Not done" if isinstance(exc, ValueError) else "Error"
        # an error stays until the user closes it: a few seconds are easily missed
        self.notify(title, str(exc) or type(exc).__name__, client=getattr(event, "client", None), color="red",
                    seconds=None)

    # ------------------------------------------------------------------ GUI
    def _build_gui(self) -> None:
        gui = self.server.gui
        g = self._guard
        gui.configure_theme(control_width="medium", show_share_button=False)
        # every click on the 3D view, unthrottled (clicks.py): a hidden input and the script that writes it
        self.click_input = gui.add_text("click queue", "", visible=False)
        self.click_script = gui.add_html("")
        self.click_input.on_update(g(self._on_click_message))
        tabs = gui.add_tab_group()
        with tabs.add_tab("Design"):
            gui.add_markdown("**Snag Studio** — click or drag on the board (left) or on the surface (right).")
            self.tool = gui.add_dropdown("Tool", options=TOOLS, initial_value="Toggle")
            self.mirror = gui.add_dropdown("Mirror", options=MIRRORS, initial_value="none", hint=MIRROR_HINT)
            self.undo_btn = gui.add_button("Undo", disabled=True)
            self.redo_btn = gui.add_button("Redo", disabled=True)
            self.clear_btn = gui.add_button("Clear")
            self.invert_btn = gui.add_button("Invert")
            self.morph_btn = gui.add_button("Play self-morphing")
            self.frame_btn = gui.add_button("Frame all", hint="point the view at the board and the shape")
            # the colormap is drawn on the shape by default: its legend belongs where the shape is edited
            self.design_legend_html = gui.add_html(ov.legend_html(1.0), visible=False)
            self.fit_md = gui.add_markdown("", visible=False)  # the target does not fit the design
            with gui.add_folder("Rest shape"):
                self.stats_md = gui.add_markdown("solving…")
                self.alt_md = gui.add_markdown("", visible=False)
                self.alt_dd = gui.add_dropdown("View stable shape", options=("rest shape",), visible=False,
                                               hint="the other states this pattern can take (a maker may meet them)")
        with tabs.add_tab("Weave"):
            d = self.state.design
            self.weave_dd = gui.add_dropdown("Weave", options=WEAVE_KINDS, initial_value=d.weave_kind,
                                             hint="changing the weave starts an empty pattern (undo brings it back)")
            self.weave_md = gui.add_markdown(self._weave_text(d))
            self.weave_inputs = {}
            for key, label in WEAVE_LABELS.items():
                value = d.weave_params.get(key, DEFAULT_WEAVE_PARAMS["column" if key in "abh" else
                                                                   "cone" if key == "n" else "sheet"][key])
                self.weave_inputs[key] = gui.add_number(label, int(value), min=1, max=MAX_SHEET, step=1)
            self.weave_inputs["cover"] = gui.add_checkbox("Cover (closed column)", bool(d.weave_params.get("cover", True)))
            self.size_m, self.size_n = self.weave_inputs["M"], self.weave_inputs["N"]
            self._show_weave_inputs(d.weave_kind)
            self.preset = gui.add_dropdown("Material preset", options=("custom",) + tuple(MATERIAL_PRESETS),
                                           initial_value=self._preset_name(d.material))
            self.mat_inputs = {}
            for name, label in MATERIAL_FIELDS:
                self.mat_inputs[name] = gui.add_number(label, float(getattr(d.material, name)), step=1e-4)
        with tabs.add_tab("Target"):
            self.shipped = ov.shipped_targets()
            self.target_dd = gui.add_dropdown("Target", options=(NO_TARGET, UPLOADED) + tuple(self.shipped),
                                              initial_value=self._target_choice(self.state.design.target),
                                              hint=self._target_hint(self.state.design.target))
            self.target_up = gui.add_upload_button("Upload target (STL/PLY/OBJ)", mime_type="*/*",
                                                   hint=f"at most {TARGET_UPLOAD_LIMIT >> 20} MB, in mm")
            self.target_view = gui.add_dropdown("Show target", options=TARGET_VIEWS, initial_value=TARGET_VIEWS[0])
            self.colour_cb = gui.add_checkbox("Colour the substrate by δ/L̄", True)
            self.vmax_in = gui.add_number("Colour scale max δ/L̄ (0 = auto)", 0.0, min=0.0, step=0.01)
            self.cut_btn = gui.add_button("Cut a patch from the target…",
                                          hint="shows the whole target; click a point to cut a sheet-sized patch")
            self.cut_cancel_btn = gui.add_button("Cancel cutting", visible=False)
            self.legend_html = gui.add_html(ov.legend_html(1.0), visible=False)
            self.target_md = gui.add_markdown("no target")
        with tabs.add_tab("Inverse"):
            gui.add_markdown("Genetic algorithm of the paper (section 5) on the current weave, material and target.")
            p = GAParams.paper()
            self.ga_inputs = {}
            with gui.add_folder("GA settings (paper defaults)", expand_by_default=False):
                for name, label, step in GA_FIELDS:
                    value = getattr(p, name) if name != "workers" else 0
                    self.ga_inputs[name] = gui.add_number(label, value, step=step, min=0)
            self.ga_estimate_md = gui.add_markdown("")
            self.ga_start_btn = gui.add_button("Start GA")
            self.ga_stop_btn = gui.add_button("Stop", disabled=True)
            self.ga_resume_btn = gui.add_button("Resume last run", disabled=True)
            self.ga_apply_btn = gui.add_button("Apply best pattern to the editor", disabled=True)
            self.ga_best_cb = gui.add_checkbox("Show the best shape (behind the board)", True)
            self.ga_progress = gui.add_progress_bar(0.0, animated=False)
            self.ga_md = gui.add_markdown("no run yet")
            import viser.uplot as uplot

            self.ga_plot = gui.add_uplot(
                data=(np.zeros(1), np.ones(1), np.ones(1)),
                series=(uplot.Series(label="generation"), uplot.Series(label="best", stroke="black", width=2),
                        uplot.Series(label="mean", stroke="#3b75af", width=1)),
                scales={"x": uplot.Scale(time=False, auto=True), "y": uplot.Scale(distr=3, log=10)},
                title="fitness per generation", aspect=1.4, visible=False)
        with tabs.add_tab("File"):
            self.save_btn = gui.add_button("Download design (JSON)",
                                           hint="the design names its target by file name: keep that file beside it")
            self.target_file_btn = gui.add_button("Download target file", hint="the design's target, to keep beside "
                                                  "the design file (it opens in the CLI and in the app from there)")
            self.load_up = gui.add_upload_button("Load design (JSON)", mime_type="application/json")
            self.pattern_btn = gui.add_button("Download pattern (text)")
            self.export_fmt = gui.add_dropdown("Rest shape format", options=EXPORT_FORMATS, initial_value="stl")
            self.export_btn = gui.add_button("Download rest shape")
            self.fab_btn = gui.add_button("Download fabrication sheet (PDF)")
            where = self.autosaver.path if self.autosaver is not None else "off"
            self.autosave_md = gui.add_markdown(f"Autosave: `{where}`")
        self._upload_limits = {self.target_up._impl.uuid: (TARGET_UPLOAD_LIMIT, "target files"),
                               self.load_up._impl.uuid: (DESIGN_UPLOAD_LIMIT, "design files")}
        self.click_script.content = clicks.script_html(
            self.click_input._impl.uuid, {k: v[0] for k, v in self._upload_limits.items()})
        # a page without the script: refuse an oversized upload when its transfer starts (viser would
        # otherwise buffer all of it before on_upload)
        import viser._messages as vm

        self.server._websock_server.register_handler(vm.FileTransferStartUpload, self._on_upload_start)
        # viser broadcasts each upload's progress acks to every page; a page that did not start the
        # upload then shows "Uploading undefined": send them to the uploading page only
        gui._websock_interface = _UploadAcksToUploader(gui, self.server)

        @self.undo_btn.on_click
        @g
        def _(_) -> None:
            self.state.undo()

        @self.redo_btn.on_click
        @g
        def _(_) -> None:
            self.state.redo()

        @self.clear_btn.on_click
        @g
        def _(_) -> None:
            self.state.clear()

        @self.invert_btn.on_click
        @g
        def _(_) -> None:
            self.state.invert()

        @self.morph_btn.on_click
        @g
        def _(_) -> None:
            self.play_morph()

        @self.tool.on_update
        @g
        def _(_) -> None:
            self.state.pending_anchor = None

        @self.weave_dd.on_update
        @g
        def _(ev) -> None:
            self._apply_weave(ev)

        for handle in self.weave_inputs.values():
            handle.on_update(g(self._apply_weave))

        @self.preset.on_update
        @g
        def _(_) -> None:
            if self._syncing or self.preset.value == "custom":
                return
            self.state.set_material(MATERIAL_PRESETS[self.preset.value])

        for name, handle in self.mat_inputs.items():
            handle.on_update(g(functools.partial(self._apply_material_field, name)))

        @self.save_btn.on_click
        @g
        def _(ev) -> None:
            ev.client.send_file_download("snag-design.json", self.export_design_json(), save_immediately=True)

        @self.target_file_btn.on_click
        @g
        def _(ev) -> None:
            name, content = self.export_target_file()
            ev.client.send_file_download(name, content, save_immediately=True)

        @self.pattern_btn.on_click
        @g
        def _(ev) -> None:
            ev.client.send_file_download("snag-pattern.txt", self.export_pattern_text().encode(), save_immediately=True)

        @self.export_btn.on_click
        @g
        def _(ev) -> None:
            fmt = self.export_fmt.value
            ev.client.send_file_download(f"rest-shape.{fmt}", self.export_rest_shape(fmt), save_immediately=True)

        @self.fab_btn.on_click
        @g
        def _(ev) -> None:
            ev.client.send_file_download("fabrication-sheet.pdf", self.export_fabrication(), save_immediately=True)

        @self.load_up.on_upload
        @g
        def _(ev) -> None:
            f = self.load_up.value
            self.load_design_bytes(f.name, f.content)
            self.notify("Design loaded", f.name, client=ev.client, color="green")

        # -- target tab
        @self.target_dd.on_update
        @g
        def _(ev) -> None:
            if self._syncing or self.target_dd.value == UPLOADED:
                return
            self.select_target(self.target_dd.value)

        @self.target_up.on_upload
        @g
        def _(ev) -> None:
            f = self.target_up.value
            client = ev.client

            def load() -> None:  # parsing a scan and building its search trees is heavy: not on a callback thread
                try:
                    self.load_target_bytes(f.name, f.content)
                    self.notify("Target loaded", f.name, client=client, color="green")
                except (Exception, SystemExit) as exc:
                    self._report(exc, ev)

            threading.Thread(target=load, name="snagstudio-target-upload", daemon=True).start()

        for handle in (self.target_view, self.colour_cb, self.vmax_in):
            handle.on_update(g(lambda _ev: self.overlay_worker.request()))

        @self.cut_btn.on_click
        @g
        def _(_) -> None:
            self.enter_cut_mode()

        @self.cut_cancel_btn.on_click
        @g
        def _(_) -> None:
            self.exit_cut_mode()

        # -- inverse tab
        @self.ga_start_btn.on_click
        @g
        def _(ev) -> None:
            self.start_ga()
            self.notify("GA started", f"run folder {self.ga.status().out}", client=ev.client, seconds=3.0)

        @self.ga_stop_btn.on_click
        @g
        def _(_) -> None:
            self.stop_ga()

        @self.ga_resume_btn.on_click
        @g
        def _(ev) -> None:
            self.resume_ga()
            self.notify("GA resumed", f"from {self.ga.status().out}", client=ev.client, seconds=3.0)

        @self.ga_apply_btn.on_click
        @g
        def _(_) -> None:
            self.apply_ga_best()

        for h in self.ga_inputs.values():
            h.on_update(lambda _: self._show_ga_estimate())

        @self.frame_btn.on_click
        @g
        def _(ev) -> None:
            self.frame_view([ev.client])

        @self.alt_dd.on_update
        @g
        def _(_) -> None:
            if not self._syncing:
                self.view_alternative(self.alt_dd.value)

        @self.ga_best_cb.on_update
        @g
        def _(_) -> None:
            self._show_ga_best()

    @staticmethod
    def _preset_name(material) -> str:
        for name, m in MATERIAL_PRESETS.items():
            if m == material:
                return name
        return "custom"

    def _show_weave_inputs(self, kind: str) -> None:
        for key, handle in self.weave_inputs.items():
            handle.visible = key in WEAVE_PARAMS[kind]
        self.weave_dd.hint = WEAVE_HINTS[kind]

    @staticmethod
    def _weave_text(d: Design) -> str:
        return f"**{d.describe()}**: {d.n_cells} cells"

    def weave_inputs_params(self, kind: str) -> dict:
        """The Weave tab's values for a kind's parameters (ValueError naming a value that is not whole)."""
        out = {}
        for key in WEAVE_PARAMS[kind]:
            v = self.weave_inputs[key].value
            if key == "cover":
                out[key] = bool(v)
                continue
            if v is None or float(v) != int(v):
                raise ValueError(f"{kind} weave: {WEAVE_LABELS[key]} must be a whole number, got {v!r}")
            out[key] = int(v)
        return out

    def _apply_weave(self, ev=None) -> None:
        """Weave tab edit: the weave kind or one of its parameters changed."""
        if self._syncing:
            return
        kind = self.weave_dd.value
        try:
            params = self.weave_inputs_params(kind)
            if kind != self.state.design.weave_kind:
                # a new kind opens with its defaults; the inputs of the kinds share keys only for sheets
                params = dict(DEFAULT_WEAVE_PARAMS[kind]) if kind != "sheet" else params
            self.state.set_weave(kind, params)
        except ValueError:
            self._sync_gui(self.state.design)  # put the old weave back (the GUI differs now), then tell the user
            raise

    def _apply_material_field(self, name: str, ev) -> None:
        if self._syncing:
            return
        try:
            mat = self.state.design.material.replace(**{name: float(self.mat_inputs[name].value)})
        except (TypeError, ValueError):
            self._sync_gui(self.state.design)
            raise
        self.state.set_material(mat)

    def _sync_gui(self, design: Design, full: bool = False) -> None:
        """Write the design's values into the GUI (after undo, load, ...) without re-triggering edits.

        Only values that differ from what the GUI shows are written (a cell toggle changes at most the
        undo/redo buttons, so it sends nothing else); ``full=True`` writes every value, the plain
        reference the tests compare with.
        """
        put = _assign if full else _assign_changed
        self._syncing = True
        try:
            put(self.weave_dd, "value", design.weave_kind)
            for key, v in design.weave_params.items():
                put(self.weave_inputs[key], "value", v)
            for key, handle in self.weave_inputs.items():
                put(handle, "visible", key in WEAVE_PARAMS[design.weave_kind])
            put(self.weave_dd, "hint", WEAVE_HINTS[design.weave_kind])
            put(self.weave_md, "content", self._weave_text(design))
            put(self.mirror, "hint", MIRROR_HINT if design.is_sheet else MIRROR_HINT_3D)
            put(self.tool, "hint", None if design.is_sheet else TOOL_HINT_3D)
            put(self.preset, "value", self._preset_name(design.material))
            for name, handle in self.mat_inputs.items():
                put(handle, "value", float(getattr(design.material, name)))
            put(self.undo_btn, "disabled", not self.state.can_undo())
            put(self.redo_btn, "disabled", not self.state.can_redo())
            put(self.target_dd, "value", self._target_choice(design.target))
            put(self.target_dd, "hint", self._target_hint(design.target))
        finally:
            self._syncing = False

    @staticmethod
    def _target_label(target) -> str:
        """The target's name as the GUI panel shows it (ov.display_name: a long cut-patch name loses its middle)."""
        if target is None:
            return "target"
        # markdown: a name's "_" and "*" are text, not emphasis ("calf_-0_-0" must not lose its underscores)
        return re.sub(r"([\\`*_\[\]<>~|#])", r"\\\1", ov.display_name(target.name))

    def _target_summary(self, target) -> str:
        """One line on a loaded target for the Target tab, its name shortened for the panel."""
        ext = np.ptp(target.bounds, axis=0)
        return (f"**{self._target_label(target)}**: {target.n_faces} faces, area {target.area:.0f} mm², "
                f"extent {ext[0]:.1f} × {ext[1]:.1f} × {ext[2]:.1f} mm")

    def _target_hint(self, ref: dict | None) -> str:
        """The Target dropdown's hover text: an uploaded or cut target's full file name (the panel shows it
        shortened), then what the list holds."""
        if ref is None or self._target_choice(ref) != UPLOADED:
            return TARGET_HINT
        return f"current target: {Path(ref['path']).name}. {TARGET_HINT}"

    def _target_choice(self, ref: dict | None) -> str:
        """Target dropdown entry of a target reference."""
        if ref is None:
            return NO_TARGET
        if self._shipped_keys is None:  # resolving the shipped paths costs file-system calls: once
            self._shipped_keys = {ov.ref_key(ov.target_ref(t.path)): name for name, t in self.shipped.items()}
        return self._shipped_keys.get(ov.ref_key(ref), UPLOADED)

    # ------------------------------------------------------------------ edits from the scene
    def click_cell(self, *cell) -> bool:
        """Apply the current tool to one cell as a single click; returns True if the design changed.

        ``cell`` is a cell id ``(p,)``, a sheet's ``(i, j)`` or ``(face, row, col)``.
        """
        tool, mirror = self.tool.value if self.server else "Toggle", self.mirror.value if self.server else "none"
        st = self.state
        with st.lock:
            p = st.cell_id(*cell)
            if tool == "Toggle":
                return st.toggle_cell(p, mirror)
            if tool == "Paint snags":
                return st.paint([p], True, mirror)
            if tool == "Erase snags":
                return st.paint([p], False, mirror)
            # rectangle / line: first click sets the anchor, second applies
            if st.pending_anchor is None or st.pending_anchor >= st.design.n_cells:
                st.pending_anchor = p
                self.notify(tool, f"first corner at {self._cell_name(p)}; click the other end", seconds=2.0)
                return False
            a, st.pending_anchor = st.pending_anchor, None
            value = not bool(st.design.theta[a])
            if tool == "Rectangle":
                return st.rectangle(a, p, value, mirror)
            return st.line(a, p, value, mirror)

    def _cell_name(self, p: int) -> str:
        d = self.state.design
        f, r, c = (int(v) for v in d.cell_index().address[p])
        return f"cell ({r}, {c})" if d.is_sheet else f"cell {p} (face {f}, row {r}, col {c})"

    def drag_cell(self, client_id: int, phase: str, cell) -> None:
        """Paint along a drag on the board: the stroke is one undo step.

        ``cell`` is a cell id, a sheet's (i, j), a (face, row, col) or None (pointer off the board).
        Toggle and paint tools paint every cell the pointer crosses (joined by lines within a face, so
        fast drags leave no gaps) with the value chosen at the start; rectangle and line tools apply
        from the start cell to the end cell at release.
        """
        st = self.state
        tool, mirror = self.tool.value, self.mirror.value
        drag = self._drag.get(client_id)
        if cell is not None:
            cell = st.cell_id(*np.atleast_1d(cell))
        if phase == "start" or drag is None:
            if cell is None:
                return
            if tool == "Toggle":
                value = not bool(st.design.theta[cell])
            else:
                value = tool != "Erase snags"
            drag = {"start": cell, "last": cell, "value": value, "tool": tool}
            self._drag[client_id] = drag
            st.pending_anchor = None
            st.begin_stroke()
            if tool in ("Toggle", "Paint snags", "Erase snags"):
                st.paint([cell], value, mirror)
            if phase == "start":
                return
        if phase == "update" and cell is not None:
            if drag["tool"] in ("Toggle", "Paint snags", "Erase snags") and cell != drag["last"]:
                index = st.design.cell_index()
                same_face = index.address[cell, 0] == index.address[drag["last"], 0]
                # across a fold there is no straight board line: paint the new cell alone
                st.paint(line_ids(drag["last"], cell, index) if same_face else [cell], drag["value"], mirror)
            drag["last"] = cell
        if phase == "end":
            self._drag.pop(client_id, None)
            end = cell if cell is not None else drag["last"]
            try:
                if drag["tool"] == "Rectangle":
                    st.rectangle(drag["start"], end, drag["value"], mirror)
                elif drag["tool"] == "Line":
                    st.line(drag["start"], end, drag["value"], mirror)
            finally:
                st.end_stroke()
                self._sync_gui(st.design)

    def load_design_bytes(self, name: str, content: bytes) -> None:
        """Load an uploaded design file; a bad or oversized file raises ValueError and changes nothing."""
        if len(content) > DESIGN_UPLOAD_LIMIT:
            raise ValueError(f"{name}: {len(content)} bytes is larger than the {DESIGN_UPLOAD_LIMIT} byte limit "
                             "for design files")
        design = design_from_json(content, source=name)
        if design.target is not None and not Path(design.target["path"]).is_absolute():
            design = design.replace(target={**design.target, "path": str(self._resolve_target_name(design.target["path"]))})
        self.state.load(design)

    def _resolve_target_name(self, rel: str) -> Path:
        """Where a design's target named relative to the design file is, for a design uploaded without its folder:
        an uploaded target in the work folder, else a shipped one; the work folder's path when neither exists (the
        Target tab then says the file is missing)."""
        candidates = [self.work_dir / "targets" / rel, ov.TARGETS_DIR / rel,
                      self.work_dir / "targets" / Path(rel).name, ov.TARGETS_DIR / Path(rel).name]
        for c in candidates:
            if c.is_file():
                return c
        return candidates[0]

    def export_design_json(self) -> bytes:
        """The design file of the current design, its target named by file name only: the file is portable when the
        target file (:meth:`export_target_file`) is kept beside it."""
        design = self.state.design
        if design.target is not None:
            design = design.replace(target={**design.target, "path": Path(design.target["path"]).name})
        return design_to_json(design).encode()

    def export_target_file(self) -> tuple[str, bytes]:
        """(file name, content) of the design's target file (ValueError without one)."""
        ref = self.state.design.target
        if ref is None:
            raise ValueError("this design has no target to download")
        path = Path(ref["path"])
        try:
            return path.name, path.read_bytes()
        except OSError as exc:
            raise ValueError(f"cannot read the target file {path}: {exc.strerror or exc}") from exc

    def export_rest_shape(self, fmt: str) -> bytes:
        """The last good rest shape as file bytes (mm), written by :func:`snagstudio.export.write_shape`
        (VTU carries per-node kind and displacement fields)."""
        import tempfile

        from snagstudio.export import write_shape

        if fmt not in EXPORT_FORMATS:
            raise ValueError(f"export format {fmt!r} is not one of {', '.join(EXPORT_FORMATS)}")
        if self.shape is None:
            raise ValueError("there is no rest shape yet (the first solve is still running)")
        with tempfile.TemporaryDirectory(prefix="snagstudio-export-") as tmp:
            path = write_shape(self.shape, Path(tmp) / f"rest-shape.{fmt}")
            return path.read_bytes()

    def export_pattern_text(self) -> str:
        """The pattern as text: a sheet's ``#``/``.`` grid, a 3D weave's per-face form (``[face k]`` blocks)."""
        d = self.state.design
        comment = f"Snag Studio pattern ('#' snag), {d.describe()}"
        if d.is_sheet:
            return format_pattern_text(d.pattern, comment=comment)
        import inspect

        from snagstudio.patterns3d import format_face_pattern

        kw = {}
        if "spec" in inspect.signature(format_face_pattern).parameters:
            kw["spec"] = d.weave_spec  # a "[weave cone:7]" line: `snagstudio solve` reads the file without --weave
        return format_face_pattern(d.weave(), d.theta, comment=comment, **kw)

    def export_fabrication(self) -> bytes:
        """The fabrication sheet PDF of the current design (:mod:`snagstudio.fabrication`)."""
        import tempfile

        from snagstudio.fabrication import write_fabrication

        from .state import _to_file_design

        design = self.state.design
        shape = self.shape if self._shape_matches(design) else None
        with tempfile.TemporaryDirectory(prefix="snagstudio-fab-") as tmp:
            paths = write_fabrication(_to_file_design(design), tmp, shape=shape)
            return Path(paths[0]).read_bytes()

    def _shape_matches(self, design: Design) -> bool:
        """True when the shape shown is the rest shape of exactly this design's weave and pattern."""
        sd = self._shape_design
        return (self.shape is not None and sd is not None and sd.weave_key == design.weave_key
                and np.array_equal(sd.theta, design.theta))

    # ------------------------------------------------------------------ target comparison
    def select_target(self, name: str) -> bool:
        """Make a shipped target (or none) the design's target; a scan opens the patch cutter once loaded."""
        if name == NO_TARGET:
            return self.state.set_target(None)
        t = self.shipped.get(name) if hasattr(self, "shipped") else ov.shipped_targets().get(name)
        if t is None:
            raise ValueError(f"no shipped target called {name!r}")
        self._cut_after_load = t.kind == "scan"
        changed = self.state.set_target(ov.target_ref(t.path))
        if not changed and self._cut_after_load:
            self.overlay_worker.request()
        return changed

    def load_target_bytes(self, name: str, content: bytes) -> dict:
        """Check, store and load an uploaded target, then make it the design's target.

        Raises ValueError naming the file (too large, wrong type, unreadable, no triangles, absurd size);
        then nothing changes and no file is kept.
        """
        ov.check_target_upload(name, content, TARGET_UPLOAD_LIMIT)
        folder = self.work_dir / "targets"
        folder.mkdir(parents=True, exist_ok=True)
        path = folder / ov.safe_file_name(name, content)
        existed = path.exists()
        path.write_bytes(content)
        ref = ov.target_ref(path)
        try:
            target = ov.load_target_ref(ref)
        except Exception as exc:
            if not existed:
                path.unlink(missing_ok=True)
            raise ValueError(f"{name}: {exc}") from exc
        self._remember_target(ov.ref_key(ref), target)
        self.state.set_target(ref)
        return ref

    def _remember_target(self, key, target) -> None:
        self._targets.pop(key, None)
        self._targets[key] = target
        while len(self._targets) > TARGET_CACHE:
            self._targets.pop(next(iter(self._targets)))

    def _get_target(self, ref: dict):
        key = ov.ref_key(ref)
        t = self._targets.get(key)
        if t is None:
            t = ov.load_target_ref(ref)
            self._remember_target(key, t)
        return t

    def _overlay_job(self) -> None:
        """Overlay worker: load the design's target when it changed, then measure the shape shown.

        Nothing is computed without a target; a result whose shape was replaced meanwhile is dropped
        (the worker runs again for the new one).
        """
        ref = self.state.design.target
        key = ov.ref_key(ref)
        if key != self._target_key:
            self._target_key, self.target, self.target_error = key, None, None
            self.overlay, self._overlay_for = None, (None, None)
            if ref is not None:
                try:
                    self.target = self._get_target(ref)
                except Exception as exc:  # a missing or broken file: say so, keep the design
                    self.target_error = str(exc)
                    self.notify("Target not loaded", str(exc), color="red", seconds=None)
            self._publish_target_mesh()
            if self._cut_after_load and self.target is not None:
                self._cut_after_load = False
                self.enter_cut_mode()
        shape, target = self.shape, self.target
        version, preset, shape_design = self.shape_version, self._shape_preset, self._shape_design
        if target is None and shape is not None and not self.kernels_warm:
            self._warm_up(shape)
        measured, warm = None, None
        if target is not None and shape is not None and not (self._overlay_for[0] is shape
                                                              and self._overlay_for[1] == key):
            t0 = time.perf_counter()
            warm = self._warm_pose(shape_design, key, preset)
            try:
                overlay = ov.compute_overlay(shape, target, lam=self._lam(), initial=warm)
                error = None
            except ValueError as exc:  # e.g. every cell snagged: no substrate left to compare
                overlay, error = None, str(exc)
            self.kernels_warm = True
            if self.shape is not shape or ov.ref_key(self.state.design.target) != key:
                return  # superseded while measuring; the worker runs again for the newer state
            self.overlay, self._overlay_for = overlay, (shape, key)
            self._overlay_error = error
            if overlay is not None and shape_design is not None:
                self._pose = (shape_design.weave_key, shape_design.material, key, overlay.rotation,
                              overlay.translation)
            self.timings["deviation_s"] = overlay.seconds if overlay is not None else float("nan")
            measured = time.perf_counter() - t0
            if preset == self.worker.final and self._ga_unit_key != self._ga_unit_key_of(shape_design):
                self.alternatives_worker.request()  # time one GA evaluation there (for the estimate)
        t1 = time.perf_counter()
        self._publish_overlay()
        if measured is not None:
            self._emit("overlay", version=version, preset=preset, compute_s=measured,
                       scene_s=time.perf_counter() - t1, warm=warm is not None)

    def _warm_pose(self, design: Design | None, key, preset: str | None):
        """The previous registration pose as a warm start for a ``preview`` shape of the same weave,
        material and target, else None (global search).

        A settled (``final``) shape is always searched globally, so the numbers it shows do not depend
        on the path of edits that led to it; previews, which a newer shape soon replaces, take the
        cheaper refinement.
        """
        pose = self._pose
        if (not self.warm_registration or pose is None or design is None or preset == self.worker.final
                or pose[0] != design.weave_key or pose[1] != design.material or pose[2] != key):
            return None
        return pose[3], pose[4]

    def _warm_up(self, shape) -> None:
        """Overlay worker, once, when the design opens without a target: run the deviation kernels once
        on the first shape, and load the shipped default target into the cache, so choosing a
        target later is not slow."""
        t0 = time.perf_counter()
        try:
            default = ov.default_target_ref()
            if default is not None:
                target = self._get_target(default)  # kept in the cache: choosing it later is instant
                ov.compute_overlay(shape, target, lam=self._lam())
            else:
                ov.warm_up_kernels(shape)
            log.info("deviation kernels ready in %.2f s", time.perf_counter() - t0)
        except Exception:  # warming is an optimisation; a failure here must not hide the design
            log.debug("warming up the deviation kernels failed", exc_info=True)
        self.kernels_warm = True

    def _lam(self) -> float:
        from solver.fitness import DEFAULT_LAMBDA

        h = getattr(self, "ga_inputs", {}).get("lam")
        try:
            v = float(h.value) if h is not None else DEFAULT_LAMBDA
        except (TypeError, ValueError):
            v = DEFAULT_LAMBDA
        return v if np.isfinite(v) and v >= 0 else DEFAULT_LAMBDA

    def _publish_target_mesh(self) -> None:
        """Re-add the target mesh (only when the target changed); its pose follows each registration."""
        if self.server is None:
            return
        with self._scene_lock, self.server.atomic():
            if self._target_handle is not None:
                for h in self._target_handle.values():
                    h.remove()
                self._target_handle = None
            if self._scan_handle is not None and not self.cut_mode:
                self._scan_handle.remove()
                self._scan_handle = None
            if self.target is not None:
                # one handle per view: "through" is a wireframe (the colormap stays readable), "beside" solid
                self._target_handle = {
                    view: self.server.scene.add_mesh_simple(
                        f"/target/{key}", vertices=self.target.vertices.astype(np.float32),
                        faces=self.target.faces.astype(np.int32), color=ov.TARGET_RGB, wireframe=wire,
                        opacity=0.5 if wire else None, side="double", cast_shadow=False, receive_shadow=False,
                        visible=False)
                    for view, key, wire in ((TARGET_VIEWS[0], "through", True), (TARGET_VIEWS[1], "beside", False))}

    def _publish_overlay(self) -> None:
        """Colormap mesh, target pose, legend and numbers from :attr:`overlay` and the Target tab's settings."""
        if self.server is None:
            return
        t0 = time.perf_counter()
        ovl, target = self.overlay, self.target
        show_colour = bool(self.colour_cb.value) and ovl is not None and not self.cut_mode and self._alt_view == 0
        with self._scene_lock, self.server.atomic():
            if ovl is not None and hasattr(self, "_surface_xf"):
                s, off = self._surface_xf
                vmax = ov.colour_scale_max(ovl.normalized, float(self.vmax_in.value or 0.0))
                if show_colour:
                    import trimesh

                    tm = trimesh.Trimesh((s * ovl.nodes + off).astype(np.float32), ovl.triangles, process=False)
                    tm.visual = trimesh.visual.ColorVisuals(tm, vertex_colors=ov.srgb_to_linear(
                        ov.colormap_rgba(ovl.normalized, vmax)))
                    # re-adding under the same name replaces the node; keep only the newest handle
                    self._overlay_handle = self.server.scene.add_mesh_trimesh(
                        "/target/deviation", tm, cast_shadow=False, receive_shadow=False)
                    # drawn in place of the substrate, so it takes the substrate's clicks
                    self._overlay_handle.on_click(self._guard(self._on_surface_click))
                elif self._overlay_handle is not None:
                    self._overlay_handle.visible = False
                if self._target_handle is not None:
                    wxyz, pos = ov.registered_pose(ovl.rotation, ovl.translation, s, off)
                    for view, h in self._target_handle.items():
                        h.wxyz = tuple(wxyz)
                        h.position = tuple(pos + (ov.BESIDE_OFFSET if view == TARGET_VIEWS[1] else 0.0))
                        h.scale = s
                        h.visible = view == self.target_view.value and not self.cut_mode
                if vmax != self._legend_vmax:  # the auto scale follows the largest δ/L̄: often unchanged
                    self.legend_html.content = ov.legend_html(vmax)
                    self.design_legend_html.content = self.legend_html.content
                    self._legend_vmax = vmax
                _assign_changed(self.legend_html, "visible", show_colour)
                _assign_changed(self.design_legend_html, "visible", show_colour)
                warning = self._fit_warning()
                _assign_changed(self.fit_md, "content", warning)
                _assign_changed(self.fit_md, "visible", bool(warning))
                self.target_md.content = "\n\n".join(
                    [t for t in (warning, ov.overlay_markdown(ovl, self._target_label(target))) if t])
            else:
                if self._overlay_handle is not None:
                    self._overlay_handle.visible = False
                for h in (self._target_handle or {}).values():
                    h.visible = False
                self.legend_html.visible = False
                self.design_legend_html.visible = False
                self.fit_md.visible = False
                if self.target_error:
                    self.target_md.content = f"**Target not loaded**: {self.target_error}"
                elif self.state.design.target is None:
                    self.target_md.content = "no target: choose one above or upload a scan"
                elif target is not None and getattr(self, "_overlay_error", None):
                    self.target_md.content = f"{self._target_summary(target)}\n\nno deviation: {self._overlay_error}"
                elif target is not None:
                    self.target_md.content = f"{self._target_summary(target)}\n\nmeasuring…"
                else:
                    self.target_md.content = "loading the target…"
            sub = self._surface.get("substrate")
            if sub is not None:
                sub.visible = not show_colour and not self.cut_mode and len(self._surface_faces.get("substrate", ())) > 0
        self.timings["overlay_scene_s"] = time.perf_counter() - t0

    # -- patch cutting
    def enter_cut_mode(self) -> None:
        """Show the whole target in place of the shape; a click on it cuts a sheet-sized patch."""
        if self.target is None:
            raise ValueError("load a target first: there is nothing to cut a patch from")
        target = self.target
        s, pos = ov.scan_placement(target.vertices, layout_of(self.state.design).surface_centre)
        self._scan_xf = (s, pos)
        self.cut_mode = True
        with self._scene_lock, self.server.atomic():
            self._scan_handle = self.server.scene.add_mesh_simple(
                "/target/scan", vertices=target.vertices.astype(np.float32), faces=target.faces.astype(np.int32),
                color=ov.TARGET_RGB, side="double", scale=s, position=tuple(pos), cast_shadow=False,
                receive_shadow=False)
            self._scan_handle.on_click(self._guard(self._on_scan_click))
            for h in self._surface.values():
                h.visible = False
            self.cut_btn.visible = False
            self.cut_cancel_btn.visible = True
        self._publish_overlay()
        self.notify("Cut a patch", f"click a point on {target.name}: the patch is "
                    f"{self.patch_size():.1f} mm square (the sheet)", seconds=5.0)

    def exit_cut_mode(self) -> None:
        self.cut_mode = False
        with self._scene_lock, self.server.atomic():
            if self._scan_handle is not None:
                self._scan_handle.remove()
                self._scan_handle = None
            for name, h in self._surface.items():
                h.visible = len(self._surface_faces.get(name, ())) > 0
            self.cut_btn.visible = True
            self.cut_cancel_btn.visible = False
        self._publish_overlay()

    def patch_size(self) -> float:
        """Side of a patch for the current weave, mm: a sheet's longer side, a 3D weave's longest extent."""
        d = self.state.design
        pts = np.asarray(d.weave().points)
        return float((pts.max(axis=0) - pts.min(axis=0)).max() * d.material.a)

    def scan_point_from_ray(self, origin, direction) -> np.ndarray | None:
        """Point of the target (mm, its own frame) under a scene ray in cut mode, None on a miss."""
        if self.target is None:
            return None
        s, pos = self._scan_xf
        o = (np.asarray(origin, dtype=np.float64) - pos) / s  # uniform scale, no rotation: directions keep
        return ov.pick_mesh_point(self.target.vertices, self.target.faces, o, direction)

    def cut_patch_at(self, point) -> dict:
        """Cut a patch of the target around a point (mm), store it and make it the design's target."""
        from snagstudio.targets import cut_patch, save_mesh

        if self.target is None:
            raise ValueError("there is no target to cut a patch from")
        source = self.target
        patch = cut_patch(source, point, size=self.patch_size())
        folder = self.work_dir / "patches"
        folder.mkdir(parents=True, exist_ok=True)
        c = np.round(patch.center, 1)
        path = folder / f"{source.name}_patch_{c[0]:g}_{c[1]:g}_{c[2]:g}_{patch.size:g}mm.ply"
        save_mesh(path, patch.vertices, patch.faces)
        ref = ov.target_ref(path)
        self._remember_target(ov.ref_key(ref), ov.load_target_ref(ref))
        if self.cut_mode:
            self.exit_cut_mode()
        self.state.set_target(ref)
        return ref

    def _on_scan_click(self, ev) -> None:
        p = self.scan_point_from_ray(ev.ray_origin, ev.ray_direction)
        if p is None:
            return
        client = ev.client

        def cut() -> None:
            try:
                ref = self.cut_patch_at(p)
                self.notify("Patch cut", Path(ref["path"]).name, client=client, color="green")
            except Exception as exc:
                self._report(exc, ev)

        threading.Thread(target=cut, name="snagstudio-cut", daemon=True).start()

    # ------------------------------------------------------------------ inverse design
    def ga_params(self) -> GAParams:
        """GA settings from the Inverse tab (ValueError naming a bad one)."""
        vals = {}
        for name, label, _step in GA_FIELDS:
            v = self.ga_inputs[name].value
            if name in ("population", "generations", "elites", "seed", "workers"):
                if v is None or float(v) != int(v):
                    raise ValueError(f"GA setting {label} must be a whole number, got {v!r}")
                v = int(v)
            else:
                v = float(v)
            vals[name] = v
        p = GAParams(**vals)
        p.check()
        return p

    def ga_estimate(self, params: GAParams | None = None) -> tuple[int, float | None]:
        """(solves, seconds) a GA run with ``params`` needs at most: generation 0 scores the whole population and
        each later one all but the elites (the cache of repeated patterns only lowers this); seconds from the last
        final solve and deviation of the design on the same weave, shared among the workers (None before one)."""
        p = params or self.ga_params()
        solves = int(p.population) + int(p.generations) * max(int(p.population) - int(p.elites), 0)
        fs = self._final_seconds
        if fs is None or fs[0] != self.state.design.weave_key:
            return solves, None
        workers = int(p.workers) or default_workers()
        return solves, solves * fs[1] / max(1, min(workers, int(p.population)))

    def _show_ga_estimate(self) -> None:
        if self.server is None or not hasattr(self, "ga_estimate_md"):
            return
        try:
            p = self.ga_params()
            solves, secs = self.ga_estimate(p)
        except ValueError as exc:
            text = f"**check the settings**: {exc}"
        else:
            workers = int(p.workers) or default_workers()
            text = f"Estimate: at most {solves:,} solves".replace(",", " ")
            if secs is None:
                text += " (time: once this weave's rest shape has settled)"
            else:
                text += (f", about {_duration(secs)} with {workers} worker{'s' if workers != 1 else ''} "
                         f"({self._final_seconds[1]:.2g} s per solve and fit on the current design)")
        _assign_changed(self.ga_estimate_md, "content", text)

    def start_ga(self, params: GAParams | None = None):
        """Start a GA run for the current weave, material and target (ValueError: nothing started)."""
        params = params or self.ga_params()
        design = self.state.design
        if design.target is None:
            raise ValueError("choose or upload a target first: the GA fits the pattern to it")
        target = self._get_target(design.target)
        self._ga_best_key = None
        out = self.ga.start(params, design.target, (target.vertices, target.faces), design.material,
                            weave=design.weave_spec)
        self._show_ga_status(self.ga.status())
        return out

    def stop_ga(self) -> None:
        self.ga.stop()
        if self.server is not None:
            self.ga_md.content = self.ga_md.content.split("\n\n**stopping**")[0] + "\n\n**stopping** after this generation…"

    def resume_ga(self):
        gens = None
        if hasattr(self, "ga_inputs"):
            gens = int(self.ga_inputs["generations"].value)
        out = self.ga.resume(self._get_target, generations=gens)
        self._ga_best_key = None
        self._show_ga_status(self.ga.status())
        return out

    def apply_ga_best(self) -> bool:
        """Put the run's best pattern into the editor (one undo step); ValueError if it does not fit."""
        st = self.ga.status()
        pattern = st.best_pattern
        if pattern is None:
            raise ValueError("the GA has no best pattern yet")
        with self.state.lock:
            d = self.state.design
            run = self._ga_design(st, pattern)
            if run.weave_key != d.weave_key:
                what = "sheet size" if run.is_sheet and d.is_sheet else "weave"
                raise ValueError(f"the GA's pattern is for the {run.describe()}, the editor has the {d.describe()}; "
                                 f"set the {what} first")
            return self.state.set_pattern(pattern, reason="ga")

    def _ga_design(self, st, pattern) -> Design:
        """The run's pattern as a design on the run's weave (the editor's material)."""
        spec = dict(st.weave_spec or {"kind": "sheet", "M": pattern.shape[0], "N": pattern.shape[1]})
        kind = spec.pop("kind")
        return Design(pattern=pattern, material=self.state.design.material, weave_kind=kind,
                      weave_params=None if kind == "sheet" else spec)

    def _on_ga_generation(self, status) -> None:
        """GA thread, after every generation: progress, plot, and a solve of the best pattern if it changed."""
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
            self.notify("GA failed", status.error, color="red", seconds=8.0)
        else:
            self.notify("GA finished", f"{status.reason}; best fitness {status.fitness or status.best_score:.4g}",
                        color="green")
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
        if h.get("generation"):
            self.ga_plot.data = (np.asarray(h["generation"], dtype=np.float64), np.asarray(h["best"], dtype=np.float64),
                                 np.asarray(h["mean"], dtype=np.float64))
            self.ga_plot.visible = True
        lines = []
        if st.out is not None:
            state = "running" if running else (st.reason or "not finished")
            lines.append(f"**{state}**, generation {max(st.generation, 0)} of {st.max_generations}")
            if h.get("best"):
                solves, req = h["evaluations"][-1], h["requests"][-1]
                hit = 1.0 - solves / req if req else 0.0
                lines.append(f"best fitness {h['best'][-1]:.4g}, {solves} solves, cache hits {hit:.0%}, "
                             f"{h['time'][-1]:.0f} s")
            if st.fitness is not None:
                lines.append(f"final pattern: fitness {st.fitness:.4g} (re-solved, final preset)")
            if st.error:
                lines.append(f"**failed**: {st.error}")
            lines.append(f"`{st.out}`")
        else:
            lines.append(f"no run yet ({default_workers()} cores for workers)")
        self.ga_md.content = "\n\n".join(lines)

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
        """Best-shape worker: draw the GA's best pattern so far behind the board."""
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
                    "/ga/best", vertices=verts, faces=faces, color=(150, 120, 200), side="double",
                    cast_shadow=self.shadows, receive_shadow=self.shadows, visible=visible)
                self._ga_best_label = self.server.scene.add_label(
                    "/ga/label", "GA best", anchor="center-center", font_screen_scale=0.8, visible=visible)
            else:
                self._ga_best_handle.vertices = verts
                self._ga_best_handle.faces = faces
                _assign_changed(self._ga_best_handle, "visible", visible)
                _assign_changed(self._ga_best_label, "visible", visible)
            top = verts.max(axis=0)
            self._ga_best_label.position = (float(verts[:, 0].mean()), float(verts[:, 1].mean()), float(top[2]) + 0.08)
            st = self.ga.status()
            self._ga_best_label.text = f"GA best ({int(res.design.pattern.sum())} snags, L = {st.best_score:.3g})"

    # ------------------------------------------------------------------ reactions
    def _on_design_change(self, design: Design, reason: str) -> None:
        """Listener of every committed edit: redraw the board now, solve in the background.

        The board and the GUI are updated before the solver is woken: once the solver thread runs it
        competes for the GIL, and the click's own few milliseconds would stretch several-fold.
        """
        if self.server is not None:
            self._rebuild_board()
            if self.state._stroke_start is None:  # mid-stroke the buttons are updated at the stroke's end
                self._sync_gui(design)
            if self._ga_best_handle is not None:
                self._show_ga_best()
        self.worker.submit(design, self.state.version)
        if ov.ref_key(design.target) != self._target_key:
            self.overlay_worker.request()  # load the new target (or drop the old one) off this thread

    def _blocks_of(self, design: Design) -> tuple[np.ndarray, int]:
        """Snag blocks of a design's pattern ((P,) int, -1 for substrate; count), cached for the last few
        patterns: the board and the solve statistics both need them."""
        key = (design.weave_key, design.theta.tobytes())
        hit = self._blocks_cache.get(key)
        if hit is None:
            from solver.snags import snag_blocks

            block, n = snag_blocks(design.weave(), design.theta)
            hit = (np.asarray(block).reshape(-1), int(n))
            self._blocks_cache[key] = hit
            while len(self._blocks_cache) > 8:
                self._blocks_cache.pop(next(iter(self._blocks_cache)))
        return hit

    def _rebuild_board(self, full: bool = False) -> None:
        """Board squares (re-added only when the weave changes), colours, outlines, block numbers and
        face titles. A 3D weave's faces lie side by side, each its own small grid, as on the fabrication sheet.

        Nothing is done when the weave and pattern are those already drawn (a material or target edit),
        and only changed outlines and labels are sent; ``full=True`` redraws everything (the reference).
        """
        srv = self.server
        design = self.state.design
        layout = layout_of(design)
        drawn = (design.weave_key, layout.h, design.theta.tobytes())
        if not full and drawn == self._board_drawn:
            return
        block, n_blocks = self._blocks_of(design)
        P = design.n_cells
        put = _assign if full else _assign_changed
        with self._scene_lock, srv.atomic():
            if full or self._board_key != (design.weave_key, layout.h):
                h = layout.h
                sq = np.array([[-0.46, -0.46, 0], [0.46, -0.46, 0], [0.46, 0.46, 0], [-0.46, 0.46, 0]]) * [h, h, 1]
                # instance k is cell k of the weave, so a click's instance_index is the cell id
                self.board = srv.scene.add_batched_meshes_simple(
                    "/board/cells", vertices=sq.astype(np.float32), faces=np.array([[0, 1, 2], [0, 2, 3]], np.int32),
                    batched_wxyzs=np.tile([1.0, 0, 0, 0], (P, 1)),
                    batched_positions=layout.cell_centres().astype(np.float32),
                    batched_colors=sc.board_colors(block), side="double", cast_shadow=False, receive_shadow=False,
                    lod="off",
                )
                self.board.on_click(self._guard(self._on_board_click))
                self.board.on_drag("left")(self._guard(self._on_board_drag))
                self._board_key = (design.weave_key, layout.h)
                self.layout = layout
                self._outline = None
                for lab in self._face_labels:
                    lab.remove()
                self._face_labels = []
                for f, x, y in layout.face_titles:
                    xy = np.array([x, y]) * layout.h + layout.board_origin[:2]
                    self._face_labels.append(srv.scene.add_label(
                        f"/board/faces/{f}", f"face {f}", position=(float(xy[0]), float(xy[1]), 0.01),
                        anchor="center-center", font_screen_scale=0.8))
            else:
                self.layout = layout
                self.board.batched_colors = sc.board_colors(block)
            grid_block = layout.on_board(block)
            seg = sc.block_outline_segments(grid_block)
            if full or self._outline is None or not np.array_equal(seg, self._outline):
                if len(seg):
                    pts = np.concatenate([seg * layout.h, np.full(seg.shape[:2] + (1,), 0.002)], axis=2)
                    pts[..., :2] += layout.board_origin[:2]
                    srv.scene.add_line_segments("/board/outline", points=pts.astype(np.float32), colors=(20, 20, 20),
                                                thickness=0.006 * layout.h * max(layout.M, layout.N) / 9)
                else:
                    srv.scene.add_line_segments("/board/outline", points=np.zeros((1, 2, 3), np.float32),
                                                colors=(20, 20, 20), visible=False)
                self._outline = seg
            pos = sc.block_label_positions(grid_block, n_blocks)
            # block numbers are the fabrication sheet's (first cell, row-major); sized in the scene, a fraction of
            # a cell, so on any board and at any zoom a number stays within its cell
            label_h = BLOCK_LABEL_HEIGHT * layout.h
            for k in range(len(self._labels), n_blocks):
                self._labels.append(srv.scene.add_label(f"/board/labels/{k}", str(k + sc.BLOCK_LABEL_BASE),
                                                        anchor="center-center", font_size_mode="scene",
                                                        font_scene_height=label_h))
            for k, lab in enumerate(self._labels):
                if k < n_blocks:
                    xy = pos[k] * layout.h + layout.board_origin[:2]
                    put(lab, "position", (float(xy[0]), float(xy[1]), 0.01))
                    put(lab, "font_scene_height", label_h)
                    put(lab, "visible", True)
                else:
                    put(lab, "visible", False)
        self._board_drawn = drawn

    async def _on_click_message(self, ev) -> None:
        """A message of the click script: queued in arrival order with the camera it was made with.

        Runs on viser's event loop (an ``async`` callback), so the input's value and the camera are read
        before the next message can change them.
        """
        msg = clicks.parse(self.click_input.value)
        if msg is None:
            return
        page, _seq, kind, data = msg
        self._click_pages[ev.client_id] = page
        if kind == "big":
            uuid, size, name = data
            limit, what = self._upload_limits.get(uuid, (TARGET_UPLOAD_LIMIT, "uploads"))
            self._refuse_upload(name, size, limit, what, ev.client)
            return
        if kind != "click":
            return
        offset = data
        cam = ev.client.camera
        origin, direction = clicks.ray_from_offset(cam.position, cam.wxyz, cam.fov, offset)
        self._click_queue.put((origin, direction, ev.client))

    def _refuse_upload(self, name: str, size: int, limit: int, what: str, client) -> None:
        self.upload_refusals += 1
        self.notify("Upload refused", f"{name}: {size} bytes is larger than the {limit} byte ({limit / 2**20:.0f} MB) "
                    f"limit for {what}; nothing was uploaded", client=client, color="red", seconds=None)

    def _on_upload_start(self, client_id: int, message) -> None:
        """viser's upload start message: an oversized file is dropped now (its parts are then ignored)."""
        entry = self._upload_limits.get(message.source_component_uuid)
        if entry is None or message.size_bytes <= entry[0]:
            return
        self.server.gui._current_file_upload_states.pop(message.transfer_uuid, None)
        client = self.server.get_clients().get(client_id)
        self._refuse_upload(message.filename, int(message.size_bytes), entry[0], entry[1], client)

    def _click_loop(self) -> None:
        """Apply the click script's clicks one by one, in the order they were made."""
        while True:
            item = self._click_queue.get()
            if item is None:
                return
            origin, direction, client = item
            try:
                self.click_at_ray(origin, direction)
            except Exception as exc:
                self._report(exc, type("Event", (), {"client": client})())
            finally:
                self.clicks_applied += 1

    def pick_cell(self, origin, direction) -> int | None:
        """The cell under a scene ray: the nearer of the board and the rest shape (substrate, tops and
        walls, whether the plain substrate or the deviation colormap is drawn), None on a miss."""
        hits = []
        layout = getattr(self, "layout", None)
        if layout is not None:
            b = layout.board_cell_from_ray(origin, direction, with_distance=True)
            if b is not None and b[0] < self.state.design.n_cells:
                hits.append((b[1] * float(np.linalg.norm(direction)), b[0]))
        shape, shape_design = self.shape, self._shape_design
        if shape is not None and hasattr(self, "_surface_xf") and shape_design is not None \
                and shape_design.weave_key == self.state.design.weave_key:
            s, off = self._surface_xf
            h = sc.pick_surface_cell(shape, s, off, origin, direction, with_distance=True)
            if h is not None:
                hits.append((h[1] * float(np.linalg.norm(direction)), h[0]))
        return min(hits)[1] if hits else None

    def click_at_ray(self, origin, direction) -> bool:
        """A click along a scene ray: the current tool on the cell under it; True if the design changed.
        Nothing happens in cut mode (the scan takes the click) or off the board and the shape."""
        if self.cut_mode:
            return False
        with self.state.lock:
            cell = self.pick_cell(origin, direction)
            if cell is None:
                return False
            return self.click_cell(cell)

    def _on_board_click(self, ev) -> None:
        if getattr(ev, "client_id", None) in self._click_pages:
            return  # this page's click script sent the click already, unthrottled
        k = ev.instance_index
        if k is None:  # first click without hover comes without an index (viser-notes): use the ray
            cell = self.layout.board_cell_from_ray(ev.ray_origin, ev.ray_direction)
        else:
            cell = int(k)
        if cell is not None and cell < self.state.design.n_cells:
            self.click_cell(cell)

    def _on_board_drag(self, ev) -> None:
        cam = np.asarray(ev.client.camera.position, dtype=np.float64)
        # end_position lies on a camera-aligned plane; the ray from the camera through it finds the board cell
        cell = self.layout.board_cell_from_ray(cam, np.asarray(ev.end_position) - cam)
        if cell is None and ev.phase == "start" and ev.instance_index is not None:
            cell = int(ev.instance_index)
        with self.state.lock:
            if cell is not None and cell >= self.state.design.n_cells:
                cell = None  # the board was rebuilt for another weave under the pointer
            self.drag_cell(ev.client_id, ev.phase, cell)

    def _on_surface_click(self, ev) -> None:
        """Ray-pick on the rest shape: the hit triangle's cell (a wall's marked cell), for any weave."""
        if getattr(ev, "client_id", None) in self._click_pages:
            return  # this page's click script sent the click already, unthrottled
        shape, shape_design = self.shape, self._shape_design
        if shape is None:
            return
        s, off = self._surface_xf
        cell = sc.pick_surface_cell(shape, s, off, ev.ray_origin, ev.ray_direction)
        if cell is None:
            return
        with self.state.lock:
            if shape_design is None or shape_design.weave_key != self.state.design.weave_key:
                return  # the shape shown belongs to an older weave
            self.click_cell(cell)

    # ------------------------------------------------------------------ solve results
    def _on_solve_result(self, res: SolveResult) -> None:
        """Worker thread: show a new rest shape, or a failure message while keeping the last good shape."""
        self.last_result = res
        if res.error is not None:
            self._set_stats(res, failed=True)
            self.notify("Solve failed", f"{res.preset}: {res.error} (showing the last good shape)", color="red")
            return
        t0 = time.perf_counter()
        self.shape, self.shape_version, self._shape_design = res.shape, res.version, res.design
        self._shape_preset = res.preset
        self._alt_view = 0  # a new shape is drawn as its rest shape
        if self.server is not None:
            self._update_surface(res.shape, res.design)
            if self._framed_weave != res.design.weave_key:  # the app's first shape, or a new weave's
                self._framed_weave = res.design.weave_key
                self.frame_view()
        self.timings = {"solve_s": res.seconds, "scene_s": time.perf_counter() - t0}
        self.results_published += 1
        self._set_stats(res, failed=False)
        self._publish_alternatives()  # the note of the last shape goes; the new one's follows if it has one
        if res.preset == self.worker.final and (getattr(res.shape, "stats", None) or {}).get("switches"):
            self.alternatives_worker.request()
        if self.state.design.target is not None or not self.kernels_warm:
            # deviation only when there is a target to show it against (or, once, to warm its kernels)
            self.overlay_worker.request()
        self._emit("shape", version=res.version, preset=res.preset, solve_s=res.seconds,
                   scene_s=time.perf_counter() - t0)

    def _update_surface(self, shape, design: Design) -> None:
        layout = layout_of(design)
        nodes = np.asarray(shape.nodes)
        s, off = layout.surface_transform(nodes, np.asarray(shape.node_kind))
        self._surface_xf = (s, off)
        verts = (s * nodes + off).astype(np.float32)
        parts = sc.surface_parts(shape)
        colours = {"substrate": sc.SUBSTRATE_RGB, "top": sc.TOP_RGB, "wall": sc.WALL_RGB}
        with self._scene_lock, self.server.atomic():
            for name, faces in parts.items():
                h = self._surface.get(name)
                if len(faces) == 0:
                    if h is not None:
                        _assign_changed(h, "visible", False)
                    continue
                if h is None:
                    h = self.server.scene.add_mesh_simple(
                        f"/surface/{name}", vertices=verts, faces=faces, color=colours[name], side="double",
                        cast_shadow=self.shadows, receive_shadow=self.shadows)
                    h.on_click(self._guard(self._on_surface_click))
                    self._surface[name] = h
                else:
                    # only what changed goes over the wire: faces only when the snag topology changed
                    h.vertices = verts
                    if not np.array_equal(self._surface_faces.get(name), faces):
                        h.faces = faces
                    _assign_changed(h, "visible", not self.cut_mode
                                    and not (name == "substrate" and self._substrate_covered()))
                self._surface_faces[name] = faces
                if self.cut_mode:
                    _assign_changed(h, "visible", False)

    def _substrate_covered(self) -> bool:
        """True while the deviation colormap is drawn in place of the plain substrate (until it is replaced)."""
        return (self.server is not None and self.overlay is not None and self.target is not None
                and bool(self.colour_cb.value) and self._alt_view == 0)

    def _fit_warning(self) -> str:
        """ov.fit_warning for the target and the shape shown, kept per (target, weave, pitch)."""
        target, shape, design = self.target, self.shape, self._shape_design
        if target is None or shape is None or design is None:
            return ""
        key = (self._target_key, design.weave_key, float(design.material.a))
        if self._fit_for != key:
            name = self._target_label(target) if getattr(target, "name", None) else "the target"
            self._fit_text = ov.fit_warning(target, shape, design.n_cells * float(design.material.a) ** 2, name)
            self._fit_for = key
        return self._fit_text

    # ------------------------------------------------------------------ view
    def scene_points(self) -> np.ndarray:
        """(K, 3) float, scene units: the board's cell corners, the rest shape's nodes and, while shown, the GA's best
        shape (what a view frames)."""
        layout = self.layout
        c = layout.cell_centres()
        pts = [c + [sx * 0.5 * layout.h, sy * 0.5 * layout.h, 0] for sx in (-1, 1) for sy in (-1, 1)]
        shape = self.shape
        if shape is not None and hasattr(self, "_surface_xf"):
            s, off = self._surface_xf
            pts.append(s * np.asarray(shape.nodes) + off)
        if self._ga_best_handle is not None and self._ga_best_handle.visible:
            pts.append(np.asarray(self._ga_best_handle.vertices, dtype=np.float64))
        return np.concatenate(pts)

    def camera_pose(self, aspect: float, fov: float) -> tuple[np.ndarray, np.ndarray]:
        """(position, look_at) that show :meth:`scene_points` whole, seen from the front above, left of the GUI
        panel, for a view of ``aspect`` (width / height) and vertical field of view ``fov`` (radians)."""
        pts = self.scene_points()
        lo, hi = pts.min(axis=0), pts.max(axis=0)
        centre = 0.5 * (lo + hi)
        d = FRAME_DIRECTION / np.linalg.norm(FRAME_DIRECTION)
        right = np.cross(d, [0.0, 0.0, 1.0])
        right /= np.linalg.norm(right)
        up = np.cross(right, d)
        rel = pts - centre
        cx, cy, cz = rel @ right, rel @ up, rel @ d
        tv = np.tan(0.5 * fov) / FRAME_MARGIN
        th = tv * max(aspect, 0.1)
        # the nearest camera distance at which every point is in view, left of the panel (which covers
        # the canvas's right part): |x| / (D + z) <= th (1 - f), |y| / (D + z) <= tv
        dist = float(max(np.max(np.abs(cx) / (th * (1.0 - FRAME_PANEL_FRACTION)) - cz), np.max(np.abs(cy) / tv - cz),
                         1e-3))
        # the scene's centre goes to the middle of the part left of the panel
        look = centre + FRAME_PANEL_FRACTION * dist * th * right
        return look - dist * d, look

    def frame_view(self, clients=None) -> None:
        """Point the camera of ``clients`` (default: every page, and the pose new pages open with) at the board
        and the shape."""
        if self.server is None:
            return
        if clients is None:
            pos, look = self.camera_pose(16 / 9, float(self.server.initial_camera.fov))
            self.server.initial_camera.position = tuple(pos)
            self.server.initial_camera.look_at = tuple(look)
            clients = list(self.server.get_clients().values())
        for client in clients:
            try:
                cam = client.camera
                aspect, fov = float(cam.aspect), float(cam.fov)
            except (AssertionError, AttributeError):  # the page has not reported its camera yet
                continue
            pos, look = self.camera_pose(aspect, fov)
            with client.atomic():
                cam.up_direction = (0.0, 0.0, 1.0)
                cam.position = tuple(pos)
                cam.look_at = tuple(look)  # after position: setting the position moves look_at along
        self.frames += 1

    # ------------------------------------------------------------------ other stable states, GA unit of work
    def _background_job(self) -> None:
        self._alternatives_job()
        self._time_ga_unit()

    @staticmethod
    def _ga_unit_key_of(design: Design | None):
        if design is None:
            return None
        return design.weave_key, design.material, ov.ref_key(design.target)

    def _time_ga_unit(self) -> None:
        """Time what one GA evaluation does, a final solve from scratch and its fit to the target, on the design
        shown: once per weave, material and target (the pattern changes it less than the weave does)."""
        design, target = self._shape_design, self.target
        key = self._ga_unit_key_of(design)
        if key is None or target is None or key == self._ga_unit_key or self._shape_preset != self.worker.final:
            return
        t0 = time.perf_counter()
        shape = solve_design(design, "final")  # what the GA runs (never the editor's stand-in solver of a test)
        ov.compute_overlay(shape, target, lam=self._lam())
        self._final_seconds = (design.weave_key, time.perf_counter() - t0)
        self._ga_unit_key = key
        self._show_ga_estimate()

    def _alternatives_job(self) -> None:
        """Alternatives worker: the other states of the settled shape shown (solver.RestShape.alternatives,
        a few extra solves), then the note and the viewer; dropped when a newer shape came meanwhile."""
        shape = self.shape
        if shape is None or self._shape_preset != self.worker.final or not (shape.stats or {}).get("switches"):
            return
        alts = list(shape.alternatives)
        if self.shape is not shape:
            return
        self.alternatives = (shape, alts)
        self._publish_alternatives()

    @staticmethod
    def _alternative_label(k: int, a) -> str:
        if k == 0:
            return "rest shape"
        return f"{k}. {a.name} ({'stable' if a.stable else 'unstable'}, ΔΠ = {a.margin:+.3g} N·mm)"

    @staticmethod
    def alternatives_note(alts) -> str:
        """The Design tab's note on a pattern with several states (``alts``: list of Alternative, rest shape first),
        '' for none."""
        if len(alts) < 2:
            return ""
        stable = sum(a.mirror_images for a in alts if a.stable)
        mirror = " (mirror images of each other)" if alts[0].mirror_images > 1 and stable == alts[0].mirror_images else ""
        parts = [f"**This pattern has {stable} stable shape{'s' if stable != 1 else ''}**{mirror}"]
        for a in alts[1:]:
            if a.name == "left equilibrium" and not a.stable:
                parts.append(f"its symmetric state is unstable by ΔΠ = {a.margin:.3g} N·mm")
            elif a.stable:
                parts.append(f"another stable state lies ΔΠ = {a.margin:+.3g} N·mm from the rest shape")
        return "; ".join(parts) + ". View each below."

    def _publish_alternatives(self) -> None:
        if self.server is None:
            return
        shape, alts = self.alternatives
        if shape is not self.shape:
            alts = []
        note = self.alternatives_note(alts)
        options = tuple(self._alternative_label(k, a) for k, a in enumerate(alts)) or ("rest shape",)
        self._syncing = True
        try:
            with self.server.atomic():
                if tuple(self.alt_dd.options) != options:
                    self.alt_dd.options = options
                want = options[self._alt_view] if self._alt_view < len(options) else options[0]
                if self.alt_dd.value != want:
                    self.alt_dd.value = want
                _assign_changed(self.alt_md, "content", note)
                _assign_changed(self.alt_md, "visible", bool(note))
                _assign_changed(self.alt_dd, "visible", bool(note))
        finally:
            self._syncing = False

    def view_alternative(self, label: str) -> None:
        """Draw the alternative named ``label`` (an option of the viewer) on the surface, in the rest shape's
        place; the deviation colormap, which measures the rest shape, is hidden meanwhile."""
        shape, alts = self.alternatives
        labels = [self._alternative_label(k, a) for k, a in enumerate(alts)]
        if shape is not self.shape or label not in labels:
            raise ValueError(f"no stable shape {label!r} for the pattern shown")
        k = labels.index(label)
        self._alt_view = k
        s, off = self._surface_xf
        verts = (s * np.asarray(alts[k].nodes) + off).astype(np.float32)
        with self._scene_lock, self.server.atomic():
            for name in ("substrate", "top", "wall"):
                h = self._surface.get(name)
                if h is not None:
                    h.vertices = verts
        self._publish_overlay()

    def _set_stats(self, res: SolveResult, failed: bool) -> None:
        if self.server is None:
            return
        if failed:
            text = f"**Solve failed** ({res.preset}): {res.error}\n\nShowing the last good shape."
        else:
            stats = getattr(res.shape, "stats", {}) or {}
            lines = [f"**{res.design.describe()}**, {res.preset} in {res.seconds * 1e3:.0f} ms, "
                     f"energy {float(res.shape.energy):.4g} N·mm"]
            if stats.get("stand_in"):
                lines.append("(stand-in: trivial shape, solver.solve not available)")
            for key in ("iterations", "increments"):
                if key in stats:
                    lines.append(f"{key}: {stats[key]}")
            hist = stats.get("residual_history") or stats.get("residuals")
            if hist is not None and len(hist):
                lines.append(f"final residual: {float(np.asarray(hist).ravel()[-1]):.2e}")
            strain = stats.get("max_bar_strain")
            if strain is not None:
                from solver.morph import LARGE_STRAIN

                line = f"largest bar strain: {100 * float(strain):.1f} %"
                if strain > LARGE_STRAIN:
                    # the bar & hinge model is calibrated for thin ribbons at small strains
                    line += (f" (**above {100 * LARGE_STRAIN:.0f} %**: ribbons thick for their pitch; the model "
                             "assumes small strains, so read this shape as qualitative)")
                lines.append(line)
            n = self._blocks_of(res.design)[1]
            lines.append(f"{int(res.design.pattern.sum())} snag cells in {n} blocks")
            text = "\n\n".join(lines)
        self.stats_md.content = text

    # ------------------------------------------------------------------ morph animation
    def play_morph(self, seconds: float = 1.5, fps: float = 20.0) -> None:
        """Animate the trivial shape turning into the rest shape on a background thread."""
        shape = self.shape
        if shape is None or "substrate" not in self._surface:
            raise ValueError("there is no rest shape to animate yet")
        frames = sc.morph_frames(shape.trivial_nodes, shape.nodes, int(seconds * fps))
        s, off = self._surface_xf
        handles = [self._surface[k] for k in ("substrate", "top", "wall") if k in self._surface]

        def run() -> None:
            for f in frames:
                if self._morph_stop.is_set() or self.shape is not shape:
                    return
                v = (s * f + off).astype(np.float32)
                with self._scene_lock, self.server.atomic():
                    for h in handles:
                        h.vertices = v
                time.sleep(1.0 / fps)

        threading.Thread(target=run, name="snagstudio-morph", daemon=True).start()


def main(host: str = "127.0.0.1", port: int = 8080, design: str | None = None, autosave: str | None = None,
         no_autosave: bool = False, resume: bool = False, shadows: bool = True, target: str | None = None,
         no_target: bool = False) -> int:
    """Start Snag Studio and serve until interrupted.

    Args:
        host: Interface to bind; 127.0.0.1 keeps the app private to this machine.
        port: TCP port (0 picks a free one).
        design: A design JSON file to open (default: 9 x 9 Mylar sheet).
        autosave: Autosave file (default: $XDG_STATE_HOME/snagstudio/autosave.json).
        no_autosave: Turn autosave off.
        resume: Open the autosaved design instead of the default one.
        shadows: Render shadows (turn off for tests and software GL).
        target: Target surface file to open with (checked before the server starts).
        no_target: Open without a target.
    """
    from .state import default_design, load_design

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    import multiprocessing

    try:  # GA worker processes must not be forked from a server full of threads
        multiprocessing.set_start_method("forkserver")
    except (RuntimeError, ValueError):
        pass
    autosave_path = None if no_autosave else Path(autosave) if autosave else default_autosave_path()
    start = None
    if design is not None:
        start = load_design(design)
    elif resume and autosave_path is not None and autosave_path.exists():
        start = load_design(autosave_path)
    elif autosave_path is not None and autosave_path.exists():
        # keep the previous session's work: it would be overwritten by the first autosave
        backup = autosave_path.with_name(autosave_path.stem + ".previous.json")
        os.replace(autosave_path, backup)
        log.info("previous autosave kept as %s (open it with --design)", backup)
    if target is not None or no_target:
        base = start if start is not None else default_design(target=False)
        ref = None
        if target is not None:
            ref = ov.target_ref(target)
            ov.load_target_ref(ref)  # a bad file stops here with its message, before any server starts
        start = base.replace(target=ref)
    app = SnagStudioApp(design=start, host=host, port=port, autosave_path=autosave_path, shadows=shadows).start()
    t0 = time.perf_counter()
    log.info("warming up: first solve and deviation")
    if not app.wait_ready():
        log.warning("warm-up did not finish; serving anyway")
    log.info("ready after %.1f s", time.perf_counter() - t0)
    print(f"Snag Studio: {app.url}", flush=True)
    try:
        while True:
            time.sleep(1.0)
    except KeyboardInterrupt:
        pass
    finally:
        app.stop()
    return 0
