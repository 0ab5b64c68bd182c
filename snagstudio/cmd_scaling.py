"""``snagstudio scaling``: the paper's scaling study (section 4, Fig. 4 a-f).

The runs and panels are described in :mod:`snagstudio.scaling`. Outputs in ``--out``:

    runs.csv               one row per run: parameters, solver stats, κ_x, κ_y of every measure
                           (``solver.measure.curvature.MEASURES``) on both node sets (all substrate nodes,
                           and "offsnag": substrate nodes not on a snag's boundary either)
    fig4_<measure>[_offsnag].png   log-log panels like the paper's (|κ| in 1/mm)
    slopes.md              fitted log-log slopes with their fit range beside the paper's claims, and the
                           date, commit and machine of the run

The model is not tuned here: Mylar defaults, the solver preset given by ``--preset``.
"""

from __future__ import annotations

import math
import re
import sys
import time
from pathlib import Path

from snagstudio.scaling.runs import NODE_SETS, build_jobs, read_csv, run_study, write_csv
from snagstudio.scaling.slopes import plot_panels, slopes_markdown


def _floats(text: str, option: str) -> list[float]:
    """Comma-separated positive finite numbers; ValueError naming ``option``."""
    try:
        vals = [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise ValueError(f"{option}: expected comma-separated numbers, got {text!r}") from None
    if not vals or any(not math.isfinite(v) or v <= 0 for v in vals):
        raise ValueError(f"{option}: expected positive numbers, got {text!r}")
    return vals


def _ints(text: str, option: str) -> list[int]:
    vals = _floats(text, option)
    if any(v != int(v) for v in vals):
        raise ValueError(f"{option}: expected whole numbers, got {text!r}")
    return [int(v) for v in vals]


def _figure_name(measure: str, nodes: str) -> str:
    """File of the panels of one curvature measure on one node set."""
    return f"fig4_{measure}{'' if nodes == 'substrate' else '_' + nodes}.png"


def register(subparsers) -> None:
    from snagstudio.cmd_solve import add_preset_argument
    from snagstudio.errors import finite_float, int_at_least, path_arg

    p = subparsers.add_parser(
        "scaling",
        help="run the paper's scaling study (Fig. 4) and write CSV, plots, slopes",
        description="The paper's scaling study (section 4, Fig. 4 a-f): solve square and strip snags over "
        "sheet sizes M, snag sizes N, thicknesses and moduli, and write runs.csv (one row per run), "
        "fig4_<measure>[_offsnag].png (log-log panels, |κ| in 1/mm) and slopes.md (fitted slopes "
        "beside the paper's claims) into --out, all at once when every run has finished.",
    )
    p.add_argument("--panels", default="abcdef", help="which panels of Fig. 4, letters a-f (default abcdef)")
    p.add_argument("--N", default="3,5,7", help="snag sizes N in cells, comma-separated odd numbers (default 3,5,7)")
    p.add_argument(
        "--m-max", type=int_at_least(3), default=31, metavar="M", help="largest sheet size M in cells for panels a, b (default 31)"
    )
    p.add_argument(
        "--m-values", default=None, metavar="M,M,..", help="explicit sheet sizes M in cells for panels a, b (default 3..--m-max)"
    )
    p.add_argument("--m-fixed", type=int_at_least(3), default=17, metavar="M", help="sheet size M in cells for panels c-f (default 17)")
    t_default, e_default = "0.25,0.397,0.63,1,1.587,2.52,4", "0.1,0.316,1,3.16,10"
    p.add_argument(
        "--t-factors", default=t_default, metavar="F,F,..", help=f"t / t0 (Mylar 0.1905 mm) for panels c, d (default {t_default})"
    )
    p.add_argument(
        "--E-factors", default=e_default, metavar="F,F,..", help=f"E / E0 (Mylar 3100 MPa) for panels e, f (default {e_default})"
    )
    p.add_argument(
        "--measure",
        default="circle,parabola,local,local-all",
        help="curvature measures for plots and table (default circle,parabola,local,local-all; the CSV always has all)",
    )
    p.add_argument(
        "--fit-min-ratio",
        type=finite_float(0.0, strict=True),
        default=3.0,
        metavar="R",
        help="fit the slopes of panels a, b over M/N >= R (default 3)",
    )
    add_preset_argument(p)
    p.add_argument(
        "--path-end",
        action="store_true",
        help="measure the path's end point instead of the stable rest shape (what a solver without the "
        "stability check reports; on symmetric snags it can be an unstable equilibrium)",
    )
    p.add_argument("--workers", type=int_at_least(1), default=2, metavar="N", help="processes (default 2: both cores)")
    p.add_argument("--out", type=path_arg, default="scaling", metavar="DIR", help="output folder (default: scaling, in the current folder)")
    p.add_argument(
        "--overwrite",
        action="store_true",
        help="replace or remove files in --out named as the study's (runs.csv, slopes.md, fig4_*.png) that no earlier "
        "study wrote there (without it they are refused, exit 4)",
    )
    p.add_argument("--quiet", "--no-progress", action="store_true", help="no progress bar")
    p.add_argument(
        "--from-csv", type=path_arg, default=None, metavar="FILE", help="skip solving: rebuild plots and slopes.md from an earlier runs.csv"
    )
    p.set_defaults(func=run)


def run(args) -> int:
    from solver.measure.curvature import MEASURES
    from snagstudio.errors import InputError, UsageError
    from snagstudio.export import StagedFolder, check_output_folder
    from snagstudio.provenance import provenance_line

    try:  # every option's value is checked before anything runs or is written
        panels = [c for c in args.panels.replace(",", "") if c.strip()]
        if not panels:
            raise ValueError("--panels: give at least one panel letter a-f")
        measures = [m.strip() for m in args.measure.split(",") if m.strip()]
        bad = [m for m in measures if m not in MEASURES]
        if bad or not measures:
            raise ValueError(f"--measure: unknown curvature measure(s) {bad}; choose from {', '.join(MEASURES)}")
        N_values = _ints(args.N, "--N")
        M_values = _ints(args.m_values, "--m-values") if args.m_values else list(range(3, args.m_max + 1))
        jobs = build_jobs(
            panels, N_values, M_values, args.m_fixed, _floats(args.t_factors, "--t-factors"), _floats(args.E_factors, "--E-factors")
        )
    except UsageError:
        raise
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    out = Path(args.out)
    check_output_folder(out)
    preset = args.preset or "final"
    if args.from_csv:
        try:
            rows = read_csv(Path(args.from_csv))
        except UnicodeDecodeError as exc:  # (a missing file is a FileNotFoundError naming it: exit 3 too)
            raise InputError(f"--from-csv {args.from_csv}: not UTF-8 text ({exc.reason} at byte {exc.start})") from None
        wall = float("nan")
    # the study's files: its runs (unless rebuilt from a CSV, which may be the folder's own), its table and the
    # figures of every measure, so that figures an earlier study drew of measures not asked for now are removed
    # with the runs they were drawn from
    names = re.compile(("" if args.from_csv else r"runs\.csv|") + r"slopes\.md|fig4_[A-Za-z0-9_-]+\.png")

    def log(message):
        print(message, file=sys.stderr)

    # the files appear together when all runs are done; Ctrl-C leaves none
    with StagedFolder(out, names=names, command="scaling", remove_unwritten=True, overwrite=args.overwrite, log=log) as staged:
        if not args.from_csv:
            t0 = time.perf_counter()
            rows = run_study(jobs, workers=args.workers, preset=preset, progress=not args.quiet, stable=not args.path_end)
            wall = time.perf_counter() - t0
            write_csv(rows, staged.dir / "runs.csv")
        md = slopes_markdown(rows, panels, measures, args.fit_min_ratio)
        solver_time = sum(r["seconds"] for r in rows)
        if args.from_csv:
            md += (
                f"\nRebuilt from {args.from_csv}: {len(rows)} runs, solver time summed over runs {solver_time:.1f} s. "
                f"{provenance_line().replace('Measured', 'Rebuilt', 1)}; the runs' own date, commit and machine are those of "
                "the run that wrote the CSV.\n"
            )
        else:
            md += (
                f"\n{len(rows)} runs in {wall:.1f} s wall time with {args.workers} worker(s), preset "
                f"'{preset}'{', path end' if args.path_end else ''}; solver time summed over runs {solver_time:.1f} s.\n"
                f"{provenance_line()}.\n"
            )
        (staged.dir / "slopes.md").write_text(md, encoding="utf-8")
        for nodes in NODE_SETS:
            for m in measures:
                plot_panels(rows, panels, m, nodes, staged.dir / _figure_name(m, nodes))
    n_failed = sum(r["status"] != "ok" for r in rows)
    done = f"from {args.from_csv}" if args.from_csv else f"in {wall:.1f} s"
    print(f"scaling: {len(rows)} runs ({n_failed} failed) {done} -> {out}: runs.csv, slopes.md, fig4_*.png")
    return 0
