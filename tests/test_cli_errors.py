"""Every class of bad input to the ``snagstudio`` command, run as a real subprocess: one line on
stderr naming the file, option or value, the documented exit code (docs/cli.md), no traceback, and
no file made, left behind or changed."""

from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]

USAGE, INPUT, OUTPUT, SOLVER = 2, 3, 4, 1


def cli(*args, cwd, env_extra=None, timeout=300, **kw):
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(REPO)] + ([env["PYTHONPATH"]] if env.get("PYTHONPATH") else []))
    env.update(env_extra or {})
    return subprocess.run(
        [sys.executable, "-m", "snagstudio", *map(str, args)], cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout, **kw
    )


def snapshot(folder: Path) -> dict:
    """Every file and folder under ``folder`` (hidden ones too) with its content hash."""
    out = {}
    for p in sorted(folder.rglob("*")):
        rel = str(p.relative_to(folder))
        out[rel] = hashlib.sha256(p.read_bytes()).hexdigest() if p.is_file() else "dir"
    return out


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """A folder with a 5x5 pattern, a 3x3 target mesh, design files and broken inputs."""
    import solver
    import trimesh

    from snagstudio.export import write_shape

    d = tmp_path_factory.mktemp("inputs")
    (d / "p.txt").write_text(".....\n.....\n..#..\n.....\n.....\n")
    shape = solver.solve(np.array([[0, 0, 0], [0, 1, 0], [0, 0, 0]], bool), preset="preview")
    write_shape(shape, d / "t3.ply")
    mesh = trimesh.load(d / "t3.ply", process=False)
    trimesh.Trimesh(mesh.vertices, mesh.faces, process=False).export(d / "t3.stl")
    data = (d / "t3.ply").read_bytes()
    (d / "cut.ply").write_bytes(data[: len(data) // 2])
    # an ASCII PLY whose second face uses a vertex that does not exist
    (d / "badface.ply").write_text(
        "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
        "property float z\nelement face 2\nproperty list uchar int vertex_indices\n"
        "end_header\n0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n3 0 1 7\n"
    )
    (d / "folder.ply").mkdir()
    design = {
        "format": "snagstudio-design",
        "version": 1,
        "name": "soft",
        "weave": {"kind": "sheet", "M": 5, "N": 5},
        "material": {"E": 1550.0},
        "pattern": {"rows": [".....", ".....", "..#..", ".....", "....."]},
        "solver": {"preset": "preview"},
    }
    (d / "soft.json").write_text(json.dumps(design))
    (d / "huge.json").write_text(json.dumps({**design, "weave": {"kind": "sheet", "M": 100000}, "pattern": {"cells": [0]}}))
    (d / "big.json").write_text(json.dumps({**design, "weave": {"kind": "sheet", "M": 200, "N": 200}, "pattern": {"cells": [0]}}))
    (d / "latin1.txt").write_bytes(b"..\xe9\n...\n")
    (d / "badchar.txt").write_text("..x\n...\n")
    (d / "bom.txt").write_bytes("\ufeff.....\n.....\n..#..\n.....\n.....\n".encode("utf-8"))
    (d / "a-file").write_text("x")
    # a fake 'distributed' package: as if the dist extra were not installed
    fake = d / "no-dask"
    fake.mkdir()
    (fake / "distributed.py").write_text("raise ModuleNotFoundError(\"No module named 'distributed'\")\n")
    return d


def check_error(res, code, *words):
    err = res.stderr.strip()
    assert res.returncode == code, (res.returncode, res.stderr)
    assert "Traceback" not in res.stderr, res.stderr
    lines = err.splitlines()
    # one error line, the last; a line before it can only be progress ("solving ...")
    assert [ln for ln in lines if "error" in ln.lower()] == lines[-1:], err
    assert lines[-1].startswith("snagstudio") and ": error: " in lines[-1], err
    assert len(lines) <= 2, err
    for w in words:
        assert w in lines[-1], (w, err)


def work_dir(files, tmp_path):
    """A copy of the inputs (symlinks) in a fresh folder, so a test sees only what it made."""
    for p in files.iterdir():
        (tmp_path / p.name).symlink_to(p, target_is_directory=p.is_dir())
    return tmp_path


# (arguments, exit code, words the one line must hold); run in a copy of the inputs folder
SOLVE_ERRORS = [
    (["solve", "missing.txt", "--out", "x.ply"], INPUT, ["missing.txt", "no such file"]),
    (["solve", "folder.ply", "--out", "x.ply"], INPUT, ["folder.ply", "folder"]),
    (["solve", "latin1.txt", "--out", "x.ply"], INPUT, ["latin1.txt", "UTF-8"]),
    (["solve", "badchar.txt", "--out", "x.ply"], INPUT, ["badchar.txt", "line 1, column 3"]),
    (["solve", "huge.json", "--out", "x.ply"], INPUT, ["huge.json", "cells"]),
    (["solve", "big.json", "--out", "x.ply"], USAGE, ["40000 cells", "--max-cells 40000"]),
    (["solve", "p.txt", "--out", "folder.ply"], OUTPUT, ["folder.ply", "is a folder"]),
    (["solve", "p.txt", "--out", "a-file/x.ply"], OUTPUT, ["a-file/x.ply"]),
    (["solve", "p.txt", "--out", "x.docx"], USAGE, ["x.docx", "suffix"]),
    (["solve", "p.txt", "--out", "x.ply", "--t", "-1"], USAGE, ["--t"]),
    (["solve", "p.txt", "--out", "x.ply", "--E", "nan"], USAGE, ["--E", "nan"]),
    (["solve", "p.txt", "--out", "x.ply", "--preset", "bogus"], USAGE, ["--preset", "bogus"]),
    (["solve", "p.txt", "--out", "x.ply", "--max-cells", "0"], USAGE, ["--max-cells"]),
    (["solve", "p.txt", "--out", "x.ply", "--weave", "cone:3"], INPUT, ["p.txt", "(27,)", "cone:3"]),
    (["solve", "t3.ply", "--out", "x.ply"], INPUT, ["t3.ply"]),
]


@pytest.mark.parametrize("args, code, words", SOLVE_ERRORS, ids=[" ".join(a[:2] + a[3:]) for a, _, _ in SOLVE_ERRORS])
def test_solve_errors(files, tmp_path, args, code, words):
    d = work_dir(files, tmp_path)
    before = snapshot(d)
    check_error(cli(*args, cwd=d), code, *words)
    assert snapshot(d) == before


def test_solve_output_in_an_unwritable_place_names_the_path(files, tmp_path):
    # /proc/self is a folder nobody (not even root) can create files in
    res = cli("solve", files / "p.txt", "--out", "/proc/self/x.ply", "--preset", "preview", "--quiet", cwd=tmp_path)
    check_error(res, OUTPUT, "/proc/self/x.ply")
    assert ".tmp" not in res.stderr
    assert list(tmp_path.iterdir()) == []


DESIGN_ERRORS = [
    (["--target", "t3.ply", "--size", "3x3", "--top", "-1"], USAGE, ["--top", "-1"]),
    (["--target", "t3.ply", "--size", "1x1"], USAGE, ["1x1", "--size 3x3"]),
    (["--target", "t3.ply", "--size", "3by3"], USAGE, ["--size", "3by3"]),
    (["--target", "folder.ply", "--size", "3x3"], INPUT, ["folder.ply", "folder"]),
    (["--target", "missing.ply", "--size", "3x3"], INPUT, ["missing.ply"]),
    (["--target", "cut.ply", "--size", "3x3"], INPUT, ["cut.ply", "cut short"]),
    (["--target", "badface.ply", "--size", "3x3"], INPUT, ["badface.ply", "face 1", "vertex 7"]),
    (["--target", "t3.ply", "--size", "3x3", "--final-preset", "bogus"], USAGE, ["--final-preset", "bogus"]),
    (["--target", "t3.ply", "--size", "3x3", "--workers", "-1"], USAGE, ["--workers", "-1"]),
    (["--target", "t3.ply", "--size", "3x3", "--seed", "-1"], USAGE, ["--seed", "-1"]),
    (["--target", "t3.ply", "--size", "3x3", "--population", "0"], USAGE, ["--population", "0"]),
    (["--target", "t3.ply", "--size", "3x3", "--lam", "inf"], USAGE, ["--lam", "inf"]),
    (["--target", "t3.ply", "--size", "3x3", "--E", "-5"], USAGE, ["--E"]),
    (["--target", "t3.ply", "--size", "70x70"], USAGE, ["4900 cells", "--max-cells 4900"]),
    (["--target", "t3.ply", "--weave", "huge.json"], INPUT, ["huge.json"]),
    (["--size", "3x3"], USAGE, ["--target"]),
    (["--target", "t3.ply", "--size", "3x3", "--resume"], INPUT, ["--resume", "checkpoint"]),
]


@pytest.mark.parametrize("args, code, words", DESIGN_ERRORS, ids=[" ".join(a) for a, _, _ in DESIGN_ERRORS])
def test_design_errors(files, tmp_path, args, code, words):
    d = work_dir(files, tmp_path)
    before = snapshot(d)
    check_error(cli("design", *args, "--out", "run", "--quiet", cwd=d), code, *words)
    assert snapshot(d) == before  # no run folder, no run.json


def test_design_output_that_is_a_file_and_dask_without_its_extra(files, tmp_path):
    d = work_dir(files, tmp_path)
    before = snapshot(d)
    check_error(cli("design", "--target", "t3.ply", "--size", "3x3", "--out", "a-file", cwd=d), OUTPUT, "a-file")
    res = cli(
        "design",
        "--target",
        "t3.ply",
        "--size",
        "3x3",
        "--out",
        "run",
        "--dask",
        "tcp://127.0.0.1:9",
        cwd=d,
        env_extra={"PYTHONPATH": f"{files / 'no-dask'}{os.pathsep}{REPO}"},
    )
    check_error(res, USAGE, "--dask", "snagstudio[dist]")
    check_error(cli("scaling", "--out", "a-file", "--panels", "a", "--m-values", "5", "--N", "3", cwd=d), OUTPUT, "a-file")
    assert snapshot(d) == before


def test_export_errors(files, tmp_path):
    d = work_dir(files, tmp_path)
    before = snapshot(d)
    check_error(cli("export", "missing.json", "--out", "ex", cwd=d), INPUT, "missing.json")
    check_error(cli("export", "soft.json", "--out", "a-file", cwd=d), OUTPUT, "a-file")
    check_error(cli("export", "soft.json", "--out", "ex", "--shape-formats", "docx", cwd=d), USAGE, "docx")
    check_error(cli("export", "soft.json", "--out", "ex", "--preset", "bogus", cwd=d), USAGE, "bogus")
    check_error(cli("export", "big.json", "--out", "ex", cwd=d), USAGE, "--max-cells")
    assert snapshot(d) == before


def test_argparse_errors_are_one_line(files, tmp_path):
    check_error(cli("solve", cwd=tmp_path), USAGE, "pattern")
    check_error(cli("bogus-command", cwd=tmp_path), USAGE, "bogus-command")
    check_error(cli("design", "--target", "x", "--out", "y", "--size", "3", "--weave", "cone:3", cwd=tmp_path), USAGE, "--weave")
    assert list(tmp_path.iterdir()) == []


def test_version_and_python_m(tmp_path):
    from snagstudio import __version__

    res = cli("--version", cwd=tmp_path)
    assert res.returncode == 0 and res.stdout.strip() == f"snagstudio {__version__}"
    res = cli("--help", cwd=tmp_path)
    assert res.returncode == 0 and "exit codes" in res.stdout
    res = cli("solve", "--help", cwd=tmp_path)
    assert "MPa" in res.stdout and "final, preview, reference" in res.stdout and "--max-cells" in res.stdout


def test_bom_pattern_and_broken_pipe(files, tmp_path):
    # a UTF-8 BOM (Windows editors) is not a cell
    res = cli("solve", files / "bom.txt", "--out", tmp_path / "bom.npz", "--preset", "preview", "--quiet", cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    assert json.loads(res.stdout)["snag_cells"] == 1
    # the reader goes away before the report is printed (``| head -0``): no traceback, no noise
    env = dict(os.environ, PYTHONPATH=str(REPO))
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "snagstudio",
            "solve",
            str(files / "p.txt"),
            "--out",
            str(tmp_path / "pipe.npz"),
            "--preset",
            "preview",
            "--quiet",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        env=env,
        cwd=tmp_path,
    )
    proc.stdout.close()
    err = proc.stderr.read().decode()
    assert proc.wait(timeout=300) == 141, err
    assert err == ""
    assert (tmp_path / "pipe.npz").is_file()


def test_solve_honours_the_design_files_material_and_preset(files, tmp_path):
    """E = 1550 MPa in the design: the solve reports and uses it (half Mylar's bending energy) and its
    preset; a command-line option replaces one field of the design's material."""
    res = cli("solve", files / "soft.json", "--out", tmp_path / "soft.npz", "--quiet", cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    soft = json.loads(res.stdout)
    assert soft["material"]["E"] == 1550.0 and soft["preset"] == "preview"
    res = cli("solve", files / "soft.json", "--out", tmp_path / "stiff.npz", "--quiet", "--E", "3100", cwd=tmp_path)
    stiff = json.loads(res.stdout)
    assert stiff["material"]["E"] == 3100.0
    # the same geometry with twice the modulus: twice the energy (energy is linear in E at fixed shape)
    assert stiff["energy_Nmm"] == pytest.approx(2 * soft["energy_Nmm"], rel=0.02)


@pytest.mark.slow
def test_a_failed_solve_writes_nothing(files, tmp_path):
    """Solver failure (exit 1): export and solve write nothing and say how to get the sheet anyway."""
    fail = tmp_path / "fail-solver"
    fail.mkdir()
    (fail / "sitecustomize.py").write_text(
        "import solver\n"
        "def _fail(*a, **k):\n"
        "    raise solver.SolverError('self-morphing did not converge', {'reason': 'test'})\n"
        "solver.solve = _fail\n"
    )
    env = {"PYTHONPATH": f"{fail}{os.pathsep}{REPO}"}
    (tmp_path / "w").mkdir()
    d = work_dir(files, tmp_path / "w")
    before = snapshot(d)
    res = cli("export", "soft.json", "--out", "ex", cwd=d, env_extra=env)
    check_error(res, SOLVER, "soft", "did not converge", "--no-solve")
    res = cli("solve", "soft.json", "--out", "x.ply", "--quiet", cwd=d, env_extra=env)
    check_error(res, SOLVER, "did not converge")
    assert snapshot(d) == before
    # an existing export folder is left exactly as it was
    assert cli("export", "soft.json", "--out", "ex", "--no-solve", cwd=d).returncode == 0
    before = snapshot(d)
    check_error(cli("export", "soft.json", "--out", "ex", cwd=d, env_extra=env), SOLVER, "did not converge")
    assert snapshot(d) == before


@pytest.mark.slow
def test_export_into_a_used_folder_leaves_no_stale_files(files, tmp_path):
    d = work_dir(files, tmp_path)
    first = cli("export", "soft.json", "--out", "ex", "--shape-formats", "ply,glb", cwd=d)
    assert first.returncode == 0, first.stderr
    assert {"rest-shape.glb", "smoothed.ply", "fabrication.pdf"} <= {p.name for p in (d / "ex").iterdir()}
    (d / "ex" / "deviation.csv").write_text("node\n")  # an export name, but no export wrote it: refused
    (d / "ex" / "notes.md").write_text("mine")  # not an export file: kept
    small = d / "small.txt"
    small.write_text("...\n.#.\n...\n")
    before = snapshot(d)
    check_error(cli("export", small, "--out", "ex", "--shape-formats", "ply", cwd=d), OUTPUT, "deviation.csv", "--overwrite")
    assert snapshot(d) == before
    res = cli("export", small, "--out", "ex", "--shape-formats", "ply", "--overwrite", cwd=d)
    assert res.returncode == 0, res.stderr
    listed = {Path(line).name for line in res.stdout.split()}
    names = {p.name for p in (d / "ex").iterdir()}
    assert names == listed | {"notes.md", ".snagstudio-files.json"}, names ^ (listed | {"notes.md", ".snagstudio-files.json"})
    assert "rest-shape.glb" not in names and "deviation.csv" not in names and "rest-shape.ply" in names
    assert "removed" in res.stderr and "deviation.csv" in res.stderr and "rest-shape.glb" in res.stderr
    assert "small" in (d / "ex" / "design.json").read_text()
    # an all-snag design fails before anything is written
    (d / "all.txt").write_text("###\n###\n###\n")
    before = snapshot(d)
    res = cli("export", "all.txt", "--out", "ex", cwd=d)
    assert res.returncode != 0 and "Traceback" not in res.stderr and "snag" in res.stderr
    assert snapshot(d) == before


def test_docs_list_every_exit_code():
    from snagstudio import errors

    codes = {v for k, v in vars(errors).items() if k.startswith("EXIT_")}
    text = (REPO / "docs" / "cli.md").read_text()
    assert codes and all(f"| {c} |" in text for c in codes), codes


def test_solve_shows_progress_on_a_terminal(tmp_path):
    """On a terminal, solve shows the elapsed time and Newton iterations while it runs; --quiet and a
    pipe show nothing."""
    import pty
    import select

    p = np.zeros((30, 30), bool)
    p[5, 5] = p[10, 12] = p[20, 20] = p[15, 25] = True
    (tmp_path / "p30.txt").write_text("\n".join("".join("#" if v else "." for v in r) for r in p) + "\n")
    env = dict(os.environ, PYTHONPATH=str(REPO))

    def run(*extra):
        master, slave = pty.openpty()
        proc = subprocess.Popen(
            [sys.executable, "-m", "snagstudio", "solve", "p30.txt", "--out", "x.npz", *extra],
            cwd=tmp_path,
            env=env,
            stdout=subprocess.PIPE,
            stderr=slave,
        )
        os.close(slave)
        seen = b""
        while True:
            r, _, _ = select.select([master], [], [], 1.0)
            if r:
                try:
                    chunk = os.read(master, 4096)
                except OSError:  # the terminal closed with the process
                    break
                if not chunk:
                    break
                seen += chunk
            elif proc.poll() is not None:
                break
        proc.wait(timeout=300)
        os.close(master)
        assert proc.returncode == 0
        return seen.decode(errors="replace")

    shown = run()
    assert "solving 900 cells (final)" in shown and "Newton iterations" in shown
    assert "Newton" not in run("--quiet")


@pytest.mark.slow
def test_design_weave_file_keeps_its_case_and_material(files, tmp_path):
    """--weave Soft.JSON: the file is found as spelled and its material (E = 1550 MPa) is the run's."""
    (tmp_path / "Soft.JSON").write_bytes((files / "soft.json").read_bytes())
    res = cli(
        "design",
        "--target",
        files / "t3.ply",
        "--weave",
        "Soft.JSON",
        "--out",
        "run",
        "--population",
        "4",
        "--generations",
        "1",
        "--workers",
        "1",
        "--top",
        "1",
        "--preset",
        "preview",
        "--final-preset",
        "preview",
        cwd=tmp_path,
    )
    assert res.returncode == 0, res.stderr
    # the progress bar counts the generations asked for (after the initial one), not one more
    assert "1/1 [" in res.stderr and "/2 [" not in res.stderr and "2/1" not in res.stderr, res.stderr
    run = json.loads((tmp_path / "run" / "run.json").read_text())
    assert run["material"]["E"] == 1550.0 and run["n_cells"] == 25
    assert run["ga"]["max_generations"] == 1 and run["final_preset"] == "preview"
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["generations"] == 1


@pytest.mark.slow
def test_design_resume_with_a_broken_checkpoint_or_run_file(files, tmp_path):
    """A checkpoint that is not an npz, one of another weave, and a run.json that is not JSON: one line
    naming the file (exit 3), nothing changed; an --out that cannot be made is exit 4."""
    from solver.design.state import GAOptions, GAState

    d = work_dir(files, tmp_path)
    run = d / "run"
    run.mkdir()
    (run / "checkpoint.npz").write_text("garbage")
    (run / "run.json").write_text(json.dumps({"target": "t3.ply", "size": [3, 3], "weave": "sheet:3x3"}))
    before = snapshot(d)
    check_error(cli("design", "--resume", "--out", "run", cwd=d), INPUT, "checkpoint.npz", "not an .npz")
    assert snapshot(d) == before
    opts = GAOptions(population_size=4, max_generations=2, elite_count=1, n_seeded=2)
    state = GAState(
        options=opts,
        n_genes=5,
        generation=0,
        population=np.zeros((4, 5), bool),
        scores=np.zeros(4),
        rng_state=np.random.default_rng(0).bit_generator.state,
        history={k: [0] for k in ("generation", "best", "mean", "evaluations", "requests", "time")},
        cache={},
        failures={},
        best_theta=np.zeros(5, bool),
        best_score=0.0,
    )
    np.savez(run / "checkpoint.npz", **state.to_arrays())
    before = snapshot(d)
    check_error(cli("design", "--resume", "--out", "run", cwd=d), INPUT, "checkpoint", "5 cells")
    assert snapshot(d) == before
    (run / "run.json").write_text("{")
    before = snapshot(d)
    check_error(cli("design", "--resume", "--out", "run", cwd=d), INPUT, "run.json")
    assert snapshot(d) == before
    check_error(cli("design", "--target", "t3.ply", "--size", "3x3", "--out", "/proc/self/run", cwd=d), OUTPUT, "/proc/self/run")
    assert snapshot(d) == before
