"""The fabrication sheet: what a person needs to weave a design without reading the code.

:func:`write_fabrication` writes it as one PDF (all pages) and one SVG per page. The pages
(:mod:`~snagstudio.fabrication.drawing`): the snag pattern to scale with the snag blocks outlined and
numbered and the ribbon labels along the edges, a 50 mm scale bar, the material and sheet parameters and a
small picture of the expected rest shape; A4 tiles of the grid when it is larger than a page; the ribbon
cut list and, for every snag block, which ribbons to pull out and by how much and the length of its
circumferential ribbon; the weaving order step by step (:mod:`~snagstudio.fabrication.text`).

Lengths (:mod:`~snagstudio.fabrication.lengths`) follow the paper (section 2.1): a ribbon is ``(w + d) N_c``
long, plus ``a`` for every wall square of a snag block it crosses (:mod:`solver.model.ribbons`), plus the end
allowance at each open end. Cells go on paper as :mod:`~snagstudio.fabrication.layout` places them.

Numbering on the sheet is 1-based: block ``k`` is ``solver.snag_blocks`` block ``k - 1``; ribbon
``X j`` runs along x at cell row ``j - 1`` (from the bottom), ``Y i`` along y at cell column ``i - 1``.
"""

from __future__ import annotations

from pathlib import Path

from snagstudio.fabrication.drawing import A4, MM_PER_INCH, SCALE_BAR_MM, TILE_MM, sheet_figures
from snagstudio.fabrication.layout import cell_layout, face_ribbon_labels
from snagstudio.fabrication.lengths import BlockPulls, CutList, block_pulls, cut_list, ribbon_labels
from snagstudio.fabrication.text import shape_numbers, sheet_caption, weaving_steps

__all__ = [
    "A4",
    "MM_PER_INCH",
    "SCALE_BAR_MM",
    "TILE_MM",
    "BlockPulls",
    "CutList",
    "block_pulls",
    "cell_layout",
    "cut_list",
    "face_ribbon_labels",
    "ribbon_labels",
    "shape_numbers",
    "sheet_caption",
    "sheet_figures",
    "weaving_steps",
    "write_fabrication",
]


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
