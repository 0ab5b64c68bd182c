"""Browser tests: real headless Chromium (Debian's /usr/bin/chromium) against the real app server.

Outside CI (env CI unset) they skip when chromium or Playwright is missing; in CI they must run.
Screenshots go to $SNAGSTUDIO_SCREENSHOTS (if set), e.g. for the README.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
import time
from pathlib import Path
from urllib.parse import urlparse

import numpy as np
import pytest

pytestmark = pytest.mark.slow  # a browser and the app server per test: minutes in all

CHROMIUM = "/usr/bin/chromium"
FLAGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]

if not os.environ.get("CI"):
    if not Path(CHROMIUM).exists() or shutil.which(CHROMIUM) is None:
        pytest.skip("chromium not installed (apt-get install chromium); browser tests run in CI", allow_module_level=True)
    pytest.importorskip("playwright.sync_api", reason="playwright not installed; browser tests run in CI")

from playwright.sync_api import sync_playwright  # noqa: E402


#: waits that include a process's first solve, first target and first registration (imports and first-use setup;
#: nothing is compiled at run time), with a wide margin for a loaded 2-core machine
FIRST_USE_MS = 90000


def wait_until(pred, timeout=60.0, step=0.05):
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        if pred():
            return True
        time.sleep(step)
    return pred()


@pytest.fixture(scope="module")
def browser():
    profile = tempfile.mkdtemp(prefix="snagstudio-chromium-")
    with sync_playwright() as pw:
        # launch() refuses --user-data-dir; a persistent context on a fresh folder is Playwright's way to pass it
        ctx = pw.chromium.launch_persistent_context(
            profile, executable_path=CHROMIUM, headless=True, args=FLAGS, viewport={"width": 1280, "height": 720}, accept_downloads=True
        )
        yield ctx
        ctx.close()
    shutil.rmtree(profile, ignore_errors=True)


@pytest.fixture
def app(tmp_path):
    from snagstudio.app.server import SnagStudioApp

    a = SnagStudioApp(port=0, autosave_path=tmp_path / "autosave.json", shadows=False, idle_seconds=0.2).start()
    yield a
    a.stop()


@pytest.fixture
def page(browser, app):
    pg = browser.new_page()
    # generous deadlines for every Playwright action: on 2 busy cores a click on a tab can take longer than
    # Playwright's default 30 s; each wait below still ends as soon as the app's state says so
    pg.set_default_timeout(FIRST_USE_MS)
    requests = []
    pg.on("request", lambda r: requests.append(r.url))
    pg.goto(app.url)
    pg.wait_for_function("() => !document.body.innerText.includes('Connecting')", timeout=FIRST_USE_MS)
    pg.wait_for_function(
        "() => window.__viserMutable && window.__viserMutable.nodeRefFromName['/surface/substrate']", timeout=FIRST_USE_MS, polling=100
    )
    # the click script (snagstudio/app/clicks.py) has announced itself: the server takes this page's clicks from it
    pg.wait_for_function("() => window.__snagClicks && window.__snagClicks.hello", timeout=FIRST_USE_MS, polling=100)
    assert wait_until(lambda: len(app._click_pages) > 0, 60)
    pg.requests = requests
    yield pg
    pg.close()


def surface_positions(page, name):
    return page.evaluate(
        """(name) => { const o = window.__viserMutable.nodeRefFromName[name]; if (!o) return null;
             let out = null; o.traverse(c => { if (c.isMesh && out === null)
               out = Array.from(c.geometry.attributes.position.array); }); return out; }""",
        name,
    )


def canvas_box(page):
    """The 3D canvas's rectangle in page pixels (read in the page: no actionability wait)."""
    return page.evaluate("""() => { const r = window.__viserMutable.canvas.getBoundingClientRect();
                                    return {x: r.left, y: r.top, width: r.width, height: r.height}; }""")


def cell_pixel(app, page, i, j):
    """Project board cell (i, j) into page pixels with the client's camera."""
    return scene_pixel(app, page, app.layout.cell_centres()[i * app.layout.N + j])


def scene_pixel(app, page, p):
    """Project a scene point into page pixels with the client's camera."""
    from viser import transforms as tf

    client = next(iter(app.server.get_clients().values()))
    cam = client.camera
    R = tf.SO3(np.asarray(cam.wxyz)).as_matrix()  # camera -> world, OpenCV axes (+z forward, +y down)
    pc = R.T @ (p - np.asarray(cam.position))
    box = canvas_box(page)
    f = 0.5 * box["height"] / np.tan(0.5 * cam.fov)
    return box["x"] + box["width"] / 2 + f * pc[0] / pc[2], box["y"] + box["height"] / 2 + f * pc[1] / pc[2]


def shot(page, name):
    out = os.environ.get("SNAGSTUDIO_SCREENSHOTS")
    if out:
        Path(out).mkdir(parents=True, exist_ok=True)
        page.screenshot(path=str(Path(out) / name))


def close_notifications(page):
    """Close every notification (viser's "software WebGL" notice, GA started/finished) before a picture."""
    for _ in range(10):  # in the page: a notification that closes by itself meanwhile is no error
        n = page.evaluate("""() => { const b = document.querySelectorAll('button.mantine-Notification-closeButton');
                                     b.forEach(x => x.click()); return b.length; }""")
        page.wait_for_timeout(300)  # the close animation
        if n == 0:
            break


def node_visible_js(name, visible):
    """A page predicate: scene node ``name`` exists and its visibility is ``visible``."""
    want = "true" if visible else "false"
    return f"""() => {{ const o = window.__viserMutable.nodeRefFromName[{json.dumps(name)}];
                        return !!o && o.visible === {want}; }}"""


def run_ga(app, page, timeout, **settings):
    """Choose the paper's GA, set its inputs, press Start in the Inverse tab, wait until the run ends and the page
    says so."""
    app.ga_method.value = "paper-ga"
    for k, v in settings.items():
        app.ga_inputs[k].value = v
    page.get_by_role("tab", name="Inverse").click()
    page.get_by_role("button", name="Start search").click()
    assert wait_until(lambda: app.ga.status().out is not None, 60)
    assert app.ga.wait(timeout)
    st = app.ga.status()
    assert st.error is None
    page.wait_for_function("() => document.body.innerText.includes('maximum number of generations')", timeout=FIRST_USE_MS, polling=100)
    return st


def test_page_loads_offline_and_click_changes_shape(app, page):
    assert app.worker.wait_idle(30)
    assert wait_until(lambda: surface_positions(page, "/surface/top") is not None)
    before = surface_positions(page, "/surface/top")
    shot(page, "app-start.png")
    x, y = cell_pixel(app, page, 1, 1)
    page.mouse.click(x, y)  # the click script sends it, hovered or not (clicks.py)
    assert wait_until(lambda: app.state.version > 0, 60)
    assert bool(app.state.design.pattern[1, 1]), "board click did not toggle cell (1, 1)"
    assert app.state.design.pattern.sum() == 2
    # the browser's own geometry of the snag tops changes (a second snag adds triangles)
    assert wait_until(lambda: surface_positions(page, "/surface/top") != before, 60)
    assert app.worker.wait_idle(30)
    page.wait_for_timeout(500)
    shot(page, "app-two-snags.png")
    # data: and blob: URLs are made inside the page; everything with a host must be this machine
    away = [u for u in page.requests if urlparse(u).scheme not in ("data", "blob") and urlparse(u).hostname != "127.0.0.1"]
    assert page.requests and not away, f"requests left 127.0.0.1: {away}"


def test_saved_design_loads_back_identically(app, page, tmp_path):
    app.state.rectangle((0, 0), (1, 2))
    saved = app.state.design.pattern.copy()
    page.get_by_role("tab", name="File").click()
    with page.expect_download(timeout=FIRST_USE_MS) as dl:
        page.get_by_role("button", name="Download design (JSON)").click()
    path = tmp_path / "saved.json"
    dl.value.save_as(path)
    data = json.loads(path.read_text())
    assert data["format"] == "snagstudio-design"
    app.state.clear()
    assert not app.state.design.pattern.any()
    page.locator("input[type=file]").first.set_input_files(str(path))
    assert wait_until(lambda: np.array_equal(app.state.design.pattern, saved), 60)
    assert app.state.design.material == app.state.design.material.__class__()


def test_bad_upload_is_a_notification(app, page, tmp_path):
    before = app.state.design
    bad = tmp_path / "broken.json"
    bad.write_text("{ this is not json")
    page.get_by_role("tab", name="File").click()
    page.locator("input[type=file]").first.set_input_files(str(bad))
    page.wait_for_function("() => document.body.innerText.includes('broken.json')", timeout=FIRST_USE_MS, polling=100)
    assert app.state.design is before


def test_default_target_shows_the_deviation_colormap(app, page):
    assert app.worker.wait_idle(30) and app.overlay_worker.wait_idle(30)
    assert app.target is not None, app.target_error
    page.get_by_role("tab", name="Target").click()
    # the legend and the numbers (RMS, max, fitness) reach the page
    page.wait_for_function("() => document.body.innerText.includes('deviation δ/L̄')", timeout=FIRST_USE_MS, polling=100)
    page.wait_for_function("() => /RMS δ\\s*[0-9.]+ mm/.test(document.body.innerText)", timeout=FIRST_USE_MS, polling=100)
    text = page.evaluate("() => document.body.innerText")
    assert "fitness L" in text and f"{app.overlay.fitness:.4g}" in text
    # the colormap mesh in the browser carries per-vertex colours
    has_colours = page.wait_for_function(
        """() => { const o = window.__viserMutable.nodeRefFromName['/target/deviation']; if (!o) return false;
             let ok = false; o.traverse(c => { if (c.isMesh && c.geometry.attributes.color) ok = true; }); return ok; }""",
        timeout=FIRST_USE_MS,
        polling=100,
    )
    assert has_colours
    if os.environ.get("SNAGSTUDIO_SCREENSHOTS"):  # the README picture: default sheet, calf target, δ/L̄ colormap
        close_notifications(page)
        page.wait_for_timeout(500)
        shot(page, "app-calf-deviation.png")


def test_short_ga_run_and_apply(app, page):
    from solver.geometry.targets import sphere_cap
    from snagstudio.targets import save_mesh

    cap = sphere_cap(60.0, size=31.5, resolution=9)
    path = Path(app.work_dir) / "cap.ply"
    save_mesh(path, cap.vertices, cap.faces)
    app.state.set_size(3, 3)
    app.state.set_target({"path": str(path), "scale": 1.0})
    st = run_ga(app, page, 120, population=4, generations=1, elites=1, workers=1, seed=1)
    assert st.pattern is not None
    app.state.set_pattern(~st.pattern)
    page.get_by_role("button", name="Apply best pattern to the editor").click()
    assert wait_until(lambda: np.array_equal(app.state.design.pattern, st.pattern), 60)
    # the best shape stands behind the board of its own weave only
    assert app.ga_best_worker.wait_idle(60)
    page.wait_for_function(node_visible_js("/ga/best", True), timeout=FIRST_USE_MS, polling=100)
    app.state.set_weave("cone", {"n": 3})
    page.wait_for_function(node_visible_js("/ga/best", False), timeout=FIRST_USE_MS, polling=100)
    assert not app._ga_best_label.visible  # viser draws labels on its 2D canvas: no node to ask in the page
    app.state.undo()  # back on the run's 3 x 3 sheet
    page.wait_for_function(node_visible_js("/ga/best", True), timeout=FIRST_USE_MS, polling=100)


def test_a_budgeted_descent_shows_best_l_against_solves_and_its_best_shape(app, page):
    """The Inverse tab's default method on a 3 x 3 sheet and a small cap, with a solve budget typed into the page:
    the run spends exactly that budget, the page shows best L and the solves used, the plot of best L against
    solves appears, and the best pattern's shape stands behind the board."""
    from solver.geometry.targets import sphere_cap
    from snagstudio.targets import save_mesh

    cap = sphere_cap(60.0, size=31.5, resolution=9)
    path = Path(app.work_dir) / "cap.ply"
    save_mesh(path, cap.vertices, cap.faces)
    app.state.set_size(3, 3)
    app.state.set_target({"path": str(path), "scale": 1.0})
    app.ga_inputs["workers"].value = 1
    page.get_by_role("tab", name="Inverse").click()
    assert app.ga_method.value == "descent"  # the library's default method
    budget = page.get_by_label("Solve budget", exact=False)
    budget.fill("30")
    budget.press("Tab")
    assert wait_until(lambda: app.ga_inputs["max_solves"].value == 30, 30)
    page.wait_for_function("() => document.body.innerText.includes('at most 30 solves')", timeout=FIRST_USE_MS, polling=100)
    page.get_by_role("button", name="Start search").click()
    assert wait_until(lambda: app.ga.status().out is not None, 60)
    assert app.ga.wait(120)
    st = app.ga.status()
    assert st.error is None and st.method == "descent" and st.solves == 30 and st.reason == "solve budget reached"
    best = f"best L {st.history['best'][-1]:.4g} after 30 solves"
    page.wait_for_function(
        f"""() => {{ const t = document.body.innerText;
                                         return t.includes('solve budget reached') && t.includes('30 solves of 30')
                                                && t.includes({json.dumps(best)}); }}""",
        timeout=FIRST_USE_MS,
        polling=100,
    )
    # the plot: uPlot's title and its drawn canvas
    page.wait_for_function(
        """() => [...document.querySelectorAll('.u-title')].some(e =>
                                  e.textContent === 'best L against solves' && e.closest('.uplot')
                                  && e.closest('.uplot').querySelector('canvas').width > 0)""",
        timeout=FIRST_USE_MS,
        polling=100,
    )
    x, best_l = app.ga_plot.data
    assert x[-1] == 30 and np.all(np.diff(best_l) <= 0) and best_l[-1] == st.history["best"][-1]
    # the result: its shape behind the board, and the pattern in the editor
    assert st.pattern is not None and st.pattern.shape == (3, 3)
    assert app.ga_best_worker.wait_idle(60)
    page.wait_for_function(node_visible_js("/ga/best", True), timeout=FIRST_USE_MS, polling=100)
    app.state.set_pattern(~st.pattern)
    page.get_by_role("button", name="Apply best pattern to the editor").click()
    assert wait_until(lambda: np.array_equal(app.state.design.pattern, st.pattern), 60)
    shot(page, "app-descent.png")


def test_a_descent_started_from_the_boards_pattern(app, page):
    """Tick "Start from the board's pattern" in the page with three snags on a 3 x 3 board: the estimate names them,
    the run solves that pattern first, spends its small budget and the page says where it started."""
    from snagstudio.app.tabs.inverse import FROM_BOARD_LABEL
    from solver.design.state import pack
    from solver.geometry.targets import sphere_cap
    from snagstudio.targets import save_mesh

    cap = sphere_cap(60.0, size=31.5, resolution=9)
    path = Path(app.work_dir) / "cap.ply"
    save_mesh(path, cap.vertices, cap.faces)
    app.state.set_size(3, 3)
    app.state.set_target({"path": str(path), "scale": 1.0})
    painted = np.zeros((3, 3), dtype=bool)
    painted[0, 0] = painted[0, 1] = painted[1, 0] = True  # the transpose maps it onto itself: its own cache key
    app.state.set_pattern(painted)
    app.ga_inputs["workers"].value = 1
    app.ga_inputs["max_solves"].value = 8
    page.get_by_role("tab", name="Inverse").click()
    page.get_by_label(FROM_BOARD_LABEL).check()
    assert wait_until(lambda: app.ga_from_board.value, 30)
    page.wait_for_function(
        '() => document.body.innerText.includes("the first descent refines the board\'s 3 snags")', timeout=FIRST_USE_MS, polling=100
    )
    page.get_by_role("button", name="Start search").click()
    assert wait_until(lambda: app.ga.status().out is not None, 60)
    assert app.ga.wait(120)
    st = app.ga.status()
    assert st.error is None and st.reason == "solve budget reached" and st.solves == 8 and st.start == (0, 1, 3)
    assert next(iter(app.ga.last_result.ga.state.cache)) == pack(painted.ravel())
    page.wait_for_function(
        "() => document.body.innerText.includes('8 solves of 8, from a pattern of 3 snags')", timeout=FIRST_USE_MS, polling=100
    )


@pytest.mark.skipif(not os.environ.get("SNAGSTUDIO_SCREENSHOTS"), reason="README screenshot only (SNAGSTUDIO_SCREENSHOTS)")
def test_readme_screenshot_of_an_inverse_run(app, page):
    """The Inverse tab after a short budgeted descent (the default method) on the default 9 x 9 sheet and calf
    target: progress, the plot of best L against solves and the best shape so far (behind the board)."""
    assert app.worker.wait_idle(30) and app.overlay_worker.wait_idle(30)
    assert app.target is not None, app.target_error
    page.set_viewport_size({"width": 1280, "height": 860})  # room for the plot
    app.ga_inputs["workers"].value = 2
    app.ga_inputs["max_solves"].value = 300
    page.get_by_role("tab", name="Inverse").click()
    page.get_by_role("button", name="Start search").click()
    assert wait_until(lambda: app.ga.status().out is not None, 60)
    assert app.ga.wait(600)
    st = app.ga.status()
    assert st.error is None
    page.wait_for_function("() => document.body.innerText.includes('solve budget reached')", timeout=FIRST_USE_MS, polling=100)
    assert st.best_pattern is not None
    assert app.ga_best_worker.wait_idle(60)
    page.wait_for_function("() => !!window.__viserMutable.nodeRefFromName['/ga/best']", timeout=FIRST_USE_MS, polling=100)
    app.frame_view()  # as "Frame all" in the Design tab: board, shape and the best shape behind them
    page.wait_for_function(f"() => {{ const s = ({VIEW_JS})(); return s && s.inside; }}", timeout=FIRST_USE_MS, polling=200)
    close_notifications(page)
    page.wait_for_timeout(800)
    # the panel scrolls: bring the progress and the plot of best L against solves into the picture
    page.evaluate("() => document.querySelector('.uplot').scrollIntoView({block: 'end'})")
    page.wait_for_timeout(300)
    shot(page, "app-inverse.png")


def test_switch_to_a_cone_changes_the_shape(app, page):
    assert app.worker.wait_idle(30)
    before = surface_positions(page, "/surface/substrate")
    page.get_by_role("tab", name="Weave").click()
    # viser's dropdown: the input in the row labelled "Weave", then the option
    row = page.locator("xpath=//*[normalize-space(text())='Weave']/ancestor::div[contains(@class,'Flex-root')][1]")
    row.locator("input").first.click()
    page.locator("div[role='option']", has_text="cone").first.click()
    assert wait_until(lambda: app.state.design.weave_kind == "cone", 60), "the weave dropdown did not reach the app"
    assert app.state.design.n_cells == 147
    # the browser's surface becomes the cone: 147 cells instead of 81, a 3D shape instead of a flat sheet
    assert wait_until(lambda: (surface_positions(page, "/surface/substrate") or before) != before, 90)
    assert app.worker.wait_idle(60)
    pos = np.asarray(surface_positions(page, "/surface/substrate")).reshape(-1, 3)
    assert len(pos) == len(app.shape.nodes) != len(np.asarray(before).reshape(-1, 3))
    if os.environ.get("SNAGSTUDIO_SCREENSHOTS"):  # the README picture: the paper's three sparse snags, no target
        from snagstudio.app.design import cell_index

        index = cell_index(app.state.design)
        app.state.set_target(None)
        app.state.paint(index.lookup([0, 1, 2], [2, 4, 1], [4, 2, 1]), True)
        assert app.worker.wait_idle(60) and app.overlay_worker.wait_idle(30)
        page.get_by_role("tab", name="Design").click()
        close_notifications(page)  # viser's "software WebGL" notice
        page.wait_for_timeout(1500)  # the picture only: let the last frame render
        shot(page, "app-cone.png")


def board_colours(page):
    """The board's per-cell colours as the browser holds them ((P * 3) floats, instance k = cell k), None before the
    board is drawn (viser draws it as an InstancedMesh2, whose colours are read with getColorAt)."""
    return page.evaluate(
        """() => { const o = window.__viserMutable.nodeRefFromName['/board/cells']; if (!o) return null;
             let out = null; o.traverse(c => { if (out !== null || !c.isInstancedMesh) return;
               if (c.getColorAt && c.count) { out = []; const col = c.material.color.clone();
                 for (let i = 0; i < c.count; i++) { c.getColorAt(i, col); out.push(col.r, col.g, col.b); } }
               else if (c.geometry.attributes.instanceColor) out = Array.from(c.geometry.attributes.instanceColor.array); });
             return out; }"""
    )


def test_rapid_clicks_all_land(app, page):
    """20 clicks on 20 different cells in about 2 s: every one toggles its cell."""
    assert app.worker.wait_idle(60)
    app.state.clear()
    assert app.worker.wait_idle(60)
    N = app.layout.N
    cells = [(i, j) for i in range(1, 8) for j in range(1, 8) if (i + j) % 2 == 0][:20]
    pts = [cell_pixel(app, page, i, j) for i, j in cells]
    page.mouse.move(*pts[0])
    page.wait_for_timeout(300)  # hover first
    t0 = time.monotonic()
    for x, y in pts:
        page.mouse.click(x, y)
        page.wait_for_timeout(100)  # a designer's pace: 10 clicks a second
    burst = time.monotonic() - t0
    want = np.zeros_like(app.state.design.pattern)
    for i, j in cells:
        want[i, j] = True
    landed = wait_until(lambda: int(app.state.design.pattern.sum()) == len(cells), 60)
    print(f"burst {burst:.2f} s, landed after {time.monotonic() - t0:.2f} s")
    assert landed and np.array_equal(app.state.design.pattern, want), (
        f"{int(app.state.design.pattern.sum())} of {len(cells)} clicks landed (burst {burst:.1f} s)"
    )
    assert N == 9


def test_clicking_the_coloured_substrate_toggles_its_cell(app, page):
    """With the deviation colormap drawn in place of the substrate, a click on it still toggles the cell."""
    assert app.worker.wait_idle(60) and app.overlay_worker.wait_idle(60)
    assert app.overlay is not None and app.colour_cb.value
    page.wait_for_function(node_visible_js("/target/deviation", True), timeout=FIRST_USE_MS, polling=100)
    page.wait_for_function(node_visible_js("/surface/substrate", False), timeout=FIRST_USE_MS, polling=100)
    shape = app.shape
    i, j = 1, 6
    p = i * app.layout.N + j
    assert not app.state.design.pattern[i, j]
    tri = np.flatnonzero((sc_triangle_cells(shape) == p) & (np.asarray(shape.triangle_kind) == 0))
    s, off = app._surface_xf
    centre = s * np.asarray(shape.nodes)[np.asarray(shape.triangles)[tri]].reshape(-1, 3).mean(axis=0) + off
    x, y = scene_pixel(app, page, centre)
    version = app.state.version
    page.mouse.click(x, y)
    assert wait_until(lambda: app.state.version > version, 60), "the click on the colormap changed nothing"
    assert app.state.design.pattern[i, j], "the click toggled another cell"
    assert int(app.state.design.pattern.sum()) == 2


def sc_triangle_cells(shape):
    from snagstudio.app.scene import triangle_cells

    return triangle_cells(shape)


def notification_text_js(*parts):
    """A page predicate: one notification's text holds every part."""
    return f"""() => Array.from(document.querySelectorAll('.mantine-Notification-root')).some(
                 n => {json.dumps(list(parts))}.every(p => n.innerText.includes(p)))"""


def test_a_ply_that_is_not_a_mesh_is_reported_and_not_kept(app, page, tmp_path):
    assert app.worker.wait_idle(60)
    before = app.state.design
    bad = tmp_path / "notmesh.ply"
    bad.write_text("hello, this is no mesh\n")
    page.get_by_role("tab", name="Target").click()
    page.locator(f"#file_upload_{app.target_up._impl.uuid}").set_input_files(str(bad))
    page.wait_for_function(notification_text_js("notmesh.ply", "not a PLY mesh"), timeout=FIRST_USE_MS, polling=100)
    assert app.state.design is before
    assert not list((Path(app.work_dir) / "targets").glob("notmesh*"))
    # the server lives on: a click still lands
    x, y = cell_pixel(app, page, 2, 2)
    page.mouse.click(x, y)
    assert wait_until(lambda: bool(app.state.design.pattern[2, 2]), 60)


def test_a_too_large_upload_is_refused_before_the_transfer_and_the_error_stays(app, page, tmp_path):
    from snagstudio.app.tabs.target import TARGET_UPLOAD_LIMIT

    assert app.worker.wait_idle(60)
    big = tmp_path / "huge.stl"
    with open(big, "wb") as f:  # sparse: no 50 MB written
        f.truncate(TARGET_UPLOAD_LIMIT + 1)
    page.get_by_role("tab", name="Target").click()
    t0 = time.monotonic()
    page.locator(f"#file_upload_{app.target_up._impl.uuid}").set_input_files(str(big))
    page.wait_for_function(notification_text_js("huge.stl", "larger than", "nothing was uploaded"), timeout=60000, polling=100)
    refused_after = time.monotonic() - t0
    assert app.upload_refusals == 1
    assert not app.server.gui._current_file_upload_states, "the transfer was not stopped"
    assert not list((Path(app.work_dir) / "targets").glob("huge*"))
    # still there well after viser's default auto-close (4 s), until the user closes it
    page.evaluate("() => { window.__t_refused = performance.now(); }")
    page.wait_for_function("() => performance.now() - window.__t_refused > 6000", timeout=FIRST_USE_MS, polling=200)
    assert page.evaluate(notification_text_js("huge.stl", "larger than"))
    print(f"refused after {refused_after:.2f} s")


def test_an_upload_shows_progress_on_its_own_page_only(browser, app, page, tmp_path):
    """A second page open on the app sees no "Uploading undefined" notice while the first one uploads."""
    other = browser.new_page()
    other.set_default_timeout(FIRST_USE_MS)  # as the page fixture: a busy machine is slow, not wrong
    try:
        other.goto(app.url)
        other.wait_for_function("() => window.__snagClicks && window.__snagClicks.hello", timeout=FIRST_USE_MS, polling=100)
        other.get_by_role("tab", name="File").click()  # its upload button is drawn: it would show the notice
        app.state.rectangle((0, 0), (1, 1))
        path = tmp_path / "two.json"
        from snagstudio.app.design import design_to_json

        path.write_text(design_to_json(app.state.design))
        app.state.clear()
        page.get_by_role("tab", name="File").click()
        page.locator(f"#file_upload_{app.load_up._impl.uuid}").set_input_files(str(path))
        # the uploading page has its progress notice (it closes by itself a few seconds after the end)
        page.wait_for_function(notification_text_js("Uploading two.json"), timeout=FIRST_USE_MS, polling=50)
        page.wait_for_function(notification_text_js("Design loaded", "two.json"), timeout=FIRST_USE_MS, polling=100)
        # a notice to every page after the upload's acks: once the other page shows it, it has had them all
        app.notify("marker", "after the upload")
        other.wait_for_function(notification_text_js("marker"), timeout=FIRST_USE_MS, polling=100)
        texts = other.evaluate("() => Array.from(document.querySelectorAll('.mantine-Notification-root')).map(n => n.innerText)")
        assert not [t for t in texts if "Uploading" in t], texts
    finally:
        other.close()


#: what the page draws: every board cell centre and substrate vertex projected with the page's own camera, whether
#: all lie in the canvas left of the GUI panel, and the board's cell pitch in pixels
VIEW_JS = """() => {
  const M = window.__viserMutable, cam = M.camera, r = M.canvas.getBoundingClientRect();
  const tabs = document.querySelector('[role=tablist]');
  const right = tabs ? Math.min(r.right, tabs.getBoundingClientRect().left) : r.right;
  const v = cam.position.clone(), px = [];
  cam.updateMatrixWorld();
  function put() { v.project(cam); px.push([r.left + (v.x + 1) / 2 * r.width, r.top + (1 - v.y) / 2 * r.height]); }
  const board = M.nodeRefFromName['/board/cells'], sub = M.nodeRefFromName['/surface/substrate'];
  if (!board || !sub) return null;
  let cells = 0;
  board.traverse(c => { if (!c.isInstancedMesh) return; const m = c.matrixWorld.clone();
    for (let i = 0; i < c.count; i++) { c.getMatrixAt(i, m); v.set(0, 0, 0).applyMatrix4(m).applyMatrix4(c.matrixWorld);
                                        put(); cells++; } });
  const pitch = cells > 1 ? Math.hypot(px[1][0] - px[0][0], px[1][1] - px[0][1]) : 0;
  sub.traverse(c => { if (!c.isMesh) return; const a = c.geometry.attributes.position.array;
    for (let i = 0; i < a.length; i += 3) { v.set(a[i], a[i + 1], a[i + 2]).applyMatrix4(c.matrixWorld); put(); } });
  const inside = px.every(p => p[0] >= r.left && p[0] <= right && p[1] >= r.top && p[1] <= r.bottom);
  return {inside: inside, cells: cells, pitch: pitch, points: px.length, right: right};
}"""


def test_the_view_frames_board_and_shape_on_every_weave_change_and_on_frame_all(app, page):
    assert app.worker.wait_idle(60)
    page.wait_for_function(f"() => {{ const s = ({VIEW_JS})(); return s && s.inside; }}", timeout=FIRST_USE_MS, polling=200)
    frames = app.frames
    app.state.set_weave("saddle", {"n": 5})
    assert wait_until(
        lambda: app.frames > frames and app.shape is not None and app._shape_design.weave_key == app.state.design.weave_key, 120
    )
    n = app.state.design.n_cells
    page.wait_for_function(
        f"() => {{ const s = ({VIEW_JS})(); return s && s.cells === {n} && s.inside; }}", timeout=FIRST_USE_MS, polling=200
    )
    view = page.evaluate(VIEW_JS)
    print(f"saddle n = 5: cell pitch {view['pitch']:.1f} px")
    assert view["pitch"] >= 10, view  # the start view showed these cells 9 px wide
    # the user zooms in (the mouse wheel over the view) until part of the scene is out of view; "Frame all" brings
    # board and shape back
    box = canvas_box(page)
    page.mouse.move(box["x"] + 0.35 * box["width"], box["y"] + 0.5 * box["height"])
    for _ in range(20):
        page.mouse.wheel(0, -400)
        if wait_until(lambda: not page.evaluate(VIEW_JS)["inside"], 5):
            break
    page.wait_for_function(f"() => {{ const s = ({VIEW_JS})(); return s && !s.inside; }}", timeout=FIRST_USE_MS, polling=200)
    page.get_by_role("tab", name="Design").click()
    page.get_by_role("button", name="Frame all").click()
    page.wait_for_function(f"() => {{ const s = ({VIEW_JS})(); return s && s.inside; }}", timeout=FIRST_USE_MS, polling=200)


#: where ``text`` is shown in the GUI panel, whether every visible piece of text of that panel ends left of the
#: panel's right edge (a long unbroken name runs past it) and nothing in it scrolls sideways
PANEL_FITS_JS = """(text) => {
  const w = document.createTreeWalker(document.body, NodeFilter.SHOW_TEXT);
  let n, at = null;
  while ((n = w.nextNode())) if (n.textContent.includes(text)) { at = n.parentElement; break; }
  const panel = at && at.closest('.mantine-ScrollArea-viewport');
  if (!panel) return null;
  const right = panel.getBoundingClientRect().right, range = document.createRange();
  let widest = -Infinity, over = [];
  const t = document.createTreeWalker(panel, NodeFilter.SHOW_TEXT);
  while ((n = t.nextNode())) { range.selectNodeContents(n); const r = range.getBoundingClientRect();
    if (r.width > 0) { widest = Math.max(widest, r.right); if (r.right > right + 0.5) over.push(n.textContent); } }
  return {right: right, widest: widest, over: over, scroll: panel.scrollWidth, client: panel.clientWidth,
          fits: over.length === 0 && panel.scrollWidth <= panel.clientWidth};
}"""


def test_a_long_cut_patch_name_fits_the_panel(app, page, tmp_path):
    """A patch cut from an upload with a long file name: the Target tab shows its shortened name, and nothing in
    the panel runs past the panel's right edge."""
    import trimesh
    from snagstudio.app import overlay as ov
    from solver.geometry.targets import sphere_cap

    assert app.worker.wait_idle(60)
    cap = sphere_cap(60.0, size=31.5, resolution=9)
    app.state.set_size(3, 3)
    data = trimesh.Trimesh(cap.vertices, cap.faces, process=False).export(file_type="ply")
    app.load_target_bytes("left_calf_scan_of_the_second_volunteer_session_three.ply", data)
    assert app.overlay_worker.wait_idle(60) and app.target is not None
    ref = app.cut_patch_at(app.target.closest(app.target.centroid[None])[1][0])
    assert app.worker.wait_idle(60) and app.overlay_worker.wait_idle(60)
    short = ov.display_name(ref.path.stem)
    assert short != ref.path.stem
    page.get_by_role("tab", name="Target").click()
    page.wait_for_function(
        f"() => /RMS δ/.test(document.body.innerText) && document.body.innerText.includes({json.dumps(short)})",
        timeout=FIRST_USE_MS,
        polling=100,
    )
    fit = page.evaluate(PANEL_FITS_JS, short)
    print(f"target panel: text ends at {fit['widest']:.0f} px, panel edge {fit['right']:.0f} px")
    assert fit and fit["fits"], fit


def test_drag_paints_every_cell_entered_and_reports_its_latency(app, page):
    """A drag along an L of 10 board cells (right along a row, then up a column): every cell the pointer entered is
    snagged, no other. The output gives what a pointermove costs this page when hovering and when dragging, the time
    per cell from the press until the app has all 10, and how long after the release the page's board shows them."""
    import threading

    assert app.worker.wait_idle(60)
    app.state.clear()
    assert app.worker.wait_idle(60)
    cells = [(2, j) for j in range(1, 7)] + [(i, 6) for i in range(3, 7)]
    steps = 4  # pointermoves from one cell centre to the next
    want = np.zeros_like(app.state.design.pattern)
    for c in cells:
        want[c] = True
    pts = [cell_pixel(app, page, i, j) for i, j in cells]
    assert not app.state.design.pattern.any()
    # the cleared board has reached the page when all its cells have one colour: the reference below
    assert wait_until(lambda: (c := board_colours(page)) is not None and len({tuple(c[k : k + 3]) for k in range(0, len(c), 3)}) == 1, 60)
    before = np.asarray(board_colours(page))
    landed: dict[tuple, float] = {}
    done = threading.Event()

    def watch():  # the app's state, polled: when each cell of the path became a snag
        while not done.is_set():
            pat = app.state.design.pattern
            now = time.monotonic()
            for c in cells:
                if c not in landed and pat[c]:
                    landed[c] = now
            time.sleep(0.005)

    watcher = threading.Thread(target=watch, daemon=True)
    watcher.start()
    page.mouse.move(*pts[0])
    page.wait_for_timeout(300)  # hover first, as a hand does
    th = time.monotonic()
    for x, y in pts[1:4] + pts[:1]:  # the same kind of moves without the button: what a pointermove costs this page
        page.mouse.move(x, y, steps=steps)
    hover_ms = (time.monotonic() - th) / (4 * steps) * 1e3
    v0 = app.state.version
    page.mouse.down()
    t0 = time.monotonic()
    for x, y in pts[1:]:
        page.mouse.move(x, y, steps=steps)  # Playwright returns once the page has taken each pointermove
    page.mouse.up()
    t_up = time.monotonic()
    try:
        all_in = wait_until(lambda: len(landed) == len(cells), 120, step=0.01)
    finally:
        done.set()
        watcher.join(5)
    t_all = max(landed.values()) if landed else float("nan")
    assert all_in, f"{len(landed)} of {len(cells)} cells entered were snagged: missing {set(cells) - set(landed)}"
    assert app.worker.wait_idle(120)
    extra = np.argwhere(app.state.design.pattern & ~want).tolist()
    assert np.array_equal(app.state.design.pattern, want), f"cells not entered were snagged: {extra}"
    # the page's board: exactly the path's cells have changed colour
    path_ids = sorted(i * app.layout.N + j for i, j in cells)

    def page_shows_path():
        now = board_colours(page)
        if now is None or len(now) != len(before):
            return False
        changed = np.flatnonzero(np.abs(np.asarray(now) - before).reshape(-1, 3).max(axis=1) > 1e-3)
        return changed.tolist() == path_ids

    assert wait_until(page_shows_path, 120, step=0.02), "the page's board does not show the painted cells"
    t_page = time.monotonic()
    n_moves = steps * (len(cells) - 1)
    print(
        f"\nhover {hover_ms:.0f} ms per pointermove; drag {(t_up - t0) / n_moves * 1e3:.0f} ms per pointermove "
        f"({n_moves} moves, {len(cells)} cells, {t_up - t0:.2f} s); app had all cells {t_all - t0:.2f} s after the "
        f"press = {(t_all - t0) / len(cells) * 1e3:.0f} ms per cell ({t_all - t_up:+.2f} s from the release); page "
        f"board shows them {t_page - t_up:.2f} s after the release; {app.state.version - v0} edits; "
        f"solves completed {app.worker.completed}, abandoned {app.worker.abandoned}"
    )
