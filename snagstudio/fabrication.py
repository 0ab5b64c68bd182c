"""fabrication.py
------------------
The fabrication sheet: what a person needs to weave a design without reading the code.

Page 1 draws the snag pattern to scale (1 mm on paper = 1 mm of weave when printed at 100 %) with
the snag blocks outlined and numbered, the ribbon labels along the edges, a 50 mm scale bar, the
material and sheet parameters and a small picture of the expected rest shape. Page 2 (and on) lists
the ribbon cut list and, for every snag block, which ribbons to pull out and by how much and the
length of its circumferential ribbon. The last page gives the weaving order step by step.

Lengths follow the paper (section 2.1): a ribbon is ``(w + d) N_c`` long, plus ``a`` for every wall
square of a snag block it crosses (:mod:`solver.ribbons`), plus the end allowance at each open end.
Drawing is done by matplotlib (Agg): the PDF through its PDF backend (all pages), the SVG one file
per page.

Numbering on the sheet is 1-based: block ``k`` is ``solver.snag_blocks`` block ``k - 1``; ribbon
``X j`` runs along x at cell row ``j - 1`` (from the bottom), ``Y i`` along y at cell column ``i - 1``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

MM_PER_INCH = 25.4
A4 = (210.0, 297.0)  # mm, portrait
SCALE_BAR_MM = 50.0
_MARGIN = 20.0  # mm
_LINES_PER_PAGE = 78


# ------------------------------------------------------------------------------------ the numbers


@dataclass(frozen=True)
class CutList:
    """Every ribbon of a design with its cut length.

    Attributes
    ----------
    label : (R,) str
        ``X1..`` / ``Y1..`` on sheets, ``R1..`` on other weaves.
    family : (R,) int64
        ``solver.ribbons.ALONG_X`` (0), ``ALONG_Y`` (1), or -1 on non-sheet weaves.
    index : (R,) int64
        Ribbon index within its family (0-based).
    n_cells : (R,) int64
        Cells crossed, N_c.
    base : (R,) float64
        ``a * N_c``, mm.
    take_up : (R,) float64
        Length the snag blocks take up, mm.
    allowance : (R,) float64
        End allowance added (both ends of an open ribbon), mm.
    length : (R,) float64
        Cut length ``base + take_up + allowance``, mm.
    closed : (R,) bool
    """

    label: np.ndarray
    family: np.ndarray
    index: np.ndarray
    n_cells: np.ndarray
    base: np.ndarray
    take_up: np.ndarray
    allowance: np.ndarray
    length: np.ndarray
    closed: np.ndarray


@dataclass(frozen=True)
class BlockPulls:
    """For every snag block, the ribbons pulled out through it and the circumferential ribbon.

    Attributes
    ----------
    ribbon : (K,) int64
        Ribbon of each (ribbon, block) pair, in :func:`solver.ribbons.ribbons` order.
    block : (K,) int64
        Block of the pair (0-based, ``solver.snag_blocks`` numbering); pairs sorted by block, ribbon.
    take_up : (K,) float64
        Extra length that block takes from that ribbon, mm (``a`` per wall square crossed).
    circumferential : (n_blocks,) float64
        Length of each block's circumferential ribbon, mm (before any end allowance).
    n_cells : (n_blocks,) int64
        Cells in each block.
    n_blocks : int
    """

    ribbon: np.ndarray
    block: np.ndarray
    take_up: np.ndarray
    circumferential: np.ndarray
    n_cells: np.ndarray
    n_blocks: int


def ribbon_labels(family, index) -> np.ndarray:
    """(R,) str labels ``X{index+1}``, ``Y{index+1}`` or ``R{index+1}`` (family -1)."""
    family, index = np.asarray(family), np.asarray(index)
    prefix = np.where(family == 0, "X", np.where(family == 1, "Y", "R"))
    return np.array([f"{p}{i + 1}" for p, i in zip(prefix, index)], dtype=object)


def cut_list(weave, theta, material, end_allowance: float = 0.0) -> CutList:
    """Cut list of every ribbon of ``weave`` with snag pattern ``theta``.

    Parameters
    ----------
    weave : solver.Weave
    theta : (P,) bool or pattern
    material : solver.Material
    end_allowance : float
        Extra length at each end of an open ribbon, mm (>= 0).

    Returns
    -------
    CutList
    """
    from solver.ribbons import ribbon_lengths, ribbons

    rb = ribbons(weave)
    a = float(material.a)
    with_ends = ribbon_lengths(weave, theta, material, end_allowance)
    bare = ribbon_lengths(weave, theta, material, 0.0)
    base = a * rb.n_cells
    return CutList(
        label=ribbon_labels(rb.family, rb.index), family=rb.family.copy(), index=rb.index.copy(),
        n_cells=rb.n_cells.astype(np.int64), base=base, take_up=bare - base, allowance=with_ends - bare,
        length=with_ends, closed=rb.closed.copy(),
    )


def block_pulls(weave, theta, material) -> BlockPulls:
    """Which ribbons each snag block pulls out and by how much (batched over all passages).

    A ribbon crossing a block climbs a wall where it enters the block and goes down one where it
    leaves, so each wall square it crosses takes ``a`` of its length; a ribbon that crosses a block
    twice (around a hole) gives ``4 a``.

    Parameters
    ----------
    weave : solver.Weave
    theta : (P,) bool or pattern
    material : solver.Material

    Returns
    -------
    BlockPulls
    """
    from solver.ribbons import circumferential_lengths, edge_neighbours, ribbons
    from solver.snags import snag_blocks

    theta = weave.pattern_to_theta(theta)
    a = float(material.a)
    block, n_blocks = snag_blocks(weave, theta)
    rb = ribbons(weave)
    nbr, _ = edge_neighbours(weave)
    # a wall stands on edge k of a marked cell when the cell across is unmarked or missing
    wall = theta[:, None] & ~((nbr >= 0) & theta[np.maximum(nbr, 0)])
    enter = rb.enter.astype(np.int64)
    walls = wall[rb.cells, enter].astype(np.int64) + wall[rb.cells, (enter + 2) % 4]
    sel = walls > 0
    key = block[rb.cells[sel]] * rb.n_ribbons + rb.ribbon_of_passage[sel]
    uniq, inv = np.unique(key, return_inverse=True)
    take = a * np.bincount(inv, weights=walls[sel], minlength=len(uniq))
    return BlockPulls(
        ribbon=(uniq % rb.n_ribbons).astype(np.int64), block=(uniq // rb.n_ribbons).astype(np.int64),
        take_up=take, circumferential=circumferential_lengths(weave, theta, material),
        n_cells=np.bincount(block[theta], minlength=n_blocks).astype(np.int64), n_blocks=n_blocks,
    )


def block_pulls_reference(pattern, pitch: float) -> dict:
    """Slow, obvious oracle for :func:`block_pulls` on a sheet: walk every ribbon cell by cell.

    Parameters
    ----------
    pattern : (M, N) bool
    pitch : float
        a = w + d, mm.

    Returns
    -------
    dict
        ``{(label, block_number_1_based): take_up_mm}`` plus ``{("circ", block): length_mm}``.
    """
    from solver.snags import snag_blocks
    from solver.weave import sheet

    pattern = np.asarray(pattern, dtype=bool)
    M, N = pattern.shape
    block = snag_blocks(sheet(M, N), pattern)[0].reshape(M, N)
    out: dict = {}

    def marked(i, j):
        return 0 <= i < M and 0 <= j < N and pattern[i, j]

    # along x (X ribbons, constant j) and along y (Y ribbons, constant i)
    for fam, n_rib, n_len in (("X", N, M), ("Y", M, N)):
        for r in range(n_rib):
            for s in range(n_len):
                i, j = (s, r) if fam == "X" else (r, s)
                if not pattern[i, j]:
                    continue
                before = (i - 1, j) if fam == "X" else (i, j - 1)
                after = (i + 1, j) if fam == "X" else (i, j + 1)
                walls = (not marked(*before)) + (not marked(*after))
                if walls:
                    k = (f"{fam}{r + 1}", int(block[i, j]) + 1)
                    out[k] = out.get(k, 0.0) + walls * pitch
    for i in range(M):
        for j in range(N):
            if pattern[i, j]:
                walls = sum(not marked(i + di, j + dj) for di, dj in ((1, 0), (-1, 0), (0, 1), (0, -1)))
                k = ("circ", int(block[i, j]) + 1)
                out[k] = out.get(k, 0.0) + walls * pitch
    return out


# ------------------------------------------------------------------------------------ the drawing


def _cell_layout(weave, a: float):
    """Where every cell goes on paper: (P, 2) lower-left corner in mm and the (width, height) drawn.

    Sheets: cell (i, j) at (i a, j a). Other weaves: each face's (row, col) grid, faces side by side.
    """
    addr = weave.address
    face, row, col = addr[:, 0], addr[:, 1], addr[:, 2]
    n_faces = int(face.max()) + 1
    rows_per_face = np.zeros(n_faces, dtype=np.int64)
    np.maximum.at(rows_per_face, face, row + 1)
    gap = 0 if n_faces == 1 else 1
    start = np.concatenate([[0], np.cumsum(rows_per_face + gap)[:-1]])
    ll = np.stack([(start[face] + row) * a, col * a], axis=1).astype(np.float64)
    width = float((rows_per_face.sum() + gap * (n_faces - 1)) * a)
    height = float((col.max() + 1) * a)
    return ll, (width, height)


def face_ribbon_labels(weave, labels) -> list[tuple[int, str, int, str]]:
    """Where to write ribbon labels around the faces of a non-sheet weave.

    A ribbon runs along a face's columns where two cells (f, r, c) and (f, r, c + 1) share it, and
    along its rows where (f, r, c) and (f, r + 1, c) do. On paper (rows to the right, columns up) the
    first are vertical lines, labelled below the face at row r; the second horizontal ones, labelled
    left of the face at column c. A ribbon crossing a fold is labelled on every face it crosses, which
    tells which rows of two faces join.

    Parameters
    ----------
    weave : solver.Weave
    labels : (R,) str
        Ribbon labels in :func:`solver.ribbons.ribbons` order.

    Returns
    -------
    list of (face, "col" or "row", row or col index, label)
        "col": vertical ribbon of row ``index``; "row": horizontal ribbon of column ``index``. Sorted,
        one entry per (face, direction, index).
    """
    from solver.ribbons import ribbons

    rb = ribbons(weave)
    addr = weave.address
    lo = addr.min(axis=0)
    dims = addr.max(axis=0) - lo + 2  # one spare row and column so +1 never wraps
    cell_at = np.full(tuple(dims), -1, dtype=np.int64)
    f, r, c = (addr - lo).T
    cell_at[f, r, c] = np.arange(weave.n_cells)
    out = set()
    for direction, nb in (("col", cell_at[f, r, c + 1]), ("row", cell_at[f, r + 1, c])):
        p = np.flatnonzero(nb >= 0)
        q = nb[p]
        mine, theirs = rb.cell_ribbon[p], rb.cell_ribbon[q]
        # the ribbon both cells carry is the one running between them
        shared = np.where((mine[:, :1] == theirs).any(axis=1), mine[:, 0], mine[:, 1])
        pos = (r if direction == "col" else c)[p]
        for ff, ii, rr in zip(f[p].tolist(), pos.tolist(), shared.tolist()):
            out.add((ff + int(lo[0]), direction, ii + int(lo[1 if direction == "col" else 2]), str(labels[rr])))
    return sorted(out)


def _boundary_segments(weave, theta, ll, a):
    """(B, 2, 2) mm: outline segments of the snag blocks, from neighbours in (face, row, col)."""
    addr = weave.address
    key = {tuple(v): p for p, v in enumerate(addr.tolist())}
    segs = []
    # per-cell lookups only (no geometry); the drawing is small next to the solve
    for p in np.flatnonzero(theta):
        f, r, c = addr[p]
        x0, y0 = ll[p]
        for dr, dc, seg in ((-1, 0, ((x0, y0), (x0, y0 + a))), (1, 0, ((x0 + a, y0), (x0 + a, y0 + a))),
                            (0, -1, ((x0, y0), (x0 + a, y0))), (0, 1, ((x0, y0 + a), (x0 + a, y0 + a)))):
            q = key.get((f, r + dr, c + dc))
            if q is None or not theta[q]:
                segs.append(seg)
    return np.array(segs, dtype=np.float64).reshape(-1, 2, 2)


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


def _shape_numbers(shape) -> list[str]:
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
        chunk = lines[start:start + _LINES_PER_PAGE]
        head = title if start == 0 else f"{title} (continued)"
        fig.text(_MARGIN / size_mm[0], 1 - 12 / size_mm[1], head, fontsize=13, weight="bold", va="top")
        fig.text(_MARGIN / size_mm[0], 1 - 22 / size_mm[1], "\n".join(chunk), fontsize=7.5,
                 family="monospace", va="top", linespacing=1.35)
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
    seg = _boundary_segments(weave, theta, ll, a)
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
        ax.text(at[0], at[1], str(b + 1), color="white", fontsize=7, weight="bold", ha="center",
                va="center", gid=f"block-{b + 1}")
    if weave.grid_shape is not None:
        M, N = weave.grid_shape
        for j in range(N):
            ax.text(-1.5, (j + 0.5) * a, f"X{j + 1}", fontsize=6, ha="right", va="center", clip_on=False)
        for i in range(M):
            ax.text((i + 0.5) * a, -1.5, f"Y{i + 1}", fontsize=6, ha="center", va="top", clip_on=False,
                    rotation=90)
    else:
        addr = weave.address
        faces = np.unique(addr[:, 0])
        x0 = np.full(int(faces.max()) + 1, np.inf)
        np.minimum.at(x0, addr[:, 0], ll[:, 0] - addr[:, 1] * a)  # paper x of each face's row 0
        for fc in faces:
            on = addr[:, 0] == fc
            top = float((ll[on, 1].max()) + a)
            ax.text(x0[fc] + 0.5 * (ll[on, 0].max() + a - x0[fc]), top + 2.0, f"face {fc}", fontsize=7,
                    weight="bold", ha="center", va="bottom", clip_on=False, gid=f"face-{fc}")
        col0 = addr[:, 2].min()
        for fc, direction, idx, lab in face_ribbon_labels(weave, cuts.label):
            if direction == "col":
                ax.text(x0[fc] + (idx + 0.5) * a, (col0 * a) - 1.5, lab, fontsize=5, ha="center", va="top",
                        rotation=90, clip_on=False)
            else:
                ax.text(x0[fc] - 1.0, (idx + 0.5) * a, lab, fontsize=5, ha="right", va="center", clip_on=False)


TILE_MM = (A4[0] - 2 * _MARGIN - 10.0, A4[1] - 2 * _MARGIN - 40.0)  # grid area of one A4 tile page


def _tile_windows(pw: float, ph: float) -> list[tuple[int, int, float, float, float, float]]:
    """(column, row, x0, y0, width, height) mm of the A4 tiles that cover a pw x ph mm grid, row by
    row from the lower left; one window when the grid fits one A4 page."""
    import math

    nx, ny = max(1, math.ceil(pw / TILE_MM[0] - 1e-9)), max(1, math.ceil(ph / TILE_MM[1] - 1e-9))
    return [(i, j, i * TILE_MM[0], j * TILE_MM[1], min(TILE_MM[0], pw - i * TILE_MM[0]),
             min(TILE_MM[1], ph - j * TILE_MM[1])) for j in range(ny) for i in range(nx)]


def _tile_pages(design, ll, size, block, n_blocks, cuts, tiles) -> list:
    """One A4 page per tile: its part of the grid 1:1, crop marks at its corners, a scale check."""
    from matplotlib.collections import LineCollection
    from matplotlib.patches import Rectangle

    W, H = A4
    nx, ny = tiles[-1][0] + 1, tiles[-1][1] + 1
    pages = []
    for k, (i, j, x0, y0, w, h) in enumerate(tiles, start=2):
        fig = _page(A4)
        fig.text(_MARGIN / W, 1 - 10 / H, f"{design.name}: tile column {i + 1}, row {j + 1} of {nx} x {ny} "
                 f"(page {k})", fontsize=11, weight="bold", va="top")
        fig.text(_MARGIN / W, 1 - 16 / H, f"grid x {x0:.0f} to {x0 + w:.0f} mm, y {y0:.0f} to {y0 + h:.0f} mm; "
                 "the tile to the right continues at the right crop marks, the one above at the top ones.",
                 fontsize=7, va="top")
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
        page.text(_MARGIN + SCALE_BAR_MM + 2, _MARGIN + 0.6, f"scale check: this bar must measure "
                  f"{SCALE_BAR_MM:.0f} mm", fontsize=7, va="center")
        pages.append(fig)
    return pages


def sheet_caption(M: int, N: int) -> str:
    """Page 1's key to the grid of an M x N sheet: the axes and what the edge labels name.

    The labels are the ribbons (``ribbon_labels``): ``X j``, written at the left edge, runs along x at
    cell row ``j - 1`` from the bottom; ``Y i``, written below the grid, runs along y at cell column
    ``i - 1`` from the left.
    """
    return ("x to the right, y up; dark cells are snags, red lines outline the numbered snag blocks.\n"
            f"The labels name the ribbons: X1..X{N} (left edge) run along x, one per cell row, X1 at the bottom;\n"
            f"Y1..Y{M} (below the grid) run along y, one per cell column, Y1 at the left.")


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
    from solver.snags import snag_blocks

    weave, theta, mat = design.weave, design.theta, design.material
    a = float(mat.a)
    cuts = cuts if cuts is not None else cut_list(weave, theta, mat, design.end_allowance)
    pulls = pulls if pulls is not None else block_pulls(weave, theta, mat)
    block, n_blocks = snag_blocks(weave, theta)
    ll, (pw, ph) = _cell_layout(weave, a)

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
    fig.text(_MARGIN / W, 1 - 10 / H, f"Snag Studio fabrication sheet: {design.name}", fontsize=13,
             weight="bold", va="top")
    if weave.grid_shape is not None:
        how = sheet_caption(*weave.grid_shape)
    else:
        how = (f"The {weave.n_cells} cells of the {weave.name}, face by face ([face k] of pattern.txt): rows to the "
               "right, columns up.\nEdges of faces that carry the same ribbon label are joined at a fold. Dark "
               "cells are snags, red lines outline the numbered snag blocks.")
    if len(tiles) > 1:
        nx, ny = tiles[-1][0] + 1, tiles[-1][1] + 1
        printing = (f"Overview at 1:{1 / f:.3g}, not to scale: the {pw:.0f} x {ph:.0f} mm grid is printed 1:1 on pages 2 "
                    f"to {len(tiles) + 1} ({nx} x {ny} A4 tiles):\nprint them at 100 % (no fit-to-page) and join them "
                    "at the crop marks.\n")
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
    n_snag = int(theta.sum())
    spec = design.weave_spec
    weave_txt = (f"sheet {spec['M']} x {spec['N']} cells" if spec.get("kind") == "sheet"
                 else spec.get("kind", "weave") + " " + ", ".join(f"{k} = {v}" for k, v in spec.items() if k != "kind"))
    params = [
        f"weave: {weave_txt} ({weave.n_cells} cells, {len(cuts.label)} ribbons)",
        f"snags: {_count(n_snag, 'cell')} in {_count(n_blocks, 'block')}",
        f"ribbon width w = {mat.w:g} mm, gap d = {mat.d:g} mm",
        f"cell pitch a = w + d = {a:g} mm",
        f"ribbon thickness t = {mat.t:g} mm, E = {mat.E:g} MPa, nu = {mat.nu:g}",
        f"end allowance {design.end_allowance:g} mm per ribbon end",
        f"total ribbon to cut {cuts.length.sum() + pulls.circumferential.sum():.0f} mm: "
        f"{cuts.length.sum():.0f} mm of {_count(len(cuts.label), 'ribbon')} (cut list)",
        f"    + {pulls.circumferential.sum():.0f} mm of {_count(pulls.n_blocks, 'circumferential ribbon')} "
        f"(+ {2 * design.end_allowance:g} mm ends each)",
        f"solver preset: {design.preset}",
    ]
    fig.text(_MARGIN / W, (py - 24) / H, "Material and sheet", fontsize=10, weight="bold", va="top")
    fig.text(_MARGIN / W, (py - 30) / H, "\n".join(params), fontsize=7.5, va="top", linespacing=1.4)
    sx = W - _MARGIN - 70.0
    fig.text(sx / W, (py - 24) / H, "Expected rest shape", fontsize=10, weight="bold", va="top")
    fig.text(sx / W, (py - 30) / H, "\n".join(_shape_numbers(shape)), fontsize=7.5, va="top", linespacing=1.4)
    if shape is not None:
        box = 70.0
        _draw_shape(fig, (sx / W, max(py - 50 - box, 5) / H, box / W, box / H), shape)
    pages = [fig]
    if len(tiles) > 1:
        pages += _tile_pages(design, ll, (pw, ph), block, n_blocks, cuts, tiles)

    # cut list and blocks
    lines = [f"{'ribbon':>7} {'N_c':>4} {'a*N_c':>8} {'take-up':>8} {'ends':>6} {'cut length':>11}",
             "-" * 50]
    for r in range(len(cuts.label)):
        lines.append(f"{cuts.label[r]:>7} {cuts.n_cells[r]:>4d} {cuts.base[r]:>8.1f} {cuts.take_up[r]:>8.1f} "
                     f"{cuts.allowance[r]:>6.1f} {cuts.length[r]:>9.1f} mm" + ("  (closed loop)" if cuts.closed[r] else ""))
    lines += ["", f"total {cuts.length.sum():.1f} mm over {_count(len(cuts.label), 'ribbon')}"
              + (f"; with the {pulls.circumferential.sum():.1f} mm of the circumferential ribbons below, "
                 f"{cuts.length.sum() + pulls.circumferential.sum():.1f} mm (page 1)" if pulls.n_blocks else ""), ""]
    lines += ["Snag blocks: pull each listed ribbon out of the sheet by the amount shown, then weave",
              "the circumferential ribbon around the pulled-out part.", ""]
    for b in range(n_blocks):
        sel = pulls.block == b
        items = ", ".join(f"{cuts.label[r]} by {t:.1f} mm" for r, t in zip(pulls.ribbon[sel], pulls.take_up[sel]))
        lines.append(f"block {b + 1} ({_count(int(pulls.n_cells[b]), 'cell')}): circumferential ribbon "
                     f"{pulls.circumferential[b]:.1f} mm (+ {2 * design.end_allowance:g} mm ends)")
        lines += _wrap(f"    pull: {items}", 88)
    if n_blocks == 0:
        lines.append("(no snags: a plain weave)")
    pages += _text_pages("Ribbon cut list and snag blocks", lines, A4)

    # weaving order
    steps = _weaving_steps(design, cuts, pulls)
    pages += _text_pages("Weaving order", steps, A4)
    return pages


def _count(n: int, word: str) -> str:
    """``"1 cell"``, ``"2 cells"``."""
    return f"{n} {word}" if n == 1 else f"{n} {word}s"


def _wrap(text: str, width: int) -> list[str]:
    import textwrap

    return textwrap.wrap(text, width=width, subsequent_indent="      ") or [""]


def _weaving_steps(design, cuts: CutList, pulls: BlockPulls) -> list[str]:
    a = float(design.material.a)
    steps = []
    n = 1

    def step(text):
        nonlocal n
        steps.extend(_wrap(f"{n}. {text}", 96))
        steps.append("")
        n += 1

    step(f"Cut the ribbons of the cut list ({len(cuts.label)} ribbons, {design.material.w:g} mm wide) and mark "
         "each with its label at one end.")
    if pulls.n_blocks:
        step("Cut one circumferential ribbon per snag block to the length given on the cut-list page.")
    if design.weave.grid_shape is not None:
        M, N = design.weave.grid_shape
        step(f"Lay ribbons X1..X{N} side by side along x, {design.material.d:g} mm apart (pitch {a:g} mm), X1 at "
             "the bottom, ends overhanging equally.")
        step(f"Weave Y1..Y{M} across them along y, over-under, alternating the start for each ribbon, so that "
             "every crossing is one cell of the printed grid. Reference cell: at X1 x Y1 (lower left) Y1 goes over "
             "X1; the rest follows from the alternation (the model's shape is the same for the other choice, "
             "only keep it consistent).")
        n_open = int((~np.asarray(cuts.closed, bool)).sum())
        step(f"Pin every ribbon at the sheet border with split pins: one through each ribbon end where it leaves "
             f"the sheet, {2 * n_open} pins for {_count(n_open, 'ribbon')}.")
    else:
        n_open = int((~np.asarray(cuts.closed, bool)).sum())
        n_closed = len(cuts.label) - n_open
        step("Weave the plain weave face by face as printed, over-under, every crossing one cell of the grid. "
             "Faces join at folds: edges of faces that carry the same ribbon label on page 1 are one ribbon, "
             "which runs on from one face into the next across the fold.")
        step("Pin the weave: " + (f"{2 * n_open} split pins, one through each end of the {_count(n_open, 'open ribbon')} "
                                  "where it leaves the weave" if n_open else "no open ribbon ends")
             + (f"; the {_count(n_closed, 'closed loop')} (cut list) need no pins: overlap each loop's ends by one "
                "cell and fasten them" if n_closed else "") + ".")
    for b in range(pulls.n_blocks):
        sel = pulls.block == b
        names = ", ".join(cuts.label[r] for r in pulls.ribbon[sel])
        k = int(sel.sum())
        step(f"Block {b + 1}: unpin {names}; pull them out of the sheet, perpendicular to it toward +z (the face "
             "looking at you when the sheet lies on the printed grid, x to the right, y up), at the block "
             f"until each has given up the length listed (one pitch {a:g} mm per wall), then re-pin their ends at "
             f"their new places on the border ({2 * k} pins).")
        step(f"Block {b + 1}: weave its circumferential ribbon ({pulls.circumferential[b]:.1f} mm) around the "
             f"pulled-out part, on edge, in the band from the sheet up to the block's top: the walls are one pitch "
             f"{a:g} mm high and the ribbon, {design.material.w:g} mm wide, fills that band. It passes alternately "
             "outside and inside the pulled ribbons, one crossing per wall square (a wall square is where a "
             "pulled ribbon rises from the sheet at the block's border); fasten its ends with their end allowance.")
    step("Release the sheet: it takes its rest shape by itself.")
    return steps


def write_fabrication(design, out_dir, shape=None, stem: str = "fabrication") -> list[Path]:
    """Write the fabrication sheet: ``stem.pdf`` (all pages) and ``stem.svg``, ``stem-2.svg``, ...

    Parameters
    ----------
    design : snagstudio.design_file.Design
    out_dir : path
        Existing folder.
    shape : RestShape, optional
    stem : str

    Returns
    -------
    list of Path
        The PDF first, then the SVG pages.
    """
    from matplotlib.backends.backend_pdf import PdfPages

    out = Path(out_dir)
    if not out.is_dir():
        raise ValueError(f"output folder {out} does not exist")
    pages = sheet_figures(design, shape=shape)
    pdf = out / f"{stem}.pdf"
    tmp = out / f".{stem}.tmp.pdf"
    with PdfPages(tmp, metadata={"Title": f"Fabrication sheet: {design.name}", "Creator": "snagstudio"}) as pp:
        for fig in pages:
            pp.savefig(fig)
    tmp.replace(pdf)
    written = [pdf]
    for k, fig in enumerate(pages, start=1):
        p = out / (f"{stem}.svg" if k == 1 else f"{stem}-{k}.svg")
        t = out / f".{p.name}.tmp.svg"
        fig.savefig(t, format="svg")
        t.replace(p)
        written.append(p)
    return written
