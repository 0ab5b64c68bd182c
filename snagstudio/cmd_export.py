"""cmd_export.py
-----------------
``snagstudio export DESIGN --out DIR``: everything needed to make a design and to check it elsewhere.

DESIGN is a JSON design file (``docs/design-file.md``) or a bare sheet pattern (``.txt`` grid of
``#``/``.`` or ``.csv`` of 0/1, Mylar defaults). DIR receives:

* ``fabrication.pdf`` (all pages) and ``fabrication.svg``, ``fabrication-2.svg``, ...;
* ``cut-list.csv`` (ribbon, N_c, lengths in mm) and ``blocks.csv`` (block, ribbon, take-up);
* ``design.json``, ``pattern.txt`` (sheets: the ``#``/``.`` grid; 3D weaves: the per-face form of
  ``snagstudio/patterns3d.py``) and (sheets) ``pattern.csv``;
* unless ``--no-solve``, for each requested shape format: ``rest-shape.<fmt>``, ``smoothed.<fmt>``
  (substrate only: snag tops and walls removed) and ``smoothed-filled.<fmt>`` (snag holes filled,
  for display), each with per-node ``node_kind`` and ``displacement``;
* when the design names a target: a per-node ``deviation`` field (mm, after rigid registration of the
  smoothed surface onto the target) in all of those files, and ``deviation.csv`` (one row per
  smoothed-surface node, registered position and deviation).
"""

from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path

from snagstudio.export import SHAPE_SUFFIXES

DEFAULT_SHAPE_FORMATS = "vtu,ply,obj,stl,glb,npz"


def register(subparsers) -> None:
    from snagstudio.cmd_solve import add_material_arguments, add_max_cells_argument, add_preset_argument
    from snagstudio.errors import finite_float, path_arg

    p = subparsers.add_parser(
        "export",
        help="write the fabrication sheet (SVG, PDF), cut list, pattern files and rest shape",
        description=__doc__.split("\n", 3)[-1].replace("``", ""),  # the module docstring, as plain text
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("design", type=path_arg, metavar="DESIGN", help="design file (.json) or sheet pattern (.txt grid or .csv)")
    p.add_argument(
        "--out",
        type=path_arg,
        required=True,
        metavar="DIR",
        help="output folder (created if missing; an earlier export's files in it are replaced); not the design's own folder",
    )
    p.add_argument(
        "--overwrite",
        action="store_true",
        help="replace or remove files in DIR with the export's names (design.json, deviation.csv, ...) that no earlier "
        "export wrote there (without it they are refused, exit 4)",
    )
    p.add_argument(
        "--end-allowance",
        type=finite_float(0.0),
        default=None,
        metavar="MM",
        help="extra ribbon length at each end, mm (default: the design's, 20 mm)",
    )
    add_preset_argument(p, default_text="the design's, else final")
    add_max_cells_argument(p)
    p.add_argument(
        "--shape-formats",
        default=DEFAULT_SHAPE_FORMATS,
        metavar="FMT,FMT,..",
        help=f"comma-separated rest shape formats (default {DEFAULT_SHAPE_FORMATS}); empty for none",
    )
    p.add_argument("--no-solve", action="store_true", help="skip the solve: no rest shape picture or files")
    add_material_arguments(p, base="the design's material, else Mylar")
    p.set_defaults(func=run)


def _parse_formats(text: str) -> list[str]:
    fmts = [f.strip().lower().lstrip(".") for f in text.split(",") if f.strip()]
    bad = [f for f in fmts if f".{f}" not in SHAPE_SUFFIXES]
    if bad:
        raise ValueError(f"unknown shape format(s) {bad}; choose from {[s[1:] for s in SHAPE_SUFFIXES]}")
    return fmts


def _load_design_target(design):
    """The design's target as a :class:`solver.geometry.target.Target`, or None when it names none."""
    if design.target is None:
        return None
    from snagstudio.targets import load_target

    try:
        return load_target(design.target.path, scale=design.target.scale)
    except FileNotFoundError as exc:
        raise ValueError(f"design {design.name!r}: {exc}") from None


def export_design(
    design, out_dir, shape=None, shape_formats=(), solve: bool = True, log=print, target=None, inputs=(), overwrite: bool = False
) -> list[Path]:
    """Write all export files of ``design`` to ``out_dir`` (see the module docstring).

    Parameters
    ----------
    design : snagstudio.design_file.Design
    out_dir : path
        Created if missing.
    shape : RestShape, optional
        Use this rest shape instead of solving.
    shape_formats : sequence of str
        Suffixes without dot, e.g. ``("vtu", "glb")``.
    solve : bool
        Solve the design when ``shape`` is not given.
    log : callable
        Progress messages.
    target : solver.geometry.target.Target, optional
        Target to measure the deviation to; by default the design's target file (if it names one),
        loaded before anything is written.
    inputs : sequence of path
        Files the design was read from; an export that would replace or remove one of them (an export
        into the design file's own folder) is refused. The design's target file is always among them.
    overwrite : bool
        Replace (or remove) files in ``out_dir`` with export names that no earlier export wrote there
        (not listed in its ``.snagstudio-files.json``); without it such a file is an OutputError.

    Returns
    -------
    list of Path
        Every file written.

    Raises
    ------
    OutputError
        ``out_dir`` cannot be written, the export would replace or remove one of ``inputs``, or (unless
        ``overwrite``) a file with an export name that no earlier export wrote; this is checked before
        the solve and nothing is written.
    """
    from snagstudio.export import StagedFolder, check_not_inputs, check_output_folder

    out = Path(out_dir)
    check_output_folder(out)
    if out.is_dir():
        # every export-named file in the folder is either replaced or removed as stale
        targets = [design.target.path] if design.target is not None else []
        check_not_inputs([p for p in out.iterdir() if STALE.fullmatch(p.name)], [*inputs, *targets], out)
    if target is None and shape_formats and (shape is not None or solve):
        target = _load_design_target(design)  # a missing or broken target file fails before any writing
    # made before the solve: a folder that takes no files, or holds the user's files, fails first
    with StagedFolder(out, names=STALE, command="export", remove_unwritten=True, overwrite=overwrite, log=log) as staged:
        if shape is None and solve:
            import solver

            log(f"solving {design.name} (preset {design.preset}) ...")
            try:
                shape = solver.solve(design.theta, weave=design.weave, material=design.material, preset=design.preset)
            except solver.SolverError as exc:
                raise solver.SolverError(
                    f"{design.name}: no rest shape ({exc}); nothing written (--no-solve writes the fabrication files without it)",
                    getattr(exc, "diagnostics", {}),
                ) from None
        written = _write_all(design, staged.dir, shape, shape_formats, target, log)
    return [out / p.name for p in written]


STALE = re.compile(
    r"(fabrication(-\d+)?\.(svg|pdf)|cut-list\.csv|blocks\.csv|design\.json|pattern\.(txt|csv)|"
    r"(rest-shape|smoothed|smoothed-filled)\.[a-z0-9]+|deviation\.csv)"
)
"""Names of the files an export writes: one of these left in the folder by an earlier export that this
one does not write (another design's deviation.csv, rest-shape.glb, fabrication-3.svg) is removed, so
the folder never mixes two designs; one that no earlier export wrote (the folder's manifest does not
list it) is the user's and refused unless ``--overwrite``."""


def _write_all(design, out: Path, shape, shape_formats, target, log) -> list[Path]:
    """Every export file of ``design`` in ``out`` (an empty folder)."""
    import numpy as np

    from snagstudio.design_file import format_pattern_csv, save_design
    from snagstudio.fabrication import block_pulls, cut_list, write_fabrication
    from snagstudio.patterns import format_pattern_text, write_atomic

    written: list[Path] = []
    written += write_fabrication(design, out, shape=shape)

    cuts = cut_list(design.weave, design.theta, design.material, design.end_allowance)
    rows = ["ribbon,family,index,n_cells,base_mm,take_up_mm,allowance_mm,cut_length_mm,closed"]
    rows += [
        f"{cuts.label[r]},{cuts.family[r]},{cuts.index[r]},{cuts.n_cells[r]},{cuts.base[r]:.3f},"
        f"{cuts.take_up[r]:.3f},{cuts.allowance[r]:.3f},{cuts.length[r]:.3f},{int(cuts.closed[r])}"
        for r in range(len(cuts.label))
    ]
    write_atomic(out / "cut-list.csv", "\n".join(rows) + "\n")
    pulls = block_pulls(design.weave, design.theta, design.material)
    rows = ["block,cells,circumferential_mm,ribbon,take_up_mm"]
    for k in range(len(pulls.block)):
        b = pulls.block[k]
        rows.append(f"{b + 1},{pulls.n_cells[b]},{pulls.circumferential[b]:.3f},{cuts.label[pulls.ribbon[k]]},{pulls.take_up[k]:.3f}")
    write_atomic(out / "blocks.csv", "\n".join(rows) + "\n")
    written += [out / "cut-list.csv", out / "blocks.csv"]

    written.append(save_design(design, out / "design.json"))
    pattern = design.pattern
    if np.ndim(pattern) == 2:
        write_atomic(out / "pattern.txt", format_pattern_text(pattern, comment=f"{design.name}: # snag, . substrate"))
        write_atomic(out / "pattern.csv", format_pattern_csv(pattern))
        written += [out / "pattern.txt", out / "pattern.csv"]
    else:
        from snagstudio.patterns3d import format_face_pattern

        # the [weave ...] header lets `snagstudio solve pattern.txt` rebuild the weave without --weave
        write_atomic(
            out / "pattern.txt",
            format_face_pattern(
                design.weave, design.theta, comment=f"{design.name} ({design.weave.name}): # snag, . substrate", spec=design.weave_spec
            ),
        )
        written.append(out / "pattern.txt")

    if shape is not None and shape_formats:
        written += _write_shapes(shape, out, shape_formats, target, log)
    return written


def _write_shapes(shape, out: Path, shape_formats, target, log) -> list[Path]:
    """Rest shape, smoothed and hole-filled surfaces in every format, with the deviation fields."""
    from snagstudio.export import smoothed_export, write_mesh, write_shape
    from snagstudio.patterns import write_atomic

    dev = None
    rest_fields = {}
    if target is not None:
        from solver.measure.deviation import shape_deviation
        from solver.geometry.registration import apply_transform

        dev = shape_deviation(shape, target)
        log(f"deviation to {target.name}: rms {dev.rms:.3f} mm, max {dev.hausdorff:.3f} mm over {len(dev.distance)} substrate nodes")
        # every rest-shape node (tops and walls too) measured in the pose found for the substrate
        rest_fields["deviation"] = target.distance(apply_transform(shape.nodes, dev.rotation, dev.translation))
    surfaces = {
        name: smoothed_export(shape, filled=filled, target=target, deviation=dev)[:3]
        for name, filled in (("smoothed", False), ("smoothed-filled", True))
    }
    written = []
    for fmt in shape_formats:
        written.append(write_shape(shape, out / f"rest-shape.{fmt}", fields=rest_fields))
        for name, (surf, point_data, cell_data) in surfaces.items():
            written.append(write_mesh(surf.nodes, surf.triangles, out / f"{name}.{fmt}", point_data=point_data, cell_data=cell_data))
    if dev is not None:
        rows = ["node,rest_node,x_mm,y_mm,z_mm,deviation_mm"]
        rest_node = surfaces["smoothed"][1]["rest_node"]
        rows += [f"{q},{rest_node[q]},{p[0]:.6f},{p[1]:.6f},{p[2]:.6f},{d:.6f}" for q, (p, d) in enumerate(zip(dev.points, dev.distance))]
        write_atomic(out / "deviation.csv", "\n".join(rows) + "\n")
        written.append(out / "deviation.csv")
    return written


def run(args) -> int:
    from dataclasses import replace

    from snagstudio.cmd_solve import check_cells, material_from_args
    from snagstudio.design_file import load_design_or_pattern
    from snagstudio.errors import InputError, UsageError

    try:
        formats = _parse_formats(args.shape_formats)
    except ValueError as exc:
        raise UsageError(f"--shape-formats: {exc}") from None
    try:
        design = load_design_or_pattern(args.design, check_target=False)
    except FileNotFoundError as exc:
        raise InputError(str(exc)) from None
    check_cells(design.weave.n_cells, args.max_cells, what=f"{args.design}")
    design = replace(design, material=material_from_args(args, base=design.material))  # --E, --t, ... as in solve
    if args.end_allowance is not None or args.preset is not None:
        from snagstudio.design_file import parse_design, design_to_dict

        data = design_to_dict(design)
        if args.end_allowance is not None:
            data["fabrication"]["end_allowance"] = args.end_allowance
        if args.preset is not None:
            data["solver"]["preset"] = args.preset
        # re-validate through the schema so CLI overrides get the same checks as the file
        design = replace(parse_design(data, source="command line", check_target=False), target=design.target)
    files = export_design(
        design,
        args.out,
        shape_formats=formats,
        solve=not args.no_solve,
        log=lambda m: print(m, file=sys.stderr),
        inputs=[args.design],
        overwrite=args.overwrite,
    )
    for f in files:
        print(f)
    return 0
