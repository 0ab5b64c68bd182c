"""Inverse design on 3D weaves (the paper's elbow example starts from a cone) and the GA's handling of
weave specs, the per-face ``best.txt`` read back by ``snagstudio solve``, the elbow target,
GA options that follow the population size, and the process pool's start method."""

from __future__ import annotations

import json
import math
import os
import sys
from pathlib import Path

import numpy as np
import pytest

import solver
from solver.design.state import GAOptions, paper_proportions
from solver.design.executors import pool_context
from solver.design.ga import run_ga
from solver.model.weaves3d import column, cone
from snagstudio import patterns3d as P3
from snagstudio.design import build_weave, parse_weave_spec, weave_spec_text
from known_targets import known_target

ROOT = Path(__file__).resolve().parents[1]


# ------------------------------------------------------------------------------------ weave specs
@pytest.mark.parametrize(
    "text, spec, canonical",
    [
        ("cone:7", {"kind": "cone", "n": 7}, "cone:7"),
        ("Saddle : 3", {"kind": "saddle", "n": 3}, "saddle:3"),
        ("column:3x4x5", {"kind": "column", "a": 3, "b": 4, "h": 5, "cover": True}, "column:3x4x5"),
        ("column:3x4x5,cover", {"kind": "column", "a": 3, "b": 4, "h": 5, "cover": True}, "column:3x4x5"),
        ("column:2x3,open", {"kind": "column", "a": 2, "b": 2, "h": 3, "cover": False}, "column:2x2x3,open"),
        ("sheet:9x7", {"kind": "sheet", "M": 9, "N": 7}, "sheet:9x7"),
        ("sheet:5", {"kind": "sheet", "M": 5, "N": 5}, "sheet:5x5"),
    ],
)
def test_weave_spec_parses_and_round_trips(text, spec, canonical):
    assert parse_weave_spec(text) == spec
    assert weave_spec_text(spec) == canonical
    assert parse_weave_spec(canonical) == spec


def test_weave_spec_builds_the_solver_weave():
    w = build_weave("cone:4")
    ref = cone(4)
    assert np.array_equal(w.cells, ref.cells) and np.array_equal(w.address, ref.address)
    w = build_weave("column:2x3x2,open")
    assert w is build_weave({"kind": "column", "a": 2, "b": 3, "h": 2, "cover": False})  # built once per spec
    assert w.n_cells == column(2, 3, 2, cover=False).n_cells


@pytest.mark.parametrize(
    "text, match",
    [
        ("cube:3", "unknown kind 'cube'"),
        ("cone", "give the size in cells, e.g. cone:7"),
        ("cone:0", "give the size"),
        ("cone:3x3", "a cone takes 1 size"),
        ("cone:3,open", "only a column"),
        ("column:3,lid", "',cover' or ',open'"),
        ("column:1x2x3x4", "at most three"),
        ("sheet:9by9", "positive integers"),
    ],
)
def test_bad_weave_specs_name_the_problem(text, match):
    with pytest.raises(ValueError, match=match):
        parse_weave_spec(text)


def test_weave_spec_from_design_file(tmp_path):
    from snagstudio.design_file import Design, save_design

    w = cone(3)
    d = Design(weave_spec={"kind": "cone", "n": 3}, theta=np.zeros(w.n_cells, bool), material=solver.Material())
    path = save_design(d, tmp_path / "d.json")
    assert parse_weave_spec(str(path)) == {"kind": "cone", "n": 3}


# ------------------------------------------------------------------ per-face files name their weave
def test_face_pattern_with_weave_header_round_trips():
    w = cone(3)
    th = np.random.default_rng(1).random(w.n_cells) < 0.3
    text = P3.format_face_pattern(w, th, comment="two\nlines", spec="cone:3")
    assert "[weave cone:3]" in text.splitlines()[2]
    weave, back, spec = P3.parse_weave_pattern(text)
    assert np.array_equal(back, th) and spec == {"kind": "cone", "n": 3}
    assert np.array_equal(weave.cells, w.cells)
    assert np.array_equal(P3.parse_face_pattern(text, w), th)  # with the weave given as well
    assert P3.is_face_pattern_text(text) and not P3.is_face_pattern_text("; c\n..#\n")


def test_face_pattern_header_errors():
    w = cone(3)
    text = P3.format_face_pattern(w, np.zeros(w.n_cells, bool), spec="cone:3")
    with pytest.raises(ValueError, match=r"f.txt: line 1: the file is for weave 'cone:3' \(27 cells\)"):
        P3.parse_face_pattern(text, cone(4), source="f.txt")
    with pytest.raises(ValueError, match="does not name its weave"):
        P3.parse_face_pattern(text.replace("[weave cone:3]\n", ""), source="f.txt")
    with pytest.raises(ValueError, match="line 1: weave 'cone:x'"):
        P3.parse_face_pattern(text.replace("cone:3", "cone:x"), source="f.txt")
    with pytest.raises(ValueError, match="does not describe"):
        P3.format_face_pattern(w, np.zeros(w.n_cells, bool), spec="cone:4")


def test_solve_reads_3d_patterns(tmp_path, capsys):
    from snagstudio.cli import main
    from snagstudio.design_file import Design, save_design

    w = cone(3)
    th = np.zeros(w.n_cells, bool)
    th[[4, 13]] = True
    ref = solver.solve(th, weave=w, preset="preview")
    # a per-face file naming its weave, one without (then --weave), and a 3D design file
    P3.write_face_pattern(tmp_path / "named.txt", w, th, spec="cone:3")
    P3.write_face_pattern(tmp_path / "bare.txt", w, th)
    save_design(Design(weave_spec={"kind": "cone", "n": 3}, theta=th, material=solver.Material()), tmp_path / "d.json")
    for args in (["named.txt"], ["bare.txt", "--weave", "cone:3"], ["d.json"]):
        out = tmp_path / f"{args[0]}.npz"
        assert main(["solve", str(tmp_path / args[0]), "--out", str(out), "--preset", "preview", *args[1:]]) == 0
        report = json.loads(capsys.readouterr().out)
        assert report["cells"] == 27 and report["snag_cells"] == 2
        np.testing.assert_allclose(np.load(out)["nodes"], ref.nodes, atol=1e-9)
    assert main(["solve", str(tmp_path / "bare.txt"), "--out", str(tmp_path / "x.npz")]) == 3  # a bad input file
    assert "does not name its weave" in capsys.readouterr().err
    assert main(["solve", str(tmp_path / "named.txt"), "--out", str(tmp_path / "x.npz"), "--weave", "cone:4"]) == 3
    assert "the file is for weave 'cone:3'" in capsys.readouterr().err
    assert not (tmp_path / "x.npz").exists()


# ------------------------------------------------------------------------------- the elbow target
def _elbow_point_reference(s, t, r, R):
    """Slow reference: one point of :func:`solver.geometry.targets.elbow` from its parameters, with math."""
    phi, psi = s / (R + r), t / r
    ring = R + r * math.cos(psi)
    return (ring * math.sin(phi), r * math.sin(psi), ring * math.cos(phi) - (R + r))


def test_elbow_target_geometry():
    from solver.geometry.targets import elbow, elbow_for_cone

    r, R, L, A, n = 35.0, 50.0, 100.0, 90.0, 9
    t = elbow(r, R, L, A, resolution=n)
    V = t.vertices
    assert V.shape == (n * n, 3) and t.n_faces == 2 * (n - 1) ** 2
    s = np.linspace(-L / 2, L / 2, n)
    u = np.linspace(-A / 2, A / 2, n)
    ref = np.array([_elbow_point_reference(a, b, r, R) for a in s for b in u])
    np.testing.assert_allclose(V, ref, atol=1e-12)
    # every vertex is r from the bent centre line (the circle of radius R about the y axis, centre (0, 0, -(R + r)))
    c = V + [0, 0, R + r]
    np.testing.assert_allclose(np.hypot(np.hypot(c[:, 0], c[:, 2]) - R, c[:, 1]), r, atol=1e-9)
    # the patch centre is the origin, on the outer line: the highest point, normal +z
    mid = (n // 2) * n + n // 2
    np.testing.assert_allclose(V[mid], 0, atol=1e-12)
    assert V[:, 2].max() <= 1e-12
    # doubly curved, positive Gaussian curvature: it bends down along both directions from the centre
    assert V[(n // 2) * n, 2] < -1 and V[n // 2, 2] < -1
    big = elbow_for_cone(5)
    lo, hi = big.bounds
    assert hi[0] - lo[0] > 2 * 5 * 10.5  # longer than a ribbon of the cone along the bend


@pytest.mark.parametrize(
    "kw, match",
    [
        (dict(tube_radius=-1.0), "tube_radius"),
        (dict(around=300.0), "circumference"),
        (dict(length=400.0, around=100.0), "180"),
        (dict(resolution=1), "resolution"),
    ],
)
def test_elbow_bad_parameters(kw, match):
    from solver.geometry.targets import elbow

    with pytest.raises(ValueError, match=match):
        elbow(**kw)


def test_shipped_elbow_asset_is_the_generator_output():
    from snagstudio.targets import load_target
    from solver.geometry.targets import elbow_for_cone

    sys.path.insert(0, str(ROOT / "docs" / "examples"))
    import elbow_cone

    shipped = load_target(ROOT / "assets" / "targets" / "analytic_elbow_cone5.ply")
    made = elbow_for_cone(5, resolution=elbow_cone.TARGET_RESOLUTION)
    np.testing.assert_allclose(shipped.vertices, made.vertices, atol=1e-4)
    assert np.array_equal(shipped.faces, made.faces)


# -------------------------------------------------- GA options follow the population size; start method
def test_ga_options_derive_elites_and_seeded_rows_consistently():
    from snagstudio.cmd_design import resolve_options

    paper = GAOptions()
    assert (paper.elite_count, paper.n_seeded) == (10, 100)  # the paper's numbers
    assert paper == GAOptions(elite_count=10, n_seeded=100)
    small = GAOptions(population_size=20)
    assert (small.elite_count, small.n_seeded) == (1, 10) == tuple(paper_proportions(20).values())
    # the same options whichever way the population size arrives
    assert paper.replace(population_size=20) == small
    assert resolve_options(None, population=20) == small
    assert resolve_options(GAOptions(population_size=20, mutation_rate=0.1)) == small.replace(mutation_rate=0.1)
    assert resolve_options(GAOptions(mutation_rate=0.1), population=20) == small.replace(mutation_rate=0.1)
    # explicit values are kept, and when they do not fit the error names both values
    assert resolve_options(GAOptions(n_seeded=30), population=40).n_seeded == 30
    with pytest.raises(ValueError, match=r"n_seeded \(100\) exceeds population_size \(20\).*paper's half \(10\)"):
        resolve_options(GAOptions(n_seeded=100), population=20)
    with pytest.raises(ValueError, match=r"elite_count \(10\) must be smaller than population_size \(8\)"):
        GAOptions(population_size=8, elite_count=10)
    # derived values are stored resolved in checkpoints
    assert GAOptions(population_size=20).to_dict()["n_seeded"] == 10 and "_derived" not in small.to_dict()


def test_design_with_ga_options_of_a_small_population(tmp_path):
    """design(ga_options=GAOptions(population_size=6)): n_seeded and elite_count follow the small population
    (the paper's 100 seeded rows would not fit)."""
    from snagstudio.cmd_design import design
    from solver.geometry.targets import plane

    t = plane(60.0, resolution=9)  # larger than the sheet: any in-plane placement fits
    res = design(
        (t.vertices, t.faces),
        (3, 3),
        tmp_path / "a",
        ga_options=GAOptions(population_size=6, max_generations=0),
        workers=1,
        progress=False,
        top_k=1,
    )
    o = res.ga.state.options
    assert (o.population_size, o.elite_count, o.n_seeded) == (6, 1, 3)
    info = json.loads((tmp_path / "a" / "run.json").read_text())
    assert info["ga"]["n_seeded"] == 3 and info["size"] == [3, 3] and info["weave"] == "sheet:3x3"
    assert not res.pattern.any()  # a flat target: the flat sheet is best


def _ppid(_theta):
    return float(os.getppid())


def test_process_pool_uses_the_fork_server():
    ctx = pool_context()
    assert ctx.get_start_method() == "forkserver"
    with pytest.raises(ValueError, match="start method 'telepathy'"):
        pool_context("telepathy")
    # a worker of the default pool is a child of the fork server, not of this (threaded) process
    res = run_ga(_ppid, 3, GAOptions(population_size=4, max_generations=0, seed=0), executor="process", n_workers=1)
    assert res.best_score != os.getpid()


# --------------------------------------------------- inverse design finds a known pattern on a cone
def _cone_known_target(n=4, noise=0.05, seed=0):
    """Target = filled rest shape of a known 2-snag pattern of cone(n), with noise and a rigid motion."""
    w = cone(n)
    theta = np.zeros(w.n_cells, bool)
    for face, row, col in ((0, 1, 1), (1, n - 2, 1)):  # two sectors, off the folds
        theta[np.flatnonzero((w.address == [face, row, col]).all(axis=1))[0]] = True
    V, F = known_target(theta, weave=w, rng=np.random.default_rng(seed), noise=noise)
    return w, theta, V, F


def test_ga_on_a_cone_matches_a_known_pattern_target():
    """The pattern the GA finds on cone(4) is no worse than the known pattern the target came from.

    λ = 0.01 instead of 0.3: with 0.3 per snag a single snag (L ≈ 0.49) already beats the known
    2-snag pattern (≈ 0.60) on this target, which would make the check too easy; with 0.01 the known
    pattern (≈ 0.023) is far better than any one-snag pattern (≥ 0.2) or the bare cone (≈ 0.98). The
    GA runs with the bit-flip refinement of its best individual over all 48 cells (one generation):
    measured with seeds 0-3, each reached the known pattern at generation 1.
    """
    from solver.design.fitness import SnagFitness

    w, theta, V, F = _cone_known_target()
    fit = SnagFitness(V, F, w, lam=0.01, preset="final")
    known = fit.evaluate(theta).value
    bare = fit.evaluate(np.zeros(w.n_cells, bool)).value
    assert bare > known + 0.5
    # tolerance: floating-point noise of evaluating the same pattern in a worker process only; any
    # other pattern differs by at least 0.01 (a snag) plus a deviation change far above 1e-9
    tol = 1e-9 * max(1.0, known)
    for seed in (0, 1):
        opts = GAOptions(population_size=12, max_generations=1, stall_generations=5, local_search=w.n_cells, seed=seed)
        res = run_ga(fit, w.n_cells, opts, executor="process", n_workers=2)
        assert res.best_score <= known + tol, (seed, res.best_score, known)
        assert math.isclose(fit(res.best_theta).value, res.best_score, rel_tol=1e-9)


# -------------------------------------------------------------------- CLI round trip on a cone
def test_cli_design_on_a_cone_round_trips_through_solve(tmp_path, capsys):
    from snagstudio.cli import main

    target = ROOT / "assets" / "targets" / "analytic_elbow_cone5.ply"
    out = tmp_path / "run"
    args = ["design", "--target", str(target), "--weave", "cone:3", "--out", str(out)]
    args += "--population 4 --generations 1 --workers 1 --top 1 --seed 1 --quiet".split()
    assert main(args) == 0
    printed = capsys.readouterr().out
    assert "best fitness" in printed and "[weave cone:3]" in printed
    w, theta, spec = P3.read_weave_pattern(out / "best.txt")
    assert spec == {"kind": "cone", "n": 3} and w.n_cells == 27
    summary = json.loads((out / "summary.json").read_text())
    info = json.loads((out / "run.json").read_text())
    assert info["weave"] == "cone:3" and info["size"] is None and info["n_cells"] == 27
    # snagstudio solve reads best.txt back, and its rest shape is the design's best shape
    assert main(["solve", str(out / "best.txt"), "--out", str(tmp_path / "best.npz")]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["cells"] == 27 and report["snag_cells"] == int(theta.sum()) == int(summary["parts"]["sparsity"])
    from snagstudio.export import read_mesh

    v_design, _ = read_mesh(out / "best_shape.ply")
    nodes = np.load(tmp_path / "best.npz")["nodes"]
    assert len(v_design) == len(nodes)
    np.testing.assert_allclose(np.sort(v_design, axis=0), np.sort(nodes, axis=0), atol=1e-3)
    # resuming without --generations continues to the checkpoint's own end (here: already there)
    i = args.index("--generations")
    assert main(args[:i] + args[i + 2 :] + ["--resume"]) == 0
    capsys.readouterr()
    again = json.loads((out / "summary.json").read_text())
    assert again["generations"] == 1 and again["solves"] == summary["solves"]
    # resuming with another weave is refused, naming it; --size and --weave exclude each other
    bad = args.copy()
    bad[bad.index("cone:3")] = "cone:4"
    assert main(bad + ["--resume"]) == 2
    assert "different run" in capsys.readouterr().err
    assert main(args + ["--size", "3x3"]) == 2
    assert "--size" in capsys.readouterr().err


def test_elbow_example_runs_small(tmp_path, capsys):
    sys.path.insert(0, str(ROOT / "docs" / "examples"))
    import elbow_cone

    res = elbow_cone.run(n=3, population=4, generations=1, out=tmp_path / "elbow", workers=1, progress=False)
    report = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert report["weave"] == "cone:3" and report["solves"] == res.ga.n_evaluations > 0
    assert len(report["fitness_per_generation"]) == 2
    assert report["fitness_per_generation"][1] <= report["fitness_per_generation"][0]  # elitism
    assert np.isfinite(res.fitness) and (tmp_path / "elbow" / "convergence.png").is_file()
    assert P3.read_weave_pattern(tmp_path / "elbow" / "best.txt")[2] == {"kind": "cone", "n": 3}
