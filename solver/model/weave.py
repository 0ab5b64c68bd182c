"""weave.py
------------
A weave is a surface of unit-square cells glued edge to edge (``docs/model.md``,
"Weave"). Every cell is one crossing of two ribbons. Flat sheets are built here; 3D plain weaves
(cone, saddle, column) use the same data model.

Coordinates of a :class:`Weave` are in cell units (pitch 1); the mesh scales them by the pitch
``a = w + d`` of the material.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class Weave:
    """Unit-square cells in 3D.

    Attributes
    ----------
    points : (V, 3) float
        Lattice points (cell corners), cell units.
    cells : (P, 4) int
        Corner indices of each cell, counter-clockwise seen from the outward normal.
    address : (P, 3) int
        (face, row, col) of each cell; for a sheet face is 0 and (row, col) = (i, j), i along x.
    grid_shape : (M, N) or None
        For a rectangular sheet the pattern shape; cell (i, j) is cell number ``i * N + j``.
    name : str
        What kind of weave this is ("sheet", "cone", ...).
    """

    points: np.ndarray
    cells: np.ndarray
    address: np.ndarray
    grid_shape: tuple[int, int] | None = None
    name: str = "weave"
    _cache: dict = field(default_factory=dict, repr=False, compare=False)

    def __post_init__(self) -> None:
        points = np.asarray(self.points, dtype=np.float64)
        cells = np.asarray(self.cells, dtype=np.int64)
        if points.ndim != 2 or points.shape[1] != 3:
            raise ValueError(f"weave points must be (V, 3), got {points.shape}")
        if cells.ndim != 2 or cells.shape[1] != 4 or len(cells) == 0:
            raise ValueError(f"weave cells must be (P, 4) with P > 0, got {cells.shape}")
        if cells.min() < 0 or cells.max() >= len(points):
            raise ValueError("weave cells index points that do not exist")
        object.__setattr__(self, "points", points)
        object.__setattr__(self, "cells", cells)
        object.__setattr__(self, "address", np.asarray(self.address, dtype=np.int64).reshape(len(cells), 3))

    @property
    def n_cells(self) -> int:
        return len(self.cells)

    @property
    def normals(self) -> np.ndarray:
        """(P, 3) float: outward unit normal of each cell."""
        if "normals" not in self._cache:
            c = self.points[self.cells]
            n = np.cross(c[:, 1] - c[:, 0], c[:, 3] - c[:, 0])
            self._cache["normals"] = n / np.linalg.norm(n, axis=1, keepdims=True)
        return self._cache["normals"]

    @property
    def edges(self) -> tuple[np.ndarray, np.ndarray]:
        """Unique cell edges and the cells on them.

        Returns
        -------
        edges : (E, 2) int
            Point indices of each edge, sorted ascending.
        cell_edges : (P, 4) int
            Edge index of edge k = (corner k, corner k+1) of every cell.
        """
        if "edges" not in self._cache:
            pairs = np.stack([self.cells, np.roll(self.cells, -1, axis=1)], axis=2).reshape(-1, 2)
            edges, inverse = np.unique(np.sort(pairs, axis=1), axis=0, return_inverse=True)
            self._cache["edges"] = (edges, inverse.reshape(-1, 4))
        return self._cache["edges"]

    def pattern_to_theta(self, pattern) -> np.ndarray:
        """Turn a pattern into the binary design vector θ, one entry per cell.

        Parameters
        ----------
        pattern : (M, N) array-like of 0/1 or bool for a sheet, or (P,) for any weave.

        Returns
        -------
        theta : (P,) bool
        """
        arr = np.asarray(pattern)
        if arr.dtype == object:
            raise ValueError("snag pattern must be a numeric or boolean array")
        if arr.size == 0:
            raise ValueError("snag pattern is empty")
        if arr.dtype.kind not in "biuf":
            raise ValueError(f"snag pattern must hold 0/1 values, got dtype {arr.dtype}")
        if arr.ndim == 1:
            if arr.shape[0] != self.n_cells:
                raise ValueError(f"snag pattern has {arr.shape[0]} entries, the weave has {self.n_cells} cells")
            flat = arr
        else:
            if self.grid_shape is None or arr.shape != tuple(self.grid_shape):
                want = self.grid_shape if self.grid_shape is not None else (self.n_cells,)
                raise ValueError(f"snag pattern has shape {arr.shape}, the weave needs {tuple(want)}")
            flat = arr.reshape(-1)
        bad = None if arr.dtype == bool else ~np.isin(flat, (0, 1))  # (a bool array holds only 0/1)
        if bad is not None and bad.any():
            p = int(np.flatnonzero(bad)[0])
            where = f"cell {tuple(int(v) for v in np.unravel_index(p, arr.shape))}" if arr.ndim > 1 else f"cell {p}"
            raise ValueError(f"snag pattern must be 0/1; {where} holds {flat[p].item()!r}")
        return flat.astype(bool)

    def theta_to_pattern(self, theta) -> np.ndarray:
        """Inverse of :meth:`pattern_to_theta` for sheets: (M, N) bool."""
        theta = np.asarray(theta, dtype=bool).reshape(-1)
        if self.grid_shape is None:
            return theta
        return theta.reshape(self.grid_shape)


def sheet(M: int, N: int | None = None) -> Weave:
    """A flat M × N sheet in z = 0; cell (i, j) spans [i, i+1] × [j, j+1], i along x.

    Parameters
    ----------
    M, N : int
        Cells along x and y (N defaults to M).
    """
    N = M if N is None else N
    for name, v in (("M", M), ("N", N)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
            raise ValueError(f"sheet size {name} must be a positive integer, got {v!r}")
    M, N = int(M), int(N)
    gi, gj = np.meshgrid(np.arange(M + 1), np.arange(N + 1), indexing="ij")
    points = np.stack([gi.ravel(), gj.ravel(), np.zeros(gi.size)], axis=1).astype(np.float64)
    vid = np.arange((M + 1) * (N + 1)).reshape(M + 1, N + 1)
    ci, cj = np.meshgrid(np.arange(M), np.arange(N), indexing="ij")
    ci, cj = ci.ravel(), cj.ravel()
    cells = np.stack([vid[ci, cj], vid[ci + 1, cj], vid[ci + 1, cj + 1], vid[ci, cj + 1]], axis=1)
    address = np.stack([np.zeros_like(ci), ci, cj], axis=1)
    return Weave(points=points, cells=cells, address=address, grid_shape=(M, N), name="sheet")
