"""The paper's elbow example (section 5, Fig. 5b ii), short: the GA designs snags in a cone weave so
that its rest shape fits an elbow-like target.

There is no elbow scan among the project's targets, so the target is analytic: the outer side of a
bent tube (tube radius 40 mm, bent centre line of radius 60 mm), sized for a cone of three 5 x 5
sectors (``solver.geometry.targets.elbow_for_cone(5)``), shipped as ``assets/targets/analytic_elbow_cone5.ply``.

    python docs/examples/elbow_cone.py                      # cone 5, population 20, 5 generations
    python docs/examples/elbow_cone.py --n 3 --population 6 --generations 1 --out /tmp/elbow
    python docs/examples/elbow_cone.py --make-target assets/targets/analytic_elbow_cone5.ply

The same run from the command line:

    snagstudio design --target assets/targets/analytic_elbow_cone5.ply --weave cone:5 \\
        --population 20 --generations 5 --out runs/elbow
    snagstudio solve runs/elbow/best.txt --out runs/elbow/best.ply

The paper's run is population 200 and up to 100 generations; this short one shows the pipeline
and the convergence of the first generations only.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
TARGET = ROOT / "assets" / "targets" / "analytic_elbow_cone5.ply"
#: how the shipped target was made (also in assets/targets/README.md)
TARGET_RESOLUTION = 41


def make_target(path=TARGET, n: int = 5) -> Path:
    """Write the elbow-like target for a cone of n (``solver.geometry.targets.elbow_for_cone``) as PLY, mm."""
    from solver.geometry.targets import elbow_for_cone
    from snagstudio.targets import save_mesh

    t = elbow_for_cone(n, resolution=TARGET_RESOLUTION)
    path = Path(path)
    save_mesh(path, t.vertices, t.faces)
    return path


def run(
    n: int = 5,
    population: int = 20,
    generations: int = 5,
    out="elbow-cone-out",
    seed: int = 0,
    workers: int | None = None,
    target=None,
    progress: bool = True,
):
    """Run the short GA on the cone of n against the elbow target and write its files to ``out``.

    Returns
    -------
    snagstudio.cmd_design.DesignResult
        Also printed: best fitness, solves, cache hit rate, time; ``out/best.txt`` is the pattern
        in the per-face form (``[weave cone:n]``), which ``snagstudio solve`` reads.
    """
    from snagstudio.cmd_design import design

    target = TARGET if target is None else target
    t0 = time.perf_counter()
    res = design(
        target,
        out=out,
        weave=f"cone:{n}",
        population=population,
        generations=generations,
        seed=seed,
        workers=workers,
        progress=progress,
        top_k=1,
    )
    elapsed = time.perf_counter() - t0
    g = res.ga
    print(
        json.dumps(
            {
                "weave": f"cone:{n}",
                "cells": int(res.weave.n_cells),
                "population": population,
                "generations": g.state.generation,
                "best_fitness": round(res.fitness, 4),
                "deviation_mm2": round(res.parts["deviation"], 4),
                "snags": int(res.parts["sparsity"]),
                "fitness_per_generation": [round(v, 4) for v in g.state.history["best"]],
                "solves": g.n_evaluations,
                "cache_hit_rate": round(g.cache_hit_rate, 3),
                "time_s": round(elapsed, 1),
                "out": str(res.out),
            }
        )
    )
    return res


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, default=5, help="cone sector size (cells per side; default 5)")
    ap.add_argument("--population", type=int, default=20)
    ap.add_argument("--generations", type=int, default=5)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--workers", type=int, default=None, help="worker processes (default all cores)")
    ap.add_argument("--out", default="elbow-cone-out")
    ap.add_argument("--target", default=None, help=f"target mesh (default {TARGET.relative_to(ROOT)})")
    ap.add_argument("--make-target", metavar="FILE", default=None, help="write the elbow target for --n and exit")
    args = ap.parse_args(argv)
    if args.make_target:
        print(make_target(args.make_target, args.n))
        return 0
    run(args.n, args.population, args.generations, args.out, args.seed, args.workers, args.target, progress=False)
    return 0


if __name__ == "__main__":
    sys.path.insert(0, str(ROOT))
    sys.exit(main())
