"""The scaling study's results (:mod:`snagstudio.scaling.runs` rows): fitted log-log slopes of |κ| beside the
paper's claimed exponents (``slopes.md``) and log-log panels like the paper's Fig. 4 (``fig4_*.png``)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from snagstudio.scaling.runs import NODE_SETS, PANELS, column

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
