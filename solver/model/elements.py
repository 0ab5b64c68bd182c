"""elements.py
---------------
Bar and hinge element kernels, batched over all elements.

Hinges follow Liu & Paulino (2017), "Nonlinear mechanics of non-rigid origami: an efficient
computational approach", Proc. R. Soc. A 473: 20170348, and reuse its symbols: a hinge has nodes
(i, j, k, l); the rotation axis is the edge j–k; triangles (i, j, k) and (j, k, l);

    r_ij = x_i - x_j,   r_kj = x_k - x_j,   r_kl = x_k - x_l,
    m = r_ij × r_kj,    n = r_kj × r_kl,
    θ = atan2(|r_kj| (m · r_kl), m · n)  mod 2π      (flat = π)

The atan2 form replaces the paper's ``sign(m·r_kl) arccos(m̂·n̂)``, which loses accuracy near flat
hinges (docs/model.md, "Self-morphing"). The gradient is Liu & Paulino's eq. (A.9)-(A.12); the Hessian is the exact
derivative of that gradient, written out with the same symbols (checked against finite differences
in tests/test_elements.py).

Bars store energy in the length change, ½ K_A (L − L0)² (docs/model.md, "Self-morphing"), not in a Green–Lagrange strain.

Every kernel takes ``x : (n_nodes, 3) float`` and an element connectivity array and returns
per-element values; assembly into global vectors and matrices is in :mod:`solver.numerics.assembly`.
"""

from __future__ import annotations

import numpy as np

TWO_PI = 2.0 * np.pi


def _dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise dot product of (n, 3) arrays -> (n,)."""
    return np.einsum("ij,ij->i", a, b)


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise cross product of (n, 3) arrays (np.cross is slow for small last axes)."""
    a0, a1, a2 = a[:, 0], a[:, 1], a[:, 2]
    b0, b1, b2 = b[:, 0], b[:, 1], b[:, 2]
    return np.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], axis=1)


_SKEW_POS = np.array([1, 2, 3, 5, 6, 7])
_SKEW_SRC = np.array([2, 1, 2, 0, 1, 0])
_SKEW_SIGN = np.array([-1.0, 1.0, 1.0, -1.0, -1.0, 1.0])


def _skew(v: np.ndarray) -> np.ndarray:
    """(n, 3) -> (n, 3, 3) cross-product matrices [v]x with [v]x w = v × w."""
    S = np.zeros((len(v), 9))
    S[:, _SKEW_POS] = v[:, _SKEW_SRC] * _SKEW_SIGN
    return S.reshape(-1, 3, 3)


def _outer(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    return u[:, :, None] * v[:, None, :]


# ----------------------------------------------------------------------------------------- bars
def bar_lengths(x: np.ndarray, bars: np.ndarray) -> np.ndarray:
    """Bar lengths.

    Parameters
    ----------
    x : (n_nodes, 3) float
    bars : (n_bars, 2) int

    Returns
    -------
    L : (n_bars,) float
    """
    return np.linalg.norm(x[bars[:, 1]] - x[bars[:, 0]], axis=1)


def bar_energy(x: np.ndarray, bars: np.ndarray, L0: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Energy ½ K (L − L0)² of every bar, (n_bars,) float."""
    return 0.5 * K * (bar_lengths(x, bars) - L0) ** 2


def bar_force_stiffness(
    x: np.ndarray,
    bars: np.ndarray,
    L0: np.ndarray,
    K: np.ndarray,
    stiffness: bool = True,
    N_geometric: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray | None]:
    """Internal force and tangent stiffness of every bar.

    Parameters
    ----------
    x : (n_nodes, 3) float
    bars : (n_bars, 2) int
    L0 : (n_bars,) float
        Rest lengths.
    K : (n_bars,) float
        Axial stiffness K_A, so the bar force is N = K (L − L0).
    N_geometric : (n_bars,) float, optional
        Bar forces to use in the geometric part N/L (I − u uᵀ) of the stiffness instead of N at ``x``
        (the mixed Newton tangent of :mod:`solver.morph`); the force ``f`` is always the one at ``x``.

    Returns
    -------
    f : (n_bars, 6) float
        dΠ/dx for the bar's DOFs (node 0 xyz, node 1 xyz).
    Ke : (n_bars, 6, 6) float or None
        d²Π/dx².
    """
    d = x[bars[:, 1]] - x[bars[:, 0]]
    L = np.linalg.norm(d, axis=1)
    u = d / L[:, None]
    N = K * (L - L0)  # bar force
    f = np.concatenate([-N[:, None] * u, N[:, None] * u], axis=1)
    if not stiffness:
        return f, None
    uu = u[:, :, None] * u[:, None, :]
    eye = np.eye(3)[None]
    Ng = N if N_geometric is None else N_geometric
    H = K[:, None, None] * uu + (Ng / L)[:, None, None] * (eye - uu)
    Ke = np.zeros((len(bars), 6, 6))
    Ke[:, :3, :3] = H
    Ke[:, 3:, 3:] = H
    Ke[:, :3, 3:] = -H
    Ke[:, 3:, :3] = -H
    return f, Ke


# --------------------------------------------------------------------------------------- hinges
def dihedral_angle(x: np.ndarray, hinges: np.ndarray) -> np.ndarray:
    """Dihedral angle θ ∈ [0, 2π) of every hinge (flat = π).

    Parameters
    ----------
    x : (n_nodes, 3) float
    hinges : (n_hinges, 4) int
        Nodes (i, j, k, l); the axis is j–k.

    Returns
    -------
    theta : (n_hinges,) float
    """
    xi, xj, xk, xl = (x[hinges[:, c]] for c in range(4))
    r_ij, r_kj, r_kl = xi - xj, xk - xj, xk - xl
    m = _cross(r_ij, r_kj)
    n = _cross(r_kj, r_kl)
    return np.mod(np.arctan2(np.linalg.norm(r_kj, axis=1) * _dot(m, r_kl), _dot(m, n)), TWO_PI)


def dihedral_angle_naive(x: np.ndarray, hinge) -> float:
    """One hinge, Liu & Paulino's original arccos form (a test oracle away from flat)."""
    xi, xj, xk, xl = (np.asarray(x[h], dtype=float) for h in hinge)
    r_ij, r_kj, r_kl = xi - xj, xk - xj, xk - xl
    m, n = np.cross(r_ij, r_kj), np.cross(r_kj, r_kl)
    c = np.clip(m @ n / (np.linalg.norm(m) * np.linalg.norm(n)), -1.0, 1.0)
    s = 1.0 if m @ r_kl >= 0 else -1.0
    return float(np.mod(s * np.arccos(c), TWO_PI))


def dihedral_gradient_hessian(x: np.ndarray, hinges: np.ndarray, hessian: bool = True) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Dihedral angle, its gradient and (optionally) its Hessian for every hinge.

    Returns
    -------
    theta : (n_hinges,) float
    g : (n_hinges, 12) float
        dθ/dx for (x_i, x_j, x_k, x_l).
    H : (n_hinges, 12, 12) float or None
        d²θ/dx² (symmetric up to rounding).
    """
    xi, xj, xk, xl = (x[hinges[:, c]] for c in range(4))
    r_ij, r_kj, r_kl = xi - xj, xk - xj, xk - xl
    m = _cross(r_ij, r_kj)
    n = _cross(r_kj, r_kl)
    mm, nn = _dot(m, m), _dot(n, n)
    kj2 = _dot(r_kj, r_kj)
    kj = np.sqrt(kj2)
    theta = np.mod(np.arctan2(kj * _dot(m, r_kl), _dot(m, n)), TWO_PI)

    # Liu & Paulino (2017) eq. (A.9)-(A.12)
    A = _dot(r_ij, r_kj) / kj2
    B = _dot(r_kl, r_kj) / kj2
    g_i = (kj / mm)[:, None] * m
    g_l = -(kj / nn)[:, None] * n
    g_j = (A - 1.0)[:, None] * g_i - B[:, None] * g_l
    g_k = (B - 1.0)[:, None] * g_l - A[:, None] * g_i
    g = np.concatenate([g_i, g_j, g_k, g_l], axis=1)
    if not hessian:
        return theta, g, None

    # Exact derivative of the gradient. With the edge vectors a = r_ij, e = r_kj, b = r_kl:
    #   d/dx_i = d/da, d/dx_j = -d/da - d/de, d/dx_k = d/de + d/db, d/dx_l = -d/db.
    # g_i = |e| m/|m|², m = a × e, so d g_i = |e| (I/|m|² − 2 m mᵀ/|m|⁴) dm + m d|e|/|m|², and
    # (I/|m|² − 2 m mᵀ/|m|⁴)[v]x = [v]x/|m|² − 2 m ⊗ (m × v)/|m|⁴ (likewise for g_l with n = e × b).
    c_m, c_n = (kj / mm)[:, None, None], (kj / nn)[:, None, None]
    Sa, Se, Sb = _skew(r_ij), _skew(r_kj), _skew(r_kl)
    w_m, w_n = (2.0 * kj / mm**2)[:, None], (2.0 * kj / nn**2)[:, None]
    dgi_da = -c_m * Se + _outer(w_m * m, _cross(m, r_kj))
    dgi_de = c_m * Sa - _outer(w_m * m, _cross(m, r_ij)) + _outer(m / (mm * kj)[:, None], r_kj)
    dgl_db = -c_n * Se + _outer(w_n * n, _cross(n, r_kj))
    dgl_de = c_n * Sb - _outer(w_n * n, _cross(n, r_kl)) - _outer(n / (nn * kj)[:, None], r_kj)
    dA_da = r_kj / kj2[:, None]
    dA_de = r_ij / kj2[:, None] - (2.0 * A / kj2)[:, None] * r_kj
    dB_db = dA_da
    dB_de = r_kl / kj2[:, None] - (2.0 * B / kj2)[:, None] * r_kj

    A3, B3 = A[:, None, None], B[:, None, None]
    # blocks (d/da, d/de, d/db) of g_j = (A − 1) g_i − B g_l and g_k = (B − 1) g_l − A g_i
    gi_dA_a, gi_dA_e = _outer(g_i, dA_da), _outer(g_i, dA_de)
    gl_dB_e, gl_dB_b = _outer(g_l, dB_de), _outer(g_l, dB_db)
    dgj_da = (A3 - 1.0) * dgi_da + gi_dA_a
    dgj_de = (A3 - 1.0) * dgi_de + gi_dA_e - B3 * dgl_de - gl_dB_e
    dgj_db = -B3 * dgl_db - gl_dB_b
    dgk_da = -A3 * dgi_da - gi_dA_a
    dgk_de = (B3 - 1.0) * dgl_de + gl_dB_e - A3 * dgi_de - gi_dA_e
    dgk_db = (B3 - 1.0) * dgl_db + gl_dB_b

    H = np.zeros((len(hinges), 4, 3, 4, 3))
    for r, (da, de, db) in enumerate(
        (
            (dgi_da, dgi_de, None),
            (dgj_da, dgj_de, dgj_db),
            (dgk_da, dgk_de, dgk_db),
            (None, dgl_de, dgl_db),
        )
    ):
        if da is not None:
            H[:, r, :, 0] = da
            H[:, r, :, 1] = -da - de
        else:
            H[:, r, :, 1] = -de
        if db is not None:
            H[:, r, :, 2] = de + db
            H[:, r, :, 3] = -db
        else:
            H[:, r, :, 2] = de
    return theta, g, H.reshape(-1, 12, 12)


def hinge_energy(x: np.ndarray, hinges: np.ndarray, theta_sf: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Energy ½ K (θ − θ_SF)² of every hinge, (n_hinges,) float."""
    return 0.5 * K * (dihedral_angle(x, hinges) - theta_sf) ** 2


def hinge_force_stiffness(
    x: np.ndarray, hinges: np.ndarray, theta_sf: np.ndarray, K: np.ndarray, stiffness: bool = True
) -> tuple[np.ndarray, np.ndarray | None]:
    """Internal force (n_hinges, 12) and tangent stiffness (n_hinges, 12, 12) of every hinge."""
    theta, g, H = dihedral_gradient_hessian(x, hinges, hessian=stiffness)
    M = K * (theta - theta_sf)  # hinge moment
    f = M[:, None] * g
    if not stiffness:
        return f, None
    # Ke = K g gᵀ + M H, formed in place (these (n, 12, 12) passes dominate the kernel otherwise)
    H *= M[:, None, None]
    H += (K[:, None] * g)[:, :, None] * g[:, None, :]
    return f, H
