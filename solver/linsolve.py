"""linsolve.py
---------------
Sparse symmetric factorization of the free-DOF tangent stiffness, reused across Newton iterations.

The sparsity pattern is fixed per topology, so the fill-reducing ordering and symbolic analysis are
done once and every ``refactor`` redoes only the numeric factorization.

Backends (see ``benchmarks/results/linsolve.md`` for the measurements behind the choice):

``"cholmod"``
    CHOLMOD (SuiteSparse, through scikit-sparse; optional extra ``snagstudio[fast]``): supernodal LLᵀ
    with BLAS-3 kernels, one symbolic analysis per topology. The tangent stiffness is often slightly
    indefinite near limit points, where LLᵀ breaks down; that refactor then falls back to CHOLMOD's
    simplicial LDLᵀ (its own analysis, also done once), so an indefinite K still gives the same Newton
    step as before (up to roundoff) and ``positive_definite`` tells the caller what was met.
``"qdldl"``
    QDLDL's LDLᵀ with its AMD ordering done once. Fastest on small sheets (no supernode overhead).
    It flags exact zero pivots only: its pivots are readable only through an O(nnz L) copy, so a
    singular K whose last pivot is roundoff-sized factors "ok" (with finite, huge steps).
``"superlu"``
    SciPy's SuperLU on the full matrix, from scratch every time: the last resort, and the fallback of
    the others on a zero pivot.

``backend="auto"`` takes CHOLMOD from ``CHOLMOD_MIN_DOF`` free DOFs up when scikit-sparse imports,
QDLDL otherwise.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

BACKENDS = ("auto", "cholmod", "qdldl", "superlu")

#: Below this many free DOFs ``"auto"`` keeps QDLDL: at 741 DOF (9x9 sheet) it takes 0.8 ms where
#: CHOLMOD's supernodal overhead costs 1.3-3 ms (benchmarks/results/linsolve.md). Whole solves, which meet
#: indefinite tangents (LLᵀ fails, then LDLᵀ), put the crossover higher: with CHOLMOD the 21x21 sheet (3k DOF)
#: took 1.56 s against 0.99 s with QDLDL, 31x31 (6.6k DOF) 3.8 s against 2.6 s, 41x41 (10.6k DOF) 5.6 s
#: against 11.6 s (quiet machine, several-blocks sheets).
CHOLMOD_MIN_DOF = 8000

#: CHOLMOD's fill-reducing ordering: its nested dissection (METIS bisections + constrained AMD). On
#: these 2D sheets it needs the fewest flops (41x41: 238 Mflop vs METIS 240, AMD 265; 60x60: 761 vs
#: 769, 1043) and analyses faster than plain METIS; the analysis is paid once per topology.
CHOLMOD_ORDERING = "nesdis"


def have_cholmod() -> bool:
    """True when scikit-sparse's CHOLMOD wrapper imports."""
    try:
        import sksparse.cholmod  # noqa: F401
    except ImportError:
        return False
    return True


def _have_qdldl() -> bool:
    try:
        import qdldl  # noqa: F401
    except ImportError:
        return False
    return True


def upper_to_lower_map(upper_csc: sp.csc_matrix) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pattern of the lower triangle Uᵀ in CSC, and where its values sit in ``upper_csc.data``.

    CHOLMOD (through scikit-sparse) reads the lower triangle. The map is topology-only: computed once,
    every refactor is then one gather ``upper.data[take]``. Explicit zeros are kept (a flat sheet has
    exact zeros where a curved one has not; the pattern must not change between iterations).

    Parameters
    ----------
    upper_csc : (n, n) scipy.sparse.csc_matrix, float64
        Upper triangle incl. diagonal, nnz entries.

    Returns
    -------
    indptr : (n + 1,) int32
    indices : (nnz,) int32
        CSC pattern of the lower triangle, rows sorted within each column.
    take : (nnz,) int64
        ``lower.data = upper_csc.data[take]``.
    """
    n = upper_csc.shape[0]
    rows = upper_csc.indices.astype(np.int64)
    cols = np.repeat(np.arange(n, dtype=np.int64), np.diff(upper_csc.indptr))
    # lower column = upper row; within it, rows (= upper columns) ascending
    take = np.lexsort((cols, rows))
    indptr = np.zeros(n + 1, dtype=np.int64)
    np.cumsum(np.bincount(rows, minlength=n), out=indptr[1:])
    return indptr.astype(np.int32), cols[take].astype(np.int32), take


def upper_to_lower_reference(upper_csc: sp.csc_matrix) -> sp.csc_matrix:
    """Slow, obvious oracle for :func:`upper_to_lower_map`: SciPy's transpose (keeps explicit zeros)."""
    lower = upper_csc.T.tocsc()
    lower.sort_indices()
    return lower


def symmetric_full(upper_csc: sp.csc_matrix) -> sp.csc_matrix:
    """Full symmetric matrix U + Uᵀ − diag(U) (n, n) CSC from its upper triangle."""
    return (upper_csc + sp.triu(upper_csc, k=1, format="csc").T).tocsc()


def dense_solve_reference(upper_csc: sp.csc_matrix, b: np.ndarray) -> np.ndarray:
    """Slow, obvious oracle for :meth:`Factor.solve`: dense LAPACK solve of the full symmetric matrix.

    Parameters
    ----------
    upper_csc : (n, n) scipy.sparse.csc_matrix, float64
    b : (n,) float64

    Returns
    -------
    (n,) float64
    """
    U = upper_csc.toarray()
    A = U + np.triu(U, 1).T
    return np.linalg.solve(A, b)


def _singular_pivots(d: np.ndarray) -> bool:
    """True when pivots ``d`` (n,) float64 hold a non-finite value or one at roundoff level of a zero.

    Roundoff leaves an exactly singular matrix a last pivot of about n·eps·max|d| (measured on a path
    Laplacian: 3e-15 at n = 40, 3e-14 at n = 400); a real stiffness is far from that (~1e-5 for the
    sheets), so n·eps relative is the line.
    """
    a = np.abs(d)
    if not np.all(np.isfinite(a)):
        return True
    return bool(a.min() <= len(a) * np.finfo(float).eps * a.max())


class Factor:
    """Factorization of the symmetric free-DOF tangent stiffness K, reused across refactors.

    Parameters
    ----------
    upper_csc : (n, n) scipy.sparse.csc_matrix, float64
        Upper triangle of K incl. the diagonal. Every later ``refactor`` must pass the same pattern
        (indptr, indices); a different one is detected and re-analysed.
    backend : {"auto", "cholmod", "qdldl", "superlu"}
        ``"auto"``: CHOLMOD from ``CHOLMOD_MIN_DOF`` DOFs when installed, else QDLDL. Asking for a
        missing backend falls back the same way (QDLDL, then SuperLU).

    Attributes
    ----------
    ok : bool
        The last refactor produced a usable factorization (False: singular; ``solve`` must not be used).
    positive_definite : bool or None
        True when the last refactor's Cholesky (LLᵀ) succeeded, False when it met a non-positive pivot
        (the step then comes from LDLᵀ), None when the backend does not tell (QDLDL, SuperLU).
    backend : str
        The backend chosen for this topology.
    used : str
        What produced the current factorization: ``"cholmod-llt"``, ``"cholmod-ldlt"``, ``"qdldl"``,
        ``"superlu"``, or ``""`` when not ok.
    """

    def __init__(self, upper_csc: sp.csc_matrix, backend: str = "auto"):
        if backend not in BACKENDS:
            raise ValueError(f"unknown linear-solver backend {backend!r}; choose from {list(BACKENDS)}")
        self._check(upper_csc)
        n = upper_csc.shape[0]
        if backend == "auto":
            backend = "cholmod" if n >= CHOLMOD_MIN_DOF else "qdldl"
        if backend == "cholmod" and not have_cholmod():
            backend = "qdldl"
        if backend == "qdldl" and not _have_qdldl():
            backend = "superlu"
        self.backend = backend
        self._pattern = None
        self.ok = False
        self.positive_definite: bool | None = None
        self.used = ""
        self.refactor(upper_csc)

    # ------------------------------------------------------------------ topology-only work
    @staticmethod
    def _check(upper_csc) -> None:
        if not sp.issparse(upper_csc) or upper_csc.format != "csc":
            raise ValueError(f"tangent stiffness must be a scipy.sparse CSC matrix, got {type(upper_csc).__name__}"
                             + (f" ({upper_csc.format})" if sp.issparse(upper_csc) else ""))
        n, m = upper_csc.shape
        if n != m:
            raise ValueError(f"tangent stiffness must be square, got shape {upper_csc.shape}")
        if upper_csc.dtype != np.float64:
            raise ValueError(f"tangent stiffness must be float64, got {upper_csc.dtype}")

    def _same_pattern(self, A: sp.csc_matrix) -> bool:
        if self._pattern is None:
            return False
        indptr, indices, shape = self._pattern
        if A.shape != shape:
            return False
        if A.indptr is indptr and A.indices is indices:  # the assembler hands out the same arrays
            return True
        return np.array_equal(A.indptr, indptr) and np.array_equal(A.indices, indices)

    def _analyse(self, A: sp.csc_matrix) -> None:
        """Symbolic work for a new pattern: ordering, analysis, value maps."""
        self._pattern = (A.indptr, A.indices, A.shape)
        self._qd = None
        self._llt = self._ldlt = None
        if self.backend == "cholmod":
            from sksparse.cholmod import analyze

            ip, ix, self._take = upper_to_lower_map(A)
            self._lower = sp.csc_matrix((A.data[self._take], ix, ip), shape=A.shape)
            self._llt = analyze(self._lower, mode="supernodal", ordering_method=CHOLMOD_ORDERING)

    # ------------------------------------------------------------------ numeric work
    def refactor(self, upper_csc: sp.csc_matrix) -> bool:
        """Numeric factorization of a new K with the analysed pattern; returns ``self.ok``.

        Raises
        ------
        ValueError
            Not a square float64 CSC matrix, or it holds NaN/inf (the factorization is left unchanged).
        """
        self._check(upper_csc)
        if not np.all(np.isfinite(upper_csc.data)):
            bad = int(np.flatnonzero(~np.isfinite(upper_csc.data))[0])
            col = int(np.searchsorted(upper_csc.indptr, bad, side="right") - 1)
            raise ValueError(f"tangent stiffness holds a non-finite entry at row {upper_csc.indices[bad]}, column {col}")
        if not self._same_pattern(upper_csc):
            self._analyse(upper_csc)
        self._lu = None
        self.positive_definite = None
        self.used = ""
        if self.backend == "cholmod" and self._cholmod(upper_csc):
            return self._done()
        if self.backend == "qdldl" and self._qdldl(upper_csc):
            return self._done()
        return self._done(self._superlu(upper_csc))

    def _done(self, ok: bool = True) -> bool:
        self.ok = bool(ok)
        if not self.ok:
            self.used = ""
        return self.ok

    def _cholmod(self, A: sp.csc_matrix) -> bool:
        from sksparse.cholmod import CholmodNotPositiveDefiniteError, analyze

        self._lower.data = A.data[self._take]
        try:
            self._llt.cholesky_inplace(self._lower)
            self.positive_definite = True
        except CholmodNotPositiveDefiniteError:
            self.positive_definite = False
        if self.positive_definite:
            # a singular K can pass LLᵀ with a roundoff-level last pivot (~n·eps); its step would be
            # garbage, so it counts as singular. D() is an O(nnz L) copy: ~2% of the factorization
            if _singular_pivots(self._llt.D()):
                self.positive_definite = False
                return False
            self.used = "cholmod-llt"
            return True
        # indefinite (or singular): LDLᵀ without pivoting, like QDLDL; its analysis is done once, the
        # first time it is needed (many paths never leave the positive definite region)
        if self._ldlt is None:
            self._ldlt = analyze(self._lower, mode="simplicial", ordering_method=CHOLMOD_ORDERING)
        try:
            self._ldlt.cholesky_inplace(self._lower)
        except CholmodNotPositiveDefiniteError:  # zero pivot in this ordering
            return False
        # CHOLMOD flags only exact zero pivots; one at roundoff level is a zero too (singular K)
        if _singular_pivots(self._ldlt.D()):
            return False
        self.used = "cholmod-ldlt"
        return True

    def _qdldl(self, A: sp.csc_matrix) -> bool:
        import qdldl

        try:
            if self._qd is None:
                self._qd = qdldl.Solver(A, upper=True)
            else:
                self._qd.update(A, upper=True)
        except (ValueError, RuntimeError):  # zero pivot (singular in QDLDL's ordering): update raises
            # ValueError, the first factorization RuntimeError
            self._qd = None
            return False
        self.used = "qdldl"
        return True

    def _superlu(self, A: sp.csc_matrix) -> bool:
        try:
            lu = spla.splu(symmetric_full(A))
        except RuntimeError:  # exactly singular
            return False
        # SuperLU pivots: a numerically singular matrix can pass with a ~0 pivot and give inf/NaN
        if _singular_pivots(lu.U.diagonal()):
            return False
        self._lu = lu
        self.used = "superlu"
        return True

    def solve(self, b: np.ndarray) -> np.ndarray:
        """K⁻¹ b for (n,) float64 ``b``; (n,) float64.

        Raises
        ------
        ValueError
            The last refactor failed (``ok`` is False) or ``b`` has the wrong length.
        """
        if not self.ok:
            raise ValueError("no factorization: the last refactor failed (singular tangent stiffness)")
        b = np.asarray(b, dtype=np.float64)
        n = self._pattern[2][0]
        if b.shape != (n,):
            raise ValueError(f"right-hand side must have shape ({n},), got {b.shape}")
        if self.used == "cholmod-llt":
            return self._llt(b)
        if self.used == "cholmod-ldlt":
            return self._ldlt(b)
        if self.used == "qdldl":
            return self._qd.solve(b)
        return self._lu.solve(b)
