"""align.py
------------
Least-squares rigid alignment of corresponding point sets (Kabsch 1976), used to compare rest shapes
that differ by a rigid motion (different supports, solver settings, mirror images).
"""

from __future__ import annotations

import numpy as np


def rigid_align(P, Q, allow_reflection: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Rotation R and translation t minimizing Σ |R p + t − q|².

    Parameters
    ----------
    P, Q : (n, 3) float
        Corresponding points; rows with a NaN in either are ignored.
    allow_reflection : bool
        Allow det R = −1 (an orthogonal map, for mirror-symmetry checks).

    Returns
    -------
    R : (3, 3) float
    t : (3,) float
    """
    P = np.asarray(P, dtype=np.float64)
    Q = np.asarray(Q, dtype=np.float64)
    if P.shape != Q.shape or P.ndim != 2 or P.shape[1] != 3:
        raise ValueError(f"rigid_align needs two (n, 3) arrays of equal shape, got {P.shape} and {Q.shape}")
    ok = np.isfinite(P).all(axis=1) & np.isfinite(Q).all(axis=1)
    if ok.sum() < 3:
        raise ValueError("rigid_align needs at least 3 finite corresponding points")
    P, Q = P[ok], Q[ok]
    cp, cq = P.mean(axis=0), Q.mean(axis=0)
    U, _, Vt = np.linalg.svd((P - cp).T @ (Q - cq))
    D = np.eye(3)
    if not allow_reflection and np.linalg.det(Vt.T @ U.T) < 0:
        D[2, 2] = -1.0
    R = Vt.T @ D @ U.T
    return R, cq - R @ cp


def aligned_distance(P, Q, allow_reflection: bool = False) -> np.ndarray:
    """(n,) float: distance of every point of P, rigidly aligned onto Q, to its partner (NaN rows stay NaN)."""
    R, t = rigid_align(P, Q, allow_reflection)
    return np.linalg.norm(np.asarray(P) @ R.T + t - np.asarray(Q), axis=1)
