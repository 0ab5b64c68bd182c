"""Algebraic multigrid against the block LDLᵀ on the solver's tangents (why the solver stays direct).

    pip install pyamg          # not a dependency of Snag Studio: only this experiment needs it
    python benchmarks/amg.py [--sizes 21 41] [--maxiter 300]

Issues #2 and #3 ask for run time that grows about linearly with the number of cells. A direct sparse
factorization of a 2D mesh cannot do that (every elimination order of a k x k grid costs Ω(k³) = Ω(n^1.5)
operations: George 1973; Hoffman, Martin & Rose 1973); an iterative solver with an O(n) preconditioner could, if it
converged in a bounded number of iterations on these tangents. This script takes the tangent stiffness of
several-blocks sheets at two points of a solve (the trivial shape at λ = 0, where Π is convex and K is the
linear stiffness with the 3-2-1 support; the `preview` rest shape at λ = 1) and solves K x = b (b random) with
conjugate gradients preconditioned by pyamg's smoothed aggregation, once with its defaults and once with the
six rigid-body modes as near-null space, to a relative residual of 1e-10 (Newton needs its steps to about the
accuracy of the 1e-8 relative residual it converges to). It writes ``results/amg.md``: iterations to 1e-6,
1e-8 and 1e-10 (or the residual reached), AMG setup and solve time, and the block LDLᵀ's refactor + solve
time on the same matrix. (CG's recursive residual drifts from the true one at these condition numbers: see
``final_rel_residual``.)
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

import solver  # noqa: E402
from solver.numerics import linsolve  # noqa: E402
from solver import morph  # noqa: E402
from solver.model.material import Material  # noqa: E402
from solver.model.weave import sheet  # noqa: E402
from report import write_markdown  # noqa: E402
from scenes import several_blocks  # noqa: E402


def rigid_modes(x: np.ndarray, free: np.ndarray) -> np.ndarray:
    """(n_free, 6) float: translations and infinitesimal rotations of the nodes ``x`` on the free DOFs."""
    node, comp = free // 3, free % 3
    B = np.zeros((len(free), 6))
    for c in range(3):
        B[comp == c, c] = 1.0
    for k in range(3):
        e = np.zeros(3)
        e[k] = 1.0
        B[:, 3 + k] = np.cross(e, x[node])[np.arange(len(free)), comp]
    return B


def first_below(res: list, b_norm: float, tol: float) -> str:
    rel = np.asarray(res) / b_norm
    hit = np.flatnonzero(rel <= tol)
    return str(int(hit[0])) if len(hit) else f"> {len(res) - 1} ({rel.min():.1e})"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[21, 41])
    ap.add_argument("--maxiter", type=int, default=300)
    ap.add_argument("--out", default=str(HERE / "results"))
    args = ap.parse_args()
    try:
        import pyamg
    except ImportError:
        sys.exit("this experiment needs pyamg: pip install pyamg")

    rows = []
    rng = np.random.default_rng(0)
    for M in args.sizes:
        pattern = several_blocks(M)
        weave = sheet(M, M)
        theta = weave.pattern_to_theta(pattern)
        _, mesh, fixed, _, asm, blocks = morph.prepare_all(weave, theta, Material(), None)
        model = morph.SelfMorphing(mesh, fixed, asm, nodes=blocks)
        rest = solver.solve(pattern, preset="preview")
        for where, x, lam in (("trivial shape, λ = 0", mesh.X0.copy(), 0.0), ("rest shape, λ = 1", np.ascontiguousarray(rest.nodes), 1.0)):
            _, K = model.residual(x, lam)
            A = linsolve.symmetric_full(K).tocsr()
            b = rng.normal(size=A.shape[0])
            b_norm = float(np.linalg.norm(b))
            model.apply_inverse(K, b)  # analysis and first factorization, not timed
            ts = []
            for _ in range(5):
                t0 = time.perf_counter()
                model.apply_inverse(K, b)
                ts.append(time.perf_counter() - t0)
            t_direct = float(np.median(ts))
            for variant, kw in (("defaults", {}), ("rigid-body near-null space", {"B": rigid_modes(x, asm.free)})):
                t0 = time.perf_counter()
                ml = pyamg.smoothed_aggregation_solver(A, **kw)
                t_setup = time.perf_counter() - t0
                res: list = []
                t0 = time.perf_counter()
                xs = ml.solve(b, tol=1e-10, maxiter=args.maxiter, accel="cg", residuals=res)
                t_solve = time.perf_counter() - t0
                rel = float(np.linalg.norm(A @ xs - b) / b_norm)
                row = {
                    "sheet": f"{M} x {M}",
                    "dof": A.shape[0],
                    "tangent": where,
                    "amg": variant,
                    "levels": len(ml.levels),
                    "its_1e-6": first_below(res, b_norm, 1e-6),
                    "its_1e-8": first_below(res, b_norm, 1e-8),
                    "its_1e-10": first_below(res, b_norm, 1e-10),
                    "final_rel_residual": f"{rel:.1e}",
                    "amg_setup_ms": round(t_setup * 1e3, 1),
                    "amg_solve_ms": round(t_solve * 1e3, 1),
                    "block_ldlt_ms": round(t_direct * 1e3, 2),
                }
                rows.append(row)
                print(row, flush=True)

    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    header = (
        "# Smoothed-aggregation AMG + CG against the block LDLᵀ on the solver's tangents\n\n"
        f"`python benchmarks/amg.py --sizes {' '.join(map(str, args.sizes))} --maxiter {args.maxiter}`, "
        f"{time.strftime('%Y-%m-%d')}, pyamg {pyamg.__version__}, load average {load:.1f}. "
        "its_*: CG iterations until pyamg's residual history (CG's recursively updated residual) first falls "
        "below that fraction of ‖b‖ (or the best it reached in `--maxiter`); final_rel_residual: ‖A x − b‖ / ‖b‖ "
        "recomputed at the end; block_ldlt_ms: refactor + solve of the same matrix, median of 5."
    )
    out = Path(args.out)
    write_markdown(out / "amg.md", header, list(rows[0]), rows)
    print(f"wrote {out / 'amg.md'}")


if __name__ == "__main__":
    main()
