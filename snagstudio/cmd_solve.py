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
                              description="Solve the rest shape of a snag pattern: a sheet's text grid ('#'/'.') or "
                                          ".csv, a per-face text pattern of a 3D weave ('[weave cone:7]', "
                                          "'[face 0]', ... as written by 'snagstudio design' and 'export'), "
                                          "or a design .json.")
    p.add_argument("pattern", help="pattern file: text grid ('#' snag, '.' substrate), per-face text, .csv or design .json")
    p.add_argument("--out", required=True, help="output file: .npz, .ply, .obj, .stl, .vtu or .glb")
    from snagstudio.patterns3d import WEAVE_SPEC_HELP

    p.add_argument("--weave", default=None, metavar="SPEC",
                   help=f"the weave of a per-face pattern without a '[weave ...]' line: {WEAVE_SPEC_HELP}")
    p.add_argument("--preset", default="final", help="solver preset: final (default), preview, reference")
    add_material_arguments(p)
    p.set_defaults(func=run)


def read_solve_input(path, weave_spec=None):
    """The weave and pattern a ``snagstudio solve`` input file holds.

    Parameters
    ----------
    path : path
        A sheet's text grid or ``.csv``, a per-face text pattern (``snagstudio/patterns3d.py``;
        its weave from its ``[weave SPEC]`` line or ``weave_spec``), or a design ``.json``.
    weave_spec : str, optional
        ``--weave``: the weave of a per-face pattern that does not name it (see
        :func:`snagstudio.patterns3d.parse_weave_spec`); must agree with the file when both name one.

    Returns
    -------
    (Weave or None, pattern)
        ``(None, (M, N) bool)`` for a sheet grid (the solver makes the sheet), else
        ``(Weave, (P,) bool)``.
    """
    from pathlib import Path

    from snagstudio import patterns3d
    from snagstudio.design_file import load_design, read_any_pattern
    from snagstudio.patterns import read_text_file

    p = Path(path)
    given = patterns3d.build_weave_spec(weave_spec)[0] if weave_spec is not None else None
    if p.suffix.lower() == ".json":
        d = load_design(p, check_target=False)
        if given is not None and not patterns3d._same_weave(given, d.weave):
            raise ValueError(f"{p}: the design's weave {patterns3d.weave_spec_text(d.weave_spec)!r} is not --weave {weave_spec!r}")
        return d.weave, d.theta
    if p.suffix.lower() != ".csv":
        text, _ = read_text_file(p)
        if patterns3d.is_face_pattern_text(text):
            weave, theta, _ = patterns3d.parse_weave_pattern(text, given, source=str(p))
            return weave, theta
    grid = read_any_pattern(p)
    if given is not None:
        return given, given.pattern_to_theta(grid)  # names the shape mismatch
    return None, grid


def run(args) -> int:
    import solver
    from snagstudio.export import SHAPE_SUFFIXES, write_shape
    from pathlib import Path

    out = Path(args.out)
    if out.suffix.lower() not in SHAPE_SUFFIXES:  # fail before the solve, not after
        raise ValueError(f"cannot write {out}: unknown suffix {out.suffix!r}; use one of {', '.join(SHAPE_SUFFIXES)}")
    weave, pattern = read_solve_input(args.pattern, getattr(args, "weave", None))
    material = material_from_args(args)
    try:
        shape = solver.solve(pattern, weave=weave, material=material, preset=args.preset)
    except solver.SolverError as exc:
        print(f"snagstudio solve: {exc}", file=sys.stderr)
        return 3
    write_shape(shape, out)
    st = shape.stats
    print(json.dumps({
        "out": str(out), "cells": int(shape.weave.n_cells), "snag_cells": int(shape.theta.sum()),
        "snag_blocks": int(shape.trivial.n_blocks), "dof": st["n_dof"], "increments": st["increments"],
        "newton_iterations": st["iterations"], "relative_residual": st["relative_residual"],
        "energy_Nmm": shape.energy, "max_bar_strain": st.get("max_bar_strain"), "time_s": round(st["total_time"], 4),
    }))
    return 0
