"""The C kernels (solver/_ckernels.c) against their numba twins, on the solver's own tangents.

    python benchmarks/c_kernels.py [--patterns 150] [--rounds 3] [--sizes 21 41] [--repeat 9]

1. Refactor: the tangent at the rest shape of GA patterns (9 x 9, from ``data/ga_calf9x9_patterns.txt``) and of
   the several-blocks sheets of ``--sizes``, factored by ``linsolve.Factor`` with either kernel; per matrix the
   median of ``--repeat`` refactors, the kernels interleaved. Also the largest relative difference of the two
   solutions of K x = r.
2. Assembly: the residual with the tangent (``FusedSystem.assemble``) at the same rest shapes, either kernel.
3. Whole solves (``solver.solve``, preset ``final``, setup included) of ``--patterns`` GA patterns with both C
   kernels and with both numba kernels, interleaved per pattern (order alternating) over ``--rounds`` rounds, CPU
   time of this thread (the machine is shared); the per-pattern median over rounds, its mean, the ratio of sums
   and the median of the per-pattern ratios; how far the rest shapes and the factorization counts differ.

Writes ``results/c_kernels.md``.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import numpy as np  # noqa: E402

from solver import kernels, linsolve, morph  # noqa: E402
from solver.inverse import unpack  # noqa: E402
from solver.weave import sheet  # noqa: E402

DATA = Path(__file__).resolve().parent / "data" / "ga_calf9x9_patterns.txt"


def ga_patterns(n: int) -> list[np.ndarray]:
    """The first ``n`` design vectors (81,) bool of the recorded paper-settings GA run."""
    keys = [ln.split()[0] for ln in DATA.read_text().splitlines() if ln.strip() and not ln.startswith("#")]
    return [unpack(bytes.fromhex(h), 81) for h in keys[:n]]


def rest_tangent(weave, theta):
    """(K upper CSC, r, BlockPattern, assembly times (numba µs, C µs)) at the rest shape of a ``final`` solve."""
    from solver.material import Material
    from solver.morph import SelfMorphing, _prepare

    _, mesh, fixed, _, asm = _prepare(weave, np.asarray(theta, dtype=bool), Material(), None)
    x = morph.solve(theta, weave=weave).nodes
    model = SelfMorphing(mesh, fixed, asm)
    r, K = model.residual(x, 1.0)
    th = model.theta_sf(1.0)
    fs = {}
    for k in ("numba", "c"):
        kernels.ASSEMBLE_KERNEL = k
        fs[k] = kernels.FusedSystem(mesh, asm)
    kernels.ASSEMBLE_KERNEL = "c"
    t = {"numba": [], "c": []}
    for i in range(9):
        for k in (("numba", "c") if i % 2 == 0 else ("c", "numba")):
            t0 = time.thread_time()
            for _ in range(20):
                fs[k].assemble(x, th, True)
            t[k].append((time.thread_time() - t0) / 20)
    return K, r, linsolve.BlockPattern(asm.free_of, asm.indptr, asm.indices), (1e6 * np.median(t["numba"]), 1e6 * np.median(t["c"]))


def refactor_times(K, r, nodes, repeat: int) -> tuple[float, float, float]:
    """(numba ms, C ms, max relative difference of the solutions): medians of interleaved refactors."""
    f = {}
    for k in ("numba", "c"):
        linsolve.BLOCK_KERNEL = k
        f[k] = linsolve.Factor(K, nodes=nodes)
    t = {"numba": [], "c": []}
    for i in range(repeat):
        for k in (("numba", "c") if i % 2 == 0 else ("c", "numba")):
            t0 = time.thread_time()
            f[k].refactor(K)
            t[k].append(time.thread_time() - t0)
    x0, x1 = f["numba"].solve(r), f["c"].solve(r)
    return 1e3 * np.median(t["numba"]), 1e3 * np.median(t["c"]), float(np.abs(x1 - x0).max() / np.abs(x0).max())


def whole_solves(pats, rounds: int):
    w = sheet(9, 9)

    def one(kernel, theta):
        linsolve.BLOCK_KERNEL = kernels.ASSEMBLE_KERNEL = kernel
        morph._PREPARED.clear()  # the Factor (and its kernel) is chosen with the setup
        t0 = time.thread_time()
        try:
            s = morph.solve(theta, weave=w)
            out = (s.nodes, s.stats["factorizations"])
        except morph.SolverError:
            out = (None, -1)
        return time.thread_time() - t0, out

    one("numba", pats[0]), one("c", pats[0])
    T = np.zeros((2, rounds, len(pats)))
    dist, fdiff = [], 0
    for r in range(rounds):
        for j, theta in enumerate(pats):
            got = {}
            for k in (("numba", "c") if (r + j) % 2 == 0 else ("c", "numba")):
                T[int(k == "c"), r, j], got[k] = one(k, theta)
            if r == 0:
                (a, fa), (b, fb) = got["numba"], got["c"]
                if a is not None and b is not None:
                    dist.append(float(np.linalg.norm(a - b, axis=1).max()))
                fdiff += int(fa != fb)
    return T, np.array(dist), fdiff


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--patterns", type=int, default=150)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--sizes", type=int, nargs="*", default=[21, 41])
    ap.add_argument("--repeat", type=int, default=9)
    ap.add_argument("--out", default=str(Path(__file__).resolve().parent / "results"))
    args = ap.parse_args(argv)
    if linsolve._c_factor_rows() is None:
        sys.exit("solver._ckernels is not built (or SNAGSTUDIO_C_KERNELS=0): run `pip install -e .` first")
    linsolve.BLOCK_THREADS = 1  # the kernels, not the threads
    saved = linsolve.BLOCK_KERNEL, kernels.ASSEMBLE_KERNEL
    load0 = os.getloadavg()
    lines = ["# C kernels (short vectors) against numba", "",
             f"`python benchmarks/c_kernels.py --patterns {args.patterns} --rounds {args.rounds} --sizes "
             f"{' '.join(map(str, args.sizes))} --repeat {args.repeat}`; 2 cores, load average at the start "
             f"{load0[0]:.2f}. CPU time of this thread; the kernels interleaved.", "",
             "## Refactor of rest-shape tangents", "",
             "| matrix | free DOF | refactor numba ms | C ms | C / numba | max rel. diff of K⁻¹ r | assemble numba µs | C µs | C / numba |",
             "|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
    try:
        pats = ga_patterns(args.patterns)
        w = sheet(9, 9)
        rat, arat = [], []
        for i, theta in enumerate(pats[:12]):
            K, r, nodes, (ta, tb) = rest_tangent(w, theta)
            a, b, d = refactor_times(K, r, nodes, args.repeat)
            rat.append(b / a)
            arat.append(tb / ta)
            lines.append(f"| GA pattern {i} (9 x 9, {int(theta.sum())} snags) | {K.shape[0]} | {a:.3f} | {b:.3f} | "
                         f"{b / a:.3f} | {d:.1e} | {ta:.0f} | {tb:.0f} | {tb / ta:.3f} |")
        from scenes import several_blocks

        for M in args.sizes:
            p = several_blocks(M)
            wm = sheet(M, M)
            K, r, nodes, (ta, tb) = rest_tangent(wm, wm.pattern_to_theta(p))
            a, b, d = refactor_times(K, r, nodes, args.repeat)
            lines.append(f"| {M} x {M} several blocks | {K.shape[0]} | {a:.2f} | {b:.2f} | {b / a:.3f} | {d:.1e} | "
                         f"{ta:.0f} | {tb:.0f} | {tb / ta:.3f} |")
        lines += ["", f"Median C / numba over the {len(rat)} GA tangents: refactor {np.median(rat):.3f}, assembly "
                  f"{np.median(arat):.3f}.", ""]

        T, dist, fdiff = whole_solves(pats, args.rounds)
        m = np.median(T, axis=1)
        lines += ["## Whole `final` solves of GA patterns (setup included), both C kernels against both numba ones", "",
                  "| round | numba mean ms | C mean ms | ratio of sums |", "|---|---:|---:|---:|"]
        lines += [f"| {r} | {1e3 * T[0, r].mean():.2f} | {1e3 * T[1, r].mean():.2f} | {T[1, r].sum() / T[0, r].sum():.3f} |"
                  for r in range(args.rounds)]
        lines += ["", f"Per-pattern medians over the rounds: numba {1e3 * m[0].mean():.2f} ms, C {1e3 * m[1].mean():.2f} ms "
                  f"(mean over {len(pats)} patterns); ratio of sums {m[1].sum() / m[0].sum():.3f}, median per-pattern ratio "
                  f"{np.median(m[1] / m[0]):.3f}. Rest shapes: largest node distance between the two {dist.max():.2g} mm "
                  f"({int((dist > 1e-3).sum())} above 1e-3 mm, {int((dist > 0.1).sum())} above 0.1 mm); factorization counts "
                  f"differ for {fdiff} of {len(pats)} patterns. Load average at the end {os.getloadavg()[0]:.2f}.", ""]
    finally:
        linsolve.BLOCK_KERNEL, kernels.ASSEMBLE_KERNEL = saved
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "c_kernels.md").write_text("\n".join(lines))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
