"""server.py
-------------
The Snag Studio web app on viser: pattern board and live rest shape side by side.

Structure follows viser's examples: GUI controls return handles, callbacks are registered with
``@handle.on_update`` / ``@handle.on_click``, scene handles are updated inside
``server.atomic()``, and heavy work (the solver, registration, a design run) runs on workers
(:mod:`snagstudio.app.solving`, :mod:`snagstudio.app.ga`), never on a callback thread. Every callback is
wrapped so an exception becomes a notification and a log entry instead of reaching viser. All tabs share
one :class:`~snagstudio.app.state.DesignState`, so every tab shows the same design and edits are
serialised under its lock.

:class:`SnagStudioApp` is the app object: its lifecycle, the reactions to edits and solves, and the GUI
panel built from one builder-and-controller class per tab (:mod:`snagstudio.app.tabs`: design, weave,
target, inverse, file) and the 3D view (:mod:`snagstudio.app.view`).
"""

from __future__ import annotations

import functools
import inspect
import logging
import os
import queue
import threading
import time
from pathlib import Path

import numpy as np

from . import clicks
from . import overlay as ov
from .autosave import Autosaver
from .ga import GARun
from .solving import LatestWorker, SolveResult, SolveWorker, solve_design
from .state import Design, DesignState
from .tabs.design import DesignTab
from .tabs.file import FileTab
from .tabs.inverse import InverseTab
from .tabs.target import TargetTab
from .tabs.weave import WeaveTab
from .view import SceneView, layout_of  # noqa: F401  (layout_of: the layout of a design, importable here)
from .widgets import _assign, _assign_changed

log = logging.getLogger("snagstudio.app")

#: error notifications (which stay until closed) a client keeps open at once, the newest
STICKY_KEPT = 2


def default_autosave_path() -> Path:
    base = os.environ.get("XDG_STATE_HOME") or str(Path.home() / ".local" / "state")
    return Path(base) / "snagstudio" / "autosave.json"


class SnagStudioApp(DesignTab, WeaveTab, TargetTab, InverseTab, FileTab, SceneView):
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

    def __init__(
        self,
        design: Design | None = None,
        host: str = "127.0.0.1",
        port: int = 8080,
        autosave_path: str | Path | None = None,
        shadows: bool = True,
        idle_seconds: float = 0.6,
        solve=None,
        work_dir: str | Path | None = None,
    ) -> None:
        self.state = DesignState(design)
        # a temporary folder made here is removed at stop() if nothing was put in it (uploads and GA runs stay)
        self._own_work_dir = work_dir is None and autosave_path is None
        if work_dir is None:
            import tempfile

            work_dir = Path(autosave_path).parent if autosave_path is not None else Path(tempfile.mkdtemp(prefix="snagstudio-"))
        self.work_dir = Path(work_dir)
        self.host, self.port = host, int(port)
        self.shadows = bool(shadows)
        self.autosaver = Autosaver(self.state, autosave_path) if autosave_path is not None else None
        self.worker = SolveWorker(self._on_solve_result, solve=solve or solve_design, idle_seconds=idle_seconds)
        self.server = None
        self._sticky: dict = {}  # client id -> [((title, body), notification handle)] of the open sticky ones
        self._sticky_lock = threading.Lock()  # notifications come from callbacks and worker threads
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
        self.ga_best_worker = SolveWorker(
            self._on_ga_best_shape, solve=solve or solve_design, idle_seconds=0.0, preview="final", final="final"
        )
        self._ga_best_key = None
        self._ga_best_version = 0
        self._ga_best_handle = None
        self._ga_best_label = None
        self._ga_best_weave = None  # weave key of the shape drawn
        self.ga_best_shape = None
        self.state.listeners.append(self._on_design_change)
        if self.autosaver is not None:
            self.state.listeners.append(self.autosaver.mark)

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

    def notify(self, title: str, body: str, client=None, color: str | None = None, seconds: float | None = 4.0) -> None:
        """Show a notification to one client, or to every client when ``client`` is None
        (``seconds=None``: until the user closes it; a client keeps at most :data:`STICKY_KEPT` of those, the
        newest, and one of each text: they sit over the top-left of the view, where the board is)."""
        if self.server is None and client is None:
            return
        clients = [client] if client is not None else list(self.server.get_clients().values())
        for c in clients:
            try:
                if seconds is None:
                    self._add_sticky(c, title, body, color)
                else:
                    c.add_notification(title=title, body=body, auto_close_seconds=seconds, color=color)
            except Exception:  # a tab that just closed must not break the others
                log.debug("notification to a client failed", exc_info=True)

    def _add_sticky(self, client, title: str, body: str, color: str | None) -> None:
        with self._sticky_lock:
            kept = self._sticky.setdefault(getattr(client, "client_id", id(client)), [])
            for i, (text, handle) in enumerate(kept):
                if text == (title, body):  # the same error again (a repeated click): it moves to the newest place
                    del kept[i]
                    handle.remove()
                    break
            kept.append(((title, body), client.add_notification(title=title, body=body, auto_close_seconds=None, color=color)))
            while len(kept) > STICKY_KEPT:
                kept.pop(0)[1].remove()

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
        self.notify(title, str(exc) or type(exc).__name__, client=getattr(event, "client", None), color="red", seconds=None)

    def _build_gui(self) -> None:
        """The GUI panel: one tab per job (``tabs/``), then the click script and the upload limits."""
        gui = self.server.gui
        gui.configure_theme(control_width="medium", show_share_button=False)
        # every click on the 3D view, unthrottled (clicks.py): a hidden input and the script that writes it
        self.click_input = gui.add_text("click queue", "", visible=False)
        self.click_script = gui.add_html("")
        self.click_input.on_update(self._guard(self._on_click_message))
        tabs = gui.add_tab_group()
        with tabs.add_tab("Design"):
            self._build_design_tab(gui)
        with tabs.add_tab("Weave"):
            self._build_weave_tab(gui)
        with tabs.add_tab("Target"):
            self._build_target_tab(gui)
        with tabs.add_tab("Inverse"):
            self._build_inverse_tab(gui)
        with tabs.add_tab("File"):
            self._build_file_tab(gui)
        self._guard_uploads(gui)
        self.click_script.content = clicks.script_html(self.click_input._impl.uuid, {k: v[0] for k, v in self._upload_limits.items()})

    def _sync_gui(self, design: Design, full: bool = False) -> None:
        """Write the design's values into the GUI (after undo, load, ...) without re-triggering edits.

        Only values that differ from what the GUI shows are written (a cell toggle changes at most the
        undo/redo buttons, so it sends nothing else); ``full=True`` writes every value, the plain
        reference the tests compare with.
        """
        put = _assign if full else _assign_changed
        self._syncing = True
        try:
            self._sync_weave_tab(design, put)
            self._sync_design_tab(design, put)
            self._sync_target_tab(design, put)
            self._sync_inverse_tab(design, put)
        finally:
            self._syncing = False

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
        self._emit("shape", version=res.version, preset=res.preset, solve_s=res.seconds, scene_s=time.perf_counter() - t0)

    def _background_job(self) -> None:
        self._alternatives_job()
        self._time_ga_unit()


def main(
    host: str = "127.0.0.1",
    port: int = 8080,
    design: str | None = None,
    autosave: str | None = None,
    no_autosave: bool = False,
    resume: bool = False,
    shadows: bool = True,
    target: str | None = None,
    no_target: bool = False,
) -> int:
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
    from .design import default_design, load_design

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
        # keep what the app autosaved last time: the first autosave would overwrite it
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
