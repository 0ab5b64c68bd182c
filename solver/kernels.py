"""kernels.py
--------------
Compiled (numba) bar & hinge kernels fused with assembly: one pass over all elements computes the
energy, the free-DOF residual and the CSC data of the tangent stiffness.

The formulas are those of :mod:`solver.elements` (Liu & Paulino 2017, same symbols: hinge nodes
(i, j, k, l), a = r_ij, e = r_kj, b = r_kl, m = a × e, n = e × b); the batched numpy kernels there plus
:class:`solver.assembly.Assembler` stay as the oracle these are tested against (tests/test_kernels.py).
Fusing matters: in numpy the (n, 12, 12) temporaries and the scatter through ``np.bincount`` cost more
than the arithmetic. numba is imported lazily; without it :func:`available` is False and the solver uses
the numpy path.
"""

from __future__ import annotations

import os

import numpy as np

_KERNELS = None
_NO_FORCE = np.zeros(0)  # 'use the bar forces at x'
_FAILED: str | None = None

#: The residual and tangent's kernel: "c" (``solver/_ckernels.c``, 4-wide vectors, where the extension was
#: built; :mod:`solver.ckernels`) or "numba" (``_kernels_numba.assemble_energy``, the oracle). Read when a
#: :class:`FusedSystem` is made, so tests can switch it.
ASSEMBLE_KERNEL = "c"


def available() -> bool:
    """True when numba is importable (and not disabled with ``SNAGSTUDIO_KERNELS=numpy``)."""
    return _load() is not None


def _c_assemble_available() -> bool:
    """True when the C residual and tangent kernel is built and not turned off (:mod:`solver.ckernels`)."""
    from .ckernels import function

    return function("assemble") is not None


def reason() -> str:
    """Why the compiled kernels are unavailable ("" when they are available)."""
    _load()
    return _FAILED or ""


def _load():
    global _KERNELS, _FAILED
    if _KERNELS is not None or _FAILED is not None:
        return _KERNELS
    if os.environ.get("SNAGSTUDIO_KERNELS", "").lower() == "numpy":
        _FAILED = "disabled by SNAGSTUDIO_KERNELS=numpy"
        return None
    try:
        import numba  # noqa: F401
    except ImportError as exc:
        _FAILED = str(exc)
        return None
    _KERNELS = _compile()
    return _KERNELS


def _compile():
    from . import _kernels_numba as k

    return {"energy": k.energy, "predicted_bar_force": k.predicted_bar_force,
            "hinge_load": k.hinge_load, "block_kinds": k.block_kinds,
            "unique_pair_keys": k.unique_pair_keys, "components": k.components, "element_slots": k.element_slots,
            "pair_slots": k.pair_slots,
            # the Newton loop's small steps (each replaces a few numpy calls per iteration)
            "trial_energy": k.trial_energy, "free_step": k.free_step, "max_abs_diff": k.max_abs_diff,
            "trial_assemble": k.trial_assemble, "assemble_energy": k.assemble_energy}


def max_abs_diff(a: np.ndarray, b: np.ndarray) -> float:
    """``float(np.max(np.abs(a - b)))`` of two (n, 3) float64 arrays (n ≥ 1): one compiled pass, no temporaries."""
    k = _load()
    if k is None:
        return float(np.max(np.abs(a - b)))
    return k["max_abs_diff"](np.ascontiguousarray(a, dtype=float), np.ascontiguousarray(b, dtype=float))


def element_slots(pe: np.ndarray, pslot: np.ndarray, n_elem: int, ne: int) -> np.ndarray:
    """CSC slot of every element-matrix entry (n_elem · (3 ne)²,) int64 from the node-pair index of every
    (element, row node, column node) ``pe`` (n_elem · ne²,) and the slots of each pair's 3 x 3 block
    ``pslot`` (n_pairs, 3, 3): compiled when numba is there, a NumPy gather otherwise (same result)."""
    k = _load()
    if k is None:
        return pslot[pe.reshape(n_elem, ne, ne)].transpose(0, 1, 3, 2, 4).reshape(-1)
    return k["element_slots"](np.ascontiguousarray(pe, dtype=np.int64), np.ascontiguousarray(pslot, dtype=np.int64),
                              int(n_elem), int(ne))


def pair_slots(pi: np.ndarray, pj: np.ndarray, free_of: np.ndarray, n_free: int, upper: bool):
    """CSC ``indptr`` (n_free + 1,), the slots ``pslot`` (n_pairs, 3, 3) of every node pair's 3 x 3 block (-1 not
    stored) and ``indices`` (nnz,), all int64, from node pairs ``pi``, ``pj`` (n_pairs,) sorted by (pj, pi):
    compiled when numba is there, :func:`solver.assembly.pair_slots_numpy` otherwise (same result)."""
    k = _load()
    if k is None:
        from .assembly import pair_slots_numpy

        return pair_slots_numpy(pi, pj, free_of, n_free, upper)
    return k["pair_slots"](np.ascontiguousarray(pi, dtype=np.int64), np.ascontiguousarray(pj, dtype=np.int64),
                           np.ascontiguousarray(free_of, dtype=np.int64), int(n_free), bool(upper))


def unique_pair_keys(keys: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """``np.unique(keys, return_inverse=True)`` for int64 keys in [0, n²): compiled counting sorts when
    numba is there, NumPy's sort otherwise (same result)."""
    k = _load()
    if k is None:
        uniq, inv = np.unique(keys, return_inverse=True)
        return uniq, inv.reshape(-1)
    return k["unique_pair_keys"](np.ascontiguousarray(keys, dtype=np.int64), int(n))


def components_scipy(n: int, s0: np.ndarray, s1: np.ndarray) -> tuple[int, np.ndarray]:
    """SciPy version of :func:`components` (the fallback without numba, and its test oracle)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    g = coo_matrix((np.ones(len(s0)), (s0, s1)), shape=(n, n))
    m, labels = connected_components(g, directed=False)
    return int(m), labels


def components(n: int, s0: np.ndarray, s1: np.ndarray) -> tuple[int, np.ndarray]:
    """Connected components of the undirected graph on ``n`` vertices with edges (s0[e], s1[e]) (int arrays):
    their number and the label (n,) of every vertex, numbered by smallest vertex as
    ``scipy.sparse.csgraph.connected_components`` numbers them (compiled when numba is there, SciPy otherwise;
    same result)."""
    k = _load()
    if k is None:
        return components_scipy(n, s0, s1)
    m, labels = k["components"](int(n), np.ascontiguousarray(s0, dtype=np.int64), np.ascontiguousarray(s1, dtype=np.int64))
    return int(m), labels


class FusedSystem:
    """Energy, residual and tangent of one bar & hinge mesh with the compiled kernels.

    Parameters
    ----------
    mesh : solver.mesh.BarHingeMesh
    asm : solver.assembly.Assembler
        Its ``slot`` maps (bars first, then hinges) and ``free_of`` are reused as they are.
    """

    def __init__(self, mesh, asm):
        k = _load()
        if k is None:
            raise RuntimeError(f"compiled kernels unavailable: {_FAILED}")
        self._k = k
        self.mesh = mesh
        self.asm = asm
        self.bars = np.ascontiguousarray(mesh.bars, dtype=np.int64)
        self.hinges = np.ascontiguousarray(mesh.hinges, dtype=np.int64)
        self.L0 = np.ascontiguousarray(mesh.L0, dtype=float)
        self.K_A = np.ascontiguousarray(mesh.K_A, dtype=float)
        self.K_B = np.ascontiguousarray(mesh.K_B, dtype=float)
        self.bar_slot = asm.slot[0].reshape(len(self.bars), 36)
        self.hinge_slot = asm.slot[1].reshape(len(self.hinges), 144)
        # (once per assembler, not per solve: 90 µs of a 9 x 9 solve's setup)
        self.hinge_blk = asm.derived("hinge_blk", lambda: k["block_kinds"](np.ascontiguousarray(self.hinge_slot), 4))
        self.free_of = asm.free_of
        self.n_free = asm.n_free  # (a property of the assembler: read once, not per call)
        self.nnz = len(asm.indices)
        self.kernel = "numba"
        self._c = None
        if ASSEMBLE_KERNEL == "c":
            from .ckernels import function

            fn = function("assemble")
            if fn is not None:
                import functools

                self.kernel = "c"
                self._c_arrays = (self.bars, self.L0, self.K_A, np.ascontiguousarray(self.bar_slot, dtype=np.int64),
                                  self.hinges, self.K_B, np.ascontiguousarray(self.hinge_slot, dtype=np.int64),
                                  np.ascontiguousarray(self.hinge_blk, dtype=np.int64),
                                  np.ascontiguousarray(self.free_of, dtype=np.int64))
                b, L0, KA, bs, hg, KB, hs, hb, fo = (a.ctypes.data for a in self._c_arrays)
                # (the arrays above live with this object: their addresses are taken once)
                self._c = functools.partial(fn, len(self.bars), b, L0, KA, bs, len(self.hinges), hg, KB, hs, hb, fo)
                self._x_shape, self._th_shape, self._f_shape = (len(self.free_of) // 3, 3), self.K_B.shape, self.L0.shape

    def energy(self, x: np.ndarray, theta_sf: np.ndarray) -> tuple[float, float]:
        """(bending, stretching) energy of positions ``x`` (n_nodes, 3) at stress-free angles (n_hinges,)."""
        return self._k["energy"](np.ascontiguousarray(x), self.bars, self.L0, self.K_A, self.hinges,
                                 theta_sf, self.K_B)

    def trial_energy(self, x: np.ndarray, d: np.ndarray, alpha: float, theta_sf: np.ndarray):
        """Line-search trial (Eb, Es, x + dx, dx): dx (n_nodes, 3) holds the free-DOF step ``alpha * d`` ((n_free,)
        float) and 0 at fixed DOFs; the energies are :meth:`energy`'s at x + dx (bit for bit the numpy sequence)."""
        return self._k["trial_energy"](np.ascontiguousarray(x), np.ascontiguousarray(d, dtype=float), float(alpha),
                                       self.free_of, self.bars, self.L0, self.K_A, self.hinges, theta_sf, self.K_B)

    def trial_assemble(self, x: np.ndarray, d: np.ndarray, alpha: float, theta_sf: np.ndarray, stiffness: bool,
                       mixed: bool):
        """:meth:`trial_energy` and :meth:`assemble` at its x + dx in one pass: (Eb, Es, x + dx, dx, r, data,
        bar_force). With ``mixed`` the tangent takes the bar forces :meth:`predicted_bar_force` (x, dx) (returned
        as bar_force; None without ``mixed``); data is None without ``stiffness``. Bit for bit the separate calls
        (with the C assembly: its residual, tangent and energies, i.e. the energies to roundoff)."""
        if self._c is not None:
            x1, dx = self.free_step(x, d, alpha)
            bar_force = self.predicted_bar_force(x, dx) if mixed else None
            en = np.empty(2)
            r, data, _ = self._assemble_c(x1, theta_sf, stiffness, bar_force, en)
            return float(en[0]), float(en[1]), x1, dx, r, data, bar_force
        Eb, Es, x1, dx, r, data, bar_force = self._k["trial_assemble"](
            np.ascontiguousarray(x), np.ascontiguousarray(d, dtype=float), float(alpha), self.free_of, self.bars,
            self.L0, self.K_A, self.bar_slot, self.hinges, theta_sf, self.K_B, self.hinge_slot, self.hinge_blk,
            self.n_free, self.nnz, bool(stiffness), bool(mixed))
        return Eb, Es, x1, dx, r, (data if stiffness else None), (bar_force if mixed else None)

    def free_step(self, x: np.ndarray, d: np.ndarray, alpha: float):
        """(x + dx, dx): dx (n_nodes, 3) the free-DOF step ``alpha * d`` ((n_free,)), 0 at fixed DOFs."""
        return self._k["free_step"](np.ascontiguousarray(x), np.ascontiguousarray(d, dtype=float), float(alpha),
                                    self.free_of)

    def assemble(self, x: np.ndarray, theta_sf: np.ndarray, stiffness: bool = True,
                 bar_force: np.ndarray | None = None):
        """Free-DOF residual (n_free,) and, with ``stiffness``, the CSC data (nnz,) of the tangent.

        ``bar_force`` (n_bars,) float, optional: bar forces for the geometric stiffness instead of those at
        ``x`` (see :func:`solver.elements.bar_force_stiffness`, ``N_geometric``).
        """
        return self.assemble_energy(x, theta_sf, stiffness, bar_force)[:2]  # (the energies cost next to nothing)

    def assemble_energy(self, x: np.ndarray, theta_sf: np.ndarray, stiffness: bool = True,
                        bar_force: np.ndarray | None = None):
        """:meth:`assemble` and the (bending, stretching) energies at ``x`` from the same pass: (r, data, Eb, Es)
        (the energies bit for bit :meth:`energy`'s with the numba kernel, to roundoff with the C one)."""
        if self._c is not None:
            en = np.empty(2)
            r, data, _ = self._assemble_c(x, theta_sf, stiffness, bar_force, en)
            return r, data, float(en[0]), float(en[1])
        Eb, Es, r, data = self._k["assemble_energy"](
            np.ascontiguousarray(x), self.bars, self.L0, self.K_A, self.bar_slot, self.hinges, theta_sf, self.K_B,
            self.hinge_slot, self.hinge_blk, self.free_of, self.n_free, self.nnz, stiffness,
            _NO_FORCE if bar_force is None else np.ascontiguousarray(bar_force, dtype=float))
        return r, (data if stiffness else None), Eb, Es

    def _assemble_c(self, x, theta_sf, stiffness, bar_force, energy=None):
        """:meth:`assemble` by the C kernel; ``energy`` (2,) float, optional, receives (bending, stretching)."""
        x = np.ascontiguousarray(x, dtype=np.float64)
        th = np.ascontiguousarray(theta_sf, dtype=np.float64)
        force = None if bar_force is None else np.ascontiguousarray(bar_force, dtype=np.float64)
        # (the C kernel trusts its indices: arrays of the wrong size would be read out of bounds)
        if x.shape != self._x_shape or th.shape != self._th_shape or (force is not None and force.shape != self._f_shape):
            raise ValueError(f"positions {x.shape}, stress-free angles {th.shape} and bar forces "
                             f"{None if force is None else force.shape} must be {self._x_shape}, {self._th_shape}, "
                             f"{self._f_shape}")
        r = np.empty(self.n_free)  # (zeroed by the kernel)
        data = np.empty(self.nnz) if stiffness else None
        self._c(x, th, 1 if stiffness else 0, force, r, data, energy)
        return r, data, energy

    def hinge_load(self, x: np.ndarray, coef: np.ndarray) -> np.ndarray:
        """Free-DOF vector Σ_h coef_h ∂θ_h/∂x (n_free,) at positions ``x`` (n_nodes, 3); ``coef`` (n_hinges,)
        float, hinges with coef 0 skipped (the self-morphing load derivative, see solver.morph)."""
        return self._k["hinge_load"](np.ascontiguousarray(x), self.hinges, np.ascontiguousarray(coef, dtype=float),
                                       self.free_of, self.n_free)

    def predicted_bar_force(self, x: np.ndarray, dx: np.ndarray) -> np.ndarray:
        """(n_bars,) bar forces the step x → x + dx predicts to first order (both (n_nodes, 3))."""
        return self._k["predicted_bar_force"](np.ascontiguousarray(x), np.ascontiguousarray(dx), self.bars,
                                              self.L0, self.K_A)
