"""The code passes the linter configured in pyproject.toml ([tool.ruff]): no unused imports or names, no
undefined names, no lines over 140 characters."""

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_ruff_finds_nothing():
    out = subprocess.run([sys.executable, "-m", "ruff", "check", "--output-format", "concise",
                          "solver", "snagstudio", "tests", "benchmarks", "docs/examples", "setup.py"],
                         cwd=ROOT, capture_output=True, text=True)
    assert out.returncode == 0, out.stdout + out.stderr
