"""``snagstudio app``: start the Snag Studio web app (also what plain ``snagstudio`` runs)."""

from __future__ import annotations

import argparse


def register(subparsers) -> None:
    p = subparsers.add_parser("app", help="start the web app (viser) on http://127.0.0.1:8080")
    p.add_argument("--host", default="127.0.0.1", help="interface to bind (default 127.0.0.1, this machine only)")
    p.add_argument("--port", type=int, default=8080, help="TCP port (default 8080; 0 picks a free one)")
    p.add_argument("--design", default=None, help="design JSON file to open (any weave: sheet, cone, saddle, column)")
    p.add_argument("--autosave", default=None, help="autosave file (default $XDG_STATE_HOME/snagstudio/autosave.json)")
    p.add_argument("--no-autosave", action="store_true", help="do not autosave")
    p.add_argument("--resume", action="store_true", help="open the autosaved design")
    p.add_argument("--no-shadows", action="store_true", help="no shadows (software GL, tests)")
    p.add_argument("--target", default=None, help="target surface (STL/PLY/OBJ, mm) to compare with (default: the shipped 9x9 calf patch)")
    p.add_argument("--no-target", action="store_true", help="open without a target (no deviation work)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from snagstudio.app.server import main

    if not 0 <= args.port <= 65535:
        raise ValueError(f"--port must be in 0..65535, got {args.port}")
    if args.target is not None and args.no_target:
        raise ValueError("--target and --no-target contradict each other")
    return main(
        host=args.host,
        port=args.port,
        design=args.design,
        autosave=args.autosave,
        no_autosave=args.no_autosave,
        resume=args.resume,
        shadows=not args.no_shadows,
        target=args.target,
        no_target=args.no_target,
    )


def run_default() -> int:
    """Start the app with its defaults (``snagstudio`` with no arguments)."""
    from snagstudio.app.server import main

    return main()
