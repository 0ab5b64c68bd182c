"""Benchmark: rest shape of the paper's 21-ribbon cone (n = 7) with three sparse snags.

Run: ``python benchmarks/weaves3d.py [--repeats 5]``. Writes ``results/weaves3d.md``: per 3D weave (cone, saddle,
column, three snags each) the median time of ``solver.solve`` (preset "final"), iterations, the residual, and, as a
check of the path, the distance to a fine-ramp ("reference" preset) solution.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np

import solver
from solver.model import weaves3d
from report import machine, write_text


def three_snags(weave) -> np.ndarray:
    """(P,) bool: one snag in each sector at different places, so the three-fold symmetry breaks."""
    theta = np.zeros(weave.n_cells, dtype=bool)
    for f, r, c in ((0, 2, 2), (1, 4, 1), (2, 1, 5)):
        theta[np.flatnonzero((weave.address == (f, r, c)).all(axis=1))] = True
    return theta


def cases() -> dict:
    """The 3D weaves of the paper's Fig. 2 with three sparse snags each (the cone is the benchmark case)."""
    out = {}
    w = weaves3d.cone(7)
    out["cone n=7 (21 ribbons), 3 snags"] = (w, three_snags(w))
    w = weaves3d.saddle(4)
    th = np.zeros(w.n_cells, dtype=bool)
    for f, r, c in ((0, 1, 1), (2, 2, 1), (4, 1, 2)):
        th[np.flatnonzero((w.address == (f, r, c)).all(axis=1))] = True
    out["saddle n=4, 3 snags"] = (w, th)
    w = weaves3d.column(3, 3, 5)
    th = np.zeros(w.n_cells, dtype=bool)
    th[[5, w.n_cells // 2, w.n_cells - 7]] = True
    out["column 3x3x5 with cover, 3 snags"] = (w, th)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--out", default=str(Path(__file__).resolve().parent / "results"))
    args = ap.parse_args()
    load0 = os.getloadavg()[0]
    solver.solve(np.eye(3, dtype=bool))  # kernels loaded outside the timings
    lines = [
        f"Measured {time.strftime('%Y-%m-%d')} on {machine()}, load average {load0:.1f}; "
        f"`python benchmarks/weaves3d.py {' '.join(sys.argv[1:])}`: median of {args.repeats} solves "
        "(preset final, setup cached after the first), distance to the fine-ramp reference solve.",
        "",
        "| case | cells | DOF | median time (s) | Newton iterations | factorizations | relative residual "
        "| max distance to fine ramp (mm) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for name, (w, theta) in cases().items():
        times = []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            shape = solver.solve(theta, weave=w)
            times.append(time.perf_counter() - t0)
        ref = solver.solve(theta, weave=w, preset="reference")
        dev = float(np.abs(shape.nodes - ref.nodes).max())
        st = shape.stats
        lines.append(
            f"| {name} | {w.n_cells} | {st['n_dof']} | {statistics.median(times):.3f} | {st['iterations']} "
            f"| {st['factorizations']} | {st['relative_residual']:.1e} | {dev:.2e} |"
        )
        print(lines[-1], flush=True)
    print(write_text(Path(args.out) / "weaves3d.md", "\n".join(lines) + "\n"), end="")


if __name__ == "__main__":
    main()
