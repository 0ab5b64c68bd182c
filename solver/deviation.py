"""deviation.py
---------------
Distance from a simulated surface to a target surface (paper eq. 3, ``model.md`` "Measures").

For each node q of the smoothed simulated surface, ``d_q`` is the exact Euclidean distance from the node
to the target triangle mesh (not to points sampled on it) after a rigid registration. The paper calls
``d_q`` a "Hausdorff distance at each node"; strictly it is the one-sided point-to-surface distance, so
the code calls it that, and the Hausdorff distance proper is ``max_q d_q``.

* :class:`Target` holds a triangle mesh and everything worth computing once per target: triangle
  edge vectors, the smallest enclosing sphere of every triangle, k-d trees over those spheres' centres
  (one per size class of triangle), a k-d tree over the vertices with vertex normals, and the
  area-weighted centroid and principal axes. It pickles with its trees, so worker processes get it
  ready to use.
* :meth:`Target.closest` is exact. An upper bound u comes from one face per point (a hint, or the face
  of the nearest sphere centre); every face whose enclosing disk comes within u is then found by a
  ball query and a point-to-disk bound, and only those reach the exact point-to-triangle kernel.
  Points so far from the surface that the ball would hold thousands of faces use a k-nearest-centre
  search with a proof of completeness instead. Either way the answer is exact for any point.
* :class:`ClosestTracker` answers the same queries for a point set that moves a little between calls
  (ICP iterations), reusing each point's candidate faces while a 1-Lipschitz bound proves them complete.
* :meth:`Target.closest_fast` and :class:`BVHTracker` (from :meth:`Target.fast_tracker`) give the same
  exact answers from a compiled (numba) walk of a box tree over the faces (:func:`build_bvh`, built once
  per target); registration uses them. Without numba they fall back to the numpy search above, which
  stays the oracle of the compiled one.
* :func:`closest_point_naive` is the slow, obvious oracle: every point against every triangle.
* :func:`deviation` registers and measures; :func:`shape_deviation` does it for a rest shape's smoothed
  surface. Registration itself is in :mod:`solver.registration`.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

__all__ = [
    "Target", "ClosestTracker", "BVHTracker", "build_bvh", "bounding_spheres", "Deviation", "closest_point_on_triangles", "closest_point_naive", "point_to_surface_distance",
    "deviation", "shape_deviation", "normalized_deviation", "mean_squared_deviation",
]

# a triangle whose area is below this fraction of (bounding-box diagonal)^2 carries no surface of its own
_DEGENERATE_AREA = 1e-14
# points whose search ball could hold more faces than this use the k-nearest-centroid search
_FAR_FACES = 4000
# (point, face) pairs evaluated at once by the ball search
_PAIR_BUDGET = 1_000_000


def _as_points(points, what: str = "points") -> np.ndarray:
    arr = np.asarray(points, dtype=np.float64)
    if arr.ndim == 1 and arr.shape == (3,):
        arr = arr[None, :]
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ValueError(f"{what} must be an (n, 3) array, got shape {arr.shape}")
    if len(arr) == 0:
        raise ValueError(f"{what} is empty")
    bad = ~np.isfinite(arr).all(axis=1)
    if bad.any():
        raise ValueError(f"{what} row {int(np.flatnonzero(bad)[0])} is not finite: {arr[bad][0].tolist()}")
    return arr


def _rowdot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.einsum("ij,ij->i", a, b)


def closest_point_on_triangles(points: np.ndarray, a: np.ndarray, ab: np.ndarray, ac: np.ndarray) -> np.ndarray:
    """Closest point on triangle m to point m, for every m (Ericson, *Real-Time Collision Detection*, 5.1.5).

    Variable names follow the book's ``ClosestPtPointTriangle``.

    Parameters
    ----------
    points : (m, 3) float
    a : (m, 3) float
        First vertex of each triangle.
    ab, ac : (m, 3) float
        Edge vectors b - a and c - a.

    Returns
    -------
    closest : (m, 3) float
    """
    ap = points - a
    d1, d2 = _rowdot(ab, ap), _rowdot(ac, ap)
    bp = ap - ab
    d3, d4 = _rowdot(ab, bp), _rowdot(ac, bp)
    cp = ap - ac
    d5, d6 = _rowdot(ab, cp), _rowdot(ac, cp)
    va = d3 * d6 - d5 * d4
    vb = d5 * d2 - d1 * d6
    vc = d1 * d4 - d3 * d2
    with np.errstate(divide="ignore", invalid="ignore"):
        denom = va + vb + vc
        s = vb / denom  # weight of ab in the face region
        t = vc / denom  # weight of ac
        # edge regions, applied from the lowest to the highest priority of the book's order
        w_bc = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        m = (va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0)
        s = np.where(m, 1.0 - w_bc, s)
        t = np.where(m, w_bc, t)
        m = (vb <= 0) & (d2 >= 0) & (d6 <= 0)
        s = np.where(m, 0.0, s)
        t = np.where(m, d2 / (d2 - d6), t)
        m = (d6 >= 0) & (d5 <= d6)
        s = np.where(m, 0.0, s)
        t = np.where(m, 1.0, t)
        m = (vc <= 0) & (d1 >= 0) & (d3 <= 0)
        s = np.where(m, d1 / (d1 - d3), s)
        t = np.where(m, 0.0, t)
        m = (d3 >= 0) & (d4 <= d3)
        s = np.where(m, 1.0, s)
        t = np.where(m, 0.0, t)
        m = (d1 <= 0) & (d2 <= 0)
        s = np.where(m, 0.0, s)
        t = np.where(m, 0.0, t)
    return a + s[:, None] * ab + t[:, None] * ac


def _closest_point_on_triangle_reference(p: np.ndarray, tri: np.ndarray) -> np.ndarray:
    """One point, one triangle, the obvious way: project onto the plane; if the projection is outside
    the triangle, the answer lies on one of the three edges."""
    a, b, c = tri
    n = np.cross(b - a, c - a)
    nn = float(n @ n)
    if nn > 0:
        q = p - ((p - a) @ n) / nn * n
        # barycentric coordinates of q from signed sub-areas
        la = np.cross(c - b, q - b) @ n / nn
        lb = np.cross(a - c, q - c) @ n / nn
        lc = 1.0 - la - lb
        if la >= 0 and lb >= 0 and lc >= 0:
            return q
    best, best_d = None, math.inf
    for u, v in ((a, b), (b, c), (c, a)):
        e = v - u
        ee = float(e @ e)
        s = 0.0 if ee == 0 else min(1.0, max(0.0, float((p - u) @ e) / ee))
        x = u + s * e
        d = float((p - x) @ (p - x))
        if d < best_d:
            best, best_d = x, d
    return best


def closest_point_naive(points, vertices, faces) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Brute-force oracle: every point against every triangle, one pair at a time. Slow; for tests.

    Parameters
    ----------
    points : (n, 3) float
    vertices : (V, 3) float
    faces : (F, 3) int

    Returns
    -------
    distance : (n,) float
    closest : (n, 3) float
    face : (n,) int
        Index into ``faces`` of the (first) closest triangle.
    """
    points = _as_points(points)
    tris = np.asarray(vertices, dtype=np.float64)[np.asarray(faces, dtype=np.int64)]
    dist = np.empty(len(points))
    closest = np.empty((len(points), 3))
    face = np.empty(len(points), dtype=np.int64)
    for i, p in enumerate(points):
        best = math.inf
        for f, tri in enumerate(tris):
            x = _closest_point_on_triangle_reference(p, tri)
            d = float(np.linalg.norm(p - x))
            if d < best:
                best, closest[i], face[i] = d, x, f
        dist[i] = best
    return dist, closest, face


def _surface_moments(tris: np.ndarray, areas: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Area-weighted centroid (3,) and covariance (3, 3) of a triangulated surface, exactly:
    integral of x x^T over a triangle = A/12 (sum_i v_i v_i^T + s s^T), s = v_0 + v_1 + v_2."""
    total = areas.sum()
    s = tris.sum(axis=1)
    mean = (areas[:, None] * s).sum(axis=0) / (3.0 * total)
    second = (np.einsum("f,fij,fik->jk", areas, tris, tris) + np.einsum("f,fj,fk->jk", areas, s, s)) / (12.0 * total)
    return mean, second - np.outer(mean, mean)


def bounding_spheres(tris: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Smallest enclosing sphere of every triangle: the midpoint of the longest edge when the triangle is
    right or obtuse, else the circumcentre. (Tighter than centroid spheres for long, thin scan faces;
    the search bounds in :meth:`Target.closest` grow with the radius.)

    Parameters
    ----------
    tris : (F, 3, 3) float
        Non-degenerate triangles.

    Returns
    -------
    centre : (F, 3) float
        In the triangle's plane.
    radius : (F,) float
        Largest distance from ``centre`` to a vertex (so every vertex is inside, rounding included).
    """
    e = np.stack([tris[:, 2] - tris[:, 1], tris[:, 0] - tris[:, 2], tris[:, 1] - tris[:, 0]], axis=1)  # edge i opposite vertex i
    ll = np.einsum("fij,fij->fi", e, e)
    longest = np.argmax(ll, axis=1)
    f = np.arange(len(tris))
    # the angle opposite the longest edge is >= 90 degrees when its square exceeds the other two's sum
    obtuse = ll[f, longest] >= ll.sum(axis=1) - ll[f, longest]
    mid = 0.5 * (tris[f, (longest + 1) % 3] + tris[f, (longest + 2) % 3])
    a, b = tris[:, 0] - tris[:, 2], tris[:, 1] - tris[:, 2]
    axb = np.cross(a, b)
    with np.errstate(invalid="ignore", divide="ignore"):
        cc = tris[:, 2] + np.cross(_rowdot(a, a)[:, None] * b - _rowdot(b, b)[:, None] * a, axb) / (2.0 * _rowdot(axb, axb))[:, None]
    centre = np.ascontiguousarray(np.where(obtuse[:, None], mid, cc))
    radius = np.linalg.norm(tris - centre[:, None, :], axis=2).max(axis=1)
    return centre, radius


# ------------------------------------------------------------------------ bounding volume hierarchy
# Exact closest points for the registration loop: a tree of axis-aligned boxes over the faces, searched
# per point by a compiled (numba) depth-first walk that prunes every box farther than the best face so
# far. Built once per target with numpy; the walk is plain Python that numba compiles on first use
# (lazily: numba is optional, and without it Target.closest_fast falls back to Target.closest).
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
    child[nleaf - 1:] = -1
    start = np.zeros(N, dtype=np.int64)
    count = np.zeros(N, dtype=np.int64)
    start[nleaf - 1:], count[nleaf - 1:] = bnd[:-1], cnt
    return {"lo": np.ascontiguousarray(np.concatenate([lo for lo, _ in levels[::-1]])),
            "hi": np.ascontiguousarray(np.concatenate([hi for _, hi in levels[::-1]])),
            "child": child, "start": start, "count": count, "order": perm}


def _triangle_point(px, py, pz, f, A, AB, AC):
    """Distance and closest point of face f to point (px, py, pz): :func:`closest_point_on_triangles`
    (Ericson) for one pair, regions in the book's priority. Plain Python that numba compiles."""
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


def _box_d2(lo, hi, nd, px, py, pz):
    """Squared distance from a point to box nd (0 inside)."""
    ex = max(lo[nd, 0] - px, 0.0, px - hi[nd, 0])
    ey = max(lo[nd, 1] - py, 0.0, py - hi[nd, 1])
    ez = max(lo[nd, 2] - pz, 0.0, pz - hi[nd, 2])
    return ex * ex + ey * ey + ez * ez


def _walk_point(px, py, pz, bd, bf, bx, by, bz, reach, cand, lo, hi, child, start, count, order, A, AB, AC,
                tiny, stack, sd2):
    """Depth-first walk of the box tree for one point, nearer child first, from a known face bf at
    distance bd (inf and -1 for none).

    With ``reach < 0`` it finds the closest face (boxes farther than the best distance + ``tiny`` are
    skipped). With ``reach >= 0`` it also lists in ``cand`` every face within ``reach`` (boxes farther
    than reach + tiny skipped), up to ``len(cand)`` of them. Equal distances go to the lowest face index.

    Returns bd, bf, bx, by, bz and the number of faces listed (-1 if ``cand`` overflowed).
    """
    nc = 0
    stack[0] = 0
    sd2[0] = _box_d2(lo, hi, 0, px, py, pz)
    sp = 1
    while sp > 0:
        sp -= 1
        nd = stack[sp]
        lim = (reach if reach >= 0 else bd) + tiny
        if sd2[sp] > lim * lim:
            continue
        if child[nd, 0] >= 0:  # inner node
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
            dd, qx, qy, qz = _triangle_point(px, py, pz, f, A, AB, AC)
            if dd < bd or (dd == bd and f < bf):
                bd, bf, bx, by, bz = dd, f, qx, qy, qz
            if reach >= 0 and nc >= 0 and dd <= reach + tiny:
                if nc < len(cand):
                    cand[nc] = f
                    nc += 1
                else:
                    nc = -1
    return bd, bf, bx, by, bz, nc


def _closest_kernel(P, hint, lo, hi, child, start, count, order, A, AB, AC, tiny, out_d, out_x, out_f):
    """Exact closest face of every point (the hint face, if >= 0, as first bound)."""
    stack = np.empty(_BVH_STACK, np.int64)
    sd2 = np.empty(_BVH_STACK)
    cand = np.empty(0, np.int64)
    for i in range(P.shape[0]):
        px, py, pz = P[i, 0], P[i, 1], P[i, 2]
        bd, bf, bx, by, bz = np.inf, -1, 0.0, 0.0, 0.0
        if hint[i] >= 0:
            bf = hint[i]
            bd, bx, by, bz = _triangle_point(px, py, pz, bf, A, AB, AC)
        bd, bf, bx, by, bz, _ = _walk_point(px, py, pz, bd, bf, bx, by, bz, -1.0, cand, lo, hi, child, start,
                                            count, order, A, AB, AC, tiny, stack, sd2)
        out_d[i], out_f[i] = bd, bf
        out_x[i, 0], out_x[i, 1], out_x[i, 2] = bx, by, bz


def _tracked_kernel(P, prev, P0, reach, cand, ncand, margin, lo, hi, child, start, count, order, A, AB, AC, tiny,
                    out_d, out_x, out_f):
    """Exact closest faces of points that moved since the last call (see :class:`BVHTracker`).

    Point i was last searched at P0[i], where every face within reach[i] of it is listed in
    cand[i, :ncand[i]] (ncand -1: not cached). If its distance u to its previous face ``prev[i]`` plus
    its move |P - P0| is within reach[i], no other face can be nearer (distance to a face is
    1-Lipschitz), so only the listed faces are evaluated; otherwise it is searched again and listed
    anew with reach = distance + ``margin``. Returns the number of points searched again.
    """
    stack = np.empty(_BVH_STACK, np.int64)
    sd2 = np.empty(_BVH_STACK)
    searched = 0
    for i in range(P.shape[0]):
        px, py, pz = P[i, 0], P[i, 1], P[i, 2]
        bd, bf, bx, by, bz = np.inf, -1, 0.0, 0.0, 0.0
        if prev[i] >= 0:
            bf = prev[i]
            bd, bx, by, bz = _triangle_point(px, py, pz, bf, A, AB, AC)
        moved = math.sqrt((px - P0[i, 0]) ** 2 + (py - P0[i, 1]) ** 2 + (pz - P0[i, 2]) ** 2)
        if ncand[i] >= 0 and bd + moved <= reach[i]:
            for k in range(ncand[i]):
                f = cand[i, k]
                dd, qx, qy, qz = _triangle_point(px, py, pz, f, A, AB, AC)
                if dd < bd or (dd == bd and f < bf):
                    bd, bf, bx, by, bz = dd, f, qx, qy, qz
        else:
            searched += 1
            if bf < 0:  # no face to start from: find the distance first, then list around it
                bd, bf, bx, by, bz, _ = _walk_point(px, py, pz, bd, bf, bx, by, bz, -1.0, cand[i], lo, hi, child,
                                                    start, count, order, A, AB, AC, tiny, stack, sd2)
            r = bd + margin  # bd is an upper bound of the true distance: the listing holds the closest face
            bd, bf, bx, by, bz, nc = _walk_point(px, py, pz, bd, bf, bx, by, bz, r, cand[i], lo, hi, child,
                                                 start, count, order, A, AB, AC, tiny, stack, sd2)
            ncand[i] = nc
            reach[i] = r
            P0[i, 0], P0[i, 1], P0[i, 2] = px, py, pz
        out_d[i], out_f[i] = bd, bf
        out_x[i, 0], out_x[i, 1], out_x[i, 2] = bx, by, bz
    return searched


_BVH_KERNELS = None


def _bvh_kernels():
    """(closest, tracked) compiled walks, or None when numba is not installed. Compiled on first use and
    cached on disk by numba; the helpers are compiled first and bound as module globals so the callers
    compile against them (uncompiled, the same names are the plain Python functions)."""
    global _BVH_KERNELS, _triangle_point, _box_d2, _walk_point
    if _BVH_KERNELS is None:
        try:
            import numba
        except ImportError:  # optional: Target.closest_fast then uses the numpy search
            _BVH_KERNELS = False
        else:
            jit = numba.njit(cache=True, nogil=True)
            _triangle_point = jit(_triangle_point)
            _box_d2 = jit(_box_d2)
            _walk_point = jit(_walk_point)
            _BVH_KERNELS = (jit(_closest_kernel), jit(_tracked_kernel))
    return _BVH_KERNELS or None


def principal_frame(points: np.ndarray, weights: np.ndarray | None = None, cov: np.ndarray | None = None):
    """Centroid, principal axes and variances of a point set (or of a given covariance).

    Returns
    -------
    mean : (3,) float
    axes : (3, 3) float
        Columns are the principal directions, largest variance first, right-handed (det = +1).
    variances : (3,) float
        Descending.
    """
    if cov is None:
        w = np.full(len(points), 1.0 / len(points)) if weights is None else weights / weights.sum()
        mean = w @ points
        x = points - mean
        cov = (x * w[:, None]).T @ x
    else:
        mean = points
    val, vec = np.linalg.eigh(cov)
    val, vec = val[::-1], vec[:, ::-1]
    # fix each axis's sign by its largest component so the frame is a function of the data alone
    big = np.argmax(np.abs(vec), axis=0)
    vec = vec * np.sign(vec[big, np.arange(3)])
    if np.linalg.det(vec) < 0:
        vec[:, 2] *= -1
    return mean, vec, np.maximum(val, 0.0)



def _check_hint(hint, n: int, n_faces: int) -> np.ndarray:
    """A closest-face hint as (n,) int64, or a ValueError naming the expected shape and range."""
    h = np.asarray(hint)
    if h.shape != (n,) or h.dtype.kind not in "iu" or (n and (h.min() < 0 or h.max() >= n_faces)):
        raise ValueError(f"hint must be ({n},) face indices in 0..{n_faces - 1}")
    return h.astype(np.int64)


def _check_margin(margin: float, given) -> float:
    if not (math.isfinite(margin) and margin >= 0):
        raise ValueError(f"margin must be a non-negative number of mm, got {given!r}")
    return margin

class Target:
    """A target triangle mesh prepared for exact, repeated point-to-surface queries.

    Build it once per target and reuse it for every rest shape; it pickles with its search trees.

    Parameters
    ----------
    vertices : (V, 3) float
        mm.
    faces : (F, 3) int
    name : str
        Shown in messages and tables.
    k : int
        Triangle candidates per point and size class in the first pass of the k-nearest-centre search
        (used for points far from the surface).

    Attributes
    ----------
    vertices : (V, 3) float
    faces : (F, 3) int
        Faces kept (triangles of zero area are dropped: they carry no surface of their own).
    n_dropped : int
        Degenerate faces dropped.
    normals : (F, 3) float
        Unit face normals (right-hand rule on the face's vertex order).
    areas : (F,) float
    vertex_normals : (V, 3) float
        Area-weighted, unit (zero for unreferenced vertices).
    centroid : (3,) float
        Area-weighted centroid of the surface.
    axes : (3, 3) float
        Principal axes of the surface (columns, largest spread first; the last is about the mean normal
        for a patch).
    variances : (3,) float
        Area-weighted variances along ``axes``, mm^2.
    """

    def __init__(self, vertices, faces, name: str = "target", k: int = 8):
        vertices = np.asarray(vertices, dtype=np.float64)
        faces = np.asarray(faces)
        if vertices.ndim != 2 or vertices.shape[1] != 3:
            raise ValueError(f"target {name!r}: vertices must be (V, 3), got shape {vertices.shape}")
        if faces.ndim != 2 or faces.shape[1] != 3:
            raise ValueError(f"target {name!r}: faces must be (F, 3) triangles, got shape {faces.shape}")
        if len(vertices) == 0 or len(faces) == 0:
            raise ValueError(f"target {name!r} is empty ({len(vertices)} vertices, {len(faces)} faces)")
        if faces.dtype.kind not in "iu":
            raise ValueError(f"target {name!r}: faces must hold integer vertex indices, got dtype {faces.dtype}")
        faces = faces.astype(np.int64)
        if faces.min() < 0 or faces.max() >= len(vertices):
            raise ValueError(f"target {name!r}: faces index vertices outside 0..{len(vertices) - 1}")
        bad = ~np.isfinite(vertices).all(axis=1)
        if bad.any():
            raise ValueError(f"target {name!r}: vertex {int(np.flatnonzero(bad)[0])} has non-finite coordinates")
        if int(k) < 1:
            raise ValueError(f"k must be >= 1, got {k!r}")
        tris = vertices[faces]
        cross = np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0])
        areas = 0.5 * np.linalg.norm(cross, axis=1)
        diag = float(np.linalg.norm(np.ptp(vertices[faces.ravel()], axis=0)))
        keep = areas > _DEGENERATE_AREA * diag * diag
        if not keep.any():
            raise ValueError(f"target {name!r}: every face has zero area")
        self.name = str(name)
        self.k = int(k)
        self.vertices = vertices
        self.faces = faces[keep]
        self.n_dropped = int((~keep).sum())
        tris, cross, areas = tris[keep], cross[keep], areas[keep]
        self.areas = areas
        self.normals = cross / (2.0 * areas[:, None])
        self._a = np.ascontiguousarray(tris[:, 0])
        self._ab = np.ascontiguousarray(tris[:, 1] - tris[:, 0])
        self._ac = np.ascontiguousarray(tris[:, 2] - tris[:, 0])
        centroids, radius = bounding_spheres(tris)
        # size classes by powers of two of the median radius: a few huge faces (flat caps, fans) must not
        # loosen the bound for all the small ones
        r_med = float(np.median(radius))
        cls = np.maximum(0, np.ceil(np.log2(np.maximum(radius, 1e-300) / r_med) - 1.0)).astype(np.int64)
        self._centroids = centroids
        self._radius = radius
        self._tiny = 1e-12 * diag + 1e-300
        self._mean_area = float(areas.mean())
        self._classes = []
        for c in np.unique(cls):
            ids = np.flatnonzero(cls == c)
            self._classes.append((ids, cKDTree(centroids[ids]), float(radius[ids].max())))
        vn = np.zeros_like(vertices)
        np.add.at(vn, self.faces.ravel(), np.repeat(cross, 3, axis=0))  # |cross| = 2 area: area weights
        used = np.unique(self.faces)
        self._used = used
        vn_used = vn[used]
        vn_used /= np.maximum(np.linalg.norm(vn_used, axis=1, keepdims=True), 1e-300)
        self.vertex_normals = np.zeros_like(vertices)
        self.vertex_normals[used] = vn_used
        self._vertex_tree = cKDTree(vertices[used])
        # a thinned vertex set for coarse registration: one vertex per voxel, about 2000 in all;
        # far-away candidate poses query a small tree much faster
        pts = vertices[used]
        ext = np.ptp(pts, axis=0)
        h = max(float(np.prod(np.maximum(ext, 1e-9 * ext.max())) / 2000.0) ** (1.0 / 3.0), 1e-12)
        if len(used) > 2000:
            key = np.floor((pts - pts.min(axis=0)) / h).astype(np.int64)
            _, first = np.unique(key, axis=0, return_index=True)
            coarse = used[np.sort(first)]
        else:
            coarse = used
        self._coarse = coarse
        self._coarse_tree = cKDTree(vertices[coarse])
        self._bvh = build_bvh(tris, centroids)  # for closest_fast; plain arrays, so it pickles
        # a face of every vertex (the lowest index): nearest-vertex correspondences become face hints
        vf = np.full(len(vertices), len(self.faces), dtype=np.int64)
        np.minimum.at(vf, self.faces.ravel(), np.repeat(np.arange(len(self.faces)), 3))
        self._vertex_face = vf
        mean, cov = _surface_moments(tris, areas)
        self.centroid, self.axes, self.variances = principal_frame(mean, cov=cov)

    def __setstate__(self, state):
        # a Target pickled before the box tree and the vertex faces existed gets them here
        self.__dict__.update(state)
        if "_vertex_face" not in state:
            vf = np.full(len(self.vertices), len(self.faces), dtype=np.int64)
            np.minimum.at(vf, self.faces.ravel(), np.repeat(np.arange(len(self.faces)), 3))
            self._vertex_face = vf
        if "_bvh" not in state:
            tris = self._a[:, None, :] + np.stack([np.zeros_like(self._a), self._ab, self._ac], axis=1)
            self._bvh = build_bvh(tris, self._centroids)

    # ----------------------------------------------------------------------------------------- info
    @property
    def n_faces(self) -> int:
        return len(self.faces)

    @property
    def area(self) -> float:
        """Surface area, mm^2."""
        return float(self.areas.sum())

    @property
    def bounds(self) -> np.ndarray:
        """(2, 3) float: min and max corner of the referenced vertices."""
        v = self.vertices[self._used]
        return np.stack([v.min(axis=0), v.max(axis=0)])

    def __repr__(self) -> str:
        ext = np.ptp(self.bounds, axis=0)
        return (f"Target({self.name!r}, {self.n_faces} faces, area {self.area:.0f} mm^2, "
                f"extent {ext[0]:.1f} x {ext[1]:.1f} x {ext[2]:.1f} mm)")

    # -------------------------------------------------------------------------------------- queries
    def closest(self, points, hint=None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Exact closest point on the target surface of every point.

        Parameters
        ----------
        points : (n, 3) float
        hint : (n,) int, optional
            A face per point believed to be near its closest one (e.g. the closest faces of the previous
            ICP iteration). It only tightens the search; the answer is exact whatever the hint.

        Returns
        -------
        distance : (n,) float
        closest : (n, 3) float
        face : (n,) int
            Index into :attr:`faces`.
        """
        points = _as_points(points)
        n = len(points)
        # 1. an upper bound u on every point's distance: its distance to some face (the hint, or else the
        #    face of the nearest centroid of each size class)
        if hint is not None:
            hint = _check_hint(hint, n, self.n_faces)
        u, xu, fu = self._upper_bound(points, hint)
        dist, closest, face = u.copy(), xu.copy(), fu.copy()
        # at most this many faces have bounding spheres meeting the ball of radius u (surface flat in the
        # ball's equator); points far from the surface compared with its faces would make huge ball
        # queries: they take the k-nearest-centroid search instead
        r_top = self._classes[-1][2]
        est = math.pi * (u + r_top) ** 2 / self._mean_area + 1.0
        far = est > _FAR_FACES
        if far.any():
            i = np.flatnonzero(far)
            dist[i], closest[i], face[i] = self._closest_knn(points[i], u[i], xu[i], fu[i])
        near = np.flatnonzero(~far)
        if len(near):
            # chunks of points keep the (point, face) pair arrays to a bounded size
            chunk_id = (np.cumsum(est[near]) // _PAIR_BUDGET).astype(np.int64)
            for chunk in np.split(near, np.flatnonzero(np.diff(chunk_id)) + 1):
                dist[chunk], closest[chunk], face[chunk] = self._closest_ball(points[chunk], u[chunk], xu[chunk], fu[chunk])
        return dist, closest, face

    def _upper_bound(self, p, hint=None):
        """Distance u (m,), point xu (m, 3) and face fu (m,) of one face per point: the hint, or else the
        best of the nearest-centroid faces of the size classes."""
        if hint is not None:
            cand = [np.asarray(hint, dtype=np.int64)]
        else:  # a hint is usually within a face or two of the answer: no need for a tighter start
            cand = [ids[tree.query(p, k=1)[1]] for ids, tree, _ in self._classes]
        m = len(p)
        row0 = np.tile(np.arange(m), len(cand))
        f0 = np.concatenate(cand)
        x0 = closest_point_on_triangles(p[row0], self._a[f0], self._ab[f0], self._ac[f0])
        d0 = np.linalg.norm(p[row0] - x0, axis=1)
        first = np.argmin(d0.reshape(len(cand), m), axis=0) * m + np.arange(m)
        return d0[first], x0[first], f0[first]

    def _ball_pairs(self, p, reach):
        """(row, face) pairs of every face whose enclosing disk (centre, radius r_f, in the face's plane)
        comes within ``reach`` (m,) of point ``p[row]``: a ball query per size class with the class's
        largest radius, then the exact point-to-disk distance |p - disk|^2 = h^2 + max(0, s - r_f)^2
        (h off the plane, s in it) prunes before the triangle kernel. Point-to-disk distance is a lower
        bound of the point-to-face distance and 1-Lipschitz in p."""
        m = len(p)
        rows, faces = [], []
        slack = reach * 1e-12 + self._tiny  # rounding in the bound must never drop the true closest face
        for ids, tree, r_max in self._classes:
            lists = tree.query_ball_point(p, reach + r_max + slack, return_sorted=False)
            cnt = np.fromiter(map(len, lists), np.int64, m)
            if not cnt.any():
                continue
            f = ids[np.fromiter(itertools.chain.from_iterable(lists), np.int64, int(cnt.sum()))]
            r = np.repeat(np.arange(m), cnt)
            v = p[r] - self._centroids[f]
            h = _rowdot(v, self.normals[f])
            s = np.sqrt(np.maximum(_rowdot(v, v) - h * h, 0.0))
            gap = np.maximum(s - self._radius[f], 0.0)
            ok = h * h + gap * gap <= (reach[r] + slack[r]) ** 2
            rows.append(r[ok]), faces.append(f[ok])
        if not rows:
            return np.zeros(0, np.int64), np.zeros(0, np.int64)
        return np.concatenate(rows), np.concatenate(faces)

    def _best(self, p, row, face, u, xu, fu):
        """Per point the nearest of its known face fu (distance u, point xu) and the faces ``face`` of
        pairs ``row``; equal distances go to the lowest face index (the naive oracle's first-found), so
        the answer does not depend on search order."""
        x = closest_point_on_triangles(p[row], self._a[face], self._ab[face], self._ac[face])
        dd = np.concatenate([u, np.linalg.norm(p[row] - x, axis=1)])
        row = np.concatenate([np.arange(len(p)), row])
        face, x = np.concatenate([fu, face]), np.concatenate([xu, x])
        order = np.lexsort((face, dd, row))
        rs = row[order]
        pick = order[np.flatnonzero(np.r_[True, rs[1:] != rs[:-1]])]
        return dd[pick], x[pick], face[pick]

    def _closest_ball(self, p, u, xu, fu):
        """Exact search for points near the surface, given a face fu per point at distance u."""
        row, face = self._ball_pairs(p, u)
        return self._best(p, row, face, u, xu, fu)

    def tracker(self, margin: float | None = None) -> "ClosestTracker":
        """A :class:`ClosestTracker`: exact closest points of a point set that moves a little between
        queries (ICP), reusing its candidate faces."""
        return ClosestTracker(self, margin)

    def _closest_knn(self, p, d_best, x_best, f_best):
        """Exact search for points far from the surface (and the former general path): the k nearest
        centroids of every size class; a face left out is at least (k-th centroid distance - largest
        radius of its class) away, and points whose best distance beats that bound are done. The rest
        look again with 8x, then 32x... as many neighbours, evaluating only faces not seen before that
        are close enough to matter. Starts from a known face per point (distance d_best)."""
        n = len(p)
        points = p
        dist, closest, face = d_best.copy(), x_best.copy(), f_best.copy()
        todo = np.arange(n)
        k_prev, k = 0, self.k
        while len(todo):
            p = points[todo]
            m = len(todo)
            d_best, x_best, f_best = dist[todo], closest[todo], face[todo]
            proven = np.ones(m, dtype=bool)
            reach = d_best.copy()  # fixed during a pass: the result must not depend on class order
            for ids, tree, r_max in self._classes:
                kk = min(k, len(ids))
                if kk <= k_prev:
                    continue  # this class was searched completely already
                upper = float(reach.max()) + r_max
                cd, ci = tree.query(p, k=kk, distance_upper_bound=upper)
                if kk == 1:
                    cd, ci = cd[:, None], ci[:, None]
                use = cd <= (reach + r_max)[:, None]
                use[:, :k_prev] = False
                row, col = np.nonzero(use)
                if len(row):
                    f = ids[ci[row, col]]
                    x = closest_point_on_triangles(p[row], self._a[f], self._ab[f], self._ac[f])
                    dd = np.linalg.norm(p[row] - x, axis=1)
                    order = np.lexsort((f, dd, row))  # by row, then distance, then face
                    rs = row[order]
                    pick = order[np.flatnonzero(np.r_[True, rs[1:] != rs[:-1]])]
                    r_ = row[pick]
                    better = (dd[pick] < d_best[r_]) | ((dd[pick] == d_best[r_]) & (f[pick] < f_best[r_]))
                    r_, pick = r_[better], pick[better]
                    d_best[r_], x_best[r_], f_best[r_] = dd[pick], x[pick], f[pick]
                if kk < len(ids):
                    proven &= d_best <= cd[:, -1] - r_max
            dist[todo], closest[todo], face[todo] = d_best, x_best, f_best
            todo = todo[~proven]
            k_prev, k = k, k * (8 if k_prev == 0 else 4)
        return dist, closest, face

    def closest_fast(self, points, hint=None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Same answers as :meth:`closest` (exact closest points, ties to the lowest face index), from a
        compiled walk of a box tree over the faces: a few microseconds per point near the surface, so the
        registration loop can afford an exact query per iteration. Without numba it is :meth:`closest`.

        Parameters
        ----------
        points : (n, 3) float
        hint : (n,) int, optional
            A face per point believed near its closest one; it only tightens the first bound.

        Returns
        -------
        distance : (n,) float
        closest : (n, 3) float
        face : (n,) int
        """
        kernels = _bvh_kernels()
        if kernels is None:
            return self.closest(points, hint=hint)
        return self._walk(kernels[0], points, hint)

    def _bvh_arrays(self) -> tuple:
        """The box tree's arrays in kernel order."""
        b = self._bvh
        return b["lo"], b["hi"], b["child"], b["start"], b["count"], b["order"]

    def _walk(self, kernel, points, hint=None):
        """:meth:`closest_fast` with a given walk (the compiled one, or the plain Python one in tests)."""
        p = _as_points(points)
        n = len(p)
        if hint is None:
            hint = np.full(n, -1, dtype=np.int64)
        else:
            hint = _check_hint(hint, n, self.n_faces)
        d = np.empty(n)
        x = np.empty((n, 3))
        f = np.empty(n, dtype=np.int64)
        kernel(p, hint, *self._bvh_arrays(), self._a, self._ab, self._ac, self._tiny, d, x, f)
        return d, x, f

    def fast_tracker(self, margin: float | None = None):
        """A tracker for ICP-like loops: a :class:`BVHTracker` when numba is there, else a
        :class:`ClosestTracker` (same answers, same ``closest(points, hint=None)``)."""
        if _bvh_kernels() is None:
            return ClosestTracker(self, margin)
        return BVHTracker(self, margin)

    def distance(self, points) -> np.ndarray:
        """(n,) float: exact distance of every point to the target surface, mm."""
        return self.closest(points)[0]

    def nearest_vertex(self, points) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Nearest target vertex and its normal: the cheap correspondence of coarse registration.

        Returns
        -------
        distance : (n,) float
        position : (n, 3) float
        normal : (n, 3) float
        """
        d, i = self._vertex_tree.query(points)
        v = self._used[i]
        return d, self.vertices[v], self.vertex_normals[v]

    def nearest_vertex_face(self, points) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`nearest_vertex` plus a face of that vertex, (n,) int (a hint for :meth:`closest_fast`)."""
        d, i = self._vertex_tree.query(points)
        v = self._used[i]
        return d, self.vertices[v], self.vertex_normals[v], self._vertex_face[v]

    def nearest_coarse_vertex(self, points) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Like :meth:`nearest_vertex` on a thinned set of about 2000 vertices (coarse registration)."""
        d, i = self._coarse_tree.query(points)
        v = self._coarse[i]
        return d, self.vertices[v], self.vertex_normals[v]

    @classmethod
    def from_trimesh(cls, mesh, name: str | None = None, **kw) -> "Target":
        """Build from a :class:`trimesh.Trimesh`."""
        return cls(np.asarray(mesh.vertices), np.asarray(mesh.faces),
                   name=name if name is not None else (mesh.metadata.get("name") or "target"), **kw)

    def to_trimesh(self):
        """The kept faces as a :class:`trimesh.Trimesh` (trimesh imported lazily)."""
        import trimesh

        return trimesh.Trimesh(self.vertices, self.faces, process=False)


class ClosestTracker:
    """Exact closest points of a point set that moves a little between queries (ICP iterations).

    The first query finds, per point, every face whose enclosing disk comes within ``u0 + margin`` of it
    (u0 the distance found). A later query at a point moved by δ, whose distance to its previous closest
    face is u, can only have its closest face among those when u + δ <= u0 + margin (the point-to-disk
    bound is 1-Lipschitz); those points only evaluate their kept faces, the others are searched again.
    The answers are exactly those of :meth:`Target.closest`.

    Parameters
    ----------
    target : Target
    margin : float, optional
        mm; default a fifth of the median face radius.
    """

    def __init__(self, target: Target, margin: float | None = None):
        self.target = target
        self.margin = _check_margin(0.2 * float(np.median(target._radius)) if margin is None else float(margin), margin)
        self._p0 = None
        self.n_searched = 0  # points searched afresh, for tests and tuning

    def closest(self, points, hint=None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Same as :meth:`Target.closest`; ``points`` must keep their number and order between calls.
        ``hint`` (n,) int is used by the first call only (later calls start from the faces found last).

        Returns
        -------
        distance : (n,) float
        closest : (n, 3) float
        face : (n,) int
        """
        T = self.target
        p = _as_points(points)
        n = len(p)
        if self._p0 is None or len(self._p0) != n:
            if hint is not None:
                hint = _check_hint(hint, n, T.n_faces)
            u, xu, f_prev = T._upper_bound(p, hint)
            self._p0 = p.copy()
            self._reach = np.full(n, -np.inf)  # nothing cached yet: every point is searched below
            self._row, self._fc = np.zeros(0, np.int64), np.zeros(0, np.int64)
        else:
            f_prev = self._face
            xu = closest_point_on_triangles(p, T._a[f_prev], T._ab[f_prev], T._ac[f_prev])
            u = np.linalg.norm(p - xu, axis=1)
        delta = np.linalg.norm(p - self._p0, axis=1)
        stale = np.flatnonzero(u + delta > self._reach)
        est = math.pi * (u[stale] + T._classes[-1][2] + self.margin) ** 2 / T._mean_area + 1.0
        far = stale[est > _FAR_FACES]
        stale = stale[est <= _FAR_FACES]
        if len(stale):
            self.n_searched += len(stale)
            row, face = T._ball_pairs(p[stale], u[stale] + self.margin)
            keep = self._reach[self._row] > -np.inf
            keep[keep] = ~np.isin(self._row[keep], stale)
            self._row = np.concatenate([self._row[keep], stale[row]])
            self._fc = np.concatenate([self._fc[keep], face])
            self._p0[stale] = p[stale]
            self._reach[stale] = u[stale] + self.margin
        d, x, f = T._best(p, self._row, self._fc, u, xu, f_prev)
        if len(far):  # far from the surface: the k-nearest-centroid search, nothing cached
            self.n_searched += len(far)
            d[far], x[far], f[far] = T._closest_knn(p[far], u[far], xu[far], f_prev[far])
            self._reach[far] = -np.inf
        self._face = f
        return d, x, f


class BVHTracker:
    """Exact closest points of a point set that moves a little between queries, compiled.

    Like :class:`ClosestTracker` (same answers as :meth:`Target.closest`), but each point keeps a list
    of the faces within ``distance + margin`` of where it was last searched, found by a walk of the
    target's box tree; while its move plus its distance to its previous closest face stays within that
    reach, only the listed faces are evaluated (distance to a face is 1-Lipschitz). Needs numba (see
    :meth:`Target.fast_tracker`).

    Parameters
    ----------
    target : Target
    margin : float, optional
        mm; default half the median face radius (listing is cheap here; a search is not).
    capacity : int
        Faces listed per point at most; a point with more is searched afresh every time.
    """

    def __init__(self, target: Target, margin: float | None = None, capacity: int = 256):
        kernels = _bvh_kernels()
        if kernels is None:
            raise ValueError("BVHTracker needs numba; use Target.fast_tracker() to fall back to ClosestTracker")
        self._kernel = kernels[1]
        self.target = target
        self.margin = _check_margin(0.5 * float(np.median(target._radius)) if margin is None else float(margin), margin)
        if int(capacity) < 1:
            raise ValueError(f"capacity must be >= 1, got {capacity!r}")
        self.capacity = int(capacity)
        self._n = None
        self.n_searched = 0  # points searched afresh, for tests and tuning

    def closest(self, points, hint=None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Same as :meth:`Target.closest`; ``points`` must keep their number and order between calls.
        ``hint`` (n,) int is used by the first call only (later calls start from the faces found last).

        Returns
        -------
        distance : (n,) float
        closest : (n, 3) float
        face : (n,) int
        """
        T = self.target
        p = _as_points(points)
        n = len(p)
        if self._n != n:
            if hint is None:
                prev = np.full(n, -1, dtype=np.int64)
            else:
                prev = _check_hint(hint, n, T.n_faces)
            self._n, self._face = n, prev
            self._p0 = np.zeros((n, 3))
            self._reach = np.full(n, -1.0)
            self._cand = np.zeros((n, self.capacity), dtype=np.int64)
            self._ncand = np.full(n, -1, dtype=np.int64)  # nothing cached: every point is searched
        d = np.empty(n)
        x = np.empty((n, 3))
        f = np.empty(n, dtype=np.int64)
        self.n_searched += int(self._kernel(p, self._face, self._p0, self._reach, self._cand, self._ncand, self.margin,
                                            *T._bvh_arrays(), T._a, T._ab, T._ac, T._tiny, d, x, f))
        self._face = f
        return d, x, f


def point_to_surface_distance(points, target: Target) -> np.ndarray:
    """(n,) float: exact distance from each point to ``target`` (no registration), mm."""
    return target.distance(points)


def mean_squared_deviation(distance) -> float:
    """The paper's "Deviation" term, (1/Q) sum_q d_q^2, mm^2."""
    d = np.asarray(distance, dtype=np.float64)
    return float(np.mean(d * d))


def normalized_deviation(distance, mean_ribbon_length: float) -> np.ndarray:
    """δ/L̄ for colormaps.

    Parameters
    ----------
    distance : (Q,) float
        Per-node deviation δ, mm.
    mean_ribbon_length : float
        L̄, the mean length of all ribbons, mm (``solver.ribbons.mean_ribbon_length``).

    Returns
    -------
    (Q,) float
    """
    L = float(mean_ribbon_length)
    if not math.isfinite(L) or L <= 0:
        raise ValueError(f"mean ribbon length must be a positive number of mm, got {mean_ribbon_length!r}")
    return np.asarray(distance, dtype=np.float64) / L


@dataclass(frozen=True)
class Deviation:
    """Per-node deviation of a simulated surface from a target after rigid registration.

    Attributes
    ----------
    distance : (Q,) float
        d_q, mm: exact distance from each registered node to the target surface.
    closest : (Q, 3) float
        Closest target point of each node (target frame), mm.
    face : (Q,) int
        Target face of each closest point.
    points : (Q, 3) float
        The nodes after registration (target frame), mm.
    rotation : (3, 3) float
    translation : (3,) float
        ``points = nodes @ rotation.T + translation``.
    mean_squared : float
        (1/Q) sum d_q^2, mm^2 (the fitness's Deviation term).
    hausdorff : float
        max_q d_q, mm (the one-sided Hausdorff distance, simulated → target).
    rms : float
        sqrt(mean_squared), mm.
    mean_ribbon_length : float or None
        L̄ if given, mm.
    registration : object or None
        The :class:`solver.registration.Registration`, when one was run.
    """

    distance: np.ndarray
    closest: np.ndarray
    face: np.ndarray
    points: np.ndarray
    rotation: np.ndarray
    translation: np.ndarray
    mean_squared: float
    hausdorff: float
    rms: float
    mean_ribbon_length: float | None = None
    registration: object = None

    @property
    def normalized(self) -> np.ndarray:
        """(Q,) float: δ/L̄ (needs ``mean_ribbon_length``)."""
        if self.mean_ribbon_length is None:
            raise ValueError("no mean ribbon length given: pass mean_ribbon_length to get δ/L̄")
        return normalized_deviation(self.distance, self.mean_ribbon_length)


def deviation(points, target: Target, *, register: bool = True, mean_ribbon_length: float | None = None,
              **register_options) -> Deviation:
    """Register ``points`` rigidly to ``target`` and measure the per-node distance.

    Parameters
    ----------
    points : (Q, 3) float
        Nodes of the smoothed simulated surface, mm.
    target : Target
    register : bool
        False measures the nodes where they are.
    mean_ribbon_length : float, optional
        L̄, kept for :attr:`Deviation.normalized`.
    **register_options
        Passed to :func:`solver.registration.register` (``initial``, ``global_search``, ...).

    Returns
    -------
    Deviation
    """
    points = _as_points(points, "simulated nodes")
    if mean_ribbon_length is not None:
        normalized_deviation(0.0, mean_ribbon_length)  # validate early, before any work
    if register:
        from .registration import register as _register  # registration builds on this module

        reg = _register(points, target, **register_options)
        R, t, y = reg.rotation, reg.translation, reg.points
        d, c, f = reg.distance, reg.closest, reg.face
    else:
        if register_options:
            raise ValueError(f"registration options given with register=False: {sorted(register_options)}")
        reg, R, t, y = None, np.eye(3), np.zeros(3), points
        d, c, f = target.closest(points)
    ms = mean_squared_deviation(d)
    return Deviation(distance=d, closest=c, face=f, points=y, rotation=R, translation=t, mean_squared=ms,
                     hausdorff=float(d.max()), rms=math.sqrt(ms), mean_ribbon_length=mean_ribbon_length,
                     registration=reg)


def shape_deviation(shape, target: Target, *, mean_ribbon_length: float | None = None,
                    **options) -> Deviation:
    """Deviation of a rest shape's smoothed surface (snag tops and walls removed) from ``target``.

    Parameters
    ----------
    shape : RestShape
        Anything with ``nodes``, ``triangles`` and ``triangle_kind`` (see :func:`solver.smooth.smoothed_surface`).
    target : Target
    mean_ribbon_length : float, optional
        L̄ for δ/L̄; when omitted and ``solver.ribbons.mean_ribbon_length`` exists it is computed from
        ``shape.weave``, ``shape.theta`` and ``shape.material``.
    **options
        Passed to :func:`deviation`.

    Returns
    -------
    Deviation
        One entry per node of the smoothed surface, in :attr:`SmoothedSurface.nodes` order.
    """
    from .smooth import smoothed_surface

    surface = smoothed_surface(shape)
    if mean_ribbon_length is None and all(hasattr(shape, a) for a in ("weave", "theta", "material")):
        try:
            from .ribbons import mean_ribbon_length as _mrl
        except ImportError:  # the ribbons module is optional for this measure
            _mrl = None
        if _mrl is not None:
            mean_ribbon_length = float(_mrl(shape.weave, shape.theta, shape.material))
    return deviation(surface.nodes, target, mean_ribbon_length=mean_ribbon_length, **options)
