"""path.py
-------
Path following (:func:`self_morph`): λ from 0 to 1 in adaptive increments from a tangent predictor, each
checked for a jump to another branch and cut when Newton fails; at the end the stability check and, where the
path's end point is unstable, the switch to a stable branch (docs/solver.md "Step control", "Stable rest
shapes").
"""

from __future__ import annotations

import time
from dataclasses import replace

import numpy as np

from ..numerics import kernels as _kernels
from . import stability as _stability
from .options import PLAIN_STEPS, SolverError, SolverOptions
from .system import SelfMorphing
from .newton import INDEFINITE, dot, increment_tol, norm, push, newton


def self_morph(model: SelfMorphing, options: SolverOptions, start: tuple | None = None) -> tuple[np.ndarray, dict]:
    """Follow the equilibrium path λ: 0 → 1 from the trivial shape; return the rest positions and stats.

    ``start`` = (x (n_nodes, 3), λ) starts the path there instead: Π is first minimised from ``x`` at that λ (a
    state pushed off an unstable equilibrium, or an equilibrium itself), then the ramp goes on to λ = 1
    (:func:`alternatives` follows the branches a switch left this way)."""
    t0 = time.perf_counter()
    mesh = model.mesh
    x = mesh.X0.copy()
    stats = {
        "increments": 0,
        "rejected": 0,
        "iterations": 0,
        "lambda": [0.0],
        "residual_history": [],
        "reasons": [],
        "snaps": [],
        "energy_history": [],
        "attempts": [],
        "indefinite_cuts": 0,
    }
    r_ref, _ = model.residual(x, 1.0, stiffness=False)
    f_ref = norm(r_ref)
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
    tol_inc = increment_tol(options, model.asm.n_free)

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
        if (
            model.mixed
            and options.plain_if_indefinite
            and model.factor is not None
            and model.factor.ok
            and model.factor.positive_definite is None
        ):
            # this linear solver (SuperLU) does not say where K is indefinite, so the mixed
            # tangent could not hand over to the plain one there: the plain tangent throughout, with the
            # step control validated for it (PLAIN_STEPS)
            model.mixed = False
            options = replace(options, mixed=False, **PLAIN_STEPS)
            tol_inc = increment_tol(options, model.asm.n_free)  # (PLAIN_STEPS has its own)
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
            {**stats, "lambda_reached": lam_eq, "reason": "unstable", "last_equilibrium": x_eq.copy(), "last_iterate": x_eq.copy()},
        )

    def switch_branch(x_eq, lam_eq, K):
        """Leave the unstable equilibrium ``x_eq`` (plain tangent ``K``): push it along the eigenvector of its lowest
        eigenvalue, each way, to the energy's minimum along that line, minimise Π from there at the same λ and keep
        the lower stable state. Returns (x, slope there, K there, whether it is still unstable)."""
        mu, phi = model.lowest_mode(K)
        E_sym = model.total_energy(x_eq, lam_eq)
        d = phi / float(np.abs(phi).max())  # (the largest DOF of the push moves by 1 mm per unit)
        load = model.load_derivative(x_eq)
        nl = norm(load)
        landed = []
        failed = x_eq  # (the last iterate of a descent that did not converge, for the diagnosis)
        for sign in (1.0, -1.0):
            if landed and landed[0] is not None and not landed[0][1] and landed[0][0] < E_sym:
                break  # (the + sign's landing is stable and lower: the - sign's is computed on demand, alternatives())
            x_s = push(model, x_eq, sign * d, lam_eq, E_sym, a)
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
                {
                    **stats,
                    "lambda_reached": lam_eq,
                    "reason": "unstable",
                    "last_equilibrium": x_eq.copy(),
                    "last_iterate": failed.copy(),
                    "lowest_eigenvalue": mu,
                },
            )
        other = landed[1 - i] if len(landed) > 1 else None
        stats["switches"].append(
            {
                "lambda": lam_eq,
                "eigenvalue": mu,
                "energy_before": E_sym,
                "energy_after": best[0],
                "sign": 1 if i == 0 else -1,
                "kind": "bifurcation" if nl == 0.0 or abs(dot(phi, load)) <= 1e-3 * nl else "limit point",
                "other_energy": None if other is None else other[0],
                "other_stable": None if other is None else not other[1],
            }
        )
        model.branch_states.append(
            {
                "lambda": lam_eq,
                "unstable": x_eq.copy(),
                "energy_unstable": E_sym,
                "direction": (1.0 if i == 0 else -1.0) * d,
                "eigenvalue": mu,
                "other": None if other is None else other[2].copy(),
                "energy_other": None if other is None else other[0],
                "other_stable": None if other is None else not other[1],
            }
        )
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
            raise SolverError(
                f"self-morphing from the given state at λ = {lam:.4g} did not converge: {reason}",
                {**stats, "lambda_reached": lam, "reason": reason, "last_iterate": x.copy()},
            )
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
        (x_new, ok, its, reason), hist = attempt(
            x_pred,
            target,
            options.final_iter if final else options.max_iter,
            cut=not final and stats["indefinite_cuts"] < options.indefinite_cuts,
        )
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
                stats["last_increment"] = {
                    "iterations": its,
                    "snap": False,
                    "jump_margin": options.jump_ratio * size + options.jump_abs * a - corr,
                }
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
            {**stats, "lambda_reached": lam, "reason": reason, "last_equilibrium": x.copy(), "last_iterate": x_new.copy()},
        )
    r, _ = model.residual(x, 1.0, stiffness=False)
    rel = norm(r) / f_ref
    if not (np.all(np.isfinite(x)) and rel <= options.tol):
        raise SolverError(
            f"self-morphing ended unconverged (relative residual {rel:.3g})",
            {**stats, "reason": "unconverged", "relative_residual": rel, "last_iterate": x.copy()},
        )
    if checked[0] is not x:  # (a weave with nothing to morph ends where it started, unchecked)
        checked[:] = [x, model.instability(equilibrium_tangent(x, 1.0)[1])]
    stats["relative_residual"] = rel
    stats["stable"] = not checked[1]
    stats["factorizations"] = model.n_factorizations
    stats["plain_increments"] = model.plain_increments
    stats["options"] = options  # as used (a solve that fell back to the plain tangent has PLAIN_STEPS in it)
    stats["time"] = time.perf_counter() - t0
    return x, stats
