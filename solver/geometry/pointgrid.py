"""pointgrid.py
------------
Exact nearest points of a fixed point set (a target's vertices) from uniform grids (:func:`build_point_grid`,
:func:`nearest_point`): the answers of a k-d tree, several times faster. The plain Python loops here are the
references of their C translations in ``solver/_cgeometry.c`` (``grid_query``, ``grid_lists``).
"""

from __future__ import annotations

import math

import numpy as np

from ..backend import cgeometry as _cgeometry, geometry_backend
from .triangles import as_points


# ------------------------------------------------------------------------- nearest-point grids
# Exact nearest vertices for the registration loop: its coarse and middle stages ask for the nearest
# target vertex of ~1000 points per call, most of them within a few cm of the target. Two uniform grids
# over a fixed point set, plain numpy arrays (so a Target pickles with them), searched by compiled
# loops:
# * a point grid: the points counting-sorted into cubic cells of about 12 points, searched per query by
#   Chebyshev rings of cells around it; exact for any query point;
# * a list grid over the points' box grown by a margin: for every cell, the points that can be the
#   nearest of some point of the cell (a superset of the Voronoi regions meeting the cell, proved by
#   bisector tests). A query inside it scans its cell's short list: no rings, no bounds, few branches
#   (several times faster than the rings, which pay for their branches more than for their points).
# The loops below are plain Python, the references of their C translations (solver/_cgeometry.c:
# grid_query, grid_lists); on the numpy backend Target answers from its k-d trees (and the lists, quick to
# build only compiled, are left empty).
# points per non-empty cell of the point grid: bigger cells mean fewer rings for queries a few cells
# away (measured on 5k-30k vertex scans, queries 2-15 mm off: 12 is 1-3x faster than 3, and than cKDTree)
_GRID_OCCUPANCY = 12.0
_GRID_CELLS = 8  # point grid: at most this many cells per point (+ 64), for volume-filling sets
_GRID_SLACK = 1e-12  # relative slack of every pruning bound (rounding must never prune the true nearest)
_LIST_MARGIN = 0.15  # the list grid covers the points' box grown by this fraction of its largest side
_LIST_SPACING = 1.0  # list cell side / point spacing (surface-like estimate): lists of ~5-10 points
_LIST_CELLS = 8  # list grid: at most this many cells per point (+ 4096), bounding memory and build time
_LIST_EPS = 1e-9  # relative margin by which a bisector test must drop a point (>> rounding)
_LIST_RIVALS = 8  # a list candidate is tested against the candidates this near the cell's centre
_LIST_SORT = 32  # lists up to this long are insertion-sorted, longer ones by argsort
_LIST_POINTS = 4096  # by default only point sets up to this size get a list grid (~10 us per point to build)
_LIST_BUDGET = 256  # list entries per point (+ 2^20) above which a level gives up: bounds memory and time


def _grid_keys(pts: np.ndarray, lo: np.ndarray, inv_h: float, dims: np.ndarray, axes: np.ndarray) -> np.ndarray:
    """(M,) int64 cell of every point: (i0 * n1 + i1) * n2 + i2 over the grid axes ``axes`` (outer first)."""
    i = np.minimum(np.floor((pts[:, axes] - lo) * inv_h).astype(np.int64), dims - 1)
    return (i[:, 0] * dims[1] + i[:, 1]) * dims[2] + i[:, 2]


def _grid_cell_size(pts: np.ndarray, lo: np.ndarray, ext: np.ndarray, axes: np.ndarray, occupancy: float, cap: int) -> float:
    """A cell side for the point grid: about ``occupancy`` points per non-empty cell, at most ``cap``
    cells (grid axes ``axes``; ``lo``, ``ext`` in grid order)."""
    M = len(pts)
    big = float(ext.max())
    if not big > 0.0:
        return 1.0  # all points equal: one cell of any size
    # first guess for a surface-like set: the points spread over the rectangle of the two largest
    # extents (a line-like set: over the largest)
    h = max(math.sqrt(float(ext[2] * ext[1]) * occupancy / M), big * occupancy / M)
    for _ in range(8):  # occupancy ~ h^2 on a surface: a few corrections of the guess
        dims = np.floor(ext * (1.0 / h)).astype(np.int64) + 1
        n_cells = float(np.prod(dims.astype(np.float64)))
        if n_cells > cap:
            h *= 1.05 * (n_cells / cap) ** (1.0 / 3.0)
            continue
        occ = M / len(np.unique(_grid_keys(pts, lo, 1.0 / h, dims, axes)))
        if 0.8 < occupancy / occ < 1.25:
            break
        h *= min(max(math.sqrt(occupancy / occ), 0.5), 2.0)
    while float(np.prod(np.floor(ext * (1.0 / h)) + 1.0)) > cap:
        h *= 1.05
    return h


def build_point_grid(points, ids=None, occupancy: float = _GRID_OCCUPANCY, lists: bool | None = None, backend: str | None = "auto") -> dict:
    """Grids over a fixed point set for exact nearest-point queries (:func:`nearest_point`).

    The point grid's cell side is chosen so that a non-empty cell holds about ``occupancy`` points (a
    surface-like set: occupancy grows as the side squared), with at most 8 cells per point (+ 64). Its
    axes are the coordinate axes sorted by extent, shortest first: the cells of a row along the
    innermost (longest) axis are consecutive in memory, so a query scans a row's points as one range.
    The list grid (cells of about the point spacing, at most 8 per point + 4096) covers the points' box
    grown by 15 % of its largest side: queries inside it (most of the registration's) scan a short
    list, the others take the rings.

    Parameters
    ----------
    points : (M, 3) float
        Finite, M >= 1 (duplicates allowed).
    ids : (M,) int, optional
        The label reported for every point; equidistant points go to the smallest label. Default: the
        point's row.
    occupancy : float
    lists : bool, optional
        Build the list grid (quick only with the compiled loop: about 10 us per point). Default: on the C
        backend and M <= 4096 (larger sets are searched by the rings alone).
    backend : "auto", "c" or "numpy"
        Which loop builds the lists (:func:`geometry_backend`; "numpy": the plain Python one). The lists
        are the same either way.

    Returns
    -------
    dict of arrays
        Point grid: ``geo`` (3, 3) float: per grid axis (columns) the points' lowest and highest
        coordinate and, in the last row, the cell side h, 1 / h and the rounding slack of cell
        boundaries (a length); ``shape`` (2, 3) int64: cells along every grid axis, and the coordinate
        axis of every grid axis (outer first); ``start`` (C + 1,) int64: cell c holds sorted points
        start[c]:start[c + 1] (C cells, row-major over the grid axes); ``points`` (M, 3) float: the
        points in cell order (original axes; within a cell by label); ``ids`` (M,) int64: their
        labels.
        List grid (coordinate axes): ``list_geo`` (2, 3) float: the lowest corner, then (side, 1 / side,
        rounding slack); ``list_shape`` (3,) int64: cells per axis (all 0: no list grid, every query
        takes the rings); ``list_start`` (D + 1,) int32: cell d (row-major) lists ``list``[
        list_start[d]:list_start[d + 1]]; ``list`` (L,) int32: indices into ``points``, nearest the
        cell's centre first.
    """
    pts = as_points(points)
    M = len(pts)
    ids = np.arange(M, dtype=np.int64) if ids is None else np.asarray(ids)
    if ids.shape != (M,) or ids.dtype.kind not in "iu":
        raise ValueError(f"ids must be ({M},) integers, got shape {ids.shape}, dtype {ids.dtype}")
    if not (math.isfinite(occupancy) and occupancy > 0):
        raise ValueError(f"occupancy must be a positive number, got {occupancy!r}")
    ids = ids.astype(np.int64)
    lo_x, hi_x = pts.min(axis=0), pts.max(axis=0)
    axes = np.argsort(hi_x - lo_x, kind="stable").astype(np.int64)
    lo, hi = lo_x[axes], hi_x[axes]
    ext = hi - lo
    h = _grid_cell_size(pts, lo, ext, axes, float(occupancy), _GRID_CELLS * M + 64)
    inv_h = 1.0 / h
    dims = np.floor(ext * inv_h).astype(np.int64) + 1
    key = _grid_keys(pts, lo, inv_h, dims, axes)
    order = np.lexsort((ids, key))  # by cell, then label: the first of equidistant points in a cell wins
    start = np.zeros(int(np.prod(dims)) + 1, dtype=np.int64)
    np.cumsum(np.bincount(key, minlength=len(start) - 1), out=start[1:])
    # cell boundaries lo + i h and the cells of the points are rounded: bounds that move every boundary
    # outwards by many ulps of the coordinates never exclude a point of the cell
    tiny = 1e-12 * (float(np.abs(lo).max()) + float(np.abs(hi).max()) + float(ext.max()) + h) + 1e-300
    grid = {
        "geo": np.stack([lo, hi, np.array([h, inv_h, tiny])]),
        "shape": np.stack([dims, axes]),
        "start": start,
        "points": np.ascontiguousarray(pts[order]),
        "ids": ids[order],
    }
    compiled = geometry_backend(backend) == "c"
    if lists is None:
        lists = compiled and M <= _LIST_POINTS
    if lists:
        grid.update(_list_grid(grid, _c_list_kernel if compiled else _grid_list_kernel))
    else:
        grid.update(_no_list_grid())
    return grid


def _no_list_grid() -> dict:
    return {
        "list_geo": np.zeros((2, 3)),
        "list_shape": np.zeros(3, dtype=np.int64),
        "list_start": np.zeros(1, dtype=np.int32),
        "list": np.zeros(0, dtype=np.int32),
    }


def _list_grid(grid: dict, list_kernel) -> dict:
    """The list-grid arrays of :func:`build_point_grid` for a point grid, with the given list loop
    (compiled, or the plain Python reference)."""
    geo, (_, axes) = grid["geo"], grid["shape"]
    lo, hi = np.empty(3), np.empty(3)
    lo[axes], hi[axes] = geo[0], geo[1]
    ext = hi - lo
    big = float(ext.max())
    if not big > 0.0:  # one point (or copies): the rings are one cell
        return _no_list_grid()
    lo = lo - _LIST_MARGIN * big
    ext = ext + 2.0 * _LIST_MARGIN * big
    M = len(grid["points"])
    cap = _LIST_CELLS * M + 4096
    # the point spacing of a surface-like set: a point cell of side h_p holds M / (non-empty cells) ~
    # (h_p / spacing)^2 points
    spacing = float(geo[2, 0]) / math.sqrt(M / np.count_nonzero(np.diff(grid["start"])))
    h = max(_LIST_SPACING * spacing, (float(np.prod(ext)) / cap) ** (1.0 / 3.0))
    while float(np.prod(np.floor(ext * (1.0 / h)) + 1.0)) > cap:
        h *= 1.05
    inv_h = 1.0 / h
    dims = np.floor(ext * inv_h).astype(np.int64) + 1
    # cells of the last level cover up to 2^levels h; the rounding slack covers their coordinates too
    levels = int(np.ceil(np.log2(dims.max()))) if dims.max() > 1 else 0
    tiny = 1e-12 * (float(np.abs(lo).max()) + float(np.abs(lo + ext).max()) + (1 << levels) * h) + 1e-300
    lgeo = np.stack([lo, np.array([h, inv_h, tiny])])
    lstart = np.empty(int(np.prod(dims)) + 1, dtype=np.int32)
    budget = _LIST_BUDGET * M + (1 << 20)
    lst = list_kernel(lgeo, dims, levels, budget, grid["points"], lstart)
    if lstart[0] < 0:  # over budget: the rings answer every query
        return _no_list_grid()
    return {"list_geo": lgeo, "list_shape": dims, "list_start": lstart, "list": lst}


def _grid_list_kernel(lgeo, ldims, levels, budget, pts, out_start):
    """The candidate lists of the list grid: returns ``list`` (L,) int32 and fills ``out_start``
    (D + 1,) int32 (see :func:`build_point_grid`); or, if a level's lists would hold more than
    ``budget`` entries, an empty list and out_start[0] = -1.

    A cell (centre c, half side hw grown by the rounding slack, so that it holds every query assigned
    to it) lists every point v that no bisector test drops: v is dropped if some point w is nearer
    than v to every point x of the cell, which holds when
    min_x (|x - v|^2 - |x - w|^2) = |v'|^2 - |w'|^2 - 2 hw |w' - v'|_1 > 0 (v' = v - c, w' = w - c),
    here with a relative margin of 1e-9 that the rounding of the tests and of the queries' distances
    cannot bridge. So a list holds the nearest point of any point of its cell and every point tied
    with it; and a cell's candidates are among those of any cell holding it. Built coarse to fine:
    level ``levels`` is one cell of side 2^levels h listing all points; every cell of level l (side 2^l
    h, its index halved per axis gives its parent) filters its parent's list: first against the
    parent-list point nearest c, then the survivors against the 8 survivors nearest c. Level 0 is the
    list grid; its lists are sorted nearest c first (the query's running minimum then rarely changes;
    equal distances keep their order).
    """
    llo0, llo1, llo2 = lgeo[0, 0], lgeo[0, 1], lgeo[0, 2]
    h, tiny = lgeo[1, 0], lgeo[1, 2]
    M = pts.shape[0]
    cur_start = np.zeros(2, np.int64)
    cur_start[1] = M
    cur = np.arange(M).astype(np.int32)
    p1, p2 = 1, 1  # cells of the parent level along axes 1 and 2
    # a cell's parent list relative to its centre (b*), then the survivors of the first test (t*), in
    # separate coordinate arrays so that every test is a plain loop over them; bm, tm: the largest test
    # value so far (> 0 drops the point; a difference keeps the sign of the comparison exactly)
    bx, by, bz, b2, bm = np.empty(M), np.empty(M), np.empty(M), np.empty(M), np.empty(M)
    tx, ty, tz, t2, tm = np.empty(M), np.empty(M), np.empty(M), np.empty(M), np.empty(M)
    ts = np.empty(M, np.int32)
    rx, ry, rz, r2 = np.empty(_LIST_RIVALS), np.empty(_LIST_RIVALS), np.empty(_LIST_RIVALS), np.empty(_LIST_RIVALS)
    for lev in range(levels - 1, -1, -1):
        size = h * (1 << lev)
        hw = 0.5 * size + tiny
        hw2, e4 = 2.0 * hw, 4.0 * hw * hw
        m0 = (ldims[0] + (1 << lev) - 1) >> lev
        m1 = (ldims[1] + (1 << lev) - 1) >> lev
        m2 = (ldims[2] + (1 << lev) - 1) >> lev
        nxt_start = np.empty(m0 * m1 * m2 + 1, np.int64)
        nxt = np.empty(max(1024, 2 * len(cur)), np.int32)
        n_out = 0
        d = 0
        nxt_start[0] = 0
        for i0 in range(m0):
            cx = llo0 + (i0 + 0.5) * size
            for i1 in range(m1):
                cy = llo1 + (i1 + 0.5) * size
                for i2 in range(m2):
                    cz = llo2 + (i2 + 0.5) * size
                    par = ((i0 >> 1) * p1 + (i1 >> 1)) * p2 + (i2 >> 1)
                    a = cur_start[par]
                    nb = cur_start[par + 1] - a
                    w2, jw = np.inf, 0
                    for j in range(nb):  # the parent list, and its point nearest the centre
                        s = cur[a + j]
                        vx, vy, vz = pts[s, 0] - cx, pts[s, 1] - cy, pts[s, 2] - cz
                        v2 = vx * vx + vy * vy + vz * vz
                        bx[j], by[j], bz[j], b2[j] = vx, vy, vz, v2
                        if v2 < w2:
                            w2, jw = v2, j
                    wx, wy, wz = bx[jw], by[jw], bz[jw]
                    for j in range(nb):  # the test against the nearest point
                        bm[j] = b2[j] - w2 - hw2 * (abs(wx - bx[j]) + abs(wy - by[j]) + abs(wz - bz[j])) - _LIST_EPS * (b2[j] + w2 + e4)
                    n, nr = 0, 0
                    for j in range(nb):  # its survivors; the rivals are those nearest the centre
                        if bm[j] > 0.0:
                            continue
                        v2 = b2[j]
                        ts[n], tx[n], ty[n], tz[n], t2[n], tm[n] = cur[a + j], bx[j], by[j], bz[j], v2, -np.inf
                        n += 1
                        if nr < _LIST_RIVALS or v2 < r2[nr - 1]:
                            k = min(nr, _LIST_RIVALS - 1)
                            while k > 0 and r2[k - 1] > v2:
                                rx[k], ry[k], rz[k], r2[k] = rx[k - 1], ry[k - 1], rz[k - 1], r2[k - 1]
                                k -= 1
                            rx[k], ry[k], rz[k], r2[k] = bx[j], by[j], bz[j], v2
                            nr = min(nr + 1, _LIST_RIVALS)
                    for r in range(nr):  # the survivors against every rival (against itself: 0, kept)
                        ux, uy, uz, u2 = rx[r], ry[r], rz[r], r2[r]
                        for p in range(n):
                            f = t2[p] - u2 - hw2 * (abs(ux - tx[p]) + abs(uy - ty[p]) + abs(uz - tz[p]))
                            tm[p] = max(tm[p], f - _LIST_EPS * (t2[p] + u2 + e4))
                    if n_out + n > budget:  # pathological (e.g. most points equidistant from many cells)
                        out_start[0] = -1
                        return np.zeros(0, np.int32)
                    if n_out + n > len(nxt):
                        grown = np.empty(min(2 * len(nxt) + n, budget), np.int32)
                        grown[:n_out] = nxt[:n_out]
                        nxt = grown
                    first = n_out
                    for p in range(n):
                        if tm[p] <= 0.0:
                            nxt[n_out], bm[n_out - first] = ts[p], t2[p]
                            n_out += 1
                    nk = n_out - first
                    if lev == 0 and nk > _LIST_SORT:  # long lists (rare: equidistant points)
                        order = np.argsort(bm[:nk], kind="stable")
                        nxt[first:n_out] = nxt[first:n_out][order]
                    elif lev == 0:  # insertion sort by distance to the centre
                        for p in range(1, nk):
                            s, v2 = nxt[first + p], bm[p]
                            k = p
                            while k > 0 and bm[k - 1] > v2:
                                nxt[first + k], bm[k] = nxt[first + k - 1], bm[k - 1]
                                k -= 1
                            nxt[first + k], bm[k] = s, v2
                    d += 1
                    nxt_start[d] = n_out
        cur, cur_start = nxt[:n_out], nxt_start
        p1, p2 = m1, m2
    out_start[:] = cur_start
    return cur.copy()


def _c_list_kernel(lgeo, ldims, levels, budget, pts, out_start):
    """:func:`_grid_list_kernel` in C (the same lists)."""
    lst = _cgeometry().grid_lists(lgeo, ldims, int(levels), int(budget), pts, out_start)
    return np.frombuffer(lst, dtype=np.int32)


def _nearer(px, py, pz, pts, ids, s, best, bid):
    """(squared distance, label) of the nearer of point s of ``pts`` and the best so far (``best``, ``bid``);
    equal distances go to the smaller label. The squared distance sums ((dx^2 + dy^2) + dz^2), as cKDTree does."""
    dx = px - pts[s, 0]
    dy = py - pts[s, 1]
    dz = pz - pts[s, 2]
    dd = dx * dx + dy * dy + dz * dz
    if dd < best or (dd == best and ids[s] < bid):
        return dd, ids[s]
    return best, bid


def _slab_bound(q, lo, hi, j, k, n, h, tiny, rest, lb):
    """min(lb, squared distance of a query to the two slabs of the point grid beyond ring k along one grid
    axis): q its coordinate, lo/hi the points' range, j its cell, n the cells along the axis; ``rest`` the
    other axes' squared off-box parts. Cells i < j - k have coordinates <= lo + (j - k) h, cells i > j + k
    coordinates >= lo + (j + k + 1) h (boundaries moved outwards by ``tiny``)."""
    if j - k > 0:
        g = max(q - (lo + (j - k) * h + tiny), lo - q, 0.0)
        lb = min(lb, g * g + rest)
    if j + k < n - 1:
        g = max(lo + (j + k + 1) * h - tiny - q, q - hi, 0.0)
        lb = min(lb, g * g + rest)
    return lb


def _grid_kernel(P, geo, shape, start, pts, ids, lgeo, lshape, lstart, lst, V, N, out_d, out_i, out_x, out_n):
    """Nearest grid point of every query row of P (n, 3) float: out_d (n,) float its Euclidean distance
    (the square root of ((dx^2 + dy^2) + dz^2), summed in cKDTree's order, so both give the same bits),
    out_i (n,) int64 its label. If V (K, 3) float is not empty, out_x and out_n (n, 3) float get rows
    V[label] and N[label] (K, 3) too (Target's vertices and normals; else all four are (0, 3)). The
    other arrays are the grid's (:func:`build_point_grid`). Equal distances go to the smallest label.
    Rows that are not finite are skipped (out_i -1); returns their number.

    A query inside the list grid scans its cell's list. Any other is projected onto the points' box
    (q'), and rings k = 0, 1, ... of cells of the point grid at Chebyshev distance k from q''s cell are
    scanned, a row of cells along the inner axis at a time (one range of sorted points), skipping a row
    (or a slab of rows) whose box is farther than the best point so far. The points not yet scanned
    lie in the part of the box outside the scanned cube of cells, a union of at most six boxes
    ("slabs"): the search stops once the best squared distance is below q's squared distance to every
    slab, or when the cube covers the grid. (Squared distance to a slab >= |q - q'|^2 + |q' - slab|^2
    >= |q - q'|^2 + (k h)^2, the projection bound; the slab distance is tighter for queries far
    outside the box.) Rounding: cell boundaries are moved outwards by the grid's slack and every bound is
    shrunk by 1e-12 relative, far more than the rounding of bounds and distances, so a point is pruned
    only when its computed distance is certainly above the best one (never a tie).
    """
    lo0, lo1, lo2 = geo[0, 0], geo[0, 1], geo[0, 2]
    hi0, hi1, hi2 = geo[1, 0], geo[1, 1], geo[1, 2]
    h, inv_h, tiny = geo[2, 0], geo[2, 1], geo[2, 2]
    n0, n1, n2 = shape[0, 0], shape[0, 1], shape[0, 2]
    a0, a1, a2 = shape[1, 0], shape[1, 1], shape[1, 2]
    llx, lly, llz, linv = lgeo[0, 0], lgeo[0, 1], lgeo[0, 2], lgeo[1, 1]
    m0, m1, m2 = lshape[0], lshape[1], lshape[2]
    shrink = 1.0 - _GRID_SLACK  # every lower bound is shrunk by this: rounding never prunes a nearer point
    gather = V.shape[0] > 0
    bad = 0
    for i in range(P.shape[0]):
        px, py, pz = P[i, 0], P[i, 1], P[i, 2]
        if not (abs(px) + abs(py) + abs(pz) < np.inf):  # nan or inf
            bad += 1
            out_d[i], out_i[i] = np.nan, -1
            continue
        best, bid = np.inf, -1
        fx, fy, fz = (px - llx) * linv, (py - lly) * linv, (pz - llz) * linv
        if 0.0 <= fx < m0 and 0.0 <= fy < m1 and 0.0 <= fz < m2:  # ---- in the list grid
            cell = (int(fx) * m1 + int(fy)) * m2 + int(fz)
            for t in range(lstart[cell], lstart[cell + 1]):
                best, bid = _nearer(px, py, pz, pts, ids, lst[t], best, bid)
        else:  # ---- rings of the point grid
            q0, q1, q2 = P[i, a0], P[i, a1], P[i, a2]  # in grid axes
            c0, c1, c2 = min(max(q0, lo0), hi0), min(max(q1, lo1), hi1), min(max(q2, lo2), hi2)
            e0, e1, e2 = (q0 - c0) ** 2, (q1 - c1) ** 2, (q2 - c2) ** 2  # off-box parts, per axis
            j0 = min(int((c0 - lo0) * inv_h), n0 - 1)
            j1 = min(int((c1 - lo1) * inv_h), n1 - 1)
            j2 = min(int((c2 - lo2) * inv_h), n2 - 1)
            k = 0
            while True:
                # scan ring k: cells with max(|i0 - j0|, |i1 - j1|, |i2 - j2|) == k, clipped to the grid
                x_a, x_b = max(j0 - k, 0), min(j0 + k, n0 - 1)
                y_a, y_b = max(j1 - k, 0), min(j1 + k, n1 - 1)
                z_a, z_b = max(j2 - k, 0), min(j2 + k, n2 - 1)
                for i0 in range(x_a, x_b + 1):
                    g = max(lo0 + i0 * h - tiny - q0, 0.0, q0 - (lo0 + (i0 + 1) * h + tiny))
                    g0 = g * g
                    if (g0 + e1 + e2) * shrink > best:
                        continue
                    side0 = i0 == j0 - k or i0 == j0 + k
                    for i1 in range(y_a, y_b + 1):
                        g = max(lo1 + i1 * h - tiny - q1, 0.0, q1 - (lo1 + (i1 + 1) * h + tiny))
                        g01 = g0 + g * g
                        if (g01 + e2) * shrink > best:
                            continue
                        base = (i0 * n1 + i1) * n2
                        full = side0 or i1 == j1 - k or i1 == j1 + k
                        for run in range(2):  # the whole row on the ring's sides, else its two end cells
                            if full:
                                if run == 1:
                                    break
                                r_a, r_b = z_a, z_b
                            elif run == 0:
                                if j2 - k < 0:
                                    continue
                                r_a = r_b = j2 - k
                            else:
                                if j2 + k > n2 - 1:
                                    continue
                                r_a = r_b = j2 + k
                            g = max(lo2 + r_a * h - tiny - q2, 0.0, q2 - (lo2 + (r_b + 1) * h + tiny))
                            if (g01 + g * g) * shrink > best:
                                continue
                            for s in range(start[base + r_a], start[base + r_b + 1]):
                                best, bid = _nearer(px, py, pz, pts, ids, s, best, bid)
                # stop: the unscanned points lie in slabs of the box beyond the scanned cube
                lb = _slab_bound(q0, lo0, hi0, j0, k, n0, h, tiny, e1 + e2, np.inf)
                lb = _slab_bound(q1, lo1, hi1, j1, k, n1, h, tiny, e0 + e2, lb)
                lb = _slab_bound(q2, lo2, hi2, j2, k, n2, h, tiny, e0 + e1, lb)
                if lb == np.inf or best < lb * shrink:  # the cube covers the grid, or nothing left is nearer
                    break
                k += 1
        out_d[i], out_i[i] = math.sqrt(best), bid
        if gather:
            for c in range(3):
                out_x[i, c] = V[bid, c]
                out_n[i, c] = N[bid, c]
    return bad


def grid_query(grid: dict, points, V=None, N=None, kernel=None):
    """Run a query loop (the C one, ``grid_query``, by default; or e.g. :func:`_grid_kernel`) on (n, 3)
    points: (distance (n,) float, label (n,) int64, V[label] (n, 3), N[label] (n, 3)), the last two only
    with V and N given. None when ``points`` is not (n, 3) or a row is not finite (callers then use a
    k-d tree, which keeps its own behaviour for such input)."""
    if kernel is None:
        kernel = _cgeometry().grid_query
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        return None
    p = np.ascontiguousarray(p)
    n = len(p)
    d = np.empty(n)
    i = np.empty(n, dtype=np.int64)
    if V is None:
        V = N = x = nrm = np.empty((0, 3))
    else:
        V, N = np.ascontiguousarray(V, dtype=np.float64), np.ascontiguousarray(N, dtype=np.float64)
        x, nrm = np.empty((n, 3)), np.empty((n, 3))
    g = grid
    if kernel(
        p,
        g["geo"],
        g["shape"],
        g["start"],
        g["points"],
        g["ids"],
        g["list_geo"],
        g["list_shape"],
        g["list_start"],
        g["list"],
        V,
        N,
        d,
        i,
        x,
        nrm,
    ):
        return None
    return d, i, x, nrm


def nearest_point(grid: dict, points, backend: str | None = "auto") -> tuple[np.ndarray, np.ndarray]:
    """Exact nearest point of every query point among the points of a :func:`build_point_grid`: the
    same answers as a ``cKDTree`` over them (the same distance bits; equal distances go to the smallest
    label, where cKDTree's choice is unspecified). The C loop, or on the numpy backend the plain Python
    one (slow: the reference).

    Parameters
    ----------
    points : (n, 3) float
        Finite.
    backend : "auto", "c" or "numpy"
        See :func:`geometry_backend`.

    Returns
    -------
    distance : (n,) float
    label : (n,) int64
        The nearest point's label (its row in the points the grid was built from, by default).
    """
    p = as_points(points)
    got = grid_query(grid, p, kernel=None if geometry_backend(backend) == "c" else _grid_kernel)
    return got[0], got[1]
