"""Solve speed and rest shapes of two source trees side by side, in one run (A/B).

    python benchmarks/ab_solve.py --base /path/to/other/checkout [--repeat 7] [--random 40] [--quick]
                                  [--out benchmarks/results]

One worker process per variant, each importing ``solver`` from its own tree (its extension built in place):
``base`` (the other tree, its default backend), ``new`` (this tree, its default backend) and ``numpy`` (this
tree with ``SNAGSTUDIO_BACKEND=numpy``, the no-compiler fallback). The scenes of ``benchmarks/solve.py`` (shipped
patterns and 9 x 9 ... 60 x 60 sheets) are timed round-robin over the variants (cold: setup included), so load
changes hit all alike; medians and the new / base ratio per scene, of wall and of process CPU time (which other
jobs on a loaded machine disturb less). Then ``--random`` random 9 x 9 patterns (30 %
snagged, seeded) and every scene are solved once at ``final`` by each variant and the rest shapes compared: max
|Δ node| against base, and whether iterations and factorizations agree. Writes ``ab_solve.md`` (``--name``).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent


def worker(root: str) -> None:
    """Read {"pattern": file, "preset": p, "cold": b, "nodes": file | null} lines, answer {"t": wall s, "cpu": process
    CPU s, ...} lines."""
    sys.path.insert(0, root)
    sys.path.insert(1, str(HERE))
    import numpy as np

    import solver
    from solver import morph

    p = np.zeros((9, 9), bool)
    p[4, 4] = True
    solver.solve(p)  # (load or compile the kernels outside the timings)
    # the base clone may predate solver.morph.clear_prepared (then its cache is the module's _PREPARED)
    clear = getattr(morph, "clear_prepared", None) or getattr(morph, "_PREPARED").clear
    print(json.dumps({"ready": solver.__file__}), flush=True)
    for line in sys.stdin:
        job = json.loads(line)
        pattern = np.load(job["pattern"])
        if job["cold"]:
            clear()
        t0, c0 = time.perf_counter(), time.process_time()
        shape = solver.solve(pattern, preset=job["preset"])
        t, cpu = time.perf_counter() - t0, time.process_time() - c0
        if job.get("nodes"):
            np.save(job["nodes"], shape.nodes)
        st = shape.stats
        print(json.dumps({"t": t, "cpu": cpu, "iterations": st["iterations"], "factorizations": st["factorizations"]}), flush=True)


class Worker:
    def __init__(self, root: Path, env: dict):
        e = {**os.environ, **env, "PYTHONPATH": str(root)}
        self.p = subprocess.Popen(
            [sys.executable, __file__, "--worker", str(root)], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=e
        )
        self.ready = json.loads(self.p.stdout.readline())["ready"]

    def run(self, **job) -> dict:
        self.p.stdin.write(json.dumps(job) + "\n")
        self.p.stdin.flush()
        return json.loads(self.p.stdout.readline())

    def close(self):
        self.p.stdin.close()
        self.p.wait()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--base", required=True, help="the other source tree (its solver/_ckernels built in place)")
    ap.add_argument("--repeat", type=int, default=7)
    ap.add_argument("--random", type=int, default=40)
    ap.add_argument("--quick", action="store_true", help="skip the 41 x 41 and 60 x 60 sheets")
    ap.add_argument("--out", default=str(HERE / "results"))
    ap.add_argument("--name", default="ab_solve", help="the table is written to OUT/NAME.md")
    args = ap.parse_args()
    import numpy as np

    sys.path.insert(0, str(HERE))
    from scenes import shipped_patterns, size_scenes

    scenes = {**{f"paper: {k}": v for k, v in shipped_patterns().items()}, **size_scenes()}
    if args.quick:
        scenes = {k: v for k, v in scenes.items() if not k.startswith(("41", "60"))}
    tmp = Path(tempfile.mkdtemp(prefix="ab_solve_"))
    files = {}
    for i, (name, p) in enumerate(scenes.items()):
        files[name] = str(tmp / f"scene{i}.npy")
        np.save(files[name], p)
    rng = np.random.default_rng(0)
    randoms = {}
    for i in range(args.random):
        randoms[f"random 9x9 #{i}"] = str(tmp / f"random{i}.npy")
        np.save(randoms[f"random 9x9 #{i}"], rng.random((9, 9)) < 0.3)
    load0 = os.getloadavg()
    t_start = time.perf_counter()
    variants = {"base": Worker(Path(args.base), {}), "new": Worker(ROOT, {}), "numpy": Worker(ROOT, {"SNAGSTUDIO_BACKEND": "numpy"})}
    rows = []
    for name, path in files.items():
        for preset in ("preview", "final"):
            n_rep = args.repeat if scenes[name].size <= 500 else 2
            times = {k: [] for k in variants}
            cpus = {k: [] for k in variants}
            order = list(variants)
            for r in range(n_rep):
                for k in order if r % 2 == 0 else order[::-1]:
                    if k == "numpy" and (scenes[name].size > 500 or (scenes[name].size > 81 and r >= 3)):
                        continue
                    got = variants[k].run(pattern=path, preset=preset, cold=True)
                    times[k].append(got["t"])
                    cpus[k].append(got["cpu"])
            med = {k: statistics.median(v) if v else float("nan") for k, v in times.items()}
            cpu = {k: statistics.median(v) for k, v in cpus.items() if v}
            rows.append((name, preset, med["base"], med["new"], med["new"] / med["base"], med["numpy"], cpu["new"] / cpu["base"]))
            print(rows[-1], flush=True)
    shapes = []
    for name, path in {**files, **randoms}.items():
        got = {}
        for k, w in variants.items():
            nodes = str(tmp / f"nodes_{k}.npy")
            got[k] = (w.run(pattern=path, preset="final", cold=True, nodes=nodes), np.load(nodes))
        ref = got["base"][1]
        scale = float(np.ptp(ref))
        shapes.append(
            (
                name,
                float(np.abs(got["new"][1] - ref).max()),
                float(np.abs(got["numpy"][1] - ref).max()),
                scale,
                got["new"][0]["iterations"] == got["base"][0]["iterations"]
                and got["new"][0]["factorizations"] == got["base"][0]["factorizations"],
            )
        )
    for w in variants.values():
        w.close()
    load1 = os.getloadavg()
    commit = subprocess.run(["git", "-C", str(ROOT), "log", "-1", "--format=%h"], capture_output=True, text=True).stdout.strip()
    base_commit = subprocess.run(["git", "-C", args.base, "log", "-1", "--format=%h"], capture_output=True, text=True).stdout.strip()
    import platform

    from snagstudio.provenance import cpu_model

    ratios = [r[4] for r in rows]
    cpu_ratios = [r[6] for r in rows]
    lines = [
        "# Solve speed and rest shapes, side by side",
        "",
        f"Measured {time.strftime('%Y-%m-%d %H:%M')} UTC on {cpu_model() or 'unknown CPU'} ({platform.machine()}), {os.cpu_count()} cores "
        f"(shared), Python "
        f"{platform.python_version()}, numpy {np.__version__}; load average {load0[0]:.2f} at the start, "
        f"{load1[0]:.2f} at the end, {time.perf_counter() - t_start:.0f} s in all. "
        f"`python benchmarks/ab_solve.py --base {args.base} --repeat {args.repeat} --random {args.random}"
        f"{' --quick' if args.quick else ''}`: new = this tree ({commit}, C backend), base = {base_commit} (its "
        "default backend), numpy = this tree with SNAGSTUDIO_BACKEND=numpy "
        f"(the fallback without a C compiler: numpy kernels, QDLDL). Cold solves (setup included), medians of "
        f"{args.repeat} round-robin runs (2 for sheets over 500 cells, numpy not run there; numpy 3 for the other "
        "sheets over 81 cells).",
        "",
        "| scene | preset | base ms | new ms | new / base | CPU new / base | numpy ms | numpy / new |",
        "|---|---|---:|---:|---:|---:|---:|---:|",
    ]
    for name, preset, b, n, r, npy, rc in rows:
        lines.append(
            f"| {name} | {preset} | {1e3 * b:.1f} | {1e3 * n:.1f} | {r:.3f} | {rc:.3f} | "
            + (f"{1e3 * npy:.1f} | {npy / n:.2f} |" if npy == npy else " | |")
        )
    lines += [
        "",
        f"new / base over the {len(ratios)} rows: median {statistics.median(ratios):.3f}, "
        f"min {min(ratios):.3f}, max {max(ratios):.3f}; of the process CPU times (less hit by other jobs on "
        f"a loaded machine) median {statistics.median(cpu_ratios):.3f}, min {min(cpu_ratios):.3f}, max "
        f"{max(cpu_ratios):.3f}.",
        "",
        "## Rest shapes at `final` (max |Δ node| against base, mm; the scene's extent for scale)",
        "",
        "| scene | new | numpy | extent | new: same iterations and factorizations |",
        "|---|---:|---:|---:|---|",
    ]
    for name, dn, dp, scale, same in shapes:
        lines.append(f"| {name} | {dn:.2e} | {dp:.2e} | {scale:.1f} | {'yes' if same else 'no'} |")
    dn = [s[1] for s in shapes]
    lines += [
        "",
        f"Largest |Δ node| of new against base over the {len(shapes)} designs: {max(dn):.2e} mm; "
        f"same counts in {sum(s[4] for s in shapes)} of {len(shapes)}; largest numpy against base: "
        f"{max(s[2] for s in shapes):.2e} mm.",
    ]
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / f"{args.name}.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    if len(sys.argv) == 3 and sys.argv[1] == "--worker":
        worker(sys.argv[2])
    else:
        main()
