"""icp.py
------
The steps of the registration (:mod:`solver.geometry.registration`): the point-to-plane normal equations of a
batch of poses (with a share β of point-to-point), the damped Gauss–Newton / Levenberg–Marquardt step about
the nodes' centre and the pose update, and the exact stage's step on point-to-surface distances.

Each is one compiled call (the C extension ``solver._cgeometry``, a line-by-line translation of the plain Python
:func:`_step_compose_loop` and :func:`_exact_step_loop`, which give the same bits); on the numpy backend the
batched numpy functions (:func:`_normal_equations_reference`, :func:`gauss_newton_step`, :func:`compose`) run,
also the compiled kernels' test oracle. Poses are (K, 3, 3) rotations and (K, 3) translations; lengths in mm.
"""

from __future__ import annotations

import math

import numpy as np

from ..backend import cgeometry as _cgeometry, geometry_backend


def rotation_matrix(rotvec) -> np.ndarray:
    """Rodrigues: (..., 3) rotation vectors → (..., 3, 3) rotation matrices."""
    w = np.asarray(rotvec, dtype=np.float64)
    th = np.linalg.norm(w, axis=-1)[..., None, None]
    K = np.zeros(w.shape[:-1] + (3, 3))
    K[..., 0, 1], K[..., 0, 2], K[..., 1, 2] = -w[..., 2], w[..., 1], -w[..., 0]
    K = K - np.swapaxes(K, -1, -2)
    with np.errstate(invalid="ignore", divide="ignore"):
        a = np.where(th > 1e-8, np.sin(th) / th, 1.0 - th**2 / 6.0)
        b = np.where(th > 1e-8, (1.0 - np.cos(th)) / th**2, 0.5 - th**2 / 24.0)
    return np.eye(3) + a * K + b * (K @ K)


def _normal_equations_reference(y: np.ndarray, c: np.ndarray, nrm: np.ndarray, beta: float):
    """The Gauss-Newton normal equations of :func:`gauss_newton_step`, batched numpy (the reference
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
        Hp = np.concatenate(
            [
                np.concatenate([Hrr, Hrt], axis=2),
                np.concatenate([np.swapaxes(Hrt, 1, 2), m * np.broadcast_to(np.eye(3), Hrr.shape)], axis=2),
            ],
            axis=1,
        )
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
    """One pose of :func:`gauss_newton_step` followed by :func:`compose`, written out (the C kernels'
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
    """:func:`gauss_newton_step` then :func:`compose` for every pose, in one pass (plain Python: the
    reference of ``_cgeometry.step_compose``).

    y, c, nrm (B, m, 3), R (B, 3, 3), t (B, 3) float in; new poses into R_out (B, 3, 3), t_out (B, 3);
    predicted decreases, |ω| and |τ| into gain, wn, tn (B,); the points xs (k, 3) moved to every new pose
    into y_out (B, k, 3) (k may be 0).
    """
    B, m = y.shape[0], y.shape[1]
    centre, H, g, L = np.empty((B, 3)), np.empty((B, 6, 6)), np.empty((B, 6)), np.empty(B)
    _normal_equations_loop(y, c, nrm, beta, centre, H, g, L)
    for b in range(B):
        gain[b], wn[b], tn[b] = _solve_compose_pose(H[b], g[b], L[b], centre[b], m, damping, R[b], t[b], R_out[b], t_out[b])
        for k in range(xs.shape[0]):
            for i in range(3):
                y_out[b, k, i] = xs[k, 0] * R_out[b, i, 0] + xs[k, 1] * R_out[b, i, 1] + xs[k, 2] * R_out[b, i, 2] + t_out[b, i]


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


def normal_equations(y, c, nrm, beta, backend: str | None = "auto"):
    """:func:`_normal_equations_reference` on the numpy backend, else its C kernel (same arguments and
    results)."""
    if geometry_backend(backend) == "numpy":
        return _normal_equations_reference(y, c, nrm, beta)
    B = y.shape[0]
    centre, H, g, L = np.empty((B, 3)), np.empty((B, 6, 6)), np.empty((B, 6)), np.empty(B)
    _cgeometry().normal_equations(
        np.ascontiguousarray(y, dtype=np.float64),
        np.ascontiguousarray(c, dtype=np.float64),
        np.ascontiguousarray(nrm, dtype=np.float64),
        float(beta),
        centre,
        H,
        g,
        L,
    )
    return centre, H, g, L


def gauss_newton_step(
    y: np.ndarray, c: np.ndarray, nrm: np.ndarray, beta: float = 0.0, damping: float = 1e-9, backend: str | None = "numpy"
):
    """Batched damped Gauss-Newton step for residuals r = (y - c)·n about each batch's centroid, plus
    ``beta`` times the point-to-point residuals y - c; ``damping`` is the Levenberg-Marquardt weight, a
    fraction of the mean eigenvalue of the (scaled) normal matrix.

    The point-to-point share matters for open patches: point-to-plane alone lets a sheet slide along a
    cylinder or off the edge of a patch for free when the correspondences are nearest vertices.

    y, c, nrm : (B, m, 3); returns rotation vectors (B, 3), translations (B, 3), centres (B, 3) and the
    predicted decrease (B,) of the mean squared residual if the step is taken. ``backend``: of the normal
    equations (the rest is numpy).
    """
    centre, H, g, L = normal_equations(y, c, nrm, beta, backend)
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


def compose(R, t, w, tau, centre):
    """New pose after rotating by w about ``centre`` and translating by tau (batched)."""
    dR = rotation_matrix(w)
    R_new = dR @ R
    t_new = np.einsum("bij,bj->bi", dR, t - centre) + centre + tau
    return R_new, t_new


def step_and_compose(y, c, nrm, R, t, beta: float, damping: float = 1e-9, points=None, backend: str | None = "auto"):
    """:func:`gauss_newton_step` then :func:`compose`: numpy, or on the C backend one compiled call
    (``_cgeometry.step_compose``, the translation of :func:`_step_compose_loop`).

    y, c, nrm (B, m, 3), R (B, 3, 3), t (B, 3) float; points (k, 3) float, optional. Returns the new
    R (B, 3, 3) and t (B, 3), the predicted decrease (B,), the norms (B,) of the rotation vector and of
    the translation, and ``points`` moved to every new pose (B, k, 3) (None without ``points``).
    """
    if geometry_backend(backend) == "numpy":
        w, tau, centre, gain = gauss_newton_step(y, c, nrm, beta=beta, damping=damping)
        R_new, t_new = compose(R, t, w, tau, centre)
        moved = None if points is None else np.einsum("bij,mj->bmi", R_new, points) + t_new[:, None, :]
        return R_new, t_new, gain, np.linalg.norm(w, axis=1), np.linalg.norm(tau, axis=1), moved
    B = y.shape[0]
    R_new, t_new, gain, wn, tn = np.empty((B, 3, 3)), np.empty((B, 3)), np.empty(B), np.empty(B), np.empty(B)
    xs = np.zeros((0, 3)) if points is None else np.ascontiguousarray(points, dtype=np.float64)
    moved = np.empty((B, len(xs), 3))
    f64 = np.float64
    _cgeometry().step_compose(
        np.ascontiguousarray(y, dtype=f64),
        np.ascontiguousarray(c, dtype=f64),
        np.ascontiguousarray(nrm, dtype=f64),
        float(beta),
        float(damping),
        np.ascontiguousarray(R, dtype=f64),
        np.ascontiguousarray(t, dtype=f64),
        R_new,
        t_new,
        gain,
        wn,
        tn,
        xs,
        moved,
    )
    return R_new, t_new, gain, wn, tn, None if points is None else moved


def exact_step(x, R, t, d, c, beta: float, damping: float, backend: str | None = "auto"):
    """One step of the exact stage from the pose R (3, 3), t (3,) where the nodes x (Q, 3) have exact
    distances d (Q,) and closest points c (Q, 3). Returns the new R, t, the nodes y (Q, 3) moved there,
    the predicted decrease and the norms of the rotation vector and of the translation: numpy, or on the C
    backend one compiled call (``_cgeometry.exact_step``, the translation of :func:`_exact_step_loop`)."""
    if geometry_backend(backend) == "numpy":
        yk = x @ R.T + t
        with np.errstate(invalid="ignore", divide="ignore"):
            nrm = np.where((d > 1e-12)[:, None], (yk - c) / d[:, None], 0.0)
        w, tau, centre, gain = gauss_newton_step(yk[None], c[None], nrm[None], beta=beta, damping=damping)
        R_new, t_new = compose(R[None], t[None], w, tau, centre)
        return (R_new[0], t_new[0], x @ R_new[0].T + t_new[0], float(gain[0]), float(np.linalg.norm(w)), float(np.linalg.norm(tau)))
    f64 = np.float64
    x = np.ascontiguousarray(x, dtype=f64)
    R_new, t_new, y = np.empty((3, 3)), np.empty(3), np.empty_like(x)
    gain, wn, tn = _cgeometry().exact_step(
        x,
        np.ascontiguousarray(R, dtype=f64),
        np.ascontiguousarray(t, dtype=f64),
        np.ascontiguousarray(d, dtype=f64),
        np.ascontiguousarray(c, dtype=f64),
        float(beta),
        float(damping),
        R_new,
        t_new,
        y,
    )
    return R_new, t_new, y, gain, wn, tn
