"""design_file.py
------------------
The JSON design file (a versioned schema, see ``docs/design-file.md``) and CSV snag patterns.

A design file holds one :class:`snagstudio.design.Design`: the weave, the ribbon material, the snag
pattern, an optional target surface and the solver preset, plus the end allowance the fabrication sheet
adds to every ribbon. Files are validated on load; every error is a ValueError that names the file and
the offending key or cell, and nothing is half-loaded.

The plain-text grid format (``#``/``.``) lives in :mod:`snagstudio.patterns`; this module reuses it.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import numpy as np

from snagstudio.design import (  # noqa: F401  (Design, TargetRef, sheet_design: the type a design file holds)
    DEFAULT_END_ALLOWANCE,
    DEFAULT_PRESET,
    MAX_DESIGN_CELLS,
    WEAVE_KINDS,
    Design,
    TargetRef,
    build_weave,
    check_weave_spec,
    sheet_design,
)
from snagstudio.patterns import (
    format_pattern_text,
    grid_from_rows,
    parse_pattern_text,
    read_design_json,
    read_pattern,
    read_text_file,
    write_atomic,
)

FORMAT_NAME = "snagstudio-design"
SCHEMA_VERSION = 1

_TOP_KEYS = {"format", "version", "name", "weave", "material", "pattern", "target", "solver", "fabrication", "notes"}


def _check_pattern(raw, weave, where: str) -> np.ndarray:
    """Pattern object -> (P,) bool theta."""
    if not isinstance(raw, dict) or len(raw) != 1 or next(iter(raw)) not in ("rows", "cells"):
        raise ValueError(f'{where}: \'pattern\' must be {{"rows": ["..#..", ...]}} (sheets) or {{"cells": [index, ...]}}, got {raw!r}')
    key, value = next(iter(raw.items()))
    if key == "rows":
        if weave.grid_shape is None:
            raise ValueError(f"{where}: pattern.rows only works for sheets; use pattern.cells for a {weave.name}")
        if not isinstance(value, list) or not all(isinstance(r, str) for r in value):
            raise ValueError(f"{where}: pattern.rows must be a list of strings of '#' and '.'")
        grid = parse_pattern_text("\n".join(value), source=f"{where}: pattern.rows")
        if grid.shape != tuple(weave.grid_shape):
            raise ValueError(
                f"{where}: pattern.rows is {grid.shape[0]} x {grid.shape[1]} cells, weave is {weave.grid_shape[0]} x {weave.grid_shape[1]}"
            )
        return weave.pattern_to_theta(grid)
    if not isinstance(value, list):
        raise ValueError(f"{where}: pattern.cells must be a list of cell indices")
    theta = np.zeros(weave.n_cells, dtype=bool)
    for k, c in enumerate(value):
        if isinstance(c, bool) or not isinstance(c, int) or not 0 <= c < weave.n_cells:
            raise ValueError(f"{where}: pattern.cells[{k}] = {c!r} is not a cell index in 0..{weave.n_cells - 1}")
        if theta[c]:
            raise ValueError(f"{where}: pattern.cells lists cell {c} twice")
        theta[c] = True
    return theta


def _check_number(value, where: str, name: str, positive: bool = False, nonneg: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ValueError(f"{where}: {name} must be a finite number, got {value!r}")
    if positive and value <= 0:
        raise ValueError(f"{where}: {name} must be > 0, got {value!r}")
    if nonneg and value < 0:
        raise ValueError(f"{where}: {name} must be >= 0, got {value!r}")
    return float(value)


def parse_design(data, source: str = "<design>", base_dir=None, check_target: bool = True) -> Design:
    """Validate a decoded design object and build a :class:`Design`.

    Parameters
    ----------
    data : dict
        Decoded JSON (see ``docs/design-file.md``).
    source : str
        Name used in error messages (the file).
    base_dir : path, optional
        Folder relative target paths are resolved against (default: current folder).
    check_target : bool
        Require the target file to exist.

    Raises
    ------
    ValueError
        Naming ``source`` and the bad key, value or cell.
    """
    from solver.model.material import Material

    where = source
    if not isinstance(data, dict):
        raise ValueError(f"{where}: a design file must hold a JSON object, got {type(data).__name__}")
    if data.get("format") != FORMAT_NAME:
        raise ValueError(f"{where}: 'format' must be {FORMAT_NAME!r}, got {data.get('format')!r}")
    version = data.get("version")
    if isinstance(version, bool) or not isinstance(version, int):
        raise ValueError(f"{where}: 'version' must be an integer, got {version!r}")
    if version > SCHEMA_VERSION or version < 1:
        raise ValueError(f"{where}: design schema version {version} is not supported (this snagstudio reads 1..{SCHEMA_VERSION})")
    unknown = sorted(set(data) - _TOP_KEYS)
    if unknown:
        raise ValueError(f"{where}: unknown key(s) {unknown}; allowed: {sorted(_TOP_KEYS)}")
    for key in ("weave", "pattern"):
        if key not in data:
            raise ValueError(f"{where}: missing required key {key!r}")

    spec = check_weave_spec(data["weave"], where)
    weave = build_weave(spec)
    theta = _check_pattern(data["pattern"], weave, where)

    mat_raw = data.get("material", {})
    if not isinstance(mat_raw, dict):
        raise ValueError(f"{where}: 'material' must be an object of Material fields, got {mat_raw!r}")
    try:
        material = Material.from_dict(mat_raw)
    except (ValueError, TypeError) as exc:
        raise ValueError(f"{where}: material: {exc}") from exc

    target = None
    t_raw = data.get("target")
    if t_raw is not None:
        if not isinstance(t_raw, dict) or "path" not in t_raw or not isinstance(t_raw["path"], str):
            raise ValueError(f'{where}: \'target\' must be null or {{"path": "file", "scale": 1.0}}, got {t_raw!r}')
        bad = sorted(set(t_raw) - {"path", "scale"})
        if bad:
            raise ValueError(f"{where}: unknown target key(s) {bad} (allowed: ['path', 'scale'])")
        scale = _check_number(t_raw.get("scale", 1.0), where, "target.scale", positive=True)
        p = Path(t_raw["path"])
        if not p.is_absolute() and base_dir is not None:
            p = Path(base_dir) / p
        if check_target and not p.is_file():
            raise ValueError(f"{where}: target file {p} does not exist")
        target = TargetRef(path=p, scale=scale)

    s_raw = data.get("solver", {})
    if not isinstance(s_raw, dict) or sorted(set(s_raw) - {"preset"}):
        raise ValueError(f"{where}: 'solver' must be an object {{\"preset\": name}}, got {s_raw!r}")
    preset = s_raw.get("preset", DEFAULT_PRESET)
    if not isinstance(preset, str) or not preset:
        raise ValueError(f"{where}: solver.preset must be a non-empty string, got {preset!r}")
    known = _known_presets()
    if known is not None and preset not in known:
        raise ValueError(f"{where}: solver.preset {preset!r} is not one of {sorted(known)}")

    f_raw = data.get("fabrication", {})
    if not isinstance(f_raw, dict) or sorted(set(f_raw) - {"end_allowance"}):
        raise ValueError(f"{where}: 'fabrication' must be an object {{\"end_allowance\": mm}}, got {f_raw!r}")
    allowance = _check_number(f_raw.get("end_allowance", DEFAULT_END_ALLOWANCE), where, "fabrication.end_allowance", nonneg=True)
    name = data.get("name", "design")
    notes = data.get("notes", "")
    for key, v in (("name", name), ("notes", notes)):
        if not isinstance(v, str):
            raise ValueError(f"{where}: {key!r} must be a string, got {v!r}")
    return Design(
        weave_spec=spec, theta=theta, material=material, target=target, preset=preset, end_allowance=allowance, name=name, notes=notes
    )


def _known_presets():
    """Preset names the solver publishes, or None if it publishes none (then any name passes)."""
    try:
        import solver
    except ImportError:
        return None
    presets = getattr(solver, "PRESETS", None)
    return set(presets) if presets else None


def load_design(path, check_target: bool = True) -> Design:
    """Read and validate a JSON design file.

    Parameters
    ----------
    path : str or PathLike
    check_target : bool
        Require the target file (resolved against the design's folder) to exist.

    Returns
    -------
    Design
    """
    from snagstudio.errors import InputError

    data, p = read_design_json(path)
    try:
        return parse_design(data, source=str(p), base_dir=p.parent, check_target=check_target)
    except InputError:
        raise
    except ValueError as exc:
        raise InputError(str(exc)) from exc


def design_to_dict(design: Design, base_dir=None) -> dict:
    """The JSON object for ``design`` (inverse of :func:`parse_design`).

    Parameters
    ----------
    design : Design
    base_dir : path, optional
        Store the target path relative to this folder when it lies inside it.
    """
    weave = design.weave
    if weave.grid_shape is not None:
        pattern = {"rows": format_pattern_text(weave.theta_to_pattern(design.theta)).splitlines()}
    else:
        pattern = {"cells": [int(c) for c in np.flatnonzero(design.theta)]}
    target = None
    if design.target is not None:
        tp = Path(design.target.path)
        if base_dir is not None:
            try:
                tp = Path(os.path.relpath(tp, base_dir))
            except ValueError:  # another drive on Windows
                pass
        target = {"path": tp.as_posix(), "scale": design.target.scale}
    return {
        "format": FORMAT_NAME,
        "version": SCHEMA_VERSION,
        "name": design.name,
        "weave": dict(design.weave_spec),
        "material": design.material.to_dict(),
        "pattern": pattern,
        "target": target,
        "solver": {"preset": design.preset},
        "fabrication": {"end_allowance": design.end_allowance},
        "notes": design.notes,
    }


def save_design(design: Design, path) -> Path:
    """Write ``design`` as JSON (atomically); the target path is stored relative to the file."""
    p = Path(path)
    data = design_to_dict(design, base_dir=p.parent)
    write_atomic(p, json.dumps(data, indent=2) + "\n")
    return p


# ---------------------------------------------------------------------------------------------- CSV


def parse_pattern_csv(text: str, source: str = "<csv>") -> np.ndarray:
    """Parse a CSV grid of 0/1 (row r, column c = ``pattern[r, c]``) into (M, N) bool.

    Blank lines are skipped; whitespace around values is ignored.

    Raises
    ------
    ValueError
        Naming the line and column of the first value that is not 0 or 1, or a ragged row.
    """
    import csv
    import io

    def rows():
        for lineno, rec in enumerate(csv.reader(io.StringIO(text)), start=1):
            vals = [v.strip() for v in rec]
            if not any(vals):
                continue
            for col, v in enumerate(vals, start=1):
                if v not in ("0", "1"):
                    raise ValueError(f"{source}: line {lineno}, column {col}: {v!r} is not 0 (substrate) or 1 (snag)")
            yield lineno, [v == "1" for v in vals]

    return grid_from_rows(rows(), source, unit="values", empty="empty CSV")


def format_pattern_csv(pattern) -> str:
    """Inverse of :func:`parse_pattern_csv`."""
    arr = np.asarray(pattern, dtype=bool)
    if arr.ndim != 2:
        raise ValueError(f"a CSV pattern must be 2D, got shape {arr.shape}")
    return "\n".join(",".join("1" if v else "0" for v in row) for row in arr) + "\n"


def read_pattern_csv(path) -> np.ndarray:
    """Read a CSV pattern file; errors name the file."""
    text, p = read_text_file(path)
    return parse_pattern_csv(text, source=str(p))


def write_pattern_csv(pattern, path) -> Path:
    """Write an (M, N) pattern as CSV (atomically)."""
    p = Path(path)
    write_atomic(p, format_pattern_csv(pattern))
    return p


def read_any_pattern(path) -> np.ndarray:
    """Read a sheet pattern from ``.csv``, ``.json`` (a design file) or text (any other suffix)."""
    p = Path(path)
    suffix = p.suffix.lower()
    if suffix == ".csv":
        return read_pattern_csv(p)
    if suffix == ".json":
        return load_design(p, check_target=False).pattern
    return read_pattern(p)


def load_design_or_pattern(path, check_target: bool = True) -> Design:
    """A :class:`Design` from a design file, or from a bare text/CSV sheet pattern (defaults elsewhere)."""
    p = Path(path)
    if p.suffix.lower() == ".json":
        return load_design(p, check_target=check_target)
    return sheet_design(read_any_pattern(p), name=p.stem)
