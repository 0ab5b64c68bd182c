"""target.py
---------
:class:`Target`, a target triangle mesh prepared for exact, repeated point-to-surface queries: triangle edge
vectors, the smallest enclosing sphere of every triangle, k-d trees over those spheres' centres (one per size
class of triangle), a k-d tree and grids over the vertices with vertex normals, a box tree over the faces, and
the area-weighted centroid and principal axes (:func:`principal_frame`). It pickles with its trees, so worker
processes get it ready to use.

* :meth:`Target.closest` is exact. An upper bound u comes from one face per point (a hint, or the face of the
  nearest sphere centre); every face whose enclosing disk comes within u is then found by a ball query and a
  point-to-disk bound, and only those reach the exact point-to-triangle kernel. Points so far from the surface
  that the ball would hold thousands of faces use a k-nearest-centre search with a proof of completeness
  instead. Either way the answer is exact for any point.
* :meth:`Target.closest_fast` and :meth:`Target.fast_tracker` give the same exact answers from the compiled
  walk of the box tree (:mod:`.boxtree`); on the numpy backend they are the search above, its oracle.
* :meth:`Target.nearest_vertex` (and its face and coarse variants, the correspondences of the coarse
  registration stages) answers from grids over the vertices (:mod:`.pointgrid`).

Which kernels run is a ``backend=`` argument ("auto", "c" or "numpy"; :func:`solver.backend.geometry_backend`),
given to :class:`Target` and overridable per query.
"""

from __future__ import annotations

import itertools
import math

import numpy as np
from scipy.spatial import cKDTree

from .. import backend as _backend
from ..backend import cgeometry as _cgeometry, geometry_backend
from .triangles import (
    _DEGENERATE_AREA,
    _FAR_FACES,
    _PAIR_BUDGET,
    rowdot,
    surface_moments,
    as_points,
    bounding_spheres,
    check_hint,
    closest_point_on_triangles,
)
from .boxtree import disk_thickness, build_bvh
from .pointgrid import grid_query, build_point_grid
from .trackers import BVHTracker, ClosestTracker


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
        self._thick = disk_thickness(self._a, self._ab, self._ac, centroids, self.normals)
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
        mean, cov = surface_moments(tris, areas)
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
            self._thick = disk_thickness(self._a, self._ab, self._ac, self._centroids, self.normals)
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
        return (
            f"Target({self.name!r}, {self.n_faces} faces, area {self.area:.0f} mm^2, extent {ext[0]:.1f} x {ext[1]:.1f} x {ext[2]:.1f} mm)"
        )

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
        points = as_points(points)
        n = len(points)
        # 1. an upper bound u on every point's distance: its distance to some face (the hint, or else the
        #    face of the nearest centroid of each size class)
        if hint is not None:
            hint = check_hint(hint, n, self.n_faces)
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
            h = rowdot(v, self.normals[f])
            s = np.sqrt(np.maximum(rowdot(v, v) - h * h, 0.0))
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
        return (
            b["lo"],
            b["hi"],
            b["child"],
            b["start"],
            b["count"],
            b["order"],
            self._a,
            self._ab,
            self._ac,
            self._centroids,
            self.normals,
            self._radius,
            self._thick,
        )

    def _walk(self, kernel, points, hint=None, prune=True):
        """:meth:`closest_fast` with a given walk (``_cgeometry.bvh_closest``, or :func:`_closest_kernel`,
        the plain Python one, in tests); ``prune`` False evaluates every face of every box reached (the
        reference)."""
        p = np.ascontiguousarray(as_points(points))
        n = len(p)
        if hint is None:
            hint = np.full(n, -1, dtype=np.int64)
        else:
            hint = check_hint(hint, n, self.n_faces)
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

    def _nearest(self, grid, tree, ids, points, backend):
        """(distance, vertex, position, normal) of the nearest of the vertices ``ids`` (indices into
        ``vertices``): from the C grid search over them (:func:`grid_query`) where it answers, else from
        their k-d ``tree``."""
        if self._backend(backend) != "numpy":
            got = grid_query(grid, points, self.vertices, self.vertex_normals)
            if got is not None:
                return got
        d, i = tree.query(points)
        v = ids[i]
        return d, v, self.vertices[v], self.vertex_normals[v]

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
        d, _, x, nrm = self._nearest(self._vertex_grid, self._vertex_tree, self._used, points, backend)
        return d, x, nrm

    def nearest_vertex_face(self, points, backend: str | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`nearest_vertex` plus a face of that vertex, (n,) int (a hint for :meth:`closest_fast`)."""
        d, v, x, nrm = self._nearest(self._vertex_grid, self._vertex_tree, self._used, points, backend)
        return d, x, nrm, self._vertex_face[v]

    def nearest_coarse_vertex(self, points, backend: str | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Like :meth:`nearest_vertex` on a thinned set of about 2000 vertices (coarse registration)."""
        d, _, x, nrm = self._nearest(self._coarse_grid, self._coarse_tree, self._coarse, points, backend)
        return d, x, nrm

    @classmethod
    def from_trimesh(cls, mesh, name: str | None = None, **kw) -> "Target":
        """Build from a :class:`trimesh.Trimesh`."""
        return cls(
            np.asarray(mesh.vertices),
            np.asarray(mesh.faces),
            name=name if name is not None else (mesh.metadata.get("name") or "target"),
            **kw,
        )

    def to_trimesh(self):
        """The kept faces as a :class:`trimesh.Trimesh` (trimesh imported lazily)."""
        import trimesh

        return trimesh.Trimesh(self.vertices, self.faces, process=False)
