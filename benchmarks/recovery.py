"""Recovery benchmark of the inverse-design search methods: can a method find a known pattern again?

    python benchmarks/recovery.py [--quick] [--methods descent,paper-ga] [--seeds 0,1,2]
                                  [--families 7x7,9x9,13x13,cone5] [--no-scans] [--merge]
                                  [--workers 2] [--out benchmarks/results] [--targets-dir DIR]

Targets are made by the project's own pipeline from known patterns (fixed seeds; generated, not chosen):
7 x 7, 9 x 9 and 13 x 13 sheets and a cone(5), 1-8 snags laid out as a single cell, a block, a strip or
scattered cells. Each target is the pattern's rest shape (``solver.solve``, preset ``final``) with its snag
holes filled (``solver.geometry.smooth.filled_surface``, the surface the fitness smooths to), 0.05 mm of Gaussian
noise on every vertex and a random rigid motion; the meshes are written as PLY files (``--targets-dir``).
The shipped calf (9 x 9) and forearm (13 x 13) patches have no known answer; for them the best L is
reported.

Every method runs on every target with every seed under the size's solve budget (7 x 7: 1,500;
9 x 9: 3,000; 13 x 13: 4,000; cone: 3,000; ``--quick`` uses fewer targets, seeds and smaller budgets)
and stops once it reaches the known pattern's L + 0.05 (success; it may be another pattern as good).
The best L after every solve is the running minimum of the cache in solve order. Writes
``recovery.csv`` (one row per run), ``recovery_curves.csv`` (best L against solves),
``recovery.md`` (table) and ``recovery.png`` (median and quartiles of best L - L_known against solves).
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(1, str(ROOT / "tests"))  # the known-pattern targets the tests use too
sys.path.insert(2, str(ROOT / "benchmarks"))

import solver  # noqa: E402
from solver.design.fitness import SnagFitness  # noqa: E402
from solver.design.search import cell_neighbours, run_search  # noqa: E402
from known_targets import known_target  # noqa: E402
from report import commit, write_csv  # noqa: E402

SUCCESS_MARGIN = 0.05  # mm²: success is L <= L_known + this
BUDGETS = {"7x7": 1500, "9x9": 3000, "13x13": 4000, "cone5": 3000}
QUICK_BUDGETS = {"7x7": 800, "9x9": 1000, "13x13": 1500, "cone5": 800}
#: targets per family: (family, how many, layouts cycled)
FAMILIES = [("7x7", 8), ("9x9", 8), ("13x13", 4), ("cone5", 4)]
QUICK_FAMILIES = [("7x7", 2), ("9x9", 1), ("13x13", 0), ("cone5", 1)]
LAYOUTS = ("single", "block", "strip", "scattered")


def weave_of(family: str):
    if family == "cone5":
        from solver.model.weaves3d import cone

        return cone(5)
    m, n = (int(v) for v in family.split("x"))
    return solver.sheet(m, n)


def _cell_index(weave, face, row, col):
    hit = np.flatnonzero((weave.address == [face, row, col]).all(axis=1))
    return int(hit[0]) if len(hit) else None


def make_pattern(weave, layout: str, rng) -> np.ndarray:
    """A (P,) bool pattern of the given layout on ``weave``, placed at random (1-8 snags).

    single: one cell; block: a 2 x 2 or 2 x 3 block; strip: 3-5 cells in a row or column; scattered: 2-8
    cells with no two sharing a corner. Rows and columns are within one face (sheet: face 0).
    """
    addr = weave.address
    faces = np.unique(addr[:, 0])
    face = int(rng.choice(faces))
    rows = addr[addr[:, 0] == face, 1]
    cols = addr[addr[:, 0] == face, 2]
    R, C = int(rows.max()) + 1, int(cols.max()) + 1
    theta = np.zeros(weave.n_cells, bool)

    def put(cells):
        for r, c in cells:
            i = _cell_index(weave, face, r, c)
            if i is None:
                return False
            theta[i] = True
        return True

    if layout == "single":
        ok = put([(int(rng.integers(1, R - 1)), int(rng.integers(1, C - 1)))])
    elif layout == "block":
        h, w = (2, 2) if rng.random() < 0.5 else (2, 3)
        if rng.random() < 0.5:
            h, w = w, h
        r0, c0 = int(rng.integers(0, R - h + 1)), int(rng.integers(0, C - w + 1))
        ok = put([(r0 + a, c0 + b) for a in range(h) for b in range(w)])
    elif layout == "strip":
        n = int(rng.integers(3, min(5, min(R, C) - 1) + 1))
        if rng.random() < 0.5:
            r0, c0 = int(rng.integers(0, R)), int(rng.integers(0, C - n + 1))
            ok = put([(r0, c0 + b) for b in range(n)])
        else:
            r0, c0 = int(rng.integers(0, R - n + 1)), int(rng.integers(0, C))
            ok = put([(r0 + a, c0) for a in range(n)])
    elif layout == "scattered":
        n = int(rng.integers(2, 9))

        nb = cell_neighbours(weave)
        free = np.ones(weave.n_cells, bool)
        for _ in range(n):
            cand = np.flatnonzero(free)
            if len(cand) == 0:
                break
            i = int(rng.choice(cand))
            theta[i] = True
            free[i] = False
            free[nb[i]] = False
        ok = True
    else:
        raise ValueError(f"unknown layout {layout!r}")
    return theta if ok else None


def build_targets(families, out_dir: Path, seed: int = 2024, layouts=LAYOUTS, min_snags: int = 1) -> list[dict]:
    """The known-pattern targets (written to out_dir as PLY + pattern), generated from one seed: per family
    (name, count), ``count`` patterns cycling through ``layouts``, redrawn until they have ``min_snags``."""
    import trimesh

    out_dir.mkdir(parents=True, exist_ok=True)
    targets = []
    for fam, count in families:
        weave = weave_of(fam)
        rng = np.random.default_rng([seed, len(fam), sum(map(ord, fam))])
        made = 0
        while made < count:
            layout = layouts[made % len(layouts)]
            theta = make_pattern(weave, layout, rng)
            if theta is None or theta.sum() < min_snags:
                continue
            try:
                V, F = known_target(theta, weave=weave, rng=rng)
            except (solver.SolverError, solver.NoTrivialShape) as exc:  # not a target; draw the next one
                print(f"  skipped a {layout} pattern on {fam}: {exc}", flush=True)
                continue
            name = f"{fam}-{made}-{layout}"
            path = out_dir / f"{name}.ply"
            trimesh.Trimesh(V, F, process=False).export(path)
            (out_dir / f"{name}.json").write_text(
                json.dumps({"family": fam, "layout": layout, "cells": np.flatnonzero(theta).tolist()}) + "\n"
            )
            targets.append({"name": name, "family": fam, "layout": layout, "weave": weave, "theta": theta, "V": V, "F": F, "path": path})
            made += 1
    return targets


def saved_target(name: str, folder: Path | None = None):
    """A target :func:`build_targets` wrote (``folder``, default ``results/recovery_targets``), read back:
    (SnagFitness on it, its weave, its known pattern (P,) bool)."""
    import trimesh

    base = (folder or ROOT / "benchmarks" / "results" / "recovery_targets") / name
    info = json.loads(base.with_suffix(".json").read_text())
    weave = weave_of(info["family"])
    mesh = trimesh.load(base.with_suffix(".ply"), process=False)
    fit = SnagFitness(np.asarray(mesh.vertices), np.asarray(mesh.faces), weave, name=name)
    known = np.zeros(weave.n_cells, dtype=bool)
    known[info["cells"]] = True
    return fit, weave, known


def shipped_targets(quick: bool) -> list[dict]:
    from snagstudio.targets import load_target

    out = []
    for fam, fname in (("9x9", "calf_9x9.ply"), ("13x13", "forearm_13x13.ply")):
        if quick and fam == "13x13":
            continue
        t = load_target(ROOT / "assets" / "targets" / fname)
        out.append(
            {
                "name": fname.removesuffix(".ply"),
                "family": fam,
                "layout": "scan",
                "weave": weave_of(fam),
                "theta": None,
                "V": np.asarray(t.vertices),
                "F": np.asarray(t.faces),
                "path": None,
            }
        )
    return out


def _same_orbit(fit, a, b) -> bool:
    """Patterns ``a`` and ``b`` ((P,) bool) are one design: equal, or images of each other under the weave's
    physical symmetries (``fit.symmetries()``: the quarter turns of a square sheet), a turned copy of a
    mirror-symmetric pattern included."""
    sym = fit.symmetries() if callable(getattr(fit, "symmetries", None)) else None
    images = np.asarray(a, dtype=bool)[None] if sym is None else sym.images(a)
    return bool((images == np.asarray(b, dtype=bool)).all(axis=1).any())


def run_one(target, method, seed, budget, workers):
    fit = SnagFitness(target["V"], target["F"], target["weave"], name=target["name"])
    known = float(fit(target["theta"]).value) if target["theta"] is not None else None
    stop = known + SUCCESS_MARGIN if known is not None else None
    t0 = time.perf_counter()
    if method == "paper-ga":
        from solver.design.state import GAOptions

        kw = dict(options=GAOptions(seed=seed))
    else:
        from solver.design.search import SearchOptions

        kw = dict(options=SearchOptions(method=method, seed=seed))
    res = run_search(
        fit,
        fit.n_genes,
        method,
        weave=target["weave"],
        max_solves=budget,
        stop_below=stop,
        executor="serial" if workers == 1 else "process",
        n_workers=workers,
        **kw,
    )
    wall = time.perf_counter() - t0
    vals = np.array(list(res.state.cache.values()), dtype=np.float64)
    curve = np.minimum.accumulate(vals) if len(vals) else vals
    solves_to = None
    if stop is not None:
        hit = np.flatnonzero(curve <= stop)
        solves_to = int(hit[0]) + 1 if len(hit) else None
    best = res.best_theta
    same = target["theta"] is not None and _same_orbit(fit, best, target["theta"])
    return {
        "target": target["name"],
        "family": target["family"],
        "layout": target["layout"],
        "method": method,
        "seed": seed,
        "budget": budget,
        "known_L": known,
        "best_L": float(res.best_score),
        "success": solves_to is not None and solves_to <= budget,
        "solves_to_success": solves_to,
        "known_pattern_found": same,
        "best_snags": int(best.sum()),
        "known_snags": None if target["theta"] is None else int(target["theta"].sum()),
        "solves": int(len(vals)),
        "wall_s": wall,
        "reason": res.reason,
    }, curve


def read_results(out: Path):
    """Rows and curves of an earlier run in ``out`` (for ``--merge``); ({}, {}) when there is none."""
    path, cpath = out / "recovery.csv", out / "recovery_curves.csv"
    if not path.is_file() or not cpath.is_file():
        return {}, {}
    conv = {
        "seed": int,
        "budget": int,
        "known_L": float,
        "best_L": float,
        "solves_to_success": int,
        "best_snags": int,
        "known_snags": int,
        "solves": int,
        "wall_s": float,
    }
    rows = {}
    with open(path, newline="") as fh:
        for r in csv.DictReader(fh):
            for k, f in conv.items():
                r[k] = None if r[k] in ("", "None") else f(r[k])
            for k in ("success", "known_pattern_found"):
                r[k] = r[k] == "True"
            rows[(r["target"], r["method"], r["seed"])] = r
    steps: dict = {}
    with open(cpath, newline="") as fh:
        for r in csv.DictReader(fh):
            steps.setdefault((r["target"], r["method"], int(r["seed"])), []).append((int(r["solves"]), float(r["best_L"])))
    curves = {}
    for key, row in rows.items():
        st = steps.get(key, [])
        c = np.full(row["solves"], np.nan)
        for n, v in st:  # the running minimum's steps, forward-filled
            c[n - 1 :] = v
        curves[key] = c
    return rows, curves


def _fmt(v, nd=2):
    return "—" if v is None else f"{v:.{nd}f}"


def write_results(rows, curves, out: Path, args, t_total, load0, log=True):
    out.mkdir(parents=True, exist_ok=True)
    write_csv(out / "recovery.csv", rows)
    with open(out / "recovery_curves.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["target", "method", "seed", "solves", "best_L"])
        for (tname, method, seed), c in curves.items():
            # the steps of the running minimum only
            idx = np.flatnonzero(np.r_[True, np.diff(c) != 0, True][: len(c)]) if len(c) else []
            for i in idx:
                w.writerow([tname, method, seed, int(i) + 1, f"{c[i]:.6g}"])
    methods = list(dict.fromkeys(r["method"] for r in rows))
    fams = list(dict.fromkeys(r["family"] for r in rows))
    at_commit = getattr(args, "_commit", None) or commit()
    # one line per invocation; --merge keeps the earlier ones
    log_path = out / "recovery_runs.log"
    runs = log_path.read_text().splitlines() if (args.merge and log_path.is_file()) else []
    if log:
        if getattr(args, "_logged", False):
            runs = runs[:-1]  # this invocation's line, rewritten after each target
        runs.append(
            f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, commit {at_commit}, {os.cpu_count()} cores, "
            f"{args.workers} workers, load average {load0:.1f} at the start, {t_total / 60:.1f} min: "
            f"`python benchmarks/recovery.py {' '.join(sys.argv[1:])}`"
        )
        args._logged = True
        log_path.write_text("\n".join(runs) + "\n")
    lines = ["# Recovery benchmark", "", "Runs (each one's rows join those before it; a rerun replaces its rows):", ""]
    lines += [f"- {r}" for r in runs]
    lines += [
        "",
        f"Success: best L ≤ L_known + {SUCCESS_MARGIN} within the budget (any pattern); 'known found': "
        "the best pattern is the known one or an image of it under the weave's symmetries (a quarter turn of a "
        "square sheet). Solves to success: median [quartiles] over the "
        "successful runs. Wall time: median per run.",
        "",
        "| family | budget | method | runs | success | known found | solves to success | best L − L_known (median) | wall s |",
        "|---|---:|---|---:|---:|---:|---|---:|---:|",
    ]
    for fam in fams:
        for m in methods:
            sel = [r for r in rows if r["family"] == fam and r["method"] == m and r["known_L"] is not None]
            if not sel:
                continue
            ok = [r for r in sel if r["success"]]
            st = [r["solves_to_success"] for r in ok]
            q = np.percentile(st, [25, 50, 75]) if st else None
            gap = np.median([r["best_L"] - r["known_L"] for r in sel])
            lines.append(
                f"| {fam} | {sel[0]['budget']} | {m} | {len(sel)} | {len(ok)}/{len(sel)} "
                f"({100 * len(ok) / len(sel):.0f} %) | {sum(r['known_pattern_found'] for r in sel)} | "
                + (f"{q[1]:.0f} [{q[0]:.0f}, {q[2]:.0f}]" if q is not None else "—")
                + f" | {gap:.3f} | {np.median([r['wall_s'] for r in sel]):.0f} |"
            )
    scans = [r for r in rows if r["known_L"] is None]
    if scans:
        lines += [
            "",
            "Shipped patches (no known answer): best L after the budget.",
            "",
            "| target | budget | method | best L per seed | snags | solves | wall s |",
            "|---|---:|---|---|---|---:|---:|",
        ]
        for tname in dict.fromkeys(r["target"] for r in scans):
            for m in methods:
                sel = [r for r in scans if r["target"] == tname and r["method"] == m]
                if sel:
                    lines.append(
                        f"| {tname} | {sel[0]['budget']} | {m} | "
                        + ", ".join(f"{r['best_L']:.3f}" for r in sel)
                        + " | "
                        + ", ".join(str(r["best_snags"]) for r in sel)
                        + f" | {int(np.median([r['solves'] for r in sel]))} | "
                        f"{np.median([r['wall_s'] for r in sel]):.0f} |"
                    )
    lines += ["", "Per run: `recovery.csv`; best L against solves: `recovery_curves.csv`, `recovery.png`."]
    (out / "recovery.md").write_text("\n".join(lines) + "\n")

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(fams), figsize=(4.0 * len(fams), 3.4), squeeze=False)
    for ax, fam in zip(axes[0], fams):
        budget = max(r["budget"] for r in rows if r["family"] == fam)
        grid = np.unique(np.geomspace(1, budget, 200).astype(int))
        for k, m in enumerate(methods):
            gaps = []
            for r in rows:
                if r["family"] != fam or r["method"] != m or r["known_L"] is None:
                    continue
                c = curves[(r["target"], m, r["seed"])] - r["known_L"]
                # after success the run stops: its best stays
                g = np.array([c[min(i, len(c)) - 1] for i in grid])
                gaps.append(np.maximum(g, 1e-3))
            if not gaps:
                continue
            q = np.percentile(np.array(gaps), [25, 50, 75], axis=0)
            ax.plot(grid, q[1], color=f"C{k}", label=m)
            ax.fill_between(grid, q[0], q[2], color=f"C{k}", alpha=0.2, lw=0)
        ax.axhline(SUCCESS_MARGIN, color="k", ls=":", lw=0.8)
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_title(fam, fontsize=9)
        ax.set_xlabel("solves")
    axes[0][0].set_ylabel("best L − L_known (mm²)")
    axes[0][0].legend(fontsize=7, frameon=False)
    fig.tight_layout()
    fig.savefig(out / "recovery.png", dpi=110)
    plt.close(fig)
    print("\n".join(lines), flush=True)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="few targets and seeds, small budgets (minutes)")
    ap.add_argument("--methods", default="descent,paper-ga")
    ap.add_argument("--seeds", default=None, help="default 0,1,2 (quick: 0)")
    ap.add_argument("--families", default=None, help="e.g. 7x7,9x9 (default all)")
    ap.add_argument("--no-scans", action="store_true", help="leave out the calf and forearm patches")
    ap.add_argument("--scans-only", action="store_true", help="only the calf and forearm patches")
    ap.add_argument("--per-family", type=int, default=None, help="N targets of each family (the first N of the default set)")
    ap.add_argument("--layouts", default=",".join(LAYOUTS), help="layouts the targets cycle through (default all)")
    ap.add_argument("--min-snags", type=int, default=1, help="targets have at least this many snags")
    ap.add_argument("--target-seed", type=int, default=2024, help="seed of the targets (another seed: another set)")
    ap.add_argument(
        "--combine", default=None, metavar="DIR[,DIR...]", help="run nothing: join the results of these output folders (and OUT's) into OUT"
    )
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument(
        "--merge", action="store_true", help="keep the runs already in OUT (a run of the same target, method and seed replaces its row)"
    )
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results"))
    ap.add_argument("--targets-dir", default=None, help="where the target meshes go (default OUT/recovery_targets)")
    args = ap.parse_args(argv)
    args._commit = commit()  # the code the runs use, not what HEAD is when the results are written
    seeds = [int(s) for s in (args.seeds or ("0" if args.quick else "0,1,2")).split(",")]
    methods = [m for m in args.methods.split(",") if m]
    fams = QUICK_FAMILIES if args.quick else FAMILIES
    budgets = QUICK_BUDGETS if args.quick else BUDGETS
    if args.families:
        want = args.families.split(",")
        fams = [(f, n) for f, n in fams if f in want]
    out = Path(args.out)
    if args.combine:
        done, curves = read_results(out)
        runs = (out / "recovery_runs.log").read_text().splitlines() if (out / "recovery_runs.log").is_file() else []
        for d in args.combine.split(","):
            r, c = read_results(Path(d))
            done.update(r)
            curves.update(c)
            if (Path(d) / "recovery_runs.log").is_file():
                runs += (Path(d) / "recovery_runs.log").read_text().splitlines()
        out.mkdir(parents=True, exist_ok=True)
        (out / "recovery_runs.log").write_text("\n".join(dict.fromkeys(runs)) + "\n")
        args.merge, args._logged = True, False
        write_results(list(done.values()), curves, out, args, 0.0, os.getloadavg()[0], log=False)
        return
    if args.per_family is not None:
        fams = [(f, args.per_family) for f, n in fams]
    layouts = tuple(v for v in args.layouts.split(",") if v)
    if not layouts or any(v not in LAYOUTS for v in layouts):
        ap.error(f"--layouts {args.layouts}: choose from {','.join(LAYOUTS)}")
    tdir = Path(args.targets_dir) if args.targets_dir else out / "recovery_targets"
    load0 = os.getloadavg()[0]
    t0 = time.perf_counter()
    targets = [] if args.scans_only else build_targets(fams, tdir, args.target_seed, layouts, args.min_snags)
    if not args.no_scans:
        targets += [t for t in shipped_targets(args.quick) if t["family"] in dict(fams)]
    print(f"{len(targets)} targets built in {time.perf_counter() - t0:.0f} s", flush=True)
    done, curves = read_results(out) if args.merge else ({}, {})
    for target in targets:
        for seed in seeds:
            for method in methods:  # interleaved: the machine's phase hits every method alike
                row, curve = run_one(target, method, seed, budgets[target["family"]], args.workers)
                key = (target["name"], method, seed)
                done[key] = row
                curves[key] = curve
                print(
                    {
                        k: row[k]
                        for k in ("target", "method", "seed", "known_L", "best_L", "success", "solves_to_success", "solves", "wall_s")
                    },
                    flush=True,
                )
        write_results(list(done.values()), curves, out, args, time.perf_counter() - t0, load0)


if __name__ == "__main__":
    main()
