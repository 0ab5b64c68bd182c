"""linsolve.py
-----------
Sparse symmetric factorization of the free-DOF tangent stiffness, reused across Newton iterations.

The sparsity pattern is fixed per topology, so the fill-reducing ordering and symbolic analysis are
done once and every ``refactor`` redoes only the numeric factorization.

Backends (see ``benchmarks/results/linsolve.md`` for the measurements behind the choice):

``"block"``
    LDLᵀ with 3 × 3 node blocks (``solver/_ckernels.c``: its symbolic passes, numeric factorization with short
    vectors and solves; only where that extension was built): QDLDL's up-looking algorithm on the node graph,
    ordered by AMD (QDLDL's, run on the node graph; CHOLMOD's nested
    dissection on big sheets when scikit-sparse is installed), symbolic analysis once
    per topology (:class:`~solver.numerics.blockpattern.BlockPattern`). It needs to know which DOFs form a node (``nodes=``); the
    solver passes that. Like QDLDL it does not pivot, except inside the 3 × 3 pivot blocks, which it
    inverts whole; unlike QDLDL it reads its pivots for free and flags roundoff-level ones.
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

``backend="auto"`` takes the block backend when the node structure is given and the C extension is built
(:mod:`solver.backend`), otherwise CHOLMOD from ``CHOLMOD_MIN_DOF`` free DOFs up when scikit-sparse imports,
QDLDL below: without a C compiler the tangent is factored by QDLDL (SuperLU where QDLDL meets a zero pivot).
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from .. import backend as backend_choice
from .blockpattern import BlockPattern, ckernels, have_block, have_cholmod, have_qdldl


BACKENDS = ("auto", "block", "cholmod", "qdldl", "superlu")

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


_HELPER = None  # the one helper thread of the block factorization, started on first use


def _helper():
    global _HELPER
    if _HELPER is None:
        from concurrent.futures import ThreadPoolExecutor

        _HELPER = ThreadPoolExecutor(max_workers=1, thread_name_prefix="snagstudio-ldl")
    return _HELPER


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


def symmetric_full(upper_csc: sp.csc_matrix) -> sp.csc_matrix:
    """Full symmetric matrix U + Uᵀ − diag(U) (n, n) CSC from its upper triangle."""
    return (upper_csc + sp.triu(upper_csc, k=1, format="csc").T).tocsc()


def _singular_pivots(d: np.ndarray) -> bool:
    """True when pivots ``d`` (n,) float64 hold a non-finite value or one at roundoff level of a zero.

    Roundoff leaves an exactly singular matrix a last pivot of about n·eps·max|d| (measured on a path
    Laplacian: 3e-15 at n = 40, 3e-14 at n = 400); a real stiffness is far from that (~1e-5 for the
    sheets), so n·eps relative is the line.
    """
    a = np.abs(d)
    if not np.all(np.isfinite(a)):
        return True
    return bool(a.min() <= len(a) * _EPS * a.max())


_EPS = float(np.finfo(float).eps)  # (np.finfo costs a call per use; refactor needs it every time)


class Factor:
    """Factorization of the symmetric free-DOF tangent stiffness K, reused across refactors.

    Parameters
    ----------
    upper_csc : (n, n) scipy.sparse.csc_matrix, float64
        Upper triangle of K incl. the diagonal. Every later ``refactor`` must pass the same pattern
        (indptr, indices); a different one is detected and re-analysed.
    backend : {"auto", "block", "cholmod", "qdldl", "superlu"}
        ``"auto"``: the node-block LDLᵀ when ``nodes`` is given and the C extension is built; else CHOLMOD from
        ``CHOLMOD_MIN_DOF`` DOFs when installed, else QDLDL. Asking for a missing backend falls back the
        same way (QDLDL, then SuperLU); ``"block"`` without ``nodes`` too.
    nodes : BlockPattern, optional
        Which DOFs form a node, with the block backend's symbolic analysis of this pattern (built once
        per topology and shared). A later ``refactor`` with another pattern leaves the block backend
        for the size-based choice.
    threads : int, optional
        Threads of the block factorization (1 or 2; :func:`solver.backend.threads`, whose default is
        ``SNAGSTUDIO_LDL_THREADS`` or the cores). Two are used from ``BLOCK_THREADS_MIN_NODES`` nodes.

    Attributes
    ----------
    ok : bool
        The last refactor produced a usable factorization (False: singular; ``solve`` must not be used).
    positive_definite : bool or None
        True when the last refactor's Cholesky (LLᵀ) succeeded, False when it met a non-positive pivot
        (the step then comes from LDLᵀ); for the block and QDLDL backends, whether all pivots (blocks) of
        D are positive definite (Sylvester: the inertia of K is that of D). None when the backend does not
        tell (SuperLU).
    backend : str
        The backend chosen for this topology.
    used : str
        What produced the current factorization: ``"block"``, ``"cholmod-llt"``, ``"cholmod-ldlt"``,
        ``"qdldl"``, ``"superlu"``, or ``""`` when not ok.
    kernel : str or None
        ``"c"`` for the block backend (its kernels are the C extension's), None for the other backends.
    """

    def __init__(self, upper_csc: sp.csc_matrix, backend: str = "auto", nodes: BlockPattern | None = None, threads: int | None = None):
        if backend not in BACKENDS:
            raise ValueError(f"unknown linear-solver backend {backend!r}; choose from {list(BACKENDS)}")
        if nodes is not None and not isinstance(nodes, BlockPattern):
            raise ValueError(f"nodes must be a BlockPattern, got {type(nodes).__name__}")
        self._check(upper_csc)
        self._nodes = nodes
        self.threads = backend_choice.threads(threads)
        if backend in ("auto", "block") and nodes is not None and have_block():
            backend = "block"  # (_analyse leaves it for the size-based choice if nodes is for another pattern)
        elif backend == "block":
            backend = "auto"
        self.backend = self._by_size(upper_csc.shape[0]) if backend == "auto" else self._available(backend)
        self._pattern = None
        self.kernel: str | None = None
        self.ok = False
        self.positive_definite: bool | None = None
        self.used = ""
        self.refactor(upper_csc)

    @property
    def nodes(self) -> BlockPattern | None:
        """The node-block pattern given (its ``Lp`` (n + 1,) gives the block factor's column counts), or None."""
        return self._nodes

    @classmethod
    def _by_size(cls, n: int) -> str:
        return cls._available("cholmod" if n >= CHOLMOD_MIN_DOF else "qdldl")

    @staticmethod
    def _available(backend: str) -> str:
        if backend == "cholmod" and not have_cholmod():
            backend = "qdldl"
        if backend == "qdldl" and not have_qdldl():
            backend = "superlu"
        return backend

    # ------------------------------------------------------------------ topology-only work
    @staticmethod
    def _check(upper_csc) -> None:
        # (the solver's own tangents are csc_matrix: the exact type test skips issparse's ABC check)
        if type(upper_csc) is not sp.csc_matrix and (not sp.issparse(upper_csc) or upper_csc.format != "csc"):
            raise ValueError(
                f"tangent stiffness must be a scipy.sparse CSC matrix, got {type(upper_csc).__name__}"
                + (f" ({upper_csc.format})" if sp.issparse(upper_csc) else "")
            )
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
        self._blk = None
        self._rows = None
        self._solve_args = None
        if self.backend == "block":
            if not self._nodes.matches(A):  # another topology: the node structure given is not its
                self.backend = self._by_size(A.shape[0])
            else:
                bp = self._nodes
                self.kernel = "c"
                ycols = 4  # the C kernel's work rows are 4-wide vectors
                self._blk = {
                    "Ab": np.zeros((bp.nA, 3, 3)),
                    "Li": np.zeros(bp.Lp[-1], dtype=np.int64),
                    "Lx": np.zeros((bp.Lp[-1], 3, 3)),
                    "Dinv": np.zeros((bp.n, 3, 3)),
                    "Y": np.zeros((bp.n, 3, ycols)),
                    "mark": np.zeros(bp.n, dtype=np.int64),
                    "yidx": np.zeros(bp.n, dtype=np.int64),
                    "ebuf": np.zeros(bp.n, dtype=np.int64),
                    "nxt": np.zeros(bp.n, dtype=np.int64),
                }
                self._blk["Ab"].reshape(-1)[bp.ones] = 1.0
                if bp.split is not None:  # the second thread's own work arrays
                    self._blk.update(
                        Y2=np.zeros((bp.n, 3, ycols)),
                        mark2=np.zeros(bp.n, dtype=np.int64),
                        yidx2=np.zeros(bp.n, dtype=np.int64),
                        ebuf2=np.zeros(bp.n, dtype=np.int64),
                    )
                # D⁻¹ again as 4-wide rows, where each call leaves sigma, dmax, pd; solve's work
                self._blk.update(D4=np.zeros((bp.n, 3, 4)), out=np.zeros(3), out2=np.zeros(3), out3=np.zeros(3), z=np.zeros((bp.n, 3)))
                w = self._blk
                # (the values' scatter: the pattern's arrays as addresses, once)
                self._scatter = (ckernels().scatter, (len(bp.dst), bp.dst.ctypes.data, bp.dst_sym.ctypes.data, w["Ab"].ctypes.data))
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
        same = self._same_pattern(upper_csc)
        if not (same and self.backend == "block"):  # (the block backend's copy below checks on its way)
            bad = np.flatnonzero(~np.isfinite(upper_csc.data))
            self._raise_non_finite(upper_csc, int(bad[0]) if len(bad) else -1)
        if not same:
            self._analyse(upper_csc)
        if self.backend == "block":
            # the values are copied into the blocks first; that pass finds a non-finite entry before the
            # factor itself is touched
            fn, fixed = self._scatter
            bad = fn(*fixed, np.ascontiguousarray(upper_csc.data))
            if bad >= 0:
                self._raise_non_finite(upper_csc, bad)
        self._lu = None
        self.positive_definite = None
        self.used = ""
        if self.backend == "block" and self._block(upper_csc):
            return self._done()
        if self.backend == "cholmod" and self._cholmod(upper_csc):
            return self._done()
        if self.backend == "qdldl" and self._qdldl(upper_csc):
            return self._done()
        return self._done(self._superlu(upper_csc))

    @staticmethod
    def _raise_non_finite(A: sp.csc_matrix, bad: int) -> None:
        """ValueError naming the first non-finite entry ``bad`` of ``A.data`` (nothing when ``bad`` is -1)."""
        if bad >= 0:
            col = int(np.searchsorted(A.indptr, bad, side="right") - 1)
            raise ValueError(f"tangent stiffness holds a non-finite entry at row {A.indices[bad]}, column {col}")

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

    def _rows_fn(self):
        """rows(k0, k1, part) -> (bad, sigma, dmax, pd): rows k0..k1-1 of the numeric factorization (``nxt`` set
        beforehand) by the chosen kernel; part 1 is the second thread's (its own work arrays), parts 0 and 2
        the first's (the kernel leaves each part's sigma, dmax, pd in its own ``out`` array)."""
        bp, w = self._nodes, self._blk
        common = (bp.Ap, bp.Ai, w["Ab"], bp.Lp, bp.etree, w["Li"], w["Lx"], w["Dinv"])
        work = [(w["Y"], w["mark"], w["yidx"], w["ebuf"], w["nxt"])]
        if "Y2" in w:
            work.append((w["Y2"], w["mark2"], w["yidx2"], w["ebuf2"], w["nxt"]))
        fn = ckernels().factor_rows
        # the arrays live as long as this pattern's work arrays: their addresses are taken once
        outs = [w["out"], w["out2"], w["out3"]]
        ptrs = [tuple(a.ctypes.data for a in common + (work[-1] if part == 1 else work[0]) + (w["D4"], outs[part])) for part in range(3)]

        def rows(k0, k1, part):
            bad = fn(k0, k1, *ptrs[part])
            out = outs[part]
            return bad, float(out[0]), float(out[1]), bool(out[2])

        return rows

    def _block(self, A: sp.csc_matrix) -> bool:
        """Numeric block LDLᵀ of ``A``, whose values ``refactor`` has already copied into the blocks."""
        bp, w = self._nodes, self._blk
        if self._rows is None:  # the same arrays at every refactor of this pattern: gathered once
            self._rows = self._rows_fn()
        rows = self._rows
        w["nxt"][:] = bp.Lp[:-1]
        if bp.split is not None and self.threads >= 2:
            s, e = bp.split
            other = _helper().submit(rows, s, e, 1)
            parts = [rows(0, s, 0), other.result()]
            if parts[0][0] < 0 and parts[1][0] < 0:  # the separator's rows, on the clean first work arrays
                parts.append(rows(e, bp.n, 2))
            bad = next((p[0] for p in parts if p[0] >= 0), -1)
            sigma = min(p[1] for p in parts)
            dmax = max(p[2] for p in parts)
            pd = all(p[3] for p in parts)
        else:
            bad, sigma, dmax, pd = rows(0, bp.n, 0)
        if bad >= 0:  # an exactly singular pivot block: clean the work arrays for the next refactor
            for key in ("Y", "Y2"):
                if key in w:
                    w[key][:] = 0.0
            for key in ("mark", "mark2"):
                if key in w:
                    w[key][:] = 0
            return False
        # roundoff leaves a singular K a pivot of ~ n eps max|D| (see _singular_pivots); sigma
        # underestimates the smallest singular value of a pivot block, so this errs on the safe side
        if not sigma > self._pattern[2][0] * _EPS * dmax:
            return False
        self.positive_definite = bool(pd)
        self.used = "block"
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
        # K = P L D Lᵀ Pᵀ with D diagonal: by Sylvester K's inertia is D's, as for the block LDLᵀ (factors()
        # copies L: about a tenth of the factorization's time)
        self.positive_definite = bool(np.all(self._qd.factors()[1] > 0.0))
        self.used = "qdldl"
        return True

    def _superlu(self, A: sp.csc_matrix) -> bool:
        try:
            import scipy.sparse.linalg as spla  # (imported here: only this fallback needs it)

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
        b = self._rhs(b)
        if self.used == "block":
            return self._solve_block(b, False)[0]
        return self._solve_other(b)

    def solve_finite(self, b: np.ndarray, negate: bool = False) -> np.ndarray | None:
        """:meth:`solve` (−K⁻¹ b with ``negate``), or None when the solution holds NaN or inf. The block
        backend checks and negates on the compiled pass that gathers the solution, saving the Newton loop
        two array operations per step."""
        b = self._rhs(b)
        if self.used == "block":
            x, finite = self._solve_block(b, negate)
            return x if finite else None
        x = self._solve_other(b)
        if not np.all(np.isfinite(x)):
            return None
        return -x if negate else x

    def _solve_block(self, b: np.ndarray, negate: bool) -> tuple[np.ndarray, bool]:
        """(x, all finite) of the block factor's solve (−x with ``negate``) (``b`` checked by :meth:`_rhs`)."""
        if self._solve_args is None:  # the pattern's arrays, as addresses, once
            bp, w = self._nodes, self._blk
            self._solve_args = (
                ckernels().solve_free,
                (
                    bp.n,
                    bp.Lp.ctypes.data,
                    w["Li"].ctypes.data,
                    w["Lx"].ctypes.data,
                    w["Dinv"].ctypes.data,
                    bp.pos.ctypes.data,
                    w["z"].ctypes.data,
                ),
            )
        fn, fixed = self._solve_args
        x = np.empty(len(b))
        return x, fn(*fixed, 1 if negate else 0, np.ascontiguousarray(b), x)

    def _rhs(self, b: np.ndarray) -> np.ndarray:
        """``b`` as (n,) float64, checked (ValueError when ``ok`` is False or the shape is wrong)."""
        if not self.ok:
            raise ValueError("no factorization: the last refactor failed (singular tangent stiffness)")
        b = np.asarray(b, dtype=np.float64)
        n = self._pattern[2][0]
        if b.shape != (n,):
            raise ValueError(f"right-hand side must have shape ({n},), got {b.shape}")
        return b

    def _solve_other(self, b: np.ndarray) -> np.ndarray:
        if self.used == "cholmod-llt":
            return self._llt(b)
        if self.used == "cholmod-ldlt":
            return self._ldlt(b)
        if self.used == "qdldl":
            return self._qd.solve(b)
        return self._lu.solve(b)
