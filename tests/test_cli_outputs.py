"""Where the ``snagstudio`` commands write, run as real subprocesses from a fresh folder: an output that
would replace an input is refused, an output path that cannot be written is refused before any solve,
an interrupted command leaves no file, and every option is checked with the documented exit code
(docs/cli.md) before anything happens."""

from __future__ import annotations

import json
import os
import select
import signal
import subprocess
import sys
import time

import pytest
from test_cli_errors import INPUT, OUTPUT, USAGE, REPO, check_error, cli, snapshot

DESIGN = {
    "format": "snagstudio-design",
    "version": 1,
    "name": "soft",
    "weave": {"kind": "sheet", "M": 5, "N": 5},
    "pattern": {"rows": [".....", ".....", "..#..", ".....", "....."]},
    "solver": {"preset": "preview"},
    "notes": "the user's own notes",
}
PATTERN = ".....\n.....\n..#..\n.....\n.....\n"


@pytest.fixture
def folder(tmp_path):
    """A fresh folder with a design file, a text pattern and a file that is not a folder."""
    (tmp_path / "design.json").write_text(json.dumps(DESIGN))
    (tmp_path / "p.txt").write_text(PATTERN)
    (tmp_path / "a-file").write_text("x")
    return tmp_path


@pytest.mark.parametrize("name", ["design.json", "pattern.txt"])
def test_export_into_the_inputs_own_folder_is_refused(folder, name):
    """``export design.json --out .`` would replace design.json (and ``export pattern.txt --out .``
    pattern.txt) with the export's copy: refused, the input untouched."""
    if name != "design.json":
        (folder / "design.json").unlink()
        (folder / name).write_text(PATTERN)
    before = snapshot(folder)
    check_error(cli("export", name, "--out", ".", "--no-solve", cwd=folder), OUTPUT, "--out .", name)
    assert snapshot(folder) == before
    # through a symlinked folder too
    (folder / "link").symlink_to(folder, target_is_directory=True)
    check_error(cli("export", name, "--out", "link", "--no-solve", cwd=folder), OUTPUT, name)
    (folder / "link").unlink()
    assert snapshot(folder) == before
    # another folder is fine
    res = cli("export", name, "--out", "ex", "--no-solve", cwd=folder)
    assert res.returncode == 0, res.stderr
    assert (folder / "ex" / "design.json").is_file() and (folder / "ex" / "pattern.txt").is_file()
    assert {k: v for k, v in snapshot(folder).items() if not k.startswith("ex")} == before


def test_export_that_would_remove_or_replace_the_designs_target_is_refused(folder):
    """A design whose target is ``smoothed.ply`` beside it: an export there would overwrite the target
    with its own smoothed surface."""
    import numpy as np
    import solver

    from snagstudio.export import write_shape

    write_shape(solver.solve(np.array([[0, 0, 0], [0, 1, 0], [0, 0, 0]], bool), preset="preview"), folder / "smoothed.ply")
    (folder / "mine.json").write_text(json.dumps({**DESIGN, "target": {"path": "smoothed.ply"}}))
    (folder / "design.json").unlink()
    before = snapshot(folder)
    check_error(cli("export", "mine.json", "--out", ".", "--no-solve", cwd=folder), OUTPUT, "smoothed.ply")
    assert snapshot(folder) == before


def test_export_checks_its_output_folder_before_the_solve(folder):
    """An --out inside a file, or in a folder that takes no files: refused at once (no 'solving' line)."""
    before = snapshot(folder)
    for out, words in (("a-file/sub", ["a-file/sub", "a-file is a file"]), ("/proc/self/ex", ["/proc/self/ex"]), ("a-file", ["a-file"])):
        res = cli("export", "design.json", "--out", out, cwd=folder)
        check_error(res, OUTPUT, *words)
        assert "solving" not in res.stderr, res.stderr
    check_error(cli("export", "design.json", "--out", "", cwd=folder), USAGE, "--out", "empty")
    assert snapshot(folder) == before


def test_solve_output_paths(folder):
    before = snapshot(folder)
    # a parent that is a file is named as such (not "does not exist")
    check_error(cli("solve", "p.txt", "--out", "a-file/x.ply", cwd=folder), OUTPUT, "a-file is a file")
    # a folder is named as a folder, not as a file without a suffix
    (folder / "shapes").mkdir()
    before = snapshot(folder)
    check_error(cli("solve", "p.txt", "--out", "shapes", cwd=folder), OUTPUT, "shapes is a folder")
    check_error(cli("solve", "p.txt", "--out", "", cwd=folder), USAGE, "--out", "empty")
    # a text pattern that happens to be called .ply is not replaced by its own rest shape
    (folder / "p.ply").write_text(PATTERN)
    before = snapshot(folder)
    check_error(cli("solve", "p.ply", "--out", "p.ply", "--quiet", cwd=folder), OUTPUT, "p.ply")
    assert snapshot(folder) == before


APP_ERRORS = [
    (["--port", "99999"], USAGE, ["--port", "99999"]),
    (["--port", "-1"], USAGE, ["--port", "-1"]),
    (["--target", "t.ply", "--no-target"], USAGE, ["--no-target", "--target"]),
    (["--design", "design.json", "--resume"], USAGE, ["--resume", "--design"]),
    (["--resume", "--no-autosave"], USAGE, ["--resume", "--no-autosave"]),
    (["--autosave", "a.json", "--no-autosave"], USAGE, ["--no-autosave", "--autosave"]),
    (["--design", "missing.json"], INPUT, ["missing.json", "does not exist"]),
    (["--design", "p.txt"], INPUT, ["p.txt", "not valid JSON"]),
    (["--target", "missing.ply"], INPUT, ["--target missing.ply", "does not exist"]),
    (["--autosave", "."], OUTPUT, ["--autosave", "is a folder"]),
]


@pytest.mark.parametrize("args, code, words", APP_ERRORS, ids=[" ".join(a) for a, _, _ in APP_ERRORS])
def test_app_options_are_checked_before_it_starts(folder, args, code, words):
    before = snapshot(folder)
    # a check that let one through would start the server: the timeout fails the test then
    check_error(cli("app", *args, cwd=folder, timeout=60), code, *words)
    assert snapshot(folder) == before


@pytest.fixture(scope="module")
def target(tmp_path_factory):
    import numpy as np
    import solver

    from snagstudio.export import write_shape

    d = tmp_path_factory.mktemp("target")
    write_shape(solver.solve(np.array([[0, 0, 0], [0, 1, 0], [0, 0, 0]], bool), preset="preview"), d / "t3.ply")
    return d / "t3.ply"


SMALL_DESIGN = [
    "--size",
    "3x3",
    "--quiet",
    "--workers",
    "1",
    "--max-solves",
    "2",
    "--preset",
    "preview",
    "--final-preset",
    "preview",
    "--top",
    "1",
]
"""A design run of two solves of a 3 x 3 sheet, a few seconds."""

DESIGN_ERRORS = [
    (["--size", ""], USAGE, ["--size", "''"]),
    (["--size", "3x3", "--resume", "--overwrite"], USAGE, ["--overwrite", "--resume"]),
    (["--size", "3x3", "--max-solves", "0"], USAGE, ["--max-solves", "0"]),
    (["--size", "3x3", "--time-limit", "nan"], USAGE, ["--time-limit", "nan"]),
    (["--size", "3x3", "--time-limit", "0"], USAGE, ["--time-limit", "0"]),
]


@pytest.mark.parametrize("args, code, words", DESIGN_ERRORS, ids=[" ".join(a) for a, _, _ in DESIGN_ERRORS])
def test_design_options(folder, target, args, code, words):
    before = snapshot(folder)
    check_error(cli("design", "--target", target, *args, "--out", "run", "--quiet", cwd=folder), code, *words)
    assert snapshot(folder) == before


def test_design_does_not_replace_its_target(folder, target):
    """``--target run/best_shape.ply --out run`` (designing toward an earlier run's result, in its own
    folder): the run would delete and rewrite its own target; refused."""
    run = folder / "run"
    run.mkdir()
    (run / "best_shape.ply").write_bytes(target.read_bytes())
    before = snapshot(folder)
    res = cli("design", "--target", "run/best_shape.ply", "--out", "run", *SMALL_DESIGN, cwd=folder)
    check_error(res, OUTPUT, "--out run", "best_shape.ply")
    assert snapshot(folder) == before


SCALING = ["scaling", "--panels", "a", "--N", "3", "--m-values", "5", "--workers", "1", "--quiet", "--preset", "preview"]
"""A one-run study (a 5 x 5 sheet), a second or so."""


@pytest.mark.parametrize(
    "args, code, words",
    [
        (["--panels", ""], USAGE, ["--panels"]),
        (["--fit-min-ratio", "nan"], USAGE, ["--fit-min-ratio", "nan"]),
        (["--fit-min-ratio", "-1"], USAGE, ["--fit-min-ratio", "-1"]),
        (["--m-max", "-3"], USAGE, ["--m-max", "-3"]),
        (["--m-fixed", "0"], USAGE, ["--m-fixed", "0"]),
        (["--t-factors", "1,x"], USAGE, ["--t-factors", "1,x"]),
        (["--preset", "bogus"], USAGE, ["--preset", "bogus"]),
        (["--out", "/proc/self/sc"], OUTPUT, ["/proc/self/sc"]),
        (["--out", "a-file/sc"], OUTPUT, ["a-file is a file"]),
        (["--from-csv", "binary.csv"], INPUT, ["binary.csv", "UTF-8"]),
    ],
    ids=lambda v: " ".join(v) if isinstance(v, list) else "",
)
def test_scaling_options(folder, args, code, words):
    (folder / "binary.csv").write_bytes(b"M,N\n\xff\xfe\n")
    before = snapshot(folder)
    out = [] if "--out" in args else ["--out", "sc"]
    check_error(cli(*SCALING, *args, *out, cwd=folder), code, *words)
    assert snapshot(folder) == before


def test_scaling_writes_into_scaling_in_the_current_folder_by_default(folder):
    """Without --out the study goes to ./scaling (as --help says), not to a docs/ tree made in whatever
    folder the command runs in."""
    from snagstudio.cli import build_parser

    sub = next(a for a in build_parser()._actions if a.dest == "command")
    out = next(a for a in sub.choices["scaling"]._actions if a.dest == "out")
    assert out.default == "scaling" and "default: scaling, in the current folder" in out.help
    before = snapshot(folder)
    res = cli(*SCALING, cwd=folder)
    assert res.returncode == 0, res.stderr
    assert "-> scaling:" in res.stdout
    new = {k for k in snapshot(folder) if k not in before}
    assert {"scaling", "scaling/runs.csv", "scaling/slopes.md"} <= new
    assert all(k.startswith("scaling") for k in new), new


def start(args, folder) -> subprocess.Popen:
    """``snagstudio ARGS`` in ``folder`` as its own process group, stdout and stderr piped."""
    env = dict(os.environ, PYTHONPATH=str(REPO))
    return subprocess.Popen(
        [sys.executable, "-m", "snagstudio", *map(str, args)],
        cwd=folder,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        start_new_session=True,
    )


def _interrupt_when(proc, text: str, sig, timeout: float = 120) -> str:
    """Read the command's stderr until ``text`` shows, then send ``sig`` to its process group."""
    seen = b""
    t0 = time.monotonic()
    while text.encode() not in seen:
        assert time.monotonic() - t0 < timeout, seen
        r, _, _ = select.select([proc.stderr], [], [], 1.0)
        if r:
            chunk = os.read(proc.stderr.fileno(), 4096)
            assert chunk, (proc.wait(), seen)
            seen += chunk
    os.killpg(proc.pid, sig)
    return seen.decode(errors="replace")


@pytest.mark.parametrize("sig, code", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_interrupted_scaling_leaves_the_folder_as_it_was(folder, sig, code):
    """Ctrl-C (or SIGTERM) while the runs go: no new folder, an earlier study's files untouched, no
    hidden leftovers; the files of a study appear only when all of it is done."""
    res = cli(*SCALING, "--out", "old", cwd=folder)  # an earlier study
    assert res.returncode == 0, res.stderr
    for out in ("new", "old"):
        before = snapshot(folder)
        # the progress bar on stderr says when the runs have started
        args = [
            *SCALING[:5],
            "--m-values",
            ",".join(str(m) for m in range(5, 41, 2)),
            "--workers",
            "1",
            "--preset",
            "preview",
            "--out",
            out,
        ]
        proc = start(args, folder)
        _interrupt_when(proc, "scaling runs", sig)
        assert proc.wait(timeout=120) == code
        assert snapshot(folder) == before


def _big_design(folder):
    """A 40 x 40 sheet design at the final preset: its solve takes seconds, long enough to be killed in."""
    import numpy as np

    rows = np.where(np.random.default_rng(0).random((40, 40)) < 0.1, "#", ".")
    big = {**DESIGN, "weave": {"kind": "sheet", "M": 40, "N": 40}, "pattern": {"rows": ["".join(r) for r in rows]}}
    (folder / "big.json").write_text(json.dumps({**big, "solver": {"preset": "final"}}))


@pytest.mark.parametrize("command", ["export", "scaling"])
def test_a_staged_folder_left_by_kill_9_is_removed_by_the_next_run(folder, command):
    """``kill -9`` of the command (no cleanup can run) leaves its hidden staged folder in --out; the next
    run into that folder removes it, and only it: a staged folder of a live process, one made on another
    host and one whose name does not say who made it stay."""
    out = folder / "out"
    if command == "export":
        _big_design(folder)
        first, when = ["export", "big.json", "--out", "out"], "solving"
        again = ["export", "design.json", "--out", "out", "--no-solve"]
    else:
        first, when = [*SCALING[:5], "--m-values", ",".join(str(m) for m in range(5, 41, 2)), "--out", "out"], "scaling runs"
        again = [*SCALING, "--out", "out"]
    proc = start(first, folder)
    _interrupt_when(proc, when, signal.SIGKILL)
    assert proc.wait(timeout=60) == -signal.SIGKILL
    left = [p.name for p in out.iterdir()]
    assert len(left) == 1 and left[0].startswith(".staged-"), left
    assert (out / left[0]).is_dir()
    res = cli(*again, cwd=folder)
    assert res.returncode == 0, res.stderr
    assert not (out / left[0]).exists()
    assert f"removed {out.relative_to(folder) / left[0]}" in res.stderr

    from snagstudio.export import _host, _start_time

    kept = [
        f".staged-{_host()}-{os.getpid()}-{_start_time(os.getpid()) or 'x'}-live",  # this test's own process
        f".staged-{_host()}x-{proc.pid}-1-elsewhere",  # the killed PID, on another machine
        ".staged-oldstyle",
    ]
    for name in kept:
        (out / name).mkdir()
        (out / name / "part.csv").write_text("x")
    res = cli(*again, cwd=folder)
    assert res.returncode == 0, res.stderr
    assert sorted(p.name for p in out.iterdir() if p.name.startswith(".") and p.is_dir()) == sorted(kept)


@pytest.mark.parametrize("sig, code", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_interrupted_export_leaves_the_folder_as_it_was(folder, sig, code):
    """Ctrl-C (or SIGTERM) during an export's solve: no new folder, an earlier export untouched, no hidden
    staged folder left."""
    _big_design(folder)
    res = cli("export", "design.json", "--out", "old", "--no-solve", cwd=folder)  # an earlier export
    assert res.returncode == 0, res.stderr
    for out in ("new", "old"):
        before = snapshot(folder)
        proc = start(["export", "big.json", "--out", out], folder)
        _interrupt_when(proc, "solving", sig)
        assert proc.wait(timeout=120) == code
        assert snapshot(folder) == before


def _signal_on_call(monkeypatch, module, name, n):
    """Make the ``n``-th call of ``module.name`` send this process SIGINT (Ctrl-C) first."""
    real, calls = getattr(module, name), []

    def wrapper(*args, **kwargs):
        calls.append(1)
        if len(calls) == n:
            os.kill(os.getpid(), signal.SIGINT)
        return real(*args, **kwargs)

    monkeypatch.setattr(module, name, wrapper)


def test_ctrl_c_while_staged_files_are_moved_in_takes_effect_after_all_are(tmp_path, monkeypatch):
    """Ctrl-C between two of the renames that move the staged files into --out: every file arrives (not a
    mix of old and new files), no hidden folder stays, then the interrupt is raised."""
    from snagstudio.export import StagedFolder

    out = tmp_path / "out"
    out.mkdir()
    for n in "abc":
        (out / f"{n}.csv").write_text("old")
    with pytest.raises(KeyboardInterrupt):
        with StagedFolder(out) as staged:
            for n in "abc":
                (staged.dir / f"{n}.csv").write_text("new")
            _signal_on_call(monkeypatch, os, "replace", 2)
    monkeypatch.undo()
    assert {p.name: p.read_text() for p in out.iterdir()} == {f"{n}.csv": "new" for n in "abc"}


def test_ctrl_c_while_a_failed_run_cleans_up_leaves_no_staged_folder(tmp_path, monkeypatch):
    """A second Ctrl-C (or SIGTERM) while the staged folder of a failed or interrupted run is removed does
    not cut the removal short."""
    import shutil

    from snagstudio.export import StagedFolder

    out = tmp_path / "out"
    out.mkdir()
    (out / "mine.txt").write_text("kept")
    with pytest.raises(KeyboardInterrupt):
        with StagedFolder(out) as staged:
            (staged.dir / "a.csv").write_text("new")
            _signal_on_call(monkeypatch, shutil, "rmtree", 1)
            raise RuntimeError("the run failed")
    monkeypatch.undo()
    assert [p.name for p in out.iterdir()] == ["mine.txt"]


@pytest.mark.parametrize("name, fate", [("cut-list.csv", "replaced"), ("deviation.csv", "removed")])
def test_export_keeps_a_users_file_that_has_an_export_name(folder, name, fate):
    """A hand-written file in --out that carries a name the export writes (cut-list.csv) or removes as an
    earlier export's (deviation.csv, as this design has no target) is not an earlier export's: the export
    refuses, exit 4, naming it, and changes nothing; --overwrite replaces (removes) it. Files without an
    export name (README.txt) are never touched."""
    ex = folder / "ex"
    ex.mkdir()
    (ex / name).write_text("my own notes\n")
    (ex / "README.txt").write_text("mine too\n")
    before = snapshot(folder)
    res = cli("export", "design.json", "--out", "ex", "--no-solve", cwd=folder)
    check_error(res, OUTPUT, "--out ex", name, "--overwrite")
    assert snapshot(folder) == before
    res = cli("export", "design.json", "--out", "ex", "--no-solve", "--overwrite", cwd=folder)
    assert res.returncode == 0, res.stderr
    assert (ex / "README.txt").read_text() == "mine too\n"
    if fate == "replaced":
        assert (ex / name).read_text().startswith("ribbon,family")
    else:
        assert not (ex / name).exists() and f"removed {ex.relative_to(folder) / name}" in res.stderr


def test_export_replaces_its_own_earlier_files_but_not_one_made_since(folder):
    """A re-export into its own folder replaces what the earlier export wrote (its manifest lists them)
    without --overwrite; a file of an export name put there after it is the user's and refused; a folder
    with an export name is refused even with --overwrite."""
    from snagstudio.export import MANIFEST, read_manifest

    ex = folder / "ex"
    assert cli("export", "design.json", "--out", "ex", "--no-solve", cwd=folder).returncode == 0
    assert set(read_manifest(ex)["export"]) == {p.name for p in ex.iterdir() if p.name != MANIFEST}
    (folder / "other.txt").write_text("...\n.#.\n...\n")
    res = cli("export", "other.txt", "--out", "ex", "--no-solve", cwd=folder)
    assert res.returncode == 0, res.stderr
    assert json.loads((ex / "design.json").read_text())["name"] == "other"
    (ex / "deviation.csv").write_text("mine\n")
    before = snapshot(folder)
    check_error(cli("export", "design.json", "--out", "ex", "--no-solve", cwd=folder), OUTPUT, "deviation.csv")
    assert snapshot(folder) == before
    (ex / "deviation.csv").unlink()
    (ex / "rest-shape.ply").mkdir()
    before = snapshot(folder)
    res = cli("export", "design.json", "--out", "ex", "--no-solve", "--overwrite", cwd=folder)
    check_error(res, OUTPUT, "rest-shape.ply", "is a folder")
    assert snapshot(folder) == before


def test_scaling_keeps_a_users_file_that_has_a_study_name(folder):
    """The same rule for scaling: a slopes.md of the user's in --out is refused (exit 4) and kept; a second
    study into its own folder replaces the first's files; --overwrite replaces the user's."""
    sc = folder / "sc"
    sc.mkdir()
    (sc / "slopes.md").write_text("my own slopes\n")
    before = snapshot(folder)
    check_error(cli(*SCALING, "--out", "sc", cwd=folder), OUTPUT, "--out sc", "slopes.md", "--overwrite")
    assert snapshot(folder) == before
    res = cli(*SCALING, "--out", "sc", "--overwrite", cwd=folder)
    assert res.returncode == 0, res.stderr
    assert (sc / "slopes.md").read_text() != "my own slopes\n"
    res = cli(*SCALING, "--out", "sc", cwd=folder)
    assert res.returncode == 0, res.stderr
    res = cli(*SCALING[:-2], "--out", "sc", "--from-csv", "sc/runs.csv", cwd=folder)
    assert res.returncode == 0, res.stderr


def test_scaling_removes_its_earlier_figures_of_measures_not_drawn_now(folder):
    """The figures in --out are those of the study in it: a second study drawing fewer measures removes the
    first's figure of the other one (and says so); a figure of the user's with a study's name is refused
    (exit 4) and kept."""
    sc = folder / "sc"
    res = cli(*SCALING, "--measure", "circle,parabola", "--out", "sc", cwd=folder)
    assert res.returncode == 0, res.stderr
    assert (sc / "fig4_circle.png").is_file() and (sc / "fig4_parabola.png").is_file()
    res = cli(*SCALING, "--measure", "circle", "--out", "sc", cwd=folder)
    assert res.returncode == 0, res.stderr
    assert (sc / "fig4_circle.png").is_file() and not (sc / "fig4_parabola.png").exists()
    assert "fig4_parabola.png" in res.stderr and "removed" in res.stderr
    # rebuilt from the folder's own runs: the CSV is read, neither replaced nor removed
    csv = (sc / "runs.csv").read_bytes()
    res = cli(*SCALING[:-2], "--measure", "parabola", "--out", "sc", "--from-csv", "sc/runs.csv", cwd=folder)
    assert res.returncode == 0, res.stderr
    assert (sc / "runs.csv").read_bytes() == csv and (sc / "fig4_parabola.png").is_file() and not (sc / "fig4_circle.png").exists()
    (sc / "fig4_mine.png").write_bytes(b"my own figure")
    before = snapshot(folder)
    check_error(cli(*SCALING, "--out", "sc", cwd=folder), OUTPUT, "fig4_mine.png", "--overwrite")
    assert snapshot(folder) == before


def test_the_repositorys_scaling_study_can_be_rebuilt_in_its_folder(tmp_path):
    """docs/scaling records its files as a study's: the documented rebuild from its runs.csv into that
    folder (here a copy of it) needs no --overwrite."""
    import shutil

    copy = tmp_path / "scaling"
    shutil.copytree(REPO / "docs" / "scaling", copy)
    res = cli("scaling", "--from-csv", "scaling/runs.csv", "--out", "scaling", "--measure", "circle", cwd=tmp_path)
    assert res.returncode == 0, res.stderr


@pytest.mark.parametrize("name", ["huge.txt", "huge.json", "huge.csv"])
def test_a_file_too_big_to_be_a_pattern_is_not_read(folder, name):
    """A 65 MB file (a sparse one: no disk used) is refused by its size, before it is read into memory."""
    from snagstudio.patterns import MAX_TEXT_BYTES

    with open(folder / name, "wb") as fh:
        fh.truncate(MAX_TEXT_BYTES + 2**20)
    before = snapshot(folder)
    check_error(cli("solve", name, "--out", "x.ply", cwd=folder), INPUT, name, "65 MB, more than")
    check_error(cli("export", name, "--out", "ex", cwd=folder), INPUT, name, "65 MB, more than")
    assert snapshot(folder) == before


def test_a_new_design_run_does_not_remove_files_it_cannot_know_are_a_runs(folder, target):
    """A folder with a best.txt and history.csv but no checkpoint (the user's own files, or a run whose
    checkpoint was deleted): a new run there would remove them first; it is refused (exit 4, as export and
    scaling refuse a file of the user's with one of their names) unless --overwrite."""
    (folder / "best.txt").write_text("my notes\n")
    (folder / "history.csv").write_text("mine\n")
    before = snapshot(folder)
    res = cli("design", "--target", target, "--out", ".", *SMALL_DESIGN, cwd=folder)
    check_error(res, OUTPUT, "--out .", "best.txt", "history.csv", "--overwrite")
    assert snapshot(folder) == before


def test_a_new_design_run_replaces_a_runs_own_run_json_but_not_the_users(folder, target):
    """Without a checkpoint, a run.json is a run's only if it reads as one (a run stopped before its first
    checkpoint leaves it, and a new run there replaces it); a run.json of the user's is refused (exit 4)
    and kept, unless --overwrite."""
    mine = folder / "mine"
    mine.mkdir()
    (mine / "run.json").write_text('{"my": "own settings"}\n')
    before = snapshot(folder)
    check_error(
        cli("design", "--target", target, "--out", "mine", *SMALL_DESIGN, cwd=folder), OUTPUT, "--out mine holds run.json", "--overwrite"
    )
    assert snapshot(folder) == before
    res = cli("design", "--target", target, "--out", "r", *SMALL_DESIGN, cwd=folder)
    assert res.returncode == 0, res.stderr
    (folder / "r2").mkdir()
    (folder / "r2" / "run.json").write_bytes((folder / "r" / "run.json").read_bytes())  # stopped before a checkpoint
    res = cli("design", "--target", target, "--out", "r2", *SMALL_DESIGN, cwd=folder)
    assert res.returncode == 0, res.stderr
    assert (folder / "r2" / "checkpoint.npz").is_file()
    res = cli("design", "--target", target, "--out", "mine", "--overwrite", *SMALL_DESIGN, cwd=folder)
    assert res.returncode == 0, res.stderr
    assert "target_sha256" in (mine / "run.json").read_text()


def test_export_takes_the_material_options_of_solve(folder):
    """--E, --t, ... replace one field of the design's material, as in solve and design; a bad value is
    refused naming its option, before anything is written."""
    res = cli("export", "design.json", "--out", "ex", "--no-solve", "--t", "0.25", "--E", "2000", cwd=folder)
    assert res.returncode == 0, res.stderr
    material = json.loads((folder / "ex" / "design.json").read_text())["material"]
    assert material["t"] == 0.25 and material["E"] == 2000.0 and material["nu"] == 0.38
    before = snapshot(folder)
    check_error(cli("export", "design.json", "--out", "ex2", "--nu", "0.7", cwd=folder), USAGE, "--nu", "0.7")
    assert snapshot(folder) == before


def test_app_refuses_a_taken_port_and_a_host_it_cannot_listen_on(folder):
    """A --port another program listens on (the server used to move to the next port unasked) and a
    --host that is not this machine's (the server failed in its thread and the command waited for
    ever): one line, exit 2, before the server starts."""
    import socket

    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        check_error(cli("app", "--port", port, "--no-autosave", cwd=folder, timeout=60), USAGE, f"--port {port}", "in use")
    check_error(cli("app", "--host", "999.1.1.1", "--no-autosave", cwd=folder, timeout=60), USAGE, "--host 999.1.1.1")
    check_error(cli("app", "--host", "192.0.2.1", "--no-autosave", cwd=folder, timeout=60), USAGE, "--host 192.0.2.1")


def test_design_resumes_from_another_folder(folder, target):
    """The run started with a relative --target; `design --resume --out DIR` (the hint printed on
    Ctrl-C) continues it from any folder: run.json records where the target is."""
    (folder / "t3.ply").write_bytes(target.read_bytes())
    ga = ["--method", "paper-ga", "--population", "4", "--workers", "1", "--quiet", "--preset", "preview", "--final-preset", "preview"]
    res = cli("design", "--target", "t3.ply", "--size", "3x3", "--out", "run", "--generations", "1", "--top", "1", *ga, cwd=folder)
    assert res.returncode == 0, res.stderr
    (folder / "elsewhere").mkdir()
    res = cli("design", "--resume", "--out", "../run", "--generations", "2", "--workers", "1", "--quiet", cwd=folder / "elsewhere")
    assert res.returncode == 0, res.stderr
    assert json.loads((folder / "run" / "summary.json").read_text())["generations"] == 2


def test_a_bad_weave_spec_is_a_usage_error_in_solve_as_in_design(folder, target):
    """The same bad --weave value gives the same exit code (2) and names --weave in both commands."""
    for args in (["solve", "p.txt", "--out", "x.ply"], ["design", "--target", target, "--out", "run"]):
        for spec in ("cone:0", "bogus:3"):
            check_error(cli(*args, "--weave", spec, "--quiet", cwd=folder), USAGE, "--weave", spec)
    assert not (folder / "x.ply").exists() and not (folder / "run").exists()


def test_scaling_stopped_by_sigterm_ends_its_workers_at_once(folder):
    """`kill PID` of a study running in 2 worker processes: the command ends its workers and exits
    143 at once, rather than waiting for their runs (seconds to minutes each) to finish."""
    from test_cli_signals import group, wait_for

    args = [*SCALING[:5], "--m-values", "51,53,55,57", "--workers", "2", "--preset", "preview", "--quiet", "--out", "sc"]
    proc = start(args, folder)
    wait_for(lambda: len(group(proc.pid)) >= 4, 120, "the command, the resource tracker and two workers")
    time.sleep(1.0)  # the workers are inside their first runs
    t0 = time.monotonic()
    os.kill(proc.pid, signal.SIGTERM)  # the command only, as `kill PID` does
    _, err = proc.communicate(timeout=120)
    stopped = time.monotonic() - t0
    assert proc.returncode == 143, err
    assert stopped < 5, stopped
    wait_for(lambda: not group(proc.pid), 5, "no worker of the study left")
    assert not (folder / "sc").exists()


def test_every_option_with_a_default_says_it():
    """Each option's --help text names its default (argparse does not show it), and no help text
    carries reStructuredText markup from a docstring."""
    import argparse

    from snagstudio.cli import build_parser

    sub = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    missing, markup = [], []
    for name, p in sub.choices.items():
        for a in p._actions:
            if "``" in (a.help or ""):
                markup.append(f"{name} {a.dest}")
            flag = isinstance(a, (argparse._StoreTrueAction, argparse._HelpAction))
            if not flag and a.default is not None and "default" not in (a.help or ""):
                missing.append(f"{name} {'/'.join(a.option_strings)}")
        if "``" in (p.description or ""):
            markup.append(name)
    assert not missing, missing
    assert not markup, markup
