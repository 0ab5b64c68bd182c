"""ribbons.py
-------------
Ribbons of any weave and their lengths (paper section 2.1: "the length of each ribbon is (w+d) N_c").

A cell is the crossing of two ribbons. With corners ``c0..c3`` counter-clockwise, edge ``k`` runs from
corner ``k`` to corner ``k+1``; a ribbon enters a cell through one edge and leaves through the opposite
one, so each cell holds two *passages*: through edges (0, 2) and through edges (1, 3). A ribbon is a
chain of passages glued across shared edges; it is *open* when both of its ends sit on the weave border
and *closed* when it comes back to where it started (columns, cones seen around a closed loop).

Everything here is topology and is computed once per weave (cached on ``weave._cache``):

* ribbon labels are connected components of the passage graph (``scipy.sparse.csgraph``);
* the order of cells along each ribbon comes from list ranking by pointer doubling over *directed*
  passage states (cell, entry edge): ``ceil(log2(longest ribbon))`` vectorised steps, no walk in Python.

:func:`walk_ribbons` is the slow, obvious walker kept as the oracle for tests.

Lengths (mm), with ``a = w + d`` the pitch:

* substrate ribbon: ``a * N_c`` plus the snag take-up, ``a`` for every wall square it crosses (a ribbon
  through a snag block is pulled up one pitch: it climbs a wall where it enters the block and goes
  down one where it leaves, each wall being the crossing of the pulled ribbon with the block's
  circumferential ribbon), plus ``2 * end_allowance`` if it is open (what is left to fasten its ends);
* circumferential ribbon of a block: ``a`` per wall square of the block;
* mean ribbon length ``L̄``: the mean over *all ribbons used*, i.e. the weave's ribbons (with take-up,
  without end allowance unless asked) and one circumferential ribbon per snag block. This is the
  paper's literal "average length of all ribbons used"; ``include_circumferential=False`` gives the
  mean over the weave's ribbons only.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from .snags import snag_blocks
from .weave import Weave

# Preferred entry edge of a ribbon's first cell (lower rank wins): on a sheet a ribbon along x enters
# through edge 3 (x = i) and one along y through edge 0 (y = j), so sheet ribbons run towards +x / +y.
_ENTRY_RANK = np.array([0, 2, 3, 1], dtype=np.int64)
ALONG_X, ALONG_Y = 0, 1


@dataclass(frozen=True)
class Ribbons:
    """All ribbons of a weave.

    Attributes
    ----------
    cells : (S,) int64
        Cells of every ribbon in passage order, ribbons one after the other; ``S = 2 P`` (every cell
        is passed twice, once per crossing ribbon).
    enter : (S,) int8
        Edge (0..3) through which the ribbon enters that cell; it leaves through ``(enter + 2) % 4``.
    offsets : (R + 1,) int64
        Ribbon ``r`` is ``cells[offsets[r]:offsets[r + 1]]``.
    closed : (R,) bool
        True for a ribbon that closes on itself (no ends).
    family : (R,) int64
        On sheets ``ALONG_X`` (0, constant j) or ``ALONG_Y`` (1, constant i); -1 on other weaves.
    index : (R,) int64
        On sheets the constant j (along x) or i (along y); on other weaves the ribbon number.
    cell_ribbon : (P, 2) int64
        Ribbon of the passage through edges (0, 2) and through edges (1, 3) of every cell.
    cell_position : (P, 2) int64
        Position of that passage along its ribbon (0 = first cell).
    """

    cells: np.ndarray
    enter: np.ndarray
    offsets: np.ndarray
    closed: np.ndarray
    family: np.ndarray
    index: np.ndarray
    cell_ribbon: np.ndarray
    cell_position: np.ndarray

    @property
    def n_ribbons(self) -> int:
        return len(self.closed)

    def __len__(self) -> int:
        return self.n_ribbons

    @property
    def n_cells(self) -> np.ndarray:
        """(R,) int64: number of cells N_c of every ribbon."""
        return np.diff(self.offsets)

    @property
    def ribbon_of_passage(self) -> np.ndarray:
        """(S,) int64: ribbon number of every entry of :attr:`cells`."""
        return np.repeat(np.arange(self.n_ribbons), self.n_cells)

    def ribbon(self, r: int) -> tuple[np.ndarray, np.ndarray]:
        """Cells (N_c,) int64 and entry edges (N_c,) int8 of ribbon ``r``, in order."""
        if not 0 <= int(r) < self.n_ribbons:
            raise ValueError(f"ribbon {r} does not exist; the weave has {self.n_ribbons} ribbons")
        s = slice(self.offsets[r], self.offsets[r + 1])
        return self.cells[s], self.enter[s]


def edge_neighbours(weave: Weave) -> tuple[np.ndarray, np.ndarray]:
    """The cell across every cell edge.

    Returns
    -------
    nbr : (P, 4) int64
        Cell across edge k of each cell, -1 on the weave border.
    nbr_edge : (P, 4) int64
        Which edge of that neighbour it is, -1 on the border.

    Raises
    ------
    ValueError
        If an edge is shared by more than two cells (not a surface).
    """
    if "edge_neighbours" in weave._cache:
        return weave._cache["edge_neighbours"]
    edges, cell_edges = weave.edges
    P = weave.n_cells
    e = cell_edges.ravel()
    count = np.bincount(e, minlength=len(edges))
    if count.max() > 2:
        bad = int(np.flatnonzero(count > 2)[0])
        owners = np.flatnonzero((cell_edges == bad).any(axis=1))
        raise ValueError(
            f"weave is not a surface: edge between points {tuple(int(v) for v in edges[bad])} "
            f"is shared by {count[bad]} cells {owners.tolist()}"
        )
    slot = np.arange(4 * P)
    order = np.argsort(e, kind="stable")
    es, ss = e[order], slot[order]
    pair = np.flatnonzero(es[1:] == es[:-1])
    a, b = ss[pair], ss[pair + 1]
    nbr_slot = np.full(4 * P, -1, dtype=np.int64)
    nbr_slot[a], nbr_slot[b] = b, a
    has = nbr_slot >= 0
    nbr = np.where(has, nbr_slot // 4, -1).reshape(P, 4)
    nbr_edge = np.where(has, nbr_slot % 4, -1).reshape(P, 4)
    weave._cache["edge_neighbours"] = (nbr, nbr_edge)
    return nbr, nbr_edge


def ribbons(weave: Weave) -> Ribbons:
    """Find the ribbons of ``weave`` (cached on the weave).

    Parameters
    ----------
    weave : Weave

    Returns
    -------
    Ribbons
        Sheets list the ribbons along x (j = 0..N-1) and then along y (i = 0..M-1), running towards
        +x / +y. Other weaves list ribbons by their first cell; an open ribbon starts at the end with
        the lower (cell, entry edge) and a closed ribbon at its lowest cell.
    """
    if "ribbons" in weave._cache:
        return weave._cache["ribbons"]
    nbr, nbr_edge = edge_neighbours(weave)
    P = weave.n_cells
    # directed passage states s = 4 p + e: enter cell p through edge e, leave through e + 2
    p_of = np.repeat(np.arange(P), 4)
    e_of = np.tile(np.arange(4), P)
    exit_edge = (e_of + 2) % 4
    q = nbr[p_of, exit_edge]
    succ = np.where(q >= 0, 4 * q + nbr_edge[p_of, exit_edge], -1)
    pred = np.full(4 * P, -1, dtype=np.int64)
    pred[succ[succ >= 0]] = np.flatnonzero(succ >= 0)

    # ribbon labels: components of undirected passages (2 p + e % 2)
    src = np.flatnonzero(succ >= 0)
    g = coo_matrix((np.ones(len(src)), (2 * p_of[src] + e_of[src] % 2, 2 * p_of[succ[src]] + e_of[succ[src]] % 2)), shape=(2 * P, 2 * P))
    n_rib, lab = connected_components(g, directed=False)
    state_rib = lab[2 * p_of + e_of % 2]

    # first state of each ribbon: lowest key among states with no predecessor, else among all states
    key = 4 * p_of + _ENTRY_RANK[e_of]
    big = np.int64(8 * P + 8)
    open_key = np.where(pred < 0, key, big)
    first_open = np.full(n_rib, big, dtype=np.int64)
    np.minimum.at(first_open, state_rib, open_key)
    first_any = np.full(n_rib, big, dtype=np.int64)
    np.minimum.at(first_any, state_rib, key)
    closed = first_open == big
    start_key = np.where(closed, first_any, first_open)
    key_to_state = np.empty(4 * P, dtype=np.int64)
    key_to_state[key] = np.arange(4 * P)
    start = key_to_state[start_key]

    # cut each closed ribbon just before its start, then keep the states reachable from the start
    cut = succ.copy()
    cs = start[closed]
    cut[pred[cs]] = -1
    orbit_src = np.flatnonzero(cut >= 0)
    go = coo_matrix((np.ones(len(orbit_src)), (orbit_src, cut[orbit_src])), shape=(4 * P, 4 * P))
    _, orbit = connected_components(go, directed=False)
    keep = np.flatnonzero(orbit == orbit[start][state_rib])
    if len(keep) != 2 * P:
        # a ribbon that comes back reversed (non-orientable strip) cannot be given one direction
        raise ValueError("weave has a ribbon that returns to a cell reversed; its cells are not consistently oriented")

    # list ranking: distance to the tail by pointer doubling
    nxt = cut.copy()
    dist = (nxt >= 0).astype(np.int64)
    a = keep[nxt[keep] >= 0]
    while len(a):
        dist[a] += dist[nxt[a]]  # right-hand sides read the old arrays: a synchronous step
        nxt[a] = nxt[nxt[a]]
        a = a[nxt[a] >= 0]
    length = np.bincount(state_rib[keep], minlength=n_rib)
    pos = length[state_rib] - 1 - dist  # position from the start (valid on kept states)

    # order ribbons
    fam = np.full(n_rib, -1, dtype=np.int64)
    is_sheet = weave.grid_shape is not None and weave.name == "sheet"
    if is_sheet:
        M, N = weave.grid_shape
        sp, se = p_of[start], e_of[start]
        fam = np.where(se % 2 == 1, ALONG_X, ALONG_Y).astype(np.int64)
        idx = np.where(fam == ALONG_X, sp % N, sp // N).astype(np.int64)
        rib_order = np.lexsort((idx, fam))
    else:
        rib_order = np.argsort(start_key, kind="stable")
        idx = np.empty(n_rib, dtype=np.int64)
        idx[rib_order] = np.arange(n_rib)  # the ribbon number
    new_id = np.empty(n_rib, dtype=np.int64)
    new_id[rib_order] = np.arange(n_rib)

    kr = new_id[state_rib[keep]]
    kp = pos[keep]
    order = np.lexsort((kp, kr))
    ks = keep[order]
    lengths = length[rib_order]
    offsets = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
    cell_ribbon = np.empty((P, 2), dtype=np.int64)
    cell_position = np.empty((P, 2), dtype=np.int64)
    cell_ribbon[p_of[keep], e_of[keep] % 2] = new_id[state_rib[keep]]
    cell_position[p_of[keep], e_of[keep] % 2] = pos[keep]
    out = Ribbons(
        cells=p_of[ks].astype(np.int64),
        enter=e_of[ks].astype(np.int8),
        offsets=offsets,
        closed=closed[rib_order],
        family=fam[rib_order],
        index=idx[rib_order],
        cell_ribbon=cell_ribbon,
        cell_position=cell_position,
    )
    weave._cache["ribbons"] = out
    return out


def walk_ribbons(weave: Weave) -> list[tuple[list[int], list[int], bool]]:
    """Slow reference: walk every ribbon cell by cell (test oracle for :func:`ribbons`).

    Returns
    -------
    list of (cells, entry edges, closed), as Python lists, in no particular order; each ribbon is
    walked once in one direction, starting from an end if it has one.
    """
    nbr, nbr_edge = edge_neighbours(weave)
    P = weave.n_cells
    seen = np.zeros((P, 2), dtype=bool)
    out = []
    for p0 in range(P):
        for pair in (0, 1):
            if seen[p0, pair]:
                continue
            # go backwards to an end, or around once
            p, e = p0, pair
            closed = False
            while True:
                q, k = nbr[p, e], nbr_edge[p, e]  # the cell we came from
                if q < 0:
                    break
                p, e = int(q), (int(k) + 2) % 4
                if p == p0 and e % 2 == pair:
                    closed = True
                    break
            cells, ent = [], []
            while True:
                cells.append(p)
                ent.append(e)
                seen[p, e % 2] = True
                x = (e + 2) % 4
                q, k = nbr[p, x], nbr_edge[p, x]
                if q < 0:
                    break
                p, e = int(q), int(k)
                if seen[p, e % 2] and (p, e % 2) == (cells[0], ent[0] % 2):
                    break
            out.append((cells, ent, closed))
    return out


def _marked_boundary(weave: Weave, theta: np.ndarray) -> np.ndarray:
    """(P, 4) bool: edge k of cell p is a block boundary edge (p marked, across unmarked or border)."""
    nbr, _ = edge_neighbours(weave)
    across_marked = (nbr >= 0) & theta[np.maximum(nbr, 0)]
    return theta[:, None] & ~across_marked


def _pitch(material) -> float:
    a = getattr(material, "a", None)
    if a is None:
        raise ValueError(f"material must be a solver.Material (with pitch .a), got {type(material).__name__}")
    return float(a)


def ribbon_lengths(weave: Weave, theta, material, end_allowance: float = 0.0) -> np.ndarray:
    """Length of every ribbon of the weave with snag pattern ``theta``.

    Parameters
    ----------
    weave : Weave
    theta : (P,) bool or pattern accepted by :meth:`Weave.pattern_to_theta`
    material : Material
        Gives the pitch ``a = w + d`` (mm).
    end_allowance : float
        Extra length at each end of an open ribbon, mm (>= 0).

    Returns
    -------
    lengths : (R,) float64
        ``a * (N_c + walls crossed) + 2 * end_allowance * (not closed)``, in the order of
        :func:`ribbons`.
    """
    theta = weave.pattern_to_theta(theta)
    a = _pitch(material)
    end_allowance = float(end_allowance)
    if not np.isfinite(end_allowance) or end_allowance < 0:
        raise ValueError(f"end_allowance must be a finite length >= 0 mm, got {end_allowance!r}")
    rb = ribbons(weave)
    bnd = _marked_boundary(weave, theta)
    enter = rb.enter.astype(np.int64)
    # walls crossed: the entry and exit edges of every passage through a marked cell (counted on
    # the marked side only, so an edge between two cells of one ribbon counts once)
    walls = bnd[rb.cells, enter].astype(np.int64) + bnd[rb.cells, (enter + 2) % 4]
    take_up = np.bincount(rb.ribbon_of_passage, weights=walls, minlength=rb.n_ribbons)
    return a * (rb.n_cells + take_up) + 2.0 * end_allowance * ~rb.closed


def circumferential_lengths(weave: Weave, theta, material) -> np.ndarray:
    """Length of the circumferential ribbon of every snag block.

    Returns
    -------
    lengths : (n_blocks,) float64
        ``a`` times the number of wall squares of the block (its boundary edges), in block order
        of :func:`solver.model.snags.snag_blocks`.
    """
    theta = weave.pattern_to_theta(theta)
    a = _pitch(material)
    block, n_blocks = snag_blocks(weave, theta)
    bnd = _marked_boundary(weave, theta)
    per_cell = bnd.sum(axis=1)
    marked = np.flatnonzero(theta)
    return a * np.bincount(block[marked], weights=per_cell[marked], minlength=n_blocks)


def mean_ribbon_length(weave: Weave, theta, material, end_allowance: float = 0.0, include_circumferential: bool = True) -> float:
    """L̄, the mean length of all ribbons used (mm).

    The weave's ribbons (with snag take-up and ``end_allowance``) and, unless
    ``include_circumferential`` is False, the circumferential ribbon of every snag block.
    """
    lengths = ribbon_lengths(weave, theta, material, end_allowance)
    if include_circumferential:
        lengths = np.concatenate([lengths, circumferential_lengths(weave, theta, material)])
    return float(lengths.mean())
