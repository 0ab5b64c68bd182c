"""The recovery benchmark's targets (benchmarks/recovery.py) and ``snagstudio design`` with a solve budget,
a time limit and a resume, on a small sheet."""

from __future__ import annotations

import json

import numpy as np
import pytest

import solver
from benchmark_modules import load_benchmark
from known_targets import NOISE, known_target


@pytest.fixture(scope="module")
def recovery():
    return load_benchmark("recovery")


def test_patterns_have_their_layout(recovery):
    w = solver.sheet(7, 7)
    rng = np.random.default_rng(0)
    for _ in range(20):
        single = recovery.make_pattern(w, "single", rng)
        assert single.sum() == 1
        r, c = divmod(int(np.flatnonzero(single)[0]), 7)
        assert 0 < r < 6 and 0 < c < 6  # not on the border
        block = recovery.make_pattern(w, "block", rng).reshape(7, 7)
        rows, cols = np.flatnonzero(block.any(1)), np.flatnonzero(block.any(0))
        assert block.sum() == len(rows) * len(cols) and sorted((len(rows), len(cols)))[0] == 2  # a full 2 x k block
        strip = recovery.make_pattern(w, "strip", rng).reshape(7, 7)
        assert 3 <= strip.sum() <= 5 and (strip.any(1).sum() == 1 or strip.any(0).sum() == 1)
        scat = recovery.make_pattern(w, "scattered", rng)
        assert 2 <= scat.sum() <= 8
        nb = recovery.cell_neighbours(w)
        assert not any(scat[nb[i]].any() for i in np.flatnonzero(scat))  # no two share a corner


def test_targets_are_the_noisy_moved_rest_shape_of_their_pattern(recovery, tmp_path):
    from solver.design.fitness import SnagFitness
    from snagstudio.targets import load_target

    targets = recovery.build_targets([("7x7", 2)], tmp_path)
    assert [t["layout"] for t in targets] == ["single", "block"]
    for t in targets:
        meta = json.loads((tmp_path / f"{t['name']}.json").read_text())
        assert meta["cells"] == np.flatnonzero(t["theta"]).tolist()
        mesh = load_target(t["path"])
        np.testing.assert_allclose(np.asarray(mesh.vertices), t["V"], atol=1e-4)
        fit = SnagFitness(t["V"], t["F"], t["weave"])
        known = fit.evaluate(t["theta"])
        # the registration undoes the rigid motion; what is left is the 0.05 mm noise (0.0025 mm²)
        assert known.deviation < 4 * NOISE**2
        assert fit(np.zeros(49, bool)).value > known.value + 0.3
    again = recovery.build_targets([("7x7", 2)], tmp_path / "again")
    assert all(np.array_equal(a["V"], b["V"]) for a, b in zip(targets, again))  # fixed seeds


@pytest.fixture(scope="module")
def target3(tmp_path_factory):
    import trimesh

    theta = np.zeros(9, bool)
    theta[4] = True
    V, F = known_target(theta, weave=solver.sheet(3), rng=np.random.default_rng(1))
    path = tmp_path_factory.mktemp("t") / "target.ply"
    trimesh.Trimesh(V, F, process=False).export(path)
    return path


def design_args(target, out, *options) -> list[str]:
    """``snagstudio design`` on the 3 x 3 sheet against ``target``, into ``out``, one worker, quiet, then ``options``."""
    return ["design", "--target", str(target), "--size", "3x3", "--out", str(out), "--workers", "1", "--quiet", *options]


def test_cli_design_with_a_solve_budget_and_resume(target3, tmp_path, capsys):
    from snagstudio.cli import main

    out = tmp_path / "run"
    base = design_args(target3, out, "--seed", "1", "--top", "1")
    assert main(base + ["--max-solves", "6"]) == 0
    assert "solve budget reached" in capsys.readouterr().out
    s = json.loads((out / "summary.json").read_text())
    assert s["method"] == "descent" and s["solves"] == 6 and s["reason"] == "solve budget reached"
    assert json.loads((out / "run.json").read_text())["method"] == "descent"
    assert (out / "best.txt").is_file() and len((out / "history.csv").read_text().splitlines()) > 1
    # resume with a larger budget: the first 6 come from the checkpoint's cache, the known pattern is found
    assert main(base + ["--max-solves", "40", "--resume"]) == 0
    s = json.loads((out / "summary.json").read_text())
    assert 6 < s["solves"] <= 40
    from snagstudio.patterns import read_pattern

    assert read_pattern(out / "best.txt").sum() == 1 and read_pattern(out / "best.txt")[1, 1]
    # the paper's GA is one option away; a method that does not match the checkpoint is refused
    assert main(base + ["--method", "paper-ga", "--resume"]) == 2
    assert "of method 'descent', not 'paper-ga'" in capsys.readouterr().err
    ga = tmp_path / "ga"
    args = design_args(target3, ga, "--seed", "1", "--top", "1", "--method", "paper-ga", "--population", "6", "--max-solves", "12")
    assert main(args) == 0
    s = json.loads((ga / "summary.json").read_text())
    assert s["method"] == "paper-ga" and s["solves"] <= 12


def test_cli_design_refuses_bad_budgets_and_other_solver_versions(target3, tmp_path, capsys):
    from snagstudio.cli import main

    out = tmp_path / "run"
    base = design_args(target3, out)
    assert main(base + ["--max-solves", "0"]) == 2
    assert "--max-solves must be a positive integer, got 0" in capsys.readouterr().err
    assert main(base + ["--time-limit", "-3"]) == 2
    assert "--time-limit" in capsys.readouterr().err
    assert main(base + ["--method", "descent", "--population", "10"]) == 2
    assert "settings of --method paper-ga" in capsys.readouterr().err
    assert not out.exists()  # nothing written for bad input
    assert main(base + ["--max-solves", "4", "--top", "1"]) == 0
    capsys.readouterr()
    # a checkpoint made with another solver version: its cached values are not reused
    with np.load(out / "checkpoint.npz") as z:
        arrays = dict(z)
    meta = json.loads(str(arrays["meta"][()]))
    meta["fitness_version"] = "solver 1"
    arrays["meta"] = np.array(json.dumps(meta))
    np.savez(out / "checkpoint.npz", **arrays)
    before = (out / "history.csv").read_text()
    assert main(base + ["--max-solves", "10", "--resume"]) == 3  # an input file that cannot be used
    err = capsys.readouterr().err
    assert "checkpoint.npz" in err and "'solver 1'" in err and "'solver 2'" in err
    assert (out / "history.csv").read_text() == before  # nothing changed


def test_cli_design_refines_a_start_pattern_first(target3, tmp_path, capsys):
    # --start: the first pattern solved is the given one, it is kept in run.json's search options and the
    # checkpoint, and a resumed run keeps it; bad starts are refused before any folder is made
    from snagstudio.cli import main
    from solver.design.state import pack
    from solver.design.search import load_state

    start = tmp_path / "mine.txt"
    start.write_text("#..\n.#.\n...\n")
    out = tmp_path / "run"
    assert main(design_args(target3, out, "--start", str(start), "--max-solves", "3", "--top", "1")) == 0
    capsys.readouterr()
    with np.load(out / "checkpoint.npz") as z:
        state = load_state(dict(z))
    mine = np.zeros(9, bool)
    mine[[0, 4]] = True
    assert next(iter(state.cache)) == pack(mine)
    assert state.options.start == (0, 4)
    assert json.loads((out / "run.json").read_text())["search"]["start"] == [0, 4]
    assert main(design_args(target3, out, "--max-solves", "6", "--top", "1", "--resume")) == 0
    capsys.readouterr()
    with np.load(out / "checkpoint.npz") as z:
        assert load_state(dict(z)).options.start == (0, 4)

    (tmp_path / "wide.txt").write_text("#...\n....\n....\n")
    (tmp_path / "bad.txt").write_text("#x.\n...\n...\n")
    cases = [
        (["--start", str(tmp_path / "wide.txt")], 3, "wide.txt: snag pattern has shape (3, 4), the weave needs (3, 3)"),
        (["--start", str(tmp_path / "missing.txt")], 3, "missing.txt"),
        (["--start", str(tmp_path / "bad.txt")], 3, "bad.txt: line 1, column 2"),
        (["--start", str(start), "--method", "paper-ga"], 2, "--start is a setting of --method descent"),
    ]
    for extra, code, msg in cases:
        new = tmp_path / "new"
        assert main(design_args(target3, new, "--max-solves", "3", *extra)) == code, extra
        err = capsys.readouterr().err
        assert msg in err and len(err.strip().splitlines()) == 1, err
        assert not new.exists()
    assert main(design_args(target3, out, "--max-solves", "9", "--resume", "--start", str(start))) == 2
    assert "--start cannot change a resumed run" in capsys.readouterr().err


def test_cli_design_keeps_the_start_patterns_frame(tmp_path, capsys):
    # the target's own pattern given as --start, turned a quarter so that it is not its orbit's key: best.txt and
    # design.json give it back as given, not the turned image the search keys its cache by
    import trimesh

    from snagstudio.cli import main
    from snagstudio.patterns import format_pattern_text, read_pattern
    from solver.design.symmetry import weave_symmetries
    from solver.design.state import pack

    w = solver.sheet(3)
    theta = np.zeros(9, bool)
    theta[[0, 1]] = True
    V, F = known_target(theta, weave=w, rng=np.random.default_rng(2))
    trimesh.Trimesh(V, F, process=False).export(tmp_path / "t.ply")
    sym = weave_symmetries(w)
    images = [np.rot90(theta.reshape(3, 3), r) for r in range(4)]
    mine = next(g for g in images if pack(g.ravel()) != sym.canonical(g.ravel()[None])[0][0])
    (tmp_path / "mine.txt").write_text(format_pattern_text(mine))
    out = tmp_path / "run"
    assert main(design_args(tmp_path / "t.ply", out, "--start", str(tmp_path / "mine.txt"), "--max-solves", "2", "--top", "1")) == 0
    capsys.readouterr()
    np.testing.assert_array_equal(read_pattern(out / "best.txt"), mine)


def test_cli_time_limit_ends_cleanly(target3, tmp_path):
    from snagstudio.cli import main

    out = tmp_path / "run"
    assert main(design_args(target3, out, "--time-limit", "0.5", "--top", "1")) == 0
    s = json.loads((out / "summary.json").read_text())
    assert s["reason"] in ("time limit reached", "no unseen patterns left near the best")
    assert (out / "best.txt").is_file()


def test_landscape_descents_end_at_local_optima_of_single_flips():
    # benchmarks/landscape.py on a fitness whose every pattern is known: each descent must end where no single
    # flip improves (checked by brute force over the 16 flips), and the solves are the distinct orbits asked for
    from solver.design.symmetry import Symmetries, plane_transforms

    land = load_benchmark("landscape")
    rng = np.random.default_rng(3)
    table = rng.normal(size=2**16)
    probe = rng.random(16) < 0.4

    def image(cmap, theta):
        out = np.zeros_like(theta)
        out[cmap] = theta
        return out

    transforms = plane_transforms(solver.sheet(4, 4))
    turns = [t for t in transforms if any(np.array_equal(image(t[0], probe), np.rot90(probe.reshape(4, 4), r).ravel()) for r in (1, 2, 3))]
    assert len(turns) == 3
    sym = Symmetries(maps=turns, cell_maps=np.array([c for c, _ in transforms]))

    def key(theta):
        return sym.canonical(theta[None])[0][0]

    class Rugged:
        asked: set = set()

        def __call__(self, theta):
            k = key(theta)
            self.asked.add(k)
            # a value per orbit: every quarter turn of a pattern scores alike, as on a square sheet
            v = table[int.from_bytes(k, "big") % 2**16]
            return type("R", (), {"value": float(v)})()

    fit = Rugged()
    ends, solves = land.descents(fit, 16, 12, np.random.default_rng(0), key)
    assert len(ends) == 12 and solves == len(fit.asked)
    for fx, x in ends:
        assert fx == fit(x).value
        for i in range(16):
            c = x.copy()
            c[i] = ~c[i]
            assert fit(c).value >= fx - 1e-9
    turned = [x for _, x in ends if not any(np.array_equal(image(c, x), x) for c, _ in transforms)]
    x = turned[0]
    assert key(np.rot90(x.reshape(4, 4)).ravel()) == key(x)


def test_basin_counts_descents_that_return_to_the_known_pattern():
    # benchmarks/basin.py on fitnesses whose descents are known without the search: L = Hamming distance d to the
    # known pattern (every descent returns to it), and a deceptive L = 10 - min(d, 5) away from it, 0 at it (only a
    # descent one flip away returns: from two flips away every single flip toward it makes L worse)
    basin = load_benchmark("basin")
    w = solver.sheet(4, 4)
    known = np.zeros(16, bool)
    known[[1, 6, 9, 14]] = True
    rng = np.random.default_rng(0)
    for k in (1, 2, 3):
        for kind in ("removed", "added"):
            x = basin.perturbed(known, k, kind, rng)
            assert int((x ^ known).sum()) == k
            assert (x <= known).all() if kind == "removed" else (x >= known).all()

    def distance(theta):
        return float(np.sum(np.asarray(theta, bool) ^ known))

    def deceptive(theta):
        d = distance(theta)
        return 0.0 if d == 0 else 10.0 - min(d, 5.0)

    for fit, expect in ((distance, {1: 3, 2: 3}), (deceptive, {1: 3, 2: 0})):
        rows, solves = basin.basin(fit, w, known, (1, 2), 3, np.random.default_rng(1))
        assert [(r["kind"], r["k"]) for r in rows] == [("removed", 1), ("removed", 2), ("added", 1), ("added", 2)]
        assert all(r["found"] == expect[r["k"]] and r["descents"] == 3 and r["median solves"] > 1 for r in rows), rows
        assert 0 < solves <= 2**16


def test_known_found_counts_a_quarter_turn_of_the_known_pattern(target3):
    # the search returns the best pattern in whatever frame it asked for it; a quarter turn of the known
    # pattern scores alike on a square sheet and counts as found; its mirror image and a shifted copy do not
    import trimesh

    from solver.design.fitness import SnagFitness

    recovery = load_benchmark("recovery")
    mesh = trimesh.load(target3, process=False)
    fit = SnagFitness(np.asarray(mesh.vertices), np.asarray(mesh.faces), solver.sheet(3))
    known = np.zeros((3, 3), bool)
    known[0, [0, 1]] = True
    assert recovery._same_orbit(fit, known.ravel(), known.ravel())
    assert recovery._same_orbit(fit, known.ravel(), np.rot90(known).ravel())
    assert not recovery._same_orbit(fit, known.ravel(), known[:, ::-1].ravel())  # a mirror image
    assert not recovery._same_orbit(fit, known.ravel(), np.roll(known, 1, axis=0).ravel())
    # a mirror-symmetric pattern keeps its own cache key (Symmetries.canonical), but its quarter turn is still
    # the same design turned
    diagonal = np.eye(3, dtype=bool)
    diagonal[2, 2] = False
    assert recovery._same_orbit(fit, diagonal.ravel(), np.rot90(diagonal).ravel())


def test_a_saved_target_reads_back_as_it_was_built(tmp_path):
    # benchmarks/basin.py and landscape.py read the targets recovery.py wrote: the same pattern, and a fitness
    # on which that pattern fits to about the target noise
    recovery = load_benchmark("recovery")
    (built,) = recovery.build_targets([("7x7", 1)], tmp_path)
    fit, weave, known = recovery.saved_target(built["name"], tmp_path)
    assert weave.n_cells == 49 and np.array_equal(known, built["theta"])
    assert fit(known).value - fit.lam * known.sum() < 4 * NOISE**2


def test_other_target_sets_keep_to_their_layouts_and_snag_counts(tmp_path):
    # --layouts scattered --min-snags 4 --target-seed S: a set of scattered targets only, none with fewer
    # snags, and another seed another set; the default set's first targets are unchanged by a longer set
    recovery = load_benchmark("recovery")
    nb = recovery.cell_neighbours(solver.sheet(7, 7))
    made = recovery.build_targets([("7x7", 5)], tmp_path / "a", seed=7, layouts=("scattered",), min_snags=4)
    assert [t["layout"] for t in made] == ["scattered"] * 5 and all(t["theta"].sum() >= 4 for t in made)
    for t in made:  # no two snags share a corner
        cells = np.flatnonzero(t["theta"])
        assert not any(set(nb[c]) & set(cells) for c in cells)
    other = recovery.build_targets([("7x7", 2)], tmp_path / "b", seed=8, layouts=("scattered",), min_snags=4)
    assert not np.array_equal(other[0]["theta"], made[0]["theta"])
    first = recovery.build_targets([("7x7", 2)], tmp_path / "c")
    longer = recovery.build_targets([("7x7", 5)], tmp_path / "d")
    assert all(np.array_equal(a["theta"], b["theta"]) for a, b in zip(first, longer))
    assert [t["layout"] for t in longer] == ["single", "block", "strip", "scattered", "single"]
