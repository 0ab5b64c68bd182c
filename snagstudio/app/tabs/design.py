"""design.py
-----------
The Design tab and the edits made in the 3D view: tools, undo/redo, clicks and drags on the board and on the rest
shape (the click script's queue, :mod:`snagstudio.app.clicks`), the rest shape's numbers, its other stable states
and the self-morphing animation.

:class:`DesignTab` is one part of :class:`snagstudio.app.server.SnagStudioApp`: it reads and sets the app's
state (``self.state``, ``self.shape``, the scene handles) and is not used alone.
"""

from __future__ import annotations

import logging
import threading
import time

import numpy as np

from .. import clicks
from .. import overlay as ov
from .. import scene as sc
from ..solving import SolveResult
from ..state import MIRRORS, Design, cell_index, line_ids
from ..widgets import _assign_changed
from .target import TARGET_UPLOAD_LIMIT

log = logging.getLogger("snagstudio.app")

TOOLS = ("Toggle", "Paint snags", "Erase snags", "Rectangle", "Line")
MIRROR_HINT = "x: flip across the mid-line along x (i), y: along y (j)"
MIRROR_HINT_3D = "on a 3D weave: flips within the clicked face (x: its rows, y: its columns)"
TOOL_HINT_3D = "Rectangle and Line work within one face of a 3D weave (a fold has no straight line on the board)"


class DesignTab:
    """Builder and controller of the Design tab and of the edits made in the scene."""

    def _build_design_tab(self, gui) -> None:
        """The Design tab: tools, undo/redo, the morph animation, the rest shape's numbers and its other states."""
        g = self._guard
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
            self.alt_dd = gui.add_dropdown(
                "View stable shape",
                options=("rest shape",),
                visible=False,
                hint="the other states this pattern can take (a maker may meet them)",
            )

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

        @self.frame_btn.on_click
        @g
        def _(ev) -> None:
            self.frame_view([ev.client])

        @self.alt_dd.on_update
        @g
        def _(_) -> None:
            if not self._syncing:
                self.view_alternative(self.alt_dd.value)

    def _sync_design_tab(self, design: Design, put) -> None:
        put(self.mirror, "hint", MIRROR_HINT if design.is_sheet else MIRROR_HINT_3D)
        put(self.tool, "hint", None if design.is_sheet else TOOL_HINT_3D)
        put(self.undo_btn, "disabled", not self.state.can_undo())
        put(self.redo_btn, "disabled", not self.state.can_redo())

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
        f, r, c = (int(v) for v in cell_index(d).address[p])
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
                index = cell_index(st.design)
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
        if (
            shape is not None
            and hasattr(self, "_surface_xf")
            and shape_design is not None
            and shape_design.weave_key == self.state.design.weave_key
        ):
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
            lines = [f"**{res.design.describe()}**, {res.preset} in {res.seconds * 1e3:.0f} ms, energy {float(res.shape.energy):.4g} N·mm"]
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
                    line += (
                        f" (**above {100 * LARGE_STRAIN:.0f} %**: ribbons thick for their pitch; the model "
                        "assumes small strains, so read this shape as qualitative)"
                    )
                lines.append(line)
            n = self._blocks_of(res.design)[1]
            lines.append(f"{int(res.design.pattern.sum())} snag cells in {n} blocks")
            text = "\n\n".join(lines)
        self.stats_md.content = text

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
