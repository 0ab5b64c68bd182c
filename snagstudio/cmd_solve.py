"""``snagstudio solve PATTERN --out FILE``: the rest shape of a snag pattern."""

from __future__ import annotations

import argparse
import json
import sys

MATERIAL_FIELDS = ("E", "nu", "t", "w", "d", "C_B", "C_A")
#: help of each material option: meaning, unit, the paper's Mylar value
MATERIAL_HELP = {
    "E": "Young's modulus, MPa (Mylar 3100)",
    "nu": "Poisson's ratio, in (-1, 0.5) (Mylar 0.38)",
    "t": "ribbon thickness, mm (Mylar 7.5 mil: 0.1905)",
    "w": "ribbon width, mm (10)",
    "d": "gap between crossing ribbons, mm (0.5; cell pitch w + d)",
    "C_B": "bending stiffness calibration constant, paper eq. 1 (10)",
    "C_A": "stretching stiffness calibration constant, paper eq. 2 (0.36)",
}
#: cells above which a command refuses to run unless --max-cells lifts the limit (the app's limit)
DEFAULT_MAX_CELLS = 3600


def add_material_arguments(parser: argparse.ArgumentParser, base: str = "Mylar") -> None:
    """--E, --nu, --t, --w, --d, --C_B, --C_A; each one given replaces that field of the base material."""
    from snagstudio.errors import finite_float

    g = parser.add_argument_group(f"material (each option replaces one field of {base})")
    for name in MATERIAL_FIELDS:
        g.add_argument(f"--{name}", type=finite_float(), default=None, metavar="X", help=MATERIAL_HELP[name])


def material_from_args(args, base=None):
    """The material of a command: ``base`` (Mylar when None) with the options given on the command line.

    Raises :class:`~snagstudio.errors.UsageError` naming the option when a value is out of range.
    """
    import solver
    from snagstudio.errors import UsageError

    changes = {k: getattr(args, k) for k in MATERIAL_FIELDS if getattr(args, k, None) is not None}
    base = solver.Material() if base is None else base
    try:
        return base.replace(**changes) if changes else base
    except ValueError as exc:
        bad = next((k for k in changes if f"Material.{k} " in str(exc)), None)
        raise UsageError(f"--{bad}: {exc}" if bad else str(exc)) from None


def add_preset_argument(parser, default_text: str = "final", help_text: str = "solver preset", flag="--preset"):
    """``--preset`` with the solver's preset names as choices."""
    import solver

    parser.add_argument(
        flag, default=None, choices=list(solver.PRESETS), help=f"{help_text}: {', '.join(solver.PRESETS)} (default {default_text})"
    )


def add_max_cells_argument(parser) -> None:
    from snagstudio.errors import int_at_least

    parser.add_argument(
        "--max-cells",
        type=int_at_least(1),
        default=DEFAULT_MAX_CELLS,
        metavar="N",
        help=f"refuse weaves of more cells than this (default {DEFAULT_MAX_CELLS}, the app's limit: a larger solve takes minutes to hours)",
    )


def check_cells(n_cells: int, max_cells: int, what: str = "the weave") -> None:
    """UsageError when ``n_cells`` exceeds ``--max-cells``, saying how to lift the limit."""
    from snagstudio.errors import UsageError

    if n_cells > max_cells:
        raise UsageError(
            f"{what} has {n_cells} cells, more than --max-cells {max_cells}; a solve of that size "
            f"takes minutes or more: pass --max-cells {n_cells} to run it anyway"
        )


class SolveProgress:
    """A one-line elapsed-time display on stderr while a solve runs (a terminal only), fed by the
    solver's per-Newton-iteration ``should_stop`` poll; ``with SolveProgress(...) as p: solve(...,
    should_stop=p.poll)``."""

    def __init__(self, label: str, enabled: bool = True):
        import threading

        self.label, self.iterations, self.t0 = label, 0, None
        self.enabled = enabled and sys.stderr.isatty()
        self._stop = threading.Event()
        self._thread = None

    def poll(self) -> bool:
        self.iterations += 1
        return False

    def _show(self):
        import time

        while True:  # at once, then every second
            print(
                f"\r{self.label}: {time.perf_counter() - self.t0:.0f} s, {self.iterations} Newton iterations",
                end="",
                file=sys.stderr,
                flush=True,
            )
            if self._stop.wait(1.0):
                break

    def __enter__(self):
        import threading
        import time

        self.t0 = time.perf_counter()
        if self.enabled:
            self._thread = threading.Thread(target=self._show, daemon=True)
            self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
            print("\r\033[K", end="", file=sys.stderr, flush=True)
        return False


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "solve",
        help="solve the rest shape of a snag pattern",
        description="Solve the rest shape of a snag pattern: a sheet's text grid ('#'/'.') or "
        ".csv, a per-face text pattern of a 3D weave ('[weave cone:7]', "
        "'[face 0]', ... as written by 'snagstudio design' and 'export'), "
        "or a design .json.",
    )
    from snagstudio.errors import path_arg

    p.add_argument("pattern", type=path_arg, help="pattern file: text grid ('#' snag, '.' substrate), per-face text, .csv or design .json")
    p.add_argument(
        "--out",
        type=path_arg,
        required=True,
        metavar="FILE",
        help="output file: .npz, .ply, .obj, .stl, .vtu or .glb (replaced if it exists)",
    )
    from snagstudio.patterns3d import WEAVE_SPEC_HELP

    p.add_argument(
        "--weave", default=None, metavar="SPEC", help=f"the weave of a per-face pattern without a '[weave ...]' line: {WEAVE_SPEC_HELP}"
    )
    add_preset_argument(p, default_text="the design's, else final")
    add_max_cells_argument(p)
    p.add_argument("--quiet", action="store_true", help="no progress display")
    add_material_arguments(p, base="the design's material, else Mylar")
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
    (Weave or None, pattern, Design or None)
        ``(None, (M, N) bool, None)`` for a sheet grid (the solver makes the sheet), else
        ``(Weave, (P,) bool, Design or None)``: a design file's material and preset come with it.
    """
    from pathlib import Path

    from snagstudio import patterns3d
    from snagstudio.design_file import load_design, read_any_pattern
    from snagstudio.patterns import read_text_file

    from snagstudio.errors import InputError, UsageError

    p = Path(path)
    try:
        given = patterns3d.build_weave(weave_spec) if weave_spec is not None else None
    except InputError:  # a --weave design file that cannot be read
        raise
    except ValueError as exc:  # a bad spec is a bad option, as in `snagstudio design`
        raise UsageError(f"--weave: {exc}") from None
    if p.suffix.lower() == ".json":
        d = load_design(p, check_target=False)
        if given is not None and not patterns3d._same_weave(given, d.weave):
            raise ValueError(f"{p}: the design's weave {patterns3d.weave_spec_text(d.weave_spec)!r} is not --weave {weave_spec!r}")
        return d.weave, d.theta, d
    if p.suffix.lower() != ".csv":
        text, _ = read_text_file(p)
        if patterns3d.is_face_pattern_text(text):
            weave, theta, _ = patterns3d.parse_weave_pattern(text, given, source=str(p))
            return weave, theta, None
    grid = read_any_pattern(p)
    if given is not None:
        try:
            return given, given.pattern_to_theta(grid), None
        except ValueError as exc:  # names the shape mismatch, not the file
            raise ValueError(f"{p}: {exc} (--weave {weave_spec})") from None
    return None, grid, None


def run(args) -> int:
    import solver
    from pathlib import Path

    from snagstudio.errors import InputError, UsageError
    from snagstudio.export import SHAPE_SUFFIXES, check_not_inputs, check_output_file, write_shape

    out = Path(args.out)
    if out.suffix.lower() not in SHAPE_SUFFIXES and not out.is_dir():  # fail before the solve, not after
        raise UsageError(f"--out {args.out!r}: unknown suffix {out.suffix!r}; use one of {', '.join(SHAPE_SUFFIXES)}")
    check_output_file(out)
    weave_file = args.weave if args.weave is not None and str(args.weave).lower().endswith(".json") else None
    check_not_inputs([out], [args.pattern, weave_file], out)
    try:
        weave, pattern, design = read_solve_input(args.pattern, getattr(args, "weave", None))
    except (InputError, UsageError):
        raise
    except ValueError as exc:
        raise InputError(str(exc)) from exc
    material = material_from_args(args, base=design.material if design is not None else None)
    preset = args.preset or (design.preset if design is not None else "final")
    n_cells = weave.n_cells if weave is not None else int(pattern.size)
    check_cells(n_cells, args.max_cells)
    with SolveProgress(f"solving {n_cells} cells ({preset})", enabled=not args.quiet) as progress:
        shape = solver.solve(pattern, weave=weave, material=material, preset=preset, should_stop=progress.poll)
    write_shape(shape, out)
    st = shape.stats
    print(
        json.dumps(
            {
                "out": str(out),
                "cells": int(shape.weave.n_cells),
                "snag_cells": int(shape.theta.sum()),
                "snag_blocks": int(shape.trivial.n_blocks),
                "dof": st["n_dof"],
                "increments": st["increments"],
                "preset": preset,
                "material": material.to_dict(),
                "newton_iterations": st["iterations"],
                "relative_residual": st["relative_residual"],
                "energy_Nmm": shape.energy,
                "max_bar_strain": st.get("max_bar_strain"),
                "time_s": round(st["total_time"], 4),
                # the rest shape is a stable equilibrium; a switch means the pattern's symmetric state was left for it
                "stable": bool(st.get("stable")),
                "branch_switches": [
                    {
                        "lambda": round(float(w["lambda"]), 6),
                        "energy_before_Nmm": float(w["energy_before"]),
                        "energy_after_Nmm": float(w["energy_after"]),
                        "kind": w["kind"],
                    }
                    for w in st.get("switches", [])
                ],
            }
        )
    )
    return 0
