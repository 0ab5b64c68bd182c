"""``snagstudio solve PATTERN --out FILE``: the rest shape of a snag pattern."""

from __future__ import annotations

import argparse
import json
import sys

MATERIAL_FIELDS = ("E", "nu", "t", "w", "d", "C_B", "C_A")


def add_material_arguments(parser: argparse.ArgumentParser) -> None:
    """--E, --nu, --t, --w, --d, --C_B, --C_A (Mylar defaults)."""
    g = parser.add_argument_group("material (Mylar defaults)")
    for name in MATERIAL_FIELDS:
        g.add_argument(f"--{name}", type=float, default=None, metavar="X")


def material_from_args(args):
    import solver

    changes = {k: getattr(args, k) for k in MATERIAL_FIELDS if getattr(args, k, None) is not None}
    return solver.Material(**changes)


def register(subparsers) -> None:
    p = subparsers.add_parser("solve", help="solve the rest shape of a snag pattern",
                              description="Solve the rest shape of a snag pattern (text grid '#'/'.', CSV, or design JSON).")
    p.add_argument("pattern", help="pattern file: text grid ('#' snag, '.' substrate), .csv or design .json")
    p.add_argument("--out", required=True, help="output file: .npz, .ply, .obj, .stl, .vtu or .glb")
    p.add_argument("--preset", default="final", help="solver preset: final (default), preview, reference")
    add_material_arguments(p)
    p.set_defaults(func=run)


def run(args) -> int:
    import solver
    from snagstudio.design_file import read_any_pattern
    from snagstudio.export import SHAPE_SUFFIXES, write_shape
    from pathlib import Path

    out = Path(args.out)
    if out.suffix.lower() not in SHAPE_SUFFIXES:  # fail before the solve, not after
        raise ValueError(f"cannot write {out}: unknown suffix {out.suffix!r}; use one of {', '.join(SHAPE_SUFFIXES)}")
    pattern = read_any_pattern(args.pattern)
    material = material_from_args(args)
    try:
        shape = solver.solve(pattern, material=material, preset=args.preset)
    except solver.SolverError as exc:
        print(f"snagstudio solve: {exc}", file=sys.stderr)
        return 3
    write_shape(shape, out)
    st = shape.stats
    print(json.dumps({
        "out": str(out), "cells": int(shape.weave.n_cells), "snag_cells": int(shape.theta.sum()),
        "snag_blocks": int(shape.trivial.n_blocks), "dof": st["n_dof"], "increments": st["increments"],
        "newton_iterations": st["iterations"], "relative_residual": st["relative_residual"],
        "energy_Nmm": shape.energy, "time_s": round(st["total_time"], 4),
    }))
    return 0
