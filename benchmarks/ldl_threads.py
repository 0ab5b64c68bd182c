"""The block factorization on one thread against two (``solver.backend.set_default_threads``), inside whole solves.

    python benchmarks/ldl_threads.py [--pairs 6] [--scenes "41x41 several blocks" "60x60 several blocks"]

From ``BLOCK_THREADS_MIN_NODES`` nodes the two halves of the elimination tree below its top separator are
factored at the same time, then the separator's rows (``solver.numerics.blockpattern.subtree_split``). Each pair of
``final`` solves (setup cached) runs once with one thread and once with two, back to back, and the time spent
in the block factorization is summed per solve; the ratios are taken pair by pair, so that the machine's drift
between pairs cancels. Writes ``results/ldl_threads.md``. The rest shapes must be equal bit for bit.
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
from report import conditions, write_text  # noqa: E402
from scenes import size_scenes  # noqa: E402

OUT = Path(__file__).resolve().parent / "results"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--pairs", type=int, default=6)
    ap.add_argument("--scenes", nargs="+", default=["41x41 several blocks", "60x60 several blocks"])
    ap.add_argument("--out", type=Path, default=OUT)
    args = ap.parse_args()
    spent = [0.0]
    block = linsolve.Factor._block

    def timed(self, A):
        t0 = time.perf_counter()
        try:
            return block(self, A)
        finally:
            spent[0] += time.perf_counter() - t0

    linsolve.Factor._block = timed
    load0 = os.getloadavg()[0]
    t_start = time.perf_counter()
    lines = [
        "| scene | nodes | split (rows in parallel) | factorizations | factorization, 1 thread (ms, median) | "
        "2 threads | ratio, pair by pair (median; range) | whole solve, 1 thread (s) | 2 threads | ratio | same shape |",
        "|---|---:|---|---:|---:|---:|---|---:|---:|---:|---|",
    ]
    from solver import backend

    try:
        for name in args.scenes:
            p = size_scenes()[name]
            w = solver.sheet(*p.shape)
            bp = morph.prepare_all(w, w.pattern_to_theta(p), solver.Material(), None)[5]
            solver.solve(p, preset="preview", tol=1e-2)  # setup cached, kernels warm
            rows = {1: [], 2: []}
            same = True
            ref = None
            for _ in range(args.pairs):
                for threads in (1, 2):
                    backend.set_default_threads(threads)
                    spent[0] = 0.0
                    t0 = time.perf_counter()
                    shape = solver.solve(p)
                    rows[threads].append((time.perf_counter() - t0, spent[0] / shape.stats["factorizations"]))
                    ref = shape.nodes if ref is None else ref
                    same &= bool(np.array_equal(shape.nodes, ref))
            f1 = [r[1] for r in rows[1]]
            f2 = [r[1] for r in rows[2]]
            ratio = [a / b for a, b in zip(f1, f2)]
            s1 = [r[0] for r in rows[1]]
            s2 = [r[0] for r in rows[2]]
            split = f"{bp.split[0]} + {bp.split[1] - bp.split[0]} of {bp.n}" if bp.split else "none"
            lines.append(
                f"| {name} | {bp.n} | {split} | {shape.stats['factorizations']} | {statistics.median(f1) * 1e3:.1f} | "
                f"{statistics.median(f2) * 1e3:.1f} | {statistics.median(ratio):.2f} ({min(ratio):.2f}-{max(ratio):.2f}) | "
                f"{statistics.median(s1):.2f} | {statistics.median(s2):.2f} | "
                f"{statistics.median([a / b for a, b in zip(s1, s2)]):.2f} | {'yes' if same else 'NO'} |"
            )
            print(lines[-1], flush=True)
    finally:
        backend.set_default_threads(None)
        linsolve.Factor._block = block
    text = (
        "# Block factorization: one thread against two, inside `final` solves\n\n"
        f"`python benchmarks/ldl_threads.py --pairs {args.pairs}` on {conditions(load0, t_start)}. Per factorization: the "
        "time in `Factor._block` (scatter and numeric factorization) over the solve's factorizations.\n\n" + "\n".join(lines) + "\n"
    )
    print(write_text(args.out / "ldl_threads.md", text))


if __name__ == "__main__":
    main()
