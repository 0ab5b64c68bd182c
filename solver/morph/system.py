"""system.py
---------
The discrete system of one design: :class:`SelfMorphing` gives the total potential energy Π(x, λ) of the bar &
hinge mesh (paper eq. (3)), its free-DOF residual r = ∂Π/∂x and tangent K = ∂²Π/∂x², their factorization and the
stability read off it, on the compiled kernels or the numpy fallback (:mod:`solver.backend`).
:func:`support_dofs` is the 3-2-1 support that removes the six rigid-body modes; :func:`prepare_all` builds and
caches the parts of a design that no solver setting changes (trivial shape, mesh, support, assembly maps,
factorization pattern).
"""

from __future__ import annotations

import threading
from collections import OrderedDict

import numpy as np
import scipy.sparse as sp

from .. import backend as _backend
from ..numerics import kernels as _kernels
from . import stability as _stability
from ..numerics.assembly import Assembler
from ..numerics.blockpattern import BlockPattern
from ..numerics.linsolve import Factor
from ..model.elements import bar_energy, bar_force_stiffness, dihedral_gradient_hessian, hinge_energy, hinge_force_stiffness
from ..model.material import Material
from ..model.mesh import BarHingeMesh, bar_hinge_mesh
from ..model.snags import SUBSTRATE, TOP, TrivialShape, trivial_shape
from ..model.weave import Weave


# ------------------------------------------------------------------------------------------ support
def support_dofs(mesh: BarHingeMesh, trivial: TrivialShape, weave: Weave, quad: int | None = None) -> tuple[np.ndarray, int]:
    """3-2-1 support on the corners of one square, away from snags.

    The square is, unless given, the substrate square whose cell is farthest from every snag cell
    (ties: nearest the weave's centroid); with no substrate square, a top square.
    Corner c0 is fixed in x, y, z; c1 in the two directions across edge c0–c1; c3 along the normal.

    Returns
    -------
    fixed : (6,) int
        Fixed DOFs.
    quad : int
        The supporting square.
    """
    if quad is None:
        sub = np.flatnonzero(trivial.quad_kind == SUBSTRATE)
        cand = sub if len(sub) else np.flatnonzero(trivial.quad_kind == TOP)
        cell_c = weave.points[weave.cells].mean(axis=1)
        c = cell_c[trivial.quad_cell[cand]]
        marked = trivial.block >= 0
        if marked.any() and len(sub):
            m = cell_c[marked]
            if len(c) * len(m) <= 250_000:  # all pairs (cKDTree's bits): cheaper than importing scipy.spatial (0.2 s)
                dist = np.sqrt(np.min(((c[:, None, :] - m[None, :, :]) ** 2).sum(axis=2), axis=1))
            else:
                from scipy.spatial import cKDTree

                dist, _ = cKDTree(m).query(c)
        else:
            dist = np.zeros(len(cand))
        centre = np.linalg.norm(c - cell_c.mean(axis=0), axis=1)
        # farthest from snags first, then nearest the centroid, then lowest index: deterministic
        quad = int(cand[np.lexsort((cand, centre, -np.round(dist, 9)))[0]])
    corners = trivial.quads[quad]
    X = mesh.X0
    c0, c1, c3 = corners[0], corners[1], corners[3]
    along = int(np.argmax(np.abs(X[c1] - X[c0])))
    normal = np.cross(X[c1] - X[c0], X[c3] - X[c0])
    up = int(np.argmax(np.abs(normal)))
    fixed = [3 * c0, 3 * c0 + 1, 3 * c0 + 2]
    fixed += [3 * c1 + a for a in range(3) if a != along]
    fixed += [3 * c3 + up]
    fixed = np.array(sorted(set(fixed)), dtype=np.int64)
    if len(fixed) != 6:
        raise ValueError(f"support square {quad} is degenerate")
    return fixed, quad


# -------------------------------------------------------------------------------------------- model
class SelfMorphing:
    """The bar & hinge system of one snagged weave with its topology-only work done once."""

    #: With the C backend, newton's full-step line-search trial also assembles the next iterate (False: separate
    #: energy and assembly passes, the oracle of tests/test_solver.py)
    fused_trial = True

    def __init__(
        self,
        mesh: BarHingeMesh,
        fixed_dofs: np.ndarray,
        assembler: Assembler | None = None,
        backend: str = "auto",
        nodes: BlockPattern | None | str = "auto",
        *,
        kernels: str | None = None,
    ):
        # backend: "auto", "c" or "numpy" (solver.backend; kernels= is its old name, see backend_arg)
        self.backend = _backend.resolve(backend_arg(backend, kernels))
        self.mesh = mesh
        self.fixed = fixed_dofs
        self.asm = (
            assembler
            if assembler is not None
            else Assembler.build(mesh.n_nodes, [mesh.bars, mesh.hinges], fixed_dofs, upper=True, backend=self.backend)
        )
        if isinstance(nodes, str):  # "auto": the node-block factorization with the C backend
            nodes = _block_pattern(self.asm) if self.backend == "c" else None
        self.nodes = nodes  # node blocks of the tangent for linsolve's block LDLᵀ (None: by size)
        self._diag = None  # CSC slots of the diagonal, for shifted tangents (rare: found on first use)
        self.dtheta = np.pi - mesh.theta0  # dθ_SF/dλ
        self.active = np.flatnonzero(self.dtheta != 0.0)
        self._theta_sf = (None, None)  # (λ, θ_SF(λ)) last asked for
        self.load_coef = -(mesh.K_B * self.dtheta)  # ∂r/∂λ = Σ_h load_coef_h ∂θ_h/∂x (load_derivative)
        self.factor: Factor | None = None
        self.n_factorizations = 0
        self.last_tangent = None  # (x, λ, K) of the last residual evaluation with stiffness
        self.should_stop = None  # optional callable, polled once per Newton iteration
        self.mixed = False  # use the mixed tangent (set by self_morph from the options)
        self.plain_if_indefinite = False  # the plain tangent where the mixed one is not positive definite
        self.plain_increments = 0  # Newton calls in which that happened
        self.bar_force = None  # (n_bars,) bar forces predicted by the last step, for the mixed tangent
        self.branch_states: list = []  # the equilibria left at branch switches (self_morph), for alternatives
        self.factor_shift = 0.0
        self.fused = None
        if self.backend == "c":
            self.fused = _kernels.FusedSystem(mesh, self.asm)
            n = self.asm.n_free
            # every tangent shares this pattern: a shallow copy with new data skips SciPy's constructor checks
            # (16 of the 250 µs of a 9 x 9 residual with stiffness)
            # (built once per assembler: SciPy's constructor checks cost 135 µs of every 9 x 9 solve's setup)
            self._K_pattern = self.asm.derived(
                "csc_pattern", lambda: sp.csc_matrix((np.zeros(len(self.asm.indices)), self.asm.indices, self.asm.indptr), shape=(n, n))
            )

    @property
    def diag(self) -> np.ndarray:
        """(n_free,) int: CSC data slot of every diagonal entry of the tangent."""
        if self._diag is None:
            self._diag = self.asm.diagonal_slots
        return self._diag

    def solve(self, K: sp.csc_matrix, r: np.ndarray, shift: float = 0.0) -> np.ndarray | None:
        """Newton step −(K + shift I)⁻¹ r; keeps the factorization for the next predictor."""
        return self.apply_inverse(K, r, shift, negate=True)

    def apply_inverse(self, K: sp.csc_matrix, b: np.ndarray, shift: float = 0.0, negate: bool = False) -> np.ndarray | None:
        """(K + shift I)⁻¹ b (its negative with ``negate``) for the upper-triangle CSC tangent ``K``, by a fresh
        factorization of it; None where singular or not finite."""
        if shift:
            K = K.copy()
            K.data[self.diag] += shift
        self.factor_shift = shift  # (what self.factor holds: K + factor_shift I)
        self.n_factorizations += 1
        if self.factor is None:
            self.factor = Factor(K, nodes=self.nodes)
        else:
            self.factor.refactor(K)
        if not self.factor.ok:
            return None
        return self.factor.solve_finite(b, negate)

    def instability(self, K: sp.csc_matrix) -> bool:
        """True where the plain tangent ``K`` (whose factorization ``self.factor`` holds) has an eigenvalue below
        :func:`solver.morph.stability.negative_threshold`: the equilibrium is not stable. Free where the factorization is
        positive definite; otherwise one more factorization, of K − threshold · I, whose inertia decides (a dense or
        Lanczos eigenvalue solve where the factorization does not report inertia)."""
        f = self.factor
        if f is not None and f.ok and f.positive_definite:
            return False
        limit = _stability.negative_threshold(K)
        if f is None or not f.ok or f.positive_definite is None:
            return self.lowest_mode(K)[0] < limit
        self.apply_inverse(K, np.zeros(K.shape[0]), shift=-limit)
        return not (self.factor.ok and self.factor.positive_definite)

    def lowest_mode(self, K: sp.csc_matrix) -> tuple[float, np.ndarray]:
        """(μ, φ): the lowest eigenvalue of the plain tangent ``K`` and its unit eigenvector (n_free,), signed by
        :func:`solver.morph.stability.lowest_eigenpair`'s convention. Shifts s = 4^k s0 are tried until K + s I is positive
        definite (then once halved where that stays so), and inverse iteration on K + s I, reusing that
        factorization, converges to the lowest eigenpair at a rate of at most 1/2 per step."""
        f = self.factor
        if f is None or f.positive_definite is None:  # (no inertia from this linear solver)
            return _stability.dense_lowest(K) if K.shape[0] <= _stability.DENSE_MAX_DOF else _stability.sparse_lowest(K)
        zero = np.zeros(K.shape[0])
        s = -4.0 * _stability.negative_threshold(K)
        if f.ok:  # a first guess from a few steps of inverse iteration on the factorization at hand (of K + shift I)
            near = _stability.lowest_eigenpair(K, f, shift=self.factor_shift, max_iter=8)[0]
            if near < 0.0:
                s = max(s, -1.5 * near)
        first = True
        for _ in range(60):
            self.apply_inverse(K, zero, shift=s)
            if self.factor.ok and self.factor.positive_definite:
                break
            s *= 4.0
            first = False
        else:
            return _stability.dense_lowest(K) if K.shape[0] <= _stability.DENSE_MAX_DOF else _stability.sparse_lowest(K)
        if not first:
            self.apply_inverse(K, zero, shift=0.5 * s)
            if self.factor.ok and self.factor.positive_definite:
                s *= 0.5
            else:
                self.apply_inverse(K, zero, shift=s)
        mu, phi, _ = _stability.lowest_eigenpair(K, self.factor, shift=s)
        return mu, phi

    def theta_sf(self, lam: float) -> np.ndarray:
        """Stress-free hinge angles θ0 + λ (π − θ0) (n_hinges,); the last λ's are kept (a Newton call asks
        for the same λ at every residual and energy). The array returned must not be modified."""
        if self._theta_sf[0] != lam:
            self._theta_sf = (lam, self.mesh.theta0 + lam * self.dtheta)
        return self._theta_sf[1]

    def energy(self, x: np.ndarray, lam: float) -> tuple[float, float]:
        """(bending, stretching) energy, N·mm."""
        m = self.mesh
        if self.fused is not None:
            Eb, Es = self.fused.energy(x, self.theta_sf(lam))
            return float(Eb), float(Es)
        return (float(hinge_energy(x, m.hinges, self.theta_sf(lam), m.K_B).sum()), float(bar_energy(x, m.bars, m.L0, m.K_A).sum()))

    def trial_energy(self, x: np.ndarray, d: np.ndarray, alpha: float, lam: float):
        """Line-search trial (Π(x + dx), x + dx, dx), dx (n_nodes, 3) the free-DOF step ``alpha * d`` (0 at fixed
        DOFs). Compiled in one call where the kernels are (the same arithmetic as the numpy lines below)."""
        if self.fused is not None:
            Eb, Es, x1, dx = self.fused.trial_energy(x, d, alpha, self.theta_sf(lam))
            return Eb + Es, x1, dx
        x1, dx = self.free_step(x, d, alpha)
        return self.total_energy(x1, lam), x1, dx

    def free_step(self, x: np.ndarray, d: np.ndarray, alpha: float):
        """(x + dx, dx), dx (n_nodes, 3) the free-DOF step ``alpha * d`` ((n_free,)), 0 at fixed DOFs (compiled
        where the kernels are: the same arithmetic)."""
        if self.fused is not None:
            return self.fused.free_step(x, d, alpha)
        dx = np.zeros(x.shape)
        dx.reshape(-1)[self.asm.free] = alpha * d
        return x + dx, dx

    def total_energy(self, x: np.ndarray, lam: float) -> float:
        """Π = bending + stretching energy, N·mm (the line search's; one call less than ``sum(energy())``)."""
        if self.fused is not None:
            Eb, Es = self.fused.energy(x, self.theta_sf(lam))
            return float(Eb) + float(Es)
        Eb, Es = self.energy(x, lam)
        return Eb + Es

    def residual(self, x: np.ndarray, lam: float, stiffness: bool = True):
        """Free-DOF residual r = ∂Π/∂x (n_free,) and, optionally, the CSC tangent stiffness.

        The tangent is the mixed one (geometric bar stiffness from ``bar_force``) when ``mixed`` is set
        and a step has predicted bar forces; the residual is always the exact ∂Π/∂x at ``x``.
        """
        m = self.mesh
        N_geo = self.bar_force if (self.mixed and stiffness) else None
        if self.fused is not None:
            r, data = self.fused.assemble(x, self.theta_sf(lam), stiffness, bar_force=N_geo)
            return r, (self._tangent(data) if stiffness else None)
        fb, Kb = bar_force_stiffness(x, m.bars, m.L0, m.K_A, stiffness, N_geometric=N_geo)
        fh, Kh = hinge_force_stiffness(x, m.hinges, self.theta_sf(lam), m.K_B, stiffness)
        r = self.asm.vector([fb, fh])[self.asm.free]
        K = self.asm.matrix([Kb, Kh]) if stiffness else None
        return r, K

    def residual_energy(self, x: np.ndarray, lam: float, stiffness: bool = True):
        """(r, K, Π): :meth:`residual` and :meth:`total_energy` at ``x``, from one pass with the compiled kernels."""
        if self.fused is None:
            r, K = self.residual(x, lam, stiffness)
            return r, K, self.total_energy(x, lam)
        N_geo = self.bar_force if (self.mixed and stiffness) else None
        r, data, Eb, Es = self.fused.assemble_energy(x, self.theta_sf(lam), stiffness, bar_force=N_geo)
        return r, (self._tangent(data) if stiffness else None), Eb + Es

    def _tangent(self, data: np.ndarray) -> sp.csc_matrix:
        """The CSC tangent with the compiled kernels' ``data`` (nnz,) on the assembler's pattern."""
        # a bare instance sharing the pattern's attributes: copy.copy's protocol costs 4 x as much
        K = sp.csc_matrix.__new__(sp.csc_matrix)
        K.__dict__.update(self._K_pattern.__dict__)
        K.data = data
        return K

    def trial_residual(self, x: np.ndarray, d: np.ndarray, alpha: float, lam: float, stiffness: bool):
        """:meth:`trial_energy` fused with the next iterate's :meth:`residual` at x + dx as it would be after
        :meth:`step_taken` (x, dx): (Π(x + dx), x + dx, dx, (r, K, bar_force)), bar_force what step_taken would
        record (None unless ``mixed``), K None without ``stiffness``. Compiled kernels only; bit for bit the
        separate calls."""
        Eb, Es, x1, dx, r, data, bar_force = self.fused.trial_assemble(x, d, alpha, self.theta_sf(lam), stiffness, self.mixed)
        return Eb + Es, x1, dx, (r, self._tangent(data) if stiffness else None, bar_force)

    def step_taken(self, x: np.ndarray, dx: np.ndarray | None) -> None:
        """Record the bar forces the step x → x + dx predicts, N + K_A u·Δ (the mixed tangent's).

        ``dx`` (n_nodes, 3) float, or None: the next tangent is taken at an equilibrium (or the mixed
        tangent is off), so the bar forces there are used.
        """
        if not self.mixed or dx is None:
            self.bar_force = None
            return
        if self.fused is not None:
            self.bar_force = self.fused.predicted_bar_force(x, dx)
            return
        m = self.mesh
        b0, b1 = m.bars[:, 0], m.bars[:, 1]
        d = x[b1] - x[b0]
        L = np.sqrt(np.einsum("ij,ij->i", d, d))
        self.bar_force = m.K_A * (L - m.L0 + np.einsum("ij,ij->i", d, dx[b1] - dx[b0]) / L)

    def load_derivative(self, x: np.ndarray) -> np.ndarray:
        """∂r/∂λ at x (n_free,): −Σ K_B (π − θ0) ∂θ/∂x."""
        if self.fused is not None:
            return self.fused.hinge_load(x, self.load_coef)
        m = self.mesh
        h = m.hinges[self.active]
        _, g, _ = dihedral_gradient_hessian(x, h, hessian=False)
        f = self.load_coef[self.active][:, None] * g
        full = np.zeros(self.asm.n_dof)
        full += np.bincount(self.asm.dofs[1][self.active].reshape(-1), weights=f.reshape(-1), minlength=self.asm.n_dof)
        return full[self.asm.free]


_PREPARED: "OrderedDict[tuple, tuple]" = OrderedDict()
_PREPARED_LOCK = threading.Lock()
_PREPARED_SIZE = 16


def _block_pattern(asm: Assembler) -> BlockPattern:
    """Node-block symbolic factorization of the tangent assembled by ``asm``."""
    return BlockPattern(asm.free_of, asm.indptr, asm.indices)


def backend_arg(backend: str, kernels: str | None) -> str:
    """The ``backend=`` argument, or its old name ``kernels=`` where given: "numba" is taken as "c" (the compiled
    kernels are the C extension's now) with a DeprecationWarning."""
    if kernels is None:
        return backend
    if backend != "auto" and backend != kernels:
        raise ValueError(f"backend={backend!r} and its old name kernels={kernels!r} disagree; give backend= only")
    if kernels == "numba":
        import warnings

        warnings.warn(
            "kernels='numba' is backend='c' now (the compiled kernels are solver/_ckernels.c's)", DeprecationWarning, stacklevel=3
        )
        return "c"
    if kernels not in _backend.CHOICES:
        raise ValueError(f"kernels (now backend=) must be one of {_backend.CHOICES}, got {kernels!r}")
    return kernels


def prepare(weave: Weave, theta: np.ndarray, material: Material, support: int | None, backend: str = "auto"):
    """Trivial shape, mesh, support and assembly maps of one snagged weave, cached (see :func:`prepare_all`)."""
    return prepare_all(weave, theta, material, support, backend)[:5]


def prepare_all(weave: Weave, theta: np.ndarray, material: Material, support: int | None, backend: str = "auto"):
    """Trivial shape, mesh, support, assembly maps and node-block factorization pattern, cached.

    They depend only on the weave, the pattern, the material and the support, not on the solver
    settings, so re-solving the same design (preview, then final; a GA's repeats) skips them. The cached
    objects are never modified; every solve builds its own SelfMorphing around them (thread-safe). The
    block pattern is None with the numpy backend (``backend``, :mod:`solver.backend`: the block factorization is
    the C extension's).
    """
    backend = _backend.resolve(backend)
    wkey = ("sheet",) + tuple(weave.grid_shape) if weave.name == "sheet" and weave.grid_shape else ("id", id(weave))
    key = (wkey, theta.tobytes(), material, support, backend)
    with _PREPARED_LOCK:
        hit = _PREPARED.get(key)
        if hit is not None:
            _PREPARED.move_to_end(key)
            return hit[1:]
    trivial = trivial_shape(weave, theta, material.a)
    mesh = bar_hinge_mesh(trivial, material)
    fixed, quad = support_dofs(mesh, trivial, weave, support)
    asm = Assembler.build(mesh.n_nodes, [mesh.bars, mesh.hinges], fixed, upper=True, backend=backend)
    out = (trivial, mesh, fixed, quad, asm, _block_pattern(asm) if backend == "c" else None)
    for obj in (trivial, mesh):  # shared between solves: make accidental writes fail loudly
        for v in vars(obj).values():
            if isinstance(v, np.ndarray):
                v.flags.writeable = False
    with _PREPARED_LOCK:
        _PREPARED[key] = (weave,) + out  # holding the weave keeps its id from being reused
        while len(_PREPARED) > _PREPARED_SIZE:
            _PREPARED.popitem(last=False)
    return out


def clear_prepared() -> None:
    """Forget every design :func:`prepare_all` cached (a benchmark's cold solves, a test's fresh state)."""
    with _PREPARED_LOCK:
        _PREPARED.clear()
