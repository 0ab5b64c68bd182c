"""``snagstudio app``: start the Snag Studio web app (also what plain ``snagstudio`` runs)."""

from __future__ import annotations

import argparse


DEFAULT_PORT = 8080


def _port(text: str) -> int:
    """argparse ``type`` of ``--port``: a TCP port number, 0..65535."""
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a port number 0..65535, got {text!r}") from None
    if not 0 <= v <= 65535:
        raise argparse.ArgumentTypeError(f"must be a port number 0..65535, got {v}")
    return v


def check_listen(host: str, port: int) -> None:
    """UsageError naming the option when the app could not listen on ``host``:``port``: a host that is
    not an address of this machine, or a port another program holds (the server would otherwise move
    to another port, or fail in its own thread and leave the command waiting)."""
    import errno
    import socket

    from snagstudio.errors import UsageError

    try:
        family, kind, proto, _, address = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)[0]
    except (socket.gaierror, UnicodeError) as exc:
        raise UsageError(f"--host {host}: not a host name or address of this machine ({getattr(exc, 'strerror', None) or exc})") from None
    with socket.socket(family, kind, proto) as probe:
        probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as servers do: a closing connection does not count
        try:
            probe.bind(address)
        except OSError as exc:
            if exc.errno == errno.EADDRINUSE:
                raise UsageError(
                    f"--port {port} is in use on {host} (another Snag Studio?); choose another, or --port 0 for a free one"
                ) from None
            if exc.errno == errno.EACCES:
                raise UsageError(f"--port {port}: not allowed to listen there (ports below 1024 need root)") from None
            raise UsageError(f"--host {host}: cannot listen there ({exc.strerror or exc})") from None


def register(subparsers) -> None:
    from snagstudio.errors import path_arg

    p = subparsers.add_parser("app", help="start the web app (viser) on http://127.0.0.1:8080")
    p.add_argument("--host", default="127.0.0.1", help="interface to bind (default 127.0.0.1, this machine only)")
    p.add_argument(
        "--port",
        type=_port,
        default=None,
        help="TCP port, 0..65535; one given must be free (default 8080, or the next free one when 8080 is taken; 0 picks a free one)",
    )
    start = p.add_mutually_exclusive_group()
    start.add_argument(
        "--design", type=path_arg, default=None, metavar="FILE", help="design JSON file to open (any weave: sheet, cone, saddle, column)"
    )
    start.add_argument("--resume", action="store_true", help="open the autosaved design")
    save = p.add_mutually_exclusive_group()
    save.add_argument(
        "--autosave", type=path_arg, default=None, metavar="FILE", help="autosave file (default $XDG_STATE_HOME/snagstudio/autosave.json)"
    )
    save.add_argument("--no-autosave", action="store_true", help="do not autosave")
    p.add_argument("--no-shadows", action="store_true", help="no shadows (software GL, tests)")
    shown = p.add_mutually_exclusive_group()
    shown.add_argument(
        "--target",
        type=path_arg,
        default=None,
        metavar="FILE",
        help="target surface (STL/PLY/OBJ, mm) to compare with (default: the shipped 9x9 calf patch)",
    )
    shown.add_argument("--no-target", action="store_true", help="open without a target (no deviation work)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from snagstudio.errors import InputError, OutputError, UsageError

    if args.resume and args.no_autosave:
        raise UsageError("--resume opens the autosaved design; it contradicts --no-autosave")
    if args.design is not None:
        from snagstudio.patterns import read_design_json

        read_design_json(args.design)  # a missing, folder or non-JSON file: its one line, before the app starts
    if args.autosave is not None and Path(args.autosave).is_dir():
        raise OutputError(f"--autosave {args.autosave} is a folder; give a file name such as {Path(args.autosave) / 'autosave.json'}")
    if args.target is not None and not Path(args.target).is_file():
        what = "is a folder, not a mesh file" if Path(args.target).is_dir() else "does not exist"
        raise InputError(f"--target {args.target} {what}")

    # a port asked for must be free; the default moves on to the next free one (the server logs its address)
    check_listen(args.host, args.port if args.port is not None else 0)
    from snagstudio.app.server import main

    return main(
        host=args.host,
        port=args.port if args.port is not None else DEFAULT_PORT,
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
