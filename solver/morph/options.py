"""options.py
----------
What a solve is asked for: :class:`SolverOptions` (tolerances, step control, tangent, stability) and the
:data:`PRESETS` ``final``, ``preview`` and ``reference`` (docs/solver.md "Presets"), and the errors
:class:`SolverError` and :class:`SolveCancelled`.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np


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
        :func:`solver.morph.stability.lowest_eigenpair`), and the ramp goes on from there. False: follow the path only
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
        for name in (
            "tol",
            "tol_increment",
            "initial_step",
            "max_step",
            "min_step",
            "jump_ratio",
            "jump_abs",
            "grow",
            "snap_step",
            "bisect_tol",
        ):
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
        for name in ("max_iter", "final_iter", "snap_iter", "max_snaps", "snap_after", "increment_dof", "indefinite_cuts", "max_switches"):
            v = getattr(self, name)
            lo = 0 if name in ("max_snaps", "snap_after", "indefinite_cuts", "max_switches") else 1
            if not isinstance(v, int) or v < lo:
                raise ValueError(f"solver option {name} must be a whole number >= {lo}, got {v!r}")


#: Step control of the plain tangent, validated for it, where the mixed one cannot be used safely.
PLAIN_STEPS = {
    "hold": False,
    "max_step": 0.5,
    "grow": 2.0,
    "tol_increment": 1e-4,
    "snap_window": 0.0,
    "post_snap_step": 0.0,
    "final_hold": False,
}

_FINAL = SolverOptions(
    mixed=True,
    plain_if_indefinite=True,
    hold=True,
    max_step=0.375,
    final_iter=30,
    grow=1.4,
    tol_increment=1e-5,
    indefinite_cuts=2,
    snap_window=0.004,
    post_snap_step=0.02,
    final_hold=True,
)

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
    "final": _FINAL,
    # the same path to a looser residual
    "preview": replace(_FINAL, tol=1e-5, final_iter=60),
    # the oracle keeps the plainest step control: fixed fine steps, cut-only, snaps only below min_step,
    # the displacement-form Newton tangent
    "reference": SolverOptions(
        tol=1e-10, tol_increment=1e-8, initial_step=0.02, max_step=0.02, snap_after=0, increment_dof=10**9, mixed=False
    ),
}
