"""Best fitness against number of rest-shape solves: the paper's GA against GA + bit-flip refinement.

    python benchmarks/ga_solves.py [--seeds 0,1] [--generations 12] [--population 40] [--local 8]

Targets are made from known patterns on 7 x 7 sheets: the filled smoothed rest shape
of the pattern with 0.05 mm noise and a random rigid motion, so the known pattern's own fitness (eq. (4),
λ = 0.3) is a fitness the search can reach. For every target, seed and variant the GA's history gives the
best fitness after each generation and the cumulative number of solves (cache hits excluded). Writes
``ga_solves.csv``, ``ga_solves.png`` (one panel per target, best fitness against solves) and
``ga_solves.md`` (per run: solves, final best, solves until the known pattern's fitness was reached).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

import solver
from solver.design.fitness import SnagFitness
from solver.design.state import GAOptions
from solver.design.ga import run_ga

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))  # the known-pattern targets the tests use too
from known_targets import known_target  # noqa: E402
from report import command, conditions, write_csv, write_markdown  # noqa: E402


def known_patterns() -> dict[str, np.ndarray]:
    out = {}
    p = np.zeros((7, 7), bool)
    p[1, 1] = p[5, 4] = True
    out["two single cells"] = p
    p = np.zeros((7, 7), bool)
    p[2:4, 2:4] = True
    out["2 x 2 block"] = p
    p = np.zeros((7, 7), bool)
    p[3, 1:5] = True
    out["1 x 4 strip"] = p
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="0,1")
    ap.add_argument("--generations", type=int, default=12)
    ap.add_argument("--population", type=int, default=40)
    ap.add_argument("--local", type=int, default=8, help="bit flips tried around the best per generation")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", default=str(Path(__file__).resolve().parent / "results"))
    args = ap.parse_args()
    seeds = [int(s) for s in args.seeds.split(",") if s]
    load0 = os.getloadavg()[0]
    t_start = time.perf_counter()
    rows, summary = [], []
    for tname, pattern in known_patterns().items():
        V, F = known_target(pattern)
        fitness = SnagFitness(V, F, solver.sheet(*pattern.shape), name=tname)
        known = float(fitness(pattern.reshape(-1)).value)
        for seed in seeds:
            for variant, local in (("paper GA", 0), (f"GA + local_search={args.local}", args.local)):
                opts = GAOptions(
                    population_size=args.population,
                    max_generations=args.generations,
                    seed=seed,
                    local_search=local,
                    stall_generations=max(args.generations, 1),
                )
                res = run_ga(fitness, fitness.n_genes, opts, n_workers=args.workers)
                h = res.state.history
                reached = next((int(e) for e, b in zip(h["evaluations"], h["best"]) if b <= known * (1 + 1e-9)), None)
                for g, e, b in zip(h["generation"], h["evaluations"], h["best"]):
                    rows.append(
                        {
                            "target": tname,
                            "variant": variant,
                            "seed": seed,
                            "generation": int(g),
                            "solves": int(e),
                            "best": float(b),
                            "known_pattern_fitness": known,
                        }
                    )
                summary.append(
                    {
                        "target": tname,
                        "known pattern L": f"{known:.3f}",
                        "seed": seed,
                        "variant": variant,
                        "solves": int(h["evaluations"][-1]),
                        "final best L": f"{h['best'][-1]:.3f}",
                        "solves to reach the known L": reached if reached is not None else "not reached",
                        "cache hit rate": f"{100 * res.cache_hit_rate:.0f} %",
                    }
                )
                print(summary[-1], flush=True)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    write_csv(out / "ga_solves.csv", rows)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    targets = list(known_patterns())
    fig, axes = plt.subplots(1, len(targets), figsize=(4.2 * len(targets), 3.6), squeeze=False)
    for ax, tname in zip(axes[0], targets):
        sel = [r for r in rows if r["target"] == tname]
        for variant, seed in sorted({(r["variant"], r["seed"]) for r in sel}):
            pts = [(r["solves"], r["best"]) for r in sel if r["variant"] == variant and r["seed"] == seed]
            ax.step(
                *zip(*pts),
                where="post",
                color="C0" if variant == "paper GA" else "C1",
                ls="-" if seed == seeds[0] else "--",
                label=f"{variant}, seed {seed}",
            )
        ax.axhline(sel[0]["known_pattern_fitness"], color="k", lw=0.8, ls=":", label="known pattern")
        ax.set_yscale("log")
        ax.set_title(tname)
        ax.set_xlabel("rest-shape solves")
        ax.set_ylabel("best fitness L (mm²)")
    axes[0][0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "ga_solves.png", dpi=110)
    header = (
        f"Measured {conditions(load0, t_start)}; {command()}: "
        f"population {args.population}, {args.generations} generations, paper proportions for elites and seeded "
        "rows, preset final, λ = 0.3; targets from known 7 x 7 patterns (0.05 mm noise, random rigid motion). "
        "Curves: `ga_solves.png`."
    )
    print(write_markdown(out / "ga_solves.md", header, list(summary[0]), summary), end="")


if __name__ == "__main__":
    main()
