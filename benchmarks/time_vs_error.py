"""Run time against error of the self-morphing solver, per scene and solver setting.

    python benchmarks/time_vs_error.py [--repeat 3] [--full] [--out benchmarks/results]

For every scene a tight reference solve (preset ``reference``: fixed fine ramp Δλ = 0.02, residual 1e-10)
is the truth. Every setting is timed (median of --repeat cold solves) and its error is the largest node
distance to the reference after a rigid alignment, in mm and relative to the mean ribbon length L̄.
Writes ``time_vs_error.csv``, ``time_vs_error.png`` (time against error, Pareto front per scene) and
``time_vs_error.md``.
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
from solver import morph  # noqa: E402
from solver.geometry.align import aligned_distance  # noqa: E402
from solver.model.ribbons import mean_ribbon_length  # noqa: E402
from report import commit, machine, write_csv, write_text  # noqa: E402
from scenes import several_blocks, shipped_patterns  # noqa: E402

SETTINGS = {
    "final (default)": dict(preset="final"),
    "preview": dict(preset="preview"),
    "tol 1e-6": dict(tol=1e-6),
    "tol 1e-4": dict(tol=1e-4),
    "loose increments 1e-3": dict(tol=1e-5, tol_increment=1e-3),
    "big first step 0.5": dict(initial_step=0.5, max_step=1.0),
    "direct (one increment)": dict(initial_step=1.0, max_step=1.0, jump_ratio=1e9, jump_abs=1e9),
    "small steps 0.05": dict(initial_step=0.05, max_step=0.05),
    "no jump check": dict(jump_ratio=1e9, jump_abs=1e9),
    "early snap after 3 cuts": dict(snap_after=3),
    "no big-weave tightening": dict(increment_dof=10**9),
    "plain tangent, plain steps": dict(mixed=False, **morph.PLAIN_STEPS),
    "final without the hand-over": dict(plain_if_indefinite=False),
    "final with the plain tangent's steps": dict(**morph.PLAIN_STEPS),
    "preview without the hand-over": dict(preset="preview", plain_if_indefinite=False),
    "preview without hold": dict(preset="preview", hold=False),
    "preview with the plain tangent": dict(preset="preview", mixed=False),
}


def scenes(full: bool) -> dict[str, tuple]:
    out = {f"paper {k}": (v, None) for k, v in shipped_patterns().items()}
    out["21x21 several blocks"] = (several_blocks(21), None)
    out["11x21 several blocks"] = (several_blocks(11, 21), None)
    from solver.model.weaves3d import cone

    w = cone(5)
    theta = np.zeros(w.n_cells, bool)
    theta[[12, 25 + 6, 50 + 18]] = True  # three sparse snags, one per 5 x 5 sector
    out["cone n=5, three snags"] = (theta, w)
    from solver.model.weaves3d import saddle

    w = saddle(4)
    theta = np.zeros(w.n_cells, bool)
    theta[[5, 25, 38]] = True  # one snag in three of the four sectors: a limit point and a snap near λ = 0.66
    out["saddle n=4, three snags"] = (theta, w)
    for seed in (0, 1):  # a bistable case (docs/model.md, "Self-morphing"): 7 x 7, three single-cell snags (tests/test_solver.py seeds)
        rng = np.random.default_rng(seed)
        p = np.zeros(49, dtype=bool)
        p[rng.choice(49, 3, replace=False)] = True
        out[f"7x7 three snags, seed {seed}"] = (p.reshape(7, 7), None)
    if full:
        out["41x41 several blocks"] = (several_blocks(41), None)
    return out


def run(pattern, weave, repeat, **kw):
    times, shape, err = [], None, None
    for _ in range(repeat):
        morph.clear_prepared()
        t0 = time.perf_counter()
        try:
            shape = solver.solve(pattern, weave=weave, **kw)
        except solver.SolverError as exc:
            err = str(exc)
            break
        times.append(time.perf_counter() - t0)
    return (statistics.median(times) if times else float("nan")), shape, err


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--full", action="store_true", help="add the 41 x 41 sheet")
    ap.add_argument("--out", default=str(Path(__file__).resolve().parent / "results"))
    args = ap.parse_args()
    load_start = os.getloadavg()[0]
    rows = []
    for scene, (pattern, weave) in scenes(args.full).items():
        _, ref, err = run(pattern, weave, 1, preset="reference")
        if ref is None:
            print(f"{scene}: reference failed: {err}")
            continue
        Lbar = mean_ribbon_length(ref.weave, ref.theta, ref.material)
        for name, kw in SETTINGS.items():
            t, s, err = run(pattern, weave, args.repeat, **kw)
            if s is None:
                rows.append(
                    dict(
                        scene=scene,
                        setting=name,
                        median_ms=float("nan"),
                        error_mm=float("nan"),
                        error_rel=float("nan"),
                        iterations=0,
                        outcome="SolverError",
                    )
                )
            else:
                d = float(np.max(aligned_distance(s.nodes, ref.nodes)))
                rows.append(
                    dict(
                        scene=scene,
                        setting=name,
                        median_ms=round(1e3 * t, 1),
                        error_mm=d,
                        error_rel=d / Lbar,
                        iterations=s.stats["iterations"],
                        outcome="converged",
                    )
                )
            print(rows[-1], flush=True)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    write_csv(out / "time_vs_error.csv", rows)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 5.5))
    for scene in dict.fromkeys(r["scene"] for r in rows):
        pts = sorted((r["median_ms"], max(r["error_mm"], 1e-12)) for r in rows if r["scene"] == scene and r["outcome"] == "converged")
        front, best = [], np.inf
        for t, e in pts:
            if e < best:
                front.append((t, e))
                best = e
        (line,) = ax.plot(*zip(*front), "-", lw=1)
        ax.plot(*zip(*pts), "o", ms=3, color=line.get_color(), label=scene)
    ax.set(
        xscale="log",
        yscale="log",
        xlabel="median solve time (ms)",
        ylabel="max node error vs reference (mm)",
        title="Run time against error (lines: Pareto fronts)",
    )
    ax.legend(fontsize=6)
    fig.tight_layout()
    fig.savefig(out / "time_vs_error.png", dpi=120)
    # per setting: the worst error over scenes and the median speed-up over the default
    lines = ["| setting | worst error (mm) | worst error / L̄ | median time / final | failures |", "|---|---|---|---|---|"]
    base = {r["scene"]: r["median_ms"] for r in rows if r["setting"] == "final (default)"}
    for name in SETTINGS:
        rs = [r for r in rows if r["setting"] == name]
        ok = [r for r in rs if r["outcome"] == "converged"]
        worst = max((r["error_mm"] for r in ok), default=float("nan"))
        worst_rel = max((r["error_rel"] for r in ok), default=float("nan"))
        ratio = statistics.median([r["median_ms"] / base[r["scene"]] for r in ok if base.get(r["scene"])] or [float("nan")])
        lines.append(f"| {name} | {worst:.2e} | {worst_rel:.2e} | {ratio:.2f} | {len(rs) - len(ok)} |")
    detail = ["| scene | setting | median ms | error mm | error / L̄ | Newton its | outcome |", "|---|---|---|---|---|---|---|"]
    detail += [
        f"| {r['scene']} | {r['setting']} | {r['median_ms']} | {r['error_mm']:.2e} | {r['error_rel']:.2e} | "
        f"{r['iterations']} | {r['outcome']} |"
        for r in rows
    ]

    load = os.getloadavg()[0]
    text = (
        f"Measured {time.strftime('%Y-%m-%d %H:%M')} at commit {commit()} on {machine()} "
        f"(load average {load_start:.1f} at the start and {load:.1f} at the end), "
        f"medians of {args.repeat} cold solves; error = max node distance "
        "to the `reference` solve (a stable rest shape) after rigid alignment.\n\n" + "\n".join(lines) + "\n\n" + "\n".join(detail) + "\n"
    )
    print(write_text(out / "time_vs_error.md", text))


if __name__ == "__main__":
    main()
