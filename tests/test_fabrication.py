"""Fabrication sheet: ribbon and circumferential lengths on hand-worked patterns, the sheet's files
re-load, and the grid is drawn to scale."""

from __future__ import annotations

import json
import re
import xml.etree.ElementTree as ET

import numpy as np
import pytest

import solver
from snagstudio.design_file import (
    load_design,
    parse_pattern_csv,
    format_pattern_csv,
    save_design,
    sheet_design,
    read_any_pattern,
)
from snagstudio.fabrication import block_pulls, cut_list, write_fabrication

A = 10.5  # default pitch w + d, mm
MAT = solver.Material()


def _pattern(M, N, cells):
    p = np.zeros((M, N), dtype=bool)
    for c in cells:
        p[c] = True
    return p


def _cuts(p, allowance=0.0):
    return cut_list(solver.sheet(*p.shape), p, MAT, allowance)


def _by_label(cuts):
    return dict(zip(cuts.label, cuts.length))


def block_pulls_reference(pattern, pitch: float) -> dict:
    """Slow, obvious oracle for :func:`snagstudio.fabrication.block_pulls` on a sheet: walk every ribbon cell by cell.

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
    pattern = np.asarray(pattern, dtype=bool)
    M, N = pattern.shape
    block = solver.snag_blocks(solver.sheet(M, N), pattern)[0].reshape(M, N)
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


# Hand-worked: a ribbon gets a (= 10.5 mm) per wall it crosses; base a * N_c.
def test_single_cell():
    p = _pattern(5, 5, [(2, 2)])
    L = _by_label(_cuts(p))
    base = 5 * A
    assert L["X3"] == pytest.approx(base + 2 * A)  # along x at j = 2
    assert L["Y3"] == pytest.approx(base + 2 * A)
    for lab in ("X1", "X2", "X4", "X5", "Y1", "Y2", "Y4", "Y5"):
        assert L[lab] == pytest.approx(base)
    pulls = block_pulls(solver.sheet(5, 5), p, MAT)
    assert pulls.n_blocks == 1
    assert pulls.circumferential == pytest.approx([4 * A])


def test_three_by_three_block_with_allowance():
    p = np.zeros((7, 7), dtype=bool)
    p[2:5, 2:5] = True
    cuts = _cuts(p, allowance=15.0)
    L = _by_label(cuts)
    for k in (3, 4, 5):
        assert L[f"X{k}"] == pytest.approx(7 * A + 2 * A + 30.0)
        assert L[f"Y{k}"] == pytest.approx(7 * A + 2 * A + 30.0)
    assert L["X1"] == pytest.approx(7 * A + 30.0)
    assert cuts.allowance == pytest.approx(np.full(14, 30.0))
    pulls = block_pulls(solver.sheet(7, 7), p, MAT)
    assert pulls.circumferential == pytest.approx([12 * A])
    assert sorted(cuts.label[pulls.ribbon]) == sorted([f"X{k}" for k in (3, 4, 5)] + [f"Y{k}" for k in (3, 4, 5)])
    assert pulls.take_up == pytest.approx(np.full(6, 2 * A))


def test_strip_along_y():
    # 1 x 5 strip at column i = 3 of a 7 x 9 sheet, cells j = 2..6
    p = _pattern(7, 9, [(3, j) for j in range(2, 7)])
    L = _by_label(_cuts(p))
    assert L["Y4"] == pytest.approx(9 * A + 2 * A)  # runs the strip's length: up once, down once
    for j in range(2, 7):
        assert L[f"X{j + 1}"] == pytest.approx(7 * A + 2 * A)  # crosses the strip's width
    assert L["X1"] == pytest.approx(7 * A) and L["Y1"] == pytest.approx(9 * A)
    pulls = block_pulls(solver.sheet(7, 9), p, MAT)
    assert pulls.circumferential == pytest.approx([(2 * 5 + 2) * A])


def test_diagonal_cells_are_separate_blocks():
    p = _pattern(5, 5, [(1, 1), (2, 2), (3, 3)])
    L = _by_label(_cuts(p))
    for k in (2, 3, 4):
        assert L[f"X{k}"] == pytest.approx(5 * A + 2 * A)
        assert L[f"Y{k}"] == pytest.approx(5 * A + 2 * A)
    pulls = block_pulls(solver.sheet(5, 5), p, MAT)
    assert pulls.n_blocks == 3
    assert pulls.circumferential == pytest.approx([4 * A] * 3)
    assert pulls.n_cells.tolist() == [1, 1, 1]


def test_block_with_hole():
    # 3 x 3 ring, centre (2, 2) left as substrate: the middle ribbons cross the block twice
    p = np.zeros((5, 5), dtype=bool)
    p[1:4, 1:4] = True
    p[2, 2] = False
    L = _by_label(_cuts(p))
    assert L["X3"] == pytest.approx(5 * A + 4 * A)
    assert L["Y3"] == pytest.approx(5 * A + 4 * A)
    assert L["X2"] == pytest.approx(5 * A + 2 * A)
    pulls = block_pulls(solver.sheet(5, 5), p, MAT)
    assert pulls.n_blocks == 1
    assert pulls.circumferential == pytest.approx([(12 + 4) * A])  # outer and inner walls


def test_block_pulls_match_reference_and_ribbon_lengths():
    rng = np.random.default_rng(3)
    sheet = solver.sheet(8, 6)
    for _ in range(5):
        p = rng.random((8, 6)) < 0.35
        pulls = block_pulls(sheet, p, MAT)
        cuts = cut_list(sheet, p, MAT)
        ref = block_pulls_reference(p, A)
        fast = {(cuts.label[r], b + 1): t for r, b, t in zip(pulls.ribbon, pulls.block, pulls.take_up)}
        fast.update({("circ", b + 1): c for b, c in enumerate(pulls.circumferential)})
        assert fast.keys() == ref.keys()
        for k in ref:
            assert fast[k] == pytest.approx(ref[k])
        # per-block take-ups add up to each ribbon's take-up in the cut list
        total = np.bincount(pulls.ribbon, weights=pulls.take_up, minlength=len(cuts.label))
        assert total == pytest.approx(cuts.take_up)


# ------------------------------------------------------------------------------- files and scale


def _svg_path_bbox(elem):
    nums = []
    for path in elem.iter("{http://www.w3.org/2000/svg}path"):
        nums += [float(v) for v in re.findall(r"-?\d+(?:\.\d+)?(?:e-?\d+)?", path.get("d", ""))]
    xy = np.array(nums).reshape(-1, 2)
    return xy.min(axis=0), xy.max(axis=0)


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    p = np.zeros((6, 4), dtype=bool)
    p[1:3, 1] = True
    p[4, 2] = True
    out = tmp_path_factory.mktemp("fab")
    files = write_fabrication(sheet_design(p, name="scale test"), out)
    return p, files


def test_svg_parses_and_is_to_scale(written):
    p, files = written
    svgs = [f for f in files if f.suffix == ".svg"]
    assert len(svgs) >= 3
    for f in svgs:
        ET.parse(f)  # every page is well-formed XML
    root = ET.parse(svgs[0]).getroot()
    pt_per_mm = 72 / 25.4
    by_id = {e.get("id"): e for e in root.iter() if e.get("id")}
    lo, hi = _svg_path_bbox(by_id["sheet-outline"])
    size_mm = (hi - lo) / pt_per_mm
    assert size_mm[0] == pytest.approx(p.shape[0] * A, abs=0.05)  # x extent, M cells
    assert size_mm[1] == pytest.approx(p.shape[1] * A, abs=0.05)
    lo, hi = _svg_path_bbox(by_id["scale-bar"])
    assert (hi - lo)[0] / pt_per_mm == pytest.approx(50.0, abs=0.05)
    # page is A4 in pt
    assert float(root.get("width").rstrip("pt")) == pytest.approx(210 * pt_per_mm, abs=0.5)
    # both blocks numbered
    assert "block-1" in by_id and "block-2" in by_id and "block-3" not in by_id


def test_pdf_opens(written):
    _, files = written
    pdf = files[0].read_bytes()
    assert pdf.startswith(b"%PDF-") and pdf.rstrip().endswith(b"%%EOF")
    n_pages = len(re.findall(rb"/Type\s*/Page\b", pdf))
    assert n_pages == len([f for f in files if f.suffix == ".svg"])
    box = re.search(rb"/MediaBox\s*\[\s*0 0 ([\d.]+) ([\d.]+)\s*\]", pdf)
    assert float(box.group(1)) == pytest.approx(210 / 25.4 * 72, abs=0.5)


def test_big_sheet_tiles_at_one_to_one(tmp_path):
    p = np.zeros((22, 3), dtype=bool)
    p[5, 1] = True
    files = write_fabrication(sheet_design(p), tmp_path)
    root = ET.parse(files[2]).getroot()  # page 2: the first A4 tile of the grid
    width_mm = float(root.get("width").rstrip("pt")) * 25.4 / 72
    assert width_mm == pytest.approx(210.0) and 22 * A > width_mm  # an A4 page, the grid 1:1 across tiles
    by_id = {e.get("id"): e for e in root.iter() if e.get("id")}
    lo, hi = _svg_path_bbox(by_id["sheet-outline"])
    # 1:1 on the tile: the sheet's 3 cells across y (the x extent is cut at the page edge)
    assert (hi - lo)[1] * 25.4 / 72 == pytest.approx(3 * A, abs=0.05)


def test_write_fabrication_bad_folder(tmp_path):
    with pytest.raises(ValueError, match="does not exist"):
        write_fabrication(sheet_design(np.zeros((2, 2), bool)), tmp_path / "nope")


# ------------------------------------------------------------------------------- design file, CSV


def test_design_round_trip(tmp_path):
    p = _pattern(4, 3, [(0, 0), (2, 1)])
    (tmp_path / "t.stl").write_text("solid x\nendsolid x\n")
    from snagstudio.design_file import TargetRef

    d = sheet_design(
        p, material=MAT.replace(w=12.0), name="rt", end_allowance=7.5, target=TargetRef(tmp_path / "t.stl", 1000.0), preset="preview"
    )
    f = save_design(d, tmp_path / "d.json")
    data = json.loads(f.read_text())
    assert data["version"] == 1 and data["target"]["path"] == "t.stl"
    e = load_design(f)
    assert np.array_equal(e.pattern, p) and e.material.w == 12.0 and e.end_allowance == 7.5
    assert e.target.path == tmp_path / "t.stl" and e.target.scale == 1000.0 and e.preset == "preview"
    assert np.array_equal(read_any_pattern(f), p)


@pytest.mark.parametrize(
    "change, message",
    [
        (lambda d: d.update(version=99), "version 99"),
        (lambda d: d.update(format="x"), "'format'"),
        (lambda d: d.update(colour=1), "unknown key"),
        (lambda d: d["weave"].update(M=0), "weave.M"),
        (lambda d: d["weave"].update(kind="torus"), "weave.kind"),
        (lambda d: d["pattern"].update(rows=["#..", "..."]), "3 x 3|2 x 3|weave is"),
        (lambda d: d["pattern"].update(rows=["#x.", "...", "...", "..."]), "column 2"),
        (lambda d: d["material"].update(nu=0.7), "nu"),
        (lambda d: d["material"].update(colour=0.7), "unknown Material"),
        (lambda d: d["solver"].update(preset="fastest"), "preset"),
        (lambda d: d["fabrication"].update(end_allowance=-1), "end_allowance"),
        (lambda d: d.update(target={"path": "missing.stl"}), "does not exist"),
    ],
)
def test_design_errors_name_the_problem(tmp_path, change, message):
    d = sheet_design(_pattern(4, 3, [(1, 1)]))
    f = save_design(d, tmp_path / "d.json")
    data = json.loads(f.read_text())
    change(data)
    f.write_text(json.dumps(data))
    with pytest.raises(ValueError, match=message) as info:
        load_design(f)
    assert str(f) in str(info.value)


def test_design_not_json(tmp_path):
    f = tmp_path / "bad.json"
    f.write_text('{\n  "format": ,\n}')
    with pytest.raises(ValueError, match=r"line 2"):
        load_design(f)


def test_csv_round_trip_and_errors():
    p = _pattern(3, 4, [(0, 1), (2, 3)])
    text = format_pattern_csv(p)
    assert text.splitlines()[0] == "0,1,0,0"
    assert np.array_equal(parse_pattern_csv(text), p)
    with pytest.raises(ValueError, match="line 2, column 3"):
        parse_pattern_csv("0,0,0\n0,1,2\n", source="x.csv")
    with pytest.raises(ValueError, match="line 2 has 2 values"):
        parse_pattern_csv("0,0,0\n0,1\n")
    with pytest.raises(ValueError, match="empty"):
        parse_pattern_csv("\n\n")


def test_cli_export(tmp_path):
    import argparse

    from snagstudio import cmd_export

    (tmp_path / "p.txt").write_text("...\n.#.\n...\n")
    ap = argparse.ArgumentParser()
    cmd_export.register(ap.add_subparsers(dest="command"))
    args = ap.parse_args(["export", str(tmp_path / "p.txt"), "--out", str(tmp_path / "out"), "--end-allowance", "5", "--no-solve"])
    assert args.func(args) == 0
    out = tmp_path / "out"
    rows = (out / "cut-list.csv").read_text().splitlines()
    assert rows[2].startswith("X2,") and rows[2].endswith(f",{3 * A + 2 * A + 10:.3f},0")
    assert (out / "fabrication.pdf").exists() and (out / "pattern.csv").read_text() == "0,0,0\n0,1,0\n0,0,0\n"
    assert load_design(out / "design.json").end_allowance == 5.0
    with pytest.raises(ValueError, match="unknown shape format"):
        cmd_export._parse_formats("vtu,xyz")


def test_sheet_says_when_a_design_has_more_than_one_stable_shape():
    from snagstudio.fabrication import shape_numbers

    p = np.zeros((9, 9), dtype=bool)
    p[4, 4] = True  # symmetric: the path's symmetric state loses stability; two mirror-image rest shapes
    shape = solver.solve(p)
    line = [t for t in shape_numbers(shape) if t.startswith("multistable")]
    assert len(line) == 1 and "2 stable shapes" in line[0]
    margin = float(re.search(r"unstable by ([\d.e-]+) N mm", line[0]).group(1))
    assert margin == pytest.approx(solver.solve(p, stable=False).energy - shape.energy, rel=1e-2)
    q = p.copy()
    q[1, 6] = True  # no symmetry left: one rest shape, no line
    assert not [t for t in shape_numbers(solver.solve(q)) if t.startswith("multistable")]


def test_sheet_caption_names_the_edge_labels_the_grid_draws():
    """Page 1's caption says which ribbons the edge labels name: for every label family drawn on the
    grid, its range, the edge it is written at and the axis its ribbons run along, as the cut list has it."""
    import matplotlib

    matplotlib.use("Agg")
    from snagstudio.fabrication import sheet_figures

    M, N = 4, 3  # unequal, so X and Y ranges cannot be swapped unnoticed
    p = _pattern(M, N, [(1, 1)])
    page = sheet_figures(sheet_design(p))[0]
    grid = next(ax for ax in page.axes if ax.get_gid() == "pattern")
    drawn = {}
    for t in grid.texts:
        m = re.fullmatch(r"([A-Z])(\d+)", t.get_text())
        if m:
            drawn.setdefault(m.group(1), []).append((int(m.group(2)), t.get_position()))
    assert set(drawn) == {"X", "Y"}
    caption = " ".join(t.get_text() for t in page.texts if "x to the right" in t.get_text())
    cuts = _cuts(p)
    edge_of = {"left edge": lambda xy: xy[0] < 0, "below the grid": lambda xy: xy[1] < 0}
    for fam, labels in drawn.items():
        last = max(i for i, _ in labels)
        m = re.search(rf"{fam}1\.\.{fam}(\d+) \(([^)]*)\) run along ([xy])", caption)
        assert m, f"caption does not name the {fam} labels: {caption!r}"
        assert int(m.group(1)) == last == sum(str(lb).startswith(fam) for lb in cuts.label)
        assert all(edge_of[m.group(2)](xy) for _, xy in labels)
        # the cut list's family of those ribbons is the axis the caption names
        family = {cuts.family[r] for r in range(len(cuts.label)) if str(cuts.label[r]).startswith(fam)}
        assert family == {solver.model.ribbons.ALONG_X if m.group(3) == "x" else solver.model.ribbons.ALONG_Y}
