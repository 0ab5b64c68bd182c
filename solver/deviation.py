"""deviation.py
---------------
Distance from a simulated surface to a target surface (paper eq. (4), ``docs/model.md`` "Measures").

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
  exact answers from a compiled walk of a box tree over the faces (:func:`build_bvh`, built once per
  target); registration uses them. The tracker keeps each point's frontier of the tree and, while the
  point moves, examines only the nodes that bounds do not rule out. On the numpy backend they are the
  numpy search above, which stays the oracle of the compiled one.
* :meth:`Target.nearest_vertex` (and its face and coarse variants, the correspondences of the coarse
  registration stages) answers from grids over the vertices (:func:`build_point_grid`, built once per
  target) searched by compiled loops (:func:`nearest_point`): exactly the k-d tree's answers, several
  times faster. On the numpy backend the k-d trees answer.

The compiled kernels are the C extension ``solver._cgeometry`` (``solver/_cgeometry.c``, built by ``pip
install``), each a line-by-line translation of a plain Python function here (``_closest_kernel``,
``_tracked_kernel``, ``_grid_kernel``, ``_grid_list_kernel``) that stays the readable reference and gives
the same bits. Which runs is a ``backend=`` argument ("auto", "c" or "numpy"; :func:`geometry_backend`),
given to :class:`Target` (and overridable per query); "auto" is C where the extension was built, unless
``SNAGSTUDIO_BACKEND=numpy`` (:mod:`solver.backend`).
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

from . import backend as _backend

__all__ = [
    "Target", "ClosestTracker", "BVHTracker", "build_bvh", "bounding_spheres", "Deviation", "closest_point_on_triangles",
    "closest_point_naive", "point_to_surface_distance",
    "deviation", "shape_deviation", "normalized_deviation", "mean_squared_deviation",
    "build_point_grid", "nearest_point", "geometry_backend",
]

# a triangle whose area is below this fraction of (bounding-box diagonal)^2 carries no surface of its own
_DEGENERATE_AREA = 1e-14
# points whose search ball could hold more faces than this use the k-nearest-centroid search
_FAR_FACES = 4000
# (point, face) pairs evaluated at once by the ball search
_PAIR_BUDGET = 1_000_000


def geometry_backend(backend: str | None = "auto") -> str:
    """``"c"`` or ``"numpy"``: which kernels a ``backend=`` argument of this module and of
    :mod:`solver.registration` selects.

    ``"auto"`` (or None) follows :func:`solver.backend.default` (``SNAGSTUDIO_BACKEND``), and is
    ``"numpy"`` where the extension ``solver._cgeometry`` was not built; ``"c"`` without it is a
    ValueError.
    """
    if backend is None or backend == "auto":
        if _backend.default() == "numpy":
            return "numpy"
        return "c" if _backend.extension("_cgeometry") is not None else "numpy"
    if backend == "numpy":
        return "numpy"
    if backend == "c":
        if _backend.extension("_cgeometry") is None:
            raise ValueError("backend='c' asked for, but the C extension solver._cgeometry was not built "
                             "(pip install -e . builds it; it needs a C compiler)")
        return "c"
    raise ValueError(f"backend must be one of {_backend.CHOICES}, got {backend!r}")


def _cgeometry():
    """The extension module (only called once :func:`geometry_backend` said "c")."""
    return _backend.extension("_cgeometry")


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
    child[nleaf - 1:] = -1
    start = np.zeros(N, dtype=np.int64)
    count = np.zeros(N, dtype=np.int64)
    start[nleaf - 1:], count[nleaf - 1:] = bnd[:-1], cnt
    return {"lo": np.ascontiguousarray(np.concatenate([lo for lo, _ in levels[::-1]])),
            "hi": np.ascontiguousarray(np.concatenate([hi for _, hi in levels[::-1]])),
            "child": child, "start": start, "count": count, "order": perm}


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


def _box_d2(lo, hi, nd, px, py, pz):
    """Squared distance from a point to box nd (0 inside)."""
    ex = max(lo[nd, 0] - px, 0.0, px - hi[nd, 0])
    ey = max(lo[nd, 1] - py, 0.0, py - hi[nd, 1])
    ez = max(lo[nd, 2] - pz, 0.0, pz - hi[nd, 2])
    return ex * ex + ey * ey + ez * ez


def _disk_thickness(A: np.ndarray, AB: np.ndarray, AC: np.ndarray, centre: np.ndarray,
                    normal: np.ndarray) -> np.ndarray:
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


def _walk_point(px, py, pz, bd, bf, bx, by, bz, boxes, bkey, lo, hi, child, start, count, order, A, AB, AC, C, N, R,
                H, prune, tiny, stack, sd2):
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


def _closest_kernel(P, hint, lo, hi, child, start, count, order, A, AB, AC, C, N, R, H, prune, tiny, out_d,
                    out_x, out_f):
    """Exact closest face of every point (the hint face, if >= 0, as first bound); ``prune``: see
    :func:`_walk_point`."""
    stack = np.empty(_BVH_STACK, np.int64)
    sd2 = np.empty(_BVH_STACK)
    ids = np.empty(0, np.int64)
    keys = np.empty(0)
    for i in range(P.shape[0]):
        px, py, pz = P[i, 0], P[i, 1], P[i, 2]
        bd, bf, bx, by, bz = np.inf, -1, 0.0, 0.0, 0.0
        if hint[i] >= 0:
            bf = hint[i]
            bd, bx, by, bz = _triangle_point(px, py, pz, bf, A, AB, AC)
        bd, bf, bx, by, bz, _ = _walk_point(px, py, pz, bd, bf, bx, by, bz, ids, keys, lo, hi, child, start, count,
                                            order, A, AB, AC, C, N, R, H, prune, tiny, stack, sd2)
        out_d[i], out_f[i] = bd, bf
        out_x[i, 0], out_x[i, 1], out_x[i, 2] = bx, by, bz


def _tracked_kernel(P, prev, P0, boxes, bkey, nbox, margin, lo, hi, child, start, count, order, A, AB, AC, C, N, R,
                    H, prune, tiny, out_d, out_x, out_f):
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
        bd, bf, bx, by, bz = np.inf, -1, 0.0, 0.0, 0.0
        if prev[i] >= 0:
            bf = prev[i]
            bd, bx, by, bz = _triangle_point(px, py, pz, bf, A, AB, AC)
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
            bd, bf, bx, by, bz, nbox[i] = _walk_point(px, py, pz, bd, bf, bx, by, bz, boxes[i], bkey[i], lo, hi, child,
                                                      start, count, order, A, AB, AC, C, N, R, H, prune, tiny, stack,
                                                      sd2)
            P0[i, 0], P0[i, 1], P0[i, 2] = px, py, pz
        out_d[i], out_f[i] = bd, bf
        out_x[i, 0], out_x[i, 1], out_x[i, 2] = bx, by, bz
    return searched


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


def _grid_cell_size(pts: np.ndarray, lo: np.ndarray, ext: np.ndarray, axes: np.ndarray, occupancy: float,
                    cap: int) -> float:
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


def build_point_grid(points, ids=None, occupancy: float = _GRID_OCCUPANCY, lists: bool | None = None,
                     backend: str | None = "auto") -> dict:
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
    pts = _as_points(points)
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
    grid = {"geo": np.stack([lo, hi, np.array([h, inv_h, tiny])]),
            "shape": np.stack([dims, axes]),
            "start": start,
            "points": np.ascontiguousarray(pts[order]),
            "ids": ids[order]}
    compiled = geometry_backend(backend) == "c"
    if lists is None:
        lists = compiled and M <= _LIST_POINTS
    if lists:
        grid.update(_list_grid(grid, _c_list_kernel if compiled else _grid_list_kernel))
    else:
        grid.update(_no_list_grid())
    return grid


def _no_list_grid() -> dict:
    return {"list_geo": np.zeros((2, 3)), "list_shape": np.zeros(3, dtype=np.int64),
            "list_start": np.zeros(1, dtype=np.int32), "list": np.zeros(0, dtype=np.int32)}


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
                        bm[j] = (b2[j] - w2 - hw2 * (abs(wx - bx[j]) + abs(wy - by[j]) + abs(wz - bz[j]))
                                 - _LIST_EPS * (b2[j] + w2 + e4))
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


def _grid_query(grid: dict, points, V=None, N=None, kernel=None):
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
    if kernel(p, g["geo"], g["shape"], g["start"], g["points"], g["ids"], g["list_geo"], g["list_shape"],
              g["list_start"], g["list"], V, N, d, i, x, nrm):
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
    p = _as_points(points)
    got = _grid_query(grid, p, kernel=None if geometry_backend(backend) == "c" else _grid_kernel)
    return got[0], got[1]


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
    backend : "auto", "c" or "numpy"
        Kernels of :meth:`closest_fast`, :meth:`fast_tracker` and the nearest-vertex queries (and of a
        registration onto this target): see :func:`geometry_backend`. Every query method takes a
        ``backend=`` of its own too (None: this one).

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
    backend : str
        "c" or "numpy", resolved.
    """

    def __init__(self, vertices, faces, name: str = "target", k: int = 8, backend: str | None = "auto"):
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
        self.backend = geometry_backend(backend)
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
        self._thick = _disk_thickness(self._a, self._ab, self._ac, centroids, self.normals)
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
        self._nearest_grids()
        self._bvh = build_bvh(tris, centroids)  # for closest_fast; plain arrays, so it pickles
        # a face of every vertex (the lowest index): nearest-vertex correspondences become face hints
        vf = np.full(len(vertices), len(self.faces), dtype=np.int64)
        np.minimum.at(vf, self.faces.ravel(), np.repeat(np.arange(len(self.faces)), 3))
        self._vertex_face = vf
        mean, cov = _surface_moments(tris, areas)
        self.centroid, self.axes, self.variances = principal_frame(mean, cov=cov)

    def __setstate__(self, state):
        # a Target pickled before the box tree, the vertex faces or the vertex grids existed gets them here;
        # one pickled where the C extension was built runs on numpy where it was not
        self.__dict__.update(state)
        b = state.get("backend", "auto")
        self.backend = "numpy" if b == "c" and _backend.extension("_cgeometry") is None else geometry_backend(b)
        if "_vertex_face" not in state:
            vf = np.full(len(self.vertices), len(self.faces), dtype=np.int64)
            np.minimum.at(vf, self.faces.ravel(), np.repeat(np.arange(len(self.faces)), 3))
            self._vertex_face = vf
        if "_bvh" not in state:
            tris = self._a[:, None, :] + np.stack([np.zeros_like(self._a), self._ab, self._ac], axis=1)
            self._bvh = build_bvh(tris, self._centroids)
        if "_thick" not in state:  # pickled before the compiled walk's disk bounds
            self._thick = _disk_thickness(self._a, self._ab, self._ac, self._centroids, self.normals)
        if "_vertex_grid" not in state:  # pickled before the nearest-vertex grids
            self._nearest_grids()

    def _nearest_grids(self) -> None:
        """The grids of :meth:`nearest_vertex` (``_vertex_grid``, over the used vertices) and
        :meth:`nearest_coarse_vertex` (``_coarse_grid``, the same dict when the thinned set is all of
        them), labelled by vertex index: see :func:`build_point_grid`. Plain arrays, so they pickle."""
        self._vertex_grid = build_point_grid(self.vertices[self._used], ids=self._used, backend=self.backend)
        if len(self._coarse) == len(self._used):
            self._coarse_grid = self._vertex_grid
        else:
            self._coarse_grid = build_point_grid(self.vertices[self._coarse], ids=self._coarse, backend=self.backend)

    def _backend(self, backend: str | None) -> str:
        """A query's backend: this target's (None), else :func:`geometry_backend` of it."""
        return self.backend if backend is None else geometry_backend(backend)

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
        largest radius, then the point-to-disk distance |p - disk|^2 = max(0, |h| - t_f)^2 + max(0, s - r_f)^2
        (h off the plane, s in it, t_f the face's corners' largest distance off it) prunes before the triangle
        kernel. Point-to-disk distance is a lower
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
            # a sliver's corners sit up to _thick off its disk's plane (its normal is ill-determined)
            h = np.maximum(np.abs(h) - self._thick[f], 0.0)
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

    def closest_fast(self, points, hint=None, backend: str | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Same answers as :meth:`closest` (exact closest points, ties to the lowest face index), from a
        compiled walk of a box tree over the faces: a few microseconds per point near the surface, so the
        registration loop can afford an exact query per iteration. On the numpy backend it is
        :meth:`closest`.

        Parameters
        ----------
        points : (n, 3) float
        hint : (n,) int, optional
            A face per point believed near its closest one; it only tightens the first bound.
        backend : "auto", "c" or "numpy", optional
            Default: the target's.

        Returns
        -------
        distance : (n,) float
        closest : (n, 3) float
        face : (n,) int
        """
        if self._backend(backend) == "numpy":
            return self.closest(points, hint=hint)
        return self._walk(_cgeometry().bvh_closest, points, hint)

    def _bvh_arrays(self) -> tuple:
        """The box tree's and the faces' arrays in kernel order (lo ... order, A, AB, AC, C, N, R, H)."""
        b = self._bvh
        return (b["lo"], b["hi"], b["child"], b["start"], b["count"], b["order"], self._a, self._ab, self._ac,
                self._centroids, self.normals, self._radius, self._thick)

    def _walk(self, kernel, points, hint=None, prune=True):
        """:meth:`closest_fast` with a given walk (``_cgeometry.bvh_closest``, or :func:`_closest_kernel`,
        the plain Python one, in tests); ``prune`` False evaluates every face of every box reached (the
        reference)."""
        p = np.ascontiguousarray(_as_points(points))
        n = len(p)
        if hint is None:
            hint = np.full(n, -1, dtype=np.int64)
        else:
            hint = _check_hint(hint, n, self.n_faces)
        d = np.empty(n)
        x = np.empty((n, 3))
        f = np.empty(n, dtype=np.int64)
        kernel(p, hint, *self._bvh_arrays(), bool(prune), self._tiny, d, x, f)
        return d, x, f

    def fast_tracker(self, margin: float | None = None, backend: str | None = None):
        """A tracker for ICP-like loops: a :class:`BVHTracker` on the C backend, else a
        :class:`ClosestTracker` (same answers, same ``closest(points, hint=None)``). ``backend``: default
        the target's."""
        if self._backend(backend) == "numpy":
            return ClosestTracker(self, margin)
        return BVHTracker(self, margin, backend="c")

    def distance(self, points) -> np.ndarray:
        """(n,) float: exact distance of every point to the target surface, mm."""
        return self.closest(points)[0]

    def _grid_answers(self, grid, points, backend):
        """The C grid search's answers (:func:`_grid_query`), or None on the numpy backend."""
        if self._backend(backend) == "numpy":
            return None
        return _grid_query(grid, points, self.vertices, self.vertex_normals)

    def nearest_vertex(self, points, backend: str | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Nearest target vertex and its normal: the cheap correspondence of coarse registration.

        Exact, from the compiled grid search (:func:`nearest_point`; equidistant vertices: the lowest
        index) on the C backend, else (and for points that are not a finite (n, 3) array) from the k-d
        tree; the distances are the same bits either way. ``backend``: default the target's.

        Returns
        -------
        distance : (n,) float
        position : (n, 3) float
        normal : (n, 3) float
        """
        got = self._grid_answers(self._vertex_grid, points, backend)
        if got is not None:
            return got[0], got[2], got[3]
        d, i = self._vertex_tree.query(points)
        v = self._used[i]
        return d, self.vertices[v], self.vertex_normals[v]

    def nearest_vertex_face(self, points, backend: str | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`nearest_vertex` plus a face of that vertex, (n,) int (a hint for :meth:`closest_fast`)."""
        got = self._grid_answers(self._vertex_grid, points, backend)
        if got is not None:
            return got[0], got[2], got[3], self._vertex_face[got[1]]
        d, i = self._vertex_tree.query(points)
        v = self._used[i]
        return d, self.vertices[v], self.vertex_normals[v], self._vertex_face[v]

    def nearest_coarse_vertex(self, points, backend: str | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Like :meth:`nearest_vertex` on a thinned set of about 2000 vertices (coarse registration)."""
        got = self._grid_answers(self._coarse_grid, points, backend)
        if got is not None:
            return got[0], got[2], got[3]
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

    Like :class:`ClosestTracker` (same answers as :meth:`Target.closest_fast`, bit for bit), but each
    point keeps a frontier of the target's box tree, found by its first walk: nodes (boxes skipped,
    leaves reached) that together hold every face, with their distances from where the point was. Later
    queries examine only the nodes that a 1-Lipschitz bound from there, or their box, puts within the
    point's distance to its previous closest face; they evaluate the faces of those leaves that pass a
    point-to-disk bound and open those boxes into their children (see :func:`_tracked_kernel`). Needs
    the C backend (:meth:`Target.fast_tracker` falls back to :class:`ClosestTracker`).

    Parameters
    ----------
    target : Target
    margin : float, optional
        mm; a point that moved more than this since its bounds were taken has them taken afresh.
        Default half the median face radius.
    capacity : int
        Nodes kept per point at most; a point whose frontier outgrows it is walked afresh.
    backend : "auto" or "c", optional
        Default: the target's, which must be "c".
    """

    def __init__(self, target: Target, margin: float | None = None, capacity: int = 128,
                 backend: str | None = None):
        if target._backend(backend) != "c":
            raise ValueError("BVHTracker needs the C backend (solver._cgeometry); Target.fast_tracker() falls back "
                             "to ClosestTracker")
        self._kernel = _cgeometry().bvh_tracked  # (tests swap in _tracked_kernel, the plain Python reference)
        self.target = target
        self.margin = _check_margin(0.5 * float(np.median(target._radius)) if margin is None else float(margin), margin)
        if int(capacity) < 1:
            raise ValueError(f"capacity must be >= 1, got {capacity!r}")
        self.capacity = int(capacity)
        self._n = None
        self._prune = True  # False: evaluate every face of every leaf within the best (the reference, for tests)
        self.n_searched = 0  # points walked afresh, for tests and tuning

    def closest(self, points, hint=None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Same as :meth:`Target.closest_fast`, bit for bit; ``points`` must keep their number and order
        between calls. ``hint`` (n,) int is used by the first call only (later calls start from the faces
        found last).

        Returns
        -------
        distance : (n,) float
        closest : (n, 3) float
        face : (n,) int
        """
        T = self.target
        p = np.ascontiguousarray(_as_points(points))
        n = len(p)
        if self._n != n:
            if hint is None:
                prev = np.full(n, -1, dtype=np.int64)
            else:
                prev = _check_hint(hint, n, T.n_faces)
            self._n, self._face = n, prev
            self._p0 = np.zeros((n, 3))
            self._boxes = np.zeros((n, self.capacity), dtype=np.int64)  # tree nodes: the frontier
            self._bkey = np.zeros((n, self.capacity))  # their squared distance bounds from _p0
            self._nbox = np.full(n, -1, dtype=np.int64)  # nothing kept: every point is walked
        d = np.empty(n)
        x = np.empty((n, 3))
        f = np.empty(n, dtype=np.int64)
        self.n_searched += int(self._kernel(p, self._face, self._p0, self._boxes, self._bkey, self._nbox, self.margin,
                                            *T._bvh_arrays(), self._prune, T._tiny, d, x, f))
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
        L̄, the mean length of all ribbons, mm (``solver.model.ribbons.mean_ribbon_length``).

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
        L̄ for δ/L̄; when omitted and ``solver.model.ribbons.mean_ribbon_length`` exists it is computed from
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
            from .model.ribbons import mean_ribbon_length as _mrl
        except ImportError:  # the ribbons module is optional for this measure
            _mrl = None
        if _mrl is not None:
            mean_ribbon_length = float(_mrl(shape.weave, shape.theta, shape.material))
    return deviation(surface.nodes, target, mean_ribbon_length=mean_ribbon_length, **options)
