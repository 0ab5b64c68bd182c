"""state.py
------------
The design being edited and every edit a user can make, with no viser in sight.

A :class:`Design` is one immutable snapshot (weave: a sheet, cone, saddle or column and its
parameters; material, snag pattern, target reference). Cells are addressed by id, by a sheet's
(i, j) or by any weave's (face, row, col) (:class:`CellIndex`); mirror, rectangle and line act
within one face.
:class:`DesignState` holds the current snapshot, the undo/redo history and a lock that serialises
edits from every browser tab. Painting tools (toggle, paint, rectangle, line, mirror, clear,
invert) work on whole index arrays at once. :func:`design_to_json` / :func:`design_from_json` are the
save format; :class:`Autosaver` writes it atomically so a crash loses nothing.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import logging
import threading
from contextlib import contextmanager
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from snagstudio.errors import OutputError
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


# ----------------------------------------------------------------------------- weaves
WEAVE_KINDS = ("sheet", "cone", "saddle", "column")
#: parameters of each weave kind, in the order the GUI shows them (design-file keys, solver.weaves3d arguments)
WEAVE_PARAMS = {"sheet": ("M", "N"), "cone": ("n",), "saddle": ("n",), "column": ("a", "b", "h", "cover")}
#: what a weave opens with when the user picks its kind (cone n = 7 is the paper's 21-ribbon cone)
DEFAULT_WEAVE_PARAMS = {"sheet": {"M": 9, "N": 9}, "cone": {"n": 7}, "saddle": {"n": 5},
                        "column": {"a": 3, "b": 3, "h": 5, "cover": True}}
MAX_CELLS = MAX_SHEET * MAX_SHEET  # any weave: no more cells than the largest sheet


def weave_params(kind: str, params: dict | None = None) -> dict:
    """Check and complete the parameters of a weave kind.

    Parameters
    ----------
    kind : {"sheet", "cone", "saddle", "column"}
    params : dict, optional
        Any subset of the kind's keys (:data:`WEAVE_PARAMS`); missing ones take
        :data:`DEFAULT_WEAVE_PARAMS` (a column's ``b`` defaults to its ``a``, a sheet's ``N`` to its ``M``).

    Returns
    -------
    dict
        Every key of the kind, in :data:`WEAVE_PARAMS` order, ints (and ``cover`` a bool).

    Raises
    ------
    ValueError
        Naming the kind and the bad key or value (unknown key, not a positive integer, too many cells).
    """
    if kind not in WEAVE_KINDS:
        raise ValueError(f"weave kind must be one of {', '.join(WEAVE_KINDS)}, got {kind!r}")
    params = dict(params or {})
    unknown = sorted(set(params) - set(WEAVE_PARAMS[kind]))
    if unknown:
        raise ValueError(f"{kind} weave has no parameter(s) {unknown} (it takes {', '.join(WEAVE_PARAMS[kind])})")
    if kind == "sheet" and "M" in params:
        params.setdefault("N", params["M"])
    if kind == "column" and "a" in params:
        params.setdefault("b", params["a"])
    out = {}
    for key in WEAVE_PARAMS[kind]:
        v = params.get(key, DEFAULT_WEAVE_PARAMS[kind][key])
        if key == "cover":
            if not isinstance(v, (bool, np.bool_)):
                raise ValueError(f"column weave: cover must be true or false, got {v!r}")
            out[key] = bool(v)
            continue
        if isinstance(v, (float, np.floating)) and float(v).is_integer():
            v = int(v)  # GUI number inputs hand over 7.0
        if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, np.integer)) or not 1 <= v <= MAX_SHEET:
            raise ValueError(f"{kind} weave: {key} must be an integer in 1..{MAX_SHEET}, got {v!r}")
        out[key] = int(v)
    n = n_cells_of(kind, out)
    if n > MAX_CELLS:
        raise ValueError(f"{describe_weave(kind, out)} has {n} cells, more than the {MAX_CELLS} the app handles")
    return out


def n_cells_of(kind: str, p: dict) -> int:
    """Number of cells of a weave from its parameters (no weave is built)."""
    if kind == "sheet":
        return p["M"] * p["N"]
    if kind in ("cone", "saddle"):
        return (3 if kind == "cone" else 6) * p["n"] ** 2
    return (2 if p["cover"] else 1) * p["a"] * p["b"] + 2 * (p["a"] + p["b"]) * p["h"]


def describe_weave(kind: str, p: dict) -> str:
    """Short name of a weave for messages and stats, e.g. ``"cone n=7"``, ``"9 x 9 sheet"``."""
    if kind == "sheet":
        return f"{p['M']} x {p['N']} sheet"
    if kind == "column":
        return f"column {p['a']} x {p['b']} x {p['h']}" + ("" if p["cover"] else " (no cover)")
    return f"{kind} n={p['n']}"


def _spec_key(kind: str, p: dict) -> tuple:
    return (kind,) + tuple(p[k] for k in WEAVE_PARAMS[kind])


@functools.lru_cache(maxsize=16)
def _weave_for(key: tuple) -> Weave:
    """The Weave of a spec key, built once (topology-only work reused by every snapshot)."""
    kind, values = key[0], key[1:]
    p = dict(zip(WEAVE_PARAMS[kind], values))
    if kind == "sheet":
        return sheet(p["M"], p["N"])
    from solver import weaves3d

    return getattr(weaves3d, kind)(**p)


@dataclass(frozen=True)
class CellIndex:
    """Addressing of a weave's cells by (face, row, col), built once per weave.

    Attributes
    ----------
    address : (P, 3) int64
        (face, row, col) of every cell; a sheet's cells are (0, i, j).
    faces : (F,) int64
        Face numbers in order.
    face_shape : (F, 2) int64
        Rows and cols of each face's bounding grid.
    offset : (F + 1,) int64
        Start of each face's block in ``table``.
    table : (sum rows * cols,) int64
        Cell id at (face k, row r, col c) = ``table[offset[k] + r * cols_k + c]``, -1 where the face has no cell.
    """

    address: np.ndarray
    faces: np.ndarray
    face_shape: np.ndarray
    offset: np.ndarray
    table: np.ndarray

    @classmethod
    def of(cls, weave: Weave) -> "CellIndex":
        from snagstudio.patterns3d import face_grids

        grids = face_grids(weave)
        faces = np.array(sorted(grids), dtype=np.int64)
        shapes = np.array([grids[int(f)][0] for f in faces], dtype=np.int64).reshape(-1, 2)
        offset = np.concatenate([[0], np.cumsum(shapes[:, 0] * shapes[:, 1])]).astype(np.int64)
        table = np.concatenate([grids[int(f)][1].ravel() for f in faces]).astype(np.int64)
        return cls(address=np.asarray(weave.address, dtype=np.int64), faces=faces, face_shape=shapes,
                   offset=offset, table=table)

    def _slot(self, face: np.ndarray) -> np.ndarray:
        k = np.searchsorted(self.faces, face)
        k = np.minimum(k, len(self.faces) - 1)
        return np.where(self.faces[k] == face, k, -1)

    def lookup(self, face, row, col) -> np.ndarray:
        """Cell ids at (face, row, col) arrays (same shape); -1 where there is no cell (off the face too)."""
        face, row, col = (np.asarray(v, dtype=np.int64) for v in (face, row, col))
        k = self._slot(face)
        kk = np.maximum(k, 0)
        R, C = self.face_shape[kk, 0], self.face_shape[kk, 1]
        ok = (k >= 0) & (row >= 0) & (row < R) & (col >= 0) & (col < C)
        flat = self.offset[kk] + np.where(ok, row * C + col, 0)
        return np.where(ok, self.table[flat], -1)


@functools.lru_cache(maxsize=16)
def _index_for(key: tuple) -> CellIndex:
    return CellIndex.of(_weave_for(key))


@dataclass(frozen=True, eq=False)
class Design:
    """One snapshot of a design.

    Attributes
    ----------
    pattern : (M, N) bool for a sheet, (P,) bool for a 3D weave
        Snag pattern; a sheet's ``pattern[i, j]`` is cell (i, j), i along x (cell id ``i * N + j``);
        a 3D weave's ``pattern[p]`` is cell p of the weave (its address is ``weave().address[p]``). Read-only.
    material : Material
    target : dict or None
        Reference to a target surface file, ``{"path": "/abs/assets/targets/calf_9x9.ply", "scale": 1.0}``.
    weave_kind : {"sheet", "cone", "saddle", "column"}
    weave_params : dict or None
        The kind's parameters (:data:`WEAVE_PARAMS`); for a sheet M, N come from the pattern's shape
        and may be left out; 3D kinds default to :data:`DEFAULT_WEAVE_PARAMS`.
    meta : dict or None
        Design-file fields the app carries through: name, notes, preset, end_allowance.
    """

    pattern: np.ndarray
    material: Material = field(default_factory=Material)
    target: dict | None = None
    weave_kind: str = "sheet"
    meta: dict | None = None
    weave_params: dict | None = None

    def __post_init__(self) -> None:
        kind = self.weave_kind
        if kind not in WEAVE_KINDS:
            raise ValueError(f"weave kind must be one of {', '.join(WEAVE_KINDS)}, got {kind!r}")
        arr = np.asarray(self.pattern)
        if kind == "sheet":
            if arr.ndim != 2 or arr.shape[0] < 1 or arr.shape[1] < 1:
                raise ValueError(f"a sheet's pattern must be a 2D (M, N) grid, got shape {arr.shape}")
            if max(arr.shape) > MAX_SHEET:
                raise ValueError(f"sheet {arr.shape[0]} x {arr.shape[1]} is larger than {MAX_SHEET} x {MAX_SHEET}")
            given = dict(self.weave_params or {})
            params = weave_params("sheet", {"M": int(arr.shape[0]), "N": int(arr.shape[1])})
            if any(given.get(k, params[k]) != params[k] for k in given):
                raise ValueError(f"sheet parameters {given} do not match the {arr.shape[0]} x {arr.shape[1]} pattern")
        else:
            params = weave_params(kind, self.weave_params)
            n = n_cells_of(kind, params)
            if arr.ndim != 1 or arr.shape[0] != n:
                raise ValueError(f"the {describe_weave(kind, params)} has {n} cells; its pattern must be ({n},), "
                                 f"got shape {arr.shape}")
        if arr.dtype.kind not in "biu" or not np.isin(arr, (0, 1)).all():
            raise ValueError("design pattern must hold 0/1 values")
        if not isinstance(self.material, Material):
            raise ValueError(f"design material must be a solver Material, got {type(self.material).__name__}")
        arr = arr.astype(bool).copy()
        arr.flags.writeable = False  # snapshots are shared between history, worker and GUI
        object.__setattr__(self, "pattern", arr)
        object.__setattr__(self, "weave_params", params)

    @property
    def shape(self) -> tuple[int, ...]:
        """(M, N) for a sheet, (P,) for a 3D weave."""
        return tuple(int(v) for v in self.pattern.shape)

    @property
    def is_sheet(self) -> bool:
        return self.weave_kind == "sheet"

    @property
    def n_cells(self) -> int:
        return int(self.pattern.size)

    @property
    def theta(self) -> np.ndarray:
        """(P,) bool design vector in the weave's cell order (a sheet's row-major (i, j))."""
        return self.pattern.reshape(-1)

    @property
    def weave_spec(self) -> dict:
        """The design file's weave object, e.g. ``{"kind": "cone", "n": 7}``."""
        return {"kind": self.weave_kind, **self.weave_params}

    @property
    def weave_key(self) -> tuple:
        """Hashable identity of the weave (kind and parameters)."""
        return _spec_key(self.weave_kind, self.weave_params)

    def describe(self) -> str:
        return describe_weave(self.weave_kind, self.weave_params)

    def weave(self) -> Weave:
        """The solver Weave (built once per kind and parameters, shared by all snapshots)."""
        return _weave_for(self.weave_key)

    def cell_index(self) -> CellIndex:
        return _index_for(self.weave_key)

    def replace(self, **changes) -> "Design":
        """A new snapshot with some fields changed (validated again)."""
        if changes.get("weave_kind", self.weave_kind) == "sheet" and "weave_params" not in changes:
            changes["weave_params"] = None  # a sheet's M, N follow its (possibly resized) pattern
        return dataclasses.replace(self, **changes)

    def with_pattern(self, pattern: np.ndarray) -> "Design":
        return self.replace(pattern=pattern)

    def same_as(self, other: "Design") -> bool:
        return (
            self.weave_key == other.weave_key
            and bool(np.array_equal(self.pattern, other.pattern))
            and self.material == other.material
            and self.target == other.target
            and self.meta == other.meta
        )


def empty_design_for(design: Design, kind: str, params: dict | None = None) -> Design:
    """``design`` moved to another weave with an empty pattern (material, target and meta kept)."""
    p = weave_params(kind, params)
    pattern = np.zeros((p["M"], p["N"]) if kind == "sheet" else n_cells_of(kind, p), dtype=bool)
    return design.replace(pattern=pattern, weave_kind=kind, weave_params=p)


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


# ----------------------------------------------------------------------------- painting on any weave
# The tools above work on a sheet's (i, j); these work on cell ids of any weave through its
# (face, row, col) addresses, so mirror, rectangle and line act within one face (a sheet is face 0).
def cell_ids(index: CellIndex, cells, what: str = "cell") -> np.ndarray:
    """Cell ids from ids (K,), sheet cells (K, 2) as (i, j) = (0, i, j), or addresses (K, 3).

    Returns
    -------
    (K,) int64

    Raises
    ------
    ValueError
        Naming the first id or address that is not a cell of the weave.
    """
    arr = np.asarray(cells, dtype=np.int64)
    P = len(index.address)
    if arr.ndim <= 1:
        ids = arr.reshape(-1)
        bad = (ids < 0) | (ids >= P)
        if bad.any():
            raise ValueError(f"{what} {int(ids[np.flatnonzero(bad)[0]])} is not a cell id in 0..{P - 1}")
        return ids
    if arr.shape[-1] == 2:
        if len(index.faces) != 1:
            raise ValueError(f"{what} (i, j) = {tuple(int(v) for v in arr.reshape(-1, 2)[0])} names a sheet cell; "
                             "cells of a 3D weave are (face, row, col) or cell ids")
        arr = np.column_stack([np.full(arr.reshape(-1, 2).shape[0], index.faces[0]), arr.reshape(-1, 2)])
    if arr.shape[-1] != 3:
        raise ValueError(f"{what}s must be ids (K,), (i, j) pairs or (face, row, col) triples, got shape {arr.shape}")
    arr = arr.reshape(-1, 3)
    ids = index.lookup(arr[:, 0], arr[:, 1], arr[:, 2])
    if (ids < 0).any():
        f, r, c = (int(v) for v in arr[np.flatnonzero(ids < 0)[0]])
        if len(index.faces) == 1:
            R, C = (int(v) for v in index.face_shape[0])
            raise ValueError(f"{what} ({r}, {c}) lies outside the {R} x {C} sheet")
        raise ValueError(f"{what} (face {f}, row {r}, col {c}) is not a cell of the weave")
    return ids


def mirror_ids(ids, index: CellIndex, mirror: str) -> np.ndarray:
    """Add the mirror images of cells within their own face.

    Parameters
    ----------
    ids : (K,) int
        Cell ids.
    index : CellIndex
    mirror : {"none", "x", "y", "xy"}
        "x" flips the row within the face's grid (a sheet's i), "y" the col (j), "xy" both and the point
        reflection. Images that fall where a face has no cell are dropped.

    Returns
    -------
    (K',) int64, sorted unique ids (the same cells as :func:`mirror_cells` on a sheet).
    """
    if mirror not in MIRRORS:
        raise ValueError(f"mirror must be one of {MIRRORS}, got {mirror!r}")
    ids = cell_ids(index, ids)
    f, r, c = index.address[ids].T
    k = index._slot(f)
    R, C = index.face_shape[k, 0], index.face_shape[k, 1]
    parts = [ids]
    if mirror in ("x", "xy"):
        parts.append(index.lookup(f, R - 1 - r, c))
    if mirror in ("y", "xy"):
        parts.append(index.lookup(f, r, C - 1 - c))
    if mirror == "xy":
        parts.append(index.lookup(f, R - 1 - r, C - 1 - c))
    out = np.concatenate(parts)
    return np.unique(out[out >= 0])


def mirror_ids_reference(ids, weave: Weave, mirror: str) -> np.ndarray:
    """Slow obvious version of :func:`mirror_ids`: search every cell for each image's address."""
    addr = [tuple(int(v) for v in a) for a in np.asarray(weave.address)]
    where = {a: p for p, a in enumerate(addr)}
    out = set()
    for p in np.asarray(ids).reshape(-1):
        f, r, c = addr[int(p)]
        R = 1 + max(a[1] for a in addr if a[0] == f)
        C = 1 + max(a[2] for a in addr if a[0] == f)
        images = [(f, r, c)]
        if mirror in ("x", "xy"):
            images.append((f, R - 1 - r, c))
        if mirror in ("y", "xy"):
            images.append((f, r, C - 1 - c))
        if mirror == "xy":
            images.append((f, R - 1 - r, C - 1 - c))
        out.update(where[a] for a in images if a in where)
    return np.array(sorted(out), dtype=np.int64)


def _same_face(index: CellIndex, p: int, q: int, tool: str) -> tuple[int, np.ndarray, np.ndarray]:
    fp, fq = int(index.address[p, 0]), int(index.address[q, 0])
    if fp != fq:
        raise ValueError(f"the {tool} tool works within one face: cell {p} is on face {fp}, cell {q} on face {fq}")
    return fp, index.address[p, 1:], index.address[q, 1:]


def rectangle_ids(p: int, q: int, index: CellIndex) -> np.ndarray:
    """Cell ids of the rectangle of rows and cols spanned by cells p and q of one face: (K,) int64.

    Positions of the rectangle where the face has no cell are skipped; cells on different faces are a
    ValueError (a rectangle across a fold has no meaning on the board).
    """
    (p,), (q,) = cell_ids(index, [p]), cell_ids(index, [q])
    f, a, b = _same_face(index, p, q, "rectangle")
    rc = rectangle_cells(a, b)
    ids = index.lookup(np.full(len(rc), f), rc[:, 0], rc[:, 1])
    return ids[ids >= 0]


def line_ids(p: int, q: int, index: CellIndex) -> np.ndarray:
    """Cell ids of the straight line of cells from p to q on one face (:func:`line_cells` in (row, col))."""
    (p,), (q,) = cell_ids(index, [p]), cell_ids(index, [q])
    f, a, b = _same_face(index, p, q, "line")
    rc = line_cells(a, b)
    ids = index.lookup(np.full(len(rc), f), rc[:, 0], rc[:, 1])
    return ids[ids >= 0]


def paint_theta(theta: np.ndarray, ids, value: bool | None) -> np.ndarray:
    """Set (value True/False) or toggle (None) cells of a (P,) pattern; returns a new (P,) bool array.

    A cell listed twice is toggled once.
    """
    out = np.array(theta, dtype=bool, copy=True).reshape(-1)
    ids = np.unique(np.asarray(ids, dtype=np.int64))
    if value is None:
        out[ids] ^= True
    else:
        out[ids] = bool(value)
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
    fd = df.Design(weave_spec=design.weave_spec, theta=design.theta.copy(), material=design.material, target=target,
                   **meta)
    fd._cache["weave"] = design.weave()  # built once per weave already
    return fd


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
    spec = dict(fd.weave_spec)
    kind = spec.pop("kind")
    target = None
    if fd.target is not None:
        target = {"path": str(fd.target.path), "scale": float(fd.target.scale)}
    meta = {"name": fd.name, "notes": fd.notes, "preset": fd.preset, "end_allowance": float(fd.end_allowance)}
    try:
        params = weave_params(kind, spec)
        pattern = fd.pattern if kind == "sheet" else fd.theta
        return Design(pattern=pattern, material=fd.material, target=target, meta=meta, weave_kind=kind,
                      weave_params=None if kind == "sheet" else params)
    except ValueError as exc:  # e.g. a weave too large for the app
        raise ValueError(f"{source}: {exc}") from exc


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
        block, n = snag_blocks(d.weave(), d.theta)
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

    # -- painting (cells: ids (K,), sheet (i, j) pairs or (face, row, col) triples; see cell_ids)
    def cell_id(self, *cell) -> int:
        """Cell id of ``(p,)``, a sheet's ``(i, j)`` or ``(face, row, col)`` in the current weave."""
        d = self.design
        arr = [cell[0]] if len(cell) == 1 else [tuple(cell)]
        return int(cell_ids(d.cell_index(), arr)[0])

    def toggle(self, i: int, j: int, mirror: str = "none") -> bool:
        """Toggle sheet cell (i, j) (and its mirror images); :meth:`toggle_cell` takes any weave's cell id."""
        with self._editing():
            return self.toggle_cell(self.cell_id(i, j), mirror)

    def toggle_cell(self, p: int, mirror: str = "none") -> bool:
        with self._editing():
            d = self._design
            ids = mirror_ids([p], d.cell_index(), mirror)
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
            ids = mirror_ids(cell_ids(d.cell_index(), cells), d.cell_index(), mirror)
            return self._commit(d.with_pattern(self._painted(d, ids, value)), "paint")

    def rectangle(self, a, b, value: bool = True, mirror: str = "none") -> bool:
        """Paint the rectangle between cells a and b (sheet (i, j), (face, row, col) or id) of one face."""
        with self._editing():
            d = self._design
            return self.paint(rectangle_ids(self.cell_id(*np.atleast_1d(a)), self.cell_id(*np.atleast_1d(b)),
                                            d.cell_index()), value, mirror)

    def line(self, a, b, value: bool = True, mirror: str = "none") -> bool:
        """Paint the straight line of cells from a to b of one face."""
        with self._editing():
            d = self._design
            return self.paint(line_ids(self.cell_id(*np.atleast_1d(a)), self.cell_id(*np.atleast_1d(b)),
                                       d.cell_index()), value, mirror)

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
                del self._undo[:-self._limit]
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
            if d.weave_key == _spec_key(kind, p):
                return False
            self.pending_anchor = None
            return self._commit(empty_design_for(d, kind, p), "weave")

    def set_material(self, material: Material) -> bool:
        with self._editing():
            d = self._design
            return self._commit(d.replace(material=material), "material")

    def set_target(self, target: dict | None) -> bool:
        with self._editing():
            d = self._design
            return self._commit(d.replace(target=target), "target")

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
        except (OSError, OutputError) as exc:  # a full disk must not kill the app; retry on the next edit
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
