"""What every benchmark table says about where it was measured, and how it is written.

The commit and the machine are :mod:`snagstudio.provenance`'s (the CLI's results files say the same).
"""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path

import numpy as np

from snagstudio import provenance

commit = provenance.commit


def machine() -> str:
    """'AMD EPYC 7B13, x86_64, 2 cores, Python 3.11.7, numpy 2.4.6': :func:`snagstudio.provenance.machine`
    and numpy's version."""
    return f"{provenance.machine()}, numpy {np.__version__}"


def command() -> str:
    """The command line that ran this benchmark: '`python benchmarks/solve.py --repeat 3`'."""
    return f"`python benchmarks/{Path(sys.argv[0]).name} {' '.join(sys.argv[1:])}`"


def measured(load0: float) -> str:
    """'Measured 2026-12-24 at commit abc1234 on <machine()>, load average 1.3 at the start and 1.6 at the end;
    `python benchmarks/solve.py --repeat 3`': the opening of a table's header (``load0``: the 1-minute load
    average when the benchmark started)."""
    return (
        f"Measured {time.strftime('%Y-%m-%d')} at commit {commit()} on {machine()}, load average {load0:.1f} at the start and "
        f"{os.getloadavg()[0]:.1f} at the end; {command()}"
    )


def conditions(load0: float, t_start: float) -> str:
    """'2026-12-24, 2 cores, load average 1.3 at the start, 42 s in all' (``t_start``: ``time.perf_counter()``
    when the benchmark started)."""
    return (
        f"{time.strftime('%Y-%m-%d')}, {os.cpu_count()} cores, load average {load0:.1f} at the start, "
        f"{time.perf_counter() - t_start:.0f} s in all"
    )


def markdown_table(cols: list[str], rows: list[dict]) -> list[str]:
    """The lines of a markdown table of ``rows``, one column per ``cols`` key (values as ``str`` gives them)."""
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    return lines + ["| " + " | ".join(str(r[c]) for c in cols) + " |" for r in rows]


def write_text(path: Path, text: str) -> str:
    """Write ``text`` to ``path``, making its folder where missing; returns ``text``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    return text


def write_markdown(path: Path, header: str, cols: list[str], rows: list[dict]) -> str:
    """Write ``header``, a blank line and the table of ``rows`` (one column per ``cols`` key) to ``path``."""
    return write_text(path, "\n".join([header, "", *markdown_table(cols, rows)]) + "\n")


def write_csv(path: Path, rows: list[dict]) -> None:
    """``rows`` as CSV, the first row's keys as the header."""
    import csv

    with open(path, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)


def write_tables(out_dir: Path, name: str, header: str, rows: list[dict]) -> str:
    """``rows`` as ``out_dir/name.csv`` and, after ``header``, as the table of ``out_dir/name.md`` (one column per
    key of the first row); returns the markdown."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    write_csv(out / f"{name}.csv", rows)
    return write_markdown(out / f"{name}.md", header, list(rows[0]), rows)
