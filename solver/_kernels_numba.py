"""Compiled bodies of :mod:`solver.kernels` (imported only when numba is there; see that module)."""

import math

import numpy as np
from numba import njit

TWO_PI = 2.0 * math.pi


@njit(cache=True, nogil=True, inline="always")
def _cross(u, v, out):
    """out = u × v for 3-vectors (written out: numba's np.cross allocates)."""
    out[0] = u[1] * v[2] - u[2] * v[1]
    out[1] = u[2] * v[0] - u[0] * v[2]
    out[2] = u[0] * v[1] - u[1] * v[0]


@njit(cache=True, nogil=True, inline="always")
def _bar_vector(x, n0, n1):
    """Components and length of the bar n0 -> n1."""
    d0 = x[n1, 0] - x[n0, 0]
    d1 = x[n1, 1] - x[n0, 1]
    d2 = x[n1, 2] - x[n0, 2]
    return d0, d1, d2, math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)


@njit(cache=True, nogil=True, inline="always")
def _hinge_buffers():
    """Work 3-vectors e, a, b, m, n of :func:`_hinge_frame`, allocated once per kernel call."""
    return np.empty(3), np.empty(3), np.empty(3), np.empty(3), np.empty(3)


@njit(cache=True, nogil=True)
def _hinge_frame(x, i, j, k, l, e_, a_, b_, m_, n_):
    for p in range(3):
        a_[p] = x[i, p] - x[j, p]
        e_[p] = x[k, p] - x[j, p]
        b_[p] = x[k, p] - x[l, p]
    _cross(a_, e_, m_)
    _cross(e_, b_, n_)
    mm = m_[0] * m_[0] + m_[1] * m_[1] + m_[2] * m_[2]
    nn = n_[0] * n_[0] + n_[1] * n_[1] + n_[2] * n_[2]
    kj2 = e_[0] * e_[0] + e_[1] * e_[1] + e_[2] * e_[2]
    kj = math.sqrt(kj2)
    mb = m_[0] * b_[0] + m_[1] * b_[1] + m_[2] * b_[2]
    mn = m_[0] * n_[0] + m_[1] * n_[1] + m_[2] * n_[2]
    theta = math.atan2(kj * mb, mn) % TWO_PI
    return theta, mm, nn, kj2, kj


@njit(cache=True, nogil=True, inline="always")
def _hinge_gradient(e_, a_, b_, m_, n_, kj2, kj, mm, nn, g):
    """g (12,) = ∂θ/∂(x_i, x_j, x_k, x_l) from the hinge frame; returns (A, B, c_m, c_n).

    Liu & Paulino (2017) eq. (A.9)-(A.12), with A = (a·e)/|e|², B = (b·e)/|e|².
    """
    A = (a_[0] * e_[0] + a_[1] * e_[1] + a_[2] * e_[2]) / kj2
    B = (b_[0] * e_[0] + b_[1] * e_[1] + b_[2] * e_[2]) / kj2
    c_m = kj / mm
    c_n = kj / nn
    for p in range(3):
        gi = c_m * m_[p]
        gl = -c_n * n_[p]
        g[p] = gi
        g[9 + p] = gl
        g[3 + p] = (A - 1.0) * gi - B * gl
        g[6 + p] = (B - 1.0) * gl - A * gi
    return A, B, c_m, c_n


@njit(cache=True, nogil=True)
def _skew(S, v):
    S[0, 0] = 0.0
    S[0, 1] = -v[2]
    S[0, 2] = v[1]
    S[1, 0] = v[2]
    S[1, 1] = 0.0
    S[1, 2] = -v[0]
    S[2, 0] = -v[1]
    S[2, 1] = v[0]
    S[2, 2] = 0.0


@njit(cache=True, nogil=True)
def energy(x, bars, L0, K_A, hinges, theta_sf, K_B):
    """(bending, stretching) energy."""
    e_, a_, b_, m_, n_ = _hinge_buffers()
    Eb = 0.0
    for h in range(hinges.shape[0]):
        theta, mm, nn, kj2, kj = _hinge_frame(x, hinges[h, 0], hinges[h, 1], hinges[h, 2], hinges[h, 3],
                                              e_, a_, b_, m_, n_)
        dth = theta - theta_sf[h]
        Eb += 0.5 * K_B[h] * dth * dth
    Es = 0.0
    for s in range(bars.shape[0]):
        dl = _bar_vector(x, bars[s, 0], bars[s, 1])[3] - L0[s]
        Es += 0.5 * K_A[s] * dl * dl
    return Eb, Es


@njit(cache=True, nogil=True)
def assemble_energy(x, bars, L0, K_A, bar_slot, hinges, theta_sf, K_B, hinge_slot, hinge_blk, free_of, n_free, nnz,
                    stiffness, bar_force):
    """(bending, stretching) energy, residual over free DOFs (n_free,) and CSC data (nnz,) of the tangent stiffness.

    The energies are :func:`energy`'s bit for bit (the same terms summed in the same order; they touch nothing
    the residual and tangent use).

    ``bar_slot`` (n_bars, 36) and ``hinge_slot`` (n_hinges, 144) give the CSC data slot of every
    element-matrix entry (row-major), -1 where the entry is not stored (fixed DOF, lower triangle).
    ``hinge_blk`` (n_hinges, 16) tells for each 3 x 3 node block (row node, column node) of a hinge whether
    none (0), all (1) or some (2) of its entries are stored (:func:`block_kinds`).
    ``bar_force`` (n_bars,) replaces the bar force N in the geometric stiffness N/L (I − u uᵀ) (the mixed
    Newton tangent of solver.morph); empty: N at x. The residual always uses N at x.
    """
    r = np.zeros(n_free)
    data = np.zeros(nnz if stiffness else 0)
    e_, a_, b_, m_, n_ = _hinge_buffers()
    g = np.empty(12)
    dofs = np.empty(12, dtype=np.int64)
    # D[row, var, p, q] = d g_row[p] / d var[q]; rows (i, j, k, l), vars (a, e, b)
    D = np.zeros((4, 3, 3, 3))
    Hb = np.empty((4, 3, 3))  # the four node blocks of one block row of the Hessian of θ
    mxe = np.empty(3)
    mxa = np.empty(3)
    nxe = np.empty(3)
    nxb = np.empty(3)
    dA_de = np.empty(3)
    dB_de = np.empty(3)
    Se = np.empty((3, 3))
    Sa = np.empty((3, 3))
    Sb = np.empty((3, 3))
    Eb = 0.0
    for h in range(hinges.shape[0]):
        i, j, k, l = hinges[h, 0], hinges[h, 1], hinges[h, 2], hinges[h, 3]
        theta, mm, nn, kj2, kj = _hinge_frame(x, i, j, k, l, e_, a_, b_, m_, n_)
        dth = theta - theta_sf[h]
        Eb += 0.5 * K_B[h] * dth * dth
        M = K_B[h] * dth  # hinge moment
        A, B, c_m, c_n = _hinge_gradient(e_, a_, b_, m_, n_, kj2, kj, mm, nn, g)
        for c in range(4):
            node = hinges[h, c]
            for p in range(3):
                dofs[3 * c + p] = free_of[3 * node + p]
        for t in range(12):
            if dofs[t] >= 0:
                r[dofs[t]] += M * g[t]
        if not stiffness:
            continue
        # the exact Hessian of θ, as in elements.dihedral_gradient_hessian
        w_m = 2.0 * kj / (mm * mm)
        w_n = 2.0 * kj / (nn * nn)
        _cross(m_, e_, mxe)
        _cross(m_, a_, mxa)
        _cross(n_, e_, nxe)
        _cross(n_, b_, nxb)
        _skew(Se, e_)
        _skew(Sa, a_)
        _skew(Sb, b_)
        for q in range(3):
            dA_de[q] = a_[q] / kj2 - 2.0 * A / kj2 * e_[q]
            dB_de[q] = b_[q] / kj2 - 2.0 * B / kj2 * e_[q]
        for p in range(3):
            gi = g[p]
            gl = g[9 + p]
            for q in range(3):
                dgi_da = -c_m * Se[p, q] + w_m * m_[p] * mxe[q]
                dgi_de = c_m * Sa[p, q] - w_m * m_[p] * mxa[q] + m_[p] * e_[q] / (mm * kj)
                dgl_db = -c_n * Se[p, q] + w_n * n_[p] * nxe[q]
                dgl_de = c_n * Sb[p, q] - w_n * n_[p] * nxb[q] - n_[p] * e_[q] / (nn * kj)
                dA_da = e_[q] / kj2
                D[0, 0, p, q] = dgi_da
                D[0, 1, p, q] = dgi_de
                D[0, 2, p, q] = 0.0
                D[1, 0, p, q] = (A - 1.0) * dgi_da + gi * dA_da
                D[1, 1, p, q] = (A - 1.0) * dgi_de + gi * dA_de[q] - B * dgl_de - gl * dB_de[q]
                D[1, 2, p, q] = -B * dgl_db - gl * dA_da
                D[2, 0, p, q] = -A * dgi_da - gi * dA_da
                D[2, 1, p, q] = (B - 1.0) * dgl_de + gl * dB_de[q] - A * dgi_de - gi * dA_de[q]
                D[2, 2, p, q] = (B - 1.0) * dgl_db + gl * dA_da
                D[3, 0, p, q] = 0.0
                D[3, 1, p, q] = dgl_de
                D[3, 2, p, q] = dgl_db
        # chain rule to node DOFs: d/dx_i = d/da, d/dx_j = -d/da - d/de, d/dx_k = d/de + d/db, d/dx_l = -d/db;
        # node block by node block, only the blocks that are stored (hinge_blk): one test per block, not
        # one unpredictable test per entry
        kb = K_B[h]
        for rw in range(4):
            for p in range(3):
                for q in range(3):
                    da = D[rw, 0, p, q]
                    de = D[rw, 1, p, q]
                    db = D[rw, 2, p, q]
                    Hb[0, p, q] = da
                    Hb[1, p, q] = -da - de
                    Hb[2, p, q] = de + db
                    Hb[3, p, q] = -db
            for cl in range(4):
                kind = hinge_blk[h, 4 * rw + cl]
                if kind == 0:
                    continue
                base = 12 * 3 * rw + 3 * cl
                for p in range(3):
                    gs = kb * g[3 * rw + p]
                    for q in range(3):
                        slot = hinge_slot[h, base + 12 * p + q]
                        if kind == 1 or slot >= 0:
                            data[slot] += gs * g[3 * cl + q] + M * Hb[cl, p, q]
    Es = 0.0
    for s in range(bars.shape[0]):
        n0, n1 = bars[s, 0], bars[s, 1]
        d0, d1, d2, L = _bar_vector(x, n0, n1)
        dl = L - L0[s]
        Es += 0.5 * K_A[s] * dl * dl
        u0, u1, u2 = d0 / L, d1 / L, d2 / L
        N = K_A[s] * dl  # bar force
        for p in range(3):
            up = u0 if p == 0 else (u1 if p == 1 else u2)
            f0 = free_of[3 * n0 + p]
            f1 = free_of[3 * n1 + p]
            if f0 >= 0:
                r[f0] -= N * up
            if f1 >= 0:
                r[f1] += N * up
        if not stiffness:
            continue
        ka = K_A[s]
        NL = (bar_force[s] if bar_force.shape[0] else N) / L
        for p in range(3):
            up = u0 if p == 0 else (u1 if p == 1 else u2)
            for q in range(3):
                uq = u0 if q == 0 else (u1 if q == 1 else u2)
                Hpq = ka * up * uq + NL * ((1.0 if p == q else 0.0) - up * uq)
                for sa in range(2):
                    for sb in range(2):
                        slot = bar_slot[s, 6 * (3 * sa + p) + 3 * sb + q]
                        if slot >= 0:
                            data[slot] += Hpq if sa == sb else -Hpq
    return Eb, Es, r, data


@njit(cache=True, nogil=True)
def block_kinds(slot, ne):
    """(n_elem, ne²) int64 kind of every node block of every element from its slots (n_elem, (3 ne)²): 0 no
    entry stored, 1 all 9, 2 some."""
    n_elem = slot.shape[0]
    m = 3 * ne
    out = np.empty((n_elem, ne * ne), np.int64)
    for e in range(n_elem):
        for a in range(ne):
            for b in range(ne):
                stored = 0
                for p in range(3):
                    for q in range(3):
                        if slot[e, m * (3 * a + p) + 3 * b + q] >= 0:
                            stored += 1
                out[e, ne * a + b] = 0 if stored == 0 else (1 if stored == 9 else 2)
    return out


@njit(cache=True, nogil=True)
def hinge_load(x, hinges, coef, free_of, n_free):
    """Σ_h coef_h ∂θ_h/∂x over free DOFs (n_free,); hinges with coef_h = 0 are skipped.

    With coef = −K_B (π − θ0) this is the load derivative ∂r/∂λ of the self-morphing ramp (the residual is
    linear in λ), which the predictor needs once per increment.
    """
    r = np.zeros(n_free)
    e_, a_, b_, m_, n_ = _hinge_buffers()
    g = np.empty(12)
    for h in range(hinges.shape[0]):
        ch = coef[h]
        if ch == 0.0:
            continue
        i, j, k, l = hinges[h, 0], hinges[h, 1], hinges[h, 2], hinges[h, 3]
        theta, mm, nn, kj2, kj = _hinge_frame(x, i, j, k, l, e_, a_, b_, m_, n_)
        _hinge_gradient(e_, a_, b_, m_, n_, kj2, kj, mm, nn, g)
        for c in range(4):
            node = hinges[h, c]
            for p in range(3):
                f = free_of[3 * node + p]
                if f >= 0:
                    r[f] += ch * g[3 * c + p]
    return r


@njit(cache=True, nogil=True)
def trial_energy(x, d, alpha, free_of, bars, L0, K_A, hinges, theta_sf, K_B):
    """Line-search trial: dx (n_nodes, 3) with the free DOFs' step ``alpha * d`` (0 at fixed DOFs), x + dx, and
    (bending, stretching) :func:`energy` there. Returns (Eb, Es, x + dx, dx).

    The same operations, in the same order, as numpy's ``dx.flat[free] = alpha * d; x + dx`` (no fastmath: a
    contracted x + alpha d would round differently), in one call instead of five array operations.
    """
    x1, dx = free_step(x, d, alpha, free_of)
    Eb, Es = energy(x1, bars, L0, K_A, hinges, theta_sf, K_B)
    return Eb, Es, x1, dx


@njit(cache=True, nogil=True)
def trial_assemble(x, d, alpha, free_of, bars, L0, K_A, bar_slot, hinges, theta_sf, K_B, hinge_slot, hinge_blk,
                   n_free, nnz, stiffness, mixed):
    """:func:`trial_energy` fused with the next Newton iterate's assembly at x + dx (the line search's full step
    is accepted in most iterations, and then the energy there is a by-product of the assembly).

    With ``mixed`` the tangent's bar forces are :func:`predicted_bar_force` (x, dx), else those at x + dx. Returns
    (Eb, Es, x + dx, dx, r, data, bar_force), each bit for bit what the separate kernels give (bar_force empty
    without ``mixed``).
    """
    x1, dx = free_step(x, d, alpha, free_of)
    bar_force = predicted_bar_force(x, dx, bars, L0, K_A) if mixed else np.zeros(0)
    Eb, Es, r, data = assemble_energy(x1, bars, L0, K_A, bar_slot, hinges, theta_sf, K_B, hinge_slot, hinge_blk,
                                      free_of, n_free, nnz, stiffness, bar_force)
    return Eb, Es, x1, dx, r, data, bar_force


@njit(cache=True, nogil=True)
def free_step(x, d, alpha, free_of):
    """(x + dx, dx), dx (n_nodes, 3) the free DOFs' step ``alpha * d`` and 0 at fixed DOFs: numpy's
    ``dx.flat[free] = alpha * d; x + dx`` operation for operation (no fastmath)."""
    n = x.shape[0]
    dx = np.zeros((n, 3))
    x1 = np.empty((n, 3))
    for i in range(n):
        for c in range(3):
            f = free_of[3 * i + c]
            if f >= 0:
                dx[i, c] = alpha * d[f]
            x1[i, c] = x[i, c] + dx[i, c]
    return x1, dx


@njit(cache=True, nogil=True)
def max_abs_diff(a, b):
    """max |a − b| over two (n, 3) arrays, NaN when any difference is NaN (np.max(np.abs(a - b)); the max is exact,
    so the order does not matter)."""
    m = 0.0
    for i in range(a.shape[0]):
        for c in range(3):
            v = abs(a[i, c] - b[i, c])
            if v != v:
                return np.nan
            if v > m:
                m = v
    return m


@njit(cache=True, nogil=True)
def predicted_bar_force(x, dx, bars, L0, K_A):
    """(n_bars,) bar forces after the step x -> x + dx, linearised: K_A (L − L0 + u·(dx_1 − dx_0))."""
    out = np.empty(bars.shape[0])
    for s in range(bars.shape[0]):
        n0, n1 = bars[s, 0], bars[s, 1]
        d0, d1, d2, L = _bar_vector(x, n0, n1)
        du = d0 * (dx[n1, 0] - dx[n0, 0]) + d1 * (dx[n1, 1] - dx[n0, 1]) + d2 * (dx[n1, 2] - dx[n0, 2])
        out[s] = K_A[s] * (L - L0[s] + du / L)
    return out


@njit(cache=True, nogil=True)
def unique_pair_keys(keys, n):
    """np.unique(keys, return_inverse=True) for keys = column * n + row < n², by two counting sorts.

    O(len(keys) + n) instead of a comparison sort: the assembler's node-pair keys (tens of thousands
    per 9 x 9 sheet) are its main setup cost.
    """
    N = len(keys)
    col = np.empty(N, np.int64)  # one integer division per key (not four: they were most of the time)
    row = np.empty(N, np.int64)
    for e in range(N):
        c = keys[e] // n
        col[e] = c
        row[e] = keys[e] - c * n
    cnt = np.zeros(n + 1, np.int64)
    for e in range(N):
        cnt[row[e] + 1] += 1
    for i in range(n):
        cnt[i + 1] += cnt[i]
    by_row = np.empty(N, np.int64)
    for e in range(N):
        r = row[e]
        by_row[cnt[r]] = e
        cnt[r] += 1
    cnt[:] = 0
    for e in range(N):
        cnt[col[e] + 1] += 1
    for i in range(n):
        cnt[i + 1] += cnt[i]
    order = np.empty(N, np.int64)
    for t in range(N):  # stable by column: within a column the rows stay sorted
        e = by_row[t]
        c = col[e]
        order[cnt[c]] = e
        cnt[c] += 1
    uniq = np.empty(N, np.int64)
    inv = np.empty(N, np.int64)
    m = -1
    last = -1
    for t in range(N):
        e = order[t]
        k = keys[e]
        if k != last:
            m += 1
            uniq[m] = k
            last = k
        inv[e] = m
    return uniq[:m + 1].copy(), inv


@njit(cache=True, nogil=True)
def pair_slots(pi, pj, free_of, n_free, upper):
    """CSC structure of the free-DOF matrix from its node pairs, and every pair's 3 x 3 block of slots.

    ``pi``, ``pj`` (n_pairs,) int64 row and column node of every pair, sorted by (pj, pi); ``free_of``
    (3 n_nodes,) int64. Returns ``indptr`` (n_free + 1,), ``pslot`` (n_pairs, 3, 3) (-1 where a row or column
    is fixed or, with ``upper``, below the diagonal) and ``indices`` (nnz,). The pairs of one column node come
    together and in row order, and free DOFs keep the order of (node, component), so each column's entries
    arrive in row order: one counting pass, one filling pass.
    """
    n_pairs = len(pi)
    indptr = np.zeros(n_free + 1, np.int64)
    pslot = np.full((n_pairs, 3, 3), -1, np.int64)
    for t in range(n_pairs):  # count the stored entries per column; keep each one's row for the fill
        for q in range(3):
            c = free_of[3 * pj[t] + q]
            if c < 0:
                continue
            for p in range(3):
                r = free_of[3 * pi[t] + p]
                if r >= 0 and (not upper or r <= c):
                    pslot[t, p, q] = r
                    indptr[c + 1] += 1
    for c in range(n_free):
        indptr[c + 1] += indptr[c]
    nxt = indptr[:-1].copy()
    indices = np.empty(indptr[n_free], np.int64)
    cols = free_of[3 * pj[:, None] + np.arange(3)[None, :]]  # (n_pairs, 3) free column of (pair, q)
    for t in range(n_pairs):  # fill: rows held in pslot become slots
        for q in range(3):
            for p in range(3):
                r = pslot[t, p, q]
                if r >= 0:
                    c = cols[t, q]
                    pslot[t, p, q] = nxt[c]
                    indices[nxt[c]] = r
                    nxt[c] += 1
    return indptr, pslot, indices


@njit(cache=True, nogil=True)
def element_slots(pe, pslot, n_elem, ne):
    """CSC slot of every element-matrix entry: out[e, 3 ia + p, 3 ib + q] = pslot[pe[e, ia, ib], p, q].

    ``pe`` (n_elem · ne²,) int64 node-pair index of every (element, row node, column node); ``pslot``
    (n_pairs, 3, 3) int64. Returns (n_elem · (3 ne)²,) int64, row-major per element.
    """
    out = np.empty((n_elem, 3 * ne, 3 * ne), np.int64)
    for e in range(n_elem):
        for ia in range(ne):
            for ib in range(ne):
                pair = pe[(e * ne + ia) * ne + ib]
                for p in range(3):
                    for q in range(3):
                        out[e, 3 * ia + p, 3 * ib + q] = pslot[pair, p, q]
    return out.reshape(-1)


@njit(cache=True, nogil=True)
def components(n, s0, s1):
    """Connected components of the undirected graph on n vertices with edges (s0[e], s1[e]).

    Returns (n_components, labels (n,) int64), labels numbered in the order of each component's smallest
    vertex: exactly what ``scipy.sparse.csgraph.connected_components(directed=False)`` gives (it labels by
    a search from vertex 0, 1, ... in turn). Union-find with path halving, then one relabelling pass.
    """
    parent = np.arange(n)
    for e in range(len(s0)):
        a = s0[e]
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        b = s1[e]
        while parent[b] != b:
            parent[b] = parent[parent[b]]
            b = parent[b]
        if a != b:
            if a < b:
                parent[b] = a
            else:
                parent[a] = b
    labels = np.empty(n, np.int64)
    m = 0
    for v in range(n):  # roots are their component's smallest vertex: a root's label comes before its members'
        r = v
        while parent[r] != r:
            r = parent[r]
        if r == v:
            labels[v] = m
            m += 1
        else:
            labels[v] = labels[r]
    return m, labels
