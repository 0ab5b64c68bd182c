"""How run time and memory of one rest shape grow with the sheet size (the aim: about linearly, up to 60 x 60).

    python benchmarks/size_scaling.py [--sizes 9 15 21 31 41 51 60] [--repeat 3] [--out benchmarks/results]

Every size runs in a fresh Python process (so peak memory is that solve's own): imports, one 3 x 3 warm-up
solve (kernels loaded), then the timed cold ``final`` solves of the "several blocks" sheet of
``scenes.several_blocks``. Memory: the process's peak resident set size after the solves minus the one
after the warm-up (ru_maxrss, includes CHOLMOD/QDLDL factors), and the tracemalloc peak of the solve
(numpy arrays and Python objects, not the C factor). A log-log least-squares fit over the sizes gives
the exponents: time ∝ cells^α, memory ∝ cells^β (1 = linear). Writes ``size_scaling.{md,csv}``.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

from report import markdown_table, write_csv, write_text

HERE = Path(__file__).resolve().parent

CHILD = r"""
import json, resource, statistics, sys, time, tracemalloc
sys.path.insert(0, {here!r})
import numpy as np
import solver
from solver import morph
from scenes import several_blocks
n, repeat = {n}, {repeat}
solver.solve(np.eye(3, dtype=bool))
rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
p = several_blocks(n)
times = []
for _ in range(repeat):
    morph.clear_prepared()
    t0 = time.perf_counter()
    s = solver.solve(p)
    times.append(time.perf_counter() - t0)
rss1 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
morph.clear_prepared()
tracemalloc.start()
solver.solve(p)
_, peak = tracemalloc.get_traced_memory()
tracemalloc.stop()
st = s.stats
print(json.dumps(dict(n=n, cells=p.size, dof=st["n_dof"], time_s=statistics.median(times),
                      factorizations=st["factorizations"], increments=st["increments"],
                      rss_mib=(rss1 - rss0) / 1024.0, traced_mib=peak / 2**20,
                      backend="")))
"""


def fit_exponent(x, y) -> float:
    import numpy as np

    return float(np.polyfit(np.log(x), np.log(y), 1)[0])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[9, 15, 21, 31, 41, 51, 60])
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--out", default=str(HERE / "results"))
    args = ap.parse_args()
    load0 = os.getloadavg()[0]
    t_start = time.time()
    rows = []
    for n in args.sizes:
        code = CHILD.format(here=str(HERE), n=n, repeat=args.repeat if n <= 41 else 1)
        out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
        row = json.loads(out.stdout.strip().splitlines()[-1])
        row.pop("backend")
        row["ms_per_cell"] = 1e3 * row["time_s"] / row["cells"]
        row["rss_kib_per_cell"] = 1024 * row["rss_mib"] / row["cells"]
        row["traced_kib_per_cell"] = 1024 * row["traced_mib"] / row["cells"]
        rows.append(row)
        print(row, flush=True)
    cells = [r["cells"] for r in rows]
    alpha = fit_exponent(cells, [r["time_s"] for r in rows])
    big = [r for r in rows if r["cells"] >= 400]  # below that the process's fixed overheads dominate RSS
    beta_rss = fit_exponent([r["cells"] for r in big], [max(r["rss_mib"], 1e-3) for r in big]) if len(big) > 1 else float("nan")
    beta_tr = fit_exponent(cells, [r["traced_mib"] for r in rows])
    out_dir = Path(args.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    cols = [
        "n",
        "cells",
        "dof",
        "time_s",
        "ms_per_cell",
        "factorizations",
        "increments",
        "rss_mib",
        "rss_kib_per_cell",
        "traced_mib",
        "traced_kib_per_cell",
    ]
    write_csv(out_dir / "size_scaling.csv", [{c: r[c] for c in cols} for r in rows])

    def fmt(v):
        return f"{v:.3g}" if isinstance(v, float) else str(v)

    lines = [
        "# Run time and memory against sheet size (several-blocks sheets, preset `final`, cold)",
        "",
        f"`python benchmarks/{Path(__file__).name} {' '.join(sys.argv[1:])}` on {os.cpu_count()} cores, "
        f"{time.strftime('%Y-%m-%d')}; load average {load0:.1f} at the start and {os.getloadavg()[0]:.1f} at the end; "
        f"{time.time() - t_start:.0f} s in all. One fresh process per size; time: median of "
        f"{args.repeat} solves up to 41 x 41, one above. rss: peak resident memory growth during the solves "
        "(includes the sparse factor); traced: tracemalloc peak of one solve (numpy and Python, not the factor).",
        "",
        f"Fitted exponents (log-log least squares): time ∝ cells^{alpha:.2f} over all sizes; "
        f"rss ∝ cells^{beta_rss:.2f} over the sheets of 400 cells and more; traced ∝ cells^{beta_tr:.2f}.",
        "",
        *markdown_table(cols, [{c: fmt(r[c]) for c in cols} for r in rows]),
    ]
    print(write_text(out_dir / "size_scaling.md", "\n".join(lines) + "\n"))


if __name__ == "__main__":
    main()
