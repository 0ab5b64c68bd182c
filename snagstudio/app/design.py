"""design.py
-----------
The app's side of a design, with no viser in sight: the limits the app keeps (a sheet of at most 60 x 60 cells,
any weave at most as many cells), the material presets, the design it opens with, the (face, row, col)
addressing of cells the painting tools use (:class:`CellIndex`), and the save format.

The design itself is the project's one design type, :class:`snagstudio.design.Design` (an immutable
snapshot); its file is the project's design file (:mod:`snagstudio.design_file`), so a design saved here opens
in the command line and vice versa.
"""

from __future__ import annotations

import functools
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from snagstudio import design_file as df
from snagstudio.design import (  # noqa: F401  (the weave names every app module reads)
    DEFAULT_WEAVE_PARAMS,
    WEAVE_KINDS,
    WEAVE_PARAMS,
    Design,
    TargetRef,
    check_weave_spec,
    describe_weave,
    n_cells,
    weave_key,
    weave_of_key,
)
from snagstudio.patterns import write_atomic
from solver.model.material import Material
from solver.model.weave import Weave

MAX_SHEET = 60  # cells per side; more makes the browser and the solver crawl
MAX_CELLS = MAX_SHEET * MAX_SHEET  # any weave: no more cells than the largest sheet

MATERIAL_PRESETS: dict[str, Material] = {
    "Mylar 7.5 mil (paper)": Material(),
    "Mylar 5 mil": Material(t=0.127),
    "Mylar 10 mil": Material(t=0.254),
    "Polyester 20 mm ribbons": Material(w=20.0, d=1.0),
}


def weave_params(kind: str, params: dict | None = None) -> dict:
    """Check and complete the parameters of a weave kind within the app's limits.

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
        Naming the kind and the bad key or value (unknown key, not an integer in 1..60, more than 3600 cells).
    """
    spec = check_weave_spec({"kind": kind, **dict(params or {})}, defaults=True, max_side=MAX_SHEET, max_cells=MAX_CELLS)
    return {k: v for k, v in spec.items() if k != "kind"}


def check_app_limits(design: Design, source: str | None = None) -> Design:
    """``design`` if its weave is within the app's limits, else ValueError naming ``source``."""
    try:
        weave_params(design.weave_kind, design.weave_params)
    except ValueError as exc:
        raise ValueError(f"{source}: {exc}" if source else str(exc)) from exc
    return design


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
        return cls(address=np.asarray(weave.address, dtype=np.int64), faces=faces, face_shape=shapes, offset=offset, table=table)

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
@functools.lru_cache(maxsize=16)
def _index_for(key: tuple) -> CellIndex:
    return CellIndex.of(weave_of_key(key))


def cell_index(design: Design) -> CellIndex:
    """The (face, row, col) addressing of a design's weave (built once per weave)."""
    return _index_for(design.weave_key)


def empty_design_for(design: Design, kind: str, params: dict | None = None) -> Design:
    """``design`` moved to another weave with an empty pattern (material, target and the other fields kept)."""
    spec = {"kind": kind, **weave_params(kind, params)}
    return design.replace(weave_spec=spec, theta=np.zeros(n_cells(spec), dtype=bool))


def default_design(target: bool = True) -> Design:
    """The design the app opens with: a 9 x 9 Mylar sheet with one centre snag and, when the shipped
    assets are there and ``target`` is True, the shipped 9 x 9 calf patch as its target."""
    from .overlay import default_target_ref

    pattern = np.zeros((9, 9), dtype=bool)
    pattern[4, 4] = True
    return Design.sheet(pattern, target=default_target_ref() if target else None)


# ----------------------------------------------------------------------------- save format
def design_to_dict(design: Design) -> dict:
    """The design-file JSON object (``snagstudio.design_file`` schema) of a design."""
    return df.design_to_dict(design)


def design_to_json(design: Design) -> str:
    return json.dumps(design_to_dict(design), indent=2) + "\n"


def design_from_dict(data, source: str = "<design>", base_dir=None) -> Design:
    """Inverse of :func:`design_to_dict`; every problem is a ValueError naming the source and field.

    A missing target file is not an error here (the design still opens; the target panel says so); a weave
    beyond the app's limits is.
    """
    return check_app_limits(df.parse_design(data, source=source, base_dir=base_dir, check_target=False), source)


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
