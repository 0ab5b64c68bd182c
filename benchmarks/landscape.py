"""How rugged is a recovery target's fitness landscape? Descents of single flips from random patterns.

    python benchmarks/landscape.py [--targets 7x7-3-scattered,7x7-7-scattered] [--starts 30] [--seed 0]

For each target of ``results/recovery_targets/`` (``benchmarks/recovery.py`` wrote them, with their known
patterns): ``--starts`` descents, each from a random pattern of 4-9 snags, taking the first improving single
flip (cells in random order) until none improves. Solves are cached over the whole target, one per orbit of
the weave's symmetries as the search has them (``SnagFitness.symmetries()``: a square sheet's quarter turns).
Writes ``results/landscape.md``:
per target the known pattern's L, how many distinct local optima the descents ended at, their L above L_known
(min, median, max), whether one of them was the known pattern, and the solves.

A landscape with many local optima a few mm² above L_known is one where a local search needs many restarts
(``docs/inverse.md``, "Recovery benchmark").
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import numpy as np  # noqa: E402

from recovery import saved_target  # noqa: E402
from report import measured, write_markdown  # noqa: E402

OUT = Path(__file__).resolve().parent / "results"


def descents(fit, P: int, starts: int, rng: np.random.Generator, key):
    """``starts`` first-improvement descents of single flips over (P,) bool patterns, ``key(theta) -> bytes``
    naming the orbit a pattern's cached value is shared over: (list of (L, theta (P,) bool), solves)."""
    cache: dict[bytes, float] = {}

    def L(theta):
        k = key(theta)
        if k not in cache:
            cache[k] = fit(theta).value
        return cache[k]

    ends = []
    for _ in range(starts):
        x = np.zeros(P, dtype=bool)
        x[rng.choice(P, int(rng.integers(4, 10)), replace=False)] = True
        fx = L(x)
        improved = True
        while improved:
            improved = False
            for i in rng.permutation(P):
                c = x.copy()
                c[i] = ~c[i]
                fc = L(c)
                if fc < fx - 1e-9:
                    x, fx, improved = c, fc, True
                    break
        ends.append((fx, x))
    return ends, len(cache)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--targets", default="7x7-3-scattered,7x7-7-scattered", help="names in results/recovery_targets")
    ap.add_argument("--starts", type=int, default=30)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=str(OUT))
    args = ap.parse_args()
    load0 = os.getloadavg()[0]
    rows = []
    for name in args.targets.split(","):
        fit, weave, known = saved_target(name, OUT / "recovery_targets")
        Lk = fit(known).value
        t0 = time.perf_counter()
        sym = fit.symmetries()

        def key(theta):
            return sym.canonical(theta[None])[0][0]

        ends, solves = descents(fit, weave.n_cells, args.starts, np.random.default_rng(args.seed), key)
        gaps = np.array([v for v, _ in ends]) - Lk
        keys = {key(x) for _, x in ends}
        rows.append(
            {
                "target": name,
                "snags": int(known.sum()),
                "L_known": f"{Lk:.3f}",
                "descents": len(ends),
                "distinct local optima": len(keys),
                "L - L_known min / median / max": f"{gaps.min():.2f} / {np.median(gaps):.2f} / {gaps.max():.2f}",
                "known found": key(known) in keys,
                "solves": solves,
                "wall s": f"{time.perf_counter() - t0:.0f}",
            }
        )
        print(rows[-1], flush=True)
    header = (
        f"{measured(load0)}. Descents of single flips (first improvement, cells in random order) from random "
        f"patterns of 4-9 snags, seed {args.seed}; one solve per orbit of the weave's symmetries."
    )
    print(write_markdown(Path(args.out) / "landscape.md", header, list(rows[0]), rows))


if __name__ == "__main__":
    main()
