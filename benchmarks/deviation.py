"""Benchmark: registration + deviation of a rest shape against prepared targets (issue 5).

    python benchmarks/deviation.py [--repeat 15] [--sizes 9,41] [--out benchmarks/results/deviation.md]

Times one full evaluation (global registration from the principal-axes candidates, exact refinement,
per-node distances) of a 9 x 9 and a 41 x 41 rest shape's smoothed surface against every shipped patch
(9 x 9 and 13 x 13 sheets only: that is what they are cut for) and against analytic sphere caps sized to
each sheet with about 20,000 and 100,000 faces, once each target is prepared. Also times a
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
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "deviation.md"))
    ap.add_argument("--sizes", default="9,41", help="sheet sizes M (M x M rest shapes), comma-separated")
    args = ap.parse_args(argv)
    shapes = {M: rest_shape(M) for M in (int(s) for s in args.sizes.split(","))}
    pitch = solver.Material().a
    jobs = []  # (target, sheet sizes it is measured with)
    small = [M for M in shapes if M <= 13]
    if small:  # the shipped patches are cut for 9 x 9 and 13 x 13 sheets
        for f in sorted((ROOT / "assets" / "targets").glob("*_*x*.ply")):
            jobs.append((load_target(f), small))
    for M in shapes:
        # analytic caps sized to the sheet (arc length M * pitch, radius keeping the 9 x 9 case's
        # 94.5 mm on R 100 mm proportions), about 20,000 and 100,000 faces
        size, radius = M * pitch, 100.0 * M / 9.0
        for res in (101, 224):
            t = st.sphere_cap(radius=radius, size=size, resolution=res)
            t.name = f"sphere cap R{radius:.0f}, {size:.1f} mm"
            jobs.append((t, [M]))
    rows = []
    for t, sizes in jobs:
        t0 = time.perf_counter()
        type(t)(t.vertices, t.faces)
        prep = 1e3 * (time.perf_counter() - t0)
        for M in sizes:
            shape = shapes[M][0]
            dev = shape_deviation(shape, t)
            full = median_ms(lambda: shape_deviation(shape, t), args.repeat)
            reg = dev.registration
            warm = median_ms(lambda: shape_deviation(shape, t, initial=(reg.rotation, reg.translation),
                                                     global_search=False), args.repeat)
            row = [t.name, str(t.n_faces), f"{prep:.0f}", f"{M}x{M}", str(len(dev.distance)), f"{full:.1f}",
                   f"{warm:.1f}", f"{dev.rms:.3f}", str(reg.iterations)]
            rows.append(row)
            print(" | ".join(row), flush=True)
    head = ["target", "faces", "prepare ms", "sheet", "nodes", "full ms", "warm ms", "rms mm", "exact iterations"]
    lines = [
        "# Deviation benchmark",
        "",
        f"`python benchmarks/deviation.py --repeat {args.repeat} --sizes {args.sizes}`; median of {args.repeat} runs after a warm-up. "
        f"Machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores (shared with other jobs), "
        f"Python {platform.python_version()}, numpy {np.__version__}; load average at the end "
        f"{os.getloadavg()[0]:.1f} (1 min).",
        "",
        "Rest shapes: " + "; ".join(f"{M}x{M}: {src}" for M, (_, src) in shapes.items()) + ". "
        "'full' = global registration (principal-axes candidates with flips) + exact refinement + per-node "
        "distances (shape_deviation, smoothed surface included); 'warm' = refinement from the pose found before "
        "(the GA case). rms = sqrt(mean d_q^2). 'prepare' = building the Target.",
        "",
        "| " + " | ".join(head) + " |",
        "|" + "---|" * len(head),
    ] + ["| " + " | ".join(r) + " |" for r in rows]
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text("\n".join(lines) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
