"""Time sparse factorizations of the free-DOF tangent stiffness on several-blocks sheets.

    python benchmarks/linsolve.py [--sizes 9 21 41 60] [--rest 9 21 41] [--repeat 7] [--replay 21]
                                  [--e2e 41] [--out benchmarks/results]

For each sheet size, the tangent stiffness K at the trivial shape (λ = 0.3) and, for the sizes in
``--rest``, at the rest shape of a "preview" solve (a curved, mid-path-like K; the solve itself is
slow at 41x41 and up, so it is opt-in per size). Per backend: the one-off analysis (ordering +
symbolic), the numeric refactor and one solve, medians (and minima) of ``--repeat`` runs in one
process, interleaved so that load changes hit all backends alike. ``--replay M`` also replays every
factorization of a "final" solve of the M x M sheet through ``solver.numerics.linsolve.Factor`` backends
(what the Newton loop really asks for: how many are positive definite, total factorization time);
``--e2e M`` times whole solves with the node-block factorization and with the size-based choice before it.

Backends: the solver's node-block LDLᵀ (``solver/_ckernels.c``, AMD on the node graph), QDLDL (AMD), CHOLMOD
supernodal LLᵀ (AMD / METIS / NESDIS orderings) and simplicial LDLᵀ
(scikit-sparse), SciPy SuperLU (from scratch), MKL PARDISO through pypardiso (mtype 2 = SPD,
-2 = symmetric indefinite), and ``Factor`` as the solver uses it. Missing packages are skipped.
Writes ``linsolve.md``.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

# one BLAS/OpenMP thread per library: the machine is shared, and CHOLMOD's OpenBLAS is the serial build
os.environ.setdefault("MKL_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

sys.path.insert(0, str(Path(__file__).resolve().parent))
import numpy as np  # noqa: E402
import scipy.sparse as sp  # noqa: E402
import scipy.sparse.linalg as spla  # noqa: E402

from report import machine  # noqa: E402
from scenes import several_blocks  # noqa: E402
from solver.numerics import linsolve  # noqa: E402
from solver.numerics.blockpattern import BlockPattern  # noqa: E402
from solver.numerics.linsolve import Factor, symmetric_full, upper_to_lower_map  # noqa: E402


def stiffness(M: int, rest: bool) -> tuple[sp.csc_matrix, np.ndarray]:
    """Upper-triangle K (n, n) CSC and residual r (n,) of the M x M several-blocks sheet (its node
    blocks in ``NODES[id(K)]`` for the block backend)."""
    import solver
    from solver.model.material import Material
    from solver.morph import SelfMorphing, prepare
    from solver.model.weave import sheet

    p = several_blocks(M)
    w = sheet(M, M)
    _, mesh, fixed, _, asm = prepare(w, w.pattern_to_theta(p), Material(), None)
    model = SelfMorphing(mesh, fixed, asm)
    x = solver.solve(p, preset="preview").nodes if rest else mesh.X0.copy()
    r, K = model.residual(x, 1.0 if rest else 0.3)
    NODES[id(K)] = BlockPattern(asm.free_of, asm.indptr, asm.indices)
    return K, r


NODES: dict = {}


def _l_stats(f) -> str:
    """nnz of CHOLMOD's L and its flop count Σ c_j² (c_j: entries of column j): load-independent."""
    c = np.diff(f.L().indptr).astype(float)
    return f"{int(c.sum())} / {np.dot(c, c) / 1e6:.0f}"


def candidates(K: sp.csc_matrix):
    """name -> (analyse(), refactor(state), solve(state, b), nnz_L(state) or None)."""
    out = {}
    n = K.shape[0]
    nodes = NODES.get(id(K))
    if nodes is not None and linsolve.have_block():
        out["block LDLt (AMD on the node graph)"] = (
            lambda: Factor(K, backend="block", nodes=nodes),
            lambda f: f.refactor(K),
            lambda f, b: f.solve(b),
            lambda f: f"{9 * int(f.nodes.Lp[-1])} / {9 * 3 * float(np.dot(np.diff(f.nodes.Lp), np.diff(f.nodes.Lp))) / 1e6:.0f}",
        )
    try:
        import qdldl

        out["qdldl (AMD)"] = (lambda: qdldl.Solver(K, upper=True), lambda s: s.update(K, upper=True), lambda s, b: s.solve(b), None)
    except ImportError:
        pass
    if linsolve.have_cholmod():
        from sksparse.cholmod import CholmodNotPositiveDefiniteError, analyze

        ip, ix, take = upper_to_lower_map(K)
        lower = sp.csc_matrix((K.data[take], ix, ip), shape=K.shape)
        for mode, order in [("supernodal", "amd"), ("supernodal", "metis"), ("supernodal", "nesdis"), ("simplicial", "nesdis")]:

            def ana(mode=mode, order=order):
                return analyze(lower, mode=mode, ordering_method=order)

            def fac(f):
                try:
                    f.cholesky_inplace(lower)
                except CholmodNotPositiveDefiniteError:
                    return False
                return True

            label = f"cholmod {'LLt' if mode == 'supernodal' else 'LDLt simplicial'} ({order})"
            out[label] = (ana, fac, lambda f, b: f(b), _l_stats)
    full = symmetric_full(K)
    out["superlu (COLAMD, from scratch)"] = (lambda: None, lambda s: spla.splu(full), lambda s, b: None, None)
    try:
        from pypardiso.pardiso_wrapper import PyPardisoSolver

        U = K.tocsr()
        U.sort_indices()
        for mtype in (2, -2):

            def ana(mtype=mtype):
                ps = PyPardisoSolver(mtype=mtype)
                ps.set_iparm(12, 0)
                ps.set_phase(11)
                ps._call_pardiso(U, np.zeros((n, 1)))
                return ps

            def fac(ps):
                ps.set_phase(22)
                ps._call_pardiso(U, np.zeros((n, 1)))

            def sol(ps, b):
                ps.set_phase(33)
                return ps._call_pardiso(U, np.asfortranarray(b[:, None]))

            out[f"pardiso mtype {mtype}"] = (ana, fac, sol, lambda ps: ps.get_iparm(18))
    except ImportError:
        pass
    for backend in ("auto", "qdldl", "cholmod"):
        if backend == "cholmod" and not linsolve.have_cholmod():
            continue
        # without node blocks: "auto" is the size-based choice
        out[f"Factor(backend={backend!r})"] = (
            lambda backend=backend: Factor(K, backend=backend),
            lambda f: f.refactor(K),
            lambda f, b: f.solve(b),
            None,
        )
    return out


def bench_matrix(K, r, repeat):
    """Rows (name, analysis ms, refactor median ms, refactor min ms, solve median ms, nnz L, note)."""
    cands = candidates(K)
    states, notes, t_ana = {}, {}, {}
    for name, (ana, fac, sol, nnzL) in cands.items():
        t0 = time.perf_counter()
        states[name] = ana()
        t_ana[name] = 1e3 * (time.perf_counter() - t0)
        ok = fac(states[name])
        notes[name] = "not positive definite" if ok is False else ""
    times = {name: [] for name in cands}
    stimes = {name: [] for name in cands}
    for _ in range(repeat):  # interleaved: a load spike hits every backend
        for name, (ana, fac, sol, nnzL) in cands.items():
            t0 = time.perf_counter()
            fac(states[name])
            times[name].append(1e3 * (time.perf_counter() - t0))
            t0 = time.perf_counter()
            x = sol(states[name], r)
            stimes[name].append(1e3 * (time.perf_counter() - t0))
            if x is not None and not notes[name]:
                res = np.linalg.norm(symmetric_full(K) @ np.ravel(x) - r) / np.linalg.norm(r)
                if res > 1e-6:
                    notes[name] = f"residual {res:.1e}"
    rows = []
    for name, (ana, fac, sol, nnzL) in cands.items():
        nz = nnzL(states[name]) if nnzL is not None and not notes[name] else None
        if name.startswith("Factor"):
            notes[name] = (notes[name] + " " + f"backend {states[name].backend}, {states[name].used}").strip()
        sol_ms = float(np.median(stimes[name])) if not name.startswith("superlu") else float("nan")
        rows.append((name, t_ana[name], float(np.median(times[name])), float(np.min(times[name])), sol_ms, nz, notes[name]))
    return rows


def replay(M: int, backends=("block", "qdldl", "cholmod")):
    """Record every factorization of a "final" solve of the M x M sheet, then replay them per backend.

    Returns (n_dof, n_factorizations, {backend: (total ms, Counter of ``Factor.used``)}).
    """
    import collections

    import solver
    import solver.morph as sm

    seen, nodes = [], []

    class Recording(Factor):
        def refactor(self, upper_csc):
            seen.append(upper_csc.copy())
            nodes[:] = [self._nodes]
            return super().refactor(upper_csc)

    orig = sm.Factor
    sm.Factor = Recording
    try:
        solver.solve(several_blocks(M), preset="final")
    finally:
        sm.Factor = orig
    out = {}
    for backend in backends:
        if backend == "cholmod" and not linsolve.have_cholmod():
            continue
        used = collections.Counter()
        t0 = time.perf_counter()
        f = None
        for K in seen:
            if f is None:
                f = Factor(K, backend=backend, nodes=nodes[0] if backend == "block" else None)
            else:
                f.refactor(K)
            used[f.used or "failed"] += 1
        out[backend] = (1e3 * (time.perf_counter() - t0), used)
    return seen[0].shape[0], len(seen), out


def end_to_end(M: int, repeat: int = 2):
    """Wall time of ``solver.solve(several_blocks(M), preset="final")`` with the block factorization and
    with the size-based choice (QDLDL / CHOLMOD), alternating. Returns {label: (times s, iterations, energy,
    nodes)}."""
    import solver
    from solver import morph

    out = {}
    saved = linsolve.have_block
    try:
        for _ in range(repeat):
            for label, on in (("block", True), ("size-based", False)):
                linsolve.have_block = saved if on else (lambda: False)
                morph.clear_prepared()
                t0 = time.perf_counter()
                rs = solver.solve(several_blocks(M), preset="final")
                dt = time.perf_counter() - t0
                prev = out.get(label, ([], None, None, None))[0]
                out[label] = (prev + [dt], rs.stats["iterations"], rs.energy, rs.nodes)
    finally:
        linsolve.have_block = saved
        morph.clear_prepared()
    return out


def install_sizes() -> dict[str, str]:
    """Disk size of the optional backends' installs, for weighing them."""
    import glob
    import sysconfig

    def size(paths):
        tot = sum(
            os.path.getsize(p)
            for q in paths
            for p in ([q] if os.path.isfile(q) else [os.path.join(d, f) for d, _, fs in os.walk(q) for f in fs])
        )
        return f"{tot / 2**20:.0f} MiB"

    site = sysconfig.get_paths()["purelib"]
    lib = os.path.join(sys.prefix, "lib")
    out = {}
    for name, pats in {
        "qdldl": [f"{site}/qdldl*"],
        "scikit-sparse (+ Debian libsuitesparse, libopenblas)": [
            f"{site}/sksparse*",
            "/usr/lib/x86_64-linux-gnu/libcholmod*",
            "/usr/lib/x86_64-linux-gnu/openblas-serial",
        ],
        "pypardiso + mkl": [f"{site}/pypardiso*", f"{lib}/libmkl*", f"{lib}/libiomp*", f"{lib}/libtbb*"],
    }.items():
        paths = [p for pat in pats for p in glob.glob(pat)]
        if paths:
            out[name] = size(paths)
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[9, 21, 41, 60])
    ap.add_argument("--rest", type=int, nargs="*", default=[9, 21, 41])
    ap.add_argument("--repeat", type=int, default=7)
    ap.add_argument("--replay", type=int, nargs="*", default=[21])
    ap.add_argument(
        "--e2e",
        type=int,
        nargs="*",
        default=[],
        help="sheet sizes to time a whole 'final' solve for, block vs size-based (slow: 41x41 ~ 10 s)",
    )
    ap.add_argument("--out", default=str(Path(__file__).resolve().parent / "results"))
    a = ap.parse_args(argv)
    lines = [
        "# Sparse factorization of the tangent stiffness",
        "",
        f"`python benchmarks/linsolve.py {' '.join(sys.argv[1:])}`".replace("  ", " "),
        "",
        f"Machine: {machine()}, "
        f"load average before: {os.getloadavg()[0]:.2f}. Median (and min) of {a.repeat} runs in one process, "
        "backends interleaved. Times in ms. *analysis*: ordering + symbolic, once per topology; "
        "*refactor*: numeric factorization with it reused; *solve*: one right-hand side. "
        "Mflop = Σ over columns of L of (column count)², independent of load.",
        "",
    ]
    for M in a.sizes:
        for rest in [False, True] if M in a.rest else [False]:
            K, r = stiffness(M, rest)
            shape = "rest shape (preview solve)" if rest else "trivial shape, λ = 0.3"
            print(f"{M}x{M} {shape}: {K.shape[0]} DOF, nnz upper {K.nnz}", flush=True)
            lines += [
                f"## {M}x{M}, {shape}: {K.shape[0]} DOF, {K.nnz} nnz (upper)",
                "",
                "| backend | analysis | refactor median | refactor min | solve | nnz L (/ Mflop) | note |",
                "|---|---:|---:|---:|---:|---:|---|",
            ]
            for name, ta, tm, tmin, ts, nz, note in bench_matrix(K, r, a.repeat):
                lines.append(f"| {name} | {ta:.1f} | {tm:.2f} | {tmin:.2f} | {ts:.2f} | {nz if nz is not None else ''} | {note} |")
                print(f"  {name:40s} ana {ta:8.1f} fac {tm:8.2f} (min {tmin:8.2f}) solve {ts:6.2f} {note}", flush=True)
            lines.append("")
    for M in a.replay:
        n, count, res = replay(M)
        lines += [
            f"## Replay of a 'final' solve, {M}x{M} ({n} DOF): {count} factorizations",
            "",
            "| backend | total ms | per factorization ms | what factored |",
            "|---|---:|---:|---|",
        ]
        for backend, (ms, used) in res.items():
            lines.append(f"| {backend} | {ms:.0f} | {ms / count:.2f} | {dict(used)} |")
            print(f"replay {M}: {backend} {ms:.0f} ms {dict(used)}", flush=True)
        lines.append("")
    for M in a.e2e:
        res = end_to_end(M)
        lines += [
            f"## Whole 'final' solve of the {M}x{M} sheet (solver.solve)",
            "",
            "| linear solver | wall s (each run) | Newton iterations | energy N·mm |",
            "|---|---|---:|---:|",
        ]
        for label, (ts, its, E, _) in res.items():
            lines.append(f"| {label} | {', '.join(f'{t:.2f}' for t in ts)} | {its} | {E:.12g} |")
            print(f"e2e {M}: {label} {ts} s, {its} iterations, energy {E}", flush=True)
        dx = float(np.max(np.abs(res["block"][3] - res["size-based"][3])))
        lines += ["", f"Largest node difference between the two rest shapes: {dx:.2g} mm.", ""]
    lines += ["## Install size of the optional backends", ""]
    lines += [f"- {k}: {v}" for k, v in install_sizes().items()]
    lines += ["", f"Load average after: {os.getloadavg()[0]:.2f}.", ""]
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "linsolve.md").write_text("\n".join(lines))
    print("wrote", out / "linsolve.md")


if __name__ == "__main__":
    main()
