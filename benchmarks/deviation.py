"""Benchmark: registration + deviation of a rest shape against prepared targets.

    python benchmarks/deviation.py [--repeat 15] [--sizes 9,41] [--baseline REV] [--out benchmarks/results/deviation.md]

Times one full evaluation (global registration from the principal-axes candidates, exact refinement,
per-node distances) of a 9 x 9 and a 41 x 41 rest shape's smoothed surface against every shipped patch
(9 x 9 and 13 x 13 sheets only: that is what they are cut for) and against analytic sphere caps sized to
each sheet with about 20,000 and 100,000 faces, once each target is prepared. Also times a
warm-started evaluation (``initial=`` the pose found before, ``global_search=False``), the GA case of a
child whose parent's pose is known. Writes a markdown table of medians of wall-clock time and of
the thread's CPU time (the latter much less disturbed by other jobs on a shared machine).

``--baseline REV`` also times the full evaluation with the Python files of ``solver/`` as of git revision REV
(a temporary copy of the package), interleaved
with the current code in the same run, so the ratio is not a comparison across machine states.
"""

from __future__ import annotations

import argparse
import importlib
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

import solver  # noqa: E402
from solver.geometry import targets as st  # noqa: E402
from solver.measure.deviation import shape_deviation  # noqa: E402
from snagstudio.targets import load_target  # noqa: E402
from report import machine, write_markdown  # noqa: E402


def rest_shape(M: int):
    """A rest shape with a centre snag: the real solver's if it runs, else the test stand-in."""
    pattern = np.zeros((M, M), int)
    pattern[M // 2, M // 2] = 1
    try:
        return solver.solve(pattern, preset="preview"), "solver.solve"
    except Exception:  # the solver is not this benchmark's subject
        from test_deviation import stand_in_shape

        return stand_in_shape(pattern, radius=60.0), "stand-in (trivial shape bent onto R 60 mm)"


def median_ms(fns, repeat: int) -> list[tuple[float, float]]:
    """Median (wall ms, CPU ms) of each function, the functions run in turn ``repeat`` times after a
    warm-up (interleaved, so a change of machine load hits them alike)."""
    for fn in fns:
        fn()  # warm-up
    wall = [[] for _ in fns]
    cpu = [[] for _ in fns]
    for _ in range(repeat):
        for i, fn in enumerate(fns):
            c0, t0 = time.thread_time(), time.perf_counter()
            fn()
            wall[i].append(time.perf_counter() - t0)
            cpu[i].append(time.thread_time() - c0)
    return [(1e3 * statistics.median(w), 1e3 * statistics.median(c)) for w, c in zip(wall, cpu)]


def geometry_kernels() -> str:
    """Which geometry kernels this run measures: the C extension solver._cgeometry, or the numpy paths."""
    from solver.backend import geometry_backend

    return "C (solver._cgeometry)" if geometry_backend() == "c" else "numpy (solver._cgeometry not built)"


def baseline_package(rev: str):
    """The Python files of ``solver/`` as of git revision ``rev``, under the name ``baseline_solver`` (the
    compiled extensions are the current build's); returns its deviation module (``solver/deviation.py`` before
    the package had layers, ``solver/measure/deviation.py`` after)."""
    import atexit
    import io
    import tarfile

    tmp = Path(tempfile.mkdtemp(prefix="devbench_"))
    atexit.register(shutil.rmtree, tmp, True)
    tar = subprocess.run(["git", "-C", str(ROOT), "archive", rev, "solver"], check=True, capture_output=True).stdout
    with tarfile.open(fileobj=io.BytesIO(tar)) as t:
        t.extractall(tmp, filter="data")
    (tmp / "solver").rename(tmp / "baseline_solver")
    sys.path.insert(0, str(tmp))
    old = (tmp / "baseline_solver" / "deviation.py").exists()
    return importlib.import_module("baseline_solver.deviation" if old else "baseline_solver.measure.deviation")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=15)
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "deviation.md"))
    ap.add_argument("--sizes", default="9,41", help="sheet sizes M (M x M rest shapes), comma-separated")
    ap.add_argument("--baseline", default=None, help="git revision whose deviation/registration to time alongside")
    args = ap.parse_args(argv)
    base = baseline_package(args.baseline) if args.baseline else None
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
    load0 = os.getloadavg()
    for t, sizes in jobs:
        t0 = time.perf_counter()
        type(t)(t.vertices, t.faces)
        prep = 1e3 * (time.perf_counter() - t0)
        tb = base.Target(t.vertices, t.faces, name=t.name) if base is not None else None
        for M in sizes:
            shape = shapes[M][0]
            dev = shape_deviation(shape, t)
            reg = dev.registration
            fns = [
                lambda: shape_deviation(shape, t),
                lambda: shape_deviation(shape, t, initial=(reg.rotation, reg.translation), global_search=False),
            ]
            if base is not None:
                dev_b = base.shape_deviation(shape, tb)
                fns.append(lambda: base.shape_deviation(shape, tb))
            times = median_ms(fns, args.repeat)
            (full, full_cpu), (warm, warm_cpu) = times[:2]
            row = [
                t.name,
                str(t.n_faces),
                f"{prep:.0f}",
                f"{M}x{M}",
                str(len(dev.distance)),
                f"{full:.1f}",
                f"{full_cpu:.1f}",
                f"{warm:.1f}",
                f"{warm_cpu:.1f}",
                f"{dev.rms:.3f}",
                str(reg.iterations),
            ]
            if base is not None:
                row += [f"{times[2][0]:.1f}", f"{times[2][1]:.1f}", f"{times[2][1] / full_cpu:.1f}", f"{dev_b.rms:.3f}"]
            rows.append(row)
            print(" | ".join(row), flush=True)
    head = [
        "target",
        "faces",
        "prepare ms",
        "sheet",
        "nodes",
        "full ms",
        "full CPU ms",
        "warm ms",
        "warm CPU ms",
        "rms mm",
        "exact iterations",
    ]
    if base is not None:
        head += [f"{args.baseline} full ms", f"{args.baseline} full CPU ms", "CPU ratio", f"{args.baseline} rms mm"]
    header = (
        "# Deviation benchmark\n\n"
        f"`python benchmarks/deviation.py --repeat {args.repeat} --sizes {args.sizes}"
        + (f" --baseline {args.baseline}" if args.baseline else "")
        + f"`; median of {args.repeat} runs after a warm-up (wall clock, and CPU time of the thread). "
        f"Machine: {machine()} (shared with other jobs), geometry kernels {geometry_kernels()}; load average at the start "
        f"{load0[0]:.1f} (1 min), at the end {os.getloadavg()[0]:.1f} (1 min), {os.getloadavg()[1]:.1f} (5 min).\n\n"
        "Rest shapes: " + "; ".join(f"{M}x{M}: {src}" for M, (_, src) in shapes.items()) + ". "
        "'full' = global registration (principal-axes candidates with flips) + exact refinement + per-node "
        "distances (shape_deviation, smoothed surface included); 'warm' = refinement from the pose found before "
        "(the GA case). rms = sqrt(mean d_q^2). 'prepare' = building the Target."
    )
    write_markdown(Path(args.out), header, head, [dict(zip(head, r)) for r in rows])
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
