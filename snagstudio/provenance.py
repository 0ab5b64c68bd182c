"""Where a measurement came from: the date (UTC), the commit of the code and the machine, as one line of text
for the results files the CLI and the benchmarks write."""

from __future__ import annotations

import datetime
import os
import platform
import subprocess
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def commit() -> str:
    """Short hash of the checkout's HEAD, with "+ local changes" when tracked files differ from it;
    "not a git checkout" when there is no repository (an installed package)."""
    try:
        head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=REPO, capture_output=True, text=True, timeout=10)
        if head.returncode != 0:
            return "not a git checkout"
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"], cwd=REPO, capture_output=True, text=True, timeout=10
        )
    except (OSError, subprocess.SubprocessError):
        return "not a git checkout"
    return head.stdout.strip() + (" + local changes" if dirty.stdout.strip() else "")


def cpu_model() -> str:
    """The CPU's model name, the first "model name" of /proc/cpuinfo; "" where there is none."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return ""


def machine() -> str:
    """CPU model (from /proc/cpuinfo where there is one), architecture, core count, Python version."""
    model = cpu_model()
    return f"{model + ', ' if model else ''}{platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}"


def provenance_line(now: datetime.datetime | None = None) -> str:
    """``"Measured 2026-12-23 21:40 UTC at commit abc1234 on AMD EPYC, x86_64, 2 cores, Python 3.11.7"``."""
    now = now or datetime.datetime.now(datetime.timezone.utc)
    return f"Measured {now:%Y-%m-%d %H:%M} UTC at commit {commit()} on {machine()}"
