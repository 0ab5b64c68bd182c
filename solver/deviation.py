"""deviation.py
---------------
Distance from a simulated surface to a target surface (paper eq. 3, ``model.md`` "Measures").

For each node q of the smoothed simulated surface, ``d_q`` is the exact Euclidean distance from the node
to the target triangle mesh (not to points sampled on it) after a rigid registration. The paper calls
``d_q`` a "Hausdorff distance at each node"; strictly it is the one-sided point-to-surface distance, so
the code calls it that, and the Hausdorff distance proper is ``max_q d_q``.

* :class:`Target` holds a triangle mesh and everything worth computing once per target: triangle
  edge vectors, k-d trees over triangle centroids (one per size class of triangle), a k-d tree over the
  vertices with vertex normals, and the area-weighted centroid and principal axes. It pickles with its
  trees, so worker processes get it ready to use.
* :meth:`Target.closest` is exact. It looks at the k nearest triangle centroids of every point and
  proves that no other triangle can be closer (the k-th centroid distance minus the largest triangle
  radius of the class bounds every triangle left out); points without that proof are retried with more
  candidates, so the answer is exact for any point, near or far.
* :func:`closest_point_naive` is the slow, obvious oracle: every point against every triangle.
* :func:`deviation` registers and measures; :func:`shape_deviation` does it for a rest shape's smoothed
  surface. Registration itself is in :mod:`solver.registration`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

__all__ = [
    "Target", "Deviation", "closest_point_on_triangles", "closest_point_naive", "point_to_surface_distance",
    "deviation", "shape_deviation", "normalized_deviation", "mean_squared_deviation",
]

# a triangle whose area is below this fraction of (bounding-box diagonal)^2 carries no surface of its own
_DEGENERATE_AREA = 1e-14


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
        Triangle candidates per point and size class in the first pass of :meth:`closest`.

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
        centroids = tris.mean(axis=1)
        radius = np.linalg.norm(tris - centroids[:, None, :], axis=2).max(axis=1)
        # size classes by powers of two of the median radius: a few huge faces (flat caps, fans) must not
        # loosen the bound for all the small ones
        r_med = float(np.median(radius))
        cls = np.maximum(0, np.ceil(np.log2(np.maximum(radius, 1e-300) / r_med) - 1.0)).astype(np.int64)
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
        mean, cov = _surface_moments(tris, areas)
        self.centroid, self.axes, self.variances = principal_frame(mean, cov=cov)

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
    def closest(self, points) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Exact closest point on the target surface of every point.

        Parameters
        ----------
        points : (n, 3) float

        Returns
        -------
        distance : (n,) float
        closest : (n, 3) float
        face : (n,) int
            Index into :attr:`faces`.
        """
        points = _as_points(points)
        n = len(points)
        dist = np.full(n, np.inf)
        closest = np.zeros((n, 3))
        face = np.full(n, -1, dtype=np.int64)
        # Pass 1 looks at the k nearest centroids of every size class. A face left out is at least
        # (k-th centroid distance - largest radius of its class) away; points whose best distance beats
        # that bound are done. The rest look again with 8x, then 32x... as many neighbours, evaluating
        # only faces not seen before that are close enough to matter.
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
                upper = float(reach.max()) + r_max if k_prev else np.inf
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
                    order = np.lexsort((dd, row))  # by row, then distance: the first of each row wins
                    rs = row[order]
                    pick = order[np.flatnonzero(np.r_[True, rs[1:] != rs[:-1]])]
                    r_ = row[pick]
                    better = dd[pick] < d_best[r_]
                    r_, pick = r_[better], pick[better]
                    d_best[r_], x_best[r_], f_best[r_] = dd[pick], x[pick], f[pick]
                if kk < len(ids):
                    proven &= d_best <= cd[:, -1] - r_max
            dist[todo], closest[todo], face[todo] = d_best, x_best, f_best
            todo = todo[~proven]
            k_prev, k = k, k * (8 if k_prev == 0 else 4)
        return dist, closest, face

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
