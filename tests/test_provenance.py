"""The provenance line of results files: date, commit of the checkout (marked when tracked files differ from
it) and the machine."""

import datetime
import os
import platform
import subprocess

from snagstudio import provenance


def test_line_names_date_commit_and_machine():
    when = datetime.datetime(2026, 1, 2, 3, 4, tzinfo=datetime.timezone.utc)
    line = provenance.provenance_line(when)
    head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=provenance.REPO, capture_output=True, text=True)
    assert line.startswith(f"Measured 2026-01-02 03:04 UTC at commit {head.stdout.strip()}")
    assert f"{platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}" in line


def test_local_changes_and_no_checkout(tmp_path, monkeypatch):
    monkeypatch.setenv("GIT_CEILING_DIRECTORIES", str(tmp_path))  # git looks for no repository above tmp_path
    repo, plain = tmp_path / "repo", tmp_path / "plain"
    repo.mkdir()
    plain.mkdir()
    subprocess.run(["git", "init", "-q"], cwd=repo, check=True)
    (repo / "f.txt").write_text("a\n")
    git = ["git", "-c", "user.name=t", "-c", "user.email=t@t"]
    subprocess.run([*git, "add", "f.txt"], cwd=repo, check=True)
    subprocess.run([*git, "commit", "-q", "-m", "a"], cwd=repo, check=True)
    monkeypatch.setattr(provenance, "REPO", repo)
    clean = provenance.commit()
    assert len(clean) >= 7 and "local changes" not in clean
    (repo / "g.txt").write_text("untracked files do not count\n")
    assert provenance.commit() == clean
    (repo / "f.txt").write_text("b\n")
    assert provenance.commit() == clean + " + local changes"
    monkeypatch.setattr(provenance, "REPO", plain)
    assert provenance.commit() == "not a git checkout"
