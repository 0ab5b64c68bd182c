"""benchmarks/report.py, the writer of every benchmark's tables: the layout the results files keep."""

from __future__ import annotations

import csv
import os
import sys
import time

import numpy as np
import pytest

from benchmark_modules import load_benchmark
from snagstudio import provenance


@pytest.fixture(scope="module")
def report():
    return load_benchmark("report")


ROWS = [{"scene": "9x9 centre cell", "ms": 12.5, "ok": True}, {"scene": "21x21", "ms": 80, "ok": False}]


def test_tables_are_a_header_a_blank_line_and_a_markdown_table(report, tmp_path):
    text = report.write_tables(tmp_path / "new", "solve", "Measured today.", ROWS)
    expected = "Measured today.\n\n| scene | ms | ok |\n|---|---|---|\n| 9x9 centre cell | 12.5 | True |\n| 21x21 | 80 | False |\n"
    assert text == expected and (tmp_path / "new" / "solve.md").read_text() == expected
    with open(tmp_path / "new" / "solve.csv", newline="") as fh:
        assert list(csv.reader(fh)) == [["scene", "ms", "ok"], ["9x9 centre cell", "12.5", "True"], ["21x21", "80", "False"]]
    # a subset of the columns, in the order given
    assert report.markdown_table(["ok", "scene"], ROWS[:1]) == ["| ok | scene |", "|---|---|", "| True | 9x9 centre cell |"]


def test_measured_line_names_date_commit_machine_load_and_command(report, monkeypatch):
    monkeypatch.setattr(sys, "argv", ["benchmarks/solve.py", "--repeat", "3"])
    line = report.measured(1.3)
    assert line.startswith(f"Measured {time.strftime('%Y-%m-%d')} at commit {provenance.commit()} on {provenance.machine()}, ")
    assert f", numpy {np.__version__}, load average 1.3 at the start and " in line
    assert line.endswith(" at the end; `python benchmarks/solve.py --repeat 3`")
    t_start = time.perf_counter() - 42.2
    expected = f"{time.strftime('%Y-%m-%d')}, {os.cpu_count()} cores, load average 0.5 at the start, 42 s in all"
    assert report.conditions(0.5, t_start) == expected
