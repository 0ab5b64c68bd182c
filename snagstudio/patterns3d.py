"""patterns3d.py
-----------------
Per-face text form of snag patterns for any weave (cones, saddles, columns, polycube surfaces).

Each face (sector) of the weave is a block headed ``[face k]`` (``[sector k]`` is accepted too),
followed by one line per row of that face: character c of row r is the cell with address
(k, r, c), ``#`` a snag, ``.`` substrate, ``-`` a position of the face's bounding grid that has no cell
(polycube faces need not be rectangles). ``;`` starts a comment, blank lines are ignored, spaces inside
a row are ignored. Every face of the weave must appear exactly once, with exactly its rows and columns.

    ; cone n=3
    [face 0]
    ...
    .#.
    ...
    [face 1]
    ...
"""

from __future__ import annotations

import os
import re

import numpy as np

from .patterns import SNAG, SUBSTRATE, read_text_file, write_atomic

NO_CELL = "-"
_HEADER = re.compile(r"^\[\s*(face|sector)\s+(-?\d+)\s*\]$", re.IGNORECASE)


def face_grids(weave) -> dict[int, tuple[tuple[int, int], np.ndarray]]:
    """The bounding grid of every face.

    Returns
    -------
    dict face -> ((rows, cols), cell_at)
        ``cell_at`` is a (rows, cols) int64 array of the cell at each (row, col), -1 where none.
    """
    addr = np.asarray(weave.address)
    if (addr[:, 1:] < 0).any():
        p = int(np.flatnonzero((addr[:, 1:] < 0).any(axis=1))[0])
        raise ValueError(f"cell {p} has a negative (row, col) address {tuple(int(v) for v in addr[p])}")
    out = {}
    for f in np.unique(addr[:, 0]):  # a handful of faces
        sel = np.flatnonzero(addr[:, 0] == f)
        shape = (int(addr[sel, 1].max()) + 1, int(addr[sel, 2].max()) + 1)
        cell_at = np.full(shape, -1, dtype=np.int64)
        cell_at[addr[sel, 1], addr[sel, 2]] = sel
        out[int(f)] = (shape, cell_at)
    return out


def format_face_pattern(weave, theta, comment: str | None = None) -> str:
    """Write θ (P,) of ``weave`` in the per-face text form (inverse of :func:`parse_face_pattern`)."""
    theta = weave.pattern_to_theta(theta)
    lines = [f"; {c}" for c in (comment.splitlines() if comment else [])]
    for f, (_, cell_at) in face_grids(weave).items():
        lines.append(f"[face {f}]")
        chars = np.where(cell_at < 0, NO_CELL, np.where(theta[np.maximum(cell_at, 0)], SNAG, SUBSTRATE))
        lines += ["".join(row) for row in chars]
    return "\n".join(lines) + "\n"


def parse_face_pattern(text: str, weave, source: str = "<text>") -> np.ndarray:
    """Parse the per-face text form into θ, (P,) bool, for ``weave``.

    Raises
    ------
    ValueError
        Naming the source, line and column (or face) of the first problem: an unknown or repeated
        face, rows before any header, a bad character, a snag where the face has no cell, a cell
        written as ``-``, or a face with the wrong number of rows or columns, or a face left out.
    """
    grids = face_grids(weave)
    rows: dict[int, list[tuple[int, str]]] = {}
    current = None
    for lineno, raw in enumerate(text.splitlines(), start=1):
        line = raw.split(";", 1)[0].strip()
        if not line:
            continue
        m = _HEADER.match(line)
        if m:
            f = int(m.group(2))
            if f not in grids:
                raise ValueError(f"{source}: line {lineno}: the {weave.name} weave has no face {f} "
                                 f"(faces {sorted(grids)})")
            if f in rows:
                raise ValueError(f"{source}: line {lineno}: face {f} appears twice")
            rows[f] = []
            current = f
            continue
        if line.startswith("["):
            raise ValueError(f"{source}: line {lineno}: {line!r} is not a face header like '[face 0]'")
        if current is None:
            raise ValueError(f"{source}: line {lineno}: pattern row before any '[face k]' header")
        rows[current].append((lineno, line.replace(" ", "")))
    theta = np.zeros(weave.n_cells, dtype=bool)
    for f, ((nr, nc), cell_at) in grids.items():
        if f not in rows:
            raise ValueError(f"{source}: face {f} is missing (the {weave.name} weave has faces {sorted(grids)})")
        got = rows[f]
        if len(got) != nr:
            raise ValueError(f"{source}: face {f} has {len(got)} rows, the weave's face {f} has {nr}")
        for r, (lineno, line) in enumerate(got):
            if len(line) != nc:
                raise ValueError(f"{source}: line {lineno} (face {f}, row {r}) has {len(line)} cells, face {f} has {nc} columns")
            for c, ch in enumerate(line):
                p = cell_at[r, c]
                if ch not in (SNAG, SUBSTRATE, NO_CELL):
                    raise ValueError(f"{source}: line {lineno}, column {c + 1}: {ch!r} is not '#' (snag), "
                                     f"'.' (substrate) or '-' (no cell)")
                if p < 0 and ch != NO_CELL:
                    raise ValueError(f"{source}: line {lineno}, column {c + 1}: face {f} has no cell at row {r}, "
                                     f"col {c}; write '-' there")
                if p >= 0 and ch == NO_CELL:
                    raise ValueError(f"{source}: line {lineno}, column {c + 1}: cell {p} (face {f}, row {r}, col {c}) "
                                     f"exists; write '#' or '.'")
                if ch == SNAG:
                    theta[p] = True
    return theta


def read_face_pattern(path: str | os.PathLike, weave) -> np.ndarray:
    """Read a per-face pattern file for ``weave``; errors name the file. Returns θ (P,) bool."""
    text, p = read_text_file(path)
    return parse_face_pattern(text, weave, source=str(p))


def write_face_pattern(path: str | os.PathLike, weave, theta, comment: str | None = None) -> None:
    """Write θ of ``weave`` as a per-face pattern file (atomically)."""
    write_atomic(path, format_face_pattern(weave, theta, comment))
