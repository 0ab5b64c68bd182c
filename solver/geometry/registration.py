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

The normal equations of every step, the damped step and the pose update are one compiled call (the C
extension ``solver._cgeometry``, a line-by-line translation of the plain Python
:func:`_step_compose_loop` and :func:`_exact_step_loop`, which give the same bits); on the numpy backend
the batched numpy functions (:func:`_normal_equations_reference`, :func:`_gauss_newton_step`,
:func:`_compose`) run, also the compiled kernels' test oracle. :func:`register`'s ``backend=`` (default:
the target's, :attr:`Target.backend`) chooses for it and for the target's queries.

Everything is deterministic: no random sampling, fixed candidate order.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .target import Target, principal_frame
from .triangles import as_points
from ..backend import cgeometry as _cgeometry, geometry_backend

__all__ = ["Registration", "register", "rotation_matrix", "apply_transform", "register_reference"]

_FLIPS = np.array([[1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1]], dtype=np.float64)  # det +1
_BETA = 0.1  # share of point-to-point in the coarse and middle stages
_MIDDLE_ITERATIONS = 1
_EXACT_SURVIVORS = 2  # poses measured exactly once; the best of them is refined
_SURVIVORS = 4  # candidates kept for the second half of the coarse stage
_EXACT_DAMPING = 1e-3  # Levenberg-Marquardt weight of the exact stage (fraction of the mean eigenvalue)
_DEGENERATE_RATIO = 0.8  # second / first principal variance above this: in-plane axes are arbitrary


def rotation_matrix(rotvec) -> np.ndarray:
    """Rodrigues: (..., 3) rotation vectors → (..., 3, 3) rotation matrices."""
    w = np.asarray(rotvec, dtype=np.float64)
    th = np.linalg.norm(w, axis=-1)[..., None, None]
    K = np.zeros(w.shape[:-1] + (3, 3))
    K[..., 0, 1], K[..., 0, 2], K[..., 1, 2] = -w[..., 2], w[..., 1], -w[..., 0]
    K = K - np.swapaxes(K, -1, -2)
    with np.errstate(invalid="ignore", divide="ignore"):
        a = np.where(th > 1e-8, np.sin(th) / th, 1.0 - th ** 2 / 6.0)
        b = np.where(th > 1e-8, (1.0 - np.cos(th)) / th ** 2, 0.5 - th ** 2 / 24.0)
    return np.eye(3) + a * K + b * (K @ K)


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


def initial_poses(points: np.ndarray, target: Target, in_plane: bool | None = None,
                  axial: bool | None = None) -> tuple[np.ndarray, np.ndarray]:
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


def _normal_equations_reference(y: np.ndarray, c: np.ndarray, nrm: np.ndarray, beta: float):
    """The Gauss-Newton normal equations of :func:`_gauss_newton_step`, batched numpy (the reference
    of the compiled :func:`_normal_equations_loop`).

    Returns centre (B, 3), H (B, 6, 6), g (B, 6) and the nodes' rms radius about the centre (B,).
    """
    centre = y.mean(axis=1)
    q = y - centre[:, None, :]
    e = y - c
    r = np.einsum("bmi,bmi->bm", e, nrm)
    J = np.concatenate([np.cross(q, nrm), nrm], axis=2)  # (B, m, 6): d r / d(ω, τ)
    H = np.einsum("bmi,bmj->bij", J, J)
    g = np.einsum("bmi,bm->bi", J, r)
    if beta:
        # d(y)/d(ω, τ) = [-skew(q), I]; sum over nodes of its Gram matrix and of its product with e
        qq = np.einsum("bmi,bmj->bij", q, q)
        sq = np.einsum("bmi,bmi->b", q, q)
        Hrr = sq[:, None, None] * np.eye(3) - qq
        Hrt = np.zeros_like(Hrr)
        qs = q.sum(axis=1)
        Hrt[:, 0, 1], Hrt[:, 0, 2], Hrt[:, 1, 2] = -qs[:, 2], qs[:, 1], -qs[:, 0]
        Hrt = Hrt - np.swapaxes(Hrt, 1, 2)  # skew(sum q)
        m = y.shape[1]
        Hp = np.concatenate([np.concatenate([Hrr, Hrt], axis=2),
                             np.concatenate([np.swapaxes(Hrt, 1, 2), m * np.broadcast_to(np.eye(3), Hrr.shape)], axis=2)],
                            axis=1)
        gp = np.concatenate([np.cross(q, e).sum(axis=1), e.sum(axis=1)], axis=1)
        H = H + beta * Hp
        g = g + beta * gp
    L = np.sqrt(np.einsum("bmi,bmi->b", q, q) / q.shape[1])
    return centre, H, g, L


def _normal_equations_loop(y, c, nrm, beta, centre, H, g, L):
    """Same as :func:`_normal_equations_reference`, one pass over the nodes per pose, into the given
    arrays (plain Python: the reference of ``_cgeometry.normal_equations``)."""
    B, m = y.shape[0], y.shape[1]
    J = np.empty(6)
    for b in range(B):
        cx = cy = cz = 0.0
        for k in range(m):
            cx += y[b, k, 0]
            cy += y[b, k, 1]
            cz += y[b, k, 2]
        cx, cy, cz = cx / m, cy / m, cz / m
        centre[b, 0], centre[b, 1], centre[b, 2] = cx, cy, cz
        for i in range(6):
            g[b, i] = 0.0
            for j in range(6):
                H[b, i, j] = 0.0
        sq = 0.0
        qq = np.zeros((3, 3))
        qs = np.zeros(3)
        gq = np.zeros(3)  # sum q x e
        es = np.zeros(3)
        for k in range(m):
            qx, qy, qz = y[b, k, 0] - cx, y[b, k, 1] - cy, y[b, k, 2] - cz
            ex, ey, ez = y[b, k, 0] - c[b, k, 0], y[b, k, 1] - c[b, k, 1], y[b, k, 2] - c[b, k, 2]
            nx, ny, nz = nrm[b, k, 0], nrm[b, k, 1], nrm[b, k, 2]
            r = ex * nx + ey * ny + ez * nz
            J[0], J[1], J[2] = qy * nz - qz * ny, qz * nx - qx * nz, qx * ny - qy * nx
            J[3], J[4], J[5] = nx, ny, nz
            for i in range(6):
                g[b, i] += J[i] * r
                for j in range(6):
                    H[b, i, j] += J[i] * J[j]
            sq += qx * qx + qy * qy + qz * qz
            qv = (qx, qy, qz)
            for i in range(3):
                for j in range(3):
                    qq[i, j] += qv[i] * qv[j]
            qs[0] += qx
            qs[1] += qy
            qs[2] += qz
            gq[0] += qy * ez - qz * ey
            gq[1] += qz * ex - qx * ez
            gq[2] += qx * ey - qy * ex
            es[0] += ex
            es[1] += ey
            es[2] += ez
        L[b] = math.sqrt(sq / m)
        if beta != 0.0:
            # [-skew(q), I]^T [-skew(q), I] summed: [[|q|^2 I - q q^T, skew(sum q)], [skew(sum q)^T, m I]]
            for i in range(3):
                for j in range(3):
                    H[b, i, j] += beta * ((sq if i == j else 0.0) - qq[i, j])
                H[b, 3 + i, 3 + i] += beta * m
                g[b, i] += beta * gq[i]
                g[b, 3 + i] += beta * es[i]
            H[b, 0, 4] -= beta * qs[2]
            H[b, 0, 5] += beta * qs[1]
            H[b, 1, 3] += beta * qs[2]
            H[b, 1, 5] -= beta * qs[0]
            H[b, 2, 3] -= beta * qs[1]
            H[b, 2, 4] += beta * qs[0]
            for i in range(3):
                for j in range(3):
                    H[b, 3 + j, i] = H[b, i, 3 + j]


def _solve_compose_pose(H, g, L, centre, m, damping, R, t, R_out, t_out):
    """One pose of :func:`_gauss_newton_step` followed by :func:`_compose`, written out (the C kernels'
    reference).

    H (6, 6), g (6,), centre (3,), R (3, 3), t (3,) float in; the new pose into R_out (3, 3) and t_out (3,).
    Returns (predicted decrease of the mean squared residual, |ω|, |τ|). The 6 x 6 system is solved by
    Gaussian elimination with partial pivoting (the algorithm of LAPACK's gesv, which numpy calls).
    """
    Ls = L + 1e-300
    D = np.ones(6)
    D[0] = Ls
    D[1] = Ls
    D[2] = Ls
    A = np.empty((6, 7))
    Hs = np.empty((6, 6))
    gs = np.empty(6)
    tr = 0.0
    for i in range(6):
        gs[i] = g[i] / D[i]
        for j in range(6):
            Hs[i, j] = H[i, j] / (D[i] * D[j])
        tr += Hs[i, i]
    lam = damping / 6.0 * tr + 1e-12
    for i in range(6):
        for j in range(6):
            A[i, j] = Hs[i, j]
        A[i, i] += lam
        A[i, 6] = -gs[i]
    for k in range(6):
        p = k
        for i in range(k + 1, 6):
            if abs(A[i, k]) > abs(A[p, k]):
                p = i
        if p != k:
            for j in range(7):
                A[k, j], A[p, j] = A[p, j], A[k, j]
        for i in range(k + 1, 6):
            f = A[i, k] / A[k, k]
            for j in range(k, 7):
                A[i, j] -= f * A[k, j]
    s = np.empty(6)
    for i in range(5, -1, -1):
        v = A[i, 6]
        for j in range(i + 1, 6):
            v -= A[i, j] * s[j]
        s[i] = v / A[i, i]
    gsum = 0.0
    quad = 0.0
    for i in range(6):
        gsum += gs[i] * s[i]
        hs = 0.0
        for j in range(6):
            hs += Hs[i, j] * s[j]
        quad += s[i] * hs
    gain = -(2.0 * gsum + quad) / m
    w0, w1, w2 = s[0] / D[0], s[1] / D[1], s[2] / D[2]
    # Rodrigues, as rotation_matrix
    th = math.sqrt(w0 * w0 + w1 * w1 + w2 * w2)
    if th > 1e-8:
        a = math.sin(th) / th
        b = (1.0 - math.cos(th)) / (th * th)
    else:
        a = 1.0 - th * th / 6.0
        b = 0.5 - th * th / 24.0
    K = np.zeros((3, 3))
    K[0, 1], K[0, 2], K[1, 2] = -w2, w1, -w0
    K[1, 0], K[2, 0], K[2, 1] = w2, -w1, w0
    dR = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            kk = 0.0
            for l in range(3):
                kk += K[i, l] * K[l, j]
            dR[i, j] = (1.0 if i == j else 0.0) + a * K[i, j] + b * kk
    for i in range(3):
        for j in range(3):
            v = 0.0
            for l in range(3):
                v += dR[i, l] * R[l, j]
            R_out[i, j] = v
        v = 0.0
        for l in range(3):
            v += dR[i, l] * (t[l] - centre[l])
        t_out[i] = v + centre[i] + s[3 + i]
    return gain, th, math.sqrt(s[3] * s[3] + s[4] * s[4] + s[5] * s[5])


def _step_compose_loop(y, c, nrm, beta, damping, R, t, R_out, t_out, gain, wn, tn, xs, y_out):
    """:func:`_gauss_newton_step` then :func:`_compose` for every pose, in one pass (plain Python: the
    reference of ``_cgeometry.step_compose``).

    y, c, nrm (B, m, 3), R (B, 3, 3), t (B, 3) float in; new poses into R_out (B, 3, 3), t_out (B, 3);
    predicted decreases, |ω| and |τ| into gain, wn, tn (B,); the points xs (k, 3) moved to every new pose
    into y_out (B, k, 3) (k may be 0).
    """
    B, m = y.shape[0], y.shape[1]
    centre, H, g, L = np.empty((B, 3)), np.empty((B, 6, 6)), np.empty((B, 6)), np.empty(B)
    _normal_equations_loop(y, c, nrm, beta, centre, H, g, L)
    for b in range(B):
        gain[b], wn[b], tn[b] = _solve_compose_pose(H[b], g[b], L[b], centre[b], m, damping, R[b], t[b],
                                                    R_out[b], t_out[b])
        for k in range(xs.shape[0]):
            for i in range(3):
                y_out[b, k, i] = (xs[k, 0] * R_out[b, i, 0] + xs[k, 1] * R_out[b, i, 1] + xs[k, 2] * R_out[b, i, 2]
                                  + t_out[b, i])


def _exact_step_loop(x, R, t, d, c, beta, damping, R_out, t_out, y_out):
    """One refinement step of :func:`register`'s exact stage (plain Python: the reference of
    ``_cgeometry.exact_step``): the nodes x (Q, 3) at the pose
    R (3, 3), t (3,) with exact distances d (Q,) and closest points c (Q, 3); point-to-plane normals
    (y − c) / d (zero where d ≈ 0), the damped step, the new pose into R_out, t_out and the nodes moved
    there into y_out (Q, 3). Returns (predicted decrease, |ω|, |τ|)."""
    m = x.shape[0]
    y = np.empty((1, m, 3))
    n = np.empty((1, m, 3))
    cc = np.empty((1, m, 3))
    for k in range(m):
        for i in range(3):
            y[0, k, i] = x[k, 0] * R[i, 0] + x[k, 1] * R[i, 1] + x[k, 2] * R[i, 2] + t[i]
            cc[0, k, i] = c[k, i]
        for i in range(3):
            n[0, k, i] = (y[0, k, i] - c[k, i]) / d[k] if d[k] > 1e-12 else 0.0
    centre, H, g, L = np.empty((1, 3)), np.empty((1, 6, 6)), np.empty((1, 6)), np.empty(1)
    _normal_equations_loop(y, cc, n, beta, centre, H, g, L)
    gain, wn, tn = _solve_compose_pose(H[0], g[0], L[0], centre[0], m, damping, R, t, R_out, t_out)
    for k in range(m):
        for i in range(3):
            y_out[k, i] = x[k, 0] * R_out[i, 0] + x[k, 1] * R_out[i, 1] + x[k, 2] * R_out[i, 2] + t_out[i]
    return gain, wn, tn


def _normal_equations(y, c, nrm, beta, backend: str | None = "auto"):
    """:func:`_normal_equations_reference` on the numpy backend, else its C kernel (same arguments and
    results)."""
    if geometry_backend(backend) == "numpy":
        return _normal_equations_reference(y, c, nrm, beta)
    B = y.shape[0]
    centre, H, g, L = np.empty((B, 3)), np.empty((B, 6, 6)), np.empty((B, 6)), np.empty(B)
    _cgeometry().normal_equations(np.ascontiguousarray(y, dtype=np.float64), np.ascontiguousarray(c, dtype=np.float64),
                                  np.ascontiguousarray(nrm, dtype=np.float64), float(beta), centre, H, g, L)
    return centre, H, g, L


def _gauss_newton_step(y: np.ndarray, c: np.ndarray, nrm: np.ndarray, beta: float = 0.0, damping: float = 1e-9,
                       backend: str | None = "numpy"):
    """Batched damped Gauss-Newton step for residuals r = (y - c)·n about each batch's centroid, plus
    ``beta`` times the point-to-point residuals y - c; ``damping`` is the Levenberg-Marquardt weight, a
    fraction of the mean eigenvalue of the (scaled) normal matrix.

    The point-to-point share matters for open patches: point-to-plane alone lets a sheet slide along a
    cylinder or off the edge of a patch for free when the correspondences are nearest vertices.

    y, c, nrm : (B, m, 3); returns rotation vectors (B, 3), translations (B, 3), centres (B, 3) and the
    predicted decrease (B,) of the mean squared residual if the step is taken. ``backend``: of the normal
    equations (the rest is numpy).
    """
    centre, H, g, L = _normal_equations(y, c, nrm, beta, backend)
    # solve in (ω L, τ), L the nodes' rms radius, so rotation and translation weigh alike; the damping
    # keeps the step finite along directions the target does not fix (a plane's slide, a sphere's turn)
    L = L + 1e-300
    D = np.empty((len(L), 6))
    D[:, :3] = L[:, None]
    D[:, 3:] = 1.0
    Hs = H / (D[:, :, None] * D[:, None, :])
    gs = g / D
    lam = damping / 6.0 * np.trace(Hs, axis1=1, axis2=2) + 1e-12
    Hs_d = Hs + lam[:, None, None] * _EYE6
    step = -np.linalg.solve(Hs_d, gs[..., None])[..., 0]
    # predicted decrease of (1/m) sum r^2 (the Gauss-Newton model), used to stop without another query
    gain = -(2.0 * np.einsum("bi,bi->b", gs, step) + np.einsum("bi,bij,bj->b", step, Hs, step)) / y.shape[1]
    step = step / D
    return step[:, :3], step[:, 3:], centre, gain


_EYE6 = np.eye(6)


def _compose(R, t, w, tau, centre):
    """New pose after rotating by w about ``centre`` and translating by tau (batched)."""
    dR = rotation_matrix(w)
    R_new = dR @ R
    t_new = np.einsum("bij,bj->bi", dR, t - centre) + centre + tau
    return R_new, t_new


def _step_and_compose(y, c, nrm, R, t, beta: float, damping: float = 1e-9, points=None, backend: str | None = "auto"):
    """:func:`_gauss_newton_step` then :func:`_compose`: numpy, or on the C backend one compiled call
    (``_cgeometry.step_compose``, the translation of :func:`_step_compose_loop`).

    y, c, nrm (B, m, 3), R (B, 3, 3), t (B, 3) float; points (k, 3) float, optional. Returns the new
    R (B, 3, 3) and t (B, 3), the predicted decrease (B,), the norms (B,) of the rotation vector and of
    the translation, and ``points`` moved to every new pose (B, k, 3) (None without ``points``).
    """
    if geometry_backend(backend) == "numpy":
        w, tau, centre, gain = _gauss_newton_step(y, c, nrm, beta=beta, damping=damping)
        R_new, t_new = _compose(R, t, w, tau, centre)
        moved = None if points is None else np.einsum("bij,mj->bmi", R_new, points) + t_new[:, None, :]
        return R_new, t_new, gain, np.linalg.norm(w, axis=1), np.linalg.norm(tau, axis=1), moved
    B = y.shape[0]
    R_new, t_new, gain, wn, tn = np.empty((B, 3, 3)), np.empty((B, 3)), np.empty(B), np.empty(B), np.empty(B)
    xs = np.zeros((0, 3)) if points is None else np.ascontiguousarray(points, dtype=np.float64)
    moved = np.empty((B, len(xs), 3))
    f64 = np.float64
    _cgeometry().step_compose(np.ascontiguousarray(y, dtype=f64), np.ascontiguousarray(c, dtype=f64),
                              np.ascontiguousarray(nrm, dtype=f64), float(beta), float(damping),
                              np.ascontiguousarray(R, dtype=f64), np.ascontiguousarray(t, dtype=f64), R_new, t_new, gain,
                              wn, tn, xs, moved)
    return R_new, t_new, gain, wn, tn, None if points is None else moved


def _exact_step(x, R, t, d, c, beta: float, damping: float, backend: str | None = "auto"):
    """One step of the exact stage from the pose R (3, 3), t (3,) where the nodes x (Q, 3) have exact
    distances d (Q,) and closest points c (Q, 3). Returns the new R, t, the nodes y (Q, 3) moved there,
    the predicted decrease and the norms of the rotation vector and of the translation: numpy, or on the C
    backend one compiled call (``_cgeometry.exact_step``, the translation of :func:`_exact_step_loop`)."""
    if geometry_backend(backend) == "numpy":
        yk = x @ R.T + t
        with np.errstate(invalid="ignore", divide="ignore"):
            nrm = np.where((d > 1e-12)[:, None], (yk - c) / d[:, None], 0.0)
        w, tau, centre, gain = _gauss_newton_step(yk[None], c[None], nrm[None], beta=beta, damping=damping)
        R_new, t_new = _compose(R[None], t[None], w, tau, centre)
        return (R_new[0], t_new[0], x @ R_new[0].T + t_new[0], float(gain[0]), float(np.linalg.norm(w)),
                float(np.linalg.norm(tau)))
    f64 = np.float64
    x = np.ascontiguousarray(x, dtype=f64)
    R_new, t_new, y = np.empty((3, 3)), np.empty(3), np.empty_like(x)
    gain, wn, tn = _cgeometry().exact_step(x, np.ascontiguousarray(R, dtype=f64), np.ascontiguousarray(t, dtype=f64),
                                           np.ascontiguousarray(d, dtype=f64), np.ascontiguousarray(c, dtype=f64),
                                           float(beta), float(damping), R_new, t_new, y)
    return R_new, t_new, y, gain, wn, tn


def register(points, target: Target, *, initial=None, global_search: bool = True, in_plane: bool | None = None,
             axial: bool | None = None,
             coarse_points: int = 32, coarse_iterations: int = 6, select_points: int | None = None, max_iterations: int = 20,
             tol: float = 1e-7, rtol: float = 1e-6, backend: str | None = None) -> Registration:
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
            R, t, _, _, _, y = _step_and_compose(y, c.reshape(B, m, 3), nrm.reshape(B, m, 3), R, t, beta=_BETA,
                                                 points=xs, backend=be)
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
        R, t, gain, wn, tn, _ = _step_and_compose(y, c, nrm, R, t, beta=_BETA, backend=be)
        # the model's cost after the step (its cost now less the predicted decrease) scores the poses
        # below without another nearest-vertex query
        e = y - c
        score = (np.einsum("bmi,bmi->bm", e, nrm) ** 2 + _BETA * (e * e).sum(axis=2)).mean(axis=1) - gain
        if wn.max() < 1e-4 and tn.max() < 1e-4 * size:
            break
    if B > 1:
        # only poses about as good as the best go on to the (dearer) exact stage; their nearest vertices'
        # faces (from just before the step) seed the exact search
        top = np.argsort(score, kind="stable")[:max(_EXACT_SURVIVORS, n_cand // 12)]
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
        ds, _, fs = target.closest_fast(y[:, sub].reshape(-1, 3), hint=None if hint is None else hint[:, sub].ravel(),
                                        backend=be)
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
        R, t, y, gain, wn, tn = _exact_step(x, Rk, tk, dk, ck, beta, mu, backend=be)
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
    return Registration(rotation=Rf, translation=tk, points=x @ Rk.T + tk, distance=dk, closest=ck,
                        face=fk, rms=float(np.sqrt(cost)), iterations=it, candidate=candidate,
                        n_candidates=n_cand)


def register_reference(points, target: Target, n_starts: int = 24, iterations: int = 60) -> tuple[np.ndarray, np.ndarray, float]:
    """Slow, plain reference: point-to-point ICP with exact closest points and Kabsch/SVD updates, from
    every principal-axes candidate plus rotations spread over SO(3) about the centroid, keeping the
    pose of least mean squared distance. For tests.

    Returns
    -------
    rotation : (3, 3) float
    translation : (3,) float
    mean_squared : float
    """
    x = as_points(points, "simulated nodes")
    R0, t0 = initial_poses(x, target, in_plane=True)
    mu = x.mean(axis=0)
    starts = [(R, t) for R, t in zip(R0, t0)]
    # a deterministic spread of extra rotations (golden-spiral axes, several angles)
    for i in range(n_starts):
        z = 1 - 2 * (i + 0.5) / n_starts
        phi = i * math.pi * (3 - math.sqrt(5))
        axis = np.array([math.sqrt(1 - z * z) * math.cos(phi), math.sqrt(1 - z * z) * math.sin(phi), z])
        R = rotation_matrix(axis * (math.pi * (i % 4 + 1) / 4))
        starts.append((R, target.centroid - R @ mu))
    best = (None, None, math.inf)
    for R, t in starts:
        for _ in range(iterations):
            y = x @ R.T + t
            _, c, _ = target.closest(y)
            # Kabsch: best rotation of x onto its closest points c
            mx, mc = x.mean(axis=0), c.mean(axis=0)
            H = (x - mx).T @ (c - mc)
            u, _, vt = np.linalg.svd(H)
            D = np.diag([1.0, 1.0, np.sign(np.linalg.det(vt.T @ u.T))])
            R = vt.T @ D @ u.T
            t = mc - R @ mx
        d = target.distance(x @ R.T + t)
        ms = float(np.mean(d * d))
        if ms < best[2]:
            best = (R, t, ms)
    return best
