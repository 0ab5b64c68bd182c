"""snags.py
------------
Snag pattern → snag blocks → trivial shape (``docs/model.md``, "Snags and the trivial shape").

* Snag blocks are the 4-connected components of marked cells: cells that share an edge belong to
  one block, cells that share only a vertex do not.
* Unmarked cells stay where they are (the substrate).
* Every marked cell moves one pitch ``a`` along the outward normal (the top). Each block has its
  own top nodes. Where one block touches itself only at a vertex (a "pinch"), the two corners get
  separate top nodes, because the block's circumferential ribbon passes between them.
* A wall square of height ``a`` stands on every boundary edge of a block (marked | unmarked, or a
  marked cell's edge on the weave border). Walls are crossings of the pulled ribbons with the
  block's circumferential ribbon.
* Substrate-level nodes are shared by everything that touches them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from .graph import components
from .weave import Weave

SUBSTRATE, TOP, WALL = 0, 1, 2
KIND_NAMES = ("substrate", "top", "wall")


class NoTrivialShape(ValueError):
    """The snag pattern has no trivial shape on this weave (a snag block across a concave fold).

    Attributes
    ----------
    block : int
        The snag block.
    cells : list of int
        Its cells.
    """

    def __init__(self, message: str, block: int, cells: list):
        super().__init__(message)
        self.block = block
        self.cells = cells


def snag_blocks(weave: Weave, theta) -> tuple[np.ndarray, int]:
    """Label the 4-connected snag blocks.

    Parameters
    ----------
    weave : Weave
    theta : (P,) bool or pattern accepted by :meth:`Weave.pattern_to_theta`

    Returns
    -------
    block : (P,) int
        Block number of each cell, -1 for unmarked cells. Blocks are numbered 0, 1, ... in the order
        of their first cell (row-major on sheets), which is how the fabrication sheet numbers them.
    n_blocks : int
    """
    theta = weave.pattern_to_theta(theta)
    P = weave.n_cells
    block = np.full(P, -1, dtype=np.int64)
    marked = np.flatnonzero(theta)
    if len(marked) == 0:
        return block, 0
    _, cell_edges = weave.edges
    # cells on each edge: (edge, cell) pairs, then join marked cells that share an edge
    e = cell_edges.ravel()
    c = np.repeat(np.arange(P), 4)
    order = np.argsort(e, kind="stable")
    e, c = e[order], c[order]
    same = e[1:] == e[:-1]
    a, b = c[:-1][same], c[1:][same]
    both = theta[a] & theta[b]
    _, lab = components(P, a[both], b[both])
    lab_m = lab[marked]
    # renumber by first cell so numbering is stable and readable
    uniq, first = np.unique(lab_m, return_index=True)
    rank = np.empty(len(uniq), dtype=np.int64)
    rank[np.argsort(first)] = np.arange(len(uniq))
    block[marked] = rank[np.searchsorted(uniq, lab_m)]
    return block, len(uniq)


@dataclass(frozen=True)
class TrivialShape:
    """The non-smooth trivial shape of a snagged weave, made of squares.

    Attributes
    ----------
    nodes : (n, 3) float
        Node positions, mm.
    quads : (Q, 4) int
        Corner nodes of every square, counter-clockwise about its outward normal.
    quad_kind : (Q,) int
        SUBSTRATE (0), TOP (1) or WALL (2).
    quad_cell : (Q,) int
        Weave cell of a substrate or top square; for a wall, the marked cell it stands on.
    quad_block : (Q,) int
        Snag block of a top or wall square, -1 for substrate.
    node_kind : (n,) int
        SUBSTRATE or TOP for corner nodes.
    point_node : (V,) int
        Substrate node of every weave lattice point, -1 where the point has none (inside a block).
    block : (P,) int
        Snag block of every cell (-1 unmarked).
    n_blocks : int
    pitch : float
        Cell pitch a, mm.
    """

    nodes: np.ndarray
    quads: np.ndarray
    quad_kind: np.ndarray
    quad_cell: np.ndarray
    quad_block: np.ndarray
    node_kind: np.ndarray
    point_node: np.ndarray
    block: np.ndarray
    n_blocks: int
    pitch: float


def trivial_shape(weave: Weave, theta, pitch: float) -> TrivialShape:
    """Build the trivial shape of ``weave`` with snag pattern ``theta``.

    Parameters
    ----------
    weave : Weave
    theta : pattern, see :meth:`Weave.pattern_to_theta`
    pitch : float
        Cell pitch a = w + d, mm.
    """
    theta = weave.pattern_to_theta(theta)
    block, n_blocks = snag_blocks(weave, theta)
    cells, P = weave.cells, weave.n_cells
    normals = weave.normals
    edges, cell_edges = weave.edges

    # --- cells on each edge (at most 2 on a manifold weave)
    e_flat = cell_edges.ravel()
    c_flat = np.repeat(np.arange(P), 4)
    k_flat = np.tile(np.arange(4), P)
    count = np.bincount(e_flat, minlength=len(edges))
    if count.max() > 2:
        raise ValueError("weave is not a manifold surface: an edge has more than two cells")

    # --- top nodes: one per group of block-cell corners at a lattice point joined through shared edges
    marked = np.flatnonzero(theta)
    slot = np.full((P, 4), -1, dtype=np.int64)  # corner slot id of marked cells
    slot[marked] = np.arange(4 * len(marked)).reshape(-1, 4)
    order = np.argsort(e_flat, kind="stable")
    es, cs, ks = e_flat[order], c_flat[order], k_flat[order]
    pair = np.flatnonzero(es[1:] == es[:-1])
    pa, pb, ka, kb = cs[pair], cs[pair + 1], ks[pair], ks[pair + 1]
    inner = theta[pa] & theta[pb]  # an edge inside a block
    pa, pb, ka, kb = pa[inner], pb[inner], ka[inner], kb[inner]
    # edge k of cell p runs corner k -> k+1; the neighbour runs the same edge the other way round
    s0 = np.concatenate([slot[pa, ka], slot[pa, (ka + 1) % 4]])
    s1 = np.concatenate([slot[pb, (kb + 1) % 4], slot[pb, kb]])
    n_slots = 4 * len(marked)
    if n_slots:
        n_top, slot_group = components(n_slots, s0, s1)
    else:
        n_top, slot_group = 0, np.zeros(0, dtype=np.int64)

    # --- substrate nodes: points of unmarked cells and of walls' substrate edges
    V = len(weave.points)
    uses = np.zeros(V, dtype=bool)
    uses[cells[~theta].ravel()] = True
    # the neighbour across every cell edge (-1 on the weave border)
    nbr_all = np.full((P, 4), -1, dtype=np.int64)
    qa, qb = cs[pair], cs[pair + 1]
    nbr_all[qa, ks[pair]] = qb
    nbr_all[qb, ks[pair + 1]] = qa
    # walls: edges of marked cells whose neighbour is unmarked or missing
    wall_p, wall_k = np.nonzero(theta[:, None] & ((nbr_all < 0) | ~theta[np.maximum(nbr_all, 0)]))
    uses[cells[wall_p, wall_k]] = True
    uses[cells[wall_p, (wall_k + 1) % 4]] = True
    point_node = np.full(V, -1, dtype=np.int64)
    point_node[uses] = np.arange(uses.sum())
    n_sub = int(uses.sum())

    a = float(pitch)
    sub_xyz = a * weave.points[uses]

    # top node positions: a * point + a * (sum of the distinct normals of its group's cells)
    top_xyz = np.zeros((n_top, 3))
    if n_top:
        sp = np.repeat(marked, 4)
        sk = np.tile(np.arange(4), len(marked))
        grp = slot_group
        pts = cells[sp, sk]
        top_xyz[grp] = a * weave.points[pts]  # every slot of a group sits at the same point
        key = np.round(normals[sp] * 1e6).astype(np.int64)
        rows = np.column_stack([grp, key])
        _, first = np.unique(rows, axis=0, return_index=True)
        np.add.at(top_xyz, grp[first], a * normals[sp[first]])
    top_of = np.full((P, 4), -1, dtype=np.int64)
    if n_top:
        top_of[marked] = n_sub + slot_group.reshape(-1, 4)

    # --- squares
    sub_cells = np.flatnonzero(~theta)
    q_sub = point_node[cells[sub_cells]]
    q_top = top_of[marked]
    ws0 = point_node[cells[wall_p, wall_k]]
    ws1 = point_node[cells[wall_p, (wall_k + 1) % 4]]
    wt0 = top_of[wall_p, wall_k]
    wt1 = top_of[wall_p, (wall_k + 1) % 4]
    q_wall = np.stack([ws0, ws1, wt1, wt0], axis=1)  # normal = edge x n: facing out of the block
    quads = np.concatenate([q_sub, q_top, q_wall]).astype(np.int64)
    quad_kind = np.concatenate([np.full(len(q_sub), SUBSTRATE), np.full(len(q_top), TOP), np.full(len(q_wall), WALL)]).astype(np.int8)
    quad_cell = np.concatenate([sub_cells, marked, wall_p]).astype(np.int64)
    quad_block = np.concatenate([np.full(len(q_sub), -1), block[marked], block[wall_p]]).astype(np.int64)
    nodes = np.concatenate([sub_xyz, top_xyz])
    node_kind = np.concatenate([np.full(n_sub, SUBSTRATE), np.full(n_top, TOP)]).astype(np.int8)
    # where a block turns across a concave fold (the saddle's), its cells' normals point at each other and
    # the tops lifted along them land on one another: squares of zero size, no trivial shape to start from
    edge = np.linalg.norm(nodes[np.roll(quads, -1, axis=1)] - nodes[quads], axis=2)
    flat = np.flatnonzero(edge.min(axis=1) < 1e-6 * a)
    if len(flat):
        b = int(quad_block[flat[0]])
        cells_b = np.flatnonzero(block == b).tolist()
        raise NoTrivialShape(
            f"snag block {b} (cells {cells_b}) turns across a concave fold of the weave: its tops, lifted one "
            "pitch along each cell's outward normal, collapse onto each other (squares of zero size), so it has "
            "no trivial shape; leave one of the cells on either side of the fold unmarked",
            b,
            cells_b,
        )
    return TrivialShape(
        nodes=nodes,
        quads=quads,
        quad_kind=quad_kind,
        quad_cell=quad_cell,
        quad_block=quad_block,
        node_kind=node_kind,
        point_node=point_node,
        block=block,
        n_blocks=n_blocks,
        pitch=a,
    )
