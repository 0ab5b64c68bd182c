"""Command line: ``snagstudio <command>``. Each command lives in its own module with a
``register(subparsers)`` function; add the module name to COMMAND_MODULES."""

from __future__ import annotations

import argparse
import importlib
import sys

COMMAND_MODULES = [
    "snagstudio.cmd_export",
    "snagstudio.cmd_solve",
    "snagstudio.cmd_app",
    "snagstudio.cmd_design",
    "snagstudio.cmd_scaling",
]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="snagstudio", description="Design snagged woven surfaces.")
    sub = parser.add_subparsers(dest="command")
    for name in COMMAND_MODULES:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as exc:
            if exc.name != name:  # a missing dependency inside the module is a real error
                raise
            continue
        module.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        # no command: the main job, the app on its default design
        try:
            from snagstudio.cmd_app import run_default
        except ImportError:
            parser.print_help()
            return 0
        return int(run_default() or 0)
    try:
        return int(args.func(args) or 0)
    except (ValueError, FileNotFoundError) as exc:
        print(f"snagstudio {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
