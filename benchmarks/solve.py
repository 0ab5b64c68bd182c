"""Time ``solver.solve`` on the shipped patterns and on 9 x 9 ... 60 x 60 sheets.

    python benchmarks/solve.py [--repeat 7] [--out benchmarks/results]

Writes ``solve.md`` (markdown table) and ``solve.csv``: median wall time per rest shape with a cold
cache (trivial shape, mesh and assembly maps built each time) and a warm one (re-solving the same
design, as the app does for preview then final), Newton iterations, increments and degrees of freedom.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import numpy as np  # noqa: E402

import solver  # noqa: E402
from solver.numerics import linsolve  # noqa: E402
from solver import morph
from report import measured, write_tables  # noqa: E402
from scenes import shipped_patterns, size_scenes  # noqa: E402


def solve_once(pattern, preset: str, cold: bool, backend: str = "auto", block: bool = True):
    """One timed solve; ``block=False`` switches the node-block factorization off (the size-based
    QDLDL / CHOLMOD choice that came before it)."""
    saved = linsolve.have_block
    if not block:
        linsolve.have_block = lambda: False
    try:
        if cold:
            morph.clear_prepared()
        t0 = time.perf_counter()
        shape = solver.solve(pattern, preset=preset, backend=backend)
        return time.perf_counter() - t0, shape
    finally:
        linsolve.have_block = saved
        if not block:
            morph.clear_prepared()  # no cached design without its block pattern for the next solve


def interleaved(pattern, preset: str, repeat: int, variants: dict) -> tuple[dict, object]:
    """Median time of every variant (name -> solve_once kwargs), run round-robin so that the machine's
    load drifts over all of them alike."""
    times = {k: [] for k in variants}
    shape = None
    for _ in range(repeat):
        for name, kw in variants.items():
            t, sh = solve_once(pattern, preset, **kw)
            times[name].append(t)
            if name == "cold":
                shape = sh
    return {k: statistics.median(v) for k, v in times.items()}, shape


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=7)
    ap.add_argument("--out", default=str(Path(__file__).resolve().parent / "results"))
    ap.add_argument("--quick", action="store_true", help="skip the 41 x 41 and 60 x 60 sheets")
    ap.add_argument("--skip", default="", help="comma-separated scene-name prefixes to leave out")
    ap.add_argument(
        "--numpy-too", action="store_true", help="also time the numpy reference kernels on sheets up to 500 cells (before/after ratio)"
    )
    ap.add_argument(
        "--size-based-too",
        action="store_true",
        help="also time cold solves without the node-block factorization (QDLDL below "
        f"{linsolve.CHOLMOD_MIN_DOF} free DOFs, CHOLMOD above: the linear solver before it)",
    )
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
            variants = {"cold": {"cold": True}, "warm": {"cold": False}}
            if args.size_based_too:
                variants["size_based_cold"] = {"cold": True, "block": False}
            if args.numpy_too and pattern.size <= 500:
                variants["numpy_warm"] = {"cold": False, "backend": "numpy"}
            t, shape = interleaved(pattern, preset, n_rep, variants)
            t_cold, t_warm = t["cold"], t["warm"]
            st = shape.stats
            row = {
                "scene": name,
                "preset": preset,
                "cells": pattern.size,
                "dof": st["n_dof"],
                "median_ms_cold": round(1e3 * t_cold, 1),
                "median_ms_warm": round(1e3 * t_warm, 1),
                "ms_per_cell_cold": round(1e3 * t_cold / pattern.size, 3),
                "increments": st["increments"],
                "rejected": st["rejected"],
                "newton_iterations": st["iterations"],
                "factorizations": st["factorizations"],
                "ms_per_factorization": round(1e3 * t_warm / st["factorizations"], 2),
                "relative_residual": f"{st['relative_residual']:.1e}",
                "size_based_ms_cold": round(1e3 * t["size_based_cold"], 1) if "size_based_cold" in t else "",
                "numpy_kernels_ms_warm": round(1e3 * t["numpy_warm"], 1) if "numpy_warm" in t else "",
            }
            rows.append(row)
            print(rows[-1], flush=True)
    header = (
        f"{measured(load0)}: medians of {args.repeat} "
        "runs (1 run for sheets over 500 cells; cold: setup included; warm: same design re-solved; "
        "ms_per_factorization: warm time over factorizations, i.e. one Newton iteration's full cost; "
        "size_based_ms_cold: cold, without the node-block factorization (QDLDL below "
        f"{linsolve.CHOLMOD_MIN_DOF} free DOFs, CHOLMOD above); "
        "numpy_kernels_ms_warm: the same solve with the numpy reference kernels; all variants of a row "
        "run round-robin)."
    )
    print(write_tables(args.out, "solve", header, rows))


if __name__ == "__main__":
    main()
