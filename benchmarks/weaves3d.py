"""Benchmark: rest shape of the paper's 21-ribbon cone (n = 7) with three sparse snags.

Run: ``python benchmarks/weaves3d.py [--repeats 5]``. Prints a markdown row with the median time of
``solver.solve`` (preset "final"), the residual, and, as a check of the path, the distance to a
fine-ramp ("reference" preset) solution.
"""

from __future__ import annotations

import argparse
import platform
import statistics
import time

import numpy as np

import solver
from solver import weaves3d


def three_snags(weave) -> np.ndarray:
    """(P,) bool: one snag in each sector at different places, so the three-fold symmetry breaks."""
    theta = np.zeros(weave.n_cells, dtype=bool)
    for f, r, c in ((0, 2, 2), (1, 4, 1), (2, 1, 5)):
        theta[np.flatnonzero((weave.address == (f, r, c)).all(axis=1))] = True
    return theta


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    w = weaves3d.cone(7)
    theta = three_snags(w)
    times = []
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        shape = solver.solve(theta, weave=w)
        times.append(time.perf_counter() - t0)
    ref = solver.solve(theta, weave=w, preset="reference")
    dev = float(np.abs(shape.nodes - ref.nodes).max())
    print(f"machine: {platform.processor() or platform.machine()}, python {platform.python_version()}")
    print("| case | cells | DOF | median time (s) | repeats | relative residual | max distance to fine ramp (mm) |")
    print("|---|---|---|---|---|---|---|")
    print(f"| cone n=7 (21 ribbons), 3 snags | {w.n_cells} | {shape.stats['n_dof']} | {statistics.median(times):.3f} "
          f"| {args.repeats} | {shape.stats['relative_residual']:.1e} | {dev:.2e} |")


if __name__ == "__main__":
    main()
