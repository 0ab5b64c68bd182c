"""Would a warm start from the design before an edit give the same rest shape faster?

    python benchmarks/warm_start.py [--out benchmarks/results]

For each edit: the path-followed (cold) rest shape of the edited pattern, and Newton at λ = 1 started from the
rest shape before the edit carried over to the edited mesh (every node takes the displacement of the nearest
node in the trivial shapes; a rigid motion restores the 3-2-1 support). Reports factorizations, time and the
distance between the two shapes. Writes ``warm_start.md``. The solver does not offer this (docs/solver.md):
a multistable weave settles where the start lies.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import numpy as np  # noqa: E402
from scipy.spatial import cKDTree  # noqa: E402

import solver  # noqa: E402
from solver import morph  # noqa: E402
from solver.geometry.align import aligned_distance, rigid_align  # noqa: E402
from report import write_text  # noqa: E402
from scenes import several_blocks  # noqa: E402


def warm_solve(pattern, prev: solver.RestShape):
    """Newton at λ = 1 from ``prev``'s rest shape carried over; (x, converged, factorizations)."""
    theta = prev.weave.pattern_to_theta(pattern)
    trivial, mesh, fixed, quad, asm = morph.prepare(prev.weave, theta, prev.material, None)
    model = morph.SelfMorphing(mesh, fixed, asm)
    model.mixed = True
    _, near = cKDTree(prev.mesh.X0).query(mesh.X0)
    x = mesh.X0 + (prev.nodes[near] - prev.mesh.X0[near])
    corners = trivial.quads[quad]
    R, t = rigid_align(x[corners], mesh.X0[corners])
    x = x @ R.T + t
    x.reshape(-1)[fixed] = mesh.X0.reshape(-1)[fixed]
    r_ref, _ = model.residual(mesh.X0.copy(), 1.0, stiffness=False)  # (a writable copy: no read-only kernel variant)
    x, ok, _, _ = morph.newton(model, x, 1.0, 1e-8 * float(np.linalg.norm(r_ref)), 60, [])
    return x, ok, model.n_factorizations


def edits():
    def flip(p, *cells):
        q = p.copy()
        for c in cells:
            q[c] = ~q[c]
        return q

    centre = np.zeros((9, 9), bool)
    centre[4, 4] = True
    cross = np.zeros((9, 9), bool)
    cross[4, 3:6] = cross[3:6, 4] = True
    cross[1, 1] = cross[7, 2] = True
    out = [
        ("9x9 centre cell, add (2, 2)", centre, flip(centre, (2, 2))),
        ("9x9 several blocks, add (6, 6)", several_blocks(9), flip(several_blocks(9), (6, 6))),
        ("9x9 several blocks, remove (4, 4)", several_blocks(9), flip(several_blocks(9), (4, 4))),
        ("21x21 several blocks, add (15, 5)", several_blocks(21), flip(several_blocks(21), (15, 5))),
        ("41x41 several blocks, add (30, 8)", several_blocks(41), flip(several_blocks(41), (30, 8))),
        ("9x9 cross + 2 cells, add (6, 6)", cross, flip(cross, (6, 6))),
        ("9x9 cross + 2 cells, remove (4, 4)", cross, flip(cross, (4, 4))),
    ]
    rng = np.random.default_rng(0)
    for i in range(4):
        p = rng.random((9, 9)) < 0.3
        c = tuple(int(v) for v in np.random.default_rng(100 + i).integers(0, 9, 2))
        out.append((f"random 9x9 (30 %) #{i}, flip {c}", p, flip(p, c)))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(Path(__file__).resolve().parent / "results"))
    args = ap.parse_args()
    load0 = os.getloadavg()[0]
    solver.solve(np.eye(3, dtype=bool))
    rows = []
    for name, before, after in edits():
        prev = solver.solve(before)
        t0 = time.perf_counter()
        cold = solver.solve(after)
        t_cold = time.perf_counter() - t0
        t0 = time.perf_counter()
        x, ok, n_fact = warm_solve(after, prev)
        t_warm = time.perf_counter() - t0
        dist = float(aligned_distance(x, cold.nodes).max()) if ok else float("nan")
        rows.append((name, cold.stats["factorizations"], 1e3 * t_cold, ok, n_fact, 1e3 * t_warm, dist))
        print(rows[-1], flush=True)
    same = sum(1 for r in rows if r[3] and r[6] < 1e-4)
    lines = [
        "# Warm start from the design before an edit (not offered by the solver)",
        "",
        f"`python benchmarks/warm_start.py`, {time.strftime('%Y-%m-%d')}, load average {load0:.1f} → "
        f"{os.getloadavg()[0]:.1f}. Cold: `solver.solve` (path from the trivial shape, preset `final`). Warm: "
        "Newton at λ = 1 from the carried-over rest shape. Same shape: max node distance after rigid "
        f"alignment below 1e-4 mm. **{same} of {len(rows)} edits** ended on the path-followed rest shape.",
        "",
        "| edit | cold factorizations | cold ms | warm converged | warm factorizations | warm ms | distance mm |",
        "|---|---:|---:|---|---:|---:|---:|",
    ]
    lines += [f"| {r[0]} | {r[1]} | {r[2]:.0f} | {r[3]} | {r[4]} | {r[5]:.0f} | {r[6]:.2g} |" for r in rows]
    print(write_text(Path(args.out) / "warm_start.md", "\n".join(lines) + "\n"), end="")


if __name__ == "__main__":
    main()
