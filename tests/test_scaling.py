"""The scaling study (snagstudio/scaling/, snagstudio scaling) on a few small runs of the real solver."""

import argparse
import csv
import os
import re
import subprocess
from pathlib import Path

import numpy as np
import pytest

from snagstudio import cmd_scaling
from snagstudio.scaling import (
    NODE_SETS,
    build_jobs,
    column,
    fit_slope,
    run_job,
    run_study,
    snag_pattern,
    verdict,
)
from solver.measure.curvature import MEASURES

REPO = Path(__file__).resolve().parents[1]
KAPPA_COLS = [column(c, m, n) for c in ("kx", "ky") for m in MEASURES for n in NODE_SETS]


def parse(argv):
    p = argparse.ArgumentParser()
    sub = p.add_subparsers(dest="command")
    cmd_scaling.register(sub)
    return p.parse_args(["scaling", *argv])


@pytest.fixture(scope="module")
def square9():
    base = dict(snag="square", M=9, N=3, t_factor=1.0, panels="e")
    return {ef: run_job(dict(base, E_factor=ef)) for ef in (0.1, 1.0, 10.0)}


def test_kappa_is_independent_of_E(square9):
    ref = square9[1.0]
    assert ref["status"] == "ok"
    for ef in (0.1, 10.0):
        row = square9[ef]
        assert row["status"] == "ok"
        assert row["energy"] == pytest.approx(ef * ref["energy"], rel=1e-6)  # E only scales the energy
        for col in KAPPA_COLS:
            if np.isfinite(ref[col]):
                assert row[col] == pytest.approx(ref[col], rel=1e-6, abs=1e-12), col
            else:
                assert np.isnan(row[col]), col


def test_path_end_of_a_symmetric_snag_has_equal_kx_ky():
    # the square's symmetric equilibrium (stable=False) bends alike about x and y
    row = run_job(dict(snag="square", M=9, N=3, t_factor=1.0, E_factor=1.0, panels="e"), stable=False)
    assert row["rule"] == "path-end" and row["stable_state"] == 0 and row["switches"] == 0
    n_finite = 0
    for m in MEASURES:
        for n in NODE_SETS:
            kx, ky = row[column("kx", m, n)], row[column("ky", m, n)]
            if np.isfinite(kx):
                n_finite += 1
                assert kx != 0
                assert kx == pytest.approx(ky, rel=1e-6), (m, n)
    assert n_finite >= 6


def test_rest_shape_of_a_square_snag_breaks_the_diagonal_symmetry(square9):
    # that equilibrium is unstable: the rest shape leaves it for one of two mirror images (x <-> y), lower in
    # energy, that bends more about one axis than the other
    row = square9[1.0]
    path_end = run_job(dict(snag="square", M=9, N=3, t_factor=1.0, E_factor=1.0, panels="e"), stable=False)
    assert row["rule"] == "stable" and row["stable_state"] == 1 and row["switches"] >= 1
    assert row["energy"] < path_end["energy"] - 1.0
    kx, ky = row[column("kx", "circle", "substrate")], row[column("ky", "circle", "substrate")]
    assert abs(kx - ky) > 0.5 * max(abs(kx), abs(ky))


def test_snag_patterns():
    sq = snag_pattern("square", 9, 3)
    assert sq.sum() == 9 and sq[3:6, 3:6].all()
    st = snag_pattern("strip", 9, 5)
    assert st.sum() == 5 and st[4, 2:7].all()  # one cell wide in x, along y
    for bad in (("square", 9, 4), ("strip", 8, 4), ("square", 4, 3), ("blob", 9, 3)):
        with pytest.raises(ValueError):
            snag_pattern(*bad)


def test_build_jobs_shares_runs_and_validates():
    jobs = build_jobs(list("ace"), [3], [5, 7, 9], 7, [0.5, 1.0], [1.0, 10.0])
    keys = [(j["snag"], j["M"], j["N"], j["t_factor"], j["E_factor"]) for j in jobs]
    assert len(keys) == len(set(keys))
    shared = [j for j in jobs if (j["M"], j["t_factor"], j["E_factor"]) == (7, 1.0, 1.0)]
    assert len(shared) == 1 and shared[0]["panels"] == "a;c;e"
    assert len(jobs) == 3 + 1 + 1  # M = 5, 7, 9; t x0.5; E x10
    with pytest.raises(ValueError, match="unknown panel"):
        build_jobs(["g"], [3], [5], 7, [1.0], [1.0])
    with pytest.raises(ValueError, match="no sheet size"):
        build_jobs(["a"], [3], [4, 6], 7, [1.0], [1.0])
    with pytest.raises(ValueError, match="cannot be centred"):
        build_jobs(["c"], [3], [5], 8, [1.0], [1.0])


def test_fit_slope_and_verdict():
    rng = np.random.default_rng(1)
    x = np.geomspace(1, 30, 9)
    k = 0.02 * x**-0.31 * np.exp(rng.normal(scale=1e-3, size=x.size))
    s, lo, hi, n = fit_slope(x, k, x_min=3.0)
    assert s == pytest.approx(-0.31, abs=0.01)
    assert lo >= 3.0 and hi == pytest.approx(30) and n == int((x >= 3).sum())
    assert verdict(s, -1 / 3) == "yes"
    assert verdict(-0.9, -1 / 3) == "sign only"
    assert verdict(0.2, -1 / 3) == "no"
    assert verdict(np.nan, 0.0) == "n/a"
    assert np.isnan(fit_slope(x[:1], k[:1])[0])


def test_bad_options_are_refused(tmp_path):
    with pytest.raises(ValueError, match="unknown curvature measure"):
        cmd_scaling.run(parse(["--measure", "circle,gauss", "--out", str(tmp_path / "o")]))
    with pytest.raises(ValueError, match="positive numbers"):
        cmd_scaling.run(parse(["--t-factors", "1,-2", "--out", str(tmp_path / "o")]))
    assert not (tmp_path / "o").exists()  # refused before anything is written


# panels a, b and e of Fig. 4, six solves: run once, then rebuilt from its CSV
TINY_STUDY = ["--panels", "abe", "--N", "3", "--m-values", "5,7", "--m-fixed", "7", "--E-factors", "0.1,10", "--measure", "circle"]


@pytest.mark.slow
def test_tiny_study_writes_finite_outputs(tmp_path):
    out = tmp_path / "study"
    args = parse(TINY_STUDY + ["--workers", "2", "--no-progress", "--out", str(out)])
    assert cmd_scaling.run(args) == 0
    with open(out / "runs.csv") as fh:
        rows = list(csv.DictReader(fh))
    jobs = build_jobs(list("abe"), [3], [5, 7], 7, [1.0], [0.1, 10.0])
    assert len(rows) == len(jobs) == 6
    assert all(r["status"] == "ok" for r in rows)
    for r in rows:
        for col in ("kx_circle", "ky_circle", "kx_local-all", "ky_local-all", "energy", "seconds"):
            assert np.isfinite(float(r[col])), (col, r)
        assert float(r["kx_circle"]) != 0
    for png in ("fig4_circle.png", "fig4_circle_offsnag.png"):
        assert (out / png).stat().st_size > 10_000
    md = (out / "slopes.md").read_text()
    assert "| e | square | E/E0 | 3 | κ_x | 0 |" in md and "yes" in md
    assert "6 solved, 0 failed" in md
    # the runs name their date, the code's commit and the machine
    head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=REPO, capture_output=True, text=True).stdout.strip()
    stamp = re.search(r"Measured (\d{4}-\d\d-\d\d \d\d:\d\d) UTC at commit (\S+)( \+ local changes)? on (.+), (\d+) cores, Python", md)
    assert stamp and stamp.group(2) == head and int(stamp.group(5)) == os.cpu_count()

    # plots and tables rebuilt from the CSV alone are the same tables
    again = tmp_path / "again"
    assert cmd_scaling.run(parse(TINY_STUDY + ["--out", str(again), "--from-csv", str(out / "runs.csv")])) == 0
    assert (again / "slopes.md").read_text().split("## Runs:")[0] == md.split("## Runs:")[0]
    assert (again / "fig4_circle.png").stat().st_size > 10_000
    with pytest.raises(FileNotFoundError):
        cmd_scaling.run(parse(["--from-csv", str(tmp_path / "nope.csv"), "--out", str(again)]))

    # the pool (fast path) and a plain loop (reference) give the same numbers
    serial = run_study(jobs, workers=1, progress=False)
    by_key = {(r["snag"], int(r["M"]), float(r["E_factor"])): r for r in rows}
    for s in serial:
        r = by_key[(s["snag"], s["M"], s["E_factor"])]
        for col in KAPPA_COLS:
            a, b = float(r[col]), s[col]
            assert (np.isnan(a) and np.isnan(b)) or a == pytest.approx(b, rel=1e-12, abs=1e-15), col
