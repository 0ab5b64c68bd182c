"""scene.py
------------
Arrays the viser scene shows, computed from designs and rest shapes (no viser here).

Layout: the pattern board (one square per cell; a 3D weave's faces side by side, as on the
fabrication sheet) lies flat in z = 0 left of the origin, the 3D rest shape sits right of it. The
board is one scene unit wide or high; the rest shape is scaled so a sheet's longer side (a 3D weave's
bounding-box diagonal) is one unit.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

SUBSTRATE_RGB = (140, 170, 200)
TOP_RGB = (235, 120, 60)
WALL_RGB = (200, 90, 45)
BOARD_EMPTY_RGB = np.array([190, 196, 205], dtype=np.uint8)
BLOCK_LABEL_BASE = 1  # blocks are shown 1, 2, ... in snag_blocks order (first cell, row-major)

# snag block colours: distinct warm/cool hues, cycled
_PALETTE = np.array(
    [
        [230, 85, 13],
        [49, 130, 189],
        [49, 163, 84],
        [117, 107, 177],
        [214, 39, 40],
        [140, 86, 75],
        [227, 119, 194],
        [188, 189, 34],
        [23, 190, 207],
        [255, 127, 14],
    ],
    dtype=np.uint8,
)


def board_positions(weave) -> tuple[np.ndarray, tuple[int, int]]:
    """Where every cell sits on the pattern board, in cell units: the fabrication sheet's layout.

    A sheet's cell (i, j) is at (i, j). A 3D weave's faces lie side by side along x, one empty column
    between faces; cell (face f, row r, col c) is at (start_f + r, c).

    Returns
    -------
    xy : (P, 2) int64
        Lower-left corner of every cell (cell-id order).
    size : (W, H)
        The board grid's extent in cells.
    """
    addr = np.asarray(weave.address, dtype=np.int64)
    face, row, col = addr[:, 0], addr[:, 1], addr[:, 2]
    n_faces = int(face.max()) + 1
    rows = np.zeros(n_faces, dtype=np.int64)
    np.maximum.at(rows, face, row + 1)
    gap = 0 if len(np.unique(face)) == 1 else 1
    start = np.concatenate([[0], np.cumsum(rows + gap)[:-1]])
    xy = np.stack([start[face] + row, col], axis=1)
    return xy, (int(xy[:, 0].max()) + 1, int(xy[:, 1].max()) + 1)


@dataclass(frozen=True, eq=False)
class Layout:
    """Where the board and the surface are drawn.

    Attributes
    ----------
    M, N : int
        Board grid size in cells (a sheet's M x N; for a 3D weave the faces side by side).
    h : float
        Board cell size (scene units).
    board_origin : (3,) float
        Scene position of the board grid's corner (0, 0).
    scale : float
        Scene units per mm for the rest shape.
    surface_centre : (3,) float
        Scene position the rest shape's substrate centroid is moved to.
    cell_xy : (P, 2) int64
        Board grid position of every cell, cell-id order (:func:`board_positions`).
    grid : (M, N) int64
        Cell id at every board grid position, -1 between faces.
    face_titles : tuple of (face, x, y)
        Where each face's title goes (board cell units, above the face); empty for a sheet.
    """

    M: int
    N: int
    h: float
    board_origin: np.ndarray
    scale: float
    surface_centre: np.ndarray
    cell_xy: np.ndarray | None = None
    grid: np.ndarray | None = None
    face_titles: tuple = ()

    @classmethod
    def for_sheet(cls, M: int, N: int, pitch: float) -> "Layout":
        from solver.model.weave import sheet

        return cls.for_weave(sheet(M, N), pitch)

    @classmethod
    def for_weave(cls, weave, pitch: float) -> "Layout":
        xy, (M, N) = board_positions(weave)
        h = 1.0 / max(M, N)
        origin = np.array([-1.15 - 0.5 * M * h, -0.5 * N * h, 0.0])
        grid = np.full((M, N), -1, dtype=np.int64)
        grid[xy[:, 0], xy[:, 1]] = np.arange(len(xy))
        pts = np.asarray(weave.points)
        box = pts.max(axis=0) - pts.min(axis=0)
        # a sheet keeps its longer side as one unit; a 3D weave its box diagonal, so it fits whichever way it turns
        extent = float(box.max()) if weave.grid_shape is not None else float(np.linalg.norm(box))
        titles = ()
        faces = np.asarray(weave.address)[:, 0]
        if len(np.unique(faces)) > 1:
            titles = tuple(
                (int(f), float(xy[faces == f, 0].min() + 0.5 * (np.ptp(xy[faces == f, 0]) + 1)), float(N + 0.6)) for f in np.unique(faces)
            )  # a handful of faces
        return cls(
            M=M,
            N=N,
            h=h,
            board_origin=origin,
            scale=1.0 / (extent * pitch),
            surface_centre=np.array([0.15, 0.0, 0.0]),
            cell_xy=xy,
            grid=grid,
            face_titles=titles,
        )

    def cell_centres(self) -> np.ndarray:
        """(P, 3) float: board position of every cell centre, in cell-id order (a sheet's i * N + j)."""
        xy = (self.cell_xy + 0.5) * self.h
        return np.column_stack([xy, np.zeros(len(xy))]) + self.board_origin

    def on_board(self, values, fill=-1) -> np.ndarray:
        """Per-cell values (P,) laid out on the (M, N) board grid, ``fill`` between faces."""
        v = np.asarray(values).reshape(-1)
        return np.where(self.grid >= 0, v[np.maximum(self.grid, 0)], fill)

    def board_cell_at(self, point) -> int | None:
        """Cell id of the board under a scene point (its z is ignored), None off the board or between faces."""
        p = (np.asarray(point, dtype=np.float64)[:2] - self.board_origin[:2]) / self.h
        i, j = int(np.floor(p[0])), int(np.floor(p[1]))
        if 0 <= i < self.M and 0 <= j < self.N and self.grid[i, j] >= 0:
            return int(self.grid[i, j])
        return None

    def board_cell_from_ray(self, origin, direction, with_distance: bool = False):
        """Cell id hit by a ray on the board plane z = 0 (fallback when viser gives no instance index).

        With ``with_distance`` the result is ``(cell, ray parameter s)`` (the hit is origin + s * direction)
        or None.
        """
        o = np.asarray(origin, dtype=np.float64)
        d = np.asarray(direction, dtype=np.float64)
        if abs(d[2]) < 1e-12:
            return None
        s = (self.board_origin[2] - o[2]) / d[2]
        if s < 0:
            return None
        cell = self.board_cell_at(o + s * d)
        if with_distance:
            return None if cell is None else (cell, float(s))
        return cell

    def surface_transform(self, nodes: np.ndarray, node_kind: np.ndarray) -> tuple[float, np.ndarray]:
        """Scale and offset taking rest-shape nodes (mm) to the scene: x_scene = s * x + offset."""
        sub = nodes[node_kind == 0] if (node_kind == 0).any() else nodes
        offset = self.surface_centre - self.scale * sub.mean(axis=0)
        return self.scale, offset


def board_colors(block: np.ndarray) -> np.ndarray:
    """Colour of every board cell.

    Parameters
    ----------
    block : (P,) or (M, N) int
        Snag block of each cell (cell-id order), -1 for substrate.

    Returns
    -------
    (P, 3) uint8, one row per cell.
    """
    b = np.asarray(block).reshape(-1)
    out = np.broadcast_to(BOARD_EMPTY_RGB, (len(b), 3)).copy()
    marked = b >= 0
    out[marked] = _PALETTE[b[marked] % len(_PALETTE)]
    return out


def block_outline_segments(block: np.ndarray) -> np.ndarray:
    """Board-unit segments on every cell edge where the block number changes (block outlines).

    Parameters
    ----------
    block : (M, N) int
        Snag block of each cell, -1 for substrate.

    Returns
    -------
    (S, 2, 2) float
        Segment end points in cell units (cell (i, j) spans [i, i+1] x [j, j+1]), sorted.
    """
    b = np.pad(np.asarray(block, dtype=np.int64), 1, constant_values=-1)
    # edges between cell rows i-1 and i: a line x = i from y = j to j + 1
    dx = (b[1:, 1:-1] != b[:-1, 1:-1]) & ((b[1:, 1:-1] >= 0) | (b[:-1, 1:-1] >= 0))
    i, j = np.nonzero(dx)
    sx = np.stack([np.column_stack([i, j]), np.column_stack([i, j + 1])], axis=1)
    dy = (b[1:-1, 1:] != b[1:-1, :-1]) & ((b[1:-1, 1:] >= 0) | (b[1:-1, :-1] >= 0))
    i, j = np.nonzero(dy)
    sy = np.stack([np.column_stack([i, j]), np.column_stack([i + 1, j])], axis=1)
    seg = np.concatenate([sx, sy]).astype(np.float64).reshape(-1, 2, 2)
    return _sort_segments(seg)


def _sort_segments(seg: np.ndarray) -> np.ndarray:
    if len(seg) == 0:
        return seg
    flat = seg.reshape(len(seg), 4)
    return seg[np.lexsort(flat.T[::-1])]


def block_label_positions(block: np.ndarray, n_blocks: int) -> np.ndarray:
    """Where to write each block's number: the block cell closest to the block's centroid.

    Parameters
    ----------
    block : (M, N) int
    n_blocks : int

    Returns
    -------
    (n_blocks, 2) float, cell units (a cell centre, so the label sits on the block even for L shapes).
    """
    b = np.asarray(block).reshape(block.shape)
    i, j = np.nonzero(b >= 0)
    if n_blocks == 0 or len(i) == 0:
        return np.zeros((0, 2))
    k = b[i, j]
    cnt = np.bincount(k, minlength=n_blocks).astype(np.float64)
    ci = np.bincount(k, weights=i, minlength=n_blocks) / cnt
    cj = np.bincount(k, weights=j, minlength=n_blocks) / cnt
    d2 = (i - ci[k]) ** 2 + (j - cj[k]) ** 2
    # per block, the cell with the smallest distance (ties: first cell in row-major order)
    order = np.lexsort((np.arange(len(k)), d2, k))
    first = order[np.r_[0, np.flatnonzero(np.diff(k[order])) + 1]]
    return np.column_stack([i[first], j[first]]).astype(np.float64) + 0.5


def surface_parts(shape) -> dict[str, np.ndarray]:
    """Triangles of a rest shape split by kind: {"substrate": (T0, 3), "top": (T1, 3), "wall": (T2, 3)} int32."""
    tri = np.asarray(shape.triangles)
    kind = np.asarray(shape.triangle_kind)
    return {name: tri[kind == k].astype(np.int32) for k, name in enumerate(("substrate", "top", "wall"))}


def triangle_cells(shape) -> np.ndarray:
    """(T,) int: the weave cell of every triangle (a wall's marked cell), via quad q -> triangles 4q..4q+3."""
    return np.asarray(shape.trivial.quad_cell)[np.arange(len(shape.triangles)) // 4]


def pick_surface_cell(shape, scale: float, offset: np.ndarray, origin, direction, with_distance: bool = False):
    """Weave cell under a ray on the scene's rest shape, None if the ray misses.

    Uses trimesh's ray-triangle test (pure numpy, no embree needed). With ``with_distance`` the result
    is ``(cell, distance along the ray in units of |direction|)`` or None.
    """
    import trimesh

    verts = scale * np.asarray(shape.nodes) + offset
    mesh = trimesh.Trimesh(vertices=verts, faces=np.asarray(shape.triangles), process=False)
    o = np.asarray(origin, dtype=np.float64).reshape(1, 3)
    d = np.asarray(direction, dtype=np.float64).reshape(1, 3)
    locs, _, tri = mesh.ray.intersects_location(o, d, multiple_hits=True)
    if len(tri) == 0:
        return None
    dist = np.linalg.norm(locs - o, axis=1)
    nearest = int(np.argmin(dist))
    cell = int(triangle_cells(shape)[tri[nearest]])
    return (cell, float(dist[nearest]) / float(np.linalg.norm(d))) if with_distance else cell


def morph_frames(trivial_nodes: np.ndarray, nodes: np.ndarray, n_frames: int) -> np.ndarray:
    """Straight-line interpolation from the trivial shape to the rest shape, for the morph animation.

    Returns
    -------
    (n_frames, n, 3) float32, frame 0 the trivial shape, the last frame the rest shape.
    """
    s = np.linspace(0.0, 1.0, max(int(n_frames), 2))[:, None, None]
    a = np.asarray(trivial_nodes, dtype=np.float64)[None]
    b = np.asarray(nodes, dtype=np.float64)[None]
    return ((1.0 - s) * a + s * b).astype(np.float32)
