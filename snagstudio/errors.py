"""Errors of the command line and its exit codes (documented in ``docs/cli.md``).

Every error the user can cause is one line on stderr, ``snagstudio COMMAND: error: ...``, naming the
file, option, value or cell, and one of these exit codes:

====  =========================================================================================
0     success
1     the solver failed (did not converge, no rest shape)
2     usage: a bad command line, an option's value out of range (argparse's code)
3     an input file is missing, unreadable or invalid (pattern, design, target, checkpoint)
4     an output cannot be written (the path is a folder or a file, no permission, disk full)
130   interrupted (Ctrl-C, SIGINT); 143 terminated (SIGTERM)
141   the reader of the output went away (``| head``)
====  =========================================================================================
"""

from __future__ import annotations

import argparse

EXIT_OK, EXIT_SOLVER, EXIT_USAGE, EXIT_INPUT, EXIT_OUTPUT = 0, 1, 2, 3, 4
EXIT_INTERRUPTED, EXIT_TERMINATED, EXIT_BROKEN_PIPE = 130, 143, 141


class UsageError(ValueError):
    """A command-line option has a bad value (exit 2)."""

    exit_code = EXIT_USAGE


class InputError(ValueError):
    """An input file is missing, unreadable or invalid (exit 3)."""

    exit_code = EXIT_INPUT


class OutputError(ValueError):
    """An output file or folder cannot be written (exit 4)."""

    exit_code = EXIT_OUTPUT


def exit_code(exc: BaseException) -> int:
    """The exit code of an error raised by a command (see the module docstring)."""
    code = getattr(exc, "exit_code", None)
    if isinstance(code, int):
        return code
    try:
        from solver import SolverError

        if isinstance(exc, SolverError):
            return EXIT_SOLVER
    except ImportError:  # pragma: no cover - the solver is part of the package
        pass
    if isinstance(exc, (FileNotFoundError, IsADirectoryError, NotADirectoryError)):
        return EXIT_INPUT
    return EXIT_INPUT  # any other ValueError: a value read from a file or given in code


# ------------------------------------------------------------------------- argparse option types


def int_at_least(low: int):
    """An argparse ``type`` for integers >= ``low`` (the error names the bound)."""

    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be an integer, got {text!r}") from None
        if v < low:
            raise argparse.ArgumentTypeError(f"must be an integer >= {low}, got {v}")
        return v

    parse.__name__ = f"integer >= {low}"
    return parse


def finite_float(low: float | None = None, *, strict: bool = False):
    """An argparse ``type`` for finite floats, optionally > ``low`` (``strict``) or >= ``low``."""
    import math

    def parse(text: str) -> float:
        try:
            v = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be a number, got {text!r}") from None
        if not math.isfinite(v):
            raise argparse.ArgumentTypeError(f"must be a finite number, got {text!r}")
        if low is not None and (v <= low if strict else v < low):
            raise argparse.ArgumentTypeError(f"must be {'>' if strict else '>='} {low:g}, got {text}")
        return v

    parse.__name__ = "number"
    return parse


def path_arg(text: str) -> str:
    """An argparse ``type`` for a file or folder name: an empty one (``--out ""``) is refused rather than
    taken as the current folder."""
    if not text.strip():
        raise argparse.ArgumentTypeError("must be a file or folder name, got an empty one")
    return text


path_arg.__name__ = "path"
