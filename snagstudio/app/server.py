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
import importlib.util
import inspect
import logging
import os
import threading
import time
from pathlib import Path

import numpy as np

from snagstudio.patterns import format_pattern_text

from . import scene as sc
from .solving import SolveResult, SolveWorker, solve_design
from .state import (
    MATERIAL_PRESETS,
    MAX_SHEET,
    MIRRORS,
    Autosaver,
    Design,
    DesignState,
    design_from_json,
    design_to_json,
    line_cells,
)

log = logging.getLogger("snagstudio.app")

TOOLS = ("Toggle", "Paint snags", "Erase snags", "Rectangle", "Line")
MATERIAL_FIELDS = (("E", "E (MPa)"), ("nu", "ν"), ("t", "thickness t (mm)"), ("w", "ribbon width w (mm)"),
                   ("d", "gap d (mm)"), ("C_B", "C_B"), ("C_A", "C_A"))
DESIGN_UPLOAD_LIMIT = 1 << 20  # 1 MB: a 60 x 60 design is ~10 KB
TARGET_UPLOAD_LIMIT = 50 << 20  # viser's websocket message limit
EXPORT_FORMATS = ("stl", "obj", "ply", "vtu", "glb")


def default_autosave_path() -> Path:
    base = os.environ.get("XDG_STATE_HOME") or str(Path.home() / ".local" / "state")
    return Path(base) / "snagstudio" / "autosave.json"


def _has_module(name: str) -> bool:
    try:
        return importlib.util.find_spec(name) is not None
    except (ImportError, ValueError):
        return False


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
    """

    def __init__(self, design: Design | None = None, host: str = "127.0.0.1", port: int = 8080,
                 autosave_path: str | Path | None = None, shadows: bool = True, idle_seconds: float = 0.6,
                 solve=None) -> None:
        self.state = DesignState(design)
        self.host, self.port = host, int(port)
        self.shadows = bool(shadows)
        self.autosaver = Autosaver(self.state, autosave_path) if autosave_path is not None else None
        self.worker = SolveWorker(self._on_solve_result, solve=solve or solve_design, idle_seconds=idle_seconds)
        self.server = None
        self.shape = None  # last good rest shape
        self.shape_version = -1
        self.last_result: SolveResult | None = None
        self.timings: dict[str, float] = {}
        self.results_published = 0
        self._scene_lock = threading.RLock()
        self._syncing = False  # True while the app writes GUI values (their on_update must not edit)
        self._drag: dict[int, dict] = {}
        self._board_shape: tuple[int, int] | None = None
        self._surface_faces: dict[str, np.ndarray] = {}
        self._surface: dict[str, object] = {}
        self._labels: list = []
        self._morph_stop = threading.Event()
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
        self.server.initial_camera.position = (-0.5, -1.05, 1.3)
        self.server.initial_camera.look_at = (-0.5, 0.0, 0.0)
        self.server.initial_camera.up = (0.0, 0.0, 1.0)
        self._build_gui()
        self._rebuild_board()
        self.worker.start()
        if self.autosaver is not None:
            self.autosaver.start()
        self.worker.submit(self.state.design, self.state.version)
        log.info("Snag Studio at http://%s:%d", self.host, self.port)
        return self

    def stop(self) -> None:
        self._morph_stop.set()
        self.worker.stop()
        if self.autosaver is not None:
            self.autosaver.stop()
        if self.server is not None:
            self.server.stop()

    @property
    def url(self) -> str:
        return f"http://{self.host}:{self.port}"

    # ------------------------------------------------------------------ error handling
    def notify(self, title: str, body: str, client=None, color: str | None = None, seconds: float = 4.0) -> None:
        """Show a notification to one client, or to every client when ``client`` is None."""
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
                except Exception as exc:
                    self._report(exc, event)
            return async_wrapper

        @functools.wraps(fn)
        def wrapper(event):
            try:
                return fn(event)
            except Exception as exc:
                self._report(exc, event)
        return wrapper

    def _report(self, exc: Exception, event) -> None:
        log.exception("callback failed")
        title = "Not done" if isinstance(exc, ValueError) else "Error"
        self.notify(title, str(exc) or type(exc).__name__, client=getattr(event, "client", None), color="red")

    # ------------------------------------------------------------------ GUI
    def _build_gui(self) -> None:
        gui = self.server.gui
        g = self._guard
        gui.configure_theme(control_width="medium", show_share_button=False)
        tabs = gui.add_tab_group()
        with tabs.add_tab("Design"):
            gui.add_markdown("**Snag Studio** — click or drag on the board (left) or on the surface (right).")
            self.tool = gui.add_dropdown("Tool", options=TOOLS, initial_value="Toggle")
            self.mirror = gui.add_dropdown("Mirror", options=MIRRORS, initial_value="none",
                                           hint="x: flip across the mid-line along x (i), y: along y (j)")
            self.undo_btn = gui.add_button("Undo", disabled=True)
            self.redo_btn = gui.add_button("Redo", disabled=True)
            self.clear_btn = gui.add_button("Clear")
            self.invert_btn = gui.add_button("Invert")
            self.morph_btn = gui.add_button("Play self-morphing")
            with gui.add_folder("Rest shape"):
                self.stats_md = gui.add_markdown("solving…")
        with tabs.add_tab("Weave"):
            d = self.state.design
            self.size_m = gui.add_number("Cells M (x)", d.shape[0], min=1, max=MAX_SHEET, step=1)
            self.size_n = gui.add_number("Cells N (y)", d.shape[1], min=1, max=MAX_SHEET, step=1)
            self.preset = gui.add_dropdown("Material preset", options=("custom",) + tuple(MATERIAL_PRESETS),
                                           initial_value=self._preset_name(d.material))
            self.mat_inputs = {}
            for name, label in MATERIAL_FIELDS:
                self.mat_inputs[name] = gui.add_number(label, float(getattr(d.material, name)), step=1e-4)
            gui.add_markdown("3D weaves (cone, saddle, column) appear here once the solver provides them.")
        with tabs.add_tab("Target"):
            if _has_module("solver.deviation") and _has_module("snagstudio.targets"):
                gui.add_markdown("Target comparison is available in the solver; this panel is not wired yet.")
            else:
                gui.add_markdown("Target overlay arrives with `solver/deviation.py` and `snagstudio/targets.py`.")
        with tabs.add_tab("Inverse"):
            if _has_module("solver.inverse"):
                gui.add_markdown("The GA is available in the solver; this panel is not wired yet.")
            else:
                gui.add_markdown("GA runs arrive with `solver/inverse.py`.")
        with tabs.add_tab("File"):
            self.save_btn = gui.add_button("Download design (JSON)")
            self.load_up = gui.add_upload_button("Load design (JSON)", mime_type="application/json")
            self.pattern_btn = gui.add_button("Download pattern (text)")
            self.export_fmt = gui.add_dropdown("Rest shape format", options=EXPORT_FORMATS, initial_value="stl")
            self.export_btn = gui.add_button("Download rest shape")
            self.fab_btn = gui.add_button("Download fabrication sheet (PDF)")
            where = self.autosaver.path if self.autosaver is not None else "off"
            self.autosave_md = gui.add_markdown(f"Autosave: `{where}`")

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

        @self.size_m.on_update
        @g
        def _(ev) -> None:
            self._apply_size(ev)

        @self.size_n.on_update
        @g
        def _(ev) -> None:
            self._apply_size(ev)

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
            data = design_to_json(self.state.design).encode()
            ev.client.send_file_download("snag-design.json", data, save_immediately=True)

        @self.pattern_btn.on_click
        @g
        def _(ev) -> None:
            text = format_pattern_text(self.state.design.pattern, comment="Snag Studio pattern ('#' snag)")
            ev.client.send_file_download("snag-pattern.txt", text.encode(), save_immediately=True)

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

    @staticmethod
    def _preset_name(material) -> str:
        for name, m in MATERIAL_PRESETS.items():
            if m == material:
                return name
        return "custom"

    def _apply_size(self, ev) -> None:
        if self._syncing:
            return
        try:
            M, N = int(self.size_m.value), int(self.size_n.value)
            self.state.set_size(M, N)
        except ValueError:
            self._sync_gui(self.state.design)  # put the old size back, then tell the user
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

    def _sync_gui(self, design: Design) -> None:
        """Write the design's values into the GUI (after undo, load, ...) without re-triggering edits."""
        self._syncing = True
        try:
            self.size_m.value = design.shape[0]
            self.size_n.value = design.shape[1]
            self.preset.value = self._preset_name(design.material)
            for name, handle in self.mat_inputs.items():
                handle.value = float(getattr(design.material, name))
            self.undo_btn.disabled = not self.state.can_undo()
            self.redo_btn.disabled = not self.state.can_redo()
        finally:
            self._syncing = False

    # ------------------------------------------------------------------ edits from the scene
    def click_cell(self, i: int, j: int) -> bool:
        """Apply the current tool to board cell (i, j) as a single click; returns True if the design changed."""
        tool, mirror = self.tool.value if self.server else "Toggle", self.mirror.value if self.server else "none"
        st = self.state
        if tool == "Toggle":
            return st.toggle(i, j, mirror)
        if tool == "Paint snags":
            return st.paint([(i, j)], True, mirror)
        if tool == "Erase snags":
            return st.paint([(i, j)], False, mirror)
        # rectangle / line: first click sets the anchor, second applies
        if st.pending_anchor is None:
            st.pending_anchor = (i, j)
            self.notify(tool, f"first corner at cell ({i}, {j}); click the other end", seconds=2.0)
            return False
        a, st.pending_anchor = st.pending_anchor, None
        value = not bool(st.design.pattern[a])
        if tool == "Rectangle":
            return st.rectangle(a, (i, j), value, mirror)
        return st.line(a, (i, j), value, mirror)

    def drag_cell(self, client_id: int, phase: str, cell: tuple[int, int] | None) -> None:
        """Paint along a drag on the board: the stroke is one undo step.

        Toggle and paint tools paint every cell the pointer crosses (joined by lines so fast drags
        leave no gaps) with the value chosen at the start; rectangle and line tools apply from the
        start cell to the end cell at release.
        """
        st = self.state
        tool, mirror = self.tool.value, self.mirror.value
        drag = self._drag.get(client_id)
        if phase == "start" or drag is None:
            if cell is None:
                return
            if tool == "Toggle":
                value = not bool(st.design.pattern[cell])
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
                st.paint(line_cells(drag["last"], cell), drag["value"], mirror)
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
        self.state.load(design)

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

    def export_fabrication(self) -> bytes:
        """The fabrication sheet PDF of the current design (:mod:`snagstudio.fabrication`)."""
        import tempfile

        from snagstudio.fabrication import write_fabrication

        from .state import _to_file_design

        design = self.state.design
        shape = self.shape if self.shape is not None and np.asarray(self.shape.theta).size == design.pattern.size \
            and np.array_equal(np.asarray(self.shape.theta), design.pattern.ravel()) else None
        with tempfile.TemporaryDirectory(prefix="snagstudio-fab-") as tmp:
            paths = write_fabrication(_to_file_design(design), tmp, shape=shape)
            return Path(paths[0]).read_bytes()

    # ------------------------------------------------------------------ reactions
    def _on_design_change(self, design: Design, reason: str) -> None:
        """Listener of every committed edit: redraw the board now, solve in the background."""
        self.worker.submit(design, self.state.version)
        if self.server is None:
            return
        self._rebuild_board()
        if self.state._stroke_start is None:  # mid-stroke the buttons are updated at the stroke's end
            self._sync_gui(design)

    def _rebuild_board(self) -> None:
        """Board squares (re-added only when the sheet size changes), colours, outlines and numbers."""
        srv = self.server
        design = self.state.design
        M, N = design.shape
        block, n_blocks = self.state.blocks()
        layout = sc.Layout.for_sheet(M, N, design.material.a)
        with self._scene_lock, srv.atomic():
            if self._board_shape != (M, N):
                h = layout.h
                sq = np.array([[-0.46, -0.46, 0], [0.46, -0.46, 0], [0.46, 0.46, 0], [-0.46, 0.46, 0]]) * [h, h, 1]
                self.board = srv.scene.add_batched_meshes_simple(
                    "/board/cells", vertices=sq.astype(np.float32), faces=np.array([[0, 1, 2], [0, 2, 3]], np.int32),
                    batched_wxyzs=np.tile([1.0, 0, 0, 0], (M * N, 1)),
                    batched_positions=layout.cell_centres().astype(np.float32),
                    batched_colors=sc.board_colors(block), side="double", cast_shadow=False, receive_shadow=False,
                    lod="off",
                )
                self.board.on_click(self._guard(self._on_board_click))
                self.board.on_drag("left")(self._guard(self._on_board_drag))
                self._board_shape = (M, N)
                self.layout = layout
            else:
                self.layout = layout
                self.board.batched_colors = sc.board_colors(block)
            seg = sc.block_outline_segments(block)
            if len(seg):
                pts = np.concatenate([seg * layout.h, np.full(seg.shape[:2] + (1,), 0.002)], axis=2)
                pts[..., :2] += layout.board_origin[:2]
                srv.scene.add_line_segments("/board/outline", points=pts.astype(np.float32), colors=(20, 20, 20),
                                            thickness=0.006 * layout.h * max(M, N) / 9)
            else:
                srv.scene.add_line_segments("/board/outline", points=np.zeros((1, 2, 3), np.float32),
                                            colors=(20, 20, 20), visible=False)
            pos = sc.block_label_positions(block, n_blocks)
            for k in range(len(self._labels), n_blocks):
                self._labels.append(srv.scene.add_label(f"/board/labels/{k}", str(k + sc.BLOCK_LABEL_BASE),
                                                        anchor="center-center", font_screen_scale=0.8))
            for k, lab in enumerate(self._labels):
                if k < n_blocks:
                    xy = pos[k] * layout.h + layout.board_origin[:2]
                    lab.position = (float(xy[0]), float(xy[1]), 0.01)
                    lab.visible = True
                else:
                    lab.visible = False

    def _on_board_click(self, ev) -> None:
        k = ev.instance_index
        M, N = self._board_shape
        if k is None:  # first click without hover comes without an index (viser-notes): use the ray
            cell = self.layout.board_cell_from_ray(ev.ray_origin, ev.ray_direction)
        else:
            cell = (int(k) // N, int(k) % N)
        if cell is not None:
            with self.state.lock:
                self.click_cell(*cell)

    def _on_board_drag(self, ev) -> None:
        cell = None
        cam = np.asarray(ev.client.camera.position, dtype=np.float64)
        # end_position lies on a camera-aligned plane; the ray from the camera through it finds the board cell
        cell = self.layout.board_cell_from_ray(cam, np.asarray(ev.end_position) - cam)
        if cell is None and ev.phase == "start" and ev.instance_index is not None:
            k = int(ev.instance_index)
            cell = (k // self._board_shape[1], k % self._board_shape[1])
        with self.state.lock:
            self.drag_cell(ev.client_id, ev.phase, cell)

    def _on_surface_click(self, ev) -> None:
        shape = self.shape
        if shape is None:
            return
        s, off = self._surface_xf
        cell = sc.pick_surface_cell(shape, s, off, ev.ray_origin, ev.ray_direction)
        if cell is None:
            return
        N = self.state.design.shape[1]
        with self.state.lock:
            if np.asarray(shape.theta).shape[0] != self.state.design.pattern.size:
                return  # the shape shown belongs to an older sheet size
            self.click_cell(cell // N, cell % N)

    # ------------------------------------------------------------------ solve results
    def _on_solve_result(self, res: SolveResult) -> None:
        """Worker thread: show a new rest shape, or a failure message while keeping the last good shape."""
        self.last_result = res
        if res.error is not None:
            self._set_stats(res, failed=True)
            self.notify("Solve failed", f"{res.preset}: {res.error} (showing the last good shape)", color="red")
            return
        t0 = time.perf_counter()
        self.shape, self.shape_version = res.shape, res.version
        if self.server is not None:
            self._update_surface(res.shape, res.design)
        self.timings = {"solve_s": res.seconds, "scene_s": time.perf_counter() - t0}
        self.results_published += 1
        self._set_stats(res, failed=False)

    def _update_surface(self, shape, design: Design) -> None:
        layout = sc.Layout.for_sheet(*design.shape, design.material.a)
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
                        h.visible = False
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
                    h.visible = True
                self._surface_faces[name] = faces

    def _set_stats(self, res: SolveResult, failed: bool) -> None:
        if self.server is None:
            return
        if failed:
            text = f"**Solve failed** ({res.preset}): {res.error}\n\nShowing the last good shape."
        else:
            stats = getattr(res.shape, "stats", {}) or {}
            lines = [f"**{res.preset}** in {res.seconds * 1e3:.0f} ms, energy {float(res.shape.energy):.4g} N·mm"]
            if stats.get("stand_in"):
                lines.append("(stand-in: trivial shape, solver.solve not available)")
            for key in ("iterations", "increments"):
                if key in stats:
                    lines.append(f"{key}: {stats[key]}")
            hist = stats.get("residual_history") or stats.get("residuals")
            if hist is not None and len(hist):
                lines.append(f"final residual: {float(np.asarray(hist).ravel()[-1]):.2e}")
            block, n = self.state.blocks()
            lines.append(f"{int(self.state.design.pattern.sum())} snag cells in {n} blocks")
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
         no_autosave: bool = False, resume: bool = False, shadows: bool = True) -> int:
    """Start Snag Studio and serve until interrupted.

    Args:
        host: Interface to bind; 127.0.0.1 keeps the app private to this machine.
        port: TCP port (0 picks a free one).
        design: A design JSON file to open (default: 9 x 9 Mylar sheet).
        autosave: Autosave file (default: $XDG_STATE_HOME/snagstudio/autosave.json).
        no_autosave: Turn autosave off.
        resume: Open the autosaved design instead of the default one.
        shadows: Render shadows (turn off for tests and software GL).
    """
    from .state import load_design

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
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
    app = SnagStudioApp(design=start, host=host, port=port, autosave_path=autosave_path, shadows=shadows).start()
    print(f"Snag Studio: {app.url}", flush=True)
    try:
        while True:
            time.sleep(1.0)
    except KeyboardInterrupt:
        pass
    finally:
        app.stop()
    return 0
