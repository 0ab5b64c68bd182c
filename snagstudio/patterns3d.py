"""patterns3d.py
-----------------
Per-face text form of snag patterns for any weave (cones, saddles, columns, polycube surfaces).

An optional first header ``[weave SPEC]`` names the weave (SPEC as in :func:`snagstudio.design.parse_weave_spec`,
e.g. ``[weave cone:7]``), so that a file can be read without being told its weave
(``snagstudio solve`` and ``snagstudio design`` write and read it).

Each face (sector) of the weave is a block headed ``[face k]`` (``[sector k]`` is accepted too),
followed by one line per row of that face: character c of row r is the cell with address
(k, r, c), ``#`` a snag, ``.`` substrate, ``-`` a position of the face's bounding grid that has no cell
(polycube faces need not be rectangles). ``;`` starts a comment, blank lines are ignored, spaces inside
a row are ignored. Every face of the weave must appear exactly once, with exactly its rows and columns.

    ; cone n=3
    [weave cone:3]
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

from .design import WEAVE_SPEC_HELP, build_weave, parse_weave_spec, weave_spec_text  # noqa: F401  (the spec texts)
from .patterns import SNAG, SUBSTRATE, read_text_file, write_atomic

NO_CELL = "-"
_HEADER = re.compile(r"^\[\s*(face|sector)\s+(-?\d+)\s*\]$", re.IGNORECASE)
_WEAVE_HEADER = re.compile(r"^\[\s*weave\s+([^\]]*?)\s*\]$", re.IGNORECASE)


def _same_weave(a, b) -> bool:
    return (
        a.n_cells == b.n_cells
        and np.array_equal(a.cells, b.cells)
        and np.allclose(a.points, b.points)
        and np.array_equal(a.address, b.address)
    )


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


def format_face_pattern(weave, theta, comment: str | None = None, spec=None) -> str:
    """Write θ (P,) of ``weave`` in the per-face text form (inverse of :func:`parse_face_pattern`).

    ``spec`` (text or dict, see :func:`parse_weave_spec`) adds the ``[weave SPEC]`` header so the
    file names its weave; it must describe ``weave``.
    """
    theta = weave.pattern_to_theta(theta)
    lines = [f"; {c}" for c in (comment.splitlines() if comment else [])]
    if spec is not None:
        parsed = parse_weave_spec(spec)
        built = build_weave(parsed)
        if not _same_weave(built, weave):
            raise ValueError(f"weave spec {weave_spec_text(parsed)!r} does not describe this {weave.name} weave of {weave.n_cells} cells")
        lines.append(f"[weave {weave_spec_text(parsed)}]")
    for f, (_, cell_at) in face_grids(weave).items():
        lines.append(f"[face {f}]")
        chars = np.where(cell_at < 0, NO_CELL, np.where(theta[np.maximum(cell_at, 0)], SNAG, SUBSTRATE))
        lines += ["".join(row) for row in chars]
    return "\n".join(lines) + "\n"


def weave_header(text: str, source: str = "<text>") -> tuple[dict | None, int]:
    """The ``[weave SPEC]`` header of a per-face pattern text, if it has one.

    Returns
    -------
    (dict or None, int)
        The parsed spec (:func:`parse_weave_spec`) and its line number (0 when there is none).
        Only the first non-comment line can be the header.
    """
    for lineno, raw in enumerate(text.splitlines(), start=1):
        line = raw.split(";", 1)[0].strip()
        if not line:
            continue
        m = _WEAVE_HEADER.match(line)
        if not m:
            return None, 0
        try:
            return parse_weave_spec(m.group(1)), lineno
        except ValueError as exc:
            raise ValueError(f"{source}: line {lineno}: {exc}") from None
    return None, 0


def is_face_pattern_text(text: str) -> bool:
    """True when the first non-comment line is a ``[weave ...]`` or ``[face k]`` header (not a sheet grid)."""
    for raw in text.splitlines():
        line = raw.split(";", 1)[0].strip()
        if line:
            return line.startswith("[")
    return False


def parse_face_pattern(text: str, weave=None, source: str = "<text>") -> np.ndarray:
    """Parse the per-face text form into θ, (P,) bool, for ``weave``.

    Parameters
    ----------
    text : str
    weave : Weave, optional
        The weave the pattern is for. When omitted the text must name it in a ``[weave SPEC]``
        header (use :func:`parse_weave_pattern` to get that weave back too); when both are given
        they must agree.

    Raises
    ------
    ValueError
        Naming the source, line and column (or face) of the first problem: an unknown or repeated
        face, rows before any header, a bad character, a snag where the face has no cell, a cell
        written as ``-``, or a face with the wrong number of rows or columns, or a face left out;
        no weave given or named; a ``[weave]`` header that disagrees with ``weave``.
    """
    return parse_weave_pattern(text, weave, source)[1]


def parse_weave_pattern(text: str, weave=None, source: str = "<text>"):
    """Like :func:`parse_face_pattern`, returning ``(weave, theta (P,) bool, spec dict or None)``."""
    spec, spec_line = weave_header(text, source)
    if spec is not None:
        built = build_weave(spec)
        if weave is None:
            weave = built
        elif not _same_weave(built, weave):
            raise ValueError(
                f"{source}: line {spec_line}: the file is for weave {weave_spec_text(spec)!r} "
                f"({built.n_cells} cells), not this {weave.name} weave of {weave.n_cells} cells"
            )
    elif weave is None:
        raise ValueError(
            f"{source}: the pattern does not name its weave; add a first line like '[weave cone:7]' or give the weave ({WEAVE_SPEC_HELP})"
        )
    grids = face_grids(weave)
    rows: dict[int, list[tuple[int, str]]] = {}
    current = None
    for lineno, raw in enumerate(text.splitlines(), start=1):
        line = raw.split(";", 1)[0].strip()
        if not line:
            continue
        if lineno == spec_line:
            continue
        m = _HEADER.match(line)
        if m:
            f = int(m.group(2))
            if f not in grids:
                raise ValueError(f"{source}: line {lineno}: the {weave.name} weave has no face {f} (faces {sorted(grids)})")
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
                    raise ValueError(f"{source}: line {lineno}, column {c + 1}: {ch!r} is not '#' (snag), '.' (substrate) or '-' (no cell)")
                if p < 0 and ch != NO_CELL:
                    raise ValueError(f"{source}: line {lineno}, column {c + 1}: face {f} has no cell at row {r}, col {c}; write '-' there")
                if p >= 0 and ch == NO_CELL:
                    raise ValueError(
                        f"{source}: line {lineno}, column {c + 1}: cell {p} (face {f}, row {r}, col {c}) exists; write '#' or '.'"
                    )
                if ch == SNAG:
                    theta[p] = True
    return weave, theta, spec


def read_face_pattern(path: str | os.PathLike, weave=None) -> np.ndarray:
    """Read a per-face pattern file for ``weave`` (or the weave its header names); errors name the file.

    Returns θ (P,) bool.
    """
    text, p = read_text_file(path)
    return parse_face_pattern(text, weave, source=str(p))


def read_weave_pattern(path: str | os.PathLike, weave=None):
    """Read a per-face pattern file: ``(weave, theta (P,) bool, spec dict or None)``; errors name the file."""
    text, p = read_text_file(path)
    return parse_weave_pattern(text, weave, source=str(p))


def write_face_pattern(path: str | os.PathLike, weave, theta, comment: str | None = None, spec=None) -> None:
    """Write θ of ``weave`` as a per-face pattern file (atomically); ``spec`` adds the ``[weave]`` header."""
    write_atomic(path, format_face_pattern(weave, theta, comment, spec=spec))
