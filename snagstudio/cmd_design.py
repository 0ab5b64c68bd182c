"""cmd_design.py
----------------
``snagstudio design``: inverse design of a snag pattern for a target surface (paper section 5).

    snagstudio design --target FILE --size 9x9 --out DIR [--method M --max-solves N --time-limit S
                      --population P --generations G --lam L --seed S --dask ADDRESS --resume
                      --workers N --preset NAME]
    snagstudio design --target FILE --weave cone:5 --out DIR [...]

``--size MxN`` designs a flat sheet; ``--weave SPEC`` any weave: ``cone:N``, ``saddle:N``,
``column:AxBxH`` (closed), ``column:AxBxH,open``, ``sheet:MxN``, or a design ``.json`` file whose weave
is used (:func:`snagstudio.design.parse_weave_spec`). The paper's elbow example is a cone.

``--method`` picks the search (:mod:`solver.design.search`): ``descent`` (the default) or
``paper-ga`` (the paper's GA with its settings; also chosen when ``--population`` or ``--generations``
is given without ``--method``). ``--max-solves N`` (cache hits are free) and ``--time-limit S`` end the
search cleanly with the best pattern found; both count the whole run, including what came before a
``--resume``.

This module reads the options, checks them before any work, handles Ctrl-C / SIGTERM and prints the
result; the run itself, and the files it writes to DIR, are :func:`snagstudio.design_run.run_design`
(the web app runs the same function).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from snagstudio.design_run import (  # noqa: F401  (design, parse_size, resolve_options: the Python API, importable here)
    CHECKPOINT,
    RUN,
    DesignResult,
    parse_size,
    resolve_options,
    run_design,
)

design = run_design


def register(subparsers) -> None:
    from snagstudio.cmd_solve import add_material_arguments, add_max_cells_argument, add_preset_argument
    from snagstudio.errors import finite_float, int_at_least, path_arg
    from snagstudio.design import WEAVE_SPEC_HELP
    from solver.design.search import DEFAULT_METHOD, METHODS

    p = subparsers.add_parser(
        "design",
        help="inverse design: find the snag pattern whose rest shape fits a target",
        description="Inverse design (paper section 5): a search (by default a descent over single-cell flips; "
        "the paper's genetic algorithm with --method paper-ga) finds the snag pattern whose rest "
        "shape best fits a target surface. Sheets: --size 9x9. 3D weaves: --weave cone:5 (the "
        "paper's elbow example starts from a cone), saddle:7, column:3x3x5. best.txt is written "
        "in the format 'snagstudio solve' reads.",
    )
    p.add_argument(
        "--target",
        type=path_arg,
        default=None,
        metavar="FILE",
        help="target surface mesh (STL/PLY/OBJ, mm); required unless --resume (the run's own target)",
    )
    g = p.add_mutually_exclusive_group()
    g.add_argument("--size", default=None, metavar="MxN", help="sheet size in cells, e.g. 9x9 (default 9x9)")
    g.add_argument("--weave", default=None, metavar="SPEC", help=f"the weave to design instead of a sheet: {WEAVE_SPEC_HELP}")
    p.add_argument(
        "--out",
        type=path_arg,
        required=True,
        metavar="DIR",
        help="output folder (created if missing): checkpoint, best.txt, history.csv, ...",
    )
    p.add_argument(
        "--method",
        default=None,
        choices=METHODS,
        help=f"search method (default {DEFAULT_METHOD}; paper-ga: the paper's GA; see docs/inverse.md)",
    )
    p.add_argument(
        "--max-solves",
        type=int,  # its range is checked by run_design (exit 2 naming it), for main() and the API alike
        default=None,
        metavar="N",
        help="end after N solves (cache hits free), counted over the whole run including --resume (default: no limit)",
    )
    p.add_argument(
        "--time-limit",
        type=float,
        default=None,
        metavar="S",
        help="end after S seconds of search, counted over the whole run including --resume (default: no limit)",
    )
    p.add_argument(
        "--population", type=int_at_least(2), default=None, metavar="P", help="paper-ga: population size (default and paper: 200)"
    )
    p.add_argument(
        "--generations",
        type=int_at_least(0),
        default=None,
        metavar="G",
        help="paper-ga: maximum generations after the initial one (default and paper: 100)",
    )
    p.add_argument(
        "--lam", type=finite_float(0.0), default=None, metavar="L", help="sparsity weight λ, mm² per snag (default and paper: 0.3)"
    )
    p.add_argument(
        "--seed",
        type=int_at_least(0),
        default=None,
        metavar="S",
        help="random seed (default 0; runs are reproducible). The descent's first descents are the same for every seed; "
        "the seed picks its restarts",
    )
    p.add_argument(
        "--start",
        type=path_arg,
        default=None,
        metavar="FILE",
        help="descent: refine this pattern first, e.g. your own design (any pattern file 'snagstudio solve' reads, "
        "of the run's weave; default: none)",
    )
    p.add_argument(
        "--dask",
        metavar="ADDRESS",
        default=None,
        help="evaluate on an existing Dask cluster, e.g. tcp://host:8786 (default: local processes)",
    )
    again = p.add_mutually_exclusive_group()
    again.add_argument(
        "--resume", action="store_true", help="continue from DIR/checkpoint.npz (target, weave, λ, presets and material from DIR/run.json)"
    )
    again.add_argument(
        "--overwrite", action="store_true", help="start a new run in a DIR that holds a checkpoint (its files are removed first)"
    )
    p.add_argument("--workers", type=int_at_least(1), default=None, metavar="N", help="local worker processes (default: all cores)")
    add_preset_argument(p, help_text="solver preset during the search")
    add_preset_argument(p, help_text="solver preset of the final re-solve", flag="--final-preset")
    p.add_argument("--top", type=int_at_least(1), default=None, metavar="K", help="best patterns re-solved at the final preset (default 5)")
    p.add_argument("--quiet", "--no-progress", action="store_true", help="no progress bar")
    add_max_cells_argument(p)
    add_material_arguments(p, base="the --weave design file's material, else Mylar")
    p.set_defaults(func=run)


def _stop_once(signum, frame):
    # a second Ctrl-C while the workers are being ended must not cut that short (and leave them running)
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    from snagstudio.cli import Terminated

    raise Terminated() if signum == signal.SIGTERM else KeyboardInterrupt()


def run(args: argparse.Namespace) -> int:
    import signal
    import threading

    from snagstudio.cli import Terminated
    from snagstudio.errors import EXIT_INTERRUPTED, EXIT_TERMINATED

    previous = {}
    if threading.current_thread() is threading.main_thread():
        previous = {sig: signal.signal(sig, _stop_once) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        res = _run(args)
    except KeyboardInterrupt as exc:
        what = "terminated" if isinstance(exc, Terminated) else "interrupted"
        if (Path(args.out) / CHECKPOINT).is_file():
            best = " best so far in " + str(Path(args.out) / "best.txt") + ";" if (Path(args.out) / "best.txt").is_file() else ""
            print(f"\nsnagstudio design: {what};{best} continue with: snagstudio design --resume --out {args.out}", file=sys.stderr)
        else:
            print(f"\nsnagstudio design: {what} before the first generation was saved", file=sys.stderr)
        # the handlers stay ignoring (set by _stop_once): the command is ending, a second Ctrl-C changes nothing
        return EXIT_TERMINATED if isinstance(exc, Terminated) else EXIT_INTERRUPTED
    except BaseException:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        raise
    for sig, handler in previous.items():
        signal.signal(sig, handler)
    g = res.ga
    print(
        f"best fitness {res.fitness:.6g} (deviation {res.parts['deviation']:.4g} mm², {int(res.parts['sparsity'])} snags); "
        f"{g.reason or 'search ended'}; {g.n_evaluations} solves, cache hit rate {g.cache_hit_rate:.1%}; files in {res.out}"
    )
    print((res.out / "best.txt").read_text(encoding="utf-8"), end="")
    return 0


def _run(args: argparse.Namespace) -> DesignResult:
    from snagstudio.cmd_solve import check_cells, material_from_args
    from snagstudio.design_run import END_FILES, HISTORY, is_run_file
    from snagstudio.errors import InputError, OutputError, UsageError
    from snagstudio.export import check_not_inputs, check_output_folder

    out = Path(args.out)
    check_output_folder(out)
    run_file = out / RUN
    old = {}
    if args.resume:
        if not (out / CHECKPOINT).is_file():
            raise InputError(f"--resume: no checkpoint {out / CHECKPOINT}")
        try:
            old = json.loads(run_file.read_text(encoding="utf-8")) if run_file.is_file() else {}
        except (OSError, ValueError) as exc:
            raise InputError(f"--resume: cannot read {run_file}: {exc}") from None
    elif (out / CHECKPOINT).exists() and not args.overwrite:
        raise UsageError(
            f"--out {out} holds the checkpoint of another run: continue it with --resume, "
            "start again with --overwrite, or choose another --out folder"
        )
    target = args.target if args.target is not None else old.get("target")
    if target is None:
        raise UsageError("--target is required (unless --resume continues a run that names its target)")
    weave, size = args.weave, args.size
    weave_file = weave if weave is not None and str(weave).lower().endswith(".json") else None
    check_not_inputs([out / name for name in (CHECKPOINT, RUN, HISTORY, *END_FILES)], [target, weave_file, args.start], out)
    kept = [name for name in (HISTORY, *END_FILES) if (out / name).exists()]
    if run_file.exists() and not (out / CHECKPOINT).exists() and not is_run_file(run_file):
        kept.insert(0, RUN)  # a run stopped before its first checkpoint leaves a run.json: that one is replaced
    if kept and not args.resume and not args.overwrite:
        # a new run removes these before it starts; without a checkpoint they are not known to be a run's:
        # an output problem (exit 4), as for a file of the user's with an export's or a study's name
        raise OutputError(
            f"--out {out} holds {', '.join(kept)}, which a new run would replace: choose another --out folder, "
            "or --overwrite to replace them"
        )
    if weave is None and size is None and old:
        # the run's own weave: a sheet by its size, any other weave by its spec
        if old.get("size") is not None and str(old.get("weave", "")).startswith("sheet"):
            size = "x".join(str(v) for v in old["size"])
        elif old.get("weave") and not str(old["weave"]).startswith("<"):
            weave = old["weave"]
    base = None
    if weave is not None and str(weave).lower().endswith(".json"):
        from snagstudio.design_file import load_design

        base = load_design(weave, check_target=False).material  # the design's ribbons, not Mylar's
    elif old.get("material"):
        from solver.model.material import Material

        base = Material.from_dict(old["material"])
    material = material_from_args(args, base=base)
    lam = args.lam if args.lam is not None else float(old.get("lam", 0.3))
    preset = args.preset or old.get("preset", "final")
    try:
        if weave is None:
            M, N = parse_size("9x9" if size is None else size)  # --size "" is refused, not taken as 9x9
            spec = {"kind": "sheet", "M": M, "N": N}
        else:
            from snagstudio.design import parse_weave_spec

            spec = parse_weave_spec(weave)
    except (InputError, OutputError):
        raise
    except ValueError as exc:
        raise UsageError(str(exc) if weave is None else f"--weave: {exc}") from None
    from snagstudio.design import n_cells

    check_cells(n_cells(spec), args.max_cells)  # before anything of that size is built
    start = _start_pattern(args.start, weave, spec)
    return run_design(
        # run.json records it: absolute, so that --resume works from any folder
        str(Path(target).absolute()) if args.target is not None else target,
        parse_size("9x9" if size is None else size),
        out,
        weave=weave,
        population=args.population,
        generations=args.generations,
        lam=lam,
        seed=args.seed,
        dask=args.dask,
        resume=args.resume,
        workers=args.workers,
        preset=preset,
        final_preset=args.final_preset or old.get("final_preset", "final"),
        top_k=args.top if args.top is not None else int(old.get("top", 5)),
        material=material,
        progress=not args.quiet,
        check_fit=True,
        method=args.method,
        max_solves=args.max_solves,
        time_limit=args.time_limit,
        start=start,
    )


def _start_pattern(path, weave_spec, spec: dict):
    """The (P,) bool pattern of a --start file on the run's weave (``spec``), or None; errors name the file."""
    if path is None:
        return None
    from snagstudio.cmd_solve import read_solve_input
    from snagstudio.design import build_weave
    from snagstudio.errors import InputError

    face_spec = weave_spec if weave_spec is not None and not str(weave_spec).lower().endswith(".json") else None
    try:
        pattern = read_solve_input(path, face_spec)[1]
        return build_weave(spec).pattern_to_theta(pattern)
    except ValueError as exc:
        if hasattr(exc, "exit_code"):  # already one line naming the file or option
            raise
        named = str(path) in str(exc)  # the reader's message may name the file already
        raise InputError(f"--start: {exc}" if named else f"--start {path}: {exc}") from None
