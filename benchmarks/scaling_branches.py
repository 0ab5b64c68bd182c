"""The scaling study's curvatures at the stable rest shape against the path's symmetric end point.

    snagstudio scaling --out docs/scaling                       # stable rest shapes (the default)
    snagstudio scaling --path-end --out /tmp/scaling_path_end   # the path's end point, stable=False
    python benchmarks/scaling_branches.py docs/scaling/runs.csv /tmp/scaling_path_end/runs.csv

A centred square snag is symmetric about both diagonals; where its symmetric equilibrium is unstable, the rest
shape is one of two mirror images (x <-> y) that bend more about one axis than the other. Which axis is the
solver's branch convention, so per run this compares the larger and the smaller of |κ_x|, |κ_y| (the ``circle``
measure on all substrate nodes) with the symmetric state's |κ|, and fits log-log slopes as ``snagstudio scaling``
does (M/N ≥ 3 for panels a, b; the whole range for t and E). Writes ``benchmarks/results/scaling_branches.md``.
"""

from __future__ import annotations

import argparse
import datetime
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from snagstudio.provenance import commit, machine  # noqa: E402
from snagstudio.scaling import PANELS, fit_slope, read_csv, x_value  # noqa: E402

CLAIMS = {"M/N": "-1/3", "t": "+1/3", "E/E0": "0"}


def _key(r):
    return r["snag"], r["M"], r["N"], r["t_factor"], r["E_factor"]


def _slope(xs, ks, xq):
    x, k = np.asarray(xs, float), np.abs(np.asarray(ks, float))
    ok = np.isfinite(k) & (k > 0)
    if ok.sum() < 2:
        return float("nan")
    return fit_slope(x[ok], k[ok], 3.0 if xq == "M/N" else -np.inf)[0]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("stable_csv", type=Path)
    ap.add_argument("path_end_csv", type=Path)
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results")
    args = ap.parse_args()
    stable, path_end = read_csv(args.stable_csv), {_key(r): r for r in read_csv(args.path_end_csv)}
    lines = []
    rows = []
    for panel, (snag, xq) in PANELS.items():
        for N in sorted({r["N"] for r in stable}):
            runs = [
                r
                for r in stable
                if r["snag"] == snag
                and r["N"] == N
                and panel in str(r["panels"]).split(";")
                and r["status"] == "ok"
                and _key(r) in path_end
            ]
            if not runs:
                continue
            runs.sort(key=lambda r: x_value(r, xq))
            xs = [x_value(r, xq) for r in runs]
            kx = np.array([r["kx_circle"] for r in runs], float)
            ky = np.array([r["ky_circle"] for r in runs], float)
            major, minor = np.maximum(np.abs(kx), np.abs(ky)), np.minimum(np.abs(kx), np.abs(ky))
            px = np.array([path_end[_key(r)]["kx_circle"] for r in runs], float)
            py = np.array([path_end[_key(r)]["ky_circle"] for r in runs], float)
            switched = sum(int(r["switches"] or 0) > 0 for r in runs)
            drop = [path_end[_key(r)]["energy"] - r["energy"] for r in runs]
            rows.append(
                (
                    panel,
                    snag,
                    xq,
                    N,
                    len(runs),
                    switched,
                    max(drop),
                    *(_slope(xs, k, xq) for k in (kx, ky, major, minor, px, py)),
                    CLAIMS[xq],
                )
            )
    load = open("/proc/loadavg").read().split()[0] if Path("/proc/loadavg").exists() else "?"
    lines.append(
        f"Measured {datetime.date.today()} at commit {commit()} on {machine()}, load {load}; "
        f"from `{args.stable_csv}` (stable rest shapes) and "
        f"`{args.path_end_csv}` (`--path-end`), `python benchmarks/scaling_branches.py` (its docstring has "
        "the commands). κ: the `circle` measure on all substrate nodes, |κ| in 1/mm. major / minor: the larger "
        "and smaller of |κ_x|, |κ_y| of the rest shape; path end: the path's end point (a square's symmetric state has "
        "|κ_x| = |κ_y|). "
        "Slopes fitted like `snagstudio scaling` (M/N ≥ 3 for panels a, b).\n"
    )
    lines.append(
        "| panel | snag | x | N | runs | switched branch | largest ΔΠ (N·mm) | κ_x | κ_y | major | minor | "
        "path end κ_x | path end κ_y | paper |"
    )
    lines.append("|---|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|")
    for p, snag, xq, N, n, sw, dmax, *slopes, c in rows:
        lines.append(f"| {p} | {snag} | {xq} | {N} | {n} | {sw} | {dmax:.3g} | " + " | ".join(f"{v:+.3f}" for v in slopes) + f" | {c} |")
    args.out.mkdir(parents=True, exist_ok=True)
    text = "# Scaling study: stable rest shapes against the symmetric end point\n\n" + "\n".join(lines) + "\n"
    (args.out / "scaling_branches.md").write_text(text)
    print(text)


if __name__ == "__main__":
    main()
