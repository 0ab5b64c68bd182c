"""The pages of the fabrication sheet as matplotlib figures (a bare ``Figure``, no pyplot, so the app's backend
is left alone).

Page 1 draws the pattern to scale (1 mm on paper = 1 mm of weave when printed at 100 %) with the snag blocks
outlined and numbered, the ribbon labels along the edges, a 50 mm scale bar, the material and sheet parameters
and a small picture of the expected rest shape. A grid larger than A4 is printed 1:1 on A4 tiles with crop
marks (pages 2..), page 1 then being an overview. The cut list and block pages and the weaving order follow.
"""

from __future__ import annotations

import numpy as np

from snagstudio.fabrication.layout import boundary_segments, cell_layout, face_ribbon_labels
from snagstudio.fabrication.lengths import BlockPulls, CutList, block_pulls, cut_list
from snagstudio.fabrication.text import cut_list_lines, parameter_lines, shape_numbers, sheet_caption, weaving_steps

MM_PER_INCH = 25.4
A4 = (210.0, 297.0)  # mm, portrait
SCALE_BAR_MM = 50.0
_MARGIN = 20.0  # mm
_LINES_PER_PAGE = 78
TILE_MM = (A4[0] - 2 * _MARGIN - 10.0, A4[1] - 2 * _MARGIN - 40.0)  # grid area of one A4 tile page


def _page(size_mm):
    # a bare Figure (no pyplot) renders with Agg/PDF/SVG and leaves the app's backend alone
    from matplotlib.figure import Figure

    fig = Figure(figsize=(size_mm[0] / MM_PER_INCH, size_mm[1] / MM_PER_INCH))
    return fig


def _mm_axes(fig, size_mm, x, y, w, h, gid=None):
    """Axes whose data units are mm on paper: lower-left (x, y), size (w, h), all mm."""
    W, H = size_mm
    ax = fig.add_axes((x / W, y / H, w / W, h / H))
    ax.set_xlim(0, w)
    ax.set_ylim(0, h)
    ax.set_axis_off()
    if gid:
        ax.set_gid(gid)
    return ax


def _draw_shape(fig, rect, shape):
    """Small 3D picture of the rest shape, triangles coloured by kind."""
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    ax = fig.add_axes(rect, projection="3d")
    ax.set_gid("rest-shape")
    nodes, tris = np.asarray(shape.nodes), np.asarray(shape.triangles)
    kind = np.asarray(getattr(shape, "triangle_kind", np.zeros(len(tris), dtype=np.int8)))
    colours = np.array([[0.62, 0.70, 0.78], [0.92, 0.55, 0.20], [0.35, 0.63, 0.35]])
    poly = Poly3DCollection(nodes[tris], facecolors=colours[np.clip(kind, 0, 2)], edgecolors="none")
    ax.add_collection3d(poly)
    lo, hi = nodes.min(axis=0), nodes.max(axis=0)
    mid, half = (lo + hi) / 2, (hi - lo).max() / 2
    ax.set_xlim(mid[0] - half, mid[0] + half)
    ax.set_ylim(mid[1] - half, mid[1] + half)
    ax.set_zlim(mid[2] - half, mid[2] + half)
    ax.set_box_aspect((1, 1, 1))
    ax.view_init(elev=28, azim=-60)
    ax.set_axis_off()
    return ax


def _text_pages(title: str, lines: list[str], size_mm) -> list:
    figs = []
    for start in range(0, max(len(lines), 1), _LINES_PER_PAGE):
        fig = _page(size_mm)
        chunk = lines[start : start + _LINES_PER_PAGE]
        head = title if start == 0 else f"{title} (continued)"
        fig.text(_MARGIN / size_mm[0], 1 - 12 / size_mm[1], head, fontsize=13, weight="bold", va="top")
        fig.text(_MARGIN / size_mm[0], 1 - 22 / size_mm[1], "\n".join(chunk), fontsize=7.5, family="monospace", va="top", linespacing=1.35)
        figs.append(fig)
    return figs


def _draw_grid(ax, design, ll, size, block, n_blocks, cuts) -> None:
    """The pattern, 1:1 in the mm axes ``ax``: cells (dark snags), sheet outline, snag-block outlines
    and numbers, ribbon labels (sheets) or face titles and ribbon labels (3D weaves)."""
    weave, theta, mat = design.weave, design.theta, design.material
    a = float(mat.a)
    pw, ph = size
    from matplotlib.collections import LineCollection, PatchCollection
    from matplotlib.patches import Rectangle

    ribbon_w, gap = float(mat.w), float(mat.d)
    cells_drawn = [Rectangle((x + gap / 2, y + gap / 2), ribbon_w, ribbon_w) for x, y in ll]
    face = np.where(theta[:, None], np.array([[0.20, 0.20, 0.25]]), np.array([[0.93, 0.93, 0.93]]))
    ax.add_collection(PatchCollection(cells_drawn, facecolors=face, edgecolors="0.6", linewidths=0.2))
    outline = Rectangle((0, 0), pw, ph, fill=False, edgecolor="black", linewidth=0.6)
    outline.set_gid("sheet-outline")
    if weave.grid_shape is not None:
        ax.add_patch(outline)
    seg = boundary_segments(weave, theta, ll, a)
    if len(seg):
        lc = LineCollection(seg, colors="tab:red", linewidths=1.4)
        lc.set_gid("block-outlines")
        ax.add_collection(lc)
    centres = ll + a / 2
    for b in range(n_blocks):
        cells_b = np.flatnonzero(block == b)
        c = centres[cells_b]
        # label on the block's cell nearest its centroid, so L-shapes get the number inside
        at = c[np.argmin(((c - c.mean(axis=0)) ** 2).sum(axis=1))]
        ax.text(at[0], at[1], str(b + 1), color="white", fontsize=7, weight="bold", ha="center", va="center", gid=f"block-{b + 1}")
    if weave.grid_shape is not None:
        M, N = weave.grid_shape
        for j in range(N):
            ax.text(-1.5, (j + 0.5) * a, f"X{j + 1}", fontsize=6, ha="right", va="center", clip_on=False)
        for i in range(M):
            ax.text((i + 0.5) * a, -1.5, f"Y{i + 1}", fontsize=6, ha="center", va="top", clip_on=False, rotation=90)
    else:
        addr = weave.address
        faces = np.unique(addr[:, 0])
        x0 = np.full(int(faces.max()) + 1, np.inf)
        np.minimum.at(x0, addr[:, 0], ll[:, 0] - addr[:, 1] * a)  # paper x of each face's row 0
        for fc in faces:
            on = addr[:, 0] == fc
            top = float((ll[on, 1].max()) + a)
            ax.text(
                x0[fc] + 0.5 * (ll[on, 0].max() + a - x0[fc]),
                top + 2.0,
                f"face {fc}",
                fontsize=7,
                weight="bold",
                ha="center",
                va="bottom",
                clip_on=False,
                gid=f"face-{fc}",
            )
        col0 = addr[:, 2].min()
        for fc, direction, idx, lab in face_ribbon_labels(weave, cuts.label):
            if direction == "col":
                ax.text(x0[fc] + (idx + 0.5) * a, (col0 * a) - 1.5, lab, fontsize=5, ha="center", va="top", rotation=90, clip_on=False)
            else:
                ax.text(x0[fc] - 1.0, (idx + 0.5) * a, lab, fontsize=5, ha="right", va="center", clip_on=False)


def _tile_windows(pw: float, ph: float) -> list[tuple[int, int, float, float, float, float]]:
    """(column, row, x0, y0, width, height) mm of the A4 tiles that cover a pw x ph mm grid, row by
    row from the lower left; one window when the grid fits one A4 page."""
    import math

    nx, ny = max(1, math.ceil(pw / TILE_MM[0] - 1e-9)), max(1, math.ceil(ph / TILE_MM[1] - 1e-9))
    return [
        (i, j, i * TILE_MM[0], j * TILE_MM[1], min(TILE_MM[0], pw - i * TILE_MM[0]), min(TILE_MM[1], ph - j * TILE_MM[1]))
        for j in range(ny)
        for i in range(nx)
    ]


def _tile_pages(design, ll, size, block, n_blocks, cuts, tiles) -> list:
    """One A4 page per tile: its part of the grid 1:1, crop marks at its corners, a scale check."""
    from matplotlib.collections import LineCollection
    from matplotlib.patches import Rectangle

    W, H = A4
    nx, ny = tiles[-1][0] + 1, tiles[-1][1] + 1
    pages = []
    for k, (i, j, x0, y0, w, h) in enumerate(tiles, start=2):
        fig = _page(A4)
        fig.text(
            _MARGIN / W,
            1 - 10 / H,
            f"{design.name}: tile column {i + 1}, row {j + 1} of {nx} x {ny} (page {k})",
            fontsize=11,
            weight="bold",
            va="top",
        )
        fig.text(
            _MARGIN / W,
            1 - 16 / H,
            f"grid x {x0:.0f} to {x0 + w:.0f} mm, y {y0:.0f} to {y0 + h:.0f} mm; "
            "the tile to the right continues at the right crop marks, the one above at the top ones.",
            fontsize=7,
            va="top",
        )
        px, py = _MARGIN + 10.0, H - _MARGIN - 10.0 - h
        ax = _mm_axes(fig, A4, px, py, w, h, gid=f"tile-{i + 1}-{j + 1}")
        _draw_grid(ax, design, ll, size, block, n_blocks, cuts)
        ax.set_xlim(x0, x0 + w)
        ax.set_ylim(y0, y0 + h)
        for artist in ax.get_children():
            if hasattr(artist, "get_position") and hasattr(artist, "get_text"):
                # a ribbon label just left of or below the tile stays; any other beyond it is the neighbour's
                x, y = artist.get_position()
                artist.set_visible(bool(x0 - 3 <= x <= x0 + w and y0 - 3 <= y <= y0 + h))
            elif hasattr(artist, "set_clip_on") and artist is not ax.patch:
                artist.set_clip_on(True)
        page = _mm_axes(fig, A4, 0, 0, W, H, gid="crop-marks")
        marks = []
        for cx, cy in ((px, py), (px + w, py), (px, py + h), (px + w, py + h)):
            sx = -1 if cx == px else 1
            sy = -1 if cy == py else 1
            marks += [[(cx + sx * 2, cy), (cx + sx * 8, cy)], [(cx, cy + sy * 2), (cx, cy + sy * 8)]]
        page.add_collection(LineCollection(marks, colors="black", linewidths=0.4))
        bar = Rectangle((_MARGIN, _MARGIN), SCALE_BAR_MM, 1.2, color="black")
        bar.set_gid("scale-bar")
        page.add_patch(bar)
        page.text(
            _MARGIN + SCALE_BAR_MM + 2, _MARGIN + 0.6, f"scale check: this bar must measure {SCALE_BAR_MM:.0f} mm", fontsize=7, va="center"
        )
        pages.append(fig)
    return pages


def sheet_figures(design, shape=None, cuts: CutList | None = None, pulls: BlockPulls | None = None) -> list:
    """Build the pages of the fabrication sheet.

    Parameters
    ----------
    design : snagstudio.design_file.Design
    shape : RestShape, optional
        Solved rest shape for the picture and its numbers.
    cuts, pulls : optional
        Precomputed :func:`cut_list` / :func:`block_pulls` (computed here if omitted).

    Returns
    -------
    list of matplotlib.figure.Figure
        Page 1 (pattern to scale), cut list and block pages, weaving order page.
    """
    from solver.model.snags import snag_blocks

    weave, theta, mat = design.weave, design.theta, design.material
    a = float(mat.a)
    cuts = cuts if cuts is not None else cut_list(weave, theta, mat, design.end_allowance)
    pulls = pulls if pulls is not None else block_pulls(weave, theta, mat)
    block, n_blocks = snag_blocks(weave, theta)
    ll, (pw, ph) = cell_layout(weave, a)

    # page 1 at 1:1; grow the page past A4 when the weave does not fit
    info_h = 95.0
    head = 38.0 if weave.grid_shape is not None else 40.0  # 3D: face titles under the caption
    tiles = _tile_windows(pw, ph)
    # a grid larger than one A4 page is printed 1:1 on A4 tiles (pages 2..); page 1 is then an A4 overview
    f = 1.0 if len(tiles) == 1 else min((A4[0] - 2 * _MARGIN - 12) / pw, (A4[1] - info_h - 2 * _MARGIN - head + 5) / ph)
    gw, gh = pw * f, ph * f  # the grid on page 1, mm of paper
    size = (max(A4[0], gw + 2 * _MARGIN + 12), max(A4[1], gh + info_h + 2 * _MARGIN + head - 5))
    fig = _page(size)
    W, H = size
    fig.text(_MARGIN / W, 1 - 10 / H, f"Snag Studio fabrication sheet: {design.name}", fontsize=13, weight="bold", va="top")
    if weave.grid_shape is not None:
        how = sheet_caption(*weave.grid_shape)
    else:
        how = (
            f"The {weave.n_cells} cells of the {weave.name}, face by face ([face k] of pattern.txt): rows to the "
            "right, columns up.\nEdges of faces that carry the same ribbon label are joined at a fold. Dark "
            "cells are snags, red lines outline the numbered snag blocks."
        )
    if len(tiles) > 1:
        nx, ny = tiles[-1][0] + 1, tiles[-1][1] + 1
        printing = (
            f"Overview at 1:{1 / f:.3g}, not to scale: the {pw:.0f} x {ph:.0f} mm grid is printed 1:1 on pages 2 "
            f"to {len(tiles) + 1} ({nx} x {ny} A4 tiles):\nprint them at 100 % (no fit-to-page) and join them "
            "at the crop marks.\n"
        )
    else:
        printing = "Print at 100 % (no fit-to-page): the grid is drawn 1:1 in mm.\n"
    fig.text(_MARGIN / W, 1 - 17 / H, printing + how, fontsize=8, va="top")
    px, py = _MARGIN + 10, H - head - gh
    ax = _mm_axes(fig, size, px, py, gw, gh, gid="pattern")
    ax.set_xlim(0, pw)
    ax.set_ylim(0, ph)
    _draw_grid(ax, design, ll, (pw, ph), block, n_blocks, cuts)
    from matplotlib.patches import Rectangle

    # scale bar, in the same mm axes
    sb = _mm_axes(fig, size, px, py - 16, SCALE_BAR_MM, 6, gid="scale-bar-axes")
    bar = Rectangle((0, 3), SCALE_BAR_MM, 1.2, color="black")
    bar.set_gid("scale-bar")
    sb.add_patch(bar)
    sb.text(SCALE_BAR_MM + 2, 3.6, f"{SCALE_BAR_MM:.0f} mm", fontsize=7, va="center", clip_on=False)

    # parameters, rest shape
    params = parameter_lines(design, cuts, pulls, n_blocks)
    fig.text(_MARGIN / W, (py - 24) / H, "Material and sheet", fontsize=10, weight="bold", va="top")
    fig.text(_MARGIN / W, (py - 30) / H, "\n".join(params), fontsize=7.5, va="top", linespacing=1.4)
    sx = W - _MARGIN - 70.0
    fig.text(sx / W, (py - 24) / H, "Expected rest shape", fontsize=10, weight="bold", va="top")
    fig.text(sx / W, (py - 30) / H, "\n".join(shape_numbers(shape)), fontsize=7.5, va="top", linespacing=1.4)
    if shape is not None:
        box = 70.0
        _draw_shape(fig, (sx / W, max(py - 50 - box, 5) / H, box / W, box / H), shape)
    pages = [fig]
    if len(tiles) > 1:
        pages += _tile_pages(design, ll, (pw, ph), block, n_blocks, cuts, tiles)

    # cut list and blocks
    lines = cut_list_lines(cuts, pulls, design.end_allowance)
    pages += _text_pages("Ribbon cut list and snag blocks", lines, A4)

    # weaving order
    steps = weaving_steps(design, cuts, pulls)
    pages += _text_pages("Weaving order", steps, A4)
    return pages
