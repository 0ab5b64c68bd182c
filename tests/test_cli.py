"""`snagstudio solve` and the text pattern format."""

import json

import numpy as np
import pytest

from snagstudio.cli import main
from snagstudio.export import read_mesh
from snagstudio.patterns import format_pattern_text, parse_pattern_text, read_pattern


def test_text_pattern_rows_are_x_and_characters_are_y():
    p = parse_pattern_text("; comment\n\n..#\n...\n")
    assert p.shape == (2, 3) and p[0, 2] and p.sum() == 1
    assert (parse_pattern_text(format_pattern_text(p)) == p).all()


@pytest.mark.parametrize(
    "text, message",
    [
        ("..x\n...", "line 1, column 3"),
        ("...\n..\n", "line 2 has 2 cells"),
        ("; only a comment\n", "empty"),
    ],
)
def test_bad_text_patterns_are_named(text, message):
    with pytest.raises(ValueError, match=message):
        parse_pattern_text(text)


def test_unreadable_pattern_file_is_named(tmp_path):
    bad = tmp_path / "bad.txt"
    bad.write_bytes(b"\xff\xfe\x00")
    with pytest.raises(ValueError, match="bad.txt"):
        read_pattern(bad)


@pytest.mark.parametrize("suffix", [".npz", ".ply", ".obj", ".stl", ".vtu"])
def test_solve_command_writes_every_format(tmp_path, capsys, suffix):
    pat = tmp_path / "p.txt"
    pat.write_text(".....\n.....\n..#..\n.....\n.....\n")
    out = tmp_path / f"shape{suffix}"
    assert main(["solve", str(pat), "--out", str(out), "--preset", "preview"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["snag_cells"] == 1 and report["relative_residual"] <= 1e-5
    assert 0.0 < report["max_bar_strain"] < 0.04  # the paper's Mylar: small strains
    # the centre cell's symmetric state loses stability on the way: the report says it left it for a stable one
    assert report["stable"] is True and len(report["branch_switches"]) == 1
    sw = report["branch_switches"][0]
    assert 0.0 < sw["lambda"] < 1.0 and sw["energy_after_Nmm"] < sw["energy_before_Nmm"]
    if suffix != ".npz":
        v, f = read_mesh(out)
        assert len(v) > 0 and len(f) > 0 and np.isfinite(v).all()


def test_solve_command_material_options_change_the_shape(tmp_path, capsys):
    pat = tmp_path / "p.txt"
    pat.write_text(".....\n.....\n..#..\n.....\n.....\n")
    heights = []
    for t in ("0.1905", "0.4"):
        out = tmp_path / f"s{t}.npz"
        assert main(["solve", str(pat), "--out", str(out), "--t", t]) == 0
        capsys.readouterr()
        nodes = np.load(out)["nodes"]
        heights.append(np.ptp(nodes[:, 2]))
    assert abs(heights[0] - heights[1]) > 1e-3


def test_solve_command_errors_change_nothing(tmp_path, capsys):
    pat = tmp_path / "p.txt"
    pat.write_text("..#\n...\n")
    assert main(["solve", str(pat), "--out", str(tmp_path / "x.xyz")]) == 2
    assert "unknown suffix" in capsys.readouterr().err
    assert main(["solve", str(pat), "--out", str(tmp_path / "x.stl"), "--t", "-1"]) == 2
    assert "Material.t" in capsys.readouterr().err
    assert main(["solve", str(tmp_path / "missing.txt"), "--out", str(tmp_path / "x.stl")]) == 3
    assert list(tmp_path.iterdir()) == [pat]


def test_fabrication_texts_count_and_explain_the_totals():
    """Page 1's total is page 2's straight ribbons plus the circumferential ones, both say so; counts
    of one are singular; the weaving steps say how many pins."""
    from snagstudio.design_file import sheet_design
    from snagstudio.fabrication import weaving_steps, block_pulls, cut_list, sheet_figures

    d = sheet_design(parse_pattern_text(".....\n.....\n..#..\n.....\n....."), name="one")
    figs = sheet_figures(d)
    texts = "\n".join(t.get_text() for f in figs for t in f.texts)
    cuts, pulls = cut_list(d.weave, d.theta, d.material, d.end_allowance), block_pulls(d.weave, d.theta, d.material)
    straight, circ = cuts.length.sum(), pulls.circumferential.sum()
    assert circ > 0
    assert f"total ribbon to cut {straight + circ:.0f} mm: {straight:.0f} mm of 10 ribbons" in texts
    assert f"{circ:.0f} mm of 1 circumferential ribbon " in texts
    assert f"{straight + circ:.1f} mm (page 1)" in texts
    assert "snags: 1 cell in 1 block" in texts and "1 cells" not in texts
    steps = " ".join(weaving_steps(d, cuts, pulls))
    assert "20 pins for 10 ribbons" in steps


def test_large_sheet_tiles_onto_a4_pages_with_crop_marks():
    """A 40 x 30 sheet (420 x 315 mm) does not fit A4: page 1 is an A4 overview and the grid is drawn
    1:1 on 3 x 2 A4 tiles that cover it exactly, each with crop marks and a 50 mm scale check."""
    from snagstudio.design_file import sheet_design
    from snagstudio.fabrication import A4, MM_PER_INCH, SCALE_BAR_MM, TILE_MM, sheet_figures

    p = np.zeros((40, 30), bool)
    p[5, 5] = p[20, 20] = True
    figs = sheet_figures(sheet_design(p, name="big"))
    for f in figs:
        np.testing.assert_allclose(f.get_size_inches() * MM_PER_INCH, A4)
    assert "pages 2 to 7 (3 x 2 A4 tiles)" in figs[0].texts[1].get_text()
    tiles = figs[1:7]
    covered = 0.0
    for k, f in enumerate(tiles):
        grid = next(ax for ax in f.axes if (ax.get_gid() or "").startswith("tile-"))
        (x0, x1), (y0, y1) = grid.get_xlim(), grid.get_ylim()
        # drawn 1:1: the axes' paper size in mm equals its data range in mm
        box = grid.get_position()
        np.testing.assert_allclose([box.width * A4[0], box.height * A4[1]], [x1 - x0, y1 - y0], atol=1e-6)
        assert x1 - x0 <= TILE_MM[0] + 1e-9 and y1 - y0 <= TILE_MM[1] + 1e-9
        covered += (x1 - x0) * (y1 - y0)
        page = next(ax for ax in f.axes if ax.get_gid() == "crop-marks")
        assert len(page.collections[0].get_segments()) == 8
        assert f"{SCALE_BAR_MM:.0f} mm" in " ".join(t.get_text() for t in page.texts)
    np.testing.assert_allclose(covered, 40 * 10.5 * 30 * 10.5)
    assert "Ribbon cut list" in figs[7].texts[0].get_text()
    # a sheet that fits one page has no tiles and says print at 100 %
    small = sheet_figures(sheet_design(p[:10, :10], name="small"))
    assert "Print at 100 %" in small[0].texts[1].get_text() and "tile" not in small[1].texts[0].get_text()


def testweaving_steps_say_reference_cell_pull_direction_joins_and_pins():
    import solver

    from snagstudio.design_file import Design, sheet_design
    from snagstudio.fabrication import weaving_steps, block_pulls, cut_list

    def steps(d):
        cuts, pulls = cut_list(d.weave, d.theta, d.material, d.end_allowance), block_pulls(d.weave, d.theta, d.material)
        return " ".join(" ".join(weaving_steps(d, cuts, pulls)).split()), cuts, pulls  # unwrapped

    text, _, pulls = steps(sheet_design(parse_pattern_text(".....\n.....\n..#..\n.....\n....."), name="one"))
    assert "at X1 x Y1 (lower left) Y1 goes over X1" in text
    assert "toward +z" in text and f"({2 * len(pulls.ribbon)} pins)" in text
    assert "walls are one pitch 10.5 mm high" in text and "alternately outside and inside" in text
    # the rest shape's snag tops are on +z, as the step says
    shape = solver.solve(parse_pattern_text(".....\n.....\n..#..\n.....\n....."), preset="preview")
    kind = np.asarray(shape.node_kind)
    assert shape.nodes[kind == 1, 2].mean() > shape.nodes[kind == 0, 2].max()
    th = np.zeros(27, bool)
    th[4] = True
    text, cuts, _ = steps(Design(weave_spec={"kind": "cone", "n": 3}, theta=th, material=solver.Material()))
    n_open = int((~np.asarray(cuts.closed, bool)).sum())
    assert "Faces join at folds" in text and "Pin the weave" in text
    assert (f"{2 * n_open} split pins" in text) if n_open else ("no open ribbon ends" in text)


def test_main_returns_the_exit_code_of_a_bad_option_and_of_help(capsys, tmp_path, monkeypatch):
    """``main(argv)`` returns the code the process exits with for an argparse error as for an error found
    while running (no SystemExit to catch), with argparse's one-line message on stderr; ``--help`` and
    ``--version`` print and return 0."""
    monkeypatch.chdir(tmp_path)
    assert main(["solve", "p.txt", "--out", "x.ply", "--no-such-option"]) == 2
    err = capsys.readouterr().err
    # named by the command it was given to, whose --help lists what it takes
    assert err == "snagstudio solve: error: unrecognized arguments: --no-such-option (see snagstudio solve --help)\n"
    assert main(["--no-such-option"]) == 2
    assert capsys.readouterr().err.startswith("snagstudio: error: unrecognized arguments: --no-such-option")
    assert main(["no-such-command"]) == 2
    assert "no-such-command" in capsys.readouterr().err
    assert main(["solve"]) == 2  # a required argument missing
    assert "required: pattern, --out" in capsys.readouterr().err
    assert main(["--help"]) == 0
    assert "usage: snagstudio" in capsys.readouterr().out
    assert main(["export", "--help"]) == 0
    assert "--out DIR" in capsys.readouterr().out
    assert main(["--version"]) == 0
    assert capsys.readouterr().out.startswith("snagstudio ")


def test_the_process_exit_codes_of_argparse_errors_and_help_are_unchanged(tmp_path):
    """``python -m snagstudio`` still exits 2 on a bad option and 0 after --help."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[1]))
    run = [sys.executable, "-m", "snagstudio"]
    bad = [*run, "solve", "p.txt", "--out", "x.ply", "--no-such-option"]
    res = subprocess.run(bad, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120)
    assert res.returncode == 2 and "--no-such-option" in res.stderr and "Traceback" not in res.stderr
    res = subprocess.run([*run, "solve", "--help"], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120)
    assert res.returncode == 0 and "usage:" in res.stdout and not res.stderr
