"""newton.py
---------
Newton–Raphson at fixed λ (:func:`newton`): mixed or plain tangent, a line search on Π that never lets the
energy rise (the tangent shifted where it is indefinite), and the convergence test of an increment.
"""

from __future__ import annotations

import math

import numpy as np

from .options import SolveCancelled, SolverOptions
from .system import SelfMorphing


def dot(a: np.ndarray, b: np.ndarray) -> float:
    """a · b of two (n,) float arrays without BLAS: OpenBLAS runs a dot product of more than 10,000 entries
    (a 41 x 41 sheet's residual) on all cores, and its threads then spin on the core the factorization's
    second thread needs (a 41 x 41 `final` solve took 1.69 s with BLAS dots, 1.31 s with OpenBLAS held to one
    thread; with these dots the default is as fast as the latter)."""
    return float(np.einsum("i,i->", a, b))


def norm(a: np.ndarray) -> float:
    """‖a‖₂ of an (n,) float array, without BLAS (see :func:`dot`)."""
    return math.sqrt(np.einsum("i,i->", a, a))  # (math's correctly rounded root of a scalar: np.sqrt's bits)


#: Newton's reason for giving up where the mixed tangent is indefinite and the increment is to be cut at once
INDEFINITE = "tangent not positive definite"

# With the C kernels (and ``SelfMorphing.fused_trial``), the line search's full-step trial also assembles the next
# iterate's residual and tangent (:meth:`SelfMorphing.trial_residual`): the full step is accepted in ~93 % of Newton
# iterations (GA patterns), and then the energy there comes with the assembly instead of costing a pass of its own;
# so does the energy of a call's first iterate. The assembly's energies are the energy kernel's to roundoff;
# ``fused_trial = False`` gives separate energy and assembly passes (the oracle of tests/test_solver.py).


def newton(
    model: "SelfMorphing",
    x: np.ndarray,
    lam: float,
    tol_abs: float,
    max_iter: int,
    history: list,
    energies: list | None = None,
    cut_if_indefinite: bool = False,
    descend: float = 0.0,
):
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
        res = norm(r)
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
        slope = dot(d, r)
        if not (math.isfinite(slope) and slope < 0.0):
            # the tangent is indefinite here: shift it until the step descends
            kmax = float(K.data.max())
            shift = 1e-8 * kmax
            while not (np.isfinite(slope) and slope < 0.0):
                shift *= 10.0
                if shift > 1e2 * kmax:
                    return x, False, it, "no descent direction (tangent stiffness indefinite)"
                d = model.solve(K, r, shift=shift)
                slope = dot(d, r) if d is not None else np.nan
        if E0 is None:
            E0 = model.total_energy(x, lam) if E_here is None else E_here
            if energies is not None:
                energies.append(E0)
        for direction in ("newton", "gradient"):
            if direction == "gradient":
                # the Newton step does not descend in practice (far from the quadratic regime, e.g. in a
                # snap): fall back to steepest descent, scaled to the Newton step's length
                d = -r * (norm(d) / max(res, 1e-300))
                slope = dot(d, r)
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


def increment_tol(options: SolverOptions, n_free: int) -> float:
    """Relative residual of intermediate increments: ``tol_increment``, tightened above ``increment_dof``."""
    return options.tol_increment * min(1.0, float(np.sqrt(options.increment_dof / n_free)))


def push(model: SelfMorphing, x: np.ndarray, d: np.ndarray, lam: float, E0: float, a: float) -> np.ndarray:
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
