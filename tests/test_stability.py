"""Numerical stability: random, special and extreme-parameter cases end converged (or in a clear error)."""

import numpy as np
import pytest

import solver
from stability_cases import check, extreme_materials, random_pattern, special_patterns


@pytest.mark.parametrize("M, density, seed", [
    (5, 0.1, 0), (5, 0.3, 1), (5, 0.6, 2), (7, 0.15, 3), (7, 0.4, 4), (9, 0.25, 5), (9, 0.5, 6),
])
def test_random_patterns_converge(M, density, seed):
    outcome, message = check(random_pattern(M, density, seed))
    assert outcome == "converged", message


@pytest.mark.parametrize("name", sorted(special_patterns()))
def test_special_patterns_converge(name):
    outcome, message = check(special_patterns()[name])
    assert outcome == "converged", message


@pytest.mark.parametrize("name", sorted(extreme_materials()))
def test_extreme_physical_parameters_converge(name):
    p = np.zeros((7, 7), bool)
    p[3, 2:5] = True
    p[1, 1] = True
    outcome, message = check(p, extreme_materials()[name])
    assert outcome == "converged", message


def test_thickest_ribbons_end_converged_or_in_a_clear_error():
    # t = 2 mm on a 10.5 mm pitch (t/a = 0.19): the snag top is crushed (bar strains about ±25 %) and
    # the path meets an instability near λ ≈ 0.77-0.92; the solver may not get past it, but it must
    # say so with diagnostics, never return a bad shape (see the issue-3 note)
    m = solver.Material(t=2.0)
    p = np.zeros((9, 9), bool)
    p[3:6, 3:6] = True
    outcome, message = check(p, m)
    assert outcome == "converged", message  # this one gets through
    p = np.zeros((7, 7), bool)
    p[3, 2:5] = True
    outcome, message = check(p, m, max_iter=6, final_iter=20, snap_iter=60)
    assert outcome in ("converged", "error")
    if outcome == "error":
        assert "λ =" in message and "Newton iterations" in message


def test_about_20_snag_cells_on_9x9_need_no_tuning():
    # issue 3: some such patterns fail with a handful of fixed increments; the default must not
    rng = np.random.default_rng(11)
    for _ in range(3):
        p = np.zeros(81, bool)
        p[rng.choice(81, 20, replace=False)] = True
        outcome, message = check(p.reshape(9, 9))
        assert outcome == "converged", message


@pytest.mark.slow
@pytest.mark.parametrize("M", [30, 40])
def test_large_sheets_converge(M):
    p = np.zeros((M, M), bool)
    c = M // 2
    p[c - 1:c + 2, c - 1:c + 2] = True
    p[M // 4, M // 4] = True
    outcome, message = check(p, preset="preview")
    assert outcome == "converged", message


def test_failure_is_an_error_with_diagnostics_never_nan():
    outcome, message = check(np.eye(5, dtype=bool), max_iter=1, final_iter=1, min_step=0.3, max_snaps=0)
    assert outcome == "error" and "self-morphing failed" in message
