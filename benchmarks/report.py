"""What every benchmark table says about where it was measured, and how it is written."""

from __future__ import annotations

import os
import platform
import subprocess
from pathlib import Path

import numpy as np


def machine() -> str:
    """'x86_64, 2 cores, Python 3.11.7, numpy 2.4.6'."""
    return (
        f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}, numpy {np.__version__}"
    )


def commit() -> str:
    """The checkout's short commit hash, or 'unknown' outside git."""
    try:
        return subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, cwd=Path(__file__).parent, check=True
        ).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def write_markdown(path: Path, header: str, cols: list[str], rows: list[dict]) -> str:
    """Write ``header``, a blank line and the table of ``rows`` (one column per ``cols`` key) to ``path``."""
    lines = [header, "", "| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    lines += ["| " + " | ".join(str(r[c]) for c in cols) + " |" for r in rows]
    text = "\n".join(lines) + "\n"
    Path(path).write_text(text)
    return text


def write_csv(path: Path, rows: list[dict]) -> None:
    """``rows`` as CSV, the first row's keys as the header."""
    import csv

    with open(path, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
