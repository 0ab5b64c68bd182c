"""The code passes the linter and the formatter configured in pyproject.toml: ``ruff check`` ([tool.ruff.lint]:
no unused imports or names, no undefined names, no lines over 140 characters) on all the code, and
``ruff format --check`` ([tool.ruff.format]) on the paths listed in ``[tool.snagstudio] formatted`` (all of
them when the key is absent)."""

import subprocess
import sys
from pathlib import Path

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib

ROOT = Path(__file__).resolve().parents[1]
CODE = ["solver", "snagstudio", "tests", "benchmarks", "docs/examples", "assets", "setup.py"]


def _ruff(*args):
    return subprocess.run([sys.executable, "-m", "ruff", *args], cwd=ROOT, capture_output=True, text=True)


def formatted_paths() -> list[str]:
    config = tomllib.loads((ROOT / "pyproject.toml").read_text())
    return config.get("tool", {}).get("snagstudio", {}).get("formatted", CODE)


def test_ruff_finds_nothing():
    out = _ruff("check", "--output-format", "concise", *CODE)
    assert out.returncode == 0, out.stdout + out.stderr


def test_formatted_paths_exist():
    missing = [p for p in formatted_paths() if not (ROOT / p).exists()]
    assert not missing, f"[tool.snagstudio] formatted names paths that do not exist: {missing}"


def test_ruff_format_leaves_formatted_paths_unchanged():
    out = _ruff("format", "--check", *formatted_paths())
    assert out.returncode == 0, "run `ruff format` on these files:\n" + out.stdout + out.stderr
