"""Stress cases for the self-morphing solver, shared by tests/test_stability.py and benchmarks/stability.py."""

from __future__ import annotations

import numpy as np

import solver


def random_pattern(M: int, density: float, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.random((M, M)) < density


def special_patterns() -> dict[str, np.ndarray]:
    out = {}
    out["checkerboard 6x6"] = (np.indices((6, 6)).sum(axis=0) % 2).astype(bool)
    out["all snag 5x5"] = np.ones((5, 5), bool)
    p = np.zeros((7, 7), bool)
    p[[0, 0, 6, 6], [0, 6, 0, 6]] = True
    out["corners 7x7"] = p
    p = np.zeros((7, 7), bool)
    p[0, 1:6] = True
    p[1:6, 6] = True
    out["border strips 7x7"] = p
    p = np.zeros((9, 9), bool)
    p[2:7, 2:7] = True
    p[4, 4] = False
    out["block with a hole 9x9"] = p
    p = np.zeros((9, 9), bool)
    p[4, :] = True
    out["full-width strip 9x9"] = p
    p = np.zeros((11, 11), bool)
    p[1:10, 5] = True
    p[5, 1:10] = True
    out["cross 11x11"] = p
    p = np.zeros((9, 9), bool)
    p[1, 1:8] = True
    p[3, 1:8] = True
    p[5, 1:8] = True
    out["long thin blocks 9x9"] = p
    return out


def extreme_materials() -> dict[str, solver.Material]:
    m = solver.Material()
    return {
        "t = 0.02 mm": m.replace(t=0.02),
        "t = 1 mm": m.replace(t=1.0),
        "E = 1e-3 Mylar": m.replace(E=m.E * 1e-3),
        "E = 1e3 Mylar": m.replace(E=m.E * 1e3),
        "nu = 0": m.replace(nu=0.0),
        "nu = 0.49": m.replace(nu=0.49),
        "pitch 1 mm": m.replace(w=0.95, d=0.05, t=0.0181),
        "pitch 100 mm": m.replace(w=95.0, d=5.0),
    }


def random_weave(rng: np.random.Generator, thin_max: float | None = None) -> tuple[np.ndarray, solver.Material]:
    """A random sheet and material over the ranges the solver must handle.

    Sheet 3 to 13 cells a side with 5-60 % snags; t 0.02-2 mm, E 10⁻³-10³ × Mylar, ν 0-0.49, ribbon width
    0.95-95 mm and gap 0.05-5 mm (log-uniform; pitch a = w + d about 1-100 mm). With ``thin_max`` the material is
    redrawn until t / a <= thin_max.
    """
    M, N = rng.integers(3, 14, 2)
    pattern = rng.random((M, N)) < rng.uniform(0.05, 0.6)
    while True:
        t = float(rng.uniform(0.02, 2.0))
        E = float(3100 * 10 ** rng.uniform(-3, 3))
        nu = float(rng.uniform(0, 0.49))
        w = float(10 ** rng.uniform(0, 2)) * 0.95
        d = float(10 ** rng.uniform(0, 2)) * 0.05
        if thin_max is None or t / (w + d) <= thin_max:
            return pattern, solver.Material(t=t, E=E, nu=nu, w=w, d=d)


def check(pattern, material=None, **options) -> tuple[str, str]:
    """Solve and check the outcome contract.

    Returns ("converged", "") or ("error", message). Raises AssertionError if the contract is broken:
    a NaN shape, a residual above tolerance, or energy rising across accepted Newton steps.
    """
    try:
        s = solver.solve(pattern, material=material, **options)
    except solver.SolverError as exc:
        assert exc.diagnostics and "reason" in exc.diagnostics
        return "error", str(exc)
    tol = options.get("tol", solver.PRESETS[options.get("preset", "final")].tol)
    assert np.isfinite(s.nodes).all(), "NaN in a returned shape"
    assert s.stats["relative_residual"] <= tol, s.stats["relative_residual"]
    for lam, energies in s.stats["energy_history"]:
        e = np.asarray(energies)
        if len(e) > 1:
            rise = np.diff(e)
            assert (rise <= 1e-12 * np.abs(e[:-1]) + 1e-12).all(), f"energy rose at λ={lam}: {rise.max()}"
    return "converged", ""
