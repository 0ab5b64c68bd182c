"""The settled solve after a preview: ``solver.refine`` (carry the preview on) against a fresh ``final`` solve.

    python benchmarks/refine.py [--repeat 7] [--quick]

For each size scene (``scenes.size_scenes``) and the shipped paper patterns: solve at ``preview`` (setup
cached, as in the app after its preview), then time ``solver.refine(preview)`` and a fresh
``solver.solve(..., preset="final")`` back to back, ``--repeat`` times (3 for the 41 x 41 and 60 x 60 sheets).
Writes ``results/refine.md``: medians, the factorizations the refinement added, whether it carried the preview
on (or solved afresh, where that would not be the same computation), and the largest node distance between
the two final shapes.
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
from report import conditions, write_text  # noqa: E402
from scenes import shipped_patterns, size_scenes  # noqa: E402

OUT = Path(__file__).resolve().parent / "results"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeat", type=int, default=7)
    ap.add_argument("--quick", action="store_true", help="skip the 41 x 41 and 60 x 60 sheets")
    ap.add_argument("--out", type=Path, default=OUT)
    args = ap.parse_args()
    scenes = {f"paper {k}": v for k, v in shipped_patterns().items()}
    scenes.update({k: v for k, v in size_scenes().items() if not (args.quick and ("41x41" in k or "60x60" in k))})
    load0 = os.getloadavg()[0]
    t_start = time.perf_counter()
    lines = [
        "| scene | DOF | refine (ms) | fresh final (ms) | ratio | factorizations added | carried on | max node distance (mm) |",
        "|---|---:|---:|---:|---:|---:|---|---:|",
    ]
    for name, p in scenes.items():
        solver.solve(p, preset="preview")  # setup cached, compiled kernels warm
        big = "41x41" in name or "60x60" in name
        tr, tf, added, dist, carried = [], [], [], [], []
        for _ in range(3 if big else args.repeat):
            pv = solver.solve(p, preset="preview")
            t0 = time.perf_counter()
            r = solver.refine(pv)
            tr.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            f = solver.solve(p, preset="final")
            tf.append(time.perf_counter() - t0)
            carried.append(r.stats.get("refined_from") == "preview")
            added.append(r.stats["factorizations"] - pv.stats["factorizations"] if carried[-1] else r.stats["factorizations"])
            dist.append(float(np.abs(r.nodes - f.nodes).max()))
        mr, mf = statistics.median(tr) * 1e3, statistics.median(tf) * 1e3
        lines.append(
            f"| {name} | {f.stats['n_dof']} | {mr:.1f} | {mf:.1f} | {mf / mr:.1f} | "
            f"{statistics.median(added):.0f} | {'yes' if all(carried) else ('no' if not any(carried) else 'some')} | "
            f"{max(dist):.1e} |"
        )
        print(lines[-1], flush=True)
    text = (
        "# Settled solve after a preview: `solver.refine` against a fresh `final` solve\n\n"
        f"`python benchmarks/refine.py --repeat {args.repeat}{' --quick' if args.quick else ''}` on "
        f"{conditions(load0, t_start)}. Medians (3 repeats for the 41 x 41 and 60 x 60 sheets); "
        "setup cached for both (the app has just solved the preview). *carried on*: `refine` continued the "
        "preview's last iterate (else it solved afresh, where that would not be the same computation; its "
        "factorizations are then the fresh solve's). Distance: largest node difference between `refine`'s "
        "and the fresh solve's final shapes (same support, no alignment).\n\n" + "\n".join(lines) + "\n"
    )
    print(write_text(args.out / "refine.md", text))


if __name__ == "__main__":
    main()
