"""Benchmark: registration + deviation of a rest shape against prepared targets (issue 5).

    python benchmarks/deviation.py [--repeat 15] [--out benchmarks/deviation.md]

Times one full evaluation (global registration from the principal-axes candidates, exact refinement,
per-node distances) of a 9 x 9 and a 41 x 41 rest shape's smoothed surface against every shipped patch
and against analytic 20,000- and 100,000-face targets, once each target is prepared. Also times a
warm-started evaluation (``initial=`` the pose found before, ``global_search=False``), the GA case of a
child whose parent's pose is known. Writes a markdown table of medians.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

import solver  # noqa: E402
from solver import targets as st  # noqa: E402
from solver.deviation import shape_deviation  # noqa: E402
from snagstudio.targets import load_target  # noqa: E402


def rest_shape(M: int):
    """A rest shape with a centre snag: the real solver's if it runs, else the test stand-in."""
    pattern = np.zeros((M, M), int)
    pattern[M // 2, M // 2] = 1
    try:
        return solver.solve(pattern, preset="preview"), "solver.solve"
    except Exception:  # the solver is not this benchmark's subject
        from test_deviation import stand_in_shape

        return stand_in_shape(pattern, radius=60.0), "stand-in (trivial shape bent onto R 60 mm)"


def median_ms(fn, repeat: int) -> float:
    fn()  # warm-up
    ts = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return 1e3 * statistics.median(ts)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=15)
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "deviation.md"))
    ap.add_argument("--sizes", default="9,41", help="sheet sizes M (M x M rest shapes), comma-separated")
    args = ap.parse_args(argv)
    shapes = {M: rest_shape(M) for M in (int(s) for s in args.sizes.split(","))}
    targets = []
    for f in sorted((ROOT / "assets" / "targets").glob("*_*x*.ply")):
        targets.append(load_target(f))
    for n_faces, res in ((20_000, 101), (100_000, 224)):
        t = st.sphere_cap(radius=100.0, resolution=res)
        t.name = f"sphere cap R100, {t.n_faces} faces"
        targets.append(t)
    rows = []
    for t in targets:
        row = [t.name, str(t.n_faces)]
        t0 = time.perf_counter()
        type(t)(t.vertices, t.faces)
        row.append(f"{1e3 * (time.perf_counter() - t0):.0f}")
        for M, (shape, _) in shapes.items():
            dev = shape_deviation(shape, t)
            full = median_ms(lambda: shape_deviation(shape, t), args.repeat)
            reg = dev.registration
            warm = median_ms(lambda: shape_deviation(shape, t, initial=(reg.rotation, reg.translation),
                                                     global_search=False), args.repeat)
            row += [f"{full:.1f}", f"{warm:.1f}", f"{dev.rms:.2f}"]
        rows.append(row)
        print(" | ".join(row), flush=True)
    head = ["target", "faces", "prepare ms"]
    for M, (shape, _) in shapes.items():
        head += [f"{M}x{M} full ms", f"{M}x{M} warm ms", f"{M}x{M} rms mm"]
    lines = [
        "# Deviation benchmark",
        "",
        f"`python benchmarks/deviation.py --repeat {args.repeat} --sizes {args.sizes}`; median of {args.repeat} runs after a warm-up. "
        f"Machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores (shared with other jobs), "
        f"Python {platform.python_version()}, numpy {np.__version__}.",
        "",
        "Rest shapes: " + "; ".join(f"{M}x{M}: {src}" for M, (_, src) in shapes.items()) + ". "
        "'full' = global registration (principal-axes candidates with flips) + exact refinement + per-node "
        "distances; 'warm' = refinement from the pose found before (the GA case). rms = sqrt(mean d_q^2).",
        "",
        "| " + " | ".join(head) + " |",
        "|" + "---|" * len(head),
    ] + ["| " + " | ".join(r) + " |" for r in rows]
    Path(args.out).write_text("\n".join(lines) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
