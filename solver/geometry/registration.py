"""registration.py
------------------
Rigid registration (rotation + translation; no scaling, no reflection) of simulated nodes to a
:class:`~solver.geometry.target.Target`, minimising the paper's Deviation term (1/Q) sum_q d_q^2.

1. **Initial poses** from centroids and principal axes: the nodes' principal frame is turned onto
   the target's, in each of the 4 proper sign flips of the axes (upside-down included). When the two
   largest spreads of either side are nearly equal (a square sheet, a sphere cap) the in-plane axes
   are arbitrary, so each flip is also tried turned every 22.5° (up to 157.5°) about the normal axis
   (45° steps left a 4-fold symmetric 3 x 3 shape 22.5° from every candidate, and it settled 7 mm² off).
   Likewise when the two smallest spreads are nearly equal (a column or any tube-like closed weave:
   its cross-section axes are arbitrary) the flips are turned about the first (long) axis. When
   all three spreads are (a cube-like closed column) even the order of the axes is arbitrary: the
   candidates are then the 24 rotations of the cube (signed axis permutations), each also turned by
   45° about the third axis, and more candidates survive each stage.
2. **Coarse ICP** of every candidate at once on a fixed subsample of nodes, point-to-plane against
   the nearest target vertex and its normal (cheap; one k-d query per iteration for all candidates).
   After half the iterations only the best few candidates go on.
3. **Selection**: one point-to-plane step of the survivors on all nodes and nearest vertices; the
   model's cost after the step scores them, and one exact query (:meth:`~solver.geometry.target.Target.closest_fast`,
   seeded with the nearest vertices' faces) of the best two poses (more for near-isotropic shapes)
   picks the one of least exact mean squared distance (ties to the first).
4. **Refinement** of that pose: Levenberg-Marquardt on the exact point-to-surface distances of all nodes
   (the gradient of d_q is the unit vector from the closest point) with an adaptive share of
   point-to-point standing in for the target's curvature; the exact queries reuse candidate faces
   (:meth:`~solver.geometry.target.Target.fast_tracker`). It stops when the model predicts less than ``rtol`` of
   the cost to gain, so the last exact query is the measurement returned.

The steps themselves (normal equations, damped step, pose update) are in :mod:`solver.geometry.icp`.
:func:`register`'s ``backend=`` (default: the target's, :attr:`Target.backend`) chooses their kernels and the
target's queries.

Everything is deterministic: no random sampling, fixed candidate order.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .target import Target, principal_frame
from .triangles import as_points
from .icp import exact_step, step_and_compose, rotation_matrix


__all__ = ["Registration", "register", "rotation_matrix", "apply_transform"]

_FLIPS = np.array([[1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1]], dtype=np.float64)  # det +1
_BETA = 0.1  # share of point-to-point in the coarse and middle stages
_MIDDLE_ITERATIONS = 1
_EXACT_SURVIVORS = 2  # poses measured exactly once; the best of them is refined
_SURVIVORS = 4  # candidates kept for the second half of the coarse stage
_EXACT_DAMPING = 1e-3  # Levenberg-Marquardt weight of the exact stage (fraction of the mean eigenvalue)
_DEGENERATE_RATIO = 0.8  # second / first principal variance above this: in-plane axes are arbitrary


def apply_transform(points, rotation, translation) -> np.ndarray:
    """(n, 3) float: ``points @ rotation.T + translation``."""
    return np.asarray(points, dtype=np.float64) @ np.asarray(rotation).T + np.asarray(translation)


@dataclass(frozen=True)
class Registration:
    """A rigid pose of the simulated nodes on the target.

    Attributes
    ----------
    rotation : (3, 3) float
        Proper rotation (det = +1).
    translation : (3,) float
        mm; registered nodes are ``nodes @ rotation.T + translation``.
    points : (Q, 3) float
        The registered nodes.
    distance : (Q,) float
        Exact distance of each registered node to the target, mm.
    closest : (Q, 3) float
    face : (Q,) int
    rms : float
        sqrt of the mean squared distance, mm.
    iterations : int
        Refinement iterations.
    candidate : int
        Index of the initial pose that won (-1 when an initial pose was given).
    n_candidates : int
    """

    rotation: np.ndarray
    translation: np.ndarray
    points: np.ndarray
    distance: np.ndarray
    closest: np.ndarray
    face: np.ndarray
    rms: float
    iterations: int
    candidate: int
    n_candidates: int

    def apply(self, points) -> np.ndarray:
        """Move other points (in the simulated frame) by the same rigid motion."""
        return apply_transform(points, self.rotation, self.translation)


def _cube_rotations() -> np.ndarray:
    """(24, 3, 3) float: the proper signed permutation matrices, identity first (fixed order)."""
    import itertools

    mats = []
    for perm in itertools.permutations(range(3)):
        for signs in itertools.product((1.0, -1.0), repeat=3):
            m = np.zeros((3, 3))
            m[np.arange(3), perm] = signs
            if np.linalg.det(m) > 0:
                mats.append(m)
    return np.array(mats)


_CUBE = _cube_rotations()


def _degenerate(var_x: np.ndarray, var_t: np.ndarray, i: int) -> bool:
    """True when principal spreads i and i + 1 of the nodes or of the target are within 20 %."""
    return bool(var_x[i + 1] > _DEGENERATE_RATIO * var_x[i] or var_t[i + 1] > _DEGENERATE_RATIO * var_t[i])


def initial_poses(
    points: np.ndarray, target: Target, in_plane: bool | None = None, axial: bool | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Candidate poses from centroids and principal axes.

    Parameters
    ----------
    points : (Q, 3) float
    target : Target
    in_plane : bool, optional
        Also try turns every 22.5° (up to 157.5°) about the third axis; default: only when the two largest spreads
        of the nodes or of the target are within 20 % of each other.
    axial : bool, optional
        Also try turns every 22.5° (up to 157.5°) about the first axis; default: only when the two smallest
        spreads of the nodes or of the target are within 20 % of each other (a column's square or
        round cross-section, whose two axes are then arbitrary).

    Returns
    -------
    rotations : (C, 3, 3) float
        C = 4 flips x 8 turns (in_plane or axial) or 4 flips alone; with both, 24 cube rotations x 2.
    translations : (C, 3) float
    """
    mu_x, A_x, var_x = principal_frame(points)
    A_t, var_t = target.axes, target.variances
    if in_plane is None:
        in_plane = _degenerate(var_x, var_t, 0)
    if axial is None:
        axial = _degenerate(var_x, var_t, 1)
    # (with the 4 flips, turns over half a circle cover the whole circle; every 22.5°: measured on 40
    # random 9 x 9 rest shapes against the calf patch, the sum of L fell from 2407.6 to 2394.3 mm² with 45°
    # steps replaced, 17 better and 5 worse; registration costs 10-25 % more, docs/deviation.md)
    turns_in = np.arange(8) / 8.0 * math.pi
    if in_plane and axial:
        # no principal axis means anything: every signed permutation, halfway turns about one of them
        eighth = rotation_matrix(np.outer([0.0, 0.25 * math.pi], [0.0, 0.0, 1.0]))
        G = np.einsum("aij,bjk->abik", _CUBE, eighth).reshape(-1, 3, 3)
    else:
        axis = [0.0, 0.0, 1.0] if in_plane else [1.0, 0.0, 0.0]
        turns = rotation_matrix(np.outer(turns_in if (in_plane or axial) else np.zeros(1), axis))
        G = np.einsum("ajk,fk->afjk", turns, _FLIPS).reshape(-1, 3, 3)  # turn after flip, identity first
    R = np.einsum("ij,ajk,lk->ail", A_t, G, A_x)
    t = target.centroid - R @ mu_x
    return R, t


def _subsample(n: int, m: int) -> np.ndarray:
    return np.unique(np.linspace(0, n - 1, min(n, m)).round().astype(np.int64))


def register(
    points,
    target: Target,
    *,
    initial=None,
    global_search: bool = True,
    in_plane: bool | None = None,
    axial: bool | None = None,
    coarse_points: int = 32,
    coarse_iterations: int = 6,
    select_points: int | None = None,
    max_iterations: int = 20,
    tol: float = 1e-7,
    rtol: float = 1e-6,
    backend: str | None = None,
) -> Registration:
    """Rigidly register simulated nodes to a target surface.

    Parameters
    ----------
    points : (Q, 3) float
        Simulated nodes (smoothed surface), mm.
    target : Target
    initial : (R (3, 3), t (3,)), optional
        A starting pose (e.g. the pose found for the parent design in a GA). With ``global_search=False``
        only this pose is refined; otherwise it joins the candidates.
    global_search : bool
        Try the principal-axes candidates.
    in_plane, axial : bool, optional
        See :func:`initial_poses`.
    coarse_points : int
        Nodes used by the coarse stage.
    coarse_iterations : int
    select_points : int, optional
        Nodes whose exact distances choose among the poses that survive the coarse stages (default all;
        64 was not measurably faster and picked a worse pose on the calf patch for a 90-node shape).
    max_iterations : int
        Exact refinement iterations at most.
    tol : float
        Stop when the rotation step (rad) and the translation step divided by the nodes' size (twice their
        rms distance from their centroid, a rigid invariant) fall below it.
    rtol : float
        Or when the next step is predicted to lower the mean squared distance by less than this fraction.
    backend : "auto", "c" or "numpy", optional
        Kernels of the steps and of the target's queries (:func:`solver.backend.geometry_backend`);
        default the target's (:attr:`Target.backend`).

    Returns
    -------
    Registration
    """
    x = as_points(points, "simulated nodes")
    if not isinstance(target, Target):
        raise ValueError(f"target must be a solver.geometry.target.Target, got {type(target).__name__}")
    if len(x) < 3:
        raise ValueError(f"registration needs at least 3 nodes, got {len(x)}")
    be = target._backend(backend)
    # the nodes' size, rigid-invariant (a bounding box's diagonal is not) so the stopping rules are too
    size = 2.0 * math.sqrt(float(np.mean(np.sum((x - x.mean(axis=0)) ** 2, axis=1)))) or 1.0
    Rs, ts = [], []
    if initial is not None:
        R0, t0 = np.asarray(initial[0], dtype=np.float64), np.asarray(initial[1], dtype=np.float64)
        if R0.shape != (3, 3) or t0.shape != (3,):
            raise ValueError(f"initial pose must be (R (3, 3), t (3,)), got shapes {R0.shape}, {t0.shape}")
        if not (np.allclose(R0.T @ R0, np.eye(3), atol=1e-6) and np.linalg.det(R0) > 0):
            raise ValueError("initial rotation is not a proper rotation matrix (orthonormal, det +1)")
        Rs.append(R0[None]), ts.append(t0[None])
    if global_search:
        R, t = initial_poses(x, target, in_plane=in_plane, axial=axial)
        Rs.append(R), ts.append(t)
    if not Rs:
        raise ValueError("nothing to start from: give an initial pose or allow global_search")
    R, t = np.concatenate(Rs), np.concatenate(ts)
    n_cand = len(R)

    if n_cand > 1:
        # coarse stage: all candidates at once, point-to-plane on nearest (thinned) vertices; after half
        # the iterations only the best few candidates go on
        # many candidates (a near-isotropic shape) keep more of them: their coarse scores are close
        survivors = max(_SURVIVORS, n_cand // 6)
        xs = x[_subsample(len(x), coarse_points)]
        m = len(xs)
        keep = np.arange(n_cand)
        y = np.einsum("bij,mj->bmi", R, xs) + t[:, None, :]
        for i in range(coarse_iterations):
            B = len(keep)
            dv, c, nrm = target.nearest_coarse_vertex(y.reshape(-1, 3), backend=be)
            if i == coarse_iterations // 2 and B > survivors:
                score = (dv.reshape(B, m) ** 2).mean(axis=1)
                top = np.sort(np.argsort(score, kind="stable")[:survivors])
                keep, R, t, y = keep[top], R[top], t[top], y[top]
                c, nrm = c.reshape(B, m, 3)[top], nrm.reshape(B, m, 3)[top]
                B = len(keep)
            # (the kernel also moves the subsample to the new poses: the next iteration's y)
            R, t, _, _, _, y = step_and_compose(y, c.reshape(B, m, 3), nrm.reshape(B, m, 3), R, t, beta=_BETA, points=xs, backend=be)
    else:
        keep = np.zeros(1, dtype=np.int64)

    # middle stage: every surviving pose, all nodes, point-to-plane (+ a little point-to-point) on the
    # nearest of all target vertices; cheap, and it brings the nodes close enough that the exact
    # queries below need few candidates
    B, n = len(keep), len(x)
    # (skipped for a single given pose: on a coarse scan the nearest-vertex model would only move a good
    # pose away from the exact optimum)
    hint = None
    for _ in range(_MIDDLE_ITERATIONS if n_cand > 1 else 0):
        y = np.einsum("bij,mj->bmi", R, x) + t[:, None, :]
        _, c, nrm, hint = target.nearest_vertex_face(y.reshape(-1, 3), backend=be)
        c, nrm = c.reshape(B, n, 3), nrm.reshape(B, n, 3)
        R, t, gain, wn, tn, _ = step_and_compose(y, c, nrm, R, t, beta=_BETA, backend=be)
        # the model's cost after the step (its cost now less the predicted decrease) scores the poses
        # below without another nearest-vertex query
        e = y - c
        score = (np.einsum("bmi,bmi->bm", e, nrm) ** 2 + _BETA * (e * e).sum(axis=2)).mean(axis=1) - gain
        if wn.max() < 1e-4 and tn.max() < 1e-4 * size:
            break
    if B > 1:
        # only poses about as good as the best go on to the (dearer) exact stage; their nearest vertices'
        # faces (from just before the step) seed the exact search
        top = np.argsort(score, kind="stable")[: max(_EXACT_SURVIVORS, n_cand // 12)]
        top = np.sort(top[score[top] <= 2.0 * score[top[0]] + 1e-8 * size * size])
        keep, R, t, hint = keep[top], R[top], t[top], hint.reshape(B, n)[top].ravel()
        B = len(keep)

    # exact stage: the exact mean squared distance of the nodes (or of ``select_points`` of them, a fixed
    # subsample) picks the best surviving pose (ties to the first); only that pose is refined: Gauss-Newton
    # on the exact distances (gradient of d_q = unit vector from the closest point), each query seeded
    # with the previous closest faces; a step that raises the cost is undone and shortened. It stops as
    # soon as the model predicts less than rtol of the cost to gain, so the last query is the measurement
    # returned.
    y = np.einsum("bij,mj->bmi", R, x) + t[:, None, :]
    hint = None if hint is None else hint.reshape(B, n)
    j = 0
    if B > 1:
        sub = _subsample(n, n if select_points is None else int(select_points))
        ds, _, fs = target.closest_fast(y[:, sub].reshape(-1, 3), hint=None if hint is None else hint[:, sub].ravel(), backend=be)
        j = int(np.argmin((ds.reshape(B, len(sub)) ** 2).mean(axis=1)))
        if len(sub) == n:  # the exact closest faces: the tightest start for the tracker's listing
            hint[j] = fs.reshape(B, n)[j]
    best = int(keep[j])
    R, t = R[j], t[j]
    # the nodes move little from here on: the tracker walks each node's box tree once, here, and keeps its frontier
    tracker = target.fast_tracker(backend=be)
    d, c, f = tracker.closest(y[j], hint=None if hint is None else hint[j])
    cost = float(np.mean(d * d))
    Rk, tk, dk, ck, fk = R, t, d, c, f  # last accepted (measured) pose
    # with exact closest points y - c = d n, so the model sum (r.n)^2 + beta |y - c|^2 has the true cost's
    # minimiser; beta stands in for the curvature point-to-plane ignores (without it a sphere lets the
    # model turn the nodes freely and every such step is refused): the true tangential stiffness of d^2 is
    # d / (d + radius of curvature), first guessed as rms / (rms + size / 2) (so an exact fit, d = 0, keeps
    # point-to-plane's fast convergence), then halved while the model predicts the decrease well and
    # doubled when it does not. Levenberg-Marquardt damping on top.
    mu = _EXACT_DAMPING
    rms = math.sqrt(cost)
    beta = rms / (rms + 0.5 * size)
    it = 1
    while True:
        # (one compiled call: the normals (y - c) / d, the damped step, the new pose and the nodes there)
        R, t, y, gain, wn, tn = exact_step(x, Rk, tk, dk, ck, beta, mu, backend=be)
        small = wn < tol and tn < tol * size
        if small or gain <= rtol * cost or it >= max_iterations or mu > 1e6:
            break
        d, c, f = tracker.closest(y, hint=fk)
        it += 1
        new_cost = float(np.mean(d * d))
        if new_cost <= cost * (1 + 1e-12):
            # trust-region ratio: a model that predicts the decrease well was too stiff along the surface
            ratio = (1.0 + beta) * (cost - new_cost) / max(gain, 1e-300)
            beta = beta * 0.5 if ratio > 0.75 else (beta * 2.0 if ratio < 0.25 else beta)
            Rk, tk, dk, ck, fk, cost = R, t, d, c, f, new_cost
            mu = max(_EXACT_DAMPING, mu / 4.0)
        else:  # stay at the last accepted pose; a stiffer, more damped (shorter) step from there
            beta = max(2.0 * beta, 1e-3)
            mu *= 16.0
    candidate = best - (1 if initial is not None else 0)
    # re-orthonormalise against drift from many composed steps; the measured points are kept as measured
    u, _, vt = np.linalg.svd(Rk)
    Rf = u @ vt
    return Registration(
        rotation=Rf,
        translation=tk,
        points=x @ Rk.T + tk,
        distance=dk,
        closest=ck,
        face=fk,
        rms=float(np.sqrt(cost)),
        iterations=it,
        candidate=candidate,
        n_candidates=n_cand,
    )
