"""Ribbon lengths of a design: the cut list (every ribbon's cut length) and, for every snag block, the
ribbons it pulls out and its circumferential ribbon.

Lengths follow the paper (section 2.1): a ribbon is ``(w + d) N_c`` long, plus ``a`` for every wall
square of a snag block it crosses (:mod:`solver.model.ribbons`), plus the end allowance at each open end.
Block numbering is ``solver.snag_blocks``'s (0-based); the sheet prints it 1-based.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class CutList:
    """Every ribbon of a design with its cut length.

    Attributes
    ----------
    label : (R,) str
        ``X1..`` / ``Y1..`` on sheets, ``R1..`` on other weaves.
    family : (R,) int64
        ``solver.model.ribbons.ALONG_X`` (0), ``ALONG_Y`` (1), or -1 on non-sheet weaves.
    index : (R,) int64
        Ribbon index within its family (0-based).
    n_cells : (R,) int64
        Cells crossed, N_c.
    base : (R,) float64
        ``a * N_c``, mm.
    take_up : (R,) float64
        Length the snag blocks take up, mm.
    allowance : (R,) float64
        End allowance added (both ends of an open ribbon), mm.
    length : (R,) float64
        Cut length ``base + take_up + allowance``, mm.
    closed : (R,) bool
    """

    label: np.ndarray
    family: np.ndarray
    index: np.ndarray
    n_cells: np.ndarray
    base: np.ndarray
    take_up: np.ndarray
    allowance: np.ndarray
    length: np.ndarray
    closed: np.ndarray


@dataclass(frozen=True)
class BlockPulls:
    """For every snag block, the ribbons pulled out through it and the circumferential ribbon.

    Attributes
    ----------
    ribbon : (K,) int64
        Ribbon of each (ribbon, block) pair, in :func:`solver.model.ribbons.ribbons` order.
    block : (K,) int64
        Block of the pair (0-based, ``solver.snag_blocks`` numbering); pairs sorted by block, ribbon.
    take_up : (K,) float64
        Extra length that block takes from that ribbon, mm (``a`` per wall square crossed).
    circumferential : (n_blocks,) float64
        Length of each block's circumferential ribbon, mm (before any end allowance).
    n_cells : (n_blocks,) int64
        Cells in each block.
    n_blocks : int
    """

    ribbon: np.ndarray
    block: np.ndarray
    take_up: np.ndarray
    circumferential: np.ndarray
    n_cells: np.ndarray
    n_blocks: int


def ribbon_labels(family, index) -> np.ndarray:
    """(R,) str labels ``X{index+1}``, ``Y{index+1}`` or ``R{index+1}`` (family -1)."""
    family, index = np.asarray(family), np.asarray(index)
    prefix = np.where(family == 0, "X", np.where(family == 1, "Y", "R"))
    return np.array([f"{p}{i + 1}" for p, i in zip(prefix, index)], dtype=object)


def cut_list(weave, theta, material, end_allowance: float = 0.0) -> CutList:
    """Cut list of every ribbon of ``weave`` with snag pattern ``theta``.

    Parameters
    ----------
    weave : solver.Weave
    theta : (P,) bool or pattern
    material : solver.Material
    end_allowance : float
        Extra length at each end of an open ribbon, mm (>= 0).

    Returns
    -------
    CutList
    """
    from solver.model.ribbons import ribbon_lengths, ribbons

    rb = ribbons(weave)
    a = float(material.a)
    with_ends = ribbon_lengths(weave, theta, material, end_allowance)
    bare = ribbon_lengths(weave, theta, material, 0.0)
    base = a * rb.n_cells
    return CutList(
        label=ribbon_labels(rb.family, rb.index),
        family=rb.family.copy(),
        index=rb.index.copy(),
        n_cells=rb.n_cells.astype(np.int64),
        base=base,
        take_up=bare - base,
        allowance=with_ends - bare,
        length=with_ends,
        closed=rb.closed.copy(),
    )


def block_pulls(weave, theta, material) -> BlockPulls:
    """Which ribbons each snag block pulls out and by how much (batched over all passages).

    A ribbon crossing a block climbs a wall where it enters the block and goes down one where it
    leaves, so each wall square it crosses takes ``a`` of its length; a ribbon that crosses a block
    twice (around a hole) gives ``4 a``.

    Parameters
    ----------
    weave : solver.Weave
    theta : (P,) bool or pattern
    material : solver.Material

    Returns
    -------
    BlockPulls
    """
    from solver.model.ribbons import circumferential_lengths, edge_neighbours, ribbons
    from solver.model.snags import snag_blocks

    theta = weave.pattern_to_theta(theta)
    a = float(material.a)
    block, n_blocks = snag_blocks(weave, theta)
    rb = ribbons(weave)
    nbr, _ = edge_neighbours(weave)
    # a wall stands on edge k of a marked cell when the cell across is unmarked or missing
    wall = theta[:, None] & ~((nbr >= 0) & theta[np.maximum(nbr, 0)])
    enter = rb.enter.astype(np.int64)
    walls = wall[rb.cells, enter].astype(np.int64) + wall[rb.cells, (enter + 2) % 4]
    sel = walls > 0
    key = block[rb.cells[sel]] * rb.n_ribbons + rb.ribbon_of_passage[sel]
    uniq, inv = np.unique(key, return_inverse=True)
    take = a * np.bincount(inv, weights=walls[sel], minlength=len(uniq))
    return BlockPulls(
        ribbon=(uniq % rb.n_ribbons).astype(np.int64),
        block=(uniq // rb.n_ribbons).astype(np.int64),
        take_up=take,
        circumferential=circumferential_lengths(weave, theta, material),
        n_cells=np.bincount(block[theta], minlength=n_blocks).astype(np.int64),
        n_blocks=n_blocks,
    )
