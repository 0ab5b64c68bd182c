"""Time ``solver.solve`` on the shipped patterns and on 9 x 9 ... 60 x 60 sheets.

    python benchmarks/solve.py [--repeat 7] [--out benchmarks/results]

Writes ``solve.md`` (markdown table) and ``solve.csv``: median wall time per rest shape with a cold
cache (trivial shape, mesh and assembly maps built each time) and a warm one (re-solving the same
design, as the app does for preview then final), Newton iterations, increments and degrees of freedom.
"""

from __future__ import annotations

import argparse
import csv
import os
import platform
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import numpy as np  # noqa: E402

import solver  # noqa: E402
from solver import morph  # noqa: E402
from scenes import shipped_patterns, size_scenes  # noqa: E402


def time_solve(pattern, preset: str, repeat: int, cold: bool, kernels: str = "auto"):
    times, shape = [], None
    for _ in range(repeat):
        if cold:
            morph._PREPARED.clear()
        t0 = time.perf_counter()
        shape = solver.solve(pattern, preset=preset, kernels=kernels)
        times.append(time.perf_counter() - t0)
    return statistics.median(times), shape


def machine() -> str:
    return f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}, numpy {np.__version__}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=7)
    ap.add_argument("--out", default=str(Path(__file__).resolve().parent / "results"))
    ap.add_argument("--quick", action="store_true", help="skip the 41 x 41 and 60 x 60 sheets")
    ap.add_argument("--skip", default="", help="comma-separated scene-name prefixes to leave out")
    ap.add_argument("--numpy-too", action="store_true",
                    help="also time the numpy reference kernels on sheets up to 500 cells (before/after ratio)")
    args = ap.parse_args()
    load0 = os.getloadavg()[0]
    scenes = {**{f"paper: {k}": v for k, v in shipped_patterns().items()}, **size_scenes()}
    if args.quick:
        scenes = {k: v for k, v in scenes.items() if not k.startswith(("41", "60"))}
    skip = tuple(p for p in args.skip.split(",") if p)
    if skip:
        scenes = {k: v for k, v in scenes.items() if not k.startswith(skip)}
    solver.solve(np.eye(3, dtype=bool))  # load (or compile) the kernels outside the timings
    rows = []
    for name, pattern in scenes.items():
        for preset in ("preview", "final"):
            n_rep = args.repeat if pattern.size <= 500 else 1  # the big sheets take seconds each
            t_cold, shape = time_solve(pattern, preset, n_rep, cold=True)
            t_warm, _ = time_solve(pattern, preset, n_rep, cold=False)
            st = shape.stats
            row = {
                "scene": name, "preset": preset, "cells": pattern.size, "dof": st["n_dof"],
                "median_ms_cold": round(1e3 * t_cold, 1), "median_ms_warm": round(1e3 * t_warm, 1),
                "ms_per_cell_cold": round(1e3 * t_cold / pattern.size, 3),
                "increments": st["increments"], "rejected": st["rejected"], "newton_iterations": st["iterations"],
                "factorizations": st["factorizations"],
                "ms_per_factorization": round(1e3 * t_warm / st["factorizations"], 2),
                "relative_residual": f"{st['relative_residual']:.1e}",
                "numpy_kernels_ms_warm": "",
            }
            if args.numpy_too and pattern.size <= 500:
                t_np, _ = time_solve(pattern, preset, n_rep, cold=False, kernels="numpy")
                row["numpy_kernels_ms_warm"] = round(1e3 * t_np, 1)
            rows.append(row)
            print(rows[-1], flush=True)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    with open(out / "solve.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    cols = list(rows[0])
    load1 = os.getloadavg()[0]
    lines = [f"Measured {time.strftime('%Y-%m-%d')} on {machine()}, load average {load0:.1f} at the start and "
             f"{load1:.1f} at the end; `python benchmarks/solve.py {' '.join(sys.argv[1:])}`: medians of {args.repeat} "
             "runs (1 run for sheets over 500 cells; cold: setup included; warm: same design re-solved; "
             "ms_per_factorization: warm time over factorizations, i.e. one Newton iteration's full cost; "
             "numpy_kernels_ms_warm: the same solve with the numpy reference kernels).", "",
             "| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    lines += ["| " + " | ".join(str(r[c]) for c in cols) + " |" for r in rows]
    (out / "solve.md").write_text("\n".join(lines) + "\n")
    print((out / "solve.md").read_text())


if __name__ == "__main__":
    main()
