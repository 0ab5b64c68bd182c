"""``snagstudio design`` stops cleanly: SIGINT (Ctrl-C) or SIGTERM ends the search and its worker
processes, keeps the best pattern found and a checkpoint, and exits 130 / 143; after ``kill -9`` of
the command no worker, fork server or resource tracker is left. Runs the command as a real process
group and reads /proc (Linux)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]

pytestmark = pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="reads processes from /proc (Linux)")


def group(pgid: int) -> list[int]:
    """Processes whose process group is ``pgid`` (the command and everything it started)."""
    pids = []
    for p in Path("/proc").iterdir():
        if not p.name.isdigit():
            continue
        try:
            stat = (p / "stat").read_text()
        except OSError:  # gone meanwhile
            continue
        fields = stat[stat.rindex(")") + 2 :].split()  # after "pid (comm) ": state ppid pgrp ...
        if fields[0] != "Z" and int(fields[2]) == pgid:
            pids.append(int(p.name))
    return pids


def wait_for(predicate, timeout: float, what: str):
    t0 = time.monotonic()
    while not predicate():
        if time.monotonic() - t0 > timeout:
            raise AssertionError(f"timed out after {timeout} s waiting for {what}")
        time.sleep(0.05)
    return time.monotonic() - t0


@pytest.fixture(scope="module")
def target(tmp_path_factory):
    import solver

    from snagstudio.export import write_shape

    d = tmp_path_factory.mktemp("target")
    p = np.zeros((6, 6), bool)
    p[2, 2] = p[3, 3] = p[2, 4] = True
    write_shape(solver.solve(p, preset="preview"), d / "t6.ply")
    return d / "t6.ply"


def env():
    e = dict(os.environ)
    e["PYTHONPATH"] = os.pathsep.join([str(REPO)] + ([e["PYTHONPATH"]] if e.get("PYTHONPATH") else []))
    return e


def cli(*args, cwd):
    return subprocess.run(
        [sys.executable, "-m", "snagstudio", *map(str, args)], cwd=cwd, env=env(), capture_output=True, text=True, timeout=600
    )


def start_design(target, out: Path) -> subprocess.Popen:
    """A long search (50 generations) on two worker processes, in its own process group."""
    args = [
        sys.executable,
        "-m",
        "snagstudio",
        "design",
        "--target",
        str(target),
        "--size",
        "6x6",
        "--out",
        str(out),
        "--population",
        "30",
        "--generations",
        "50",
        "--workers",
        "2",
        "--quiet",
    ]
    proc = subprocess.Popen(args, env=env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    # the first generation is saved and the two workers are running
    wait_for(
        lambda: (out / "checkpoint.npz").is_file() and len(group(proc.pid)) >= 5 or proc.poll() is not None, 300, "the first checkpoint"
    )
    assert proc.poll() is None, proc.communicate()
    return proc


@pytest.mark.slow
@pytest.mark.parametrize("sig, code, word", [(signal.SIGINT, 130, "interrupted"), (signal.SIGTERM, 143, "terminated")])
def test_signal_stops_search_and_workers_keeps_best_and_resumes(target, tmp_path, sig, code, word):
    from snagstudio.patterns import read_pattern
    from solver.design.state import GAState

    out = tmp_path / "run"
    proc = start_design(target, out)
    t0 = time.monotonic()
    proc.send_signal(sig)
    if sig == signal.SIGINT:
        time.sleep(0.05)
        proc.send_signal(sig)  # a second Ctrl-C while the workers are being ended changes nothing
    _, err = proc.communicate(timeout=60)
    stop_s = time.monotonic() - t0
    assert proc.returncode == code, err
    assert "Traceback" not in err and word in err
    assert f"snagstudio design --resume --out {out}" in err
    wait_for(lambda: not group(proc.pid), 5, "no process of the run left")  # ended, not left to finish
    assert stop_s < 30, stop_s
    with np.load(out / "checkpoint.npz") as z:
        state = GAState.from_arrays(z)
    best = read_pattern(out / "best.txt")
    np.testing.assert_array_equal(best.ravel(), state.best_theta)
    assert "interrupted after generation" in (out / "best.txt").read_text()
    assert not (out / "summary.json").exists()
    assert not [p.name for p in out.iterdir() if p.name.startswith(".")]

    # a new run into that folder refuses; a conflicting --population on resume refuses; nothing changes
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    res = cli("design", "--target", target, "--size", "6x6", "--out", out, "--quiet", cwd=tmp_path)
    assert res.returncode == 2 and "--resume" in res.stderr and "--overwrite" in res.stderr
    res = cli("design", "--resume", "--out", out, "--population", "12", "--quiet", cwd=tmp_path)
    assert res.returncode == 2 and "population 30" in res.stderr
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before

    # the printed hint works as given (no --target: the run knows it), one generation further
    g = state.generation + 1
    res = cli("design", "--resume", "--out", out, "--generations", g, "--workers", "1", "--quiet", cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    run = json.loads((out / "run.json").read_text())
    summary = json.loads((out / "summary.json").read_text())
    assert run["ga"]["max_generations"] == g and run["ga"]["population_size"] == 30
    assert run["target"] == str(target) and run["size"] == [6, 6]
    assert summary["generations"] == g
    assert "interrupted" not in (out / "best.txt").read_text()


def test_kill_9_leaves_no_orphan_processes(target, tmp_path):
    proc = start_design(target, tmp_path / "run")
    members = group(proc.pid)
    assert len(members) >= 5  # the command, the fork server, the resource tracker and two workers
    os.kill(proc.pid, signal.SIGKILL)
    proc.communicate(timeout=30)
    # the workers notice their parent is gone; the fork server and resource tracker then end too
    took = wait_for(lambda: not group(proc.pid), 20, f"the orphans of {members} to end")
    assert took < 20
