"""boxtree.py
----------
A bounding volume hierarchy over a target's faces (:func:`build_bvh`) and its exact closest-point walks: the
plain Python depth-first walk per point (``_closest_kernel``) and its tracked variant for points that move a
little between calls (``_tracked_kernel``). They are the readable references of their C translations in
``solver/_cgeometry.c`` (``bvh_closest``, ``bvh_tracked``), which give the same bits.
"""

from __future__ import annotations

import math

import numpy as np


# ------------------------------------------------------------------------ bounding volume hierarchy
# Exact closest points for the registration loop: a tree of axis-aligned boxes over the faces, searched
# per point by a compiled depth-first walk that prunes every box farther than the best face so far, and
# every face whose enclosing disk is. Built once per target with numpy; the walk below is plain Python,
# the reference of its C translation (solver/_cgeometry.c: bvh_closest, bvh_tracked); on the numpy
# backend Target.closest_fast is Target.closest.
_BVH_LEAF = 4  # faces per leaf: few enough that a leaf costs about what a box test saves
_BVH_STACK = 256  # depth-first stack per point; the tree is balanced, depth ~ log2(F / leaf) + 1


def build_bvh(tris: np.ndarray, centres: np.ndarray, leaf: int = _BVH_LEAF) -> dict:
    """A balanced binary tree of axis-aligned boxes over triangles (the target's alone: built once).

    Top-down: at every level each node's faces are sorted along the longest side of their centres'
    bounding box and halved (one batched sort per level for all nodes of the level), until a node holds
    at most ``leaf`` faces. The tree is complete, node k's children are 2k + 1 and 2k + 2, and boxes are
    merged bottom-up.

    Parameters
    ----------
    tris : (F, 3, 3) float
    centres : (F, 3) float
        A point of each face (its bounding-sphere centre).
    leaf : int

    Returns
    -------
    dict of arrays
        ``lo``, ``hi`` (N, 3) float: node boxes, root first (an empty leaf, possible only with
        ``leaf=1``, has an empty box: lo = +inf, hi = -inf); ``child`` (N, 2) int64: children, -1 for
        none; ``start``, ``count`` (N,) int64: a leaf's range in ``order`` (count 0 for inner nodes);
        ``order`` (F,) int64: faces in leaf order.
    """
    F = len(tris)
    leaf = max(int(leaf), 1)
    depth = 0
    while -(-F // (1 << depth)) > leaf:
        depth += 1
    perm = np.arange(F, dtype=np.int64)
    for level in range(depth):
        nseg = 1 << level
        bnd = (F * np.arange(nseg + 1, dtype=np.int64)) // nseg
        seg = np.repeat(np.arange(nseg), np.diff(bnd))
        c = centres[perm]
        lo = np.minimum.reduceat(c, bnd[:-1], axis=0)
        hi = np.maximum.reduceat(c, bnd[:-1], axis=0)
        ax = np.argmax(hi - lo, axis=1)[seg]
        # one sort for all nodes of the level: node index first, then the position along its longest side
        key = (c[np.arange(F), ax] - lo[seg, ax]) / np.maximum((hi - lo)[seg, ax], 1e-300)
        perm = perm[np.argsort(seg + 0.5 * np.clip(key, 0.0, 1.0), kind="stable")]
    nleaf = 1 << depth
    bnd = (F * np.arange(nleaf + 1, dtype=np.int64)) // nleaf
    cnt = np.diff(bnd)
    t = tris[perm]
    flo, fhi = t.min(axis=1), t.max(axis=1)
    full = cnt > 0
    lo = np.full((nleaf, 3), np.inf)
    hi = np.full((nleaf, 3), -np.inf)
    lo[full] = np.minimum.reduceat(flo, bnd[:-1][full], axis=0)
    hi[full] = np.maximum.reduceat(fhi, bnd[:-1][full], axis=0)
    levels = [(lo, hi)]
    for _ in range(depth):  # children 2j, 2j + 1 of a level merge into node j of the level above
        lo, hi = levels[-1]
        levels.append((np.minimum(lo[0::2], lo[1::2]), np.maximum(hi[0::2], hi[1::2])))
    N = 2 * nleaf - 1
    k = np.arange(N, dtype=np.int64)
    child = np.stack([2 * k + 1, 2 * k + 2], axis=1)
    child[nleaf - 1 :] = -1
    start = np.zeros(N, dtype=np.int64)
    count = np.zeros(N, dtype=np.int64)
    start[nleaf - 1 :], count[nleaf - 1 :] = bnd[:-1], cnt
    return {
        "lo": np.ascontiguousarray(np.concatenate([lo for lo, _ in levels[::-1]])),
        "hi": np.ascontiguousarray(np.concatenate([hi for _, hi in levels[::-1]])),
        "child": child,
        "start": start,
        "count": count,
        "order": perm,
    }


def _triangle_point(px, py, pz, f, A, AB, AC):
    """Distance and closest point of face f to point (px, py, pz): :func:`closest_point_on_triangles`
    (Ericson) for one pair, regions in the book's priority."""
    ax, ay, az = A[f, 0], A[f, 1], A[f, 2]
    bx, by, bz = AB[f, 0], AB[f, 1], AB[f, 2]
    cx, cy, cz = AC[f, 0], AC[f, 1], AC[f, 2]
    apx, apy, apz = px - ax, py - ay, pz - az
    d1 = bx * apx + by * apy + bz * apz
    d2 = cx * apx + cy * apy + cz * apz
    bpx, bpy, bpz = apx - bx, apy - by, apz - bz
    d3 = bx * bpx + by * bpy + bz * bpz
    d4 = cx * bpx + cy * bpy + cz * bpz
    cpx, cpy, cpz = apx - cx, apy - cy, apz - cz
    d5 = bx * cpx + by * cpy + bz * cpz
    d6 = cx * cpx + cy * cpy + cz * cpz
    va = d3 * d6 - d5 * d4
    vb = d5 * d2 - d1 * d6
    vc = d1 * d4 - d3 * d2
    # vertex a, vertex b, edge ab, vertex c, edge ac, edge bc, face
    if d1 <= 0 and d2 <= 0:
        s, t = 0.0, 0.0
    elif d3 >= 0 and d4 <= d3:
        s, t = 1.0, 0.0
    elif vc <= 0 and d1 >= 0 and d3 <= 0:
        s, t = d1 / (d1 - d3), 0.0
    elif d6 >= 0 and d5 <= d6:
        s, t = 0.0, 1.0
    elif vb <= 0 and d2 >= 0 and d6 <= 0:
        s, t = 0.0, d2 / (d2 - d6)
    elif va <= 0 and d4 - d3 >= 0 and d5 - d6 >= 0:
        w = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        s, t = 1.0 - w, w
    else:
        denom = va + vb + vc
        s, t = vb / denom, vc / denom
    qx = ax + s * bx + t * cx
    qy = ay + s * by + t * cy
    qz = az + s * bz + t * cz
    return math.sqrt((px - qx) ** 2 + (py - qy) ** 2 + (pz - qz) ** 2), qx, qy, qz


def _first_bound(px, py, pz, f, A, AB, AC):
    """(distance, face, x, y, z): face f (when >= 0) and its closest point to (px, py, pz), the bound a walk
    starts from; (inf, -1, 0, 0, 0) when there is no face to start from."""
    if f < 0:
        return np.inf, -1, 0.0, 0.0, 0.0
    d, x, y, z = _triangle_point(px, py, pz, f, A, AB, AC)
    return d, f, x, y, z


def _box_d2(lo, hi, nd, px, py, pz):
    """Squared distance from a point to box nd (0 inside)."""
    ex = max(lo[nd, 0] - px, 0.0, px - hi[nd, 0])
    ey = max(lo[nd, 1] - py, 0.0, py - hi[nd, 1])
    ez = max(lo[nd, 2] - pz, 0.0, pz - hi[nd, 2])
    return ex * ex + ey * ey + ez * ez


def disk_thickness(A: np.ndarray, AB: np.ndarray, AC: np.ndarray, centre: np.ndarray, normal: np.ndarray) -> np.ndarray:
    """(F,) float: largest distance of a triangle's corners (A, A + AB, A + AC; each (F, 3)) from the
    plane through its enclosing sphere's ``centre`` (F, 3) with its unit ``normal`` (F, 3). Rounding only
    (~1e-15 of the size) for well-shaped faces; for slivers, whose normal is ill-determined, it keeps
    :func:`_disk_d2` a bound."""
    corners = np.stack([A, A + AB, A + AC], axis=1) - centre[:, None, :]
    return np.ascontiguousarray(np.abs(np.einsum("fkj,fj->fk", corners, normal)).max(axis=1))


def _disk_d2(px, py, pz, f, C, N, R, H):
    """Squared distance from a point to the flat cylinder enclosing face f (centre C[f], unit normal
    N[f], radius R[f], half-thickness H[f]; a disk in the face's plane but for rounding): a lower bound
    of the squared distance to the face, at a few flops."""
    vx, vy, vz = px - C[f, 0], py - C[f, 1], pz - C[f, 2]
    h = vx * N[f, 0] + vy * N[f, 1] + vz * N[f, 2]
    g = math.sqrt(max(vx * vx + vy * vy + vz * vz - h * h, 0.0)) - R[f]
    h = abs(h) - H[f]
    return (h * h if h > 0.0 else 0.0) + (g * g if g > 0.0 else 0.0)


def _bound_slack(px, py, pz, tiny):
    """Slack of the pruning bounds, mm: rounding in the distances (``tiny``, as in the walk, and 1e-12
    |P| for points far from the origin) must never let a bound skip a face that could win or tie."""
    return 4.0 * tiny + 1e-12 * (abs(px) + abs(py) + abs(pz))


def _walk_point(
    px, py, pz, bd, bf, bx, by, bz, boxes, bkey, lo, hi, child, start, count, order, A, AB, AC, C, N, R, H, prune, tiny, stack, sd2
):
    """Depth-first walk of the box tree for one point, nearer child first, from a known face bf at
    distance bd (inf and -1 for none), to the closest face (equal distances: the lowest face index).
    Boxes farther than the best distance so far + ``tiny`` are skipped; with ``prune`` so are faces
    whose enclosing disk (:func:`_disk_d2`) is beyond it by a slack for rounding (:func:`_bound_slack`):
    their exact distance is beyond it too, so the answer is the same.

    If ``boxes`` (int64) is not empty, the walk lists in it the nodes that together hold every face,
    each box it skips and each leaf it reaches, up to ``len(boxes)`` of them, with their squared
    distances from the point in ``bkey`` (float64, as long): the frontier :func:`_tracked_kernel` keeps.

    Returns bd, bf, bx, by, bz and the number of nodes listed (-1 if ``boxes`` overflowed).
    """
    nb = 0
    listing = len(boxes) > 0
    stack[0] = 0
    sd2[0] = _box_d2(lo, hi, 0, px, py, pz)
    sp = 1
    slack = _bound_slack(px, py, pz, tiny)
    lim = bd + tiny
    dlim = lim * (1.0 + 1e-12) + slack if prune else np.inf
    dlim2 = dlim * dlim
    while sp > 0:
        sp -= 1
        nd = stack[sp]
        leaf = child[nd, 0] < 0
        skip = sd2[sp] > lim * lim
        if listing and nb >= 0 and (leaf or skip):
            if nb < len(boxes):
                boxes[nb], bkey[nb] = nd, sd2[sp]
                nb += 1
            else:
                nb = -1
        if skip:
            continue
        if not leaf:
            c0, c1 = child[nd, 0], child[nd, 1]
            e0 = _box_d2(lo, hi, c0, px, py, pz)
            if c1 < 0:
                stack[sp], sd2[sp] = c0, e0
                sp += 1
                continue
            e1 = _box_d2(lo, hi, c1, px, py, pz)
            if e0 <= e1:  # the nearer child on top: it tightens the bound first
                stack[sp], sd2[sp], stack[sp + 1], sd2[sp + 1] = c1, e1, c0, e0
            else:
                stack[sp], sd2[sp], stack[sp + 1], sd2[sp + 1] = c0, e0, c1, e1
            sp += 2
            continue
        for k in range(start[nd], start[nd] + count[nd]):
            f = order[k]
            if _disk_d2(px, py, pz, f, C, N, R, H) > dlim2:
                continue
            dd, qx, qy, qz = _triangle_point(px, py, pz, f, A, AB, AC)
            if dd < bd or (dd == bd and f < bf):
                bd, bf, bx, by, bz = dd, f, qx, qy, qz
                lim = bd + tiny
                if prune:
                    dlim = lim * (1.0 + 1e-12) + slack
                    dlim2 = dlim * dlim
    return bd, bf, bx, by, bz, nb


def _closest_kernel(P, hint, lo, hi, child, start, count, order, A, AB, AC, C, N, R, H, prune, tiny, out_d, out_x, out_f):
    """Exact closest face of every point (the hint face, if >= 0, as first bound); ``prune``: see
    :func:`_walk_point`."""
    stack = np.empty(_BVH_STACK, np.int64)
    sd2 = np.empty(_BVH_STACK)
    ids = np.empty(0, np.int64)
    keys = np.empty(0)
    for i in range(P.shape[0]):
        px, py, pz = P[i, 0], P[i, 1], P[i, 2]
        bd, bf, bx, by, bz = _first_bound(px, py, pz, hint[i], A, AB, AC)
        bd, bf, bx, by, bz, _ = _walk_point(
            px, py, pz, bd, bf, bx, by, bz, ids, keys, lo, hi, child, start, count, order, A, AB, AC, C, N, R, H, prune, tiny, stack, sd2
        )
        out_d[i], out_f[i] = bd, bf
        out_x[i, 0], out_x[i, 1], out_x[i, 2] = bx, by, bz


def _tracked_kernel(
    P, prev, P0, boxes, bkey, nbox, margin, lo, hi, child, start, count, order, A, AB, AC, C, N, R, H, prune, tiny, out_d, out_x, out_f
):
    """Exact closest faces of points that moved since the last call (see :class:`BVHTracker`).

    Point i keeps boxes[i, :nbox[i]] (nbox -1: nothing kept), nodes of the tree that together hold every
    face, with lower bounds of their squared distances from P0[i] in bkey[i, :nbox[i]]. The walk that
    last searched the point listed them (:func:`_walk_point`). At P, moved by δ = |P - P0[i]| and
    starting from its previous face ``prev[i]``, a node cannot hold a nearer face if its bound less δ
    is beyond the best distance so far (distance is 1-Lipschitz) or if its box is. Of a leaf within the
    best, the faces whose enclosing disk is within it are evaluated. An inner box within the best is
    opened: its children, bounded from P0[i] too, take its place and are examined in turn. Every bound
    carries a slack for rounding, so no face that could win or tie is skipped, and the answers are
    exactly those of :func:`_closest_kernel`. A point that moved more than ``margin`` has its bounds
    taken afresh (P0 moves to it). A point without a previous face, or whose nodes outgrow ``boxes``, is
    walked afresh. ``prune`` False evaluates every face of every leaf within the best (the reference).
    Returns the number of points walked afresh.
    """
    stack = np.empty(_BVH_STACK, np.int64)
    sd2 = np.empty(_BVH_STACK)
    cap = boxes.shape[1]
    searched = 0
    for i in range(P.shape[0]):
        px, py, pz = P[i, 0], P[i, 1], P[i, 2]
        bd, bf, bx, by, bz = _first_bound(px, py, pz, prev[i], A, AB, AC)
        nb = nbox[i]
        ok = nb >= 0 and bf >= 0
        if ok:
            ox, oy, oz = P0[i, 0], P0[i, 1], P0[i, 2]
            moved = math.sqrt((px - ox) ** 2 + (py - oy) ** 2 + (pz - oz) ** 2)
            fresh = moved > margin  # bounds from far away prune little: take them from here
            if fresh:
                ox, oy, oz = px, py, pz
                P0[i, 0], P0[i, 1], P0[i, 2] = px, py, pz
                moved = 0.0
            slack = _bound_slack(px, py, pz, tiny) + 1e-12 * (bd + moved)
            # limits of the bounds from P0 (lim2), the boxes from P (e2: as the walk skips them), the disks
            lim, e, dlim = bd + moved + slack, bd + tiny, bd * (1.0 + 1e-12) + slack
            lim2, e2, dlim2 = (lim * lim, e * e, dlim * dlim) if prune else (np.inf, e * e, np.inf)
            k = 0
            while k < nb:
                nd = boxes[i, k]
                if fresh:
                    b2 = _box_d2(lo, hi, nd, px, py, pz)
                    bkey[i, k] = b2
                elif bkey[i, k] > lim2:
                    k += 1
                    continue
                else:
                    b2 = _box_d2(lo, hi, nd, px, py, pz)
                if b2 > e2:
                    k += 1
                    continue
                c0 = child[nd, 0]
                if c0 >= 0:  # open the box: its children here and at the end; node k is examined again
                    c1 = child[nd, 1]
                    if c1 >= 0:
                        if nb == cap:
                            ok = False
                            break
                        boxes[i, nb], bkey[i, nb] = c1, _box_d2(lo, hi, c1, ox, oy, oz)
                        nb += 1
                    boxes[i, k], bkey[i, k] = c0, _box_d2(lo, hi, c0, ox, oy, oz)
                    continue
                for j in range(start[nd], start[nd] + count[nd]):
                    f = order[j]
                    if f == bf or _disk_d2(px, py, pz, f, C, N, R, H) > dlim2:
                        continue
                    dd, qx, qy, qz = _triangle_point(px, py, pz, f, A, AB, AC)
                    if dd < bd or (dd == bd and f < bf):
                        bd, bf, bx, by, bz = dd, f, qx, qy, qz
                        lim, e, dlim = bd + moved + slack, bd + tiny, bd * (1.0 + 1e-12) + slack
                        lim2, e2, dlim2 = (lim * lim, e * e, dlim * dlim) if prune else (np.inf, e * e, np.inf)
                k += 1
            if ok:
                nbox[i] = nb
        if not ok:  # bd, if finite, is an upper bound of the distance: the walk starts from it
            searched += 1
            bd, bf, bx, by, bz, nbox[i] = _walk_point(
                px,
                py,
                pz,
                bd,
                bf,
                bx,
                by,
                bz,
                boxes[i],
                bkey[i],
                lo,
                hi,
                child,
                start,
                count,
                order,
                A,
                AB,
                AC,
                C,
                N,
                R,
                H,
                prune,
                tiny,
                stack,
                sd2,
            )
            P0[i, 0], P0[i, 1], P0[i, 2] = px, py, pz
        out_d[i], out_f[i] = bd, bf
        out_x[i, 0], out_x[i, 1], out_x[i, 2] = bx, by, bz
    return searched
