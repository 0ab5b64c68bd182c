"""patterns.py
---------------
Plain-text snag patterns: ``#`` snag, ``.`` substrate, one row per line; blank lines and ``;``
comments are allowed. Character c of row r is ``pattern[r, c]`` (cell at x index r, y index c).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

SNAG, SUBSTRATE = "#", "."


def grid_from_rows(rows, source: str, unit: str = "cells", empty: str = "empty pattern") -> np.ndarray:
    """The (M, N) bool grid of a pattern file's rows, shared by the text and CSV readers.

    Parameters
    ----------
    rows : iterable of (int, list of bool)
        The file's line number and cells of each non-blank row.
    source, unit, empty : str
        The file, what a row is made of and what an empty file is, for the error messages.

    Raises ValueError naming the first row whose length differs from the first row's, or no rows.
    """
    grid: list[list[bool]] = []
    for lineno, row in rows:
        if grid and len(row) != len(grid[0]):
            raise ValueError(f"{source}: line {lineno} has {len(row)} {unit}, earlier rows have {len(grid[0])}")
        grid.append(row)
    if not grid:
        raise ValueError(f"{source}: no pattern rows found ({empty})")
    return np.array(grid, dtype=bool)


def parse_pattern_text(text: str, source: str = "<text>") -> np.ndarray:
    """Parse a text grid into an (M, N) bool pattern.

    Raises ValueError naming the file, line and column of the first bad character.
    """

    def rows():
        for lineno, raw in enumerate(text.splitlines(), start=1):
            line = raw.split(";", 1)[0].strip().replace(" ", "")
            if not line:
                continue
            bad = line.strip(SNAG + SUBSTRATE)
            if bad:
                col = line.index(bad[0])
                raise ValueError(f"{source}: line {lineno}, column {col + 1}: {bad[0]!r} is not '#' (snag) or '.' (substrate)")
            yield lineno, [ch == SNAG for ch in line]

    return grid_from_rows(rows(), source)


#: the largest text file a pattern or design is read from: a design holds at most 1,000,000 cells
#: (snagstudio.design.MAX_DESIGN_CELLS), a few MB as text; a larger file is not read into memory
MAX_TEXT_BYTES = 64 * 2**20


def read_text_file(path: str | os.PathLike, what: str = "pattern file") -> tuple[str, Path]:
    """UTF-8 text of a file (a leading byte-order mark, as Windows editors write, is dropped) and its
    Path; an :class:`~snagstudio.errors.InputError` naming the file when it cannot be read."""
    from snagstudio.errors import InputError

    p = Path(path)
    if p.is_dir():
        raise InputError(f"cannot read {what} {p}: it is a folder, not a file")
    if not p.exists():
        raise InputError(f"cannot read {what} {p}: no such file")
    try:
        size = p.stat().st_size
        if size > MAX_TEXT_BYTES:
            raise InputError(
                f"cannot read {what} {p}: it is {size / 2**20:.0f} MB, more than a {what} can be ({MAX_TEXT_BYTES // 2**20} MB)"
            )
        return p.read_text(encoding="utf-8-sig"), p
    except UnicodeDecodeError as exc:
        raise InputError(f"cannot read {what} {p}: not UTF-8 text ({exc.reason} at byte {exc.start})") from exc
    except OSError as exc:
        raise InputError(f"cannot read {what} {p}: {exc.strerror or exc}") from exc


def read_design_json(path: str | os.PathLike) -> tuple[object, Path]:
    """The parsed JSON of a design file and its Path; an :class:`~snagstudio.errors.InputError` naming the
    file (and the line and column of a JSON error) when it cannot be read."""
    import json

    from snagstudio.errors import InputError

    p = Path(path)
    if not p.exists():
        raise InputError(f"design file {p} does not exist")
    text, _ = read_text_file(p, what="design file")
    try:
        return json.loads(text), p
    except json.JSONDecodeError as exc:
        raise InputError(f"{p}: not valid JSON: line {exc.lineno}, column {exc.colno}: {exc.msg}") from None


def read_pattern(path: str | os.PathLike) -> np.ndarray:
    """Read a text pattern file; errors name the file."""
    text, p = read_text_file(path)
    return parse_pattern_text(text, source=str(p))


def format_pattern_text(pattern, comment: str | None = None) -> str:
    """Inverse of :func:`parse_pattern_text`."""
    arr = np.asarray(pattern, dtype=bool)
    if arr.ndim != 2:
        raise ValueError(f"a text pattern must be 2D, got shape {arr.shape}")
    lines = [f"; {c}" for c in (comment.splitlines() if comment else [])]
    lines += ["".join(SNAG if v else SUBSTRATE for v in row) for row in arr]
    return "\n".join(lines) + "\n"


def write_atomic(path: str | os.PathLike, data: str | bytes) -> None:
    """Write a file atomically (temp file in the same folder, then rename).

    Text is written as UTF-8. On any failure the temp file is removed and the old file (if any) is
    left as it was; the :class:`~snagstudio.errors.OutputError` names ``path``, not the temp file.
    """
    from snagstudio.errors import OutputError

    p = Path(path)
    if p.is_dir():
        raise OutputError(f"cannot write {p}: it is a folder")
    tmp = p.with_name(f".{p.name}.tmp{os.getpid()}")
    mode = "wb" if isinstance(data, bytes) else "w"
    kwargs = {} if isinstance(data, bytes) else {"encoding": "utf-8"}
    try:
        with open(tmp, mode, **kwargs) as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, p)
    except OSError as exc:
        raise OutputError(f"cannot write {p}: {exc.strerror or exc}") from exc
    finally:
        try:
            tmp.unlink()
        except FileNotFoundError:  # renamed into place (the usual case) or never made
            pass
        except OSError:
            pass
