"""What stable rest shapes cost: the branch-switching solve against following the path to its end.

    python benchmarks/branches.py [--repeat 9] [--out benchmarks/results]

For symmetric patterns (where the symmetric branch loses stability) and asymmetric ones (where it does
not), each solved with ``stable=True`` (the default: every equilibrium checked, a lost stability
bisected, the state pushed along the lowest eigenvector and Π minimised) and with ``stable=False``
(the path followed to λ = 1, whatever the tangent there). Both variants of a row run round-robin in
one process, so that the machine's load drifts over both alike; the ratio is of their medians.

Writes ``branches.md`` and ``branches.csv``: Π of both, how far the shapes lie apart, switches,
factorizations, median wall time (warm: the design's setup cached, as in the app) and the ratio.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
from pathlib import Path

import numpy as np

import solver
from report import measured, write_tables


def cases() -> dict[str, np.ndarray]:
    """name -> (M, N) bool pattern."""
    out = {}
    p = np.zeros((9, 9), bool)
    p[4, 4] = True
    out["9x9 centre cell (default design)"] = p
    p = np.zeros((9, 9), bool)
    p[3:6, 3:6] = True
    out["9x9 3x3 centre block"] = p
    p = np.zeros((11, 11), bool)
    p[3, 3] = p[3, 7] = p[7, 3] = p[7, 7] = True
    out["11x11 four snags"] = p
    p = np.zeros((9, 9), bool)
    p[2, 2] = p[4, 4] = p[6, 6] = True
    out["9x9 diagonal of three"] = p
    p = np.zeros((9, 9), bool)
    p[4, 1:8] = True
    out["9x9 strip of seven (x-mirror)"] = p
    rng = np.random.default_rng(3)
    for k in range(2):
        p = np.zeros((9, 9), bool)
        p.flat[rng.choice(81, 5, replace=False)] = True
        out[f"9x9 five random cells #{k}"] = p
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=9)
    ap.add_argument("--presets", default="final,preview")
    ap.add_argument("--out", default=str(Path(__file__).parent / "results"))
    args = ap.parse_args()
    load0 = os.getloadavg()[0]
    rows = []
    for name, pattern in cases().items():
        for preset in args.presets.split(","):
            shapes = {s: solver.solve(pattern, preset=preset, stable=s) for s in (True, False)}  # warm the cache
            times = {True: [], False: []}
            for _ in range(args.repeat):
                for s in (True, False):
                    t0 = time.perf_counter()
                    solver.solve(pattern, preset=preset, stable=s)
                    times[s].append(time.perf_counter() - t0)
            a, b = shapes[True], shapes[False]
            t_on, t_off = statistics.median(times[True]), statistics.median(times[False])
            moved = float(np.linalg.norm(a.nodes - b.nodes, axis=1).max())
            rows.append(
                {
                    "pattern": name,
                    "preset": preset,
                    "energy_stable": f"{a.energy:.4f}",
                    "energy_path_end": f"{b.energy:.4f}",
                    "path_end_stable": bool(b.stats["stable"]),
                    "max_node_distance_mm": f"{moved:.3f}",
                    "switches": len(a.stats["switches"]),
                    "bisections": a.stats["bisections"],
                    "factorizations_stable": a.stats["factorizations"],
                    "factorizations_path_end": b.stats["factorizations"],
                    "ms_stable": round(1e3 * t_on, 2),
                    "ms_path_end": round(1e3 * t_off, 2),
                    "ratio": round(t_on / t_off, 2),
                }
            )
            print(rows[-1], flush=True)
    header = (
        f"{measured(load0)}: medians of {args.repeat} warm solves per variant, round-robin. "
        "stable: the default rest shape (a stable equilibrium reached along the path); path_end: "
        "`stable=False`, the path followed to λ = 1; path_end_stable: whether that end point's tangent "
        "is positive definite; max_node_distance_mm: largest distance of a node between the two shapes "
        "(both carry the same 3-2-1 support)."
    )
    print(write_tables(args.out, "branches", header, rows))


if __name__ == "__main__":
    main()
