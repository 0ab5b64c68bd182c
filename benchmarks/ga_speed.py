"""Speed of the paper-settings GA: a 9 x 9 sheet against the calf patch.

    python benchmarks/ga_speed.py [--generations 3] [--workers 2] [--seed 0] [--no-split] [--no-preview]
    python benchmarks/ga_speed.py --generations 100          # the paper's full 200 x 100 run

Runs :func:`snagstudio.cmd_design.design` with the paper's GA settings (population 200, 10 elites, crossover
fraction 0.8, mutation rate 0.3, λ = 0.3, search and final preset ``final``), the same path as
``snagstudio design --target assets/targets/calf_9x9.ply --size 9x9 --generations G --seed 0 --quiet``, and
writes ``results/ga_speed.md`` and ``results/ga_speed.csv``:

* per generation: wall time, new solves, cache hits (look-ups answered by the cache), best and mean L, mean
  snags per individual, 1-minute load average;
* the split of one evaluation's time, measured afterwards in this process (serial, one pattern at a time)
  over the distinct patterns of generation 0 and of the last generation: the rest-shape solve, the smoothing
  (snag tops and walls removed), the registration with the exact distances, and the fitness arithmetic;
  "left" is the GA's wall time per solve times the number of workers minus that in-process mean, i.e. what
  the pool, the IPC, the cache, the checkpoints and the machine's other load cost;
* ``preview`` against ``final`` on the same patterns: time, Spearman rank correlation of L, max |ΔL|.

Timings depend on the machine's load (2 shared cores); the load averages are written beside them.
"""

from __future__ import annotations

import argparse
import os
import shlex
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
TARGET = ROOT / "assets" / "targets" / "calf_9x9.ply"


def time_split(fitness, patterns: np.ndarray, preset: str | None = None) -> dict[str, np.ndarray]:
    """Time the parts of L(θ) for each pattern, serially in this process.

    Parameters
    ----------
    fitness : solver.design.fitness.SnagFitness
    patterns : (K, P) bool
        Design vectors.
    preset : str, optional
        Solver preset (default the fitness's own).

    Returns
    -------
    dict of str -> (K,) float
        ``solve``, ``smooth``, ``register`` and ``fitness`` (the arithmetic of eq. (4)) in s, ``total`` (their
        sum), ``value`` (L, or the penalty when the pattern has no rest shape or no substrate) and
        ``snags``. The steps are those of :meth:`SnagFitness.evaluate`; ``value`` equals its result.
    """
    from solver.measure.deviation import deviation
    from solver.morph import SolverError, solve
    from solver.geometry.smooth import smoothed_surface

    preset = fitness.preset if preset is None else preset
    names = ("solve", "smooth", "register", "fitness", "total", "value", "snags")
    out = {k: np.zeros(len(patterns)) for k in names}
    solve(patterns[0], weave=fitness.weave, material=fitness.material, preset=preset)  # compiled kernels warm
    for i, theta in enumerate(np.asarray(patterns, dtype=bool)):
        n_snags = int(theta.sum())
        t0 = time.perf_counter()
        value = None
        t1 = t2 = t3 = None
        try:
            shape = solve(theta, weave=fitness.weave, material=fitness.material, preset=preset)
            t1 = time.perf_counter()
            nodes = smoothed_surface(shape).nodes
            t2 = time.perf_counter()
            dev = deviation(nodes, fitness.target, **fitness.register_options)
            t3 = time.perf_counter()
            value = float(dev.mean_squared) + fitness.lam * n_snags
        except (SolverError, ValueError, np.linalg.LinAlgError):
            value = fitness.penalty + fitness.lam * n_snags
        t4 = time.perf_counter()
        t1, t2, t3 = (t1 or t4), (t2 or t4), (t3 or t4)
        out["solve"][i], out["smooth"][i], out["register"][i], out["fitness"][i] = t1 - t0, t2 - t1, t3 - t2, t4 - t3
        out["total"][i], out["value"][i], out["snags"][i] = t4 - t0, value, n_snags
    return out


#: the compiled kernels a solve spends its time in, as (module, class or None, attribute, group)
KERNELS = (
    ("solver.numerics.kernels", "FusedSystem", "assemble_energy", "residual and tangent (fused kernel)"),
    ("solver.numerics.kernels", "FusedSystem", "energy", "energy (line search)"),
    ("solver.numerics.kernels", "FusedSystem", "hinge_load", "other compiled kernels"),
    ("solver.numerics.kernels", "FusedSystem", "predicted_bar_force", "other compiled kernels"),
    ("solver.numerics.linsolve", "Factor", "refactor", "block LDLᵀ factorization"),
    ("solver.numerics.linsolve", "Factor", "_block", "block LDLᵀ factorization"),
    ("solver.numerics.linsolve", "Factor", "solve", "triangular solves"),
    ("solver.numerics.linsolve", "Factor", "solve_finite", "triangular solves"),
    ("solver.numerics.kernels", "FusedSystem", "trial_energy", "energy (line search)"),
    ("solver.numerics.kernels", "FusedSystem", "free_step", "other compiled kernels"),
    ("solver.numerics.kernels", None, "max_abs_diff", "other compiled kernels"),
    # the line search's full-step trial fused with the next assembly: mostly assembly (its energy is a by-product)
    ("solver.numerics.kernels", "FusedSystem", "trial_assemble", "residual and tangent (fused kernel)"),
    ("solver.morph.api", None, "prepare_all", "setup (trivial shape, mesh, maps, ordering)"),
)
#: the groups of :data:`KERNELS` that are the solve's compiled arithmetic (all but the setup)
COMPILED = {g for *_, g in KERNELS[:-1]}


def kernel_split(fitness, patterns: np.ndarray) -> dict[str, float]:
    """Mean seconds per evaluation spent in each group of :data:`KERNELS`, in the registration, and in the
    rest, over ``patterns`` (K, P) bool, serially in this process (each function wrapped by a timer for the
    measurement only; the wrappers' own ~1 µs per call is counted in the group)."""
    import importlib

    acc: dict[str, float] = {}
    saved = []
    depth = [0]  # a timed call inside another (assemble in assemble_energy, free_step in trial_assemble) counts once

    def timed(f, group):
        def g(*a, **k):
            if depth[0]:
                return f(*a, **k)
            depth[0] += 1
            t0 = time.perf_counter()
            try:
                return f(*a, **k)
            finally:
                acc[group] = acc.get(group, 0.0) + time.perf_counter() - t0
                depth[0] -= 1

        return g

    for mod, cls, attr, group in KERNELS:
        owner = importlib.import_module(mod)
        owner = getattr(owner, cls) if cls else owner
        saved.append((owner, attr, owner.__dict__[attr]))
        setattr(owner, attr, timed(getattr(owner, attr), group))
    try:
        s = time_split(fitness, patterns)
    finally:
        for owner, attr, f in saved:
            setattr(owner, attr, f)
    n = len(patterns)
    out = {k: v / n for k, v in acc.items()}
    out["registration (exact distances)"] = float(s["register"].mean())
    out["total"] = float(s["total"].mean())
    out["rest (Python step control, smoothing, glue)"] = out["total"] - sum(v for k, v in out.items() if k != "total")
    return out


def _trivial_fitness(theta):
    """A fitness that costs nothing: what is left of a task's time is the pool's hand-off."""
    return float(np.count_nonzero(theta))


def pool_round_trip(n_genes: int, n_workers: int, n_tasks: int = 1000) -> float:
    """Seconds per task of the GA's process pool (:class:`solver.design.executors.Evaluator`, the path
    :func:`run_ga` uses) on a fitness that costs nothing: packing, pickling, IPC and unpacking."""
    from solver.design.executors import Evaluator
    from solver.design.state import pack

    rng = np.random.default_rng(0)
    keys = [pack(rng.random(n_genes) < 0.4) for _ in range(n_tasks)]
    with Evaluator(_trivial_fitness, n_genes, "process", n_workers, None) as evaluate:
        evaluate(keys[: 2 * n_workers])  # workers started
        t0 = time.perf_counter()
        evaluate(keys)
        return (time.perf_counter() - t0) / n_tasks


def spearman(a: np.ndarray, b: np.ndarray) -> float:
    """Spearman rank correlation of two (K,) float arrays (scipy.stats)."""
    from scipy.stats import spearmanr

    return float(spearmanr(a, b).statistic)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--generations", type=int, default=3, help="generations after generation 0 (default 3; 100 = full)")
    ap.add_argument("--workers", type=int, default=None, help="worker processes (default: all cores)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--target", default=str(TARGET))
    ap.add_argument("--run-dir", default=None, help="design output folder (default: a temporary one)")
    ap.add_argument(
        "--budget-min",
        type=float,
        default=None,
        help="stop the search after the generation that passes this many minutes (resumable; the table then says so)",
    )
    ap.add_argument("--no-split", action="store_true", help="skip the per-evaluation time split")
    ap.add_argument("--no-preview", action="store_true", help="skip the preview-against-final comparison")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results"))
    args = ap.parse_args()

    from snagstudio.design_run import history_csv as _history_csv, npz_bytes as _npz_bytes, run_design as design
    from solver.design.fitness import SnagFitness
    from solver.design.state import GAState
    from report import markdown_table, write_csv

    command = "python benchmarks/ga_speed.py " + " ".join(shlex.quote(a) for a in sys.argv[1:])
    load_start = os.getloadavg()
    started = time.strftime("%Y-%m-%d %H:%M:%S")
    per_gen = []  # (wall clock at the generation's end, 1-min load, mean snags)
    pop0 = {}

    def on_generation(state: GAState):
        # the checkpoint design() has just written, timed again here (same calls)
        tc = time.perf_counter()
        _npz_bytes(state.to_arrays()), _history_csv(state.history)
        tc = time.perf_counter() - tc
        per_gen.append((tc, os.getloadavg()[0], float(state.population.sum(axis=1).mean())))
        if state.generation == 0:
            pop0["population"] = state.population.copy()
        print(
            f"generation {state.generation}: best {state.history['best'][-1]:.5g}, "
            f"{state.history['evaluations'][-1]} solves, {state.history['time'][-1]:.1f} s",
            flush=True,
        )

    tmp = None
    run_dir = args.run_dir
    if run_dir is None:
        tmp = tempfile.TemporaryDirectory(prefix="ga_speed_")
        run_dir = tmp.name
    t0 = time.perf_counter()
    budget = None if args.budget_min is None else t0 + 60.0 * args.budget_min
    res = design(
        args.target,
        (9, 9),
        run_dir,
        generations=args.generations,
        seed=args.seed,
        workers=args.workers,
        progress=False,
        callback=on_generation,
        should_stop=None if budget is None else (lambda: time.perf_counter() > budget),
    )
    wall = time.perf_counter() - t0
    load_end = os.getloadavg()
    n_workers = args.workers or os.cpu_count() or 1
    h = res.ga.state.history

    rows = []
    for g in range(len(h["generation"])):
        prev = lambda k: h[k][g - 1] if g else 0
        new = int(h["evaluations"][g] - prev("evaluations"))
        req = int(h["requests"][g] - prev("requests"))
        rows.append(
            {
                "generation": int(h["generation"][g]),
                "time_s": round(h["time"][g] - prev("time"), 3),
                "cumulative_s": round(h["time"][g], 3),
                "new_solves": new,
                "cache_hits": req - new,
                "best_L": round(h["best"][g], 6),
                "mean_L": round(h["mean"][g], 4),
                "mean_snags": round(per_gen[g][2], 2) if g < len(per_gen) else "",
                "load_1min": round(per_gen[g][1], 2) if g < len(per_gen) else "",
                "checkpoint_ms": round(1e3 * per_gen[g][0], 2) if g < len(per_gen) else "",
            }
        )
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    write_csv(out / "ga_speed.csv", rows)

    search = float(h["time"][-1])
    solves, requests = int(h["evaluations"][-1]), int(h["requests"][-1])
    lines = [
        "# GA speed: paper settings, 9 x 9 sheet, calf patch",
        "",
        f"Measured {started}, `{command}` ({os.cpu_count()} cores, {n_workers} worker processes). Load average "
        f"(1, 5, 15 min) {load_start[0]:.2f}, {load_start[1]:.2f}, {load_start[2]:.2f} at the start and "
        f"{load_end[0]:.2f}, {load_end[1]:.2f}, {load_end[2]:.2f} at the end.",
        "",
        f"Equivalent command: `snagstudio design --target {os.path.relpath(args.target, ROOT)} --size 9x9 "
        f"--generations {args.generations} --seed {args.seed} --out DIR --quiet`.",
        "",
        f"**{len(rows) - 1} generations after generation 0: search {search:.1f} s, whole call {wall:.1f} s "
        f"(pool start and final re-solve included); {solves} solves for {requests} look-ups, cache hit rate "
        f"{100 * res.ga.cache_hit_rate:.1f} %; best L {res.ga.best_score:.6g} (final preset: {res.fitness:.6g}); "
        f"stop: {res.ga.reason}.**",
        "",
        *markdown_table(list(rows[0]), rows),
    ]

    if not args.no_split:
        fit = SnagFitness(*_target_arrays(args.target), res.weave)
        pats = [pop0["population"], res.ga.state.population][: 1 if res.ga.state.generation == 0 else 2]
        labels = ["generation 0", f"generation {res.ga.state.generation}"]
        ipc = pool_round_trip(res.weave.n_cells, n_workers)
        lines += [
            "",
            "## Time of one evaluation (serial, in this process, after the run)",
            "",
            f"Load average at the start of the split: {os.getloadavg()[0]:.2f}. "
            "'left' = the GA's wall time per new solve x workers − the in-process mean. Of it, the pool's "
            f"hand-off of one task (pack, pickle, IPC, unpack; {n_workers} workers, a fitness that costs "
            f"nothing, 1000 tasks) took {1e3 * ipc:.3f} ms, and writing the checkpoint and history "
            f"{1e3 * float(np.median([p[0] for p in per_gen])):.1f} ms per generation (median; column "
            "checkpoint_ms). The rest of 'left' is the difference in CPU share between the run and this serial "
            "measurement (other jobs on the machine): positive when the workers waited for a core, "
            "negative when this measurement ran under more load than the run.",
            "",
            "| patterns | distinct | solve median / mean (ms) | smoothing | registration | fitness arithmetic "
            "| in-process total median / mean | GA wall per solve x workers | left |",
            "|---|---|---|---|---|---|---|---|---|",
        ]
        split_rows = []
        for label, P, gen in zip(labels, pats, (0, res.ga.state.generation)):
            P = np.unique(P, axis=0)
            s = time_split(fit, P)
            r = rows[gen]
            per_solve = r["time_s"] * n_workers / max(r["new_solves"], 1) if r["new_solves"] else float("nan")
            left = per_solve - float(s["total"].mean())

            def ms(k):
                return f"{1e3 * np.median(s[k]):.2f} / {1e3 * s[k].mean():.2f}"

            lines.append(
                f"| {label} | {len(P)} | {ms('solve')} | {ms('smooth')} | {ms('register')} | {ms('fitness')} "
                f"| {ms('total')} | {1e3 * per_solve:.1f} | {1e3 * left:.1f} |"
            )
            split_rows.append((label, P, s))
        # what the solves of the whole run cost, and what the compiled kernels alone would take
        keys = list(res.ga.state.cache)
        rng = np.random.default_rng(args.seed)
        from solver.design.state import unpack

        sample = np.array([unpack(keys[i], res.weave.n_cells) for i in rng.choice(len(keys), min(200, len(keys)), replace=False)])
        ks = kernel_split(fit, sample)
        compiled = sum(v for k, v in ks.items() if k in COMPILED)
        lines += [
            "",
            f"## Where an evaluation's time goes ({len(sample)} patterns drawn from all {solves} solved, serial)",
            "",
            f"Load average at the start: {os.getloadavg()[0]:.2f}. Each part's mean per evaluation; the compiled "
            "kernels are timed around their calls.",
            "",
            "| part | ms per evaluation | share |",
            "|---|---:|---:|",
        ]
        for k, v in sorted(ks.items(), key=lambda kv: -kv[1]):
            if k != "total":
                lines.append(f"| {k} | {1e3 * v:.2f} | {100 * v / ks['total']:.0f} % |")
        lines += [
            f"| **total** | **{1e3 * ks['total']:.2f}** | |",
            "",
            f"The compiled kernels of the solve alone (fused kernel, energy, factorization, triangular solves, "
            f"other) take {1e3 * compiled:.1f} ms per evaluation: the run's {solves} solves on {n_workers} "
            f"workers would need {solves * compiled / n_workers:.0f} s for them alone, "
            f"{solves * ks['total'] / n_workers:.0f} s with everything else (the aim is 180 s for the full 200 x 100 run).",
        ]
        if not args.no_preview:
            lines += [
                "",
                "## Search preset: preview against final (same patterns, serial)",
                "",
                "| patterns | final median / sum (ms / s) | preview median / sum | Spearman of L | max abs ΔL (mm²) | same best |",
                "|---|---|---|---|---|---|",
            ]
            for label, P, s in split_rows:
                p = time_split(fit, P, preset="preview")
                d = np.abs(p["value"] - s["value"])
                lines.append(
                    f"| {label} | {1e3 * np.median(s['total']):.1f} / {s['total'].sum():.1f} "
                    f"| {1e3 * np.median(p['total']):.1f} / {p['total'].sum():.1f} "
                    f"| {spearman(s['value'], p['value']):.6f} | {d.max():.3g} "
                    f"| {int(np.argmin(s['value'])) == int(np.argmin(p['value']))} |"
                )
    (out / "ga_speed.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    if tmp is not None:
        tmp.cleanup()


def _target_arrays(path):
    from snagstudio.design_run import load_target as _load_target

    V, F, _ = _load_target(path)
    return V, F


if __name__ == "__main__":
    main()
