"""design.py
-----------
The one design type of Snag Studio, and the weaves a design can name.

A :class:`Design` is everything needed to make and check one snagged weave: the weave (a sheet, cone,
saddle or column and its parameters, a *weave spec*), the ribbon material, the snag pattern, an optional
target surface, the solver preset and the end allowance the fabrication sheet adds to every ribbon. It is an
immutable, validated snapshot: the web app keeps its edits as a history of them, the command line reads and
writes them, and :mod:`snagstudio.design_file` is their JSON form.

A weave spec is a dict such as ``{"kind": "sheet", "M": 9, "N": 9}`` or ``{"kind": "cone", "n": 7}``
(:func:`check_weave_spec` checks and completes one), written on the command line as ``sheet:9x9`` or
``cone:7`` (:func:`parse_weave_spec`, :func:`weave_spec_text`); :func:`build_weave` builds its
:class:`solver.weave.Weave` once per spec.
"""

from __future__ import annotations

import dataclasses
import functools
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from solver.model.material import Material

WEAVE_KINDS = ("sheet", "cone", "saddle", "column")
#: parameters of each weave kind, in order (design-file keys, ``solver.weaves3d`` arguments)
WEAVE_PARAMS = {"sheet": ("M", "N"), "cone": ("n",), "saddle": ("n",), "column": ("a", "b", "h", "cover")}
#: keys a design file must give (a sheet's N follows its M; a column's sizes default to solver.weaves3d.column's)
REQUIRED_PARAMS = {"sheet": ("M",), "cone": ("n",), "saddle": ("n",), "column": ()}
#: what a weave opens with when only its kind is given (cone n = 7 is the paper's 21-ribbon cone)
DEFAULT_WEAVE_PARAMS = {"sheet": {"M": 9, "N": 9}, "cone": {"n": 7}, "saddle": {"n": 5}, "column": {"a": 3, "b": 3, "h": 5, "cover": True}}
#: more cells than this is refused before anything is built (a 1000 x 1000 sheet)
MAX_DESIGN_CELLS = 1_000_000
DEFAULT_PRESET = "final"
DEFAULT_END_ALLOWANCE = 20.0  # mm added to each ribbon end for the split pins

#: the text form of a weave spec, for help texts and error messages
WEAVE_SPEC_HELP = (
    "sheet:MxN, cone:N, saddle:N, column:AxBxH (closed by its cover), column:AxBxH,open "
    "(a basket, no cover), or a design .json file (its weave)"
)
_DIMS = {"sheet": 2, "cone": 1, "saddle": 1, "column": 3}


# ----------------------------------------------------------------------------- weave specs
def check_weave_spec(
    spec, where: str | None = None, *, defaults: bool = False, max_side: int | None = None, max_cells: int = MAX_DESIGN_CELLS
) -> dict:
    """Check a weave spec and complete it.

    Parameters
    ----------
    spec : dict
        ``{"kind": ..., <parameters>}`` (:data:`WEAVE_PARAMS`).
    where : str, optional
        Prefix of error messages (the file).
    defaults : bool
        Fill every missing parameter from :data:`DEFAULT_WEAVE_PARAMS`; otherwise the
        :data:`REQUIRED_PARAMS` must be given (a design file's rule).
    max_side : int, optional
        Largest size parameter allowed (the app's 60).
    max_cells : int
        Most cells allowed.

    Returns
    -------
    dict
        ``{"kind": kind, **parameters}``, every parameter of the kind in :data:`WEAVE_PARAMS` order, ints
        (``cover`` a bool); a sheet's N defaults to its M, a column's b to its a.

    Raises
    ------
    ValueError
        Naming ``where``, the kind and the bad key or value.
    """
    pre = f"{where}: " if where else ""
    if not isinstance(spec, dict):
        raise ValueError(f'{pre}a weave must be an object like {{"kind": "sheet", "M": 9}}, got {spec!r}')
    kind = spec.get("kind")
    if kind not in WEAVE_KINDS:
        raise ValueError(f"{pre}weave.kind must be one of {', '.join(WEAVE_KINDS)}, got {kind!r}")
    params = {k: v for k, v in spec.items() if k != "kind"}
    unknown = sorted(set(params) - set(WEAVE_PARAMS[kind]))
    if unknown:
        raise ValueError(f"{pre}the {kind} weave has no parameter(s) {unknown} (it takes {', '.join(WEAVE_PARAMS[kind])})")
    if not defaults:
        for key in REQUIRED_PARAMS[kind]:
            if key not in params:
                raise ValueError(f"{pre}a weave of kind {kind!r} needs key {key!r}")
    if kind == "sheet" and "M" in params:
        params.setdefault("N", params["M"])
    if kind == "column" and "a" in params:
        params.setdefault("b", params["a"])
    out = {"kind": kind}
    for key in WEAVE_PARAMS[kind]:
        v = params.get(key, DEFAULT_WEAVE_PARAMS[kind][key])
        if key == "cover":
            if not isinstance(v, (bool, np.bool_)):
                raise ValueError(f"{pre}weave.cover must be true or false, got {v!r}")
            out[key] = bool(v)
            continue
        if isinstance(v, (float, np.floating)) and float(v).is_integer():
            v = int(v)  # GUI number inputs hand over 7.0
        top = max_side if max_side is not None else None
        if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, np.integer)) or v < 1 or (top is not None and v > top):
            rng = f"in 1..{top}" if top is not None else ">= 1"
            raise ValueError(f"{pre}weave.{key} must be an integer {rng} ({kind}), got {v!r}")
        out[key] = int(v)
    n = n_cells(out)
    if n > max_cells:
        raise ValueError(f"{pre}the {describe_weave(out)} has {n} cells, more than the {max_cells} allowed")
    return out


def n_cells(spec: dict) -> int:
    """Number of cells of a complete weave spec, without building the weave (sheet M N, cone 3 n², saddle 6 n²,
    column 2 (a + b) h + a b, + a b more for the cover)."""
    kind = spec["kind"]
    if kind == "sheet":
        return int(spec["M"]) * int(spec["N"])
    if kind in ("cone", "saddle"):
        return (3 if kind == "cone" else 6) * int(spec["n"]) ** 2
    a, b, h = int(spec["a"]), int(spec["b"]), int(spec["h"])
    return 2 * (a + b) * h + a * b * (2 if spec["cover"] else 1)


def describe_weave(spec: dict) -> str:
    """Short name of a complete weave spec for messages and stats, e.g. ``"cone n=7"``, ``"9 x 9 sheet"``."""
    if spec["kind"] == "sheet":
        return f"{spec['M']} x {spec['N']} sheet"
    if spec["kind"] == "column":
        return f"column {spec['a']} x {spec['b']} x {spec['h']}" + ("" if spec["cover"] else " (no cover)")
    return f"{spec['kind']} n={spec['n']}"


def weave_key(spec: dict) -> tuple:
    """Hashable identity of a complete weave spec."""
    return (spec["kind"],) + tuple(spec[k] for k in WEAVE_PARAMS[spec["kind"]])


@functools.lru_cache(maxsize=16)
def weave_of_key(key: tuple):
    from solver.model import weaves3d
    from solver.model.weave import sheet

    kind, values = key[0], key[1:]
    p = dict(zip(WEAVE_PARAMS[kind], values))
    if kind == "sheet":
        return sheet(p["M"], p["N"])
    return getattr(weaves3d, kind)(**p)


def build_weave(spec):
    """The :class:`solver.weave.Weave` of a weave spec (dict or text, see :func:`parse_weave_spec`), built once
    per spec and shared (a Weave is not changed by its users)."""
    if not isinstance(spec, dict) or "kind" not in spec or set(spec) != {"kind", *WEAVE_PARAMS.get(spec["kind"], ())}:
        spec = check_weave_spec(parse_weave_spec(spec) if not isinstance(spec, dict) else spec, defaults=True)
    return weave_of_key(weave_key(spec))


def parse_weave_spec(text) -> dict:
    """Parse a weave spec text such as ``"cone:7"`` into a complete weave spec.

    Parameters
    ----------
    text : str or dict or path
        ``sheet:MxN`` (or ``sheet:M``), ``cone:N``, ``saddle:N``, ``column:AxBxH`` (the closed column:
        box sides, base and cover; ``,cover`` may be added), ``column:AxBxH,open`` (no cover),
        ``column:A`` (A x A x A) / ``column:AxH`` (A x A x H); or a path to a design ``.json``
        file, whose weave is used; or a weave spec dict (returned checked and completed).

    Returns
    -------
    dict
        As in a design file (``docs/design-file.md``): ``{"kind": "cone", "n": 7}``,
        ``{"kind": "sheet", "M": 9, "N": 9}``, ``{"kind": "column", "a": 3, "b": 3, "h": 5, "cover": True}``.

    Raises
    ------
    ValueError
        Naming the text and what is wrong with it.
    """
    if isinstance(text, dict):
        return check_weave_spec(text, defaults=True)
    if isinstance(text, os.PathLike) or (isinstance(text, str) and text.lower().endswith(".json")):
        return _weave_of_design_file(text)
    if not isinstance(text, str):
        raise ValueError(f"weave must be a text like 'cone:7' ({WEAVE_SPEC_HELP}), got {text!r}")
    raw = text
    kind, _, rest = text.strip().lower().partition(":")
    kind = kind.strip()
    if kind not in _DIMS:
        raise ValueError(f"weave {raw!r}: unknown kind {kind!r}; use {WEAVE_SPEC_HELP}")
    dims_text, _, flag = rest.partition(",")
    flag = flag.strip()
    try:
        dims = [int(v) for v in dims_text.replace("×", "x").split("x")] if dims_text.strip() else []
    except ValueError:
        raise ValueError(f"weave {raw!r}: sizes must be positive integers separated by 'x'") from None
    if not dims or min(dims) < 1:
        raise ValueError(
            f"weave {raw!r}: give the size in cells, e.g. {kind}:" + {"sheet": "9x9", "cone": "7", "saddle": "7", "column": "3x3x5"}[kind]
        )
    if flag and kind != "column":
        raise ValueError(f"weave {raw!r}: only a column takes ',{flag}' (cover or open)")
    if kind == "column":
        if flag not in ("", "cover", "open"):
            raise ValueError(f"weave {raw!r}: a column takes ',cover' or ',open', got ',{flag}'")
        if len(dims) > 3:
            raise ValueError(f"weave {raw!r}: a column is AxBxH cells (at most three sizes), got {len(dims)}")
        a, b, h = (dims * 3)[:3] if len(dims) == 1 else (dims[0], dims[0], dims[1]) if len(dims) == 2 else dims
        return {"kind": "column", "a": a, "b": b, "h": h, "cover": flag != "open"}
    if len(dims) > _DIMS[kind]:
        raise ValueError(f"weave {raw!r}: a {kind} takes {_DIMS[kind]} size(s), got {len(dims)}")
    if kind == "sheet":
        return {"kind": "sheet", "M": dims[0], "N": dims[-1]}
    return {"kind": kind, "n": dims[0]}


def _weave_of_design_file(path) -> dict:
    """The checked weave spec of a design file (:mod:`snagstudio.design_file`: its ``weave`` object); an
    :class:`~snagstudio.errors.InputError` naming the file when it cannot be read or its weave is bad."""

    from snagstudio.errors import InputError
    from snagstudio.patterns import read_design_json

    data, p = read_design_json(path)
    if not isinstance(data, dict) or "weave" not in data:
        raise InputError(f"{p}: a design file is a JSON object with a 'weave' key")
    try:
        return check_weave_spec(data["weave"], str(p))
    except ValueError as exc:
        raise InputError(str(exc)) from None


def weave_spec_text(spec: dict) -> str:
    """Inverse of :func:`parse_weave_spec` for a weave spec: ``{"kind": "cone", "n": 7}`` -> ``"cone:7"``."""
    try:
        spec = check_weave_spec(spec, defaults=True)
    except ValueError as exc:
        raise ValueError(f"weave spec {spec!r} is incomplete: {exc}") from None
    if spec["kind"] == "sheet":
        return f"sheet:{spec['M']}x{spec['N']}"
    if spec["kind"] == "column":
        return f"column:{spec['a']}x{spec['b']}x{spec['h']}" + ("" if spec["cover"] else ",open")
    return f"{spec['kind']}:{spec['n']}"


# ----------------------------------------------------------------------------- the design
@dataclass(frozen=True)
class TargetRef:
    """Reference to a target surface file.

    Attributes
    ----------
    path : Path
        Target mesh file (any format trimesh reads); a design file's relative path is resolved against
        the file's folder.
    scale : float
        Factor taking the file's units to mm (e.g. 1000 for a file in metres).
    """

    path: Path
    scale: float = 1.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "path", Path(self.path))
        object.__setattr__(self, "scale", float(self.scale))

    @classmethod
    def of(cls, ref) -> "TargetRef | None":
        """A TargetRef from a TargetRef, a ``{"path", "scale"}`` dict, a path, or None."""
        if ref is None or isinstance(ref, TargetRef):
            return ref
        if isinstance(ref, dict):
            return cls(Path(ref["path"]), float(ref.get("scale", 1.0)))
        if isinstance(ref, (str, os.PathLike)):
            return cls(Path(ref))
        raise ValueError(f'a target reference is a path or {{"path": ..., "scale": ...}}, got {ref!r}')

    def to_dict(self) -> dict:
        return {"path": str(self.path), "scale": self.scale}


@dataclass(frozen=True, eq=False)
class Design:
    """One snagged-weave design (immutable; :meth:`replace` makes a changed copy).

    Attributes
    ----------
    weave_spec : dict
        ``{"kind": "sheet", "M": 9, "N": 9}``, ``{"kind": "cone", "n": 7}`` etc.; completed by
        :func:`check_weave_spec` (every parameter of the kind).
    theta : (P,) bool
        Snag pattern, one entry per cell of the weave (a sheet's cell (i, j) is entry ``i * N + j``; an
        (M, N) grid is accepted and flattened). Read-only.
    material : solver.material.Material
    target : TargetRef or None
        Also accepted as a ``{"path", "scale"}`` dict or a path.
    preset : str
        Solver preset name handed to ``solver.solve``.
    end_allowance : float
        Extra ribbon length per ribbon end, mm.
    name : str
    notes : str
    """

    weave_spec: dict
    theta: np.ndarray
    material: Material = field(default_factory=Material)
    target: TargetRef | None = None
    preset: str = DEFAULT_PRESET
    end_allowance: float = DEFAULT_END_ALLOWANCE
    name: str = "design"
    notes: str = ""

    def __post_init__(self) -> None:
        spec = check_weave_spec(self.weave_spec, defaults=True)
        n = n_cells(spec)
        arr = np.asarray(self.theta)
        grid = (spec["M"], spec["N"]) if spec["kind"] == "sheet" else None
        if arr.shape != (n,) and not (grid is not None and arr.shape == grid):
            want = f"({n},)" + (f" or {grid[0]} x {grid[1]}" if grid else "")
            raise ValueError(f"the {describe_weave(spec)} has {n} cells; its pattern must be {want}, got shape {arr.shape}")
        if arr.dtype.kind not in "biu" or not np.isin(arr, (0, 1)).all():
            raise ValueError("a design's pattern must hold 0/1 values")
        if not isinstance(self.material, Material):
            raise ValueError(f"a design's material must be a solver Material, got {type(self.material).__name__}")
        theta = arr.astype(bool).reshape(-1).copy()
        theta.flags.writeable = False  # snapshots are shared between the app's history, workers and GUI
        object.__setattr__(self, "weave_spec", spec)
        object.__setattr__(self, "theta", theta)
        object.__setattr__(self, "target", TargetRef.of(self.target))

    @classmethod
    def sheet(cls, pattern, **kw) -> "Design":
        """A sheet design from an (M, N) pattern (``pattern[i, j]`` is cell (i, j), i along x)."""
        grid = np.asarray(pattern)
        if grid.ndim != 2 or min(grid.shape, default=0) < 1:
            raise ValueError(f"a sheet's pattern must be a 2D (M, N) grid, got shape {grid.shape}")
        return cls({"kind": "sheet", "M": int(grid.shape[0]), "N": int(grid.shape[1])}, grid, **kw)

    # -- the weave
    @property
    def weave(self):
        """The :class:`solver.weave.Weave` (built once per spec, shared by every design on it)."""
        return weave_of_key(self.weave_key)

    @property
    def weave_kind(self) -> str:
        return self.weave_spec["kind"]

    @property
    def weave_params(self) -> dict:
        """The weave's parameters (the spec without its kind)."""
        return {k: v for k, v in self.weave_spec.items() if k != "kind"}

    @property
    def weave_key(self) -> tuple:
        """Hashable identity of the weave (kind and parameters)."""
        return weave_key(self.weave_spec)

    @property
    def is_sheet(self) -> bool:
        return self.weave_kind == "sheet"

    def describe(self) -> str:
        """``"9 x 9 sheet"``, ``"cone n=7"``, ..."""
        return describe_weave(self.weave_spec)

    # -- the pattern
    @property
    def pattern(self) -> np.ndarray:
        """(M, N) bool for a sheet, (P,) bool for a 3D weave (read-only)."""
        if self.is_sheet:
            return self.theta.reshape(self.weave_spec["M"], self.weave_spec["N"])
        return self.theta

    @property
    def shape(self) -> tuple[int, ...]:
        """(M, N) for a sheet, (P,) for a 3D weave."""
        return tuple(int(v) for v in self.pattern.shape)

    @property
    def n_cells(self) -> int:
        return int(self.theta.size)

    # -- changes
    def replace(self, **changes) -> "Design":
        """A new design with some fields changed (validated again); ``pattern=`` is taken as ``theta=``.

        A sheet given an (M, N) pattern of another size becomes a sheet of that size.
        """
        if "pattern" in changes:
            changes["theta"] = changes.pop("pattern")
        if "theta" in changes and "weave_spec" not in changes and self.is_sheet:
            arr = np.asarray(changes["theta"])
            if arr.ndim == 2:
                changes["weave_spec"] = {"kind": "sheet", "M": int(arr.shape[0]), "N": int(arr.shape[1])}
        return dataclasses.replace(self, **changes)

    def with_pattern(self, pattern) -> "Design":
        """The design with another pattern: (M, N) for a sheet or (P,) for any weave."""
        return self.replace(theta=pattern)

    def same_as(self, other: "Design") -> bool:
        """Every field equal (weave, pattern, material, target, preset, end allowance, name, notes)."""
        return (
            self.weave_key == other.weave_key
            and bool(np.array_equal(self.theta, other.theta))
            and self.material == other.material
            and self.target == other.target
            and self.preset == other.preset
            and self.end_allowance == other.end_allowance
            and self.name == other.name
            and self.notes == other.notes
        )


def sheet_design(pattern, material=None, **kw) -> Design:
    """A sheet design from an (M, N) pattern (the CLI's and the tests' shorthand for :meth:`Design.sheet`)."""
    return Design.sheet(pattern, material=material if material is not None else Material(), **kw)
