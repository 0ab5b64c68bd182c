"""blockpattern.py
---------------
The symbolic side of the block LDLᵀ (the ``"block"`` backend of :mod:`solver.numerics.linsolve`), done once per
topology: :class:`BlockPattern` takes the free-DOF numbering and the CSC pattern of the tangent, groups its
entries into 3 × 3 node blocks, orders the node graph (AMD, or CHOLMOD's nested dissection on big sheets), and
computes the elimination tree, the factor's column counts and the split of the tree for two threads. The
passes are the C extension's (``solver/_ckernels.c``) with numpy versions as their oracles; which optional
libraries are present (:func:`have_cholmod`, :func:`have_qdldl`, :func:`have_block`) is asked here too.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from .. import backend as backend_choice


#: From this many nodes the block factorization orders the node graph by CHOLMOD's nested dissection (when
#: scikit-sparse is installed) instead of AMD: on several-blocks sheets 10 % fewer flops at 41x41 (3.5k nodes;
#: refactor 33.8 against 37.7 ms) and 28 % at 60x60 (118 against 159 ms); no gain at 21x21 (1k nodes).
BLOCK_ND_MIN_NODES = 2000


#: From this many nodes the block factorization runs the two halves of the elimination tree below its top
#: separator (the nested dissection's first cut) on two threads, then the separator's rows: the same
#: arithmetic in the same order, so the factor is bit for bit the sequential one. The separator's rows carry
#: about 40 % of the block updates at 41 x 41 and 60 x 60, so the gain is bounded near 1.4 x (docs/solver.md;
#: measured inside solves in benchmarks/results/ldl_threads.md).
BLOCK_THREADS_MIN_NODES = 2000


def subtree_split(etree: np.ndarray, min_share: float = 0.1) -> tuple[int, int] | None:
    """Rows (0, s) and (s, e) that can be factored at the same time, the rows from e on after both; or None.

    ``etree`` (n,) int64, an elimination tree (every parent after its child, -1 at roots). Row k of the
    up-looking factorization reads only rows of its own subtree, so the two runs are independent when no node
    of (0, s) has its parent in (s, e): for each s the largest such e is the smallest parent at or beyond s of
    the nodes before s. The s that maximises the smaller run is taken (after a nested dissection: the two
    halves below the top separator, which is the tail). None when that run would hold less than
    ``min_share`` of the rows.
    """
    import heapq

    n = len(etree)
    best, best_s, best_e = 0, 0, 0
    heap: list = []
    for s in range(1, n):
        p = int(etree[s - 1])
        heapq.heappush(heap, p if p >= 0 else n)
        while heap[0] < s:
            heapq.heappop(heap)
        e = heap[0]
        run = min(s, e - s)
        if run > best:
            best, best_s, best_e = run, s, e
    if best < max(1, min_share * n):
        return None
    return best_s, best_e


def have_cholmod() -> bool:
    """True when scikit-sparse's CHOLMOD wrapper imports."""
    try:
        import sksparse.cholmod  # noqa: F401
    except ImportError:
        return False
    return True


def have_qdldl() -> bool:
    try:
        import qdldl  # noqa: F401
    except ImportError:
        return False
    return True


def ckernels():
    """The C extension (solver._ckernels), which the block factorization needs; RuntimeError where not built."""
    c = backend_choice.extension("_ckernels")
    if c is None:
        raise RuntimeError("the block factorization needs the C extension solver._ckernels (pip install -e . builds it)")
    return c


def have_block() -> bool:
    """True when the node-block LDLᵀ can run: the C extension is built and the default backend is C
    (:func:`solver.backend.resolve`; ``SNAGSTUDIO_BACKEND=numpy`` turns it off)."""
    return backend_choice.default() == "c"


_AMD = []  # [amd_l_order of QDLDL's extension module, or None], looked up on first use


def _qdldl_amd():
    """SuiteSparse's ``amd_l_order`` as compiled into QDLDL's extension module (ctypes), or None.

    ``qdldl.Solver`` calls exactly this function (``amd_l_order(n, Ap, Ai, P, NULL, NULL)``: default
    controls) on the upper-triangular pattern it is given, then factors numerically; calling it directly
    gives the same permutation for a fraction of the time.
    """
    if not _AMD:
        fn = None
        try:
            import ctypes

            import qdldl

            fn = ctypes.CDLL(qdldl.__file__).amd_l_order
            fn.restype = ctypes.c_int64
            fn.argtypes = [ctypes.c_int64] + [ctypes.c_void_p] * 5
        except (ImportError, OSError, AttributeError):
            fn = None
        _AMD.append(fn)
    return _AMD[0]


def entry_nodes_numpy(free_of: np.ndarray, indptr: np.ndarray, indices: np.ndarray):
    """NumPy version of :func:`entry_nodes` (its test oracle): row node, column node, row component,
    column component (nnz,) int64 of every entry of the free-DOF CSC pattern."""
    free_of = np.asarray(free_of, dtype=np.int64)
    nf = len(indptr) - 1
    ok = free_of >= 0
    dof = np.flatnonzero(ok)
    node_of = np.empty(nf, dtype=np.int64)
    comp_of = np.empty(nf, dtype=np.int64)
    node_of[free_of[ok]], comp_of[free_of[ok]] = np.divmod(dof, 3)
    rows = np.asarray(indices, dtype=np.int64)
    cols = np.repeat(np.arange(nf, dtype=np.int64), np.diff(indptr))
    return node_of[rows], node_of[cols], comp_of[rows], comp_of[cols]


def entry_slots_numpy(pinv, na, nb, pr, pc, blk):
    """NumPy version of :func:`entry_slots` (its test oracle): ``dst``, ``dst_sym`` (nnz,) int64."""
    a, b = pinv[na], pinv[nb]
    swap = a > b
    p_, q_ = np.where(swap, pc, pr), np.where(swap, pr, pc)
    dst = blk * 9 + p_ * 3 + q_
    dst_sym = np.where((a == b) & (p_ != q_), blk * 9 + q_ * 3 + p_, -1)
    return dst, dst_sym


def _i64(a) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=np.int64)


def entry_nodes(free_of: np.ndarray, indptr: np.ndarray, indices: np.ndarray):
    """Row node, column node, row component, column component (nnz,) int64 of every entry of a free-DOF CSC
    pattern (``indptr`` (nf + 1,), ``indices`` (nnz,)) from the free index ``free_of`` (3 n,) of every DOF (-1
    fixed): one C pass (:func:`entry_nodes_numpy` is the same with numpy gathers)."""
    free_of, indptr, indices = _i64(free_of), _i64(indptr), _i64(indices)
    out = [np.empty(len(indices), dtype=np.int64) for _ in range(4)]
    ckernels().entry_nodes(free_of, indptr, indices, *out)
    return tuple(out)


def entry_slots(pinv, na, nb, pr, pc, blk):
    """``dst`` and ``dst_sym`` of :class:`BlockPattern` (nnz,) int64 from the entries' nodes and components, the
    inverse node permutation and the block of every entry (one C pass; :func:`entry_slots_numpy`)."""
    dst, dst_sym = np.empty(len(na), dtype=np.int64), np.empty(len(na), dtype=np.int64)
    ckernels().entry_slots(*(_i64(a) for a in (pinv, na, nb, pr, pc, blk)), dst, dst_sym)
    return dst, dst_sym


def block_pattern(n: int, a: np.ndarray, b: np.ndarray, sorted_rows: bool = False):
    """Upper block pattern of the node pairs (a[e], b[e]) of every matrix entry (nnz,), each node's diagonal added.

    Returns Ap (n + 1,), Ai (nA,) (block column hi = max(a, b); the diagonal first, then the rows lo = min(a, b) in
    first-seen order, or sorted with ``sorted_rows``), blk (nnz,) the block of every entry, diag (n,) the block of
    every node's diagonal, all int64. O(nnz + n) in C, no sort; :func:`block_pattern_numpy` is its oracle.
    """
    a, b = _i64(a), _i64(b)
    if len(a) != len(b) or (len(a) and (min(a.min(), b.min()) < 0 or max(a.max(), b.max()) >= n)):
        raise ValueError(f"block_pattern: node pairs must lie in [0, {n})")
    Ap = np.empty(n + 1, dtype=np.int64)
    Ai = np.empty(len(a) + n, dtype=np.int64)
    blk, diag = np.empty(len(a), dtype=np.int64), np.empty(n, dtype=np.int64)
    nA = ckernels().block_pattern(int(n), a, b, 1 if sorted_rows else 0, Ap, Ai, blk, diag)
    return Ap, Ai[:nA].copy(), blk, diag


def block_pattern_numpy(n: int, a: np.ndarray, b: np.ndarray):
    """NumPy version of :func:`block_pattern` (rows in first-seen order; its test oracle)."""
    a, b = _i64(a), _i64(b)
    hi, lo = np.maximum(a, b), np.minimum(a, b)
    order = np.argsort(hi, kind="stable")  # the entries column by column, in their order within a column
    diag_keys = np.arange(n, dtype=np.int64) * (n + 1)
    keys = np.concatenate([diag_keys, hi[order] * n + lo[order]])  # diagonals first: seen before any entry
    uniq, first, inv = np.unique(keys, return_index=True, return_inverse=True)
    col = uniq // n
    rank = np.lexsort((first, col))  # blocks by column, then by first sighting
    block_of = np.empty(len(uniq), dtype=np.int64)
    block_of[rank] = np.arange(len(uniq))
    Ap = np.zeros(n + 1, dtype=np.int64)
    np.cumsum(np.bincount(col, minlength=n), out=Ap[1:])
    Ai = (uniq % n)[rank]
    blk = np.empty(len(a), dtype=np.int64)
    blk[order] = block_of[inv.reshape(-1)[n:]]
    return Ap, Ai, blk, block_of[inv.reshape(-1)[:n]]


def etree_counts(Ap: np.ndarray, Ai: np.ndarray):
    """Elimination tree (n,) int64 (-1 at roots) and the block counts (n,) int64 of the columns of L, from the upper
    block pattern ``Ap`` (n + 1,), ``Ai`` (QDLDL's etree, in C)."""
    Ap, Ai = _i64(Ap), _i64(Ai)
    n = len(Ap) - 1
    etree, Lnz = np.empty(n, dtype=np.int64), np.empty(n, dtype=np.int64)
    ckernels().etree_counts(Ap, Ai, etree, Lnz)
    return etree, Lnz


class BlockPattern:
    """Topology-only part of the node-block LDLᵀ: ordering, block pattern, elimination tree, value maps.

    Built once per mesh topology and support (cached beside the assembler), shared read-only by every
    :class:`Factor` of that topology.

    Parameters
    ----------
    free_of : (3 n_nodes,) int
        Free index of every node DOF (x, y, z of node i at 3 i .. 3 i + 2), -1 where fixed
        (``Assembler.free_of``). Free DOFs of one node must be numbered in component order.
    indptr, indices : (n_free + 1,) int, (nnz,) int
        Upper-triangle CSC pattern of the free-DOF matrix.

    Attributes
    ----------
    n : int
        Nodes (block rows).
    perm : (n,) int64
        Elimination order of the nodes (AMD on the node graph).
    Ap, Ai : block CSC pattern of P K Pᵀ's upper triangle, every diagonal block present.
    etree, Lp : elimination tree and column pointers of L.
    split : (s, e) or None
        Rows of two independent sets of subtrees (0, s) and (s, e), factored on two threads (:func:`subtree_split`).
    dst, dst_sym : (nnz,) int64
        Flat position in the (nA, 3, 3) block values of every CSC entry, and of its mirror inside a
        diagonal block (-1 elsewhere).
    ones : (k,) int64
        Flat positions of the diagonal entries of fixed DOFs (held at 1: the fixed DOF decouples).
    pos : (n_free,) int64
        The (permuted node k, component c) slot, index 3 k + c, of every free DOF: the solve scatters
        ``b`` into those slots and gathers the solution from them.
    """

    def __init__(self, free_of: np.ndarray, indptr: np.ndarray, indices: np.ndarray):
        free_of = np.asarray(free_of, dtype=np.int64)
        if free_of.ndim != 1 or len(free_of) % 3:
            raise ValueError(f"free_of must list 3 DOFs per node, got shape {free_of.shape}")
        n = len(free_of) // 3
        nf = len(indptr) - 1
        ok = free_of >= 0
        v = free_of[ok]
        if len(v) != nf or (nf and int(v.max()) >= nf) or not np.all(np.bincount(v, minlength=nf) == 1):
            raise ValueError(f"free_of must number the {nf} free DOFs 0..{nf - 1} once each")
        self.indptr, self.indices = indptr, indices
        self.n = n
        na, nb, pr, pc = entry_nodes(free_of, indptr, indices)
        self.perm = self._order(n, na, nb)
        pinv = np.empty(n, dtype=np.int64)
        pinv[self.perm] = np.arange(n)
        self.Ap, self.Ai, blk, diag_blk = block_pattern(n, pinv[na], pinv[nb])
        self.nA = len(self.Ai)
        # K[r, c] = K[c, r]: the entry lands at (p, q) of block (min, max), transposed when a > b
        self.dst, self.dst_sym = entry_slots(pinv, na, nb, pr, pc, blk)
        take = free_of.reshape(n, 3)[self.perm].reshape(-1)  # free DOF at (permuted node, component), -1 fixed
        fixed_k, fixed_c = np.nonzero(take.reshape(n, 3) < 0)
        self.ones = diag_blk[fixed_k] * 9 + fixed_c * 4
        self.etree, Lnz = etree_counts(self.Ap, self.Ai)
        self.Lp = np.zeros(n + 1, dtype=np.int64)
        np.cumsum(Lnz, out=self.Lp[1:])
        self.pos = np.empty(nf, dtype=np.int64)
        free_at = np.flatnonzero(take >= 0)
        self.pos[take[free_at]] = free_at
        self.split = subtree_split(self.etree) if n >= BLOCK_THREADS_MIN_NODES else None

    @staticmethod
    def _order(n: int, na: np.ndarray, nb: np.ndarray) -> np.ndarray:
        """Elimination order of the node graph: CHOLMOD's nested dissection from ``BLOCK_ND_MIN_NODES`` nodes
        when scikit-sparse is installed, else AMD (QDLDL's own ``amd_l_order``, called directly on the sorted
        upper node pattern: the permutation ``qdldl.Solver(G).factors()[2]`` hands back, without QDLDL's
        numeric factorization of G); :meth:`_order_reference` otherwise (and as the oracle)."""
        if not (n >= BLOCK_ND_MIN_NODES and have_cholmod()):
            amd = _qdldl_amd()
            if amd is not None:
                Gp, Gi, _, _ = block_pattern(n, na, nb, sorted_rows=True)
                P = np.empty(n, dtype=np.int64)
                if amd(n, Gp.ctypes.data, Gi.ctypes.data, P.ctypes.data, None, None) >= 0:  # AMD_OK(_BUT_JUMBLED)
                    return P
        return BlockPattern._order_reference(n, na, nb)

    @staticmethod
    def _order_reference(n: int, na: np.ndarray, nb: np.ndarray) -> np.ndarray:
        """:meth:`_order` through SciPy and ``qdldl.Solver`` (AMD on a node Laplacian + I); RCM without qdldl."""
        Gp, Gi, _, _ = block_pattern_numpy(n, na, nb)
        vals = np.full(len(Gi), -1.0)
        off = np.ones(len(Gi), dtype=bool)
        off[Gp[:-1]] = False  # the diagonal leads every column
        deg = np.diff(Gp) - 1 + np.bincount(Gi[off], minlength=n)
        vals[Gp[:-1]] = deg + 1.0  # diagonally dominant: QDLDL's numeric pass meets no zero pivot
        G = sp.csc_matrix((vals, Gi, Gp), shape=(n, n))
        G.sort_indices()
        if n >= BLOCK_ND_MIN_NODES and have_cholmod():
            from sksparse.cholmod import analyze

            return np.asarray(analyze(G.T.tocsc(), ordering_method="nesdis").P(), dtype=np.int64)
        if have_qdldl():
            import qdldl

            return np.asarray(qdldl.Solver(G, upper=True).factors()[2], dtype=np.int64)
        from scipy.sparse.csgraph import reverse_cuthill_mckee

        return np.asarray(reverse_cuthill_mckee((G + G.T).tocsr(), symmetric_mode=True), dtype=np.int64)

    def matches(self, A: sp.csc_matrix) -> bool:
        """True when ``A`` has the pattern this was built for."""
        if A.indptr is self.indptr and A.indices is self.indices:
            return True
        return np.array_equal(A.indptr, self.indptr) and np.array_equal(A.indices, self.indices)
