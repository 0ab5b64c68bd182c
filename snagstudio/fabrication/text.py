"""The words of the fabrication sheet: page 1's caption and parameter lines, the rest shape's numbers, the
cut-list page and the weaving order, as lists of lines (:mod:`snagstudio.fabrication.drawing` puts them on
pages). Ribbon and block numbers are 1-based, as printed."""

from __future__ import annotations

import textwrap

import numpy as np

from snagstudio.fabrication.lengths import BlockPulls, CutList


def sheet_caption(M: int, N: int) -> str:
    """Page 1's key to the grid of an M x N sheet: the axes and what the edge labels name.

    The labels are the ribbons (``ribbon_labels``): ``X j``, written at the left edge, runs along x at
    cell row ``j - 1`` from the bottom; ``Y i``, written below the grid, runs along y at cell column
    ``i - 1`` from the left.
    """
    return (
        "x to the right, y up; dark cells are snags, red lines outline the numbered snag blocks.\n"
        f"The labels name the ribbons: X1..X{N} (left edge) run along x, one per cell row, X1 at the bottom;\n"
        f"Y1..Y{M} (below the grid) run along y, one per cell column, Y1 at the left."
    )


def parameter_lines(design, cuts: CutList, pulls: BlockPulls, n_blocks: int) -> list[str]:
    """Page 1's "Material and sheet" lines: weave, snag counts, material, end allowance, the total length
    of ribbon to cut (cut list plus circumferential ribbons) and the solver preset."""
    weave, theta, mat = design.weave, design.theta, design.material
    a = float(mat.a)
    n_snag = int(theta.sum())
    spec = design.weave_spec
    weave_txt = (
        f"sheet {spec['M']} x {spec['N']} cells"
        if spec.get("kind") == "sheet"
        else spec.get("kind", "weave") + " " + ", ".join(f"{k} = {v}" for k, v in spec.items() if k != "kind")
    )
    return [
        f"weave: {weave_txt} ({weave.n_cells} cells, {len(cuts.label)} ribbons)",
        f"snags: {count(n_snag, 'cell')} in {count(n_blocks, 'block')}",
        f"ribbon width w = {mat.w:g} mm, gap d = {mat.d:g} mm",
        f"cell pitch a = w + d = {a:g} mm",
        f"ribbon thickness t = {mat.t:g} mm, E = {mat.E:g} MPa, nu = {mat.nu:g}",
        f"end allowance {design.end_allowance:g} mm per ribbon end",
        f"total ribbon to cut {cuts.length.sum() + pulls.circumferential.sum():.0f} mm: "
        f"{cuts.length.sum():.0f} mm of {count(len(cuts.label), 'ribbon')} (cut list)",
        f"    + {pulls.circumferential.sum():.0f} mm of {count(pulls.n_blocks, 'circumferential ribbon')} "
        f"(+ {2 * design.end_allowance:g} mm ends each)",
        f"solver preset: {design.preset}",
    ]


def shape_numbers(shape) -> list[str]:
    if shape is None:
        return ["rest shape not computed"]
    nodes = np.asarray(shape.nodes)
    kind = np.asarray(getattr(shape, "node_kind", np.zeros(len(nodes))))
    ext = nodes.max(axis=0) - nodes.min(axis=0)
    sub = nodes[kind == 0]
    lines = [f"bounding box {ext[0]:.1f} x {ext[1]:.1f} x {ext[2]:.1f} mm"]
    if len(sub):
        lines.append(f"substrate height range {np.ptp(sub[:, 2]):.2f} mm")
    energy = getattr(shape, "energy", None)
    if energy is not None:
        lines.append(f"stored energy {float(energy):.4g} N mm")
    lines.extend(_multistable_lines(shape))
    return lines


def _multistable_lines(shape) -> list[str]:
    """A line for a design whose solve switched branch: the woven piece can rest in more than one shape
    (``shape.alternatives``), and the symmetric state the path left is what a solver without the stability check
    reports; friction may hold the piece near it when its margin is small."""
    stats = getattr(shape, "stats", None) or {}
    if not stats.get("switches"):
        return []
    alts = shape.alternatives
    n_stable = sum(a.mirror_images for a in alts if a.stable)
    left = [a.margin for a in alts if a.name == "left equilibrium"]
    text = f"multistable: {n_stable} stable shapes (mirror images counted), the one drawn is the solver's choice"
    if left:
        text += f"; the symmetric state is unstable by {min(left):.3g} N mm"
    return [text]


def cut_list_lines(cuts: CutList, pulls: BlockPulls, end_allowance: float) -> list[str]:
    """The cut-list page: one line per ribbon (N_c, a N_c, take-up, ends, cut length), the total, then for
    every snag block the ribbons to pull out, by how much, and its circumferential ribbon."""
    n_blocks = pulls.n_blocks
    lines = [f"{'ribbon':>7} {'N_c':>4} {'a*N_c':>8} {'take-up':>8} {'ends':>6} {'cut length':>11}", "-" * 50]
    for r in range(len(cuts.label)):
        lines.append(
            f"{cuts.label[r]:>7} {cuts.n_cells[r]:>4d} {cuts.base[r]:>8.1f} {cuts.take_up[r]:>8.1f} "
            f"{cuts.allowance[r]:>6.1f} {cuts.length[r]:>9.1f} mm" + ("  (closed loop)" if cuts.closed[r] else "")
        )
    lines += [
        "",
        f"total {cuts.length.sum():.1f} mm over {count(len(cuts.label), 'ribbon')}"
        + (
            f"; with the {pulls.circumferential.sum():.1f} mm of the circumferential ribbons below, "
            f"{cuts.length.sum() + pulls.circumferential.sum():.1f} mm (page 1)"
            if pulls.n_blocks
            else ""
        ),
        "",
    ]
    lines += [
        "Snag blocks: pull each listed ribbon out of the sheet by the amount shown, then weave",
        "the circumferential ribbon around the pulled-out part.",
        "",
    ]
    for b in range(n_blocks):
        sel = pulls.block == b
        items = ", ".join(f"{cuts.label[r]} by {t:.1f} mm" for r, t in zip(pulls.ribbon[sel], pulls.take_up[sel]))
        lines.append(
            f"block {b + 1} ({count(int(pulls.n_cells[b]), 'cell')}): circumferential ribbon "
            f"{pulls.circumferential[b]:.1f} mm (+ {2 * end_allowance:g} mm ends)"
        )
        lines += wrap(f"    pull: {items}", 88)
    if n_blocks == 0:
        lines.append("(no snags: a plain weave)")
    return lines


def weaving_steps(design, cuts: CutList, pulls: BlockPulls) -> list[str]:
    a = float(design.material.a)
    steps = []
    n = 1

    def step(text):
        nonlocal n
        steps.extend(wrap(f"{n}. {text}", 96))
        steps.append("")
        n += 1

    step(
        f"Cut the ribbons of the cut list ({len(cuts.label)} ribbons, {design.material.w:g} mm wide) and mark "
        "each with its label at one end."
    )
    if pulls.n_blocks:
        step("Cut one circumferential ribbon per snag block to the length given on the cut-list page.")
    if design.weave.grid_shape is not None:
        M, N = design.weave.grid_shape
        step(
            f"Lay ribbons X1..X{N} side by side along x, {design.material.d:g} mm apart (pitch {a:g} mm), X1 at "
            "the bottom, ends overhanging equally."
        )
        step(
            f"Weave Y1..Y{M} across them along y, over-under, alternating the start for each ribbon, so that "
            "every crossing is one cell of the printed grid. Reference cell: at X1 x Y1 (lower left) Y1 goes over "
            "X1; the rest follows from the alternation (the model's shape is the same for the other choice, "
            "only keep it consistent)."
        )
        n_open = int((~np.asarray(cuts.closed, bool)).sum())
        step(
            f"Pin every ribbon at the sheet border with split pins: one through each ribbon end where it leaves "
            f"the sheet, {2 * n_open} pins for {count(n_open, 'ribbon')}."
        )
    else:
        n_open = int((~np.asarray(cuts.closed, bool)).sum())
        n_closed = len(cuts.label) - n_open
        step(
            "Weave the plain weave face by face as printed, over-under, every crossing one cell of the grid. "
            "Faces join at folds: edges of faces that carry the same ribbon label on page 1 are one ribbon, "
            "which runs on from one face into the next across the fold."
        )
        step(
            "Pin the weave: "
            + (
                f"{2 * n_open} split pins, one through each end of the {count(n_open, 'open ribbon')} where it leaves the weave"
                if n_open
                else "no open ribbon ends"
            )
            + (
                f"; the {count(n_closed, 'closed loop')} (cut list) need no pins: overlap each loop's ends by one cell and fasten them"
                if n_closed
                else ""
            )
            + "."
        )
    for b in range(pulls.n_blocks):
        sel = pulls.block == b
        names = ", ".join(cuts.label[r] for r in pulls.ribbon[sel])
        k = int(sel.sum())
        step(
            f"Block {b + 1}: unpin {names}; pull them out of the sheet, perpendicular to it toward +z (the face "
            "looking at you when the sheet lies on the printed grid, x to the right, y up), at the block "
            f"until each has given up the length listed (one pitch {a:g} mm per wall), then re-pin their ends at "
            f"their new places on the border ({2 * k} pins)."
        )
        step(
            f"Block {b + 1}: weave its circumferential ribbon ({pulls.circumferential[b]:.1f} mm) around the "
            f"pulled-out part, on edge, in the band from the sheet up to the block's top: the walls are one pitch "
            f"{a:g} mm high and the ribbon, {design.material.w:g} mm wide, fills that band. It passes alternately "
            "outside and inside the pulled ribbons, one crossing per wall square (a wall square is where a "
            "pulled ribbon rises from the sheet at the block's border); fasten its ends with their end allowance."
        )
    step("Release the sheet: it takes its rest shape by itself.")
    return steps


def count(n: int, word: str) -> str:
    """``"1 cell"``, ``"2 cells"``."""
    return f"{n} {word}" if n == 1 else f"{n} {word}s"


def wrap(text: str, width: int) -> list[str]:
    return textwrap.wrap(text, width=width, subsequent_indent="      ") or [""]
