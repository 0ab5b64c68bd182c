"""trackers.py
-----------
Exact closest points of a point set that moves a little between calls (ICP iterations) on a
:class:`~solver.geometry.target.Target`: :class:`ClosestTracker` reuses each point's candidate faces while a
1-Lipschitz bound proves them complete; :class:`BVHTracker` keeps each point's frontier of the box tree and
examines only the nodes that bounds do not rule out (C backend). Both answer exactly as
:meth:`Target.closest` does; :meth:`Target.tracker` and :meth:`Target.fast_tracker` make them.
"""

from __future__ import annotations

import math

import numpy as np

from ..backend import cgeometry as _cgeometry
from .triangles import _FAR_FACES, as_points, check_hint, check_margin, closest_point_on_triangles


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

    def __init__(self, target, margin: float | None = None):
        self.target = target
        self.margin = check_margin(0.2 * float(np.median(target._radius)) if margin is None else float(margin), margin)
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
        p = as_points(points)
        n = len(p)
        if self._p0 is None or len(self._p0) != n:
            if hint is not None:
                hint = check_hint(hint, n, T.n_faces)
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

    def __init__(self, target, margin: float | None = None, capacity: int = 128, backend: str | None = None):
        if target._backend(backend) != "c":
            raise ValueError("BVHTracker needs the C backend (solver._cgeometry); Target.fast_tracker() falls back to ClosestTracker")
        self._kernel = _cgeometry().bvh_tracked  # (tests swap in _tracked_kernel, the plain Python reference)
        self.target = target
        self.margin = check_margin(0.5 * float(np.median(target._radius)) if margin is None else float(margin), margin)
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
        p = np.ascontiguousarray(as_points(points))
        n = len(p)
        if self._n != n:
            if hint is None:
                prev = np.full(n, -1, dtype=np.int64)
            else:
                prev = check_hint(hint, n, T.n_faces)
            self._n, self._face = n, prev
            self._p0 = np.zeros((n, 3))
            self._boxes = np.zeros((n, self.capacity), dtype=np.int64)  # tree nodes: the frontier
            self._bkey = np.zeros((n, self.capacity))  # their squared distance bounds from _p0
            self._nbox = np.full(n, -1, dtype=np.int64)  # nothing kept: every point is walked
        d = np.empty(n)
        x = np.empty((n, 3))
        f = np.empty(n, dtype=np.int64)
        self.n_searched += int(
            self._kernel(
                p, self._face, self._p0, self._boxes, self._bkey, self._nbox, self.margin, *T._bvh_arrays(), self._prune, T._tiny, d, x, f
            )
        )
        self._face = f
        return d, x, f
