"""stability.py
----------------
Is an equilibrium of the bar & hinge model stable, and along which direction does it lose stability?

A rest shape is a *stable* equilibrium (docs/model.md, "Self-morphing"): a strict local minimum of Π on the free
DOFs, i.e. the tangent stiffness K there is positive definite. The functions here read that off a factorization
of K and find the lowest eigenpair where it is not; :mod:`solver.morph` uses them to switch branch.

* Inertia (Sylvester's law): the number of negative eigenvalues of K equals that of the pivots D of an LDLᵀ
  factorization K = L D Lᵀ. The block LDLᵀ of :mod:`solver.numerics.linsolve` keeps the inverse of its 3 × 3 pivot
  blocks, so the count costs one batched 3 × 3 eigenvalue call; CHOLMOD's LLᵀ succeeding means none.
* The lowest eigenpair: inverse iteration, x ← K⁻¹ x, reusing that factorization. It converges to the
  eigenvalue nearest zero, which near a critical point is the one that crossed it. Its start vector is fixed,
  so the result is the same bit for bit in every run and process.

References: Wriggers, *Nonlinear Finite Element Methods* (2008), the chapter on stability problems;
Wagner & Wriggers (1988), "A simple method for the calculation of postcritical branches".
"""

from __future__ import annotations

import math

import numpy as np
import scipy.sparse as sp

# scipy.linalg and scipy.sparse.linalg (0.4 s to import) are imported where used: only backends that do not
# report inertia need them, so a solve on the C backend never loads them

#: An eigenvalue of K counts as negative only below ``-NEGATIVE_EIGENVALUE · max |K_ii|``: far above roundoff
#: (about 1e-16 of the largest entry) and far below the lowest eigenvalues of the paper's weaves at their rest
#: shapes (1e-8 to 1e-6 of it).
NEGATIVE_EIGENVALUE = 1e-10

#: Free DOFs up to which a backend that does not report inertia (SuperLU) gets a dense eigenvalue check.
DENSE_MAX_DOF = 2500

_START_SEED = 20240521


def start_vector(n: int, which: int = 0) -> np.ndarray:
    """(n,) float64: a fixed pseudo-random unit vector (``which`` picks one of several), the same in every
    process: the start of inverse iteration and the sign convention of eigenvectors."""
    v = np.random.default_rng([_START_SEED, which, n]).standard_normal(n)
    return v / np.linalg.norm(v)


def negative_pivots(factor) -> int | None:
    """Number of negative eigenvalues of the matrix ``factor`` (a :class:`solver.numerics.linsolve.Factor`) holds,
    from its pivots; None where the backend does not give them (SuperLU)."""
    if not factor.ok:
        return None
    if factor.used == "block":
        dinv = factor._blk["Dinv"]
        return int(np.count_nonzero(np.linalg.eigvalsh(dinv) < 0.0))
    if factor.used == "cholmod-llt":
        return 0
    if factor.used == "cholmod-ldlt":
        return int(np.count_nonzero(factor._ldlt.D() < 0.0))
    if factor.used == "qdldl":
        return int(np.count_nonzero(factor._qd.factors()[1] < 0.0))
    return None


def symmetric_full(upper: sp.csc_matrix) -> sp.csr_matrix:
    """(n, n) CSR: the whole symmetric matrix of an upper-triangle CSC one."""
    return (upper + sp.triu(upper, k=1).T).tocsr()


def lowest_eigenpair(upper: sp.csc_matrix, factor, shift: float = 0.0, tol: float = 1e-9, max_iter: int = 200):
    """The eigenpair of K nearest ``-shift``, by inverse iteration on ``factor`` (the factorization of K + shift I).
    With K + shift I positive definite that is the lowest eigenpair of K.

    Parameters
    ----------
    upper : (n, n) scipy.sparse.csc_matrix, float64
        Upper triangle of the symmetric K.
    factor : solver.numerics.linsolve.Factor
        A successful factorization of K + shift I.
    shift : float
    tol : float
        Stop when ‖K v − μ v‖ ≤ tol · max |K_ii|.

    Returns
    -------
    mu : float
        The Rayleigh quotient vᵀ K v (v of unit length), an eigenvalue of K.
    v : (n,) float64
        Unit eigenvector, signed so that ``start_vector(n, 1) · v > 0``.
    iterations : int
    """
    K = symmetric_full(upper)
    scale = float(np.abs(upper.diagonal()).max())
    v = start_vector(K.shape[0])
    mu = math.nan
    it = 0
    for it in range(1, max_iter + 1):
        w = factor.solve(v)
        nw = float(np.linalg.norm(w))
        if not (math.isfinite(nw) and nw > 0.0):
            break
        v = w / nw
        Kv = K @ v
        mu = float(v @ Kv)
        if float(np.linalg.norm(Kv - mu * v)) <= tol * scale:
            break
    if float(start_vector(len(v), 1) @ v) < 0.0:
        v = -v
    return mu, v, it


def dense_lowest(upper: sp.csc_matrix) -> tuple[float, np.ndarray]:
    """(lowest eigenvalue, its unit eigenvector) of K from a dense solve: the fallback for backends that do not
    report inertia, and the tests' oracle."""
    import scipy.linalg as sla

    A = symmetric_full(upper).toarray()
    w, V = sla.eigh(A, subset_by_index=[0, 0])
    v = V[:, 0]
    if float(start_vector(len(v), 1) @ v) < 0.0:
        v = -v
    return float(w[0]), v


def sparse_lowest(upper: sp.csc_matrix) -> tuple[float, np.ndarray]:
    """(lowest eigenvalue, its unit eigenvector) of a large K by Lanczos (ARPACK, smallest algebraic), with a
    fixed start vector: the fallback for big weaves on backends that do not report inertia."""
    import scipy.sparse.linalg as spla

    K = symmetric_full(upper)
    w, V = spla.eigsh(K, k=1, which="SA", v0=start_vector(K.shape[0]), tol=1e-10, maxiter=20 * K.shape[0])
    v = V[:, 0]
    if float(start_vector(len(v), 1) @ v) < 0.0:
        v = -v
    return float(w[0]), v


def negative_threshold(upper: sp.csc_matrix) -> float:
    """The eigenvalue below which K counts as not positive definite (``-NEGATIVE_EIGENVALUE · max |K_ii|``)."""
    return -NEGATIVE_EIGENVALUE * float(np.abs(upper.diagonal()).max())
