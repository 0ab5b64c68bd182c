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
import time
from pathlib import Path

from snagstudio.scaling.runs import NODE_SETS, build_jobs, read_csv, run_study, write_csv
from snagstudio.scaling.slopes import plot_panels, slopes_markdown


def _floats(text: str) -> list[float]:
    try:
        vals = [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise ValueError(f"expected comma-separated numbers, got {text!r}") from None
    if not vals or any(not math.isfinite(v) or v <= 0 for v in vals):
        raise ValueError(f"expected positive numbers, got {text!r}")
    return vals


def _ints(text: str) -> list[int]:
    vals = _floats(text)
    if any(v != int(v) for v in vals):
        raise ValueError(f"expected whole numbers, got {text!r}")
    return [int(v) for v in vals]


def register(subparsers) -> None:
    from snagstudio.errors import int_at_least

    p = subparsers.add_parser(
        "scaling", help="run the paper's scaling study (Fig. 4) and write CSV, plots, slopes", description=__doc__.split("\n\n")[0]
    )
    p.add_argument("--panels", default="abcdef", help="which panels of Fig. 4 (letters a-f; default abcdef)")
    p.add_argument("--N", default="3,5,7", help="snag sizes N (odd; default 3,5,7)")
    p.add_argument("--m-max", type=int, default=31, help="largest sheet M for panels a, b (default 31)")
    p.add_argument("--m-values", default=None, help="explicit sheet sizes M for panels a, b (overrides --m-max)")
    p.add_argument("--m-fixed", type=int, default=17, help="sheet M for the t and E panels (default 17)")
    p.add_argument("--t-factors", default="0.25,0.397,0.63,1,1.587,2.52,4", help="t / t0 (Mylar 0.1905 mm) for panels c, d")
    p.add_argument("--E-factors", default="0.1,0.316,1,3.16,10", help="E / E0 (Mylar) for panels e, f")
    p.add_argument(
        "--measure", default="circle,parabola,local,local-all", help="curvature measures for plots and table (CSV always has all)"
    )
    p.add_argument("--fit-min-ratio", type=float, default=3.0, help="fit slopes of panels a, b over M/N >= this")
    p.add_argument("--preset", default="final", help="solver preset (final, preview, reference)")
    p.add_argument(
        "--path-end",
        action="store_true",
        help="measure the path's end point instead of the stable rest shape (what a solver without the "
        "stability check reports; on symmetric snags it can be an unstable equilibrium)",
    )
    p.add_argument("--workers", type=int_at_least(1), default=2, help="processes (default 2: both cores)")
    p.add_argument("--out", default="docs/scaling", help="output folder (default docs/scaling)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--from-csv", default=None, help="skip solving: rebuild plots and slopes.md from an earlier runs.csv")
    p.set_defaults(func=run)


def run(args) -> int:
    from solver.measure.curvature import MEASURES
    from solver.morph import PRESETS
    from snagstudio.errors import UsageError
    from snagstudio.provenance import provenance_line

    try:  # every option's value is checked before anything runs or is written
        panels = [c for c in args.panels.replace(",", "") if c.strip()]
        measures = [m.strip() for m in args.measure.split(",") if m.strip()]
        bad = [m for m in measures if m not in MEASURES]
        if bad or not measures:
            raise ValueError(f"unknown curvature measure(s) {bad}; choose from {', '.join(MEASURES)}")
        if args.preset not in PRESETS:
            raise ValueError(f"unknown solver preset {args.preset!r}; choose from {sorted(PRESETS)}")
        if args.workers < 1:
            raise ValueError(f"--workers must be >= 1, got {args.workers}")
        N_values = _ints(args.N)
        M_values = _ints(args.m_values) if args.m_values else list(range(3, args.m_max + 1))
        jobs = build_jobs(panels, N_values, M_values, args.m_fixed, _floats(args.t_factors), _floats(args.E_factors))
    except UsageError:
        raise
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        from snagstudio.errors import OutputError

        raise OutputError(f"--out {out} exists and is not a folder")
    if args.from_csv:
        rows = read_csv(Path(args.from_csv))
        out.mkdir(parents=True, exist_ok=True)
        wall = float("nan")
    else:
        out.mkdir(parents=True, exist_ok=True)
        t0 = time.perf_counter()
        rows = run_study(jobs, workers=args.workers, preset=args.preset, progress=not args.no_progress, stable=not args.path_end)
        wall = time.perf_counter() - t0
        write_csv(rows, out / "runs.csv")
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
            f"'{args.preset}'{', path end' if args.path_end else ''}; solver time summed over runs {solver_time:.1f} s.\n"
            f"{provenance_line()}.\n"
        )
    (out / "slopes.md").write_text(md)
    for nodes in NODE_SETS:
        for m in measures:
            plot_panels(rows, panels, m, nodes, out / f"fig4_{m}{'' if nodes == 'substrate' else '_' + nodes}.png")
    n_failed = sum(r["status"] != "ok" for r in rows)
    done = f"from {args.from_csv}" if args.from_csv else f"in {wall:.1f} s"
    print(f"scaling: {len(rows)} runs ({n_failed} failed) {done} -> {out}: runs.csv, slopes.md, fig4_*.png")
    return 0
