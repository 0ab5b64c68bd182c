"""Random all-parameter stress of the self-morphing solver, counted and written down.

    python benchmarks/stability.py [--cases 60] [--seed 4242] [--thin-cases 400] [--thin-seed 9] [--thin-max 0.05 0.08]

Sets of random weaves from ``tests/stability_cases.random_weave``, each a random sheet (3 to 13 cells a side,
snag density 5-60 %) with a random material over these ranges: t 0.02-2 mm, E 10⁻³-10³ × Mylar, ν 0-0.49,
ribbon width 0.95-95 mm and gap 0.05-5 mm (pitch a = w + d about 1-100 mm), all drawn log-uniform except t and ν:

* ``all``: every draw (seed 4242 gives the 60-weave set of ``results/stability.md``);
* ``thin``: draws redrawn until t / a <= each ``--thin-max`` in turn (seeds ``--thin-seed``, +1, ...).

Every solve must end converged (residual below the preset's tolerance, finite nodes) or in a
:class:`solver.SolverError`; the outcome of an error is ``crushed`` when the solver diagnosed a crushed square
(``diagnostics["crushed"]``, see ``solver.morph.crushed_square``), ``error`` otherwise. Writes
``results/stability.md`` (summary and every failure) and ``results/stability.csv`` (every case).
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

import solver

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))
from stability_cases import random_weave  # noqa: E402  (the generator the tests draw from)
from report import write_csv, write_text  # noqa: E402

OUT = Path(__file__).resolve().parent / "results"


def run_set(name: str, n: int, seed: int, thin_max: float | None) -> list[dict]:
    rng = np.random.default_rng(seed)
    rows = []
    for k in tqdm(range(n), desc=name, leave=False):
        pattern, m = random_weave(rng, thin_max)
        row = {
            "set": name,
            "case": k,
            "M": pattern.shape[0],
            "N": pattern.shape[1],
            "snags": int(pattern.sum()),
            "t": m.t,
            "E": m.E,
            "nu": m.nu,
            "w": m.w,
            "d": m.d,
            "t_over_a": m.t / m.a,
        }
        t0 = time.perf_counter()
        try:
            shape = solver.solve(pattern, material=m)
            st = shape.stats
            assert np.all(np.isfinite(shape.nodes)) and st["relative_residual"] <= solver.PRESETS["final"].tol
            row.update(
                outcome="converged", max_bar_strain=st.get("max_bar_strain", 0.0), factorizations=st.get("factorizations", 0), message=""
            )
        except solver.SolverError as exc:
            dg = exc.diagnostics
            row.update(
                outcome="crushed" if "crushed" in dg else "error",
                max_bar_strain=dg.get("max_bar_strain", np.nan),
                factorizations=dg.get("factorizations", 0),
                message=str(exc).split(" -- ")[0],
            )
        row["seconds"] = time.perf_counter() - t0
        rows.append(row)
    return rows


def summary(rows: list[dict]) -> str:
    lines = [
        "| set | cases | converged | failed: crushed | failed: other | largest t/a converged | "
        "smallest t/a failed | bar strain of converged, median / max | factorizations median / max | time (s) |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name in dict.fromkeys(r["set"] for r in rows):
        rs = [r for r in rows if r["set"] == name]
        ok = [r for r in rs if r["outcome"] == "converged"]
        bad = [r for r in rs if r["outcome"] != "converged"]
        crushed = sum(r["outcome"] == "crushed" for r in rs)
        facts = [r["factorizations"] for r in rs]
        lines.append(
            f"| {name} | {len(rs)} | {len(ok)} | {crushed} | {len(bad) - crushed} | "
            f"{max((r['t_over_a'] for r in ok), default=float('nan')):.3f} | "
            f"{min((r['t_over_a'] for r in bad), default=float('nan')):.3f} | "
            f"{statistics.median([r['max_bar_strain'] for r in ok]) if ok else float('nan'):.3f} / "
            f"{max((r['max_bar_strain'] for r in ok), default=float('nan')):.3f} | "
            f"{statistics.median(facts):.0f} / {max(facts)} | {sum(r['seconds'] for r in rs):.0f} |"
        )
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cases", type=int, default=60)
    ap.add_argument("--seed", type=int, default=4242)
    ap.add_argument("--thin-cases", type=int, default=400)
    ap.add_argument("--thin-seed", type=int, default=9)
    ap.add_argument("--thin-max", type=float, nargs="+", default=[0.05, 0.08])
    ap.add_argument("--out", type=Path, default=OUT)
    args = ap.parse_args()
    load0 = os.getloadavg()[0]
    t0 = time.perf_counter()
    rows = run_set("all", args.cases, args.seed, None)
    for i, limit in enumerate(args.thin_max):
        rows += run_set(f"thin (t/a <= {limit:g})", args.thin_cases, args.thin_seed + i, limit)
    args.out.mkdir(parents=True, exist_ok=True)
    write_csv(args.out / "stability.csv", rows)
    fails = [r for r in rows if r["outcome"] != "converged"]
    detail = [
        "| set | case | sheet | snags | t (mm) | pitch (mm) | t/a | outcome | bar strain at the last equilibrium | message |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    detail += [
        f"| {r['set']} | {r['case']} | {r['M']} x {r['N']} | {r['snags']} | {r['t']:.2f} | {r['w'] + r['d']:.2f} | "
        f"{r['t_over_a']:.3f} | {r['outcome']} | {r['max_bar_strain']:.2f} | {r['message'][:90]} |"
        for r in fails
    ]
    text = (
        f"# Stability: random weaves over the solver's parameter ranges\n\n"
        f"`python benchmarks/stability.py --cases {args.cases} --seed {args.seed} --thin-cases {args.thin_cases} "
        f"--thin-seed {args.thin_seed} --thin-max {' '.join(f'{v:g}' for v in args.thin_max)}` "
        f"on {time.strftime('%Y-%m-%d')}, preset final; "
        f"load average {load0:.1f} at the start, {time.perf_counter() - t0:.0f} s in all. "
        "*crushed*: the solver's diagnosis that a square of the weave is squeezed flat "
        "(`SolverError.diagnostics['crushed']`). Bar strain: largest |L / L0 − 1|.\n\n"
        + summary(rows)
        + "\n\n## Every failure\n\n"
        + ("\n".join(detail) if fails else "none")
        + "\n"
    )
    print(write_text(args.out / "stability.md", text))


if __name__ == "__main__":
    main()
