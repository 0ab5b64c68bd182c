"""Where the time of a rest-shape solve goes, per scene.

    python benchmarks/profile_solve.py [--repeat 5] [--scenes "9x9 centre cell,41x41 several blocks"]

Runs ``solver.solve`` (preset ``final``, setup cached, kernels loaded) under cProfile and sums the
time of the functions that make up a Newton iteration into a few parts: element kernels + assembly,
energy evaluations of the line search, numeric factorization, triangular solves, the predictor's load
derivative, and everything else (Python control flow, array glue). Writes ``profile_solve.md``.
cProfile adds overhead to every Python call, so the shares, not the absolute times, are the point.
"""

from __future__ import annotations

import argparse
import cProfile
import os
import pstats
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import solver  # noqa: E402
from report import command, write_markdown  # noqa: E402
from scenes import shipped_patterns, size_scenes  # noqa: E402

# (file suffix, function name) -> part
PARTS = {
    ("morph.py", "residual"): "kernels + assembly",  # includes the kernels call and the CSC wrapper
    ("morph.py", "energy"): "line-search energy",
    ("linsolve.py", "refactor"): "factorization",
    ("linsolve.py", "solve"): "triangular solves",
    ("morph.py", "load_derivative"): "predictor load derivative",
}


def profile(pattern, repeat: int) -> tuple[dict, float, dict]:
    solver.solve(pattern)  # setup cached, kernels loaded
    pr = cProfile.Profile()
    t0 = time.perf_counter()
    pr.enable()
    for _ in range(repeat):
        shape = solver.solve(pattern)
    pr.disable()
    wall = (time.perf_counter() - t0) / repeat
    st = pstats.Stats(pr)
    total = max(v[3] for v in st.stats.values())  # cumulative time of the outermost call
    parts: dict[str, float] = {}
    for (fname, _line, func), (_cc, _nc, _tt, ct, _callers) in st.stats.items():
        for (suffix, name), part in PARTS.items():
            if fname.endswith(suffix) and func == name:
                parts[part] = parts.get(part, 0.0) + ct
    return {k: v / repeat for k, v in parts.items()}, total / repeat, {"wall": wall, **shape.stats}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--scenes", default="9x9 centre cell,9x9 several blocks,21x21 several blocks,41x41 several blocks")
    ap.add_argument("--out", default=str(Path(__file__).resolve().parent / "results"))
    args = ap.parse_args()
    all_scenes = {**{f"paper: {k}": v for k, v in shipped_patterns().items()}, **size_scenes()}
    load0 = os.getloadavg()[0]
    order = ["kernels + assembly", "line-search energy", "factorization", "triangular solves", "predictor load derivative"]
    rows = []
    for name in [s.strip() for s in args.scenes.split(",") if s.strip()]:
        pattern = all_scenes[name]
        rep = args.repeat if pattern.size <= 500 else 1
        parts, total, stats = profile(pattern, rep)
        row = {
            "scene": name,
            "dof": stats["n_dof"],
            "factorizations": stats["factorizations"],
            "profiled_ms_per_solve": round(1e3 * total, 1),
        }
        known = 0.0
        for p in order:
            v = parts.get(p, 0.0)
            known += v
            row[p] = f"{100 * v / total:.0f}%"
        row["other (Python, glue)"] = f"{100 * (total - known) / total:.0f}%"
        row["ms per factorization (profiled)"] = round(1e3 * parts.get("factorization", 0.0) / stats["factorizations"], 3)
        rows.append(row)
        print(row, flush=True)
    header = (
        f"Measured {time.strftime('%Y-%m-%d')}, load average {load0:.1f}; "
        f"{command()}; preset final, setup cached. "
        "Shares of the profiled time (cProfile inflates Python-call-heavy parts)."
    )
    print(write_markdown(Path(args.out) / "profile_solve.md", header, list(rows[0]), rows))


if __name__ == "__main__":
    main()
