"""Compiled bodies of the node-block LDLᵀ backend of :mod:`solver.linsolve` (imported only with numba).

K is factored as P K Pᵀ = (I + L) D (I + L)ᵀ with 3 × 3 blocks: one block row and column per mesh node
(its x, y, z DOFs), L strictly block-lower, D block-diagonal. The algorithm is QDLDL's up-looking LDLᵀ
(Stellato et al., the OSQP solver's factorization) with every scalar replaced by a 3 × 3 block: row k
of L comes from a sparse triangular solve whose pattern is the reach of column k of K in the
elimination tree. Working on blocks does the same arithmetic as the scalar code but pays one indirect
index per 27 multiply-adds instead of one per multiply-add, which is where the time of a small sparse
factorization goes.

Block storage: ``Ab`` (nA, 3, 3) holds the blocks K[Ai[p], k] of the permuted upper block pattern
(``Ap``, ``Ai``: CSC by block column k, rows Ai[p] ≤ k, the diagonal block included and stored full);
``Lx`` (nL, 3, 3) the blocks L[Li[q], c] of block column c in ``Lp[c]:Lp[c+1]``; ``Dinv`` (n, 3, 3).
"""

import numpy as np
from numba import njit

#: Fused multiply-adds only (LLVM's ``contract``; no reassociation or other fast-math): the block updates are
#: chains of a·b + c, and contracting them took the 9 x 9 GA pattern's factorization from 281 to 223 µs
#: (same matrix, medians of 7 interleaved runs), with the same accuracy (‖K x − b‖ / ‖b‖ 5e-14).
_CONTRACT = {"contract"}


@njit(cache=True, nogil=True)
def block_pattern(n, a, b):
    """Upper block pattern of the node pairs (a[e], b[e]) of every matrix entry, each node's diagonal added.

    Returns Ap (n + 1,), Ai (nA,) (block column hi = max(a, b), rows lo = min(a, b) in first-seen order:
    the factorization does not need them sorted), blk (nnz,) the block of every entry, diag (n,) the
    block of every node's diagonal. O(nnz + n), no sort.
    """
    nnz = len(a)
    count = np.zeros(n + 1, np.int64)
    for e in range(nnz):
        count[max(a[e], b[e]) + 1] += 1
    for j in range(n):
        count[j + 1] += count[j]
    by_col = np.empty(nnz, np.int64)  # entries bucketed by block column
    fill = count[:n].copy()
    for e in range(nnz):
        j = max(a[e], b[e])
        by_col[fill[j]] = e
        fill[j] += 1
    where = np.full(n, -1, np.int64)  # block of (row, current column), valid where seen[row] == column
    seen = np.full(n, -1, np.int64)
    Ap = np.zeros(n + 1, np.int64)
    Ai = np.empty(nnz + n, np.int64)
    blk = np.empty(nnz, np.int64)
    diag = np.empty(n, np.int64)
    nA = 0
    for j in range(n):
        Ap[j] = nA
        Ai[nA] = j
        diag[j] = nA
        seen[j] = j
        where[j] = nA
        nA += 1
        for t in range(count[j], count[j + 1]):
            e = by_col[t]
            i = min(a[e], b[e])
            if seen[i] != j:
                seen[i] = j
                where[i] = nA
                Ai[nA] = i
                nA += 1
            blk[e] = where[i]
    Ap[n] = nA
    return Ap, Ai[:nA].copy(), blk, diag


@njit(cache=True, nogil=True)
def etree_counts(n, Ap, Ai):
    """Elimination tree (n,) int64 (-1 at roots) and block counts of the columns of L (n,) int64."""
    work = np.zeros(n, np.int64)
    Lnz = np.zeros(n, np.int64)
    etree = np.full(n, -1, np.int64)
    for j in range(n):
        work[j] = j
        for p in range(Ap[j], Ap[j + 1]):
            i = Ai[p]
            while work[i] != j:
                if etree[i] == -1:
                    etree[i] = j
                Lnz[i] += 1
                work[i] = j
                i = etree[i]
    return etree, Lnz


@njit(cache=True, nogil=True)
def scatter(data, dst, dst_sym, Ab):
    """Ab.flat[dst] = data and, inside diagonal blocks, the mirrored entries Ab.flat[dst_sym] = data.

    ``dst``, ``dst_sym`` (nnz,) int64: flat positions in ``Ab`` of every entry of the upper CSC data
    (``dst_sym`` -1 where the entry is not an off-diagonal entry of a diagonal block). Returns the index of
    the first entry that is NaN or infinite, -1 if none (the check rides on the pass that reads them all).
    """
    flat = Ab.reshape(-1)
    for e in range(len(data)):
        v = data[e]
        if not np.isfinite(v):
            return e
        flat[dst[e]] = v
        s = dst_sym[e]
        if s >= 0:
            flat[s] = v
    return -1


@njit(cache=True, nogil=True)
def factor(n, Ap, Ai, Ab, Lp, etree, Li, Lx, Dinv, Y, mark, yidx, ebuf, nxt):
    """Numeric block LDLᵀ into ``Li``, ``Lx`` and the inverse pivot blocks ``Dinv`` (D itself is not kept:
    the solves need only its inverse, and its checks are reduced here).

    Returns (bad, sigma, dmax, pd): ``bad`` -1, or the block whose pivot block is exactly singular or not
    finite (the work arrays ``Y``, ``mark`` are then left dirty); ``sigma`` min over the pivot blocks of
    |det D_k| / ‖D_k‖_F², a lower estimate of their smallest singular value; ``dmax`` max |D| entry;
    ``pd`` all pivot blocks positive definite (leading minors), i.e. K is (Sylvester's law of inertia).
    """
    for k in range(n):
        nxt[k] = Lp[k]
    return factor_rows(0, n, Ap, Ai, Ab, Lp, etree, Li, Lx, Dinv, Y, mark, yidx, ebuf, nxt)


@njit(cache=True, nogil=True, fastmath=_CONTRACT)
def factor_rows(k0, k1, Ap, Ai, Ab, Lp, etree, Li, Lx, Dinv, Y, mark, yidx, ebuf, nxt):
    """Rows k0 .. k1 - 1 of :func:`factor` (``nxt`` initialised to ``Lp[:-1]`` before the first call).

    Row k reads only the rows of its reach, all in its elimination subtree, and appends to their columns:
    rows of disjoint subtrees can run at the same time (two threads, each with its own ``Y``, ``mark``,
    ``yidx``, ``ebuf``; the GIL is released), the same arithmetic in the same order as one pass.
    Returns (bad, sigma, dmax, pd) over these rows.
    """
    Dk = np.zeros((3, 3))
    sigma = np.inf
    dmax = 0.0
    pd = True
    for k in range(k0, k1):
        nnzY = 0
        for p in range(Ap[k], Ap[k + 1]):
            b = Ai[p]
            if b == k:
                for r in range(3):
                    for c in range(3):
                        Dk[r, c] = Ab[p, r, c]
                continue
            for r in range(3):
                for c in range(3):
                    Y[b, r, c] = Ab[p, r, c]
            if mark[b] == 0:
                # climb the elimination tree to the first marked node: that path, reversed, is the
                # next stretch of the topological order of the reach
                mark[b] = 1
                ebuf[0] = b
                nE = 1
                nx = etree[b]
                while nx != -1 and nx < k:
                    if mark[nx] == 1:
                        break
                    mark[nx] = 1
                    ebuf[nE] = nx
                    nE += 1
                    nx = etree[nx]
                while nE > 0:
                    nE -= 1
                    yidx[nnzY] = ebuf[nE]
                    nnzY += 1
        for ii in range(nnzY - 1, -1, -1):
            c = yidx[ii]
            # y = D_c L[k, c]ᵀ is final: push it into the rows below c, then L[k, c] = yᵀ D_c⁻¹
            y00 = Y[c, 0, 0]
            y01 = Y[c, 0, 1]
            y02 = Y[c, 0, 2]
            y10 = Y[c, 1, 0]
            y11 = Y[c, 1, 1]
            y12 = Y[c, 1, 2]
            y20 = Y[c, 2, 0]
            y21 = Y[c, 2, 1]
            y22 = Y[c, 2, 2]
            for q in range(Lp[c], nxt[c]):
                m = Li[q]
                for r in range(3):
                    l0 = Lx[q, r, 0]
                    l1 = Lx[q, r, 1]
                    l2 = Lx[q, r, 2]
                    Y[m, r, 0] -= l0 * y00 + l1 * y10 + l2 * y20
                    Y[m, r, 1] -= l0 * y01 + l1 * y11 + l2 * y21
                    Y[m, r, 2] -= l0 * y02 + l1 * y12 + l2 * y22
            t = nxt[c]
            Li[t] = k
            for r in range(3):
                a0 = Y[c, 0, r]
                a1 = Y[c, 1, r]
                a2 = Y[c, 2, r]
                for s in range(3):
                    Lx[t, r, s] = a0 * Dinv[c, 0, s] + a1 * Dinv[c, 1, s] + a2 * Dinv[c, 2, s]
            for r in range(3):
                l0 = Lx[t, r, 0]
                l1 = Lx[t, r, 1]
                l2 = Lx[t, r, 2]
                Dk[r, 0] -= l0 * y00 + l1 * y10 + l2 * y20
                Dk[r, 1] -= l0 * y01 + l1 * y11 + l2 * y21
                Dk[r, 2] -= l0 * y02 + l1 * y12 + l2 * y22
            nxt[c] = t + 1
            for r in range(3):
                for s in range(3):
                    Y[c, r, s] = 0.0
            mark[c] = 0
        # 3 x 3 pivot block: inverse by cofactors (no pivoting inside: it is inverted whole)
        a, b_, c_ = Dk[0, 0], Dk[0, 1], Dk[0, 2]
        d, e, f = Dk[1, 0], Dk[1, 1], Dk[1, 2]
        g, h, i_ = Dk[2, 0], Dk[2, 1], Dk[2, 2]
        C00 = e * i_ - f * h
        C01 = f * g - d * i_
        C02 = d * h - e * g
        det = a * C00 + b_ * C01 + c_ * C02
        if det == 0.0 or not np.isfinite(det):
            return k, 0.0, 0.0, False
        fro = 0.0
        for r in range(3):
            for s in range(3):
                fro += Dk[r, s] * Dk[r, s]
                if abs(Dk[r, s]) > dmax:
                    dmax = abs(Dk[r, s])
        if abs(det) / fro < sigma:
            sigma = abs(det) / fro
        if not (a > 0.0 and a * e - b_ * d > 0.0 and det > 0.0):
            pd = False
        inv = 1.0 / det
        Dinv[k, 0, 0] = C00 * inv
        Dinv[k, 0, 1] = (c_ * h - b_ * i_) * inv
        Dinv[k, 0, 2] = (b_ * f - c_ * e) * inv
        Dinv[k, 1, 0] = C01 * inv
        Dinv[k, 1, 1] = (a * i_ - c_ * g) * inv
        Dinv[k, 1, 2] = (c_ * d - a * f) * inv
        Dinv[k, 2, 0] = C02 * inv
        Dinv[k, 2, 1] = (b_ * g - a * h) * inv
        Dinv[k, 2, 2] = (a * e - b_ * d) * inv
    return -1, sigma, dmax, pd


@njit(cache=True, nogil=True)
def solve_free(n, Lp, Li, Lx, Dinv, b, pos):
    """K⁻¹ b over the free DOFs: ``b`` (n_free,) float, ``pos`` (n_free,) int64 the slot 3 k + c of each free
    DOF in the permuted node blocks (slots of fixed DOFs stay 0). Returns x (n_free,)."""
    return solve_free_finite(n, Lp, Li, Lx, Dinv, b, pos, False)[0]


@njit(cache=True, nogil=True)
def solve_free_finite(n, Lp, Li, Lx, Dinv, b, pos, negate):
    """:func:`solve_free` (negated with ``negate``: the Newton step −K⁻¹ r) and whether the solution is all
    finite, checked on the pass that gathers it. Returns (x (n_free,), finite)."""
    z = np.zeros((n, 3))
    flat = z.reshape(-1)
    for i in range(len(b)):
        flat[pos[i]] = b[i]
    solve(n, Lp, Li, Lx, Dinv, z)
    x = np.empty(len(b))
    finite = True
    for i in range(len(b)):
        v = flat[pos[i]]
        x[i] = -v if negate else v
        if not np.isfinite(v):
            finite = False
    return x, finite


@njit(cache=True, nogil=True, fastmath=_CONTRACT)
def solve(n, Lp, Li, Lx, Dinv, z):
    """z (n, 3): the permuted right-hand side in, P K Pᵀ \\ z out."""
    for k in range(n):  # (I + L) w = z
        z0 = z[k, 0]
        z1 = z[k, 1]
        z2 = z[k, 2]
        for q in range(Lp[k], Lp[k + 1]):
            m = Li[q]
            for r in range(3):
                z[m, r] -= Lx[q, r, 0] * z0 + Lx[q, r, 1] * z1 + Lx[q, r, 2] * z2
    for k in range(n):  # D v = w
        z0 = z[k, 0]
        z1 = z[k, 1]
        z2 = z[k, 2]
        for r in range(3):
            z[k, r] = Dinv[k, r, 0] * z0 + Dinv[k, r, 1] * z1 + Dinv[k, r, 2] * z2
    for k in range(n - 1, -1, -1):  # (I + L)ᵀ x = v
        s0 = 0.0
        s1 = 0.0
        s2 = 0.0
        for q in range(Lp[k], Lp[k + 1]):
            m = Li[q]
            s0 += Lx[q, 0, 0] * z[m, 0] + Lx[q, 1, 0] * z[m, 1] + Lx[q, 2, 0] * z[m, 2]
            s1 += Lx[q, 0, 1] * z[m, 0] + Lx[q, 1, 1] * z[m, 1] + Lx[q, 2, 1] * z[m, 2]
            s2 += Lx[q, 0, 2] * z[m, 0] + Lx[q, 1, 2] * z[m, 1] + Lx[q, 2, 2] * z[m, 2]
        z[k, 0] -= s0
        z[k, 1] -= s1
        z[k, 2] -= s2


@njit(cache=True, nogil=True)
def entry_nodes(free_of, indptr, indices):
    """Node and component of the row and the column of every entry of a free-DOF CSC pattern.

    ``free_of`` (3 n,) int64 (-1 fixed), ``indptr`` (nf + 1,), ``indices`` (nnz,). Returns na, nb, pr, pc (nnz,)
    int64: row node, column node, row component, column component (what :class:`solver.linsolve.BlockPattern`
    computed with numpy gathers; :func:`solver.linsolve.entry_nodes_numpy` is the reference).
    """
    nf = len(indptr) - 1
    node_of = np.empty(nf, np.int64)
    comp_of = np.empty(nf, np.int64)
    for d in range(len(free_of)):
        f = free_of[d]
        if f >= 0:
            node_of[f] = d // 3
            comp_of[f] = d % 3
    nnz = len(indices)
    na = np.empty(nnz, np.int64)
    nb = np.empty(nnz, np.int64)
    pr = np.empty(nnz, np.int64)
    pc = np.empty(nnz, np.int64)
    for c in range(nf):
        bn = node_of[c]
        bc = comp_of[c]
        for e in range(indptr[c], indptr[c + 1]):
            r = indices[e]
            na[e] = node_of[r]
            pr[e] = comp_of[r]
            nb[e] = bn
            pc[e] = bc
    return na, nb, pr, pc


@njit(cache=True, nogil=True)
def node_graph(n, na, nb):
    """Upper pattern of the node graph, each node's diagonal included, rows sorted within every column:
    Gp (n + 1,), Gi int64 (the pattern of :func:`block_pattern` with sorted columns, as SciPy's
    ``sort_indices`` leaves it)."""
    Gp, Gi, _, _ = block_pattern(n, na, nb)
    for j in range(n):
        Gi[Gp[j]:Gp[j + 1]].sort()
    return Gp, Gi


@njit(cache=True, nogil=True)
def entry_slots(pinv, na, nb, pr, pc, blk):
    """``dst`` and ``dst_sym`` of :class:`solver.linsolve.BlockPattern` (nnz,) int64, from the entries' nodes and
    components, the inverse node permutation and the block of every entry (see the numpy lines it replaces)."""
    nnz = len(na)
    dst = np.empty(nnz, np.int64)
    dst_sym = np.empty(nnz, np.int64)
    for e in range(nnz):
        a = pinv[na[e]]
        b = pinv[nb[e]]
        if a > b:
            p, q = pc[e], pr[e]
        else:
            p, q = pr[e], pc[e]
        base = blk[e] * 9
        dst[e] = base + p * 3 + q
        dst_sym[e] = base + q * 3 + p if (a == b and p != q) else -1
    return dst, dst_sym
