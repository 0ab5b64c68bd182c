"""Where the self-morphing path ends, against the fine-ramp reference, on many scenes.

    python benchmarks/path_check.py [--sets NAME ...] [--setting 'LABEL=key=value,...' ...] [--workers 2]
                                    [--out benchmarks/results]

A multistable weave settles where its path takes it: the rest shape is the stable equilibrium reached along
the path from the trivial shape (docs/solver.md). The truth for every scene is the ``reference`` preset (fixed fine ramp
Δλ = 0.02, residual 1e-10, plain tangent); a setting is off its reference on a scene when some node ends more
than 0.1 mm from the reference after a rigid alignment (a jump to another equilibrium moves nodes by
millimetres; the ``preview`` tolerance leaves a few hundredths). Step-control changes are judged here:
fewer factorizations are worth nothing if more scenes end on another equilibrium.

Scene sets (all drawn with fixed seeds):

* ``random 9x9``: 40 random 9 x 9 sheets, snag density 0.15-0.55 (seed 2024);
* ``random 9x9 + 11x11``: 40 random 9 x 9 (density 0.1-0.6) and 20 random 11 x 11 (0.1-0.5) (seed 77);
* ``random 9x9 (2)``: 50 random 9 x 9, density 0.1-0.6 (seed 999);
* ``random 11x11, 13x13``: 10 of each, density 0.1-0.5 and 0.1-0.4 (seed 1000);
* ``7x7 three snags``: 20 sheets with three random snag cells (seeds 20-39), often bistable;
* ``3D weaves``: cone n=5, saddle n=4, 3 x 3 x 3 column, each with 2, 4, 6 and 9 random snags (seed 1001);
* ``paper patterns``: the shipped patterns (``assets/patterns``);
* ``GA run``: 500 patterns that a paper-settings GA run on the calf patch solved
  (``benchmarks/data/ga_calf9x9_patterns.txt``), the inverse design's real workload.

Default settings: ``final`` and ``preview`` as shipped, and ``final`` with ``stable=False`` (the path's end point,
what a solver without the stability check reports). The reference has the stability rule too: its rest shape
is a stable equilibrium. Writes ``path_check.md`` and ``path_check.csv``.
"""

from __future__ import annotations

import argparse
import csv
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from functools import lru_cache
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import numpy as np  # noqa: E402

import solver  # noqa: E402
from solver.geometry.align import aligned_distance  # noqa: E402
from scenes import ROOT, shipped_patterns  # noqa: E402

OFF_MM = 0.1  # a node this far from the reference (after rigid alignment): another equilibrium
GA_PATTERNS = ROOT / "benchmarks" / "data" / "ga_calf9x9_patterns.txt"

#: the presets as shipped (stable rest shapes), and the path's end point without the stability check
SETTINGS = {
    "final": {},
    "preview": {"preset": "preview"},
    "final, path end": {"stable": False},
}


def _random_sheets(seed: int, groups: list[tuple[int, float, float, int]]) -> list[tuple[str, np.ndarray, None]]:
    """Random sheets: per group (size, lowest density, highest density, count), one rng for all."""
    rng = np.random.default_rng(seed)
    out = []
    for size, lo, hi, count in groups:
        for d in np.linspace(lo, hi, count):
            out.append((f"{size}x{size} density {d:.2f}", rng.random((size, size)) < d, None))
    return out


def _three_snags() -> list:
    out = []
    for seed in range(20, 40):
        rng = np.random.default_rng(seed)
        p = np.zeros(49, dtype=bool)
        p[rng.choice(49, 3, replace=False)] = True
        out.append((f"7x7 seed {seed}", p.reshape(7, 7), None))
    return out


def _weaves3d() -> list:
    from solver.model.weaves3d import column, cone, saddle

    rng = np.random.default_rng(1001)
    out = []
    for name, make in [("cone n=5", lambda: cone(5)), ("saddle n=4", lambda: saddle(4)), ("column 3x3x3", lambda: column(3, 3, 3))]:
        for k in (2, 4, 6, 9):
            w = make()
            theta = np.zeros(w.n_cells, dtype=bool)
            theta[rng.choice(w.n_cells, k, replace=False)] = True
            out.append((f"{name}, {k} snags", theta, w))
    return out


def _ga_run() -> list:
    from solver.design.state import unpack

    out = []
    for line in GA_PATTERNS.read_text().splitlines():
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        theta = unpack(bytes.fromhex(line), 81)
        if theta.all():  # every cell snagged: no substrate, no rest shape to compare
            continue
        out.append((f"GA {line}", theta.reshape(9, 9), None))
    return out


SETS = {
    "random 9x9": lambda: _random_sheets(2024, [(9, 0.15, 0.55, 40)]),
    "random 9x9 + 11x11": lambda: _random_sheets(77, [(9, 0.1, 0.6, 40), (11, 0.1, 0.5, 20)]),
    "random 9x9 (2)": lambda: _random_sheets(999, [(9, 0.1, 0.6, 50)]),
    "random 11x11, 13x13": lambda: _random_sheets(1000, [(11, 0.1, 0.5, 10), (13, 0.1, 0.4, 10)]),
    "7x7 three snags": _three_snags,
    "3D weaves": _weaves3d,
    "paper patterns": lambda: [(f"paper {k}", v, None) for k, v in shipped_patterns().items()],
    "GA run": _ga_run,
}


@lru_cache(maxsize=None)
def _scenes(name: str) -> list:
    return SETS[name]()


def _solve(pattern, weave, kwargs):
    """(factorizations, nodes, seconds) or (None, reason, seconds)."""
    solver.morph.clear_prepared()  # every solve cold, as a new design is
    t0 = time.perf_counter()
    try:
        s = solver.solve(pattern, weave=weave, **kwargs)
    except (solver.SolverError, solver.NoTrivialShape) as exc:
        return None, f"{type(exc).__name__}: {str(exc)[:80]}", time.perf_counter() - t0
    return s.stats["factorizations"], s.nodes, time.perf_counter() - t0


def check_scene(job: tuple[str, int, dict]) -> dict:
    """Reference and every setting on one scene. Runs in a worker process."""
    set_name, i, settings = job
    label, pattern, weave = _scenes(set_name)[i]
    _, ref, _ = _solve(pattern, weave, {"preset": "reference"})
    row = {"set": set_name, "scene": label, "reference": not isinstance(ref, str)}
    if isinstance(ref, str) and ref.startswith("NoTrivialShape"):  # not a weave one can make: not a scene
        return {**row, "skip": ref}
    for name, kwargs in settings.items():
        f, nodes, t = _solve(pattern, weave, kwargs)
        row[name] = {
            "factorizations": f,
            "seconds": t,
            "failed": nodes if f is None else None,
            "distance": (float(np.max(aligned_distance(nodes, ref))) if f is not None and row["reference"] else None),
        }
    return row


def _parse_setting(text: str) -> tuple[str, dict]:
    label, _, rest = text.partition("=")
    kwargs = {}
    for item in filter(None, rest.split(",")):
        key, _, value = item.partition("=")
        try:
            kwargs[key.strip()] = int(value) if value.strip().lstrip("-").isdigit() else float(value)
        except ValueError:
            kwargs[key.strip()] = {"true": True, "false": False}.get(value.strip().lower(), value.strip())
    return label.strip(), kwargs


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument(
        "--sets", nargs="+", default=list(SETS), choices=list(SETS), metavar="SET", help="scene sets (default all): " + "; ".join(SETS)
    )
    ap.add_argument(
        "--setting",
        action="append",
        default=None,
        help="'LABEL=key=value,key=value' solve() arguments (repeatable; default the presets with and without steps doubling)",
    )
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results")
    args = ap.parse_args()
    settings = dict(_parse_setting(s) for s in args.setting) if args.setting else SETTINGS
    jobs = [(name, i, settings) for name in args.sets for i in range(len(_scenes(name)))]
    t0 = time.perf_counter()
    with ProcessPoolExecutor(args.workers) as pool:
        rows = list(pool.map(check_scene, jobs, chunksize=4))
    skipped = [r for r in rows if "skip" in r]
    rows = [r for r in rows if "skip" not in r]
    wall = time.perf_counter() - t0

    args.out.mkdir(parents=True, exist_ok=True)
    with open(args.out / "path_check.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["set", "scene", "reference_solved", "setting", "factorizations", "seconds", "distance_mm", "failed"])
        for r in rows:
            for name in settings:
                c = r[name]
                w.writerow(
                    [
                        r["set"],
                        r["scene"],
                        r["reference"],
                        name,
                        c["factorizations"],
                        f"{c['seconds']:.4f}",
                        "" if c["distance"] is None else f"{c['distance']:.3g}",
                        c["failed"] or "",
                    ]
                )

    def summary(sub: list, name: str) -> tuple[int, int, int, float]:
        fact = sum(r[name]["factorizations"] or 0 for r in sub)
        failed = sum(r[name]["factorizations"] is None for r in sub)
        d = [r[name]["distance"] for r in sub if r[name]["distance"] is not None]
        off = sum(x > OFF_MM for x in d)
        worst = max([x for x in d if x <= OFF_MM], default=0.0)
        return fact, off, failed, worst

    lines = [
        "# Path check: where the self-morphing path ends, against the fine-ramp reference",
        "",
        f"Measured {time.strftime('%Y-%m-%d %H:%M')}, `python benchmarks/path_check.py"
        f"{' --sets ' + ' '.join(repr(s) for s in args.sets) if args.sets != list(SETS) else ''}`"
        f" ({args.workers} worker processes, {wall:.0f} s in all). A scene is **off** its reference when a node ends "
        f"more than {OFF_MM} mm from the reference (preset `reference`) after a rigid alignment. Factorizations are "
        "summed over the scenes (cold solves); *worst on* is the largest such distance among the scenes that are "
        "on their reference.",
        "",
        "Settings: " + "; ".join(f"**{k}** `{v or 'defaults'}`" for k, v in settings.items()) + ".",
        "",
    ]
    head = "| set | scenes | references |" + "".join(f" {k}: factorizations | off | worst on mm |" for k in settings)
    lines += [head, "|---|---:|---:|" + "---:|---:|---:|" * len(settings)]
    for name in args.sets + ["all"]:
        sub = rows if name == "all" else [r for r in rows if r["set"] == name]
        cells = []
        for k in settings:
            fact, off, failed, worst = summary(sub, k)
            cells.append(f" {fact} | {off}{f' (+{failed} failed)' if failed else ''} | {worst:.1g} |")
        label = "**all**" if name == "all" else name
        lines.append(f"| {label} | {len(sub)} | {sum(r['reference'] for r in sub)} |" + "".join(cells))
    lines += ["", "Scenes off their reference (distance in mm) or failed:", ""]
    for k in settings:
        bad = [f"{r['scene']} ({r[k]['distance']:.3g})" for r in rows if r[k]["distance"] is not None and r[k]["distance"] > OFF_MM]
        bad += [f"{r['scene']} (failed: {r[k]['failed']})" for r in rows if r[k]["failed"]]
        lines.append(f"- **{k}**: " + ("; ".join(bad) if bad else "none"))
    no_ref = [r["scene"] for r in rows if not r["reference"]]
    lines += [
        "",
        f"References that failed (scenes not judged): {'; '.join(no_ref) if no_ref else 'none'}.",
        "",
        "Drawn but left out, having no trivial shape: "
        + ("; ".join(f"{r['scene']} ({r['skip']})" for r in skipped) if skipped else "none")
        + ".",
        "",
    ]
    (args.out / "path_check.md").write_text("\n".join(lines))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
