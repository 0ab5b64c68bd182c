"""Self-morphing: the rest shape of a snagged weave (paper section 3, docs/model.md "Self-morphing").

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

Layout: :mod:`.options` (what a solve is asked for), :mod:`.system` (energy, residual, tangent, support, the
cache of prepared designs), :mod:`.newton`, :mod:`.path` (path following and branch switching),
:mod:`.stability`, :mod:`.diagnostics` (strains, crushed cells) and :mod:`.api` (:func:`solve`,
:func:`refine`, :func:`alternatives`). Above :mod:`solver.numerics`; independent of :mod:`solver.geometry`.
"""

from .options import PLAIN_STEPS, PRESETS, SolveCancelled, SolverError, SolverOptions
from .system import SelfMorphing, clear_prepared, prepare, prepare_all, support_dofs
from .newton import INDEFINITE, newton
from .path import self_morph
from .diagnostics import CRUSHED_AREA, LARGE_STRAIN, bar_strains, crushed_square, triangle_area_ratios
from .api import Alternative, RestShape, alternatives, refine, solve

__all__ = [
    "PLAIN_STEPS",
    "PRESETS",
    "SolveCancelled",
    "SolverError",
    "SolverOptions",
    "SelfMorphing",
    "clear_prepared",
    "prepare",
    "prepare_all",
    "support_dofs",
    "INDEFINITE",
    "newton",
    "self_morph",
    "CRUSHED_AREA",
    "LARGE_STRAIN",
    "bar_strains",
    "crushed_square",
    "triangle_area_ratios",
    "Alternative",
    "RestShape",
    "alternatives",
    "refine",
    "solve",
]
