"""Unit tests of the web app's state logic and its in-process server (no browser)."""

from __future__ import annotations

import json
import threading
import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from snagstudio.app import scene as sc
from snagstudio.app.solving import SolveWorker, trivial_rest_shape
from snagstudio.app.state import (
    Autosaver,
    Design,
    DesignState,
    apply_paint,
    default_design,
    design_from_json,
    design_to_json,
    line_cells,
    line_cells_reference,
    load_design,
    mirror_cells,
    rectangle_cells,
    resize_pattern,
    save_design,
)
from solver.material import Material

cell = st.tuples(st.integers(-20, 20), st.integers(-20, 20))


# ------------------------------------------------------------------ painting kernels
@settings(max_examples=200, deadline=None)
@given(cell, cell)
def test_line_matches_reference(a, b):
    np.testing.assert_array_equal(line_cells(a, b), line_cells_reference(a, b))


def test_line_endpoints_and_connectivity():
    c = line_cells((0, 0), (3, 7))
    assert tuple(c[0]) == (0, 0) and tuple(c[-1]) == (3, 7)
    assert len(c) == 8
    assert np.abs(np.diff(c, axis=0)).max() == 1  # 8-connected: no gaps


def test_rectangle_cells_any_corner_order():
    r = rectangle_cells((3, 1), (1, 2))
    assert sorted(map(tuple, r)) == [(1, 1), (1, 2), (2, 1), (2, 2), (3, 1), (3, 2)]


def test_mirror_cells():
    np.testing.assert_array_equal(mirror_cells([(0, 1)], (5, 4), "x"), [[0, 1], [4, 1]])
    np.testing.assert_array_equal(mirror_cells([(0, 1)], (5, 4), "y"), [[0, 1], [0, 2]])
    assert len(mirror_cells([(0, 1)], (5, 4), "xy")) == 4
    assert len(mirror_cells([(2, 1)], (5, 4), "x")) == 1  # on the mirror line: its own image
    with pytest.raises(ValueError, match="mirror"):
        mirror_cells([(0, 0)], (3, 3), "z")
    with pytest.raises(ValueError, match=r"cell \(5, 0\)"):
        mirror_cells([(5, 0)], (5, 4), "none")


def test_apply_paint_toggle_is_once_per_cell():
    p = np.zeros((3, 3), bool)
    out = apply_paint(p, [(1, 1), (1, 1)], None)
    assert out[1, 1] and out.sum() == 1 and not p.any()  # input unchanged


def test_resize_keeps_centre():
    p = np.zeros((9, 9), bool)
    p[4, 4] = True
    assert resize_pattern(p, 7, 7)[3, 3]
    assert resize_pattern(p, 11, 11)[5, 5]
    with pytest.raises(ValueError, match="sheet size M"):
        resize_pattern(p, 0, 5)


# ------------------------------------------------------------------ state, undo/redo
def test_toggle_undo_redo():
    s = DesignState()
    before = s.design.pattern.copy()
    assert s.toggle(0, 0)
    assert s.design.pattern[0, 0]
    assert s.undo() and np.array_equal(s.design.pattern, before)
    assert s.redo() and s.design.pattern[0, 0]
    assert not s.redo()


def test_new_edit_clears_redo():
    s = DesignState()
    s.toggle(0, 0)
    s.undo()
    s.toggle(1, 1)
    assert not s.can_redo()


def test_no_op_edit_is_not_an_undo_step():
    s = DesignState()
    assert not s.paint([(4, 4)], True)  # the default centre snag is already there
    assert not s.can_undo()


def test_mirror_toggle_keeps_symmetry():
    s = DesignState()
    s.clear()
    s.toggle(1, 2, mirror="xy")
    p = s.design.pattern
    assert p.sum() == 4
    np.testing.assert_array_equal(p, p[::-1, :])
    np.testing.assert_array_equal(p, p[:, ::-1])


def test_stroke_is_one_undo_step():
    s = DesignState()
    s.clear()
    n_undo = len(s._undo)
    s.begin_stroke()
    for k in range(5):
        s.paint([(k, 0)], True)
    assert not s.undo()  # no undo in the middle of a stroke
    s.end_stroke()
    assert len(s._undo) == n_undo + 1
    assert s.design.pattern[:5, 0].all()
    s.undo()
    assert not s.design.pattern.any()


def test_clear_invert_rectangle_line():
    s = DesignState()
    s.clear()
    assert not s.design.pattern.any()
    s.invert()
    assert s.design.pattern.all()
    s.clear()
    s.rectangle((1, 1), (2, 3))
    assert s.design.pattern.sum() == 6
    s.clear()
    s.line((0, 0), (8, 8))
    np.testing.assert_array_equal(s.design.pattern, np.eye(9, dtype=bool))


def test_listeners_get_every_commit_and_versions_grow():
    s = DesignState()
    seen = []
    s.listeners.append(lambda d, why: seen.append((why, s.version)))
    s.toggle(0, 0)
    s.undo()
    s.set_size(5, 6)
    assert [w for w, _ in seen] == ["toggle", "undo", "size"]
    assert [v for _, v in seen] == [1, 2, 3]
    assert s.design.shape == (5, 6)


def test_bad_edits_change_nothing():
    s = DesignState()
    before = s.design
    with pytest.raises(ValueError):
        s.paint([(9, 0)], True)
    with pytest.raises(ValueError):
        s.set_size(0, 3)
    with pytest.raises(ValueError):
        s.set_pattern(np.zeros((3, 3)))
    assert s.design is before and s.version == 0


def test_state_is_safe_under_threads():
    s = DesignState()
    s.clear()

    def paint(row):
        for j in range(9):
            s.toggle(row, j)

    threads = [threading.Thread(target=paint, args=(r,)) for r in range(9)]
    [t.start() for t in threads]
    [t.join() for t in threads]
    assert s.design.pattern.all() and s.version == 82


# ------------------------------------------------------------------ save / load / autosave
def test_json_round_trip_identical(tmp_path):
    p = np.zeros((5, 7), bool)
    p[1, 2] = p[3, 3] = True
    d = Design(pattern=p, material=Material(t=0.254, E=2800.0))
    path = tmp_path / "d.json"
    save_design(path, d)
    back = load_design(path)
    assert back.shape == (5, 7) and np.array_equal(back.pattern, p) and back.material == d.material
    # second trip gives the same file byte for byte
    assert design_to_json(back) == path.read_text()
    data = json.loads(path.read_text())
    assert data["format"] == "snagstudio-design" and data["weave"]["M"] == 5


def test_json_errors_name_the_problem():
    with pytest.raises(ValueError, match="up.json"):
        design_from_json(b"{not json", source="up.json")
    good = json.loads(design_to_json(default_design()))
    good["pattern"]["rows"][0] = "..x......"
    with pytest.raises(ValueError, match="x"):
        design_from_json(json.dumps(good), source="bad.json")


def test_autosave_writes_atomically_and_only_when_dirty(tmp_path, monkeypatch):
    s = DesignState()
    path = tmp_path / "auto" / "autosave.json"
    a = Autosaver(s, path)
    s.listeners.append(a.mark)
    assert not a.flush()  # nothing changed yet
    s.toggle(0, 0)
    assert a.flush() and a.writes == 1
    assert load_design(path).pattern[0, 0]
    assert not a.flush()
    # a failing write (disk full) keeps the old file whole and retries later
    import snagstudio.patterns as pat

    real_replace = pat.os.replace

    def boom(src, dst):
        raise OSError("disk full")

    monkeypatch.setattr(pat.os, "replace", boom)
    s.toggle(1, 1)
    assert not a.flush() and "disk full" in a.last_error
    assert not load_design(path).pattern[1, 1]
    monkeypatch.setattr(pat.os, "replace", real_replace)
    assert a.flush() and load_design(path).pattern[1, 1]
    assert [f.name for f in path.parent.iterdir()] == ["autosave.json"]  # no temp files left


def test_autosave_thread(tmp_path):
    s = DesignState()
    a = Autosaver(s, tmp_path / "a.json", interval=0.05)
    s.listeners.append(a.mark)
    a.start()
    try:
        s.toggle(2, 2)
        t_end = time.monotonic() + 5
        while a.writes == 0 and time.monotonic() < t_end:
            time.sleep(0.02)
    finally:
        a.stop()
    assert load_design(tmp_path / "a.json").pattern[2, 2]


# ------------------------------------------------------------------ scene arrays
@settings(max_examples=60, deadline=None)
@given(st.integers(1, 7), st.integers(1, 7), st.integers(0, 2**31 - 1))
def test_block_outline_matches_reference(M, N, seed):
    from solver.snags import snag_blocks
    from solver.weave import sheet

    p = np.random.default_rng(seed).random((M, N)) < 0.4
    block = snag_blocks(sheet(M, N), p)[0].reshape(M, N)
    np.testing.assert_array_equal(sc.block_outline_segments(block), sc.block_outline_segments_reference(block))


def test_block_labels_sit_on_their_block():
    block = -np.ones((5, 5), int)
    block[0, 0:3] = 0
    block[1:4, 0] = 0  # an L: its centroid is off the block
    block[4, 4] = 1
    pos = sc.block_label_positions(block, 2)
    for k, (x, y) in enumerate(pos):
        assert block[int(x), int(y)] == k


def test_board_ray_pick():
    lay = sc.Layout.for_sheet(9, 9, 10.5)
    for (i, j) in [(0, 0), (4, 4), (8, 2)]:
        c = lay.cell_centres()[i * 9 + j]
        origin = c + np.array([0.3, -1.0, 2.0])
        assert lay.board_cell_from_ray(origin, c - origin) == (i, j)
    assert lay.board_cell_from_ray((5.0, 5.0, 1.0), (0, 0, -1)) is None


def test_standin_shape_and_surface_pick():
    d = default_design()
    shape = trivial_rest_shape(d)
    assert len(shape.triangles) == 4 * len(shape.trivial.quads)
    lay = sc.Layout.for_sheet(9, 9, d.material.a)
    s, off = lay.surface_transform(shape.nodes, shape.node_kind)
    top = shape.nodes[shape.triangles[shape.triangle_kind == 1]].mean(axis=(0, 1))
    hit = s * top + off
    assert sc.pick_surface_cell(shape, s, off, hit + [0, 0, 1.0], (0, 0, -1)) == 4 * 9 + 4
    assert sc.pick_surface_cell(shape, s, off, hit + [5.0, 0, 1.0], (0, 0, -1)) is None


# ------------------------------------------------------------------ worker
def test_worker_newest_edit_wins_and_final_follows():
    calls, results = [], []
    gate = threading.Event()

    def slow_solve(design, preset, should_stop):
        calls.append((int(design.pattern.sum()), preset))
        if len(calls) == 1:
            gate.wait(5)  # hold the first solve while more edits arrive
        return trivial_rest_shape(design)

    w = SolveWorker(results.append, solve=slow_solve, idle_seconds=0.05)
    w.start()
    try:
        s = DesignState()
        s.clear()
        w.submit(s.design, 0)
        time.sleep(0.1)
        for k in range(1, 4):
            s.toggle(0, k)
            w.submit(s.design, k)
        gate.set()
        assert w.wait_idle(10)
    finally:
        w.stop()
    # first solve abandoned, edits 1 and 2 never started, edit 3 preview then final
    assert calls == [(0, "preview"), (3, "preview"), (3, "final")]
    assert [(r.version, r.preset) for r in results] == [(3, "preview"), (3, "final")]
    assert w.abandoned == 1


def test_worker_failure_is_reported_not_fatal():
    results = []

    def solve(design, preset, should_stop):
        if design.pattern[0, 0]:
            raise RuntimeError("no convergence")
        return trivial_rest_shape(design)

    w = SolveWorker(results.append, solve=solve, idle_seconds=0.01)
    w.start()
    try:
        s = DesignState()
        s.toggle(0, 0)
        w.submit(s.design, 1)
        assert w.wait_idle(5)
        s.toggle(0, 0)
        w.submit(s.design, 2)
        assert w.wait_idle(5)
    finally:
        w.stop()
    assert "no convergence" in results[0].error and results[0].shape is None
    assert results[-1].error is None and results[-1].version == 2


# ------------------------------------------------------------------ in-process server (no browser)
@pytest.fixture
def app(tmp_path):
    pytest.importorskip("viser")
    from snagstudio.app.server import SnagStudioApp

    a = SnagStudioApp(port=0, autosave_path=tmp_path / "auto.json", shadows=False, idle_seconds=0.05,
                      solve=lambda d, preset, stop: trivial_rest_shape(d)).start()
    yield a
    a.stop()


def test_server_click_updates_board_and_surface(app):
    assert app.worker.wait_idle(10)
    n_before = len(app.shape.nodes)
    colours_before = np.array(app.board.batched_colors)
    app.click_cell(0, 0)
    assert not np.array_equal(np.array(app.board.batched_colors), colours_before)
    assert app.worker.wait_idle(10)
    assert len(app.shape.nodes) > n_before
    assert len(app._surface["top"].faces) == 8  # 2 snag cells x 4 triangles
    app.autosaver.flush()
    assert load_design(app.autosaver.path).pattern[0, 0]


def test_server_tools_and_bad_upload(app):
    app.state.clear()
    app.tool.value = "Rectangle"
    assert not app.click_cell(1, 1)  # first corner
    assert app.click_cell(2, 3)
    assert app.state.design.pattern.sum() == 6
    before = app.state.design
    with pytest.raises(ValueError, match="big.json"):
        app.load_design_bytes("big.json", b" " * (2 << 20))
    with pytest.raises(ValueError, match="bad.json"):
        app.load_design_bytes("bad.json", b"[1, 2]")
    assert app.state.design is before
    app.load_design_bytes("ok.json", design_to_json(default_design()).encode())
    assert app.state.design.pattern.sum() == 1


def test_server_drag_paints_one_stroke(app):
    app.state.clear()
    app.tool.value = "Toggle"
    n_undo = len(app.state._undo)
    app.drag_cell(7, "start", (0, 0))
    app.drag_cell(7, "update", (0, 4))
    app.drag_cell(7, "end", None)
    assert app.state.design.pattern[0, :5].all() and app.state.design.pattern.sum() == 5
    assert len(app.state._undo) == n_undo + 1


def test_server_callback_errors_become_notifications(app):
    calls = []
    app.notify = lambda title, body, client=None, **kw: calls.append((title, body))
    wrapped = app._guard(lambda ev: 1 / 0)
    wrapped(None)  # must not raise
    assert calls and calls[0][0] == "Error"


def test_server_exports(app):
    assert app.worker.wait_idle(10)
    stl = app.export_rest_shape("stl")
    assert len(stl) == 84 + 50 * len(app.shape.triangles)  # binary STL size
    with pytest.raises(ValueError, match="format"):
        app.export_rest_shape("dwg")
