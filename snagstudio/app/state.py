"""state.py
------------
The design being edited, its undo/redo history and the edit lock, with no viser in sight.

:class:`DesignState` holds the current :class:`~snagstudio.app.design.Design` snapshot, the history
and a lock that serialises edits from every browser tab; every edit is a painting tool
(:mod:`snagstudio.app.painting`) or a whole-field change, committed as one new snapshot.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from contextlib import contextmanager

import numpy as np

from solver.model.material import Material
from solver.model.snags import snag_blocks

from .design import (  # noqa: F401  (the names every app module reads the design through)
    DEFAULT_WEAVE_PARAMS,
    MATERIAL_PRESETS,
    MAX_SHEET,
    WEAVE_KINDS,
    WEAVE_PARAMS,
    Design,
    TargetRef,
    cell_index,
    default_design,
    design_from_json,
    design_to_json,
    empty_design_for,
    weave_key,
    weave_params,
)
from .painting import MIRRORS, cell_ids, line_ids, mirror_ids, paint_theta, rectangle_ids, resize_pattern  # noqa: F401

HISTORY_LIMIT = 500


# ----------------------------------------------------------------------------- state + history
Listener = Callable[["Design", str], None]


class DesignState:
    """The current design, its undo/redo history and the edit lock shared by every browser tab.

    Every edit builds a new :class:`Design`, pushes the old one on the undo stack, bumps
    :attr:`version` and calls the listeners (outside no lock: listeners must be quick, e.g. wake
    the solver worker). A drag stroke (:meth:`begin_stroke` .. :meth:`end_stroke`) is one undo step.
    """

    def __init__(self, design: Design | None = None, history_limit: int = HISTORY_LIMIT) -> None:
        self._lock = threading.RLock()
        self._depth = 0  # nesting of _editing() blocks (owned by the thread holding the lock)
        self._pending_notes: list = []
        self._design = design if design is not None else default_design()
        self._undo: list[Design] = []
        self._redo: list[Design] = []
        self._limit = int(history_limit)
        self._stroke_start: Design | None = None
        self.version = 0
        self.listeners: list[Listener] = []
        self.pending_anchor: int | None = None  # cell id of the first click of a rectangle / line

    # -- reading
    @property
    def design(self) -> Design:
        with self._lock:
            return self._design

    @property
    def lock(self):
        """``with state.lock:`` groups reads and edits; listeners run after the outermost block ends."""
        return self._editing()

    def can_undo(self) -> bool:
        return bool(self._undo)

    def can_redo(self) -> bool:
        return bool(self._redo)

    def blocks(self) -> tuple[np.ndarray, int]:
        """Snag blocks of the current pattern: (block number or -1 per cell, shaped like the pattern; n_blocks)."""
        d = self.design
        block, n = snag_blocks(d.weave, d.theta)
        return np.asarray(block).reshape(d.shape), n

    @contextmanager
    def _editing(self):
        """Hold the state lock for an edit; listeners run after it is released.

        Listeners take other locks (the scene's); calling them with the state lock held let a worker
        that holds the scene lock and reads the design deadlock against an edit.
        """
        with self._lock:
            self._depth += 1
            try:
                yield
            finally:
                self._depth -= 1
                notes = []
                if self._depth == 0:
                    notes, self._pending_notes = self._pending_notes, []
        for new, reason in notes:
            for fn in list(self.listeners):
                fn(new, reason)

    # -- the single commit path
    def _commit(self, new: Design, reason: str, record: bool = True) -> bool:
        with self._lock:
            old = self._design
            if new.same_as(old):
                return False
            if record and self._stroke_start is None:
                self._undo.append(old)
                del self._undo[: -self._limit]
                self._redo.clear()
            self._design = new
            self.version += 1
            if self._depth > 0:  # inside an edit: notify when it releases the lock
                self._pending_notes.append((new, reason))
                return True
        for fn in list(self.listeners):
            fn(new, reason)
        return True

    # -- painting (cells: ids (K,), sheet (i, j) pairs or (face, row, col) triples; see cell_ids)
    def cell_id(self, *cell) -> int:
        """Cell id of ``(p,)``, a sheet's ``(i, j)`` or ``(face, row, col)`` in the current weave."""
        d = self.design
        arr = [cell[0]] if len(cell) == 1 else [tuple(cell)]
        return int(cell_ids(cell_index(d), arr)[0])

    def toggle(self, i: int, j: int, mirror: str = "none") -> bool:
        """Toggle sheet cell (i, j) (and its mirror images); :meth:`toggle_cell` takes any weave's cell id."""
        with self._editing():
            return self.toggle_cell(self.cell_id(i, j), mirror)

    def toggle_cell(self, p: int, mirror: str = "none") -> bool:
        with self._editing():
            d = self._design
            ids = mirror_ids([p], cell_index(d), mirror)
            # mirrored partners take the clicked cell's new value, so a symmetric design stays symmetric
            value = not bool(d.theta[p])
            return self._commit(d.with_pattern(self._painted(d, ids, value)), "toggle")

    @staticmethod
    def _painted(d: Design, ids, value) -> np.ndarray:
        return paint_theta(d.theta, ids, value).reshape(d.shape)

    def paint(self, cells, value: bool, mirror: str = "none") -> bool:
        """Set cells to snag (True) or substrate (False); ``cells`` as in :func:`cell_ids`."""
        with self._editing():
            d = self._design
            ids = mirror_ids(cell_ids(cell_index(d), cells), cell_index(d), mirror)
            return self._commit(d.with_pattern(self._painted(d, ids, value)), "paint")

    def rectangle(self, a, b, value: bool = True, mirror: str = "none") -> bool:
        """Paint the rectangle between cells a and b (sheet (i, j), (face, row, col) or id) of one face."""
        with self._editing():
            d = self._design
            return self.paint(rectangle_ids(self.cell_id(*np.atleast_1d(a)), self.cell_id(*np.atleast_1d(b)), cell_index(d)), value, mirror)

    def line(self, a, b, value: bool = True, mirror: str = "none") -> bool:
        """Paint the straight line of cells from a to b of one face."""
        with self._editing():
            d = self._design
            return self.paint(line_ids(self.cell_id(*np.atleast_1d(a)), self.cell_id(*np.atleast_1d(b)), cell_index(d)), value, mirror)

    def clear(self) -> bool:
        with self._editing():
            d = self._design
            return self._commit(d.with_pattern(np.zeros(d.shape, dtype=bool)), "clear")

    def invert(self) -> bool:
        with self._editing():
            d = self._design
            return self._commit(d.with_pattern(~d.pattern), "invert")

    def set_pattern(self, pattern, reason: str = "pattern") -> bool:
        """Replace the pattern: (M, N) for a sheet, (P,) for any weave (a sheet's row-major cells)."""
        with self._editing():
            d = self._design
            p = np.asarray(pattern)
            if p.shape != d.shape and not (p.ndim == 1 and p.size == d.n_cells):
                want = " x ".join(str(v) for v in d.shape) if d.is_sheet else f"({d.n_cells},)"
                raise ValueError(f"pattern has shape {p.shape}, the {d.describe()} needs {want}")
            return self._commit(d.with_pattern(p.reshape(d.shape)), reason)

    # -- strokes: a whole drag is one undo step
    def begin_stroke(self) -> None:
        with self._lock:
            if self._stroke_start is None:
                self._stroke_start = self._design

    def end_stroke(self) -> None:
        with self._lock:
            start, self._stroke_start = self._stroke_start, None
            if start is not None and not start.same_as(self._design):
                self._undo.append(start)
                del self._undo[: -self._limit]
                self._redo.clear()

    # -- weave, material, whole designs
    def set_size(self, M: int, N: int) -> bool:
        """Resize a sheet keeping its pattern centred (from a 3D weave: an empty M x N sheet)."""
        with self._editing():
            d = self._design
            if not d.is_sheet:
                return self.set_weave("sheet", {"M": M, "N": N})
            new = d.with_pattern(resize_pattern(d.pattern, M, N))
            return self._commit(new, "size")

    def set_weave(self, kind: str, params: dict | None = None) -> bool:
        """Switch to another weave or change its parameters; the pattern starts empty (one undo step).

        A sheet that stays a sheet is resized instead (:meth:`set_size`). Bad parameters raise
        ValueError naming them and change nothing.
        """
        with self._editing():
            d = self._design
            p = weave_params(kind, params)
            if kind == "sheet" and d.is_sheet:
                return self.set_size(p["M"], p["N"])
            if d.weave_key == weave_key({"kind": kind, **p}):
                return False
            self.pending_anchor = None
            return self._commit(empty_design_for(d, kind, p), "weave")

    def set_material(self, material: Material) -> bool:
        with self._editing():
            d = self._design
            return self._commit(d.replace(material=material), "material")

    def set_target(self, target) -> bool:
        """Make ``target`` (a :class:`TargetRef`, ``{"path", "scale"}`` dict, path or None) the design's target."""
        with self._editing():
            d = self._design
            return self._commit(d.replace(target=TargetRef.of(target)), "target")

    def load(self, design: Design, reason: str = "load") -> bool:
        return self._commit(design, reason)

    # -- history
    def undo(self) -> bool:
        with self._lock:
            if self._stroke_start is not None or not self._undo:
                return False
            self._redo.append(self._design)
            new = self._undo.pop()
            self._design = new
            self.version += 1
        for fn in list(self.listeners):
            fn(new, "undo")
        return True

    def redo(self) -> bool:
        with self._lock:
            if self._stroke_start is not None or not self._redo:
                return False
            self._undo.append(self._design)
            new = self._redo.pop()
            self._design = new
            self.version += 1
        for fn in list(self.listeners):
            fn(new, "redo")
        return True
