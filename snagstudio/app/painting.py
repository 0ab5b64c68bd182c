"""painting.py
-------------
The painting tools as whole-array kernels, with no viser in sight: toggle, paint, rectangle, line, mirror,
resize on a sheet's (i, j) cells, and the same on any weave's cell ids through its (face, row, col) addresses
(mirror, rectangle and line act within one face).
"""

from __future__ import annotations

import numpy as np


from .design import MAX_SHEET, CellIndex

MIRRORS = ("none", "x", "y", "xy")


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
    ii, jj = np.meshgrid(np.arange(min(i0, i1), max(i0, i1) + 1), np.arange(min(j0, j1), max(j0, j1) + 1), indexing="ij")
    return np.column_stack([ii.ravel(), jj.ravel()])


def line_cells(a, b) -> np.ndarray:
    """Cells of a straight line from cell a to cell b (both included), one per step along the longer axis.

    Sampled at every integer step of the longer axis and rounded half away from zero, which
    gives the same cells as Bresenham's algorithm (the tests check this against a slow obvious version).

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
    out[di : di + m, dj : dj + n] = src[si : si + m, sj : sj + n]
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
            raise ValueError(
                f"{what} (i, j) = {tuple(int(v) for v in arr.reshape(-1, 2)[0])} names a sheet cell; "
                "cells of a 3D weave are (face, row, col) or cell ids"
            )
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
