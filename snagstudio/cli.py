"""Command line: ``snagstudio <command>``. Each command lives in its own module with a
``register(subparsers)`` function; add the module name to COMMAND_MODULES.

Errors are one line on stderr with the exit codes of :mod:`snagstudio.errors` (``docs/cli.md``).
"""

from __future__ import annotations

import argparse
import importlib
import os
import signal
import sys

COMMAND_MODULES = [
    "snagstudio.cmd_export",
    "snagstudio.cmd_solve",
    "snagstudio.cmd_app",
    "snagstudio.cmd_design",
    "snagstudio.cmd_scaling",
]

EXIT_CODES_EPILOG = (
    "exit codes: 0 ok, 1 solver failure, 2 usage (bad option), 3 bad input file, "
    "4 output not writable, 130 interrupted, 141 output pipe closed, 143 terminated (docs/cli.md)"
)


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised in the main thread so that cleanup (worker shutdown, temp files) runs."""


def _on_sigterm(signum, frame):
    raise Terminated()


class _Parser(argparse.ArgumentParser):
    """argparse's parser with a one-line error (the full usage is one ``--help`` away)."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def _stay_stopped() -> None:
    """Ignore further SIGINT/SIGTERM: the command is already stopping (main thread only)."""
    try:
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
    except ValueError:  # not the main thread
        pass


def build_parser() -> argparse.ArgumentParser:
    from snagstudio import __version__

    parser = _Parser(prog="snagstudio", description="Design snagged woven surfaces.", epilog=EXIT_CODES_EPILOG)
    parser.add_argument("--version", action="version", version=f"snagstudio {__version__}")
    sub = parser.add_subparsers(dest="command")
    for name in COMMAND_MODULES:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as exc:
            if exc.name != name:  # a missing dependency inside the module is a real error
                raise
            continue
        module.register(sub)
    for p in sub.choices.values():
        p.epilog = p.epilog or EXIT_CODES_EPILOG
    parser.commands = sub.choices  # name -> its parser: an unknown option is reported by its command's
    return parser


def _error(command: str | None, message: str) -> None:
    prefix = f"snagstudio {command}" if command else "snagstudio"
    print(f"{prefix}: error: {message}", file=sys.stderr)


def main(argv: list[str] | None = None) -> int:
    """Run ``snagstudio ARGV`` (default ``sys.argv[1:]``) and return its exit code (docs/cli.md): a bad
    option returns 2 after argparse's one-line message on stderr, ``--help`` and ``--version`` return 0
    after printing, rather than raising SystemExit, so a caller gets the code the process would exit with."""
    from snagstudio import errors

    parser = build_parser()
    try:
        args, extra = parser.parse_known_args(argv)
        if extra:  # named by the command it was given to, whose --help lists what it takes
            by = parser.commands.get(args.command, parser) if args.command else parser
            by.error(f"unrecognized arguments: {' '.join(extra)}")
    except SystemExit as exc:  # argparse exits after printing usage errors, --help and --version
        code = exc.code
        if code is None or isinstance(code, int):
            return code or 0
        print(code, file=sys.stderr)  # what Python prints for SystemExit("message")
        return errors.EXIT_USAGE
    if args.command is None:
        # no command: the main job, the app on its default design
        try:
            from snagstudio.cmd_app import run_default
        except ImportError:
            parser.print_help()
            return 0
        return int(run_default() or 0)
    previous = None
    try:
        previous = signal.signal(signal.SIGTERM, _on_sigterm)
    except ValueError:  # not the main thread (main() called from a thread): keep the default
        pass
    try:
        return int(args.func(args) or 0)
    except Terminated:
        _stay_stopped()
        _error(args.command, "terminated")
        return errors.EXIT_TERMINATED
    except KeyboardInterrupt:
        _stay_stopped()
        _error(args.command, "interrupted")
        return errors.EXIT_INTERRUPTED
    except BrokenPipeError:
        # the reader went away (``| head``): stop quietly, like other command-line tools
        try:
            devnull = os.open(os.devnull, os.O_WRONLY)
            os.dup2(devnull, sys.stdout.fileno())
        except (OSError, ValueError):
            pass
        return errors.EXIT_BROKEN_PIPE
    except ValueError as exc:  # UsageError, InputError, OutputError, SolverError, a bad value
        _error(args.command, str(exc))
        return errors.exit_code(exc)
    except MemoryError:
        _error(args.command, "out of memory: the input is too large for this machine")
        return errors.EXIT_INPUT
    except RuntimeError as exc:
        from solver import SolverError

        if not isinstance(exc, SolverError):
            raise
        _error(args.command, f"the solver failed: {exc}")
        return errors.EXIT_SOLVER
    except FileNotFoundError as exc:  # an input named on the command line (outputs are checked first)
        _error(args.command, f"{exc.filename}: {exc.strerror}" if exc.filename else str(exc))
        return errors.EXIT_INPUT
    except OSError as exc:
        where = f"{exc.filename}: " if exc.filename else ""
        _error(args.command, f"{where}{exc.strerror or exc}")
        return errors.EXIT_OUTPUT
    finally:
        # after an interrupt the handlers stay as _stay_stopped left them: a second Ctrl-C must not
        # turn the clean exit into a traceback or a death by signal
        if previous is not None and signal.getsignal(signal.SIGTERM) is _on_sigterm:
            signal.signal(signal.SIGTERM, previous)


if __name__ == "__main__":
    sys.exit(main())
