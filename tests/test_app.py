"""Unit tests of the web app's state logic and its in-process server (no browser)."""

from __future__ import annotations

import json
import re
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from app_oracles import (
    block_outline_segments_reference,
    colormap_rgba_reference,
    line_cells_reference,
    mirror_ids_reference,
)
from hypothesis import given, settings
from hypothesis import strategies as st

from snagstudio.app import scene as sc
from snagstudio.app.autosave import Autosaver
from snagstudio.app.design import Design, default_design, design_from_json, design_to_json, load_design, save_design
from snagstudio.app.painting import (
    apply_paint,
    line_cells,
    mirror_cells,
    rectangle_cells,
    resize_pattern,
)
from snagstudio.app.solving import SolveWorker, trivial_rest_shape
from snagstudio.app.state import DesignState
from solver.model.material import Material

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
    d = Design.sheet(p, material=Material(t=0.254, E=2800.0))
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
    from solver.model.snags import snag_blocks
    from solver.model.weave import sheet

    p = np.random.default_rng(seed).random((M, N)) < 0.4
    block = snag_blocks(sheet(M, N), p)[0].reshape(M, N)
    np.testing.assert_array_equal(sc.block_outline_segments(block), block_outline_segments_reference(block))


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
    for i, j in [(0, 0), (4, 4), (8, 2)]:
        c = lay.cell_centres()[i * 9 + j]
        origin = c + np.array([0.3, -1.0, 2.0])
        assert lay.board_cell_from_ray(origin, c - origin) == i * 9 + j  # the cell id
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

    a = SnagStudioApp(
        port=0, autosave_path=tmp_path / "auto.json", shadows=False, idle_seconds=0.05, solve=lambda d, preset, stop: trivial_rest_shape(d)
    ).start()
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


def test_error_notifications_stay_few_and_distinct(app):
    # errors stay until closed and sit over the top-left of the view, where the board is: a client keeps the
    # newest two open, and the same error again replaces its earlier copy instead of stacking
    from snagstudio.app.server import STICKY_KEPT

    class Handle:
        def __init__(self, log, text):
            self.log, self.text, self.open = log, text, True

        def remove(self):
            self.open = False

    class Client:
        client_id = 991

        def __init__(self):
            self.shown = []

        def add_notification(self, title, body, auto_close_seconds=None, color=None):
            h = Handle(self, (title, body, auto_close_seconds))
            self.shown.append(h)
            return h

    c = Client()
    for k in range(5):
        app.notify("Not done", f"bad value {k}", client=c, color="red", seconds=None)
    app.notify("Not done", "bad value 3", client=c, color="red", seconds=None)  # again
    app.notify("Saved", "fine", client=c, seconds=3.0)  # closes by itself: not counted
    still = [h.text[:2] for h in c.shown if h.open]
    assert STICKY_KEPT == 2 and still == [("Not done", "bad value 4"), ("Not done", "bad value 3"), ("Saved", "fine")]
    assert len(c.shown) == 7


def test_server_exports(app):
    assert app.worker.wait_idle(10)
    stl = app.export_rest_shape("stl")
    assert len(stl) == 84 + 50 * len(app.shape.triangles)  # binary STL size
    with pytest.raises(ValueError, match="format"):
        app.export_rest_shape("dwg")


# ------------------------------------------------------------------ target overlay (no viser)
from snagstudio.app import overlay as ov  # noqa: E402


@settings(max_examples=40, deadline=None)
@given(st.lists(st.floats(-1.0, 3.0, allow_nan=False), min_size=1, max_size=50), st.floats(0.01, 2.5))
def test_colormap_matches_reference(values, vmax):
    np.testing.assert_array_equal(ov.colormap_rgba(values, vmax), colormap_rgba_reference(values, vmax))


def test_colormap_ends_and_srgb():
    c = ov.colormap_rgba([0.0, 5.0, 10.0, 20.0], 10.0)
    assert c.shape == (4, 4) and c.dtype == np.uint8
    assert np.array_equal(c[2], c[3])  # clipped above vmax
    assert not np.array_equal(c[0], c[2])
    lin = ov.srgb_to_linear(np.array([[0, 255, 188, 77]], np.uint8))
    assert lin[0, 0] == 0 and lin[0, 1] == 255 and abs(int(lin[0, 2]) - 128) <= 1 and lin[0, 3] == 77
    with pytest.raises(ValueError, match="maximum"):
        ov.colormap_rgba([1.0], 0.0)


def test_registered_pose_puts_the_target_under_the_shape():
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(3)
    R = Rotation.random(random_state=4).as_matrix()
    t = rng.normal(size=3) * 40
    x = rng.normal(size=(20, 3)) * 30  # rest-shape frame, mm
    y = x @ R.T + t  # registered target frame
    s, off = 0.0123, np.array([0.15, -0.2, 0.05])
    wxyz, pos = ov.registered_pose(R, t, s, off)
    # three.js: world = position + rotate(scale * local)
    np.testing.assert_allclose(pos + ov.quaternion_apply(wxyz, s * y), s * x + off, atol=1e-12)


def test_target_upload_checks_name_the_file():
    with pytest.raises(ValueError, match="scan.dwg"):
        ov.check_target_upload("scan.dwg", b"x")
    with pytest.raises(ValueError, match="empty.stl.*empty"):
        ov.check_target_upload("empty.stl", b"")
    with pytest.raises(ValueError, match="big.ply.*limit"):
        ov.check_target_upload("big.ply", b"x" * 11, limit=10)
    assert ov.check_target_upload("Calf.STL", b"x") == ".stl"
    name = ov.safe_file_name("../../etc/pass wd.obj", b"abc")
    assert "/" not in name and name.endswith(".obj") and name.startswith("pass_wd-")


def test_shipped_targets_and_default():
    t = ov.shipped_targets()
    if not t:
        pytest.skip("assets/targets not present")
    assert t[ov.DEFAULT_TARGET].kind == "patch"
    assert {x.kind for x in t.values()} >= {"patch", "scan", "analytic"}
    d = default_design()
    assert d.target == ov.target_ref(t[ov.DEFAULT_TARGET].path)
    assert default_design(target=False).target is None


def test_pick_mesh_point():
    V = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], float)
    F = np.array([[0, 1, 2], [0, 2, 3]])
    np.testing.assert_allclose(ov.pick_mesh_point(V, F, (0.3, 0.6, 2.0), (0, 0, -1)), [0.3, 0.6, 0.0], atol=1e-12)
    assert ov.pick_mesh_point(V, F, (3.0, 3.0, 2.0), (0, 0, -1)) is None


@pytest.fixture(scope="module")
def small_target():
    from solver.geometry.targets import sphere_cap

    return sphere_cap(60.0, size=31.5, resolution=9)  # a 3 x 3 sheet's size


def test_overlay_matches_the_core_fitness(small_target):
    import solver
    from solver.design.fitness import SnagFitness
    from solver.model.ribbons import mean_ribbon_length
    from solver.geometry.smooth import smoothed_surface

    p = np.zeros((3, 3), bool)
    p[1, 1] = True
    shape = solver.solve(p, preset="final")
    o = ov.compute_overlay(shape, small_target, lam=0.3)
    sub = smoothed_surface(shape)
    assert o.nodes.shape == sub.nodes.shape and len(o.distance) == len(sub.nodes)
    L = mean_ribbon_length(shape.weave, shape.theta, shape.material)
    np.testing.assert_allclose(o.normalized, o.distance / L)
    assert o.hausdorff == pytest.approx(o.distance.max()) and o.rms == pytest.approx(np.sqrt(np.mean(o.distance**2)))
    # the app's number is the GA's number (paper eq. 3) for the same pattern
    ev = SnagFitness(small_target, None, shape.weave, lam=0.3).evaluate(shape.theta)
    assert o.fitness == pytest.approx(ev.value, rel=1e-9)
    assert o.n_snags == 1
    md = ov.overlay_markdown(o, "cap")
    assert "RMS" in md and f"{o.fitness:.4g}" in md


# ------------------------------------------------------------------ target tab, GA tab (in-process server)
def _wait_all(app, timeout=30):
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        if app.worker.wait_idle(timeout) and app.overlay_worker.wait_idle(timeout) and app.worker.idle():
            return True
    return False


def test_server_opens_with_the_calf_target_and_shows_the_overlay(app):
    if not ov.shipped_targets():
        pytest.skip("assets/targets not present")
    assert _wait_all(app)
    assert app.target_dd.value == ov.DEFAULT_TARGET and app.target.name == ov.DEFAULT_TARGET
    o = app.overlay
    assert o is not None and app._overlay_for[0] is app.shape
    kinds = np.asarray(app.shape.triangle_kind)
    n_sub = len(np.unique(np.asarray(app.shape.triangles)[kinds == 0]))
    assert len(o.nodes) == len(o.normalized) == n_sub
    assert app._overlay_handle is not None and app.legend_html.visible
    assert "RMS" in app.target_md.content and "fitness" in app.target_md.content
    assert not app._surface["substrate"].visible  # the colormap is drawn in its place
    through = app._target_handle["through the shape"]
    assert through.visible and not app._target_handle["beside the shape"].visible
    app.target_view.value = "beside the shape"
    app.overlay_worker.request()
    assert _wait_all(app)
    assert app._target_handle["beside the shape"].visible and not through.visible
    np.testing.assert_allclose(np.asarray(app._target_handle["beside the shape"].position) - through.position, ov.BESIDE_OFFSET, atol=1e-9)


def test_server_does_no_deviation_work_without_a_target(app, monkeypatch):
    calls = []
    real = ov.compute_overlay
    monkeypatch.setattr(ov, "compute_overlay", lambda *a, **k: calls.append(1) or real(*a, **k))
    app.select_target("(none)")
    assert _wait_all(app)
    assert app.target is None and app.overlay is None and not app.legend_html.visible
    assert app._surface["substrate"].visible
    calls.clear()
    app.click_cell(0, 0)
    assert _wait_all(app)
    time.sleep(0.1)
    assert _wait_all(app)
    assert calls == [] and app.overlay is None


def _ply_bytes(target) -> bytes:
    import trimesh

    return trimesh.Trimesh(target.vertices, target.faces, process=False).export(file_type="ply")


def test_server_target_upload(app, small_target, monkeypatch):
    import snagstudio.app.tabs.target as srv

    assert _wait_all(app)
    before = app.state.design
    for name, data, msg in (
        ("junk.stl", b"solid nothing here\nendsolid\n", "junk.stl"),
        ("notes.txt", b"hello", "notes.txt"),
        ("broken.ply", b"ply\nformat ascii 1.0\nelement vertex 3\nend_header\n1 2\n", "broken.ply"),
    ):
        with pytest.raises(ValueError, match=msg):
            app.load_target_bytes(name, data)
    monkeypatch.setattr(srv, "TARGET_UPLOAD_LIMIT", 100)
    with pytest.raises(ValueError, match="limit"):
        app.load_target_bytes("cap.ply", _ply_bytes(small_target))
    monkeypatch.undo()
    assert app.state.design is before
    assert not list((app.work_dir / "targets").glob("*"))  # nothing kept of the rejected files
    ref = app.load_target_bytes("cap.ply", _ply_bytes(small_target))
    assert app.state.design.target == ref and ref.path.is_file()
    assert _wait_all(app)
    assert app.target_dd.value == "(uploaded or cut)"
    assert app.target is not None and app.target.n_faces == small_target.n_faces
    assert app.overlay is not None and app._overlay_for[1] == ov.ref_key(ref)
    assert app.state.undo()  # the target change is one undo step
    assert app.state.design.target == before.target


def test_server_cut_patch_by_clicking_the_scan(app):
    if "openlimb_skin" not in ov.shipped_targets():
        pytest.skip("assets/targets not present")
    app.select_target("openlimb_skin")
    assert _wait_all(app)
    assert app.cut_mode and app._scan_handle is not None
    assert not any(h.visible for h in app._surface.values())
    s, pos = app._scan_xf
    v = app.target.vertices[np.argmax(app.target.vertices[:, 2])]  # the top rim: a ray from above hits it
    hit_scene = s * v + pos
    p = app.scan_point_from_ray(hit_scene + [0, 0, 0.5], (0, 0, -1))
    assert p is not None and np.linalg.norm(p - v) < 5.0
    ref = app.cut_patch_at(app.target.closest(app.target.centroid[None])[1][0])
    assert not app.cut_mode and app.state.design.target == ref and ref.path.is_file()
    assert _wait_all(app)
    assert app.target.area == pytest.approx(app.patch_size() ** 2, rel=0.3)
    assert app.overlay is not None


def test_the_inverse_tab_opens_with_the_librarys_method_and_offers_the_papers_ga(app):
    from snagstudio.app.tabs.inverse import DEFAULT_BUDGET
    from solver.design.fitness import DEFAULT_LAMBDA
    from solver.design.state import GAOptions
    from solver.design.search import DEFAULT_METHOD, SearchOptions

    s = app.run_settings()
    assert s["method"] == DEFAULT_METHOD and s["options"] == SearchOptions(method=DEFAULT_METHOD, seed=0)
    assert s["max_solves"] == DEFAULT_BUDGET and s["lam"] == DEFAULT_LAMBDA and s["workers"] == 0
    app.ga_method.value = "paper-ga"
    s = app.run_settings()
    assert s["options"] == GAOptions().replace(seed=s["options"].seed)  # the paper's settings, unchanged
    assert s["max_solves"] is None  # no budget: the paper's GA ends by its generations
    app.ga_inputs["elites"].value = 200
    with pytest.raises(ValueError, match="elite_count"):
        app.run_settings()
    app.ga_inputs["elites"].value = 10
    app.ga_inputs["lam"].value = -1.0
    with pytest.raises(ValueError, match="λ"):
        app.run_settings()
    app.ga_inputs["lam"].value = 0.3
    app.ga_method.value = "descent"
    assert app.run_settings()["max_solves"] == DEFAULT_BUDGET  # the budget comes back with the method that needs it
    app.ga_inputs["max_solves"].value = 0
    with pytest.raises(ValueError, match="budget"):
        app.run_settings()
    app.ga_inputs["max_solves"].value = -5
    with pytest.raises(ValueError, match="whole number >= 0"):
        app.run_settings()


def _small_ga_app(app, small_target, tmp_path):
    from snagstudio.targets import save_mesh

    path = tmp_path / "cap.ply"
    save_mesh(path, small_target.vertices, small_target.faces)
    app.state.set_size(3, 3)
    app.state.set_target(ov.target_ref(path))
    app.ga_method.value = "paper-ga"
    for k, v in dict(population=4, generations=1, elites=1, workers=1, seed=2, max_solves=0).items():
        app.ga_inputs[k].value = v
    assert _wait_all(app)


def test_server_ga_run_and_apply(app, small_target, tmp_path):
    _small_ga_app(app, small_target, tmp_path)
    app.ga_inputs["elites"].value = 5
    with pytest.raises(ValueError, match="elite"):
        app.start_ga()
    app.ga_inputs["elites"].value = 1
    out = app.start_ga()
    assert app.ga.wait(120)
    st = app.ga.status()
    assert st.error is None and st.reason.startswith("maximum number of generations")
    assert st.generation == 1 and st.progress == 100.0 and app.ga_progress.value == 100.0
    assert (out / "checkpoint.npz").is_file() and (out / "best.txt").is_file()
    x, best = app.ga_plot.data  # best L against solves
    assert list(x) == st.history["evaluations"] and x[-1] == st.solves > 0 and np.all(np.diff(best) <= 0)
    assert st.pattern.shape == (3, 3) and st.fitness == pytest.approx(min(app.ga.last_result.ga.state.cache.values()), rel=1e-6)
    assert app.ga_best_worker.wait_idle(30) and app.ga_best_shape is not None
    assert app._ga_best_handle is not None
    app.state.set_pattern(~st.pattern)
    app.apply_ga_best()
    assert np.array_equal(app.state.design.pattern, st.pattern)
    app.state.set_size(4, 4)
    with pytest.raises(ValueError, match="sheet size"):
        app.apply_ga_best()


def test_server_ga_stop_and_resume(app, small_target, tmp_path):
    from snagstudio.app.ga import GARun

    _small_ga_app(app, small_target, tmp_path)
    app.ga_inputs["generations"].value = 3
    first = app.ga.on_generation

    def stop_after_first(status):
        first(status)
        app.stop_ga()

    app.ga.on_generation = stop_after_first
    with pytest.raises(ValueError, match="target"):
        s = app.state.design.target
        app.state.set_target(None)
        try:
            app.start_ga()
        finally:
            app.state.set_target(s)
    out = app.start_ga()
    with pytest.raises(ValueError, match="already"):
        app.start_ga()
    assert app.ga.wait(120)
    st = app.ga.status()
    assert st.error is None and st.reason == "stopped" and st.generation == 0
    assert not app.ga_resume_btn.disabled
    # a new server (or a closed tab) finds the run and its history on disk
    again = GARun(app.work_dir / "ga")
    assert again.status().out == out and again.status().generation == 0
    app.ga.on_generation = first
    app.state.set_target(None)  # the run resumes against its own target, not the editor's
    assert app.resume_ga() == out
    assert app.ga.wait(120)
    st = app.ga.status()
    assert st.error is None and st.reason.startswith("maximum number of generations")
    assert st.generation == 3 and st.history["generation"] == [0, 1, 2, 3]
    assert st.pattern is not None and st.pattern.shape == (3, 3)


def test_server_descent_run_spends_its_solve_budget_and_resumes_with_a_larger_one(app, small_target, tmp_path):
    _small_ga_app(app, small_target, tmp_path)
    app.ga_method.value = "descent"
    app.ga_inputs["max_solves"].value = 12
    out = app.start_ga()
    assert app.ga.wait(120)
    st = app.ga.status()
    assert st.error is None and st.method == "descent" and st.reason == "solve budget reached"
    assert st.solves == 12 and st.progress == 100.0 and st.pattern.shape == (3, 3)
    assert json.loads((out / "run.json").read_text())["method"] == "descent"
    assert "12 solves of 12" in app.ga_md.content and f"best L {st.history['best'][-1]:.4g}" in app.ga_md.content
    x, best = app.ga_plot.data
    assert x[-1] == 12 and best[-1] == pytest.approx(st.best_score)
    app.ga_inputs["max_solves"].value = 20
    assert app.resume_ga() == out
    assert app.ga.wait(120)
    again = app.ga.status()
    assert again.error is None and again.solves == 20 and again.max_solves == 20
    assert again.best_score <= st.best_score
    # the resumed run replays the first 12 solves from its cache: its history starts as the first run's did (up to
    # the step the budget cut short)
    n = len(st.history["evaluations"]) - 1
    assert n > 0 and again.history["evaluations"][:n] == st.history["evaluations"][:n]
    assert again.history["best"][:n] == st.history["best"][:n]


def test_a_descent_from_the_boards_pattern_solves_it_first_and_resumes_from_its_checkpoint(app, small_target, tmp_path):
    from snagstudio.app.ga import GARun
    from solver.design.search import SearchOptions
    from solver.design.state import pack

    _small_ga_app(app, small_target, tmp_path)
    app.ga_method.value = "descent"
    app.ga_inputs["max_solves"].value = 6
    assert not app.ga_from_board.value and not app.ga_from_board.disabled
    app.state.clear()
    app.ga_from_board.value = True
    with pytest.raises(ValueError, match="the board has no snags to start from"):  # refused, not a bare-sheet run
        app.run_settings()
    assert "no snags to start from" in app.ga_estimate_md.content
    with pytest.raises(ValueError, match="no snags to start from"):  # what the Start button reports
        app.start_ga()
    assert app.ga.status().out is None and not app.ga.running
    # an L of three snags: the transpose maps it onto itself, so it keeps its own cache key (no turned copy
    # stands in for it)
    painted = np.zeros((3, 3), dtype=bool)
    painted[0, 0] = painted[0, 1] = painted[1, 0] = True
    app.state.set_pattern(painted)
    assert "the first descent refines the board's 3 snags" in app.ga_estimate_md.content  # follows the board
    s = app.run_settings()
    assert s["options"] == SearchOptions(method="descent", seed=2, start=(0, 1, 3))  # cells i * N + j
    out = app.start_ga()
    assert app.ga.wait(120)
    st = app.ga.status()
    assert st.error is None and st.reason == "solve budget reached" and st.solves == 6 and st.start == (0, 1, 3)
    first = app.ga.last_result.ga.state
    assert next(iter(first.cache)) == pack(painted.ravel())  # the painted pattern is the first solved
    assert first.options.start == (0, 1, 3) and json.loads((out / "run.json").read_text())["search"]["start"] == [0, 1, 3]
    assert "descent: 6 solves of 6, from a pattern of 3 snags" in app.ga_md.content
    assert GARun(app.work_dir / "ga").status().start == (0, 1, 3)  # a server restarted reads it from the checkpoint
    # the resume takes the start from the checkpoint, not from the board (cleared, the box unticked)
    app.state.clear()
    app.ga_from_board.value = False
    app.ga_inputs["max_solves"].value = 10
    assert app.resume_ga() == out
    assert app.ga.wait(120)
    again = app.ga.status()
    assert again.error is None and again.solves == 10 and again.start == (0, 1, 3)
    resumed = app.ga.last_result.ga.state
    assert resumed.options.start == (0, 1, 3) and list(resumed.cache)[:6] == list(first.cache)
    assert "from a pattern of 3 snags" in app.ga_md.content
    # the paper's GA starts from its own population: the box is disabled, says so, and is ignored
    app.ga_from_board.value = True
    app.ga_method.value = "paper-ga"
    assert app.ga_from_board.disabled and "not from the board" in app.ga_estimate_md.content
    assert app.run_settings()["method"] == "paper-ga"  # the empty board is no reason to refuse it
    app.ga_method.value = "descent"
    assert not app.ga_from_board.disabled


def test_listeners_run_outside_the_state_lock():
    # a worker that reads the design while a listener waits for it must not deadlock (seen in a GA
    # test: the overlay thread held the scene lock and read the design while an edit held the state lock)
    import threading

    s = DesignState()
    free = []

    def listener(new, reason):
        t = threading.Thread(target=lambda: s.design)
        t.start()
        t.join(2.0)
        free.append(not t.is_alive())

    s.listeners.append(listener)
    s.toggle(0, 0)
    with s.lock:  # the server groups a click like this
        s.toggle(1, 1)
    s.set_target(None if s.design.target is not None else {"path": "x"})
    assert free and all(free)


# ------------------------------------------------------------------ 3D weaves (cone, saddle, column)
from types import SimpleNamespace  # noqa: E402

from snagstudio.app.design import cell_index, empty_design_for, weave_params  # noqa: E402
from snagstudio.app.painting import line_ids, mirror_ids, rectangle_ids  # noqa: E402

KINDS = [
    ("sheet", {"M": 4, "N": 6}),
    ("cone", {"n": 3}),
    ("saddle", {"n": 2}),
    ("column", {"a": 2, "b": 3, "h": 2, "cover": True}),
    ("column", {"a": 2, "b": 2, "h": 3, "cover": False}),
]


def _design(kind, params, seed=0, **kw):
    d = empty_design_for(Design.sheet(np.zeros((3, 3), bool), **kw), kind, params)
    rng = np.random.default_rng(seed)
    return d.with_pattern(rng.random(d.shape) < 0.2)


@pytest.mark.parametrize(
    "kind, params, msg",
    [
        ("cone", {"n": 0}, "n must be an integer"),
        ("cone", {"n": "7"}, "n must be an integer"),
        ("saddle", {"n": 2.5}, "n must be an integer"),
        ("column", {"a": 3, "cover": "yes"}, "cover must be true or false"),
        ("column", {"a": 3, "c": 1}, r"no parameter\(s\) \['c'\]"),
        ("cone", {"n": 40}, "4800 cells, more than"),
        ("dome", {}, "weave.kind must be one of"),
    ],
)
def test_bad_weave_parameters_name_the_problem(kind, params, msg):
    with pytest.raises(ValueError, match=msg):
        weave_params(kind, params)
    s = DesignState()
    before = s.design
    with pytest.raises(ValueError, match=msg):
        s.set_weave(kind, params)
    assert s.design is before and s.version == 0 and not s.can_undo()


def test_weave_params_fill_defaults_and_cell_counts():
    assert weave_params("column", {"a": 4}) == {"a": 4, "b": 4, "h": 5, "cover": True}
    assert weave_params("sheet", {"M": 5}) == {"M": 5, "N": 5}
    assert weave_params("cone", {"n": 7.0}) == {"n": 7}  # GUI numbers arrive as floats
    for kind, params in KINDS:
        d = _design(kind, params)
        assert d.n_cells == d.weave.n_cells  # counted without building the weave = the real weave


def test_design_on_a_cone_validates_its_pattern():
    d = Design({"kind": "cone", "n": 3}, np.zeros(27, bool))
    assert d.shape == (27,) and d.weave.name == "cone" and d.weave is d.weave  # built once
    assert d.weave_spec == {"kind": "cone", "n": 3} and d.describe() == "cone n=3"
    with pytest.raises(ValueError, match=r"cone n=3 has 27 cells; its pattern must be \(27,\)"):
        Design({"kind": "cone", "n": 3}, np.zeros((3, 9), bool))
    with pytest.raises(ValueError, match=r"4 x 3 sheet has 12 cells; its pattern must be \(12,\) or 4 x 3"):
        Design({"kind": "sheet", "M": 4, "N": 3}, np.zeros((3, 3), bool))
    # changing the target or material keeps the weave (these rebuilt a sheet before)
    s = DesignState(d)
    s.set_target(None)
    s.set_material(Material(t=0.254))
    assert s.design.weave_key == d.weave_key and s.design.material.t == 0.254


@pytest.mark.parametrize("kind, params", KINDS)
def test_cell_index_and_mirror_match_references(kind, params):
    d = _design(kind, params)
    w, index = d.weave, cell_index(d)
    a = w.address
    np.testing.assert_array_equal(index.lookup(a[:, 0], a[:, 1], a[:, 2]), np.arange(w.n_cells))
    assert index.lookup([a[0, 0]], [-1], [0])[0] == -1 and index.lookup([99], [0], [0])[0] == -1
    rng = np.random.default_rng(1)
    for mirror in ("none", "x", "y", "xy"):
        for _ in range(10):
            ids = rng.choice(w.n_cells, size=rng.integers(1, 5))
            np.testing.assert_array_equal(mirror_ids(ids, index, mirror), mirror_ids_reference(ids, w, mirror))
    if kind == "sheet":  # on a sheet the per-face mirror is the sheet mirror
        N = params["N"]
        ij = np.array([[0, 1], [2, 5]])
        sheet_ids = mirror_cells(ij, d.shape, "xy") @ np.array([N, 1])
        np.testing.assert_array_equal(mirror_ids(ij @ np.array([N, 1]), index, "xy"), np.sort(sheet_ids))


def test_rectangle_and_line_work_within_one_face():
    d = _design("cone", {"n": 4})
    index = cell_index(d)
    p, q = (int(index.lookup([1], [r], [c])[0]) for r, c in ((0, 1), (2, 3)))
    rect = rectangle_ids(p, q, index)
    assert sorted(map(tuple, index.address[rect])) == [(1, r, c) for r in range(3) for c in range(1, 4)]
    line = line_ids(p, q, index)
    assert [tuple(x) for x in index.address[line]] == [(1, 0, 1), (1, 1, 2), (1, 2, 3)]
    other = int(index.lookup([2], [0], [0])[0])
    with pytest.raises(ValueError, match="within one face: cell .* on face 1, cell .* on face 2"):
        rectangle_ids(p, other, index)
    s = DesignState(d.with_pattern(np.zeros(d.shape, bool)))
    with pytest.raises(ValueError, match="within one face"):
        s.line(p, other)
    assert s.version == 0
    assert s.rectangle((1, 0, 1), (1, 2, 3))  # (face, row, col) corners
    assert np.array_equal(np.flatnonzero(s.design.pattern), np.sort(rect))
    with pytest.raises(ValueError, match="names a sheet cell"):
        s.toggle(0, 0)  # (i, j) has no meaning on a cone
    with pytest.raises(ValueError, match=r"face 3, row 0, col 0\) is not a cell"):
        s.paint([(3, 0, 0)], True)


def test_weave_change_is_one_undo_step_and_resets_the_pattern():
    s = DesignState()
    before = s.design
    assert s.set_weave("cone", {"n": 3})
    assert s.design.weave_kind == "cone" and s.design.shape == (27,) and not s.design.pattern.any()
    assert s.design.material == before.material and s.design.target == before.target
    assert not s.set_weave("cone", {"n": 3})  # the same weave: no edit
    s.toggle_cell(5, mirror="y")
    assert s.undo() and s.undo()
    assert s.design.same_as(before)
    assert s.redo() and s.design.weave_kind == "cone"
    assert s.set_size(5, 5) and s.design.shape == (5, 5) and not s.design.pattern.any()  # a sheet again


@pytest.mark.parametrize("kind, params", KINDS)
def test_save_load_round_trip_every_weave(tmp_path, kind, params):
    from snagstudio import design_file as df

    d = _design(kind, params, seed=3, material=Material(t=0.254))
    path = tmp_path / f"{kind}.json"
    save_design(path, d)
    back = load_design(path)
    assert back.same_as(d) and back.weave_spec == d.weave_spec
    assert design_to_json(back) == path.read_text()  # byte for byte on the second trip
    data = json.loads(path.read_text())
    assert data["weave"] == d.weave_spec and data["version"] == 1
    fd = df.load_design(path, check_target=False)  # the CLI reads what the app writes
    np.testing.assert_array_equal(fd.theta, d.theta)
    if kind != "sheet":
        assert data["pattern"] == {"cells": [int(c) for c in np.flatnonzero(d.theta)]}


def test_load_rejects_a_weave_too_large_for_the_app_naming_the_file():
    good = json.loads(design_to_json(_design("cone", {"n": 3})))
    good["weave"] = {"kind": "cone", "n": 40}
    good["pattern"] = {"cells": []}
    with pytest.raises(ValueError, match=r"big-cone.json: .*4800 cells"):
        design_from_json(json.dumps(good), source="big-cone.json")


def test_autosave_of_a_column(tmp_path):
    s = DesignState()
    a = Autosaver(s, tmp_path / "auto.json")
    s.listeners.append(a.mark)
    s.set_weave("column", {"a": 2, "b": 2, "h": 2, "cover": False})
    s.toggle_cell(3)
    assert a.flush()
    back = load_design(tmp_path / "auto.json")
    assert back.weave_spec == {"kind": "column", "a": 2, "b": 2, "h": 2, "cover": False} and back.pattern[3]


@pytest.mark.parametrize("kind, params", KINDS[1:])
def test_board_lays_faces_out_like_the_fabrication_sheet(kind, params):
    from snagstudio.fabrication import cell_layout

    d = _design(kind, params)
    lay = sc.Layout.for_weave(d.weave, d.material.a)
    np.testing.assert_allclose(lay.cell_xy * d.material.a, cell_layout(d.weave, d.material.a)[0])
    faces = np.unique(d.weave.address[:, 0])
    assert [f for f, _, _ in lay.face_titles] == list(faces)
    c = lay.cell_centres()
    for p in (0, d.n_cells // 2, d.n_cells - 1):
        assert lay.board_cell_from_ray(c[p] + [0.01, 0.02, 1.0], (0, 0, -1)) == p
    gap_x = (lay.cell_xy[d.weave.address[:, 0] == faces[0], 0].max() + 1.5) * lay.h + lay.board_origin[0]
    assert lay.board_cell_at((gap_x, lay.board_origin[1] + 0.5 * lay.h, 0)) is None  # between two faces


def test_board_and_outline_of_a_block_spanning_a_fold():
    from solver.model.ribbons import edge_neighbours

    d = _design("cone", {"n": 3}).with_pattern(np.zeros(27, bool))
    index = cell_index(d)
    # two edge neighbours on different sectors: they share an edge across the fold
    nbr, _ = edge_neighbours(d.weave)
    p, k = np.argwhere((nbr >= 0) & (index.address[np.maximum(nbr, 0), 0] != index.address[:, :1]))[0]
    pair = (int(p), int(nbr[p, k]))
    s = DesignState(d)
    s.paint(list(pair), True)
    block, n = s.blocks()
    assert n == 1 and (block[list(pair)] == 0).all()
    lay = sc.Layout.for_weave(d.weave, d.material.a)
    seg = sc.block_outline_segments(lay.on_board(block))
    assert len(seg) == 8  # two separate unit squares on the board: one block drawn on two faces


def _cone_app(tmp_path, solve=None, n=3):
    pytest.importorskip("viser")
    from snagstudio.app.server import SnagStudioApp

    d = empty_design_for(default_design(target=False), "cone", {"n": n})
    kw = {} if solve is None else {"solve": solve}
    return SnagStudioApp(design=d, port=0, autosave_path=tmp_path / "auto.json", shadows=False, idle_seconds=0.05, **kw).start()


def test_server_weave_selector_switches_and_bad_values_change_nothing(app):
    assert app.worker.wait_idle(10)
    app.weave_dd.value = "cone"  # on_update runs the commit (viser calls it for server-side writes too)
    assert wait_for(lambda: app.state.design.weave_kind == "cone")
    d = app.state.design
    assert d.weave_params == {"n": 7} and not d.pattern.any()
    assert app.weave_inputs["n"].visible and not app.weave_inputs["M"].visible
    assert len(np.asarray(app.board.batched_positions)) == 147 and len(app._face_labels) == 3
    assert app.mirror.hint.startswith("on a 3D weave")
    assert app.worker.wait_idle(20)
    time.sleep(0.1)
    assert app.worker.wait_idle(20)
    assert app._shape_design.weave_kind == "cone" and "cone n=7" in app.stats_md.content
    app.weave_inputs["n"].value = 0  # a bad value: notification, old weave kept, input put back
    assert app.state.design is d and app.weave_inputs["n"].value == 7
    app.click_cell(0, 3, 3)
    assert app.state.design.pattern[app.state.cell_id(0, 3, 3)]
    app.state.undo()
    app.state.undo()
    assert app.state.design.weave_kind == "sheet" and app.weave_dd.value == "sheet"
    assert len(np.asarray(app.board.batched_positions)) == 81 and app._face_labels == []  # face titles removed


def wait_for(pred, timeout=10.0):
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        if pred():
            return True
        time.sleep(0.02)
    return pred()


def test_server_cone_solve_round_trip_and_surface_pick(tmp_path):
    app = _cone_app(tmp_path)  # the real solver
    try:
        assert app.worker.wait_idle(30)
        index = cell_index(app.state.design)
        p = int(index.lookup([1], [1], [1])[0])
        app.click_cell(p)
        assert wait_for(lambda: app.worker.idle() and app._shape_design is not None and app._shape_design.theta[p], 30)
        assert app.worker.wait_idle(30)
        shape = app.shape
        assert np.array_equal(np.asarray(shape.theta), app.state.design.theta)
        assert len(app._surface["top"].faces) == 4 and "cone n=3" in app.stats_md.content
        # a ray onto a substrate cell of the rest shape toggles exactly that cell
        q = int(index.lookup([2], [0], [2])[0])
        s, off = app._surface_xf
        tri = np.asarray(shape.triangles)[sc.triangle_cells(shape) == q]
        v = s * np.asarray(shape.nodes)[tri] + off
        centre = v.mean(axis=(0, 1))
        nrm = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]).sum(axis=0)
        nrm /= np.linalg.norm(nrm)
        ev = SimpleNamespace(ray_origin=tuple(centre + 0.2 * nrm), ray_direction=tuple(-nrm), client=None)
        app._on_surface_click(ev)
        assert app.state.design.theta[q] and app.state.design.theta.sum() == 2
        # exports use the weave: per-face text, a cone mesh, a fabrication sheet
        from snagstudio.patterns3d import parse_face_pattern

        assert app.worker.wait_idle(30)
        time.sleep(0.1)
        assert app.worker.wait_idle(30)
        text = app.export_pattern_text()
        assert "[face 2]" in text and "[weave cone:3]" in text
        np.testing.assert_array_equal(parse_face_pattern(text, app.state.design.weave), app.state.design.theta)
        assert len(app.export_rest_shape("stl")) == 84 + 50 * len(app.shape.triangles)
        assert app.export_fabrication()[:4] == b"%PDF"
    finally:
        app.stop()


def test_server_rectangle_and_mirror_on_cone_faces(tmp_path):
    app = _cone_app(tmp_path, solve=lambda d, preset, stop: trivial_rest_shape(d), n=4)
    try:
        st = app.state
        app.tool.value = "Rectangle"
        assert not app.click_cell(1, 0, 0)
        assert app.click_cell(1, 1, 1)
        assert sorted(map(tuple, cell_index(st.design).address[st.design.theta])) == [(1, 0, 0), (1, 0, 1), (1, 1, 0), (1, 1, 1)]
        assert not app.click_cell(0, 0, 0)
        before = st.design
        with pytest.raises(ValueError, match="within one face"):
            app.click_cell(2, 1, 1)
        assert st.design is before
        st.clear()
        app.tool.value = "Toggle"
        app.mirror.value = "xy"
        app.click_cell(2, 0, 1)
        assert sorted(map(tuple, cell_index(st.design).address[st.design.theta])) == [(2, 0, 1), (2, 0, 2), (2, 3, 1), (2, 3, 2)]
        app.mirror.value = "none"
        # a drag across a fold paints the cells it visits, one stroke
        st.clear()
        n_undo = len(st._undo)
        app.drag_cell(3, "start", (0, 3, 3))
        app.drag_cell(3, "update", (0, 3, 1))
        app.drag_cell(3, "update", (1, 0, 0))
        app.drag_cell(3, "end", None)
        assert st.design.theta.sum() == 4 and len(st._undo) == n_undo + 1
    finally:
        app.stop()


def test_overlay_registers_a_cone_against_its_own_rest_shape():
    import solver
    from solver.geometry.target import Target
    from solver.geometry.smooth import smoothed_surface

    d = _design("cone", {"n": 3}).with_pattern(np.zeros(27, bool))
    theta = np.zeros(27, bool)
    theta[13] = True
    shape = solver.solve(theta, weave=d.weave, preset="final")
    sub = smoothed_surface(shape)
    # the target is the same surface moved and turned: registration must find it back
    R = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    target = Target(sub.nodes @ R.T + [30.0, -5.0, 12.0], sub.triangles, name="cone itself")
    o = ov.compute_overlay(shape, target, lam=0.3)
    assert o.rms < 1e-3 * d.material.a and o.n_snags == 1


def test_server_ga_run_on_a_cone_and_apply(tmp_path):
    import solver
    from snagstudio.targets import save_mesh
    from solver.geometry.smooth import smoothed_surface

    app = _cone_app(tmp_path, n=2)
    try:
        w = app.state.design.weave
        theta = np.zeros(w.n_cells, bool)
        theta[[1, 7]] = True
        sub = smoothed_surface(solver.solve(theta, weave=w, preset="final"))
        path = tmp_path / "cone-target.ply"
        save_mesh(path, sub.nodes, sub.triangles)
        app.state.set_target(ov.target_ref(path))
        app.ga_method.value = "paper-ga"
        for k, v in dict(population=4, generations=1, elites=1, workers=1, seed=2, max_solves=0).items():
            app.ga_inputs[k].value = v
        assert _wait_all(app)
        out = app.start_ga()
        assert app.ga.wait(120)
        st = app.ga.status()
        assert st.error is None, st.error
        assert st.weave_spec == {"kind": "cone", "n": 2} and st.pattern.shape == (w.n_cells,)
        assert (out / "checkpoint.npz").is_file()
        assert app.ga_best_worker.wait_idle(30) and app.ga_best_shape is not None
        assert np.asarray(app.ga_best_shape.theta).shape == (w.n_cells,)
        app.state.set_pattern(~st.pattern)
        app.apply_ga_best()
        np.testing.assert_array_equal(app.state.design.theta, st.pattern)
        # a new server reads the cone run back from disk
        from snagstudio.app.ga import GARun

        again = GARun(app.work_dir / "ga").status()
        assert again.weave_spec == st.weave_spec and np.array_equal(again.pattern, st.pattern)
        app.state.set_size(3, 3)
        with pytest.raises(ValueError, match="for the cone n=2, the editor has the 3 x 3 sheet; set the weave"):
            app.apply_ga_best()
    finally:
        app.stop()


def test_a_descent_on_a_cone_starts_from_the_boards_pattern(tmp_path):
    import solver
    from snagstudio.targets import save_mesh
    from solver.geometry.smooth import smoothed_surface

    app = _cone_app(tmp_path, n=2)
    try:
        w = app.state.design.weave
        theta = np.zeros(w.n_cells, bool)
        theta[[1, 7]] = True  # snags on two faces: the target's own pattern
        sub = smoothed_surface(solver.solve(theta, weave=w, preset="final"))
        path = tmp_path / "cone-target.ply"
        save_mesh(path, sub.nodes, sub.triangles)
        app.state.set_target(ov.target_ref(path))
        app.ga_method.value = "descent"
        for k, v in dict(workers=1, seed=2, max_solves=4).items():
            app.ga_inputs[k].value = v
        app.state.set_pattern(theta)
        app.ga_from_board.value = True
        assert _wait_all(app)
        assert "the first descent refines the board's 2 snags" in app.ga_estimate_md.content
        app.start_ga()
        assert app.ga.wait(120)
        st = app.ga.status()
        assert st.error is None and st.solves == 4 and st.start == (1, 7)
        assert st.weave_spec == {"kind": "cone", "n": 2}
        # four solves from the bare sheet reach no two-snag pattern: the start was solved, and is the best
        np.testing.assert_array_equal(st.pattern, theta)
    finally:
        app.stop()


# ------------------------------------------------------------------ latency work: lean updates, warm pose, warm-up
def _gui_snapshot(app) -> dict:
    """Every value and prop the GUI sync writes, read back from the handles."""
    out = {
        "weave": app.weave_dd.value,
        "weave_hint": app.weave_dd.hint,
        "weave_md": app.weave_md.content,
        "mirror_hint": app.mirror.hint,
        "tool_hint": app.tool.hint,
        "preset": app.preset.value,
        "undo": app.undo_btn.disabled,
        "redo": app.redo_btn.disabled,
        "target": app.target_dd.value,
    }
    for k, h in app.weave_inputs.items():
        out[f"w_{k}"] = (h.value, h.visible)
    for k, h in app.mat_inputs.items():
        out[f"m_{k}"] = h.value
    return out


def _board_snapshot(app) -> dict:
    return {
        "colours": np.array(app.board.batched_colors).tolist(),
        "labels": [(tuple(np.round(lab.position, 9)), lab.visible) for lab in app._labels],
        "outline": None if app._outline is None else app._outline.tolist(),
    }


def test_assign_changed_writes_only_differences():
    from snagstudio.app.widgets import _assign_changed

    class Handle:
        def __init__(self):
            self.__dict__["writes"] = []
            self.__dict__["value"] = 1.0
            self.__dict__["arr"] = np.zeros(3)

        def __setattr__(self, name, value):
            self.writes.append(name)
            self.__dict__[name] = value

    h = Handle()
    assert not _assign_changed(h, "value", 1.0) and h.writes == []
    assert _assign_changed(h, "value", 2.0) and h.writes == ["value"] and h.value == 2.0
    assert _assign_changed(h, "value", 2)  # another type is written (viser casts it)
    assert not _assign_changed(h, "arr", np.zeros(3)) and _assign_changed(h, "arr", np.ones(3))
    assert h.writes == ["value", "value", "arr"]


def test_lean_gui_sync_and_board_equal_the_full_redraw(app):
    """After each kind of edit the incremental GUI sync and board update leave the same state as writing
    and redrawing everything (the reference)."""
    assert app.worker.wait_idle(10)
    edits = [
        lambda: app.click_cell(0, 0),
        lambda: app.state.rectangle((2, 2), (3, 4)),
        lambda: app.state.set_material(app.state.design.material.replace(E=3000.0)),
        lambda: app.state.undo(),
        lambda: app.state.undo(),
        lambda: app.state.redo(),
        lambda: app.state.set_size(7, 8),
        lambda: app.click_cell(6, 7),
        lambda: app.state.clear(),
    ]
    for edit in edits:
        edit()
        lean_gui, lean_board = _gui_snapshot(app), _board_snapshot(app)
        app._sync_gui(app.state.design, full=True)
        app._rebuild_board(full=True)
        assert _gui_snapshot(app) == lean_gui
        assert _board_snapshot(app) == lean_board
    assert app.worker.wait_idle(10)


def test_edits_that_keep_the_pattern_do_not_redraw_the_board(app, monkeypatch):
    assert app.worker.wait_idle(10)
    added = []
    real = app.server.scene.add_line_segments
    monkeypatch.setattr(app.server.scene, "add_line_segments", lambda *a, **k: added.append(a[0]) or real(*a, **k))
    drawn = app._board_drawn
    app.state.set_material(app.state.design.material.replace(E=3000.0))
    assert app._board_drawn == drawn and added == []
    app.click_cell(0, 0)  # a new block: new outline
    assert app._board_drawn != drawn and added == ["/board/outline"]
    assert app.worker.wait_idle(10)


def test_board_is_drawn_before_the_solver_is_woken(tmp_path):
    pytest.importorskip("viser")
    from snagstudio.app.server import SnagStudioApp

    seen = []

    def solve(design, preset, stop):
        a = holder[0]
        if a is not None and a.server is not None:  # what the board showed when this solve began
            seen.append(a._board_drawn[2] == design.theta.tobytes())
        return trivial_rest_shape(design)

    holder = [None]
    a = SnagStudioApp(port=0, autosave_path=None, shadows=False, idle_seconds=0.05, solve=solve)
    holder[0] = a
    a.start()
    try:
        assert a.worker.wait_idle(10)
        seen.clear()
        a.click_cell(1, 1)
        a.click_cell(2, 2)
        assert a.worker.wait_idle(10)
        assert seen and all(seen)
    finally:
        a.stop()


def test_warm_overlay_matches_the_global_search(small_target):
    import solver

    p = np.zeros((3, 3), bool)
    p[1, 1] = True
    before = ov.compute_overlay(solver.solve(p, preset="preview"), small_target)
    p[0, 0] = True
    shape = solver.solve(p, preset="preview")
    cold = ov.compute_overlay(shape, small_target)
    warm = ov.compute_overlay(shape, small_target, initial=(before.rotation, before.translation))
    # a preview's numbers: within 1 % of the global search (measured 0.07 % on this cap, 2e-5 % on the calf)
    assert warm.rms == pytest.approx(cold.rms, rel=1e-2)
    assert len(warm.distance) == len(cold.distance) and warm.n_snags == cold.n_snags
    # a warm start from a pose far away is refined only: it need not find the global pose, so it differs
    far = ov.compute_overlay(shape, small_target, initial=(np.diag([1.0, -1.0, -1.0]), np.zeros(3)))
    assert far.rms > cold.rms * 1.5


def test_previews_start_from_the_last_pose_and_settled_shapes_search_globally(app):
    if not ov.shipped_targets():
        pytest.skip("assets/targets not present")
    assert _wait_all(app)
    events = []
    app.trace = lambda event, info: events.append((event, dict(info)))
    app.click_cell(1, 1)
    assert _wait_all(app)
    time.sleep(0.1)
    assert _wait_all(app)
    v = app.state.version
    shapes = [i for e, i in events if e == "shape" and i["version"] == v]
    overlays = [i for e, i in events if e == "overlay" and i["version"] == v]
    assert [i["preset"] for i in shapes] == ["preview", "final"]
    assert all(i["t"] > 0 and i["solve_s"] >= 0 and i["scene_s"] >= 0 for i in shapes)
    by_preset = {i["preset"]: i for i in overlays}
    assert by_preset["final"]["warm"] is False  # the shown numbers do not depend on the edit path
    if "preview" in by_preset:
        assert by_preset["preview"]["warm"] is True
    # the settled overlay is the core's global measurement of the shape shown
    ref = ov.compute_overlay(app.shape, app.target, lam=app._lam())
    assert app.overlay.rms == pytest.approx(ref.rms, rel=1e-9)
    app.warm_registration = False
    assert app._warm_pose(app._shape_design, app._target_key, "preview") is None
    app.trace = None
    app.click_cell(1, 1)  # no listener: the hook costs one test and changes nothing
    assert _wait_all(app)


def test_wait_ready_warms_the_kernels_and_preloads_the_default_target(tmp_path):
    pytest.importorskip("viser")
    if not ov.shipped_targets():
        pytest.skip("assets/targets not present")
    from snagstudio.app.server import SnagStudioApp

    a = SnagStudioApp(
        design=default_design(target=False),
        port=0,
        autosave_path=None,
        shadows=False,
        idle_seconds=0.05,
        solve=lambda d, preset, stop: trivial_rest_shape(d),
    )
    assert not a.kernels_warm
    a.start()
    try:
        assert a.wait_ready(60)
        assert a.kernels_warm and a.last_result is not None and a.overlay is None  # nothing shown without a target
        assert ov.ref_key(ov.default_target_ref()) in a._targets  # choosing it later needs no file read
    finally:
        a.stop()


def test_warm_up_kernels_runs_a_throw_away_registration():
    shape = trivial_rest_shape(default_design(target=False))
    seconds = ov.warm_up_kernels(shape)
    assert seconds > 0
    with pytest.raises(ValueError):  # the core's checks still apply: no substrate, nothing to register
        ov.warm_up_kernels(trivial_rest_shape(default_design(target=False).with_pattern(np.ones((9, 9), bool))))


def test_solve_design_hands_should_stop_to_the_real_solver():
    # a superseded solve ends early (the worker then drops it) instead of running to the end
    import solver
    from snagstudio.app.design import default_design
    from snagstudio.app.solving import solve_design

    with pytest.raises(solver.SolveCancelled):
        solve_design(default_design(target=False), "preview", should_stop=lambda: True)
    shape = solve_design(default_design(target=False), "preview", should_stop=lambda: False)
    assert shape.stats["relative_residual"] <= 1e-5


def test_stats_panel_reports_the_largest_bar_strain_and_flags_thick_ribbons(app):
    from types import SimpleNamespace

    from snagstudio.app.solving import SolveResult
    from solver.morph import LARGE_STRAIN

    assert app.worker.wait_idle(10)
    d = app.state.design
    for strain, flagged in ((0.021, False), (LARGE_STRAIN + 0.05, True)):
        shape = SimpleNamespace(energy=1.0, stats={"iterations": 3, "max_bar_strain": strain})
        app._set_stats(SolveResult(design=d, version=1, preset="final", shape=shape, error=None, seconds=0.01), False)
        assert f"largest bar strain: {100 * strain:.1f} %" in app.stats_md.content
        assert ("qualitative" in app.stats_md.content) == flagged


def test_worker_final_solve_carries_the_preview_on():
    # the real solver: the settled final solve continues the preview's last iterate (solver.refine)
    import solver
    from snagstudio.app.solving import solve_design

    results = []
    w = SolveWorker(results.append, idle_seconds=0.01)
    assert w._takes_previous and w.solve is solve_design
    w.start()
    try:
        s = DesignState()
        s.clear()
        s.toggle(4, 4)
        w.submit(s.design, 0)
        assert w.wait_idle(30)
    finally:
        w.stop()
    assert [r.preset for r in results] == ["preview", "final"] and all(r.error is None for r in results)
    preview, final = results[0].shape, results[1].shape
    assert final.stats["refined_from"] == "preview" and final.stats["iterations"] >= preview.stats["iterations"]
    assert final.stats["relative_residual"] <= solver.PRESETS["final"].tol < preview.stats["options"].tol
    fresh = solver.solve(s.design.pattern, weave=s.design.weave, material=s.design.material, preset="final")
    assert np.abs(final.nodes - fresh.nodes).max() < 1e-5


def test_solve_design_ignores_a_previous_shape_of_another_design():
    from snagstudio.app.solving import solve_design

    s = DesignState()
    s.clear()
    s.toggle(2, 2)
    other = solve_design(s.design, "preview")
    s.toggle(6, 6)
    final = solve_design(s.design, "final", previous=other)  # another pattern: a fresh solve
    assert "refined_from" not in final.stats and final.pattern[6, 6] and final.pattern[2, 2]
    again = solve_design(s.design, "final", previous=solve_design(s.design, "preview"))
    assert again.stats["refined_from"] == "preview"
    np.testing.assert_allclose(again.nodes, final.nodes, atol=1e-5)


def test_own_temporary_work_folder_is_removed_at_stop_only_while_empty():
    pytest.importorskip("viser")
    from snagstudio.app.server import SnagStudioApp

    kept = None
    for put_something in (False, True):
        a = SnagStudioApp(port=0, autosave_path=None, shadows=False, idle_seconds=0.05, solve=lambda d, preset, stop: trivial_rest_shape(d))
        wd = a.work_dir
        assert wd.is_dir()
        if put_something:  # e.g. an uploaded target: the user's file is never deleted
            (wd / "targets").mkdir()
            (wd / "targets" / "scan.ply").write_bytes(b"ply")
        a.stop()
        assert wd.exists() is put_something
        if put_something:
            kept = wd
    import shutil

    shutil.rmtree(kept)


# ------------------------------------------------------------------ click script (snagstudio/app/clicks.py)
def test_click_messages_parse_and_reject_anything_else():
    from snagstudio.app import clicks

    assert clicks.parse("ab12 0 hello") == ("ab12", 0, "hello", ())
    assert clicks.parse("ab12 7 -0.250000 0.125000") == ("ab12", 7, "click", (-0.25, 0.125))
    assert clicks.parse("ab12 8 big u-1 62914560 big%20scan.stl") == ("ab12", 8, "big", ("u-1", 62914560, "big scan.stl"))
    for bad in ("", "ab12 7", "ab12 x 0 0", "ab12 1 nan 0", "a b 1 0 0", "ab12 1 0 0 0", "ab12 1 1e400 0", "ab12 1 big u 12"):
        assert clicks.parse(bad) is None, bad
    html = clicks.script_html("uuid-1", {"up-2": 1024})
    assert '"uuid-1"' not in html and "&quot;uuid-1&quot;" in html and "<script" not in html
    assert "{&quot;up-2&quot;: 1024}" in html


def test_click_ray_goes_through_the_projected_point():
    """Oracle: project a point with the pinhole model (camera frame: R^T (p - c), pixels f x / z), then the
    ray built from that offset must pass through the point."""
    from scipy.spatial.transform import Rotation

    from snagstudio.app import clicks

    rng = np.random.default_rng(3)
    for _ in range(20):
        c = rng.normal(size=3)
        q = Rotation.random(random_state=rng)
        x, y, z, w = q.as_quat()
        fov = rng.uniform(0.4, 1.4)
        R = q.as_matrix()
        p = c + R @ np.array([rng.uniform(-0.5, 0.5), rng.uniform(-0.5, 0.5), rng.uniform(1.0, 3.0)])
        pc = R.T @ (p - c)
        offset = pc[:2] / pc[2] / np.tan(0.5 * fov)  # half-heights from the centre
        o, d = clicks.ray_from_offset(c, (w, x, y, z), fov, offset)
        s = (p - o) @ d
        assert np.allclose(o + s * d, p, atol=1e-9) and abs(np.linalg.norm(d) - 1) < 1e-12


def test_click_at_ray_picks_the_board_cell_and_the_nearer_hit(app):
    assert app.worker.wait_idle(10)
    app.state.clear()
    centres = app.layout.cell_centres()
    p = centres[2 * app.layout.N + 5]
    cam = p + np.array([0.05, -0.4, 1.2])
    assert app.click_at_ray(cam, p - cam)
    assert app.state.design.pattern[2, 5] and app.state.design.pattern.sum() == 1
    # a ray missing the board and the shape changes nothing
    assert not app.click_at_ray(np.array([0, 0, 5.0]), np.array([0, 1.0, 0]))
    # a ray through the shape's substrate picks a cell of the shape, also with the colormap drawn
    shape = app.shape
    s, off = app._surface_xf
    target = s * np.asarray(shape.nodes)[np.asarray(shape.triangles)[0]].mean(axis=0) + off
    cell = app.pick_cell(target + np.array([0, 0, 1.0]), np.array([0, 0, -1.0]))
    assert cell == int(sc.triangle_cells(shape)[0])
    app.cut_mode = True
    try:
        assert not app.click_at_ray(cam, p - cam)  # the scan takes clicks in cut mode
    finally:
        app.cut_mode = False


def test_a_pattern_with_several_stable_states_gets_a_note_and_a_viewer(tmp_path):
    """The default 9 x 9 centre snag loses stability on its path: the note counts the rest shape and its mirror
    image and gives ΔΠ of the symmetric state from a solve without the stability check; the viewer draws it."""
    pytest.importorskip("viser")
    import solver
    from snagstudio.app.server import SnagStudioApp

    a = SnagStudioApp(design=default_design(target=False), port=0, autosave_path=None, shadows=False, idle_seconds=0.05).start()
    try:
        assert wait_for(lambda: a._shape_preset == a.worker.final and a.worker.idle(), 120)
        assert wait_for(lambda: a.alt_md.visible, 120), "no note on a pattern whose path switched branch"
        rest = solver.solve(a.state.design.pattern, material=a.state.design.material)
        symmetric = solver.solve(a.state.design.pattern, material=a.state.design.material, stable=False)
        margin = symmetric.energy - rest.energy
        assert margin > 0
        assert "2 stable shapes" in a.alt_md.content
        assert f"ΔΠ = {margin:.3g} N·mm" in a.alt_md.content
        assert len(a.alt_dd.options) == 2 and a.alt_dd.visible
        before = np.array(a._surface["substrate"].vertices)
        a.alt_dd.value = a.alt_dd.options[1]
        s, off = a._surface_xf
        np.testing.assert_allclose(np.array(a._surface["substrate"].vertices), s * symmetric.nodes + off, atol=1e-4)
        assert not np.allclose(np.array(a._surface["substrate"].vertices), before, atol=1e-6)
        a.alt_dd.value = a.alt_dd.options[0]
        np.testing.assert_allclose(np.array(a._surface["substrate"].vertices), before)
        # an edit whose shape has a single state takes the note away
        a.state.set_pattern(np.zeros((9, 9), bool))
        assert wait_for(lambda: a._shape_preset == a.worker.final and a.worker.idle() and not a.alt_md.visible, 120)
        assert not a.alt_dd.visible
    finally:
        a.stop()


def test_the_inverse_tab_estimates_solves_and_time_before_a_run(tmp_path):
    """The estimate bounds the solves a run makes (the whole population, then all but the elites per generation)
    and its time is the measured run's within a factor of a few."""
    pytest.importorskip("viser")
    from snagstudio.app.server import SnagStudioApp
    from snagstudio.targets import save_mesh
    from solver.geometry.targets import sphere_cap

    a = SnagStudioApp(port=0, autosave_path=None, shadows=False, idle_seconds=0.05, work_dir=tmp_path).start()
    try:
        cap = sphere_cap(60.0, size=31.5, resolution=9)
        save_mesh(tmp_path / "cap.ply", cap.vertices, cap.faces)
        a.state.set_size(3, 3)
        a.state.set_target({"path": str(tmp_path / "cap.ply"), "scale": 1.0})
        assert wait_for(lambda: a._final_seconds is not None and a._final_seconds[0] == a.state.design.weave_key, 120)
        assert "at most 1 500 solves" in a.ga_estimate_md.content and " with " in a.ga_estimate_md.content
        a.ga_method.value = "paper-ga"
        assert "at most 19 200 solves" in a.ga_estimate_md.content and " with " in a.ga_estimate_md.content
        a.ga_inputs["population"].value = 6
        a.ga_inputs["generations"].value = 3
        a.ga_inputs["elites"].value = 2
        a.ga_inputs["workers"].value = 1
        assert "at most 18 solves" in a.ga_estimate_md.content
        p = a.run_settings()
        solves, secs = a.ga_estimate(p)
        t0 = time.perf_counter()
        a.start_ga(p)
        assert a.ga.wait(300)
        took = time.perf_counter() - t0
        st = a.ga.status()
        assert st.error is None
        assert st.history["evaluations"][-1] <= solves
        assert took / 4 < secs < took * 4, (secs, took)
        a.ga_inputs["elites"].value = 99  # more elites than the population: the estimate says what is wrong
        assert "check the settings" in a.ga_estimate_md.content
    finally:
        a.stop()


def test_a_target_that_does_not_fit_the_design_is_said_so():
    """A 13 x 13 patch on the 9 x 9 sheet: a warning in the Design and Target tabs naming it and its area ratio;
    the 9 x 9 patch gets none."""
    pytest.importorskip("viser")
    from snagstudio.app.server import SnagStudioApp

    a = SnagStudioApp(port=0, autosave_path=None, shadows=False, idle_seconds=0.05).start()
    try:
        assert wait_for(lambda: a.overlay is not None and a.worker.idle() and a.overlay_worker.idle(), 120)
        assert not a.fit_md.visible and "does not fit" not in a.target_md.content
        a.select_target("calf_13x13")
        assert wait_for(lambda: a.fit_md.visible, 120), a.target_md.content
        area = ov.mesh_area(a.target.vertices, a.target.faces)
        ratio = area / (81 * a.state.design.material.a**2)
        assert 1.9 < ratio < 2.3
        assert "does not fit this design" in a.fit_md.content and f"× {ratio:.2g}" in a.fit_md.content
        assert a.fit_md.content in a.target_md.content
        a.state.set_size(13, 13)
        assert wait_for(
            lambda: a._shape_design.weave_key == a.state.design.weave_key and a.overlay_worker.idle() and not a.fit_md.visible, 120
        ), a.fit_md.content
    finally:
        a.stop()


def test_a_saved_design_names_its_target_beside_it(app, tmp_path):
    """The downloaded design names an uploaded target by file name; kept beside it, the pair opens in the CLI's
    reader from any folder, and uploaded back into the app it finds the target in the work folder."""
    from snagstudio import design_file as df
    from snagstudio.targets import save_mesh
    from solver.geometry.targets import sphere_cap

    cap = sphere_cap(60.0, size=94.5, resolution=9)
    save_mesh(tmp_path / "cap.ply", cap.vertices, cap.faces)
    ref = app.load_target_bytes("cap.ply", (tmp_path / "cap.ply").read_bytes())
    stored = ref.path
    assert stored.parent == app.work_dir / "targets"
    data = json.loads(app.export_design_json())
    assert data["target"]["path"] == stored.name
    name, content = app.export_target_file()
    assert name == stored.name and content == stored.read_bytes()
    moved = tmp_path / "elsewhere"
    moved.mkdir()
    (moved / "design.json").write_bytes(app.export_design_json())
    (moved / name).write_bytes(content)
    fd = df.load_design(moved / "design.json")  # checks that the target file exists
    assert Path(fd.target.path) == moved / name
    app.state.set_target(None)
    app.load_design_bytes("design.json", (moved / "design.json").read_bytes())
    assert app.state.design.target.path == stored
    # a design whose target is nowhere to be found still opens; the Target tab names the missing file
    data["target"]["path"] = "nothere.ply"
    app.load_design_bytes("other.json", json.dumps(data).encode())
    assert app.overlay_worker.wait_idle(30)
    assert wait_for(lambda: app.target_error is not None and "nothere.ply" in app.target_error, 30)


def test_block_numbers_stay_within_their_cells_on_any_board(app):
    """Block numbers are sized in the scene as a fraction of a cell (a 30 x 30 board's numbers are as small as its
    cells) and keep the fabrication sheet's numbering."""
    from solver.model.snags import snag_blocks

    for size in (9, 30):
        app.state.set_size(size, size)
        p = np.zeros((size, size), bool)
        p[1, 1] = p[3, 3:6] = p[size - 2, size - 2] = True
        app.state.set_pattern(p)
        h = app.layout.h
        shown = [lab for lab in app._labels if lab.visible]
        assert len(shown) == 3
        block, n = snag_blocks(app.state.design.weave, app.state.design.theta)
        for k, lab in enumerate(shown):
            assert lab.font_size_mode == "scene" and lab.font_scene_height <= 0.5 * h
            assert lab.text == str(k + 1)
            cell = np.flatnonzero(block == k)
            centres = app.layout.cell_centres()[cell]
            assert np.min(np.linalg.norm(centres[:, :2] - np.asarray(lab.position)[:2], axis=1)) < 1e-6


# ------------------------------------------------------------------ long target names in the panel
@pytest.mark.parametrize("name", ["calf_9x9", "x" * 28, "openlimb_skin_patch_12.3_-45.6_78.9_94.5mm", "a" * 29, "ab" * 80])
def test_display_name_keeps_start_and_end_around_one_ellipsis(name):
    short = ov.display_name(name)
    if len(name) <= ov.DISPLAY_NAME_CHARS:
        assert short == name
        return
    assert len(short) == ov.DISPLAY_NAME_CHARS and short.count("…") == 1
    head, tail = short.split("…")
    assert name.startswith(head) and name.endswith(tail) and abs(len(head) - len(tail)) <= 1
    assert ov.display_name(name, limit=10) == name[:5] + "…" + name[-4:]
    with pytest.raises(ValueError, match="limit 2"):
        ov.display_name(name, limit=2)


def test_a_long_cut_patch_name_is_shortened_in_the_panel_only(app, small_target):
    """A patch cut from an upload with a long name: the Target tab shows the name shortened, the dropdown's hover
    hint and the design keep the full one."""
    assert _wait_all(app)
    app.state.set_size(3, 3)  # a patch the size of the small cap
    long_name = "left_calf_scan_of_the_second_volunteer_session_three.ply"
    app.load_target_bytes(long_name, _ply_bytes(small_target))
    assert _wait_all(app)
    ref = app.cut_patch_at(app.target.closest(app.target.centroid[None])[1][0])
    assert _wait_all(app) and app.overlay is not None
    full = ref.path.stem
    assert app.target.name == full and len(full) > ov.DISPLAY_NAME_CHARS and full.startswith("left_calf_scan")
    assert app.state.design.target.path == ref.path  # the design keeps the real file
    shown = re.sub(r"\\(.)", r"\1", app.target_md.content)  # the markdown's escapes: "_" is text, not emphasis
    assert f"**{ov.display_name(full)}**" in shown and full not in shown
    assert ref.path.name in app.target_dd.hint
