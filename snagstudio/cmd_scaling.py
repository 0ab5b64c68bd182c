"""``snagstudio scaling``: the paper's scaling study (section 4, Fig. 4 a-f).

Two snags on an M × M sheet: a symmetric N × N square at the centre ("square", left column of
Fig. 4) and a 1 × N strip along y at the centre ("strip", right column). Panels:

    a, b   κ against M/N for several N (t, E of Mylar)
    c, d   κ against t (a range around the Mylar thickness t0), fixed M, several N
    e, f   κ against E/E0 (E0 = Mylar), fixed M, several N

Every run is an independent ``solver.solve``; runs shared by several panels (e.g. t = t0 and E = E0)
are solved once. Runs go to a process pool (both cores). Outputs in ``--out``:

    runs.csv               one row per run: parameters, solver stats, κ_x, κ_y of every measure
                           (``solver.curvature.MEASURES``) on both node sets (all substrate nodes,
                           and "offsnag": substrate nodes not on a snag's boundary either)
    fig4_<measure>[_offsnag].png   log-log panels like the paper's (|κ| in 1/mm)
    slopes.md              fitted log-log slopes with their fit range beside the paper's claims

The model is not tuned here: Mylar defaults, the solver preset given by ``--preset``.
"""

from __future__ import annotations

import csv
import math
import os
import time
from pathlib import Path

import numpy as np

PANELS = {
    "a": ("square", "M/N"),
    "b": ("strip", "M/N"),
    "c": ("square", "t"),
    "d": ("strip", "t"),
    "e": ("square", "E/E0"),
    "f": ("strip", "E/E0"),
}
NODE_SETS = ("substrate", "offsnag")
# the paper's claims (section 4 and conclusions), exponent of |κ| per (snag, x-quantity, component)
CLAIMS = {
    ("square", "M/N", "kx"): -1 / 3,
    ("square", "M/N", "ky"): -1 / 3,
    ("strip", "M/N", "kx"): -1 / 3,
    ("strip", "M/N", "ky"): -1 / 3,
    ("square", "t", "kx"): 1 / 3,
    ("square", "t", "ky"): 1 / 3,
    ("strip", "t", "kx"): 1 / 3,
    ("strip", "t", "ky"): -1 / 3,
    ("square", "E/E0", "kx"): 0.0,
    ("square", "E/E0", "ky"): 0.0,
    ("strip", "E/E0", "kx"): 0.0,
    ("strip", "E/E0", "ky"): 0.0,
}
SLOPE_TOL = 0.1  # |fitted - claimed exponent| counted as "reproduced"


# ------------------------------------------------------------------------------------------ runs
def snag_pattern(snag: str, M: int, N: int) -> np.ndarray:
    """Centred N × N square or 1 × N strip along y on an M × M sheet.

    Returns
    -------
    pattern : (M, M) bool
    """
    if snag not in ("square", "strip"):
        raise ValueError(f"snag must be 'square' or 'strip', got {snag!r}")
    if N < 1 or M < N + 2:
        raise ValueError(f"snag size N={N} needs a sheet M >= N + 2 (substrate around it), got M={M}")
    if (M - N) % 2:
        raise ValueError(f"an N={N} snag cannot be centred on an M={M} sheet: M - N must be even")
    if snag == "strip" and M % 2 == 0:
        raise ValueError(f"a 1 x N strip cannot be centred on an even sheet (M={M})")
    p = np.zeros((M, M), dtype=bool)
    c = (M - N) // 2
    if snag == "square":
        p[c : c + N, c : c + N] = True
    else:
        p[(M - 1) // 2, c : c + N] = True  # one cell wide in x, N long in y
    return p


def build_jobs(panels, N_values, M_values, M_fixed, t_factors, E_factors) -> list[dict]:
    """All runs of the study, each once, with the panels that use it.

    Returns
    -------
    jobs : list of dict
        keys snag, M, N, t_factor, E_factor, panels (str, e.g. "a;c;e").
    """
    unknown = [p for p in panels if p not in PANELS]
    if unknown:
        raise ValueError(f"unknown panel(s) {unknown}; choose from {', '.join(PANELS)}")
    jobs: dict[tuple, set] = {}

    def add(panel, snag, M, N, tf, ef):
        snag_pattern(snag, M, N)  # validate now, before any solving
        jobs.setdefault((snag, M, N, float(tf), float(ef)), set()).add(panel)

    for panel in panels:
        snag, xq = PANELS[panel]
        for N in N_values:
            if xq == "M/N":
                Ms = [M for M in M_values if M >= N + 2 and (M - N) % 2 == 0]
                if not Ms:
                    raise ValueError(f"panel {panel}: no sheet size in {list(M_values)} fits N={N} (need M >= N + 2, M - N even)")
                for M in Ms:
                    add(panel, snag, M, N, 1.0, 1.0)
            elif xq == "t":
                for tf in t_factors:
                    add(panel, snag, M_fixed, N, tf, 1.0)
            else:
                for ef in E_factors:
                    add(panel, snag, M_fixed, N, 1.0, ef)
    return [dict(snag=k[0], M=k[1], N=k[2], t_factor=k[3], E_factor=k[4], panels=";".join(sorted(v))) for k, v in sorted(jobs.items())]


def run_job(job: dict, preset: str = "final", stable: bool = True) -> dict:
    """Solve one run and measure it (top level so a process pool can pickle it). ``stable=False``: the path's end
    point instead of the stable rest shape (``solver.SolverOptions.stable``), for comparison."""
    import solver
    from solver.curvature import all_curvatures, snag_corner_mask

    mat0 = solver.Material()
    mat = mat0.replace(t=mat0.t * job["t_factor"], E=mat0.E * job["E_factor"])
    pattern = snag_pattern(job["snag"], job["M"], job["N"])
    row = dict(job, M_over_N=job["M"] / job["N"], t=mat.t, E=mat.E, preset=preset, rule="stable" if stable else "path-end")
    t0 = time.perf_counter()
    try:
        shape = solver.solve(pattern, material=mat, preset=preset, stable=stable)
    except solver.SolverError as exc:
        row.update(status="failed", error=str(exc).replace("\n", " "), seconds=time.perf_counter() - t0)
        return row
    st = shape.stats
    row.update(
        status="ok",
        error="",
        seconds=time.perf_counter() - t0,
        increments=st.get("increments"),
        iterations=st.get("iterations"),
        relative_residual=st.get("relative_residual"),
        energy=shape.energy,
        stable_state=int(shape.stable),
        switches=len(st.get("switches", [])),
    )
    grid = shape.grid
    for nodes, exclude in (("substrate", None), ("offsnag", snag_corner_mask(pattern))):
        for measure, (kx, ky) in all_curvatures(grid, exclude).items():
            row[column("kx", measure, nodes)] = kx
            row[column("ky", measure, nodes)] = ky
    return row


def column(component: str, measure: str, nodes: str) -> str:
    """CSV column of one curvature: e.g. ``kx_circle`` or ``ky_local-all_offsnag``."""
    return f"{component}_{measure}" + ("" if nodes == "substrate" else f"_{nodes}")


def run_study(jobs: list[dict], workers: int = 2, preset: str = "final", progress: bool = True, stable: bool = True) -> list[dict]:
    """Run every job (in a pool of ``workers`` processes when > 1), with a tqdm progress bar.

    Returns
    -------
    rows : list of dict, in the order of ``jobs``.
    """
    from tqdm import tqdm

    rows: list = [None] * len(jobs)
    bar = tqdm(total=len(jobs), desc="scaling runs", unit="run", disable=not progress)
    if workers <= 1:
        for k, job in enumerate(jobs):
            rows[k] = run_job(job, preset, stable)
            bar.update()
    else:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor, as_completed

        # one BLAS thread per worker: the cores are shared by the runs, not by one run's BLAS
        saved = {k: os.environ.get(k) for k in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "SNAGSTUDIO_LDL_THREADS")}
        os.environ.update({k: "1" for k in saved})
        try:
            with ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn")) as pool:
                futures = {pool.submit(run_job, job, preset, stable): k for k, job in enumerate(jobs)}
                for fut in as_completed(futures):
                    rows[futures[fut]] = fut.result()
                    bar.update()
        finally:
            for k, v in saved.items():
                if v is None:
                    os.environ.pop(k, None)
                else:
                    os.environ[k] = v
    bar.close()
    return rows


# ------------------------------------------------------------------------------------------ outputs
def write_csv(rows: list[dict], path: Path) -> None:
    """Every run, one row, the union of all keys as columns (failed runs have empty κ columns)."""
    keys: list = []
    for r in rows:
        keys.extend(k for k in r if k not in keys)
    with open(path, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=keys, restval="")
        w.writeheader()
        w.writerows(rows)


def read_csv(path: Path) -> list[dict]:
    """Rows written by :func:`write_csv`, numbers converted back (empty cells -> NaN)."""
    if not path.is_file():
        raise FileNotFoundError(f"no runs file {path}")
    text_cols = {"snag", "panels", "preset", "rule", "status", "error"}
    int_cols = {"M", "N", "increments", "iterations", "stable_state", "switches"}
    rows = []
    with open(path, newline="") as fh:
        for k, r in enumerate(csv.DictReader(fh)):
            row = {}
            for key, v in r.items():
                if key in text_cols:
                    row[key] = v
                elif key in int_cols:
                    row[key] = int(v) if v != "" else None
                else:
                    try:
                        row[key] = float(v) if v != "" else float("nan")
                    except ValueError:
                        raise ValueError(f"{path}: row {k + 2}, column {key}: not a number: {v!r}") from None
            rows.append(row)
    if not rows or "kx_circle" not in rows[0]:
        raise ValueError(f"{path} is not a runs.csv of snagstudio scaling (no kx_circle column)")
    return rows


def x_value(row: dict, xq: str) -> float:
    return {"M/N": row["M_over_N"], "t": row["t"], "E/E0": row["E_factor"]}[xq]


def panel_series(rows, panel, measure, nodes):
    """{(N, component): (x (k,) float, |κ| (k,) float)} of a panel's successful runs, sorted by x."""
    snag, xq = PANELS[panel]
    out = {}
    for comp in ("kx", "ky"):
        col = column(comp, measure, nodes)
        for N in sorted({r["N"] for r in rows if panel in r["panels"].split(";")}):
            pts = [
                (x_value(r, xq), abs(r[col]))
                for r in rows
                if panel in r["panels"].split(";")
                and r["N"] == N
                and r["status"] == "ok"
                and np.isfinite(r.get(col, np.nan))
                and r[col] != 0
            ]
            pts.sort()
            out[(N, comp)] = (np.array([p[0] for p in pts]), np.array([p[1] for p in pts]))
    return out


def fit_slope(x: np.ndarray, k: np.ndarray, x_min: float = -np.inf) -> tuple[float, float, float, int]:
    """Least-squares slope of log|κ| against log x over x >= x_min.

    Returns
    -------
    slope, x_lo, x_hi, n : the slope (NaN with fewer than 2 points), the fit range, the points used.
    """
    use = x >= x_min
    if use.sum() < 2:
        return float("nan"), float("nan"), float("nan"), int(use.sum())
    slope = np.polyfit(np.log(x[use]), np.log(k[use]), 1)[0]
    return float(slope), float(x[use].min()), float(x[use].max()), int(use.sum())


def verdict(slope: float, claim: float) -> str:
    if not np.isfinite(slope):
        return "n/a"
    if abs(slope - claim) <= SLOPE_TOL:
        return "yes"
    if claim != 0 and np.sign(slope) == np.sign(claim):
        return "sign only"
    return "no"


def slope_table(rows, panels, measures, nodes, fit_min_ratio: float) -> list[dict]:
    """One entry per (panel, N, component) with the fitted slope of every measure."""
    table = []
    for panel in panels:
        snag, xq = PANELS[panel]
        series = {m: panel_series(rows, panel, m, nodes) for m in measures}
        keys = sorted(series[measures[0]])
        for N, comp in keys:
            claim = CLAIMS[(snag, xq, comp)]
            entry = dict(panel=panel, snag=snag, x=xq, N=N, comp=comp, claim=claim, fits={})
            for m in measures:
                x, k = series[m][(N, comp)]
                entry["fits"][m] = fit_slope(x, k, fit_min_ratio if xq == "M/N" else -np.inf)
            table.append(entry)
    return table


def _fmt_claim(c: float) -> str:
    return {1 / 3: "+1/3", -1 / 3: "-1/3", 0.0: "0"}.get(c, f"{c:+.3f}")


def slopes_markdown(rows, panels, measures, fit_min_ratio) -> str:
    """Markdown: slope tables per node set, the strip's κ_y > κ_x check and the failed runs."""
    lines = [
        "# Fitted log-log slopes of |κ| (paper Fig. 4)",
        "",
        f"Slope of log|κ| against log x by least squares. Fit range: M/N >= {fit_min_ratio:g} for "
        "panels a, b (the paper's claim is for large M/N); the whole range for t and E/E0 panels. "
        f"Verdict: **yes** if |slope − claim| ≤ {SLOPE_TOL:g}, **sign only** if only the sign agrees, "
        "**no** otherwise. Each cell: slope (range of x, number of runs) verdict.",
        "",
    ]
    for nodes in NODE_SETS:
        title = (
            "all substrate nodes (NaN only inside snag blocks)"
            if nodes == "substrate"
            else "substrate nodes off the snags (wall feet dropped too)"
        )
        lines += [
            f"## Nodes: {title}",
            "",
            "| panel | snag | x | N | κ | paper | " + " | ".join(measures) + " |",
            "|---|---|---|---|---|---|" + "---|" * len(measures),
        ]
        for e in slope_table(rows, panels, measures, nodes, fit_min_ratio):
            cells = []
            for m in measures:
                s, lo, hi, n = e["fits"][m]
                cells.append("n/a" if not np.isfinite(s) else f"{s:+.3f} ({lo:.3g}–{hi:.3g}, {n}) {verdict(s, e['claim'])}")
            lines.append(
                f"| {e['panel']} | {e['snag']} | {e['x']} | {e['N']} | {'κ_x' if e['comp'] == 'kx' else 'κ_y'} "
                f"| {_fmt_claim(e['claim'])} | " + " | ".join(cells) + " |"
            )
        lines.append("")
    # the qualitative claim: strip κ_y > κ_x
    strip = [r for r in rows if r["snag"] == "strip" and r["status"] == "ok"]
    if strip:
        lines += [
            "## Strip: is |κ_y| > |κ_x| (paper: always)?",
            "",
            "| measure | nodes | runs with \\|κ_y\\| > \\|κ_x\\| |",
            "|---|---|---|",
        ]
        for nodes in NODE_SETS:
            for m in measures:
                kx = np.array([abs(r[column("kx", m, nodes)]) for r in strip])
                ky = np.array([abs(r[column("ky", m, nodes)]) for r in strip])
                ok = np.isfinite(kx) & np.isfinite(ky)
                lines.append(f"| {m} | {nodes} | {int((ky[ok] > kx[ok]).sum())} of {int(ok.sum())} |")
        lines.append("")
    failed = [r for r in rows if r["status"] != "ok"]
    lines += [f"## Runs: {len(rows)} solved, {len(failed)} failed", ""]
    for r in failed:
        lines.append(f"- {r['snag']} M={r['M']} N={r['N']} t×{r['t_factor']:g} E×{r['E_factor']:g}: {r['error']}")
    return "\n".join(lines) + "\n"


def _short_tick(v: float, _pos=None) -> str:
    """Tick label "0.2", "5", ... at mantissas 1, 2, 5 only (denser labels overlap)."""
    if v <= 0:
        return ""
    mant = v / 10.0 ** math.floor(math.log10(v) + 1e-9)
    return f"{v:g}" if any(abs(mant - m) < 1e-6 for m in (1, 2, 5)) else ""


def plot_panels(rows, panels, measure, nodes, path: Path) -> None:
    """Log-log panels like Fig. 4: filled circles κ_x, open squares κ_y, one colour per N, and a
    dashed guide with the paper's exponent."""
    import matplotlib
    import matplotlib.ticker

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(3, 2, figsize=(9, 11), squeeze=False)
    for ax, panel in zip(axes.ravel(), "abcdef"):
        snag, xq = PANELS[panel]
        ax.set_title(f"({panel}) {snag}: κ vs {xq}")
        if panel not in panels:
            ax.axis("off")
            continue
        series = panel_series(rows, panel, measure, nodes)
        Ns = sorted({N for N, _ in series})
        colors = plt.cm.viridis(np.linspace(0, 0.85, max(len(Ns), 1)))
        allx, allk = [], []
        for c, N in zip(colors, Ns):
            for comp, mk, fill in (("kx", "o", c), ("ky", "s", "none")):
                x, k = series[(N, comp)]
                if len(x):
                    ax.plot(
                        x,
                        k,
                        marker=mk,
                        color=c,
                        mfc=fill,
                        ls="-" if comp == "kx" else "--",
                        label=f"{'κ_x' if comp == 'kx' else 'κ_y'} N={N}",
                    )
                    allx.append(x)
                    allk.append(k)
        if allx:
            x = np.concatenate(allx)
            k = np.concatenate(allk)
            xs = np.geomspace(x.min(), x.max(), 20)
            for comp_claim in sorted({CLAIMS[(snag, xq, c)] for c in ("kx", "ky")}):
                ax.plot(
                    xs,
                    np.exp(np.mean(np.log(k))) * (xs / np.exp(np.mean(np.log(x)))) ** comp_claim,
                    color="0.5",
                    ls=":",
                    lw=1.5,
                    label=f"paper slope {_fmt_claim(comp_claim)}",
                )
            ax.set_xscale("log")
            ax.set_yscale("log")
            short = matplotlib.ticker.FuncFormatter(_short_tick)  # "2" not "2x10^0": no overlap
            ax.xaxis.set_major_formatter(short)
            ax.xaxis.set_minor_formatter(short)
        ax.set_xlabel({"M/N": "M/N", "t": "t (mm)", "E/E0": "E/E0"}[xq])
        ax.set_ylabel("|κ| (1/mm)")
        if allx:
            ax.legend(fontsize=6)
        ax.grid(True, which="both", lw=0.3)
    fig.suptitle(f"Snag curvature scaling, measure '{measure}', nodes: {nodes}")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


# ------------------------------------------------------------------------------------------ CLI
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
    from solver.curvature import MEASURES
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
