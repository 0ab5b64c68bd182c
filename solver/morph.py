"""morph.py
-------------
Self-morphing: the rest shape of a snagged weave (paper section 3, docs/model.md "Self-morphing").

The stress-free angles of all hinges are ramped from their trivial-shape values θ0 to π,

    θ_SF(λ) = θ0 + λ (π − θ0),   λ: 0 → 1,

and Newton–Raphson follows the equilibrium path r(x, λ) = ∂Π/∂x = 0 from the trivial shape. The rest
shape is the end of that path followed continuously (docs/model.md, "Self-morphing"): a too-large increment can let Newton land
on another equilibrium, so every increment is checked and cut when

* Newton does not converge in a few iterations, or the line search fails (energy would increase;
  where the tangent is indefinite it is shifted until the step descends),
* the corrector moves the shape much further than the predictor did (a jump to another branch).

Each increment starts from a tangent predictor (the path's slope dx/dλ = −K⁻¹ ∂r/∂λ); after easy
increments the step grows. Six rigid-body modes are removed by a 3-2-1 support on one substrate cell
away from the snags.

With ``mixed`` (both presets), Newton's tangent is the *mixed* one: its geometric bar stiffness
N/L (I − u uᵀ) takes the bar forces the last step predicted by linearisation, N + K_A u·Δ, instead of those
at the new iterate. This is Newton's method on the two-field (Hellinger–Reissner) form of the bar energy,
½ K_A (L − L0)² replaced by N (L − L0) − N² / (2 K_A), the bar forces condensed out bar by bar. The bars
are stiff (K_A L0² ≈ 85 K_B for Mylar), and a Newton step that turns a bar by φ stretches it by about
L0 φ² / 2: the plain tangent then sees large spurious bar forces and the next step overshoots back
(residuals falling by only 2–10 × per iteration, measured); the mixed one stays quadratic from much
further away. Residual, energy and line search are unchanged, so every converged state is an equilibrium
of the same model and Π never increases across accepted steps.

Converging from further away, the mixed tangent alone also crosses sharp turns of the path, where the plain
one fails and cuts its step, and so ended on another equilibrium for 8 of 262 test scenes. Its iterates
then pass where Π is not convex. With ``plain_if_indefinite`` (both presets) a Newton iterate whose tangent is
not positive definite (the block LDLᵀ reads it off its pivot blocks) switches to the plain tangent for the
rest of its increment; on the 262 scenes that ended where the fine-ramp reference ends every time, with
about 37 % fewer factorizations than the plain tangent throughout (docs/solver.md). Near a limit point (an
increment cut below ``mixed_until``) the plain tangent takes over for the rest of the solve: there it lands
snaps where the fine-ramp reference does. With ``indefinite_cuts`` (2 in both presets) the
first intermediate increments where the hand-over would happen are cut at once instead: the plain tangent
nearly always failed to converge there after ``max_iter`` iterations and cut them anyway.
"""

from __future__ import annotations

import math
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass, field, replace

import numpy as np
import scipy.sparse as sp

from . import backend as _backend
from .numerics import kernels as _kernels
from . import stability as _stability
from .numerics.assembly import Assembler
from .numerics.linsolve import BlockPattern, Factor
from .model.elements import bar_energy, bar_force_stiffness, bar_lengths, hinge_energy, hinge_force_stiffness
from .model.material import Material
from .model.mesh import BarHingeMesh, bar_hinge_mesh
from .model.snags import KIND_NAMES, SUBSTRATE, TOP, TrivialShape, trivial_shape
from .model.weave import Weave, sheet


class SolverError(RuntimeError):
    """The self-morphing solver could not reach a converged rest shape.

    Attributes
    ----------
    diagnostics : dict
        λ reached, last increment, iterations, residual history, reason.
    """

    def __init__(self, message: str, diagnostics: dict):
        super().__init__(message)
        self.diagnostics = diagnostics


class SolveCancelled(SolverError):
    """``should_stop()`` asked the solver to stop (e.g. a newer edit superseded this solve)."""


@dataclass(frozen=True)
class SolverOptions:
    """Accuracy and step-control knobs of the self-morphing solver.

    tol : relative residual ‖r‖ / ‖r(trivial, λ=1)‖ at the rest shape.
    tol_increment : relative residual at intermediate increments (the path need not be exact there).
    initial_step, max_step, min_step : load increment Δλ control.
    max_iter : Newton iterations per increment before the increment is cut.
    final_iter : Newton iterations allowed for the last increment at ``tol``.
    jump_ratio : an increment is cut when ‖corrector‖ > jump_ratio · ‖predictor‖ + jump_abs · a.
    grow : factor on Δλ after an increment that converged in ≤ 3 iterations.
    snap_step, snap_iter, max_snaps : at a limit point (no equilibrium continues the path, however
        small the increment) the weave snaps: a damped Newton descent of Π at λ + snap_step from the
        last equilibrium finds the state it snaps to, as a physical snap-through does.
    snap_after : try that snap increment as soon as this many increments in a row have failed at one λ
        (0: only once the increment is cut below min_step).
    increment_dof : intermediate increments converge to tol_increment · min(1, √(increment_dof / n_free)):
        bigger weaves are floppier, the same residual leaves a bigger error on the path, and a sloppy path
        meets spurious limit points (measured on 41 x 41 and 60 x 60 sheets, docs/solver.md).
    mixed : use the mixed Newton tangent (module docstring); False: the plain displacement tangent.
    mixed_until : once an increment is cut below this Δλ (a limit point is near), the plain tangent is used
        for the rest of the solve.
    plain_if_indefinite : with the mixed tangent, a Newton iterate whose tangent is not positive definite
        switches to the plain tangent for the rest of its increment (module docstring). Needs a linear solver
        that reports definiteness (the block LDLᵀ, CHOLMOD, QDLDL); with one that does not (SuperLU) the
        whole solve uses the plain tangent.
    indefinite_cuts : with ``plain_if_indefinite``, the first this many intermediate increments (λ < 1, not
        snaps) whose Newton iterate meets such a tangent are cut at once instead: the plain tangent's failure
        to converge would have cut them after ``max_iter`` iterations anyway in almost every case (131 of 148
        such Newton calls on 150 GA patterns). Later ones, and the last increment, hand over: where
        the mixed tangent stays indefinite along the path (the 9 x 9 centre cell above λ ≈ 0.79) the plain one
        converges, and cutting every time crawled (48 factorizations instead of 21).
    snap_window : once the lowest λ above the current one that an increment has failed to reach (the bracket
        of a fold) is within this of λ, the next failed increment snaps at once (at λ + snap_step, the plain
        tangent) instead of halving on down to min_step: each halving costs a failed increment and the
        snap that follows is the same (0: only below min_step or per snap_after).
    post_snap_step : Δλ after a snap that moved the shape (0: snap_step).
    final_hold : after the last increment (to λ = 1) fails by a jump, approach λ = 1 in halves, trying λ = 1
        again only within max(snap_window, snap_step) of it or after a snap, instead of retrying it with
        ``final_iter`` iterations after every easy increment.
    stable : the rest shape is a *stable* equilibrium (docs/model.md, "Self-morphing"): every equilibrium the path reaches is
        checked (the inertia of its plain tangent); where one is not stable, the loss is located by bisection on λ
        to ``bisect_tol``, the state is pushed along the eigenvector of its lowest eigenvalue and Π is minimised
        at that λ (both signs; the lower energy wins, ties go to the sign convention of
        :func:`solver.stability.lowest_eigenpair`), and the ramp goes on from there. False: follow the path only
        (it may end on an unstable equilibrium, e.g. the symmetric state of a mirror-symmetric pattern).
    bisect_tol : width in λ to which a loss of stability is located before the switch.
    max_switches : branch switches allowed in one solve.
    hold : after a failed increment, the path does not step past the λ that failed before it has reached
        it (step growth alone would jump over a hard stretch: two of twenty 7 x 7 sheets with three snags
        then ended on another branch with the mixed tangent). The final increment is exempt: it gets
        ``final_iter`` iterations, and on the paper's 1 x 5 strip it crosses the limit point at λ ≈ 0.858 and
        lands where the fine-ramp reference lands after snapping there (50 factorizations against 205).
    """

    tol: float = 1e-8
    tol_increment: float = 1e-4
    initial_step: float = 0.125
    max_step: float = 0.5
    min_step: float = 1e-4
    max_iter: int = 8
    final_iter: int = 30
    jump_ratio: float = 1.0
    jump_abs: float = 0.02
    grow: float = 2.0
    snap_step: float = 2e-3
    snap_iter: int = 400
    max_snaps: int = 20
    snap_after: int = 0
    increment_dof: int = 600
    mixed: bool = False
    mixed_until: float = 4e-3
    hold: bool = False
    plain_if_indefinite: bool = False
    indefinite_cuts: int = 0
    snap_window: float = 0.0
    post_snap_step: float = 0.0
    final_hold: bool = False
    stable: bool = True
    bisect_tol: float = 0.05
    max_switches: int = 8

    def __post_init__(self) -> None:
        for name in ("mixed", "hold", "plain_if_indefinite", "final_hold", "stable"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"solver option {name} must be True or False, got {getattr(self, name)!r}")
        if not (isinstance(self.mixed_until, (int, float)) and 0.0 <= self.mixed_until <= 1.0):
            raise ValueError(f"solver option mixed_until must be a load increment in [0, 1], got {self.mixed_until!r}")
        for name in ("tol", "tol_increment", "initial_step", "max_step", "min_step", "jump_ratio", "jump_abs",
                     "grow", "snap_step", "bisect_tol"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and np.isfinite(v) and v > 0):
                raise ValueError(f"solver option {name} must be a positive number, got {v!r}")
        for name in ("initial_step", "max_step", "min_step", "snap_step"):
            if getattr(self, name) > 1.0:
                raise ValueError(f"solver option {name} is a load increment and must be <= 1, got {getattr(self, name)!r}")
        for name in ("snap_window", "post_snap_step"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and np.isfinite(v) and 0.0 <= v <= 1.0):
                raise ValueError(f"solver option {name} must be a load increment in [0, 1], got {v!r}")
        for name in ("max_iter", "final_iter", "snap_iter", "max_snaps", "snap_after", "increment_dof", "indefinite_cuts",
                     "max_switches"):
            v = getattr(self, name)
            lo = 0 if name in ("max_snaps", "snap_after", "indefinite_cuts", "max_switches") else 1
            if not isinstance(v, int) or v < lo:
                raise ValueError(f"solver option {name} must be a whole number >= {lo}, got {v!r}")


#: Step control of the plain tangent, validated for it, where the mixed one cannot be used safely.
PLAIN_STEPS = {"hold": False, "max_step": 0.5, "grow": 2.0, "tol_increment": 1e-4, "snap_window": 0.0, "post_snap_step": 0.0,
               "final_hold": False}

PRESETS: dict[str, SolverOptions] = {
    # the mixed tangent, handing over to the plain one wherever a Newton iterate's tangent is not positive
    # definite: on 262 test scenes (random 9 x 9 to 15 x 15, 7 x 7 bistable sheets, 3D weaves, the paper's
    # patterns) it ended where the fine-ramp reference ends, with about 37 % fewer factorizations than the plain
    # tangent alone (the mixed one alone ended on another equilibrium for 8 of them; docs/solver.md)
    # steps grow by 1.4, not 2 (doubled steps failed more often than they saved), intermediate increments
    # converge to 1e-5, and the first two intermediate increments whose mixed tangent turns indefinite are cut at
    # once (the plain tangent almost always failed there after 8 iterations); near folds, a fold bracketed within
    # 0.004 snaps at once, the step after a snap is 0.02, and a last increment that jumped is approached in halves
    # (a window of 0.01 sent one GA pattern 18 mm off). benchmarks/path_check.py judges these against the reference
    "final": SolverOptions(mixed=True, plain_if_indefinite=True, hold=True, max_step=0.375, final_iter=30, grow=1.4, tol_increment=1e-5,
                           indefinite_cuts=2, snap_window=0.004, post_snap_step=0.02, final_hold=True),
    # the same path to a looser residual
    "preview": SolverOptions(tol=1e-5, mixed=True, plain_if_indefinite=True, hold=True, max_step=0.375, final_iter=60,
                             grow=1.4, tol_increment=1e-5, indefinite_cuts=2, snap_window=0.004,
                             post_snap_step=0.02, final_hold=True),
    # the oracle keeps the plainest step control: fixed fine steps, cut-only, snaps only below min_step,
    # the displacement-form Newton tangent
    "reference": SolverOptions(tol=1e-10, tol_increment=1e-8, initial_step=0.02, max_step=0.02, snap_after=0,
                               increment_dof=10**9, mixed=False),
}


@dataclass
class RestShape:
    """A solved rest shape and everything needed to use it.

    Attributes
    ----------
    weave : Weave
    material : Material
    theta : (P,) bool
    trivial : TrivialShape
    mesh : BarHingeMesh
    nodes : (n, 3) float
        Rest positions of all mesh nodes, mm.
    triangles : (T, 3) int
    triangle_kind : (T,) int8
    node_kind : (n,) int8
    energy : float
        Total potential energy Π at the rest shape, N·mm.
    energies : dict
        ``bending``, ``stretching`` parts.
    stats : dict
        Increments, iterations, residual history, timings.
    """

    weave: Weave
    material: Material
    theta: np.ndarray
    trivial: TrivialShape
    mesh: BarHingeMesh
    nodes: np.ndarray
    energy: float
    energies: dict
    stats: dict = field(default_factory=dict)
    branch_states: list = field(default_factory=list, repr=False)
    _alternatives: list | None = field(default=None, repr=False, compare=False)

    @property
    def stable(self) -> bool:
        """True: the tangent stiffness at the rest shape is positive definite (``stats["stable"]``)."""
        return bool(self.stats.get("stable", False))

    @property
    def alternatives(self) -> list["Alternative"]:
        """The shapes a maker of this design could meet besides the rest shape (:func:`alternatives`), computed on
        first use; empty when the path never lost stability."""
        if self._alternatives is None:
            self._alternatives = alternatives(self)
        return self._alternatives

    @property
    def trivial_nodes(self) -> np.ndarray:
        """(n, 3) float: the same nodes in the trivial shape."""
        return self.mesh.X0

    @property
    def triangles(self) -> np.ndarray:
        return self.mesh.triangles

    @property
    def triangle_kind(self) -> np.ndarray:
        return self.mesh.triangle_kind

    @property
    def node_kind(self) -> np.ndarray:
        return self.mesh.node_kind

    @property
    def point_positions(self) -> np.ndarray:
        """(V, 3) float: rest position of every weave lattice point's substrate node, NaN where none."""
        pn = self.trivial.point_node
        out = np.full((len(pn), 3), np.nan)
        out[pn >= 0] = self.nodes[pn[pn >= 0]]
        return out

    @property
    def grid(self) -> np.ndarray:
        """(M+1, N+1, 3) float for sheets: substrate corner nodes, NaN where a grid point has none."""
        if self.weave.grid_shape is None:
            raise AttributeError("grid is defined for rectangular sheets only; use point_positions")
        M, N = self.weave.grid_shape
        return self.point_positions.reshape(M + 1, N + 1, 3)

    @property
    def pattern(self) -> np.ndarray:
        return self.weave.theta_to_pattern(self.theta)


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

    def __init__(self, mesh: BarHingeMesh, fixed_dofs: np.ndarray, assembler: Assembler | None = None,
                 backend: str = "auto", nodes: BlockPattern | None | str = "auto", *, kernels: str | None = None):
        # backend: "auto", "c" or "numpy" (solver.backend; kernels= is its old name, see _backend_arg)
        self.backend = _backend.resolve(_backend_arg(backend, kernels))
        self.mesh = mesh
        self.fixed = fixed_dofs
        self.asm = assembler if assembler is not None else Assembler.build(
            mesh.n_nodes, [mesh.bars, mesh.hinges], fixed_dofs, upper=True, backend=self.backend)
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
            self._K_pattern = self.asm.derived("csc_pattern", lambda: sp.csc_matrix(
                (np.zeros(len(self.asm.indices)), self.asm.indices, self.asm.indptr), shape=(n, n)))

    @property
    def diag(self) -> np.ndarray:
        """(n_free,) int: CSC data slot of every diagonal entry of the tangent."""
        if self._diag is None:
            self._diag = self.asm.diagonal_slots
        return self._diag

    def solve(self, K: sp.csc_matrix, r: np.ndarray, shift: float = 0.0) -> np.ndarray | None:
        """Newton step −(K + shift I)⁻¹ r; keeps the factorization for the next predictor."""
        return self.apply_inverse(K, r, shift, negate=True)

    def apply_inverse(self, K: sp.csc_matrix, b: np.ndarray, shift: float = 0.0,
                      negate: bool = False) -> np.ndarray | None:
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
        :func:`solver.stability.negative_threshold`: the equilibrium is not stable. Free where the factorization is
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
        :func:`solver.stability.lowest_eigenpair`'s convention. Shifts s = 4^k s0 are tried until K + s I is positive
        definite (then once halved where that stays so), and inverse iteration on K + s I, reusing that
        factorization, converges to the lowest eigenpair at a rate of at most 1/2 per step."""
        f = self.factor
        if f is None or f.positive_definite is None:  # (no inertia from this linear solver)
            return (_stability.dense_lowest(K) if K.shape[0] <= _stability.DENSE_MAX_DOF
                    else _stability.sparse_lowest(K))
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
        return (float(hinge_energy(x, m.hinges, self.theta_sf(lam), m.K_B).sum()),
                float(bar_energy(x, m.bars, m.L0, m.K_A).sum()))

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
        Eb, Es, x1, dx, r, data, bar_force = self.fused.trial_assemble(x, d, alpha, self.theta_sf(lam), stiffness,
                                                                       self.mixed)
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
        from .model.elements import dihedral_gradient_hessian

        m = self.mesh
        h = m.hinges[self.active]
        _, g, _ = dihedral_gradient_hessian(x, h, hessian=False)
        f = self.load_coef[self.active][:, None] * g
        full = np.zeros(self.asm.n_dof)
        full += np.bincount(self.asm.dofs[1][self.active].reshape(-1), weights=f.reshape(-1), minlength=self.asm.n_dof)
        return full[self.asm.free]


def _dot(a: np.ndarray, b: np.ndarray) -> float:
    """a · b of two (n,) float arrays without BLAS: OpenBLAS runs a dot product of more than 10,000 entries
    (a 41 x 41 sheet's residual) on all cores, and its threads then spin on the core the factorization's
    second thread needs (a 41 x 41 `final` solve took 1.69 s with BLAS dots, 1.31 s with OpenBLAS held to one
    thread; with these dots the default is as fast as the latter)."""
    return float(np.einsum("i,i->", a, b))


def _norm(a: np.ndarray) -> float:
    """‖a‖₂ of an (n,) float array, without BLAS (see :func:`_dot`)."""
    return math.sqrt(np.einsum("i,i->", a, a))  # (math's correctly rounded root of a scalar: np.sqrt's bits)


#: Newton's reason for giving up where the mixed tangent is indefinite and the increment is to be cut at once
INDEFINITE = "tangent not positive definite"

# With the C kernels (and ``SelfMorphing.fused_trial``), the line search's full-step trial also assembles the next
# iterate's residual and tangent (:meth:`SelfMorphing.trial_residual`): the full step is accepted in ~93 % of Newton
# iterations (GA patterns), and then the energy there comes with the assembly instead of costing a pass of its own;
# so does the energy of a call's first iterate. The assembly's energies are the energy kernel's to roundoff;
# ``fused_trial = False`` gives separate energy and assembly passes (the oracle of tests/test_solver.py).


def newton(model: "SelfMorphing", x: np.ndarray, lam: float, tol_abs: float, max_iter: int, history: list,
           energies: list | None = None, cut_if_indefinite: bool = False, descend: float = 0.0):
    """Newton–Raphson with an energy (Armijo) line search at fixed λ.

    Where the tangent is indefinite the step is shifted (Levenberg–Marquardt) until it descends, so Π
    never increases across accepted steps. Where the mixed tangent is not positive definite (and
    ``model.plain_if_indefinite``), the plain tangent takes over for the rest of the call, or, with
    ``cut_if_indefinite``, the call gives up at once (reason :data:`INDEFINITE`).

    Returns (x, converged, iterations, reason); ``model.factor`` then holds the last factorization.
    ``history`` gets the residual norm of every iterate, ``energies`` (if given) Π of every iterate.
    """
    E0 = None
    fuse = model.fused_trial and model.fused is not None
    ahead = None  # (r, K) of x, assembled by the full-step trial that led to it
    for it in range(max_iter + 1):
        if model.should_stop is not None and model.should_stop():
            raise SolveCancelled(f"solve cancelled at λ = {lam:.4g}", {"lambda": lam, "reason": "cancelled"})
        last = it == max_iter  # no step follows: its tangent is needed only if this iterate has converged
        E_here = None
        if ahead is not None:
            (r, K), ahead = ahead, None
        elif fuse and E0 is None:
            # (the first iterate: Π there, which the line search needs, comes with the assembly)
            r, K, E_here = model.residual_energy(x, lam, stiffness=not last)
        else:
            r, K = model.residual(x, lam, stiffness=not last)
        if not last:
            model.last_tangent = (x, lam, K)
        res = _norm(r)
        history.append(res)
        if not math.isfinite(res):  # (a Python float: math's test is a tenth of numpy's)
            return x, False, it, "non-finite residual"
        if res <= tol_abs:
            if last:  # the predictor takes the tangent at this equilibrium
                _, K = model.residual(x, lam)
                model.last_tangent = (x, lam, K)
            return x, True, it, "converged"
        if last:
            return x, False, it, "too many iterations"
        d = model.solve(K, r)
        if d is None:
            return x, False, it, "singular tangent stiffness"
        if model.mixed and model.plain_if_indefinite and model.factor.positive_definite is False and not descend:
            if cut_if_indefinite:
                return x, False, it, INDEFINITE
            # the mixed tangent converges from far away, also across a sharp turn of the path to another
            # branch, and its iterates then cross a region where Π is not convex: there the plain tangent
            # takes over for the rest of this increment (its failure to converge is what cuts the step)
            model.mixed = False
            model.plain_increments += 1
            r, K = model.residual(x, lam)
            model.last_tangent = (x, lam, K)
            d = model.solve(K, r)
            if d is None:
                return x, False, it, "singular tangent stiffness"
        if descend and model.factor.positive_definite is False:
            # a descent to a minimum (a branch switch): where the tangent is not positive definite, shift it until it
            # is (Levenberg-Marquardt), so that the step also moves away along directions of negative curvature
            shift = descend
            while d is not None and model.factor.positive_definite is False and shift < 1e2 * float(K.data.max()):
                d = model.solve(K, r, shift=shift)
                shift *= 4.0
            if d is None:
                return x, False, it, "singular tangent stiffness"
        slope = _dot(d, r)
        if not (math.isfinite(slope) and slope < 0.0):
            # the tangent is indefinite here: shift it until the step descends
            kmax = float(K.data.max())
            shift = 1e-8 * kmax
            while not (np.isfinite(slope) and slope < 0.0):
                shift *= 10.0
                if shift > 1e2 * kmax:
                    return x, False, it, "no descent direction (tangent stiffness indefinite)"
                d = model.solve(K, r, shift=shift)
                slope = _dot(d, r) if d is not None else np.nan
        if E0 is None:
            E0 = model.total_energy(x, lam) if E_here is None else E_here
            if energies is not None:
                energies.append(E0)
        for direction in ("newton", "gradient"):
            if direction == "gradient":
                # the Newton step does not descend in practice (far from the quadratic regime, e.g. in a
                # snap): fall back to steepest descent, scaled to the Newton step's length
                d = -r * (_norm(d) / max(res, 1e-300))
                slope = _dot(d, r)
            alpha = 1.0
            for _ in range(30):
                if fuse and direction == "newton" and alpha == 1.0:
                    # (the next iterate's residual, and its tangent unless it is the last allowed one, come with it)
                    E1, x1, dx, nxt = model.trial_residual(x, d, alpha, lam, stiffness=it + 1 < max_iter)
                else:
                    # (one compiled call: building x + dx in numpy cost five array operations per trial)
                    E1, x1, dx = model.trial_energy(x, d, alpha, lam)
                    nxt = None
                # Armijo; the small allowance is floating-point roundoff of Π near convergence
                if E1 <= E0 + 1e-4 * alpha * slope + 1e-13 * abs(E0):
                    break
                alpha *= 0.5
            else:
                continue
            break
        else:
            return x, False, it, "line search failed"
        if nxt is None:
            model.step_taken(x, dx)
        else:  # the full step: step_taken's bar forces and the next residual were computed with its energy
            model.bar_force = nxt[2]
            ahead = nxt[:2]
        x = x1
        E0 = E1
        if energies is not None:
            energies.append(E1)
    return x, False, max_iter, "too many iterations"


def _increment_tol(options: SolverOptions, n_free: int) -> float:
    """Relative residual of intermediate increments: ``tol_increment``, tightened above ``increment_dof``."""
    return options.tol_increment * min(1.0, float(np.sqrt(options.increment_dof / n_free)))


def _push(model: SelfMorphing, x: np.ndarray, d: np.ndarray, lam: float, E0: float, a: float) -> np.ndarray:
    """``x`` moved along the free-DOF direction ``d`` (n_free,) to the lowest energy found on that line: steps of
    0.01 a doubled while Π falls (at most 2 a); 0.01 a where Π does not fall at once."""
    t, t_best, E_best = 0.01 * a, 0.01 * a, E0
    while t <= 2.0 * a:
        E_t = model.trial_energy(x, d, t, lam)[0]
        if not E_t < E_best:
            break
        t_best, E_best = t, E_t
        t *= 2.0
    return model.free_step(x, d, t_best)[0]


def self_morph(model: SelfMorphing, options: SolverOptions, start: tuple | None = None) -> tuple[np.ndarray, dict]:
    """Follow the equilibrium path λ: 0 → 1 from the trivial shape; return the rest positions and stats.

    ``start`` = (x (n_nodes, 3), λ) starts the path there instead: Π is first minimised from ``x`` at that λ (a
    state pushed off an unstable equilibrium, or an equilibrium itself), then the ramp goes on to λ = 1
    (:func:`alternatives` follows the branches a switch left this way)."""
    t0 = time.perf_counter()
    mesh = model.mesh
    x = mesh.X0.copy()
    stats = {"increments": 0, "rejected": 0, "iterations": 0, "lambda": [0.0], "residual_history": [],
             "reasons": [], "snaps": [], "energy_history": [], "attempts": [], "indefinite_cuts": 0}
    r_ref, _ = model.residual(x, 1.0, stiffness=False)
    f_ref = _norm(r_ref)
    stats["reference_force"] = f_ref
    if f_ref == 0.0:  # nothing to morph: no snag, no fold (the trivial shape is unstressed: stable)
        stats.update(time=time.perf_counter() - t0, relative_residual=0.0, stable=True, switches=[], bisections=0)
        return x, stats
    a = float(np.max(mesh.L0))  # the pitch: the longest bar is a cell edge
    model.mixed = options.mixed
    model.plain_if_indefinite = options.plain_if_indefinite
    stats["mixed_dropped_at"] = None
    stats["mixed_off"] = None  # why the mixed tangent was not used at all, if it was asked for
    lam, step = 0.0, options.initial_step
    fails, tried_early = 0, False  # failed increments at the current λ; early snap tried there
    hard = 0.0  # the highest λ an increment has failed to reach
    bracket = np.inf  # the lowest λ above the current one that an increment has failed to reach
    final_jumped = False  # the last increment (to λ = 1) has failed by a jump since the last snap
    slope = None  # (x, dx/dλ on the free DOFs) at the last equilibrium

    # bigger weaves are floppier (softer bending modes), so the same residual leaves a bigger shape error
    # on the path, and a sloppy path ends in spurious limit points; tighten intermediate increments there
    tol_inc = _increment_tol(options, model.asm.n_free)

    def attempt(x_from, target, max_iter, cut=False, tol=None, descend=0.0):
        tol = (tol if tol is not None else options.tol if target >= 1.0 else tol_inc) * f_ref
        hist: list = []
        energies: list = []
        mixed = model.mixed
        try:
            out = newton(model, x_from, target, tol, max_iter, hist, energies, cut_if_indefinite=cut, descend=descend)
        finally:
            model.mixed = mixed  # (newton may have switched to the plain tangent for this increment only)
        stats["energy_history"].append((target, energies))
        stats["iterations"] += out[2]
        stats["residual_history"].extend(h / f_ref for h in hist)
        return out, hist

    def equilibrium_tangent(x_eq, lam_eq):
        """Factor the plain tangent at the equilibrium ``x_eq`` and return (dx/dλ there or None, K): the next
        predictor's slope, and the factorization whose inertia tells whether ``x_eq`` is stable."""
        nonlocal options, tol_inc
        model.step_taken(x_eq, None)  # (no predicted bar forces: the plain tangent)
        _, K = model.residual(x_eq, lam_eq)
        model.last_tangent = (x_eq, lam_eq, K)
        v = model.apply_inverse(K, model.load_derivative(x_eq))
        if model.mixed and options.plain_if_indefinite and model.factor is not None \
                and model.factor.ok and model.factor.positive_definite is None:
            # this linear solver (SuperLU) does not say where K is indefinite, so the mixed
            # tangent could not hand over to the plain one there: the plain tangent throughout, with the
            # step control validated for it (PLAIN_STEPS)
            model.mixed = False
            options = replace(options, mixed=False, **PLAIN_STEPS)
            tol_inc = _increment_tol(options, model.asm.n_free)  # (PLAIN_STEPS has its own)
            stats["mixed_dropped_at"] = lam_eq
            stats["mixed_off"] = f"the {model.factor.used} factorization does not report definiteness"
        return v, K

    def settle(x_eq, lam_eq, came_from):
        """A newly reached equilibrium ``x_eq`` at ``lam_eq``: factor its tangent (the next predictor's) and, where
        it is not stable, locate the loss of stability between ``came_from`` (the stable equilibrium the increment
        started from, (x, λ, slope); None after a snap) and it, and switch to a stable branch there.
        Returns (x, λ) to go on from; sets ``slope``."""
        nonlocal slope
        v, K = equilibrium_tangent(x_eq, lam_eq)
        slope = (x_eq, v)
        if not options.stable and lam_eq < 1.0:
            return x_eq, lam_eq  # (without branch switching only the end point's stability is reported)
        bad = model.instability(K)
        checked[:] = [x_eq, bad]
        if not bad or not options.stable:
            return x_eq, lam_eq
        if came_from is not None:
            x_lo, lam_lo, v_lo = came_from
            while lam_eq - lam_lo > options.bisect_tol:
                lam_m = 0.5 * (lam_lo + lam_eq)
                if v_lo is not None:
                    x_p, pred = model.free_step(x_lo, v_lo, -(lam_m - lam_lo))
                else:
                    x_p, pred = x_lo.copy(), np.zeros_like(x_lo)
                model.step_taken(x_lo, pred)
                (x_m, ok_m, _, _), _ = attempt(x_p, lam_m, options.max_iter)
                if ok_m:
                    size = float(np.max(np.abs(pred)))
                    ok_m = _kernels.max_abs_diff(x_m, x_p) <= options.jump_ratio * size + options.jump_abs * a
                if not ok_m:
                    break
                v_m, K_m = equilibrium_tangent(x_m, lam_m)
                bad_m = model.instability(K_m)
                if not bad_m:
                    x_lo, lam_lo, v_lo = x_m, lam_m, v_m
                else:
                    x_eq, lam_eq, v, K, bad = x_m, lam_m, v_m, K_m, bad_m
            stats["bisections"] += 1
        while len(stats["switches"]) < options.max_switches:
            x_eq, v, K, bad = switch_branch(x_eq, lam_eq, K)
            slope = (x_eq, v)
            if not bad:
                return x_eq, lam_eq
        raise SolverError(
            f"self-morphing found no stable equilibrium at λ = {lam_eq:.4g}: {len(stats['switches'])} branch "
            f"switches, the lowest tangent eigenvalue is still {model.lowest_mode(K)[0]:.3g} (negative)",
            {**stats, "lambda_reached": lam_eq, "reason": "unstable", "last_equilibrium": x_eq.copy(),
             "last_iterate": x_eq.copy()})

    def switch_branch(x_eq, lam_eq, K):
        """Leave the unstable equilibrium ``x_eq`` (plain tangent ``K``): push it along the eigenvector of its lowest
        eigenvalue, each way, to the energy's minimum along that line, minimise Π from there at the same λ and keep
        the lower stable state. Returns (x, slope there, K there, whether it is still unstable)."""
        mu, phi = model.lowest_mode(K)
        E_sym = model.total_energy(x_eq, lam_eq)
        d = phi / float(np.abs(phi).max())  # (the largest DOF of the push moves by 1 mm per unit)
        load = model.load_derivative(x_eq)
        nl = _norm(load)
        landed = []
        failed = x_eq  # (the last iterate of a descent that did not converge, for the diagnosis)
        for sign in (1.0, -1.0):
            if landed and landed[0] is not None and not landed[0][1] and landed[0][0] < E_sym:
                break  # (the + sign's landing is stable and lower: the - sign's is computed on demand, alternatives())
            x_s = _push(model, x_eq, sign * d, lam_eq, E_sym, a)
            model.step_taken(x_s, None)
            # (converged to the final tolerance: near a saddle the residual is small before the state has left it)
            (x_d, ok_d, _, _), _ = attempt(x_s, lam_eq, options.snap_iter, tol=options.tol, descend=-2.0 * mu)
            if not ok_d:
                landed.append(None)
                failed = x_d
                continue
            E_d = model.total_energy(x_d, lam_eq)
            v_d, K_d = equilibrium_tangent(x_d, lam_eq)
            landed.append((E_d, model.instability(K_d), x_d, v_d, K_d))
        tie = 1e-11 * abs(E_sym)  # (mirror images agree to roundoff)
        ok = [(i, r) for i, r in enumerate(landed) if r is not None and r[0] < E_sym - tie]
        if ok:  # stable states first, then the lower energy; mirror images (equal energies) go to the + sign
            ok = [ir for ir in ok if not ir[1][1]] or ok
            E_min = min(r[0] for _, r in ok)
            i, best = next(ir for ir in ok if ir[1][0] <= E_min + tie)
        else:
            raise SolverError(
                f"self-morphing could not leave the unstable equilibrium at λ = {lam_eq:.4g} (lowest tangent "
                f"eigenvalue {mu:.3g}): minimising Π from it along ± its eigenvector found no lower state",
                {**stats, "lambda_reached": lam_eq, "reason": "unstable", "last_equilibrium": x_eq.copy(),
                 "last_iterate": failed.copy(), "lowest_eigenvalue": mu})
        other = landed[1 - i] if len(landed) > 1 else None
        stats["switches"].append({
            "lambda": lam_eq, "eigenvalue": mu, "energy_before": E_sym, "energy_after": best[0],
            "sign": 1 if i == 0 else -1,
            "kind": "bifurcation" if nl == 0.0 or abs(_dot(phi, load)) <= 1e-3 * nl else "limit point",
            "other_energy": None if other is None else other[0],
            "other_stable": None if other is None else not other[1]})
        model.branch_states.append({"lambda": lam_eq, "unstable": x_eq.copy(), "energy_unstable": E_sym,
                                    "direction": (1.0 if i == 0 else -1.0) * d, "eigenvalue": mu,
                                    "other": None if other is None else other[2].copy(),
                                    "energy_other": None if other is None else other[0],
                                    "other_stable": None if other is None else not other[1]})
        checked[:] = [best[2], best[1]]
        return best[2], best[3], best[4], best[1]

    stats["switches"] = []
    stats["bisections"] = 0
    checked = [None, None]  # [the last equilibrium whose stability was checked, None or its (μ, φ)]
    model.branch_states = []
    came_from = None  # (x, λ, slope) of the current equilibrium when it is stable and reached by an increment
    if start is not None:
        x_start, lam = np.array(start[0], dtype=np.float64), float(start[1])
        model.step_taken(x_start, None)
        shift = -_stability.negative_threshold(model.residual(x_start, lam)[1])
        (x, ok, _, reason), _ = attempt(x_start, lam, options.snap_iter, tol=options.tol, descend=shift)
        if not ok:
            raise SolverError(f"self-morphing from the given state at λ = {lam:.4g} did not converge: {reason}",
                              {**stats, "lambda_reached": lam, "reason": reason, "last_iterate": x.copy()})
        x, lam = settle(x, lam, None)
        came_from = (x, lam, slope[1])
        stats["lambda"] = [lam]

    while lam < 1.0:
        target = min(1.0, lam + step)
        if options.hold and lam < hard < target < 1.0:
            target = hard
        if options.final_hold and final_jumped and target >= 1.0 and 1.0 - lam > max(options.snap_window, options.snap_step):
            # the last increment jumped: a fold lies between λ and 1; approach λ = 1 in halves rather than
            # retrying it after every easy increment
            target = lam + 0.5 * (1.0 - lam)
        # tangent predictor dx/dλ = −K⁻¹ ∂r/∂λ at the last equilibrium; the tangent must be taken there
        # (not at Newton's last iterate): soft modes make it change quickly. A retry from the same
        # equilibrium reuses it.
        if slope is None or slope[0] is not x:  # (the trivial shape; settle() factors every later equilibrium)
            slope = (x, equilibrium_tangent(x, lam)[0])
            came_from = (x, lam, slope[1])
        v = slope[1]
        if v is not None:  # (apply_inverse returns None for a non-finite solution)
            x_pred, pred = model.free_step(x, v, -(target - lam))
        else:
            pred = np.zeros_like(x)
            x_pred = x + pred
        model.step_taken(x, pred)
        final = target >= 1.0
        (x_new, ok, its, reason), hist = attempt(x_pred, target, options.final_iter if final else options.max_iter,
                                                 cut=not final and stats["indefinite_cuts"] < options.indefinite_cuts)
        if ok:
            corr = _kernels.max_abs_diff(x_new, x_pred, model.backend)  # (one C pass instead of three array operations)
            size = float(np.max(np.abs(pred)))  # (once per increment)
            if corr > options.jump_ratio * size + options.jump_abs * a:
                ok, reason = False, f"jump: corrector {corr:.3g} mm vs predictor {size:.3g} mm"
        stats["attempts"].append((lam, target, ok))  # (from λ, to λ, accepted) of every increment tried
        if ok:
            n_switches = len(stats["switches"])
            x, lam = settle(x_new, target, came_from)
            came_from = (x, lam, slope[1])
            fails, tried_early = 0, False
            if lam >= bracket:
                bracket = np.inf
            stats["increments"] += 1
            stats["lambda"].append(lam)
            if lam >= 1.0:  # what refine() needs to continue this increment to a tighter tolerance
                stats["last_increment"] = {"iterations": its, "snap": False,
                                           "jump_margin": options.jump_ratio * size + options.jump_abs * a - corr}
                if len(stats["switches"]) > n_switches:  # (it ended in a branch switch: a descent, like a snap)
                    stats["last_increment"] = {"iterations": 0, "snap": True, "jump_margin": np.inf}
            if its <= 3:
                step = min(options.max_step, step * options.grow)
            continue
        stats["rejected"] += 1
        if reason == INDEFINITE:
            stats["indefinite_cuts"] += 1
        stats["reasons"].append(f"λ={target:.4g}: {reason}")
        hard = max(hard, target)
        bracket = min(bracket, target)
        if final and reason.startswith("jump"):
            final_jumped = True
        step = 0.5 * (target - lam)  # (not step *= 0.5: a step beyond λ = 1 would retry the same target)
        if model.mixed and step < options.mixed_until:
            # a limit point is near: the plain tangent lands snaps where the fine-ramp reference does
            # (with the mixed one a 4 x 4-sector saddle with three snags lands its snap on another equilibrium)
            model.mixed = False
            stats["mixed_dropped_at"] = lam
        fails += 1
        # after a few failed cuts at one λ, try the small snap increment at once instead of halving on
        # down to min_step: near a limit point every cut fails the same way (the same far landing)
        early = options.snap_after > 0 and fails >= options.snap_after and not tried_early
        if options.snap_window > 0 and bracket - lam <= options.snap_window and not tried_early:
            # a fold is bracketed within snap_window: halving on towards it only costs failed increments
            # before the same snap
            early = True
            if model.mixed:  # (snaps below min_step always have the plain tangent: it lands them where the reference does)
                model.mixed = False
                stats["mixed_dropped_at"] = lam
        if step >= options.min_step and not early:
            continue
        if len(stats["snaps"]) < options.max_snaps:
            # a limit point: no equilibrium continues the path, however small the increment; the weave
            # snaps, and a damped descent of Π from the last equilibrium finds where it lands (where the path
            # does go on, the same small descent simply lands on it)
            target = min(1.0, lam + options.snap_step)
            model.step_taken(x, None)
            (x_new, ok, its, reason), hist = attempt(x, target, options.snap_iter)
            if ok:
                moved = _kernels.max_abs_diff(x_new, x, model.backend)
                snapped = moved > options.jump_abs * a
                if snapped:
                    stats["snaps"].append(lam)
                x, lam = settle(x_new, target, None)
                came_from = (x, lam, slope[1])
                step = max(options.snap_step, options.min_step)
                if snapped:
                    step = max(step, options.post_snap_step)
                    final_jumped = False
                if lam >= bracket:
                    bracket = np.inf
                if lam >= 1.0:
                    stats["last_increment"] = {"iterations": its, "snap": True, "jump_margin": np.inf}
                fails, tried_early = 0, False
                stats["increments"] += 1
                stats["lambda"].append(lam)
                continue
            if early:
                tried_early = True
                if step >= options.min_step:
                    continue
        stats["time"] = time.perf_counter() - t0
        stats["factorizations"] = model.n_factorizations
        raise SolverError(
            f"self-morphing failed at λ = {lam:.4g}: {reason} (increment cut below {options.min_step:g}); "
            f"{stats['increments']} increments, {stats['iterations']} Newton iterations, "
            f"last relative residual {hist[-1] / f_ref if hist else float('nan'):.3g}",
            {**stats, "lambda_reached": lam, "reason": reason, "last_equilibrium": x.copy(),
             "last_iterate": x_new.copy()},
        )
    r, _ = model.residual(x, 1.0, stiffness=False)
    rel = _norm(r) / f_ref
    if not (np.all(np.isfinite(x)) and rel <= options.tol):
        raise SolverError(f"self-morphing ended unconverged (relative residual {rel:.3g})",
                          {**stats, "reason": "unconverged", "relative_residual": rel, "last_iterate": x.copy()})
    if checked[0] is not x:  # (a weave with nothing to morph ends where it started, unchecked)
        checked[:] = [x, model.instability(equilibrium_tangent(x, 1.0)[1])]
    stats["relative_residual"] = rel
    stats["stable"] = not checked[1]
    stats["factorizations"] = model.n_factorizations
    stats["plain_increments"] = model.plain_increments
    stats["options"] = options  # as used (a solve that fell back to the plain tangent has PLAIN_STEPS in it)
    stats["time"] = time.perf_counter() - t0
    return x, stats


_PREPARED: "OrderedDict[tuple, tuple]" = OrderedDict()
_PREPARED_LOCK = threading.Lock()
_PREPARED_SIZE = 16


def _block_pattern(asm: Assembler) -> BlockPattern:
    """Node-block symbolic factorization of the tangent assembled by ``asm``."""
    return BlockPattern(asm.free_of, asm.indptr, asm.indices)


def _backend_arg(backend: str, kernels: str | None) -> str:
    """The ``backend=`` argument, or its old name ``kernels=`` where given: "numba" is taken as "c" (the compiled
    kernels are the C extension's now) with a DeprecationWarning."""
    if kernels is None:
        return backend
    if backend != "auto" and backend != kernels:
        raise ValueError(f"backend={backend!r} and its old name kernels={kernels!r} disagree; give backend= only")
    if kernels == "numba":
        import warnings

        warnings.warn("kernels='numba' is backend='c' now (the compiled kernels are solver/_ckernels.c's)",
                      DeprecationWarning, stacklevel=3)
        return "c"
    if kernels not in _backend.CHOICES:
        raise ValueError(f"kernels (now backend=) must be one of {_backend.CHOICES}, got {kernels!r}")
    return kernels


def _prepare(weave: Weave, theta: np.ndarray, material: Material, support: int | None, backend: str = "auto"):
    """Trivial shape, mesh, support and assembly maps of one snagged weave, cached (see :func:`_prepare_all`)."""
    return _prepare_all(weave, theta, material, support, backend)[:5]


def _prepare_all(weave: Weave, theta: np.ndarray, material: Material, support: int | None, backend: str = "auto"):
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


#: A triangle whose area falls below this fraction of its trivial-shape area counts as crushed.
CRUSHED_AREA = 1e-3

#: Bar strains above this leave the small strains the bar & hinge model is calibrated for (the paper's
#: Mylar weaves: 1.6-4 %; ribbons of thickness t ≳ 0.05 a: 6-37 %): ``stats["max_bar_strain"]``.
LARGE_STRAIN = 0.10


def bar_strains(mesh: BarHingeMesh, x: np.ndarray) -> np.ndarray:
    """(n_bars,) float: engineering strain L / L0 − 1 of every bar at positions ``x`` (n_nodes, 3)."""
    return bar_lengths(x, mesh.bars) / mesh.L0 - 1.0


def _max_bar_strain(mesh: BarHingeMesh, x: np.ndarray) -> float:
    """Largest |bar strain| at ``x`` (``stats["max_bar_strain"]``)."""
    return float(np.abs(bar_strains(mesh, x)).max()) if len(mesh.bars) else 0.0


def triangle_area_ratios(mesh: BarHingeMesh, x: np.ndarray) -> np.ndarray:
    """(T,) float: area of every mesh triangle at ``x`` (n_nodes, 3) over its trivial-shape area."""
    def area(X):
        t = mesh.triangles
        return 0.5 * np.linalg.norm(np.cross(X[t[:, 1]] - X[t[:, 0]], X[t[:, 2]] - X[t[:, 0]]), axis=1)
    return area(x) / area(mesh.X0)


def crushed_square(mesh: BarHingeMesh, trivial: TrivialShape, weave: Weave, x: np.ndarray) -> dict | None:
    """The most crushed square of the shape ``x`` (n_nodes, 3), or None when no triangle is crushed.

    Returns a dict: ``triangle``, ``square`` (index into ``trivial.quads``), ``kind`` ("substrate", "top",
    "wall"), ``cell`` (the weave cell; for a wall the snag cell it stands on), ``label`` (the cell as a
    user addresses it), ``block`` (-1 for substrate) and ``area_ratio``.
    """
    if not np.all(np.isfinite(x)):
        return None
    ratio = triangle_area_ratios(mesh, x)
    tri = int(np.argmin(ratio))
    if not ratio[tri] < CRUSHED_AREA:
        return None
    q = tri // 4  # square q gives triangles 4q .. 4q + 3 (mesh.bar_hinge_mesh)
    cell = int(trivial.quad_cell[q])
    if weave.grid_shape is not None:
        r, c = divmod(cell, weave.grid_shape[1])
        label = f"cell {cell} (row {r}, column {c})"
    else:
        label = f"cell {cell}"
    return {"triangle": tri, "square": q, "kind": KIND_NAMES[int(trivial.quad_kind[q])], "cell": cell,
            "label": label, "block": int(trivial.quad_block[q]), "area_ratio": float(ratio[tri])}


def _crush_message(exc: SolverError, mesh: BarHingeMesh, trivial: TrivialShape, weave: Weave,
                   material: Material) -> SolverError:
    """``exc`` with the diagnosis added when the failed Newton iterate crushed a square (thick ribbons)."""
    d = exc.diagnostics
    crushed = crushed_square(mesh, trivial, weave, d["last_iterate"]) if "last_iterate" in d else None
    if crushed is None:
        return exc
    strain = _max_bar_strain(mesh, d["last_equilibrium"]) if "last_equilibrium" in d else np.nan
    where = (f"a {crushed['kind']} square of snag block {crushed['block']} on {crushed['label']}"
             if crushed["block"] >= 0 else f"the substrate square of {crushed['label']}")
    msg = (f"{exc} -- the weave crushes: the last Newton iterate squeezes a triangle of {where} to "
           f"{crushed['area_ratio']:.1e} of its area, and at the last equilibrium bars were already stretched "
           f"or compressed by up to {100 * strain:.0f} % (about 2-4 % in the paper's Mylar weaves). The ribbons "
           f"are too thick for their pitch (t / a = {material.t / material.a:.3g}): their bending stiffness "
           f"outweighs their stretching, and the bar & hinge model, made for thin ribbons at small strains, "
           f"finds no equilibrium past this point. Thinner ribbons or a larger pitch (w + d) bring the weave "
           f"back into its range (docs/solver.md, 'Ribbons too thick for their pitch').")
    return type(exc)(msg, {**d, "crushed": crushed, "max_bar_strain": float(strain)})


def _resolve_options(preset: str | SolverOptions, overrides: dict) -> SolverOptions:
    """The SolverOptions of a preset name or object with keyword overrides (validated)."""
    if isinstance(preset, SolverOptions):
        options = preset
    else:
        if preset not in PRESETS:
            raise ValueError(f"unknown solver preset {preset!r}; choose from {sorted(PRESETS)}")
        options = PRESETS[preset]
    if overrides:
        bad = set(overrides) - set(SolverOptions.__dataclass_fields__)
        if bad:
            raise ValueError(f"unknown solver option(s): {sorted(bad)}")
        options = replace(options, **overrides)
    return options


def solve(
    pattern,
    weave: Weave | None = None,
    material: Material | None = None,
    preset: str | SolverOptions = "final",
    *,
    support: int | None = None,
    backend: str = "auto",
    kernels: str | None = None,
    should_stop=None,
    **overrides,
) -> RestShape:
    """Rest shape of a snagged weave.

    Parameters
    ----------
    pattern : (M, N) array-like of 0/1 or bool (sheet), or (P,) for any weave
    weave : Weave, optional
        Defaults to a flat sheet of the pattern's shape.
    material : Material, optional
        Defaults to the paper's Mylar.
    preset : "final", "preview", "reference" or a SolverOptions
    support : int, optional
        Square (index into the trivial shape's quads) carrying the 3-2-1 support.
    backend : "auto", "c" or "numpy"
        Who computes (:mod:`solver.backend`): ``"c"``, the C extension (bar & hinge kernels fused with assembly,
        node-block LDLᵀ; the default where it was built), or ``"numpy"``, the batched numpy kernels of
        :mod:`solver.model.elements` with QDLDL (same rest shape to roundoff).
    kernels : str, optional
        The old name of ``backend``; ``"numba"`` means ``"c"`` (with a DeprecationWarning).
    should_stop : callable () -> bool, optional
        Polled once per Newton iteration; when it returns True the solve ends with :class:`SolveCancelled`
        (a live editor abandons a superseded solve this way instead of waiting for it).
    **overrides
        Any :class:`SolverOptions` field, e.g. ``tol=1e-10``.

    Raises
    ------
    ValueError
        Bad pattern, weave or material.
    SolverError
        The solver could not converge; ``.diagnostics`` tells why.
    SolveCancelled
        ``should_stop()`` returned True.
    """
    t0 = time.perf_counter()
    material = Material() if material is None else material
    if not isinstance(material, Material):
        raise ValueError(f"material must be a solver.Material, got {type(material).__name__}")
    if weave is None:
        arr = np.asarray(pattern)
        if arr.ndim != 2:
            raise ValueError(f"a pattern for a sheet must be 2D (M, N), got shape {arr.shape}; pass weave= for other weaves")
        if arr.size == 0:
            raise ValueError("snag pattern is empty")
        weave = sheet(*arr.shape)
    options = _resolve_options(preset, overrides)
    theta = weave.pattern_to_theta(pattern)
    backend = _backend.resolve(_backend_arg(backend, kernels))
    trivial, mesh, fixed, quad, asm, blocks = _prepare_all(weave, theta, material, support, backend)
    model = SelfMorphing(mesh, fixed, asm, backend=backend, nodes=blocks)
    model.should_stop = should_stop
    t_setup = time.perf_counter() - t0
    try:
        x, stats = self_morph(model, options)
    except SolveCancelled:
        raise
    except SolverError as exc:
        diagnosed = _crush_message(exc, mesh, trivial, weave, material)
        if diagnosed is exc:
            raise
        raise diagnosed from exc
    Eb, Es = model.energy(x, 1.0)
    stats.update(setup_time=t_setup, total_time=time.perf_counter() - t0, support_quad=quad, support=support,
                 backend=backend, n_dof=model.asm.n_free, preset=preset if isinstance(preset, str) else "custom",
                 max_bar_strain=_max_bar_strain(mesh, x))
    return RestShape(weave=weave, material=material, theta=theta, trivial=trivial, mesh=mesh, nodes=x,
                     energy=Eb + Es, energies={"bending": Eb, "stretching": Es}, stats=stats,
                     branch_states=model.branch_states)


def refine(shape: RestShape, preset: str | SolverOptions = "final", *, should_stop=None, **overrides) -> RestShape:
    """The rest shape of ``shape``'s design at a stricter preset, continuing ``shape``'s last Newton iteration.

    ``preview`` and ``final`` follow the same path and differ only in the residual they stop at and in the
    iterations the last increment may take, so a ``final`` solve of a design already solved at ``preview``
    repeats the preview's computation up to its last iterate and then iterates on at λ = 1. This carries
    that last iterate on instead: a few Newton iterations rather than the whole path (the app's settled
    solve after a preview). It does so only where it is that computation: ``shape``'s options equal the
    target's except for ``tol`` (no looser) and ``final_iter``; the last increment stays within the target's
    iteration budget; the extra iterations move no node by as much as the margin the last increment had to
    the jump check. Otherwise, or if the continuation does not converge, it solves the design afresh with
    the target options (``solve``). The result matches a fresh ``final`` solve to its tolerance, not bit for
    bit: the continuation starts from the tangent at the preview's shape (tests/test_solver.py).

    Parameters
    ----------
    shape : RestShape
        A rest shape from :func:`solve` (any preset).
    preset, should_stop, **overrides
        As for :func:`solve`.

    Returns
    -------
    RestShape
        Its ``stats`` are those of ``shape`` carried on (iterations, factorizations, residual and energy
        histories extended) with ``refined_from`` (``shape``'s preset) and ``refine_time`` added, or a fresh
        solve's.
    """
    t0 = time.perf_counter()
    options = _resolve_options(preset, overrides)
    st = shape.stats
    name = preset if isinstance(preset, str) else "custom"

    def fresh() -> RestShape:
        return solve(shape.theta, weave=shape.weave, material=shape.material, preset=options,
                     support=st.get("support"), backend=st.get("backend", "auto"), should_stop=should_stop)

    src, last = st.get("options"), st.get("last_increment")
    if not isinstance(src, SolverOptions) or last is None or "reference_force" not in st:
        return fresh()
    target = options
    if st.get("mixed_off") is not None:  # the same linear solver would drop the mixed tangent again
        target = replace(options, mixed=False, **PLAIN_STEPS)
    if replace(src, tol=target.tol, final_iter=target.final_iter) != target or target.tol > src.tol:
        return fresh()
    budget = (target.snap_iter if last["snap"] else target.final_iter) - last["iterations"]
    if budget < 0:
        return fresh()
    trivial, mesh, fixed, quad, asm, blocks = _prepare_all(shape.weave, shape.theta, shape.material,
                                                           st.get("support"), st.get("backend", "auto"))
    model = SelfMorphing(mesh, fixed, asm, backend=st.get("backend", "auto"), nodes=blocks)
    model.should_stop = should_stop
    model.mixed = src.mixed and st.get("mixed_dropped_at") is None
    model.plain_if_indefinite = src.plain_if_indefinite
    f_ref = float(st["reference_force"])
    x0 = np.array(shape.nodes, dtype=np.float64)
    hist: list = []
    energies: list = []
    x, converged, its, _ = newton(model, x0, 1.0, target.tol * f_ref, budget, hist, energies)
    moved = float(np.max(np.abs(x - x0))) if len(x0) else 0.0
    if not (converged and np.all(np.isfinite(x)) and moved < last["jump_margin"]):
        return fresh()
    # the same rule as solve(): a rest shape is stable (its plain tangent positive definite)
    model.step_taken(x, None)
    _, K = model.residual(x, 1.0)
    model.apply_inverse(K, np.zeros(K.shape[0]))
    unstable = model.instability(K)
    if unstable and target.stable:
        return fresh()
    stats = dict(st)
    stats.update(
        iterations=st["iterations"] + its,
        factorizations=st.get("factorizations", 0) + model.n_factorizations,
        residual_history=list(st["residual_history"]) + [h / f_ref for h in hist],
        energy_history=list(st["energy_history"]) + [(1.0, energies)],
        relative_residual=hist[-1] / f_ref,
        last_increment={**last, "iterations": last["iterations"] + its, "jump_margin": last["jump_margin"] - moved},
        options=target, preset=name, refined_from=st.get("preset"),
        max_bar_strain=_max_bar_strain(mesh, x),
        refine_time=time.perf_counter() - t0, total_time=time.perf_counter() - t0, setup_time=0.0,
        stable=not unstable,
    )
    Eb, Es = model.energy(x, 1.0)
    return RestShape(weave=shape.weave, material=shape.material, theta=shape.theta, trivial=shape.trivial,
                     mesh=shape.mesh, nodes=x, energy=Eb + Es, energies={"bending": Eb, "stretching": Es}, stats=stats,
                     branch_states=shape.branch_states)


@dataclass
class Alternative:
    """One shape a maker of a design could meet (:func:`alternatives`).

    Attributes
    ----------
    name : str
        ``"rest shape"``, ``"left equilibrium"`` (the unstable state the path left at a branch switch, followed on
        to λ = 1: what a solver without the stability check reports) or ``"other stable state"``.
    nodes : (n, 3) float
        Positions of all mesh nodes, mm (the same mesh as the rest shape).
    energy : float
        Π, N·mm.
    stable : bool
        Its tangent stiffness is positive definite.
    margin : float
        ``energy`` minus the rest shape's energy, N·mm.
    mirror_images : int
        How many stable states of the same energy and shape up to an isometry it stands for (the rest shape of a
        mirror-symmetric pattern and its mirror image: 2).
    lam : float
        λ where the path left this branch (1.0 for the rest shape).
    """

    name: str
    nodes: np.ndarray
    energy: float
    stable: bool
    margin: float
    mirror_images: int = 1
    lam: float = 1.0


def _same_up_to_isometry(a: np.ndarray, b: np.ndarray, tol: float) -> bool:
    """True when the node sets ``a`` and ``b`` (n, 3) have the same sorted distances to their centroids (to ``tol``
    mm): mirror images and rigid motions of one shape pass, different shapes of one mesh do not."""
    da = np.sort(np.linalg.norm(a - a.mean(axis=0), axis=1))
    db = np.sort(np.linalg.norm(b - b.mean(axis=0), axis=1))
    return bool(np.max(np.abs(da - db)) <= tol)


def alternatives(shape: RestShape, preset: str | SolverOptions | None = None) -> list[Alternative]:
    """Every shape of ``shape``'s design that its solve met, distinct up to mirror images, rest shape first.

    Where the path lost stability, the solve switched to the stable branch the lowest eigenvector's + sign leads to
    (``shape.stats["switches"]``). This follows the branches it left, each from its λ to λ = 1: the unstable
    equilibrium (the symmetric state of a mirror-symmetric pattern, with ``margin`` = ΔΠ by which it lies above the
    rest shape; friction between ribbons may hold a real sheet near it when that is small) and the − sign's
    stable branch (on a mirror-symmetric pattern the rest shape's mirror image, counted in ``mirror_images``;
    otherwise another stable state, listed). ``preset``: the solver options (default: those of the solve).

    Returns
    -------
    list of Alternative
        Empty when no branch switch happened (the rest shape is the only state the path met).
    """
    if not shape.branch_states:
        return []
    options = _resolve_options(preset, {}) if preset is not None else shape.stats.get("options")
    if not isinstance(options, SolverOptions):
        options = PRESETS["final"]
    rest = Alternative("rest shape", shape.nodes, shape.energy, shape.stable, 0.0)
    out = [rest]
    trivial, mesh, fixed, quad, asm, blocks = _prepare_all(shape.weave, shape.theta, shape.material,
                                                           shape.stats.get("support"))
    scale = float(np.max(np.abs(shape.nodes - shape.nodes.mean(axis=0))))
    for bs in shape.branch_states:
        for name, start, opts in (
                ("left equilibrium", bs["unstable"], replace(options, stable=False)),
                ("other stable state", None, options)):
            model = SelfMorphing(mesh, fixed, asm, kernels=shape.stats.get("kernels", "auto"), nodes=blocks)
            if start is None:
                x0 = bs["unstable"].copy()
                free = x0.reshape(-1)
                free[asm.free] -= 0.01 * float(np.max(mesh.L0)) * bs["direction"]  # (the - sign's side)
                start = x0
            try:
                x, st = self_morph(model, opts, start=(start, bs["lambda"]))
            except SolverError:
                continue
            Eb, Es = model.energy(x, 1.0)
            alt = Alternative(name, x, Eb + Es, bool(st.get("stable")), Eb + Es - shape.energy, lam=bs["lambda"])
            same = next((o for o in out if o.stable == alt.stable and abs(o.energy - alt.energy) <= 1e-9 * abs(o.energy)
                         and _same_up_to_isometry(o.nodes, alt.nodes, 1e-6 * max(scale, 1.0))), None)
            if same is None:
                out.append(alt)
            elif same is not alt and np.max(np.abs(same.nodes - alt.nodes)) > 1e-6 * max(scale, 1.0):
                same.mirror_images += 1
    return out
