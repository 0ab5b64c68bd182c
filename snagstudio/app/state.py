"""state.py
------------
The design being edited and every edit a user can make, with no viser in sight.

A :class:`Design` is one immutable snapshot (weave size, material, snag pattern, target reference).
:class:`DesignState` holds the current snapshot, the undo/redo history and a lock that serialises
edits from every browser tab. Painting tools (toggle, paint, rectangle, line, mirror, clear,
invert) work on whole index arrays at once. :func:`design_to_json` / :func:`design_from_json` are the
save format; :class:`Autosaver` writes it atomically so a crash loses nothing.
"""

from __future__ import annotations

import json
import logging
import threading
from contextlib import contextmanager
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from snagstudio.patterns import write_atomic
from solver.material import Material
from solver.snags import snag_blocks
from solver.weave import Weave, sheet

log = logging.getLogger("snagstudio.app")

MIRRORS = ("none", "x", "y", "xy")
MAX_SHEET = 60  # cells per side; more makes the browser and the solver crawl
HISTORY_LIMIT = 500

MATERIAL_PRESETS: dict[str, Material] = {
    "Mylar 7.5 mil (paper)": Material(),
    "Mylar 5 mil": Material(t=0.127),
    "Mylar 10 mil": Material(t=0.254),
    "Polyester 20 mm ribbons": Material(w=20.0, d=1.0),
}


@dataclass(frozen=True, eq=False)
class Design:
    """One snapshot of a design.

    Attributes
    ----------
    pattern : (M, N) bool
        Snag pattern of the sheet; ``pattern[i, j]`` is cell (i, j), i along x. Read-only.
    material : Material
    target : dict or None
        Reference to a target surface file, ``{"path": "/abs/assets/targets/calf_9x9.ply", "scale": 1.0}``.
    weave_kind : str
        Only ``"sheet"`` so far; 3D weaves join when the solver ships them.
    """

    pattern: np.ndarray
    material: Material = field(default_factory=Material)
    target: dict | None = None
    weave_kind: str = "sheet"
    meta: dict | None = None  # design-file fields the app carries through: name, notes, preset, end_allowance

    def __post_init__(self) -> None:
        arr = np.asarray(self.pattern)
        if arr.ndim != 2 or arr.shape[0] < 1 or arr.shape[1] < 1:
            raise ValueError(f"design pattern must be a 2D (M, N) grid, got shape {arr.shape}")
        if max(arr.shape) > MAX_SHEET:
            raise ValueError(f"sheet {arr.shape[0]} x {arr.shape[1]} is larger than {MAX_SHEET} x {MAX_SHEET}")
        if arr.dtype.kind not in "biu" or not np.isin(arr, (0, 1)).all():
            raise ValueError("design pattern must hold 0/1 values")
        if self.weave_kind != "sheet":
            raise ValueError(f"weave kind {self.weave_kind!r} is not supported yet (only 'sheet')")
        if not isinstance(self.material, Material):
            raise ValueError(f"design material must be a solver Material, got {type(self.material).__name__}")
        arr = arr.astype(bool).copy()
        arr.flags.writeable = False  # snapshots are shared between history, worker and GUI
        object.__setattr__(self, "pattern", arr)

    @property
    def shape(self) -> tuple[int, int]:
        return tuple(int(v) for v in self.pattern.shape)  # type: ignore[return-value]

    def weave(self) -> Weave:
        return sheet(*self.shape)

    def with_pattern(self, pattern: np.ndarray) -> "Design":
        return Design(pattern=pattern, material=self.material, target=self.target, weave_kind=self.weave_kind,
                      meta=self.meta)

    def same_as(self, other: "Design") -> bool:
        return (
            self.shape == other.shape
            and bool(np.array_equal(self.pattern, other.pattern))
            and self.material == other.material
            and self.target == other.target
            and self.weave_kind == other.weave_kind
            and self.meta == other.meta
        )


def default_design(target: bool = True) -> Design:
    """The design the app opens with: a 9 x 9 Mylar sheet with one centre snag and, when the shipped
    assets are there and ``target`` is True, the shipped 9 x 9 calf patch as its target."""
    from .overlay import default_target_ref

    pattern = np.zeros((9, 9), dtype=bool)
    pattern[4, 4] = True
    return Design(pattern=pattern, material=Material(), target=default_target_ref() if target else None)


# ----------------------------------------------------------------------------- painting kernels
def _as_cells(cells, shape: tuple[int, int]) -> np.ndarray:
    arr = np.asarray(cells, dtype=np.int64).reshape(-1, 2)
    bad = (arr[:, 0] < 0) | (arr[:, 0] >= shape[0]) | (arr[:, 1] < 0) | (arr[:, 1] >= shape[1])
    if bad.any():
        i, j = arr[np.flatnonzero(bad)[0]]
        raise ValueError(f"cell ({i}, {j}) lies outside the {shape[0]} x {shape[1]} sheet")
    return arr


def mirror_cells(cells, shape: tuple[int, int], mirror: str) -> np.ndarray:
    """Add the mirror images of cells.

    Parameters
    ----------
    cells : (K, 2) int
        (i, j) of each cell.
    shape : (M, N)
    mirror : {"none", "x", "y", "xy"}
        "x" mirrors across the sheet's mid-line i = (M-1)/2 (flips i), "y" flips j, "xy" both
        and the point reflection, so the result has 4-fold symmetry of a rectangle.

    Returns
    -------
    (K', 2) int, unique rows.
    """
    if mirror not in MIRRORS:
        raise ValueError(f"mirror must be one of {MIRRORS}, got {mirror!r}")
    c = _as_cells(cells, shape)
    M, N = shape
    parts = [c]
    if mirror in ("x", "xy"):
        parts.append(np.column_stack([M - 1 - c[:, 0], c[:, 1]]))
    if mirror in ("y", "xy"):
        parts.append(np.column_stack([c[:, 0], N - 1 - c[:, 1]]))
    if mirror == "xy":
        parts.append(np.column_stack([M - 1 - c[:, 0], N - 1 - c[:, 1]]))
    return np.unique(np.concatenate(parts), axis=0)


def rectangle_cells(a, b) -> np.ndarray:
    """All cells of the axis-aligned rectangle with corners a and b (inclusive): (K, 2) int."""
    (i0, j0), (i1, j1) = np.asarray(a, dtype=np.int64), np.asarray(b, dtype=np.int64)
    ii, jj = np.meshgrid(np.arange(min(i0, i1), max(i0, i1) + 1), np.arange(min(j0, j1), max(j0, j1) + 1),
                         indexing="ij")
    return np.column_stack([ii.ravel(), jj.ravel()])


def line_cells(a, b) -> np.ndarray:
    """Cells of a straight line from cell a to cell b (both included), one per step along the longer axis.

    Sampled at every integer step of the longer axis and rounded half away from zero, which
    gives the same cells as Bresenham's algorithm (:func:`line_cells_reference`).

    Returns
    -------
    (K, 2) int, K = max(|di|, |dj|) + 1, ordered from a to b.
    """
    a = np.asarray(a, dtype=np.int64)
    b = np.asarray(b, dtype=np.int64)
    d = b - a
    n = int(np.abs(d).max())
    if n == 0:
        return a.reshape(1, 2)
    s = np.arange(n + 1)
    # exact integer rounding of a + d * s / n, half away from zero (no float ties)
    num = d[None, :] * s[:, None]
    q = (2 * np.abs(num) + n) // (2 * n)
    return a[None, :] + np.sign(num) * q


def line_cells_reference(a, b) -> np.ndarray:
    """Slow obvious version of :func:`line_cells`: step the long axis, round the short one by hand."""
    (i0, j0), (i1, j1) = [int(v) for v in a], [int(v) for v in b]
    n = max(abs(i1 - i0), abs(j1 - j0))
    out = []
    for s in range(n + 1):
        point = []
        for p0, p1 in ((i0, i1), (j0, j1)):
            from fractions import Fraction

            x = Fraction((p1 - p0) * s, n) if n else Fraction(0)
            r = int(abs(x) + Fraction(1, 2))  # round half away from zero
            point.append(p0 + (r if x >= 0 else -r))
        out.append(point)
    return np.array(out, dtype=np.int64).reshape(-1, 2)


def apply_paint(pattern: np.ndarray, cells, value: bool | None) -> np.ndarray:
    """Set (value True/False) or toggle (value None) cells of a pattern; returns a new (M, N) bool array.

    Toggling a cell listed twice toggles it once (cells are made unique first).
    """
    out = np.array(pattern, dtype=bool, copy=True)
    c = np.unique(_as_cells(cells, out.shape), axis=0)
    if value is None:
        out[c[:, 0], c[:, 1]] ^= True
    else:
        out[c[:, 0], c[:, 1]] = bool(value)
    return out


def resize_pattern(pattern: np.ndarray, M: int, N: int) -> np.ndarray:
    """Crop or pad a pattern to M x N, keeping it centred (so a centre snag stays in the centre)."""
    for name, v in (("M", M), ("N", N)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or not 1 <= v <= MAX_SHEET:
            raise ValueError(f"sheet size {name} must be an integer in 1..{MAX_SHEET}, got {v!r}")
    src = np.asarray(pattern, dtype=bool)
    out = np.zeros((M, N), dtype=bool)
    m, n = min(M, src.shape[0]), min(N, src.shape[1])
    si, sj = (src.shape[0] - m) // 2, (src.shape[1] - n) // 2
    di, dj = (M - m) // 2, (N - n) // 2
    out[di:di + m, dj:dj + n] = src[si:si + m, sj:sj + n]
    return out


# ----------------------------------------------------------------------------- JSON
# The file format is the project's one design schema (snagstudio.design_file); the app only maps it
# to and from its own snapshot type, so a design saved here opens in the CLI and vice versa.
def _to_file_design(design: Design):
    from snagstudio import design_file as df

    target = None
    if design.target is not None:
        target = df.TargetRef(path=Path(design.target["path"]), scale=float(design.target.get("scale", 1.0)))
    meta = dict(design.meta or {})
    return df.sheet_design(design.pattern, material=design.material, target=target, **meta)


def design_to_dict(design: Design) -> dict:
    """The design-file JSON object (``snagstudio.design_file`` schema) of an app design."""
    from snagstudio import design_file as df

    return df.design_to_dict(_to_file_design(design))


def design_to_json(design: Design) -> str:
    return json.dumps(design_to_dict(design), indent=2) + "\n"


def design_from_dict(data, source: str = "<design>", base_dir=None) -> Design:
    """Inverse of :func:`design_to_dict`; every problem is a ValueError naming the source and field.

    A missing target file is not an error here (the design still opens; the target panel says so).
    """
    from snagstudio import design_file as df

    fd = df.parse_design(data, source=source, base_dir=base_dir, check_target=False)
    if fd.weave_spec.get("kind") != "sheet":
        raise ValueError(f"{source}: weave kind {fd.weave_spec.get('kind')!r} cannot be edited in the app yet "
                         "(only 'sheet')")
    target = None
    if fd.target is not None:
        target = {"path": str(fd.target.path), "scale": float(fd.target.scale)}
    meta = {"name": fd.name, "notes": fd.notes, "preset": fd.preset, "end_allowance": float(fd.end_allowance)}
    return Design(pattern=fd.pattern, material=fd.material, target=target, meta=meta)


def design_from_json(text: str | bytes, source: str = "<design>") -> Design:
    try:
        data = json.loads(text)
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ValueError(f"{source}: not valid JSON: {exc}") from exc
    return design_from_dict(data, source=source)


def load_design(path: str | Path) -> Design:
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise ValueError(f"cannot read design file {p}: {exc}") from exc
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ValueError(f"{p}: not valid JSON: {exc}") from exc
    return design_from_dict(data, source=str(p), base_dir=p.parent)


def save_design(path: str | Path, design: Design) -> None:
    """Write a design file atomically (a crash mid-write leaves the old file intact)."""
    write_atomic(path, design_to_json(design))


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
        self.pending_anchor: tuple[int, int] | None = None  # first click of a rectangle / line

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
        """Snag blocks of the current pattern: ((M, N) int block number or -1, n_blocks)."""
        d = self.design
        block, n = snag_blocks(d.weave(), d.pattern)
        return block.reshape(d.shape), n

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
                del self._undo[:-self._limit]
                self._redo.clear()
            self._design = new
            self.version += 1
            if self._depth > 0:  # inside an edit: notify when it releases the lock
                self._pending_notes.append((new, reason))
                return True
        for fn in list(self.listeners):
            fn(new, reason)
        return True

    # -- painting
    def toggle(self, i: int, j: int, mirror: str = "none") -> bool:
        with self._editing():
            d = self._design
            cells = mirror_cells([(i, j)], d.shape, mirror)
            # mirrored partners take the clicked cell's new value, so a symmetric design stays symmetric
            value = not bool(d.pattern[i, j])
            return self._commit(d.with_pattern(apply_paint(d.pattern, cells, value)), "toggle")

    def paint(self, cells, value: bool, mirror: str = "none") -> bool:
        with self._editing():
            d = self._design
            c = mirror_cells(cells, d.shape, mirror)
            return self._commit(d.with_pattern(apply_paint(d.pattern, c, value)), "paint")

    def rectangle(self, a, b, value: bool = True, mirror: str = "none") -> bool:
        return self.paint(rectangle_cells(a, b), value, mirror)

    def line(self, a, b, value: bool = True, mirror: str = "none") -> bool:
        return self.paint(line_cells(a, b), value, mirror)

    def clear(self) -> bool:
        with self._editing():
            d = self._design
            return self._commit(d.with_pattern(np.zeros(d.shape, dtype=bool)), "clear")

    def invert(self) -> bool:
        with self._editing():
            d = self._design
            return self._commit(d.with_pattern(~d.pattern), "invert")

    def set_pattern(self, pattern, reason: str = "pattern") -> bool:
        with self._editing():
            d = self._design
            p = np.asarray(pattern)
            if p.shape != d.shape:
                raise ValueError(f"pattern has shape {p.shape}, the sheet is {d.shape[0]} x {d.shape[1]}")
            return self._commit(d.with_pattern(p), reason)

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
                del self._undo[:-self._limit]
                self._redo.clear()

    # -- weave, material, whole designs
    def set_size(self, M: int, N: int) -> bool:
        with self._editing():
            d = self._design
            new = d.with_pattern(resize_pattern(d.pattern, M, N))
            return self._commit(new, "size")

    def set_material(self, material: Material) -> bool:
        with self._editing():
            d = self._design
            return self._commit(Design(pattern=d.pattern, material=material, target=d.target, meta=d.meta), "material")

    def set_target(self, target: dict | None) -> bool:
        with self._editing():
            d = self._design
            return self._commit(Design(pattern=d.pattern, material=d.material, target=target, meta=d.meta), "target")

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


class Autosaver:
    """Atomically write the current design to ``path`` whenever it changed, at most every ``interval`` s.

    :meth:`mark` is called on every edit (cheap); a daemon thread (started by :meth:`start`) or an
    explicit :meth:`flush` does the writing, so a paint stroke does not fsync 20 times a second.
    """

    def __init__(self, state: DesignState, path: str | Path, interval: float = 0.5) -> None:
        self.state = state
        self.path = Path(path)
        self.interval = float(interval)
        self._dirty = threading.Event()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.writes = 0
        self.last_error: str | None = None

    def mark(self, *_args) -> None:
        self._dirty.set()

    def flush(self) -> bool:
        """Write now if there is anything unsaved; returns True when a file was written."""
        if not self._dirty.is_set():
            return False
        self._dirty.clear()
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            save_design(self.path, self.state.design)
        except OSError as exc:  # a full disk must not kill the app; retry on the next edit
            self.last_error = f"autosave to {self.path} failed: {exc}"
            log.error(self.last_error)
            self._dirty.set()
            return False
        self.writes += 1
        self.last_error = None
        return True

    def _run(self) -> None:
        while not self._stop.is_set():
            if self._dirty.wait(timeout=0.25):
                self._stop.wait(self.interval)  # let a stroke finish before writing
                self.flush()

    def start(self) -> None:
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name="snagstudio-autosave", daemon=True)
            self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5)
            self._thread = None
        self.flush()
