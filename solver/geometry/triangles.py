"""triangles.py
------------
Points and triangles: the exact closest point of a point on a triangle, batched over many (point, triangle)
pairs (:func:`closest_point_on_triangles`, the kernel every closest-point search ends in), the obvious
all-pairs search (:func:`closest_point_naive`, the slow oracle of the fast ones), the smallest enclosing sphere
of every triangle (:func:`bounding_spheres`, the bounds of the searches) and the checks of the arrays the
searches take. Lengths in mm; points (n, 3), triangles as vertex a (F, 3) and edges ab, ac (F, 3).
"""

from __future__ import annotations

import math

import numpy as np


# a triangle whose area is below this fraction of (bounding-box diagonal)^2 carries no surface of its own
_DEGENERATE_AREA = 1e-14
# points whose search ball could hold more faces than this use the k-nearest-centroid search
_FAR_FACES = 4000
# (point, face) pairs evaluated at once by the ball search
_PAIR_BUDGET = 1_000_000


def as_points(points, what: str = "points") -> np.ndarray:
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


def rowdot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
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
    d1, d2 = rowdot(ab, ap), rowdot(ac, ap)
    bp = ap - ab
    d3, d4 = rowdot(ab, bp), rowdot(ac, bp)
    cp = ap - ac
    d5, d6 = rowdot(ab, cp), rowdot(ac, cp)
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
    points = as_points(points)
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


def surface_moments(tris: np.ndarray, areas: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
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
        cc = tris[:, 2] + np.cross(rowdot(a, a)[:, None] * b - rowdot(b, b)[:, None] * a, axb) / (2.0 * rowdot(axb, axb))[:, None]
    centre = np.ascontiguousarray(np.where(obtuse[:, None], mid, cc))
    radius = np.linalg.norm(tris - centre[:, None, :], axis=2).max(axis=1)
    return centre, radius


def check_hint(hint, n: int, n_faces: int) -> np.ndarray:
    """A closest-face hint as (n,) int64, or a ValueError naming the expected shape and range."""
    h = np.asarray(hint)
    if h.shape != (n,) or h.dtype.kind not in "iu" or (n and (h.min() < 0 or h.max() >= n_faces)):
        raise ValueError(f"hint must be ({n},) face indices in 0..{n_faces - 1}")
    return h.astype(np.int64)


def check_margin(margin: float, given) -> float:
    if not (math.isfinite(margin) and margin >= 0):
        raise ValueError(f"margin must be a non-negative number of mm, got {given!r}")
    return margin
