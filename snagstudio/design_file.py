"""design_file.py
------------------
The JSON design file (a versioned schema, see ``docs/design-file.md``) and CSV snag patterns.

A design is everything needed to make and check one snagged weave: the weave, the ribbon material,
the snag pattern, an optional target surface and the solver preset, plus the end allowance the
fabrication sheet adds to every ribbon. Files are validated on load; every error is a ValueError
that names the file and the offending key or cell, and nothing is half-loaded.

The plain-text grid format (``#``/``.``) lives in :mod:`snagstudio.patterns`; this module reuses it.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from snagstudio.patterns import format_pattern_text, parse_pattern_text, read_pattern, read_text_file, write_atomic

FORMAT_NAME = "snagstudio-design"
SCHEMA_VERSION = 1
#: weave kinds a design may name; "sheet" takes M (and N), the 3D weaves take n (cells per sector side)
WEAVE_KINDS = ("sheet", "cone", "saddle", "column")
DEFAULT_PRESET = "final"
DEFAULT_END_ALLOWANCE = 20.0  # mm added to each ribbon end for the split pins

#: more cells than this in a design file is refused before anything is built (a 1000 x 1000 sheet;
#: a solve of even the commands' default limit of 3600 cells takes minutes)
MAX_DESIGN_CELLS = 1_000_000

_TOP_KEYS = {"format", "version", "name", "weave", "material", "pattern", "target", "solver", "fabrication", "notes"}


@dataclass(frozen=True)
class TargetRef:
    """Reference to a target surface file.

    Attributes
    ----------
    path : Path
        Target mesh file (any format trimesh reads), resolved against the design file's folder.
    scale : float
        Factor taking the file's units to mm (e.g. 1000 for a file in metres).
    """

    path: Path
    scale: float = 1.0


@dataclass(frozen=True, eq=False)
class Design:
    """One snagged-weave design.

    Attributes
    ----------
    weave_spec : dict
        ``{"kind": "sheet", "M": 9, "N": 9}`` or ``{"kind": "cone", "n": 7}`` etc.
    theta : (P,) bool
        Snag pattern, one entry per cell of the weave.
    material : solver.material.Material
    target : TargetRef or None
    preset : str
        Solver preset name handed to ``solver.solve``.
    end_allowance : float
        Extra ribbon length per ribbon end, mm.
    name : str
    notes : str
    """

    weave_spec: dict
    theta: np.ndarray
    material: object
    target: TargetRef | None = None
    preset: str = DEFAULT_PRESET
    end_allowance: float = DEFAULT_END_ALLOWANCE
    name: str = "design"
    notes: str = ""
    _cache: dict = field(default_factory=dict, repr=False, compare=False)

    @property
    def weave(self):
        """The :class:`solver.weave.Weave` named by ``weave_spec`` (built once)."""
        if "weave" not in self._cache:
            self._cache["weave"] = build_weave(self.weave_spec)
        return self._cache["weave"]

    @property
    def pattern(self) -> np.ndarray:
        """(M, N) bool for sheets, else (P,) bool."""
        return self.weave.theta_to_pattern(self.theta)


def _int_param(spec: dict, key: str, where: str) -> int:
    v = spec[key]
    if isinstance(v, bool) or not isinstance(v, int) or v < 1:
        raise ValueError(f"{where}: weave.{key} must be a positive integer, got {v!r}")
    return v


def build_weave(spec: dict):
    """Build the weave a design names.

    Parameters
    ----------
    spec : dict
        ``{"kind": "sheet", "M": int, "N": int (optional)}``; ``cone`` and ``saddle`` take ``{"n": int}``,
        ``column`` ``{"a", "b", "h": int, "cover": bool}`` (all optional); 3D kinds are built by the
        function of that name in ``solver.weaves3d``.

    Returns
    -------
    solver.weave.Weave
    """
    from solver import weave as weave_mod

    kind = spec.get("kind")
    if kind == "sheet":
        return weave_mod.sheet(int(spec["M"]), int(spec.get("N", spec["M"])))
    import importlib

    # 3D weaves are written elsewhere in the core; find the builder by the kind's name
    for modname in ("solver.weaves3d", "solver"):
        try:
            mod = importlib.import_module(modname)
        except ImportError:
            continue
        fn = getattr(mod, kind, None)
        if callable(fn):
            return fn(**{k: v for k, v in spec.items() if k != "kind"})
    raise ValueError(f"weave kind {kind!r} is not available in this version of the solver")


def _check_weave(raw, where: str) -> dict:
    if not isinstance(raw, dict):
        raise ValueError(f"{where}: 'weave' must be an object like {{\"kind\": \"sheet\", \"M\": 9}}, got {raw!r}")
    kind = raw.get("kind")
    if kind not in WEAVE_KINDS:
        raise ValueError(f"{where}: weave.kind must be one of {list(WEAVE_KINDS)}, got {kind!r}")
    allowed = {"sheet": {"kind", "M", "N"}, "column": {"kind", "a", "b", "h", "cover"}}.get(kind, {"kind", "n"})
    unknown = sorted(set(raw) - allowed)
    if unknown:
        raise ValueError(f"{where}: unknown weave key(s) {unknown} for kind {kind!r} (allowed: {sorted(allowed)})")
    need = {"sheet": ["M"], "column": []}.get(kind, ["n"])
    for key in need:
        if key not in raw:
            raise ValueError(f"{where}: weave of kind {kind!r} needs key {key!r}")
    spec = {"kind": kind}
    for key in sorted(allowed - {"kind"}):
        if key == "cover" and key in raw:
            if not isinstance(raw[key], bool):
                raise ValueError(f"{where}: weave.cover must be true or false, got {raw[key]!r}")
            spec[key] = raw[key]
        elif key in raw:
            spec[key] = _int_param(raw, key, where)
    if kind == "sheet":
        spec.setdefault("N", spec["M"])
    n = weave_cell_count(spec)
    if n > MAX_DESIGN_CELLS:
        raise ValueError(f"{where}: the weave {spec} has {n} cells; at most {MAX_DESIGN_CELLS} are supported")
    return spec


def weave_cell_count(spec: dict) -> int:
    """Number of cells of a checked weave spec, without building the weave (sheet M N, cone 3 n²,
    saddle 6 n², column 2 (a + b) h + a b (+ a b for the cover))."""
    kind = spec["kind"]
    if kind == "sheet":
        return int(spec["M"]) * int(spec.get("N", spec["M"]))
    if kind == "cone":
        return 3 * int(spec["n"]) ** 2
    if kind == "saddle":
        return 6 * int(spec["n"]) ** 2
    a, b, h = int(spec.get("a", 3)), int(spec.get("b", spec.get("a", 3))), int(spec.get("h", 5))
    return 2 * (a + b) * h + a * b * (2 if spec.get("cover", True) else 1)


def _check_pattern(raw, weave, where: str) -> np.ndarray:
    """Pattern object -> (P,) bool theta."""
    if not isinstance(raw, dict) or len(raw) != 1 or next(iter(raw)) not in ("rows", "cells"):
        raise ValueError(
            f"{where}: 'pattern' must be {{\"rows\": [\"..#..\", ...]}} (sheets) or {{\"cells\": [index, ...]}}, got {raw!r}"
        )
    key, value = next(iter(raw.items()))
    if key == "rows":
        if weave.grid_shape is None:
            raise ValueError(f"{where}: pattern.rows only works for sheets; use pattern.cells for a {weave.name}")
        if not isinstance(value, list) or not all(isinstance(r, str) for r in value):
            raise ValueError(f"{where}: pattern.rows must be a list of strings of '#' and '.'")
        grid = parse_pattern_text("\n".join(value), source=f"{where}: pattern.rows")
        if grid.shape != tuple(weave.grid_shape):
            raise ValueError(
                f"{where}: pattern.rows is {grid.shape[0]} x {grid.shape[1]} cells, weave is "
                f"{weave.grid_shape[0]} x {weave.grid_shape[1]}"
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
    from solver.material import Material

    where = source
    if not isinstance(data, dict):
        raise ValueError(f"{where}: a design file must hold a JSON object, got {type(data).__name__}")
    if data.get("format") != FORMAT_NAME:
        raise ValueError(f"{where}: 'format' must be {FORMAT_NAME!r}, got {data.get('format')!r}")
    version = data.get("version")
    if isinstance(version, bool) or not isinstance(version, int):
        raise ValueError(f"{where}: 'version' must be an integer, got {version!r}")
    if version > SCHEMA_VERSION or version < 1:
        raise ValueError(
            f"{where}: design schema version {version} is not supported (this snagstudio reads 1..{SCHEMA_VERSION})"
        )
    unknown = sorted(set(data) - _TOP_KEYS)
    if unknown:
        raise ValueError(f"{where}: unknown key(s) {unknown}; allowed: {sorted(_TOP_KEYS)}")
    for key in ("weave", "pattern"):
        if key not in data:
            raise ValueError(f"{where}: missing required key {key!r}")

    spec = _check_weave(data["weave"], where)
    try:
        weave = build_weave(spec)
    except ValueError as exc:
        raise ValueError(f"{where}: weave: {exc}") from exc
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
            raise ValueError(f"{where}: 'target' must be null or {{\"path\": \"file\", \"scale\": 1.0}}, got {t_raw!r}")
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
    allowance = _check_number(
        f_raw.get("end_allowance", DEFAULT_END_ALLOWANCE), where, "fabrication.end_allowance", nonneg=True
    )
    name = data.get("name", "design")
    notes = data.get("notes", "")
    for key, v in (("name", name), ("notes", notes)):
        if not isinstance(v, str):
            raise ValueError(f"{where}: {key!r} must be a string, got {v!r}")
    d = Design(weave_spec=spec, theta=theta, material=material, target=target, preset=preset,
               end_allowance=allowance, name=name, notes=notes)
    d._cache["weave"] = weave
    return d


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

    p = Path(path)
    if not p.exists():
        raise InputError(f"design file {p} does not exist")
    text, _ = read_text_file(p, what="design file")
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise InputError(f"{p}: not valid JSON: line {exc.lineno}, column {exc.colno}: {exc.msg}") from exc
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


def sheet_design(pattern, material=None, **kw) -> Design:
    """A sheet design from an (M, N) pattern (convenience for the CLI and tests)."""
    from solver.material import Material
    from solver.weave import sheet

    grid = np.asarray(pattern)
    if grid.ndim != 2:
        raise ValueError(f"a sheet pattern must be 2D, got shape {grid.shape}")
    weave = sheet(*grid.shape)
    d = Design(weave_spec={"kind": "sheet", "M": grid.shape[0], "N": grid.shape[1]},
               theta=weave.pattern_to_theta(grid), material=material or Material(), **kw)
    d._cache["weave"] = weave
    return d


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

    rows: list[list[bool]] = []
    for lineno, rec in enumerate(csv.reader(io.StringIO(text)), start=1):
        vals = [v.strip() for v in rec]
        if not any(vals):
            continue
        row = []
        for col, v in enumerate(vals, start=1):
            if v not in ("0", "1"):
                raise ValueError(f"{source}: line {lineno}, column {col}: {v!r} is not 0 (substrate) or 1 (snag)")
            row.append(v == "1")
        if rows and len(row) != len(rows[0]):
            raise ValueError(f"{source}: line {lineno} has {len(row)} values, earlier rows have {len(rows[0])}")
        rows.append(row)
    if not rows:
        raise ValueError(f"{source}: no pattern rows found (empty CSV)")
    return np.array(rows, dtype=bool)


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
