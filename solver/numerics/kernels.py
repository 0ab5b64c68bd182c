"""kernels.py
--------------
The solver's compiled kernels (``solver/_ckernels.c``, the one C extension ``pip install`` builds) and the
numpy versions that are their fallback and the tests' oracle.

* :class:`FusedSystem`: one pass over all bars and hinges gives the energy, the free-DOF residual and the CSC
  data of the tangent stiffness, plus the Newton loop's small steps (line-search trial, predicted bar forces,
  load derivative). The formulas are those of :mod:`solver.model.elements` (Liu & Paulino 2017, same symbols: hinge
  nodes (i, j, k, l), a = r_ij, e = r_kj, b = r_kl, m = a × e, n = e × b); the batched numpy kernels there plus
  :class:`solver.numerics.assembly.Assembler` are the numpy path (:class:`solver.morph.SelfMorphing` with
  ``backend="numpy"``). Fusing matters: in numpy the (n, 12, 12) temporaries and the scatter through
  ``np.bincount`` cost more than the arithmetic.
* Setup kernels of a design's topology (:func:`unique_pair_keys`, :func:`pair_slots`, :func:`element_slots`,
  :func:`block_kinds`) and :func:`max_abs_diff`: C or numpy by their ``backend=`` argument (same results).

Which one runs is chosen by :func:`solver.backend.resolve` (``backend="auto"``: C where the extension was built,
unless ``SNAGSTUDIO_BACKEND=numpy``). The extension's functions take the arrays that are fixed for a pattern as
addresses (``ndarray.ctypes.data``, taken once by the caller, which keeps the arrays alive) and the arrays of one
call as buffers; the long ones run with the GIL released.
"""

from __future__ import annotations

import functools

import numpy as np

from .. import backend as _backend


def _c(backend: str | None):
    """The extension module when ``backend`` resolves to "c", else None."""
    return _backend.extension("_ckernels") if _backend.resolve(backend) == "c" else None


def _i64(a) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=np.int64)


def _f64(a) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=np.float64)


# ------------------------------------------------------------------------------------------------ setup kernels
def max_abs_diff(a: np.ndarray, b: np.ndarray, backend: str = "auto") -> float:
    """``float(np.max(np.abs(a - b)))`` of two (n, 3) float64 arrays (n ≥ 1), NaN when a difference is NaN: one
    C pass without temporaries, or that numpy line."""
    c = _c(backend)
    if c is None:
        return float(np.max(np.abs(a - b)))
    a, b = _f64(a), _f64(b)
    if a.shape != b.shape:
        raise ValueError(f"max_abs_diff: shapes {a.shape} and {b.shape} differ")
    return c.max_abs_diff(a, b)


def element_slots_numpy(pe: np.ndarray, pslot: np.ndarray, n_elem: int, ne: int) -> np.ndarray:
    """NumPy version of :func:`element_slots` (the fallback and its test oracle)."""
    return pslot[pe.reshape(n_elem, ne, ne)].transpose(0, 1, 3, 2, 4).reshape(-1)


def element_slots(pe: np.ndarray, pslot: np.ndarray, n_elem: int, ne: int, backend: str = "auto") -> np.ndarray:
    """CSC slot of every element-matrix entry (n_elem · (3 ne)²,) int64, row-major per element, from the node-pair
    index of every (element, row node, column node) ``pe`` (n_elem · ne²,) and the slots of each pair's 3 x 3
    block ``pslot`` (n_pairs, 3, 3): out[e, 3 ia + p, 3 ib + q] = pslot[pe[e, ia, ib], p, q]."""
    c = _c(backend)
    if c is None:
        return element_slots_numpy(pe, pslot, n_elem, ne)
    pe, pslot = _i64(pe), _i64(pslot)
    if (
        pe.shape != (n_elem * ne * ne,)
        or pslot.ndim != 3
        or pslot.shape[1:] != (3, 3)
        or (len(pe) and (pe.min() < 0 or pe.max() >= len(pslot)))
    ):
        raise ValueError(f"element_slots: pe {pe.shape} must index the (n_pairs, 3, 3) pslot {pslot.shape}")
    out = np.empty(n_elem * 9 * ne * ne, dtype=np.int64)
    c.element_slots(pe, pslot, int(n_elem), int(ne), out)
    return out


def pair_slots_numpy(pi: np.ndarray, pj: np.ndarray, free_of: np.ndarray, n_free: int, upper: bool):
    """NumPy version of :func:`pair_slots` (the fallback without the C extension, and its test oracle).

    Returns ``indptr`` (n_free + 1,), ``pslot`` (n_pairs, 3, 3) and ``indices`` (nnz,), all int64.
    """
    n_pairs = len(pi)
    # the 3 x 3 DOF block of every pair: rows (i, p), columns (j, q)
    r = free_of[3 * pi[:, None, None] + np.arange(3)[None, :, None]]  # (n_pairs, 3(p), 1)
    c = free_of[3 * pj[:, None, None] + np.arange(3)[None, None, :]]  # (n_pairs, 1, 3(q))
    valid = (r >= 0) & (c >= 0)
    if upper:
        valid &= r <= c
    valid = np.broadcast_to(valid, (n_pairs, 3, 3))
    # entries per (pair, q), and their position within column (j, q): pairs are sorted by (j, i), so
    # the entries of column (j, q) come pair by pair, p by p
    cnt = valid.sum(axis=1)  # (n_pairs, 3)
    col = np.broadcast_to(c[:, 0, :], cnt.shape)  # free column of (pair, q), -1 if fixed
    ok = col >= 0
    indptr = np.zeros(n_free + 1, dtype=np.int64)
    np.cumsum(np.bincount(col[ok], weights=cnt[ok], minlength=n_free).astype(np.int64), out=indptr[1:])
    # exclusive running count over the pairs of one column node j, per q
    run = np.cumsum(cnt, axis=0) - cnt
    first = np.searchsorted(pj, pj)  # first pair of each column node
    before = run - run[first]
    within = np.cumsum(valid, axis=1) - valid  # valid rows p' < p in the same pair and column
    pslot = np.where(valid, indptr[np.maximum(col, 0)][:, None, :] + before[:, None, :] + within, -1)
    indices = np.zeros(indptr[-1], dtype=np.int64)
    rows = np.broadcast_to(r, valid.shape)
    indices[pslot[valid]] = rows[valid]
    return indptr, pslot, indices


def pair_slots(pi: np.ndarray, pj: np.ndarray, free_of: np.ndarray, n_free: int, upper: bool, backend: str = "auto"):
    """CSC ``indptr`` (n_free + 1,), the slots ``pslot`` (n_pairs, 3, 3) of every node pair's 3 x 3 block (-1 not
    stored) and ``indices`` (nnz,), all int64, from node pairs ``pi``, ``pj`` (n_pairs,) sorted by (pj, pi) and the
    free index ``free_of`` (3 n_nodes,) of every DOF: C (one counting pass, one filling pass) or
    :func:`pair_slots_numpy` (same result)."""
    c = _c(backend)
    if c is None:
        return pair_slots_numpy(pi, pj, free_of, n_free, upper)
    pi, pj, free_of = _i64(pi), _i64(pj), _i64(free_of)
    n_pairs = len(pi)
    if (
        pj.shape != (n_pairs,)
        or (n_pairs and (min(pi.min(), pj.min()) < 0 or 3 * max(pi.max(), pj.max()) + 2 >= len(free_of)))
        or (len(free_of) and free_of.max() >= n_free)
    ):
        raise ValueError("pair_slots: node pairs out of range of free_of, or free_of beyond n_free")
    indptr = np.empty(n_free + 1, dtype=np.int64)
    pslot = np.empty((n_pairs, 3, 3), dtype=np.int64)
    indices = np.empty(9 * n_pairs, dtype=np.int64)
    nnz = c.pair_slots(pi, pj, free_of, int(n_free), 1 if upper else 0, indptr, pslot, indices)
    return indptr, pslot, indices[:nnz].copy()


def unique_pair_keys(keys: np.ndarray, n: int, backend: str = "auto") -> tuple[np.ndarray, np.ndarray]:
    """``np.unique(keys, return_inverse=True)`` for int64 keys in [0, n²): C counting sorts, O(len(keys) + n)
    (the assembler's node-pair keys, tens of thousands per 9 x 9 sheet, are its main setup cost), or numpy's
    sort (same result)."""
    c = _c(backend)
    if c is None:
        uniq, inv = np.unique(keys, return_inverse=True)
        return uniq, inv.reshape(-1)
    keys = _i64(keys).reshape(-1)
    if len(keys) and (keys.min() < 0 or keys.max() >= n * n):
        raise ValueError(f"unique_pair_keys: keys must lie in [0, {n * n})")
    uniq = np.empty(len(keys), dtype=np.int64)
    inv = np.empty(len(keys), dtype=np.int64)
    m = c.unique_pair_keys(keys, int(n), uniq, inv)
    return uniq[:m].copy(), inv


def block_kinds_numpy(slot: np.ndarray, ne: int) -> np.ndarray:
    """NumPy version of :func:`block_kinds` (its test oracle)."""
    stored = (slot.reshape(len(slot), ne, 3, ne, 3) >= 0).sum(axis=(2, 4)).reshape(len(slot), ne * ne)
    return np.where(stored == 0, 0, np.where(stored == 9, 1, 2)).astype(np.int64)


def block_kinds(slot: np.ndarray, ne: int, backend: str = "auto") -> np.ndarray:
    """(n_elem, ne²) int64 kind of every node block of every element from its slots (n_elem, (3 ne)²): 0 no entry
    stored, 1 all 9, 2 some."""
    c = _c(backend)
    if c is None:
        return block_kinds_numpy(slot, ne)
    slot = _i64(slot)
    out = np.empty((len(slot), ne * ne), dtype=np.int64)
    c.block_kinds(slot, int(ne), out)
    return out


# ------------------------------------------------------------------------------------------------ fused system
class FusedSystem:
    """Energy, residual and tangent of one bar & hinge mesh with the C kernels (the extension must be built).

    Parameters
    ----------
    mesh : solver.model.mesh.BarHingeMesh
    asm : solver.numerics.assembly.Assembler
        Its ``slot`` maps (bars first, then hinges) and ``free_of`` are reused as they are.
    """

    kernel = "c"

    def __init__(self, mesh, asm):
        c = _backend.extension("_ckernels")
        if c is None:
            raise RuntimeError("the C extension solver._ckernels is not built (pip install -e . builds it)")
        self._k = c
        self.mesh = mesh
        self.asm = asm
        self.bars = _i64(mesh.bars)
        self.hinges = _i64(mesh.hinges)
        self.L0 = _f64(mesh.L0)
        self.K_A = _f64(mesh.K_A)
        self.K_B = _f64(mesh.K_B)
        self.bar_slot = _i64(asm.slot[0].reshape(len(self.bars), 36))
        self.hinge_slot = _i64(asm.slot[1].reshape(len(self.hinges), 144))
        # (once per assembler, not per solve)
        self.hinge_blk = asm.derived("hinge_blk", lambda: block_kinds(self.hinge_slot, 4, backend="c"))
        self.free_of = _i64(asm.free_of)
        self.n_free = asm.n_free  # (a property of the assembler: read once, not per call)
        self.nnz = len(asm.indices)
        nb, nh = len(self.bars), len(self.hinges)
        b, L0, KA, bs, hg, KB, hs, hb, fo = (
            a.ctypes.data
            for a in (self.bars, self.L0, self.K_A, self.bar_slot, self.hinges, self.K_B, self.hinge_slot, self.hinge_blk, self.free_of)
        )
        # (the arrays above live with this object: their addresses are taken once)
        self._assemble = functools.partial(c.assemble, nb, b, L0, KA, bs, nh, hg, KB, hs, hb, fo)
        self._bars_args = (nb, b, L0, KA)
        self._hinges_args = (nh, hg)
        self._KB = KB
        self._x_shape, self._th_shape, self._f_shape = (len(self.free_of) // 3, 3), self.K_B.shape, self.L0.shape

    def _x(self, x: np.ndarray, what: str = "positions") -> np.ndarray:
        x = _f64(x)
        # (the C kernels trust their indices: arrays of the wrong size would be read out of bounds)
        if x.shape != self._x_shape:
            raise ValueError(f"{what} {x.shape} must be {self._x_shape}")
        return x

    def _theta(self, theta_sf: np.ndarray) -> np.ndarray:
        th = _f64(theta_sf)
        if th.shape != self._th_shape:
            raise ValueError(f"stress-free angles {th.shape} must be {self._th_shape}")
        return th

    def energy(self, x: np.ndarray, theta_sf: np.ndarray) -> tuple[float, float]:
        """(bending, stretching) energy of positions ``x`` (n_nodes, 3) at stress-free angles (n_hinges,)."""
        return self._k.energy(self._x(x), *self._bars_args, *self._hinges_args, self._theta(theta_sf), self._KB)

    def trial_energy(self, x: np.ndarray, d: np.ndarray, alpha: float, theta_sf: np.ndarray):
        """Line-search trial (Eb, Es, x + dx, dx): dx (n_nodes, 3) holds the free-DOF step ``alpha * d`` ((n_free,)
        float) and 0 at fixed DOFs (bit for bit numpy's); the energies are :meth:`energy`'s at x + dx."""
        x1, dx = self.free_step(x, d, alpha)
        Eb, Es = self.energy(x1, theta_sf)
        return Eb, Es, x1, dx

    def trial_assemble(self, x: np.ndarray, d: np.ndarray, alpha: float, theta_sf: np.ndarray, stiffness: bool, mixed: bool):
        """:meth:`trial_energy` and :meth:`assemble` at its x + dx in one call: (Eb, Es, x + dx, dx, r, data,
        bar_force). With ``mixed`` the tangent takes the bar forces :meth:`predicted_bar_force` (x, dx) (returned
        as bar_force; None without ``mixed``); data is None without ``stiffness``. The energies are those the
        assembly accumulates (:meth:`energy`'s to roundoff)."""
        x1, dx = self.free_step(x, d, alpha)
        bar_force = self.predicted_bar_force(x, dx) if mixed else None
        r, data, Eb, Es = self.assemble_energy(x1, theta_sf, stiffness, bar_force)
        return Eb, Es, x1, dx, r, data, bar_force

    def free_step(self, x: np.ndarray, d: np.ndarray, alpha: float):
        """(x + dx, dx): dx (n_nodes, 3) the free-DOF step ``alpha * d`` ((n_free,)), 0 at fixed DOFs: numpy's
        ``dx.flat[free] = alpha * d; x + dx`` operation for operation."""
        x = self._x(x)
        d = _f64(d)
        if d.shape != (self.n_free,):
            raise ValueError(f"step {d.shape} must be ({self.n_free},)")
        x1, dx = np.empty(self._x_shape), np.empty(self._x_shape)
        self._k.free_step(x, d, float(alpha), self.free_of, x1, dx)
        return x1, dx

    def assemble(self, x: np.ndarray, theta_sf: np.ndarray, stiffness: bool = True, bar_force: np.ndarray | None = None):
        """Free-DOF residual (n_free,) and, with ``stiffness``, the CSC data (nnz,) of the tangent (else None).

        ``bar_force`` (n_bars,) float, optional: bar forces for the geometric stiffness instead of those at
        ``x`` (see :func:`solver.model.elements.bar_force_stiffness`, ``N_geometric``).
        """
        return self.assemble_energy(x, theta_sf, stiffness, bar_force)[:2]  # (the energies cost next to nothing)

    def assemble_energy(self, x: np.ndarray, theta_sf: np.ndarray, stiffness: bool = True, bar_force: np.ndarray | None = None):
        """:meth:`assemble` and the (bending, stretching) energies at ``x`` from the same pass: (r, data, Eb, Es)
        (the energies :meth:`energy`'s to roundoff)."""
        x, th = self._x(x), self._theta(theta_sf)
        force = None if bar_force is None else _f64(bar_force)
        if force is not None and force.shape != self._f_shape:
            raise ValueError(f"bar forces {force.shape} must be {self._f_shape}")
        r = np.empty(self.n_free)  # (zeroed by the kernel)
        data = np.empty(self.nnz) if stiffness else None
        en = np.empty(2)
        self._assemble(x, th, 1 if stiffness else 0, force, r, data, en)
        return r, data, float(en[0]), float(en[1])

    def hinge_load(self, x: np.ndarray, coef: np.ndarray) -> np.ndarray:
        """Free-DOF vector Σ_h coef_h ∂θ_h/∂x (n_free,) at positions ``x`` (n_nodes, 3); ``coef`` (n_hinges,)
        float, hinges with coef 0 skipped (the self-morphing load derivative, see solver.morph)."""
        coef = _f64(coef)
        if coef.shape != self._th_shape:
            raise ValueError(f"hinge coefficients {coef.shape} must be {self._th_shape}")
        r = np.empty(self.n_free)
        self._k.hinge_load(self._x(x), *self._hinges_args, coef, self.free_of, r)
        return r

    def predicted_bar_force(self, x: np.ndarray, dx: np.ndarray) -> np.ndarray:
        """(n_bars,) bar forces the step x → x + dx predicts to first order, K_A (L − L0 + u·(dx_1 − dx_0))
        (x, dx (n_nodes, 3))."""
        out = np.empty(self._f_shape)
        self._k.predicted_bar_force(self._x(x), self._x(dx, "steps"), *self._bars_args, out)
        return out
