"""How far from the known pattern does the search's own descent still find it? Descents from perturbed answers.

    python benchmarks/basin.py [--targets 7x7-3-scattered,7x7-7-scattered] [--k 1,2,3] [--trials 5] [--seed 0]

For each target of ``results/recovery_targets/`` (``benchmarks/recovery.py`` wrote them, with their known
patterns) and each k: ``--trials`` descents of :func:`solver.design.search.descend` (the ``descent`` method's
local search with its default options: single flips, the linearised step, two-cell steps, groups) from the known
pattern with k of its snags removed, and as many from it with k snags added at random cells. A descent succeeds
when it ends at L <= L_known + 0.05, the recovery benchmark's test. Solves are shared over a target's descents
(one per orbit of the weave's symmetries); the table gives the median of each descent's patterns asked for.
Writes ``results/basin.md``.

A known pattern that descents find only from one or two flips away has a small basin: a search must land
that close to it by other means (``docs/inverse.md``, "Recovery benchmark").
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
from solver.design.search import descend  # noqa: E402

OUT = Path(__file__).resolve().parent / "results"
TOL = 0.05  # success: L <= L_known + TOL (benchmarks/recovery.py)


def perturbed(known: np.ndarray, k: int, kind: str, rng: np.random.Generator) -> np.ndarray:
    """The (P,) bool ``known`` with ``k`` of its snags removed (``kind="removed"``) or ``k`` snags added at cells
    without one (``"added"``), chosen at random."""
    x = known.copy()
    pool = np.flatnonzero(known if kind == "removed" else ~known)
    x[rng.choice(pool, min(k, len(pool)), replace=False)] = kind == "added"
    return x


def basin(fit, weave, known: np.ndarray, ks, trials: int, rng: np.random.Generator, tol: float = TOL):
    """Rows {kind, k, found, descents, median solves} of descents from perturbed ``known`` ((P,) bool)."""
    r = fit(known)
    Lk = float(getattr(r, "value", r))  # a FitnessRecord (SnagFitness) or a float
    state, rows = None, []
    for kind in ("removed", "added"):
        for k in ks:
            found, asked = 0, []
            for _ in range(trials):
                res = descend(fit, perturbed(known, k, kind, rng), weave=weave, state=state)
                state = res.state
                found += bool(res.best_score <= Lk + tol)
                asked.append(res.n_evaluations)
            rows.append({"kind": kind, "k": k, "found": found, "descents": trials, "median solves": int(np.median(asked))})
    return rows, len(state.cache)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--targets", default="7x7-3-scattered,7x7-7-scattered", help="names in results/recovery_targets")
    ap.add_argument("--k", default="1,2,3", help="snags removed or added")
    ap.add_argument("--trials", type=int, default=5)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=str(OUT))
    args = ap.parse_args()
    ks = [int(v) for v in args.k.split(",")]
    load0 = os.getloadavg()[0]
    rows = []
    for name in args.targets.split(","):
        fit, weave, known = saved_target(name, OUT / "recovery_targets")
        t0 = time.perf_counter()
        found, solves = basin(fit, weave, known, ks, args.trials, np.random.default_rng(args.seed))
        cells = {f"{r['kind']} {r['k']}": f"{r['found']}/{r['descents']} ({r['median solves']})" for r in found}
        rows.append({"target": name, "snags": int(known.sum()), **cells, "solves": solves, "wall s": f"{time.perf_counter() - t0:.0f}"})
        print(rows[-1], flush=True)
    header = (
        f"{measured(load0)}. Descents of the search's local search (`solver.design.search.descend`, default options) "
        f"from the known pattern with k snags removed or added at random, {args.trials} per k, seed {args.seed}: "
        f"how many end at L <= L_known + {TOL} (the median patterns each asked for); one solve per orbit of the "
        f"weave's symmetries, shared over a target's descents."
    )
    print(write_markdown(Path(args.out) / "basin.md", header, list(rows[0]), rows))


if __name__ == "__main__":
    main()
