"""Benchmark: the web app's click-to-shape latency on a 9 x 9 sheet.

    python benchmarks/app_latency.py [--repeat 7] [--baseline HEAD] [--drag-interval 0.05] [--no-client]
                                     [--no-startup] [--out benchmarks/results/app_latency.md]

Starts the real :class:`snagstudio.app.server.SnagStudioApp` in-process (viser server on a free port of
127.0.0.1, shut down at the end; no browser, but a websocket client that reads and drops every message,
so the server serialises and sends each update as for an open tab) and, for a set of 9 x 9 edits, with
and without the shipped calf target, measures server side:

* **handler**: the click callback itself (``_on_board_click`` with an instance index, or each event of a
  drag stroke): state commit, board redraw, GUI sync, waking the solver;
* **preview in scene**: from the start of the (last) click handler until the newest edit's ``preview``
  rest shape has been written to the scene; split into the worker's solve and its scene update;
* **final settled**: until the ``final`` shape is in the scene (includes the app's idle pause before the
  final solve starts, given separately);
* **colormap**: until the δ/L̄ colormap and the numbers were updated for the newest edit (first for any
  shape of it, and for its final shape), with the deviation computation's own time.

Times come from ``time.perf_counter()`` stamps the app emits through its ``trace`` hook (``SnagStudioApp._emit``:
one attribute test when unused); nothing polls or sleeps in the measured path (the benchmark waits on an
event between repeats). ``--baseline REV`` also runs ``snagstudio/app`` as of git revision REV (a temporary
copy imported as another package; its events come from thin subclass wrappers at the same method
boundaries), interleaved with the working tree in the same run, so the ratio is not a comparison across
machine states. Then start-up probes, each in a fresh process (nothing is compiled at run time, so
there is no cache to empty): how long ``main`` waits before it reports the address, the first
click's latency right after, and the first target choice's. Writes a markdown table and a csv of medians
over the repeats.
"""

from __future__ import annotations

import argparse
import csv
import importlib
import logging
import os
import statistics
import subprocess
import sys
import tempfile
import threading
import time
import types
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from report import machine  # noqa: E402

logging.getLogger("snagstudio.app").setLevel(logging.WARNING)

SCENARIOS = (
    # name, starting pattern maker, edit kind, cells
    ("toggle, default design (1 block)", "default", "click", [(2, 2)]),
    ("toggle, design with 4 blocks", "blocks", "click", [(4, 6)]),
    ("drag stroke of 3 cells", "default", "drag", [(2, 2), (2, 3), (2, 4)]),
)


def start_pattern(kind: str) -> np.ndarray:
    """(9, 9) bool starting patterns: the app's default (centre snag) or four separate snag blocks."""
    p = np.zeros((9, 9), dtype=bool)
    if kind == "default":
        p[4, 4] = True
    else:
        p[1, 1] = p[1, 7] = p[7, 1] = True
        p[6:8, 6:8] = True
    return p


def head_package(rev: str, tmp: Path) -> str:
    """Copy ``snagstudio/app`` at git revision ``rev`` into ``tmp`` as package ``snagstudio_app_base``."""
    name = "snagstudio_app_base"
    out = tmp / name
    out.mkdir(parents=True)
    files = subprocess.run(
        ["git", "ls-tree", "--name-only", rev, "snagstudio/app/"], cwd=ROOT, check=True, capture_output=True, text=True
    ).stdout.split()
    for f in files:
        if f.endswith(".py"):
            text = subprocess.run(["git", "show", f"{rev}:{f}"], cwd=ROOT, check=True, capture_output=True, text=True).stdout
            (out / Path(f).name).write_text(text)
    sys.path.insert(0, str(tmp))
    return name


def traced_baseline_class(mod):
    """The baseline app with the same timing events as the working tree's ``trace`` hook, from wrappers."""

    class Traced(mod.SnagStudioApp):
        trace = None

        def _emit(self, event, **info):
            if self.trace is not None:
                info["t"] = time.perf_counter()
                self.trace(event, info)

        def _on_solve_result(self, res):
            t0 = time.perf_counter()
            super()._on_solve_result(res)
            if res.error is None:
                self._emit("shape", version=res.version, preset=res.preset, solve_s=res.seconds, scene_s=time.perf_counter() - t0)

        def _overlay_job(self):
            shape, version = self.shape, self.shape_version
            preset = self.last_result.preset if self.last_result is not None else None
            before = self._overlay_for[0]
            t0 = time.perf_counter()
            super()._overlay_job()
            if shape is not None and self._overlay_for[0] is shape and before is not shape:
                self._emit(
                    "overlay",
                    version=version,
                    preset=preset,
                    compute_s=self.timings.get("deviation_s", float("nan")),
                    scene_s=self.timings.get("overlay_scene_s", float("nan")),
                    warm=False,
                    job_s=time.perf_counter() - t0,
                )

    return Traced


class Recorder:
    """Collects trace events; ``wait_for`` blocks until an event matching a predicate arrives."""

    def __init__(self):
        self.events: list[tuple[str, dict]] = []
        self.cv = threading.Condition()

    def __call__(self, event, info):
        with self.cv:
            self.events.append((event, info))
            self.cv.notify_all()

    def clear(self):
        with self.cv:
            self.events = []

    def wait_for(self, pred, timeout=60.0) -> bool:
        t_end = time.monotonic() + timeout
        with self.cv:
            while not any(pred(e, i) for e, i in self.events):
                left = t_end - time.monotonic()
                if left <= 0:
                    return False
                self.cv.wait(left)
        return True

    def first(self, pred):
        with self.cv:
            for e, i in self.events:
                if pred(e, i):
                    return i
        return None


def settle(app, rec: Recorder, with_target: bool, timeout=60.0) -> None:
    """Wait until the newest edit's final shape (and, with a target, its colormap) are shown."""
    v = app.state.version
    rec.wait_for(lambda e, i: e == "shape" and i["version"] == v and i["preset"] == "final", timeout)
    if with_target:
        rec.wait_for(lambda e, i: e == "overlay" and i["version"] == v and i["preset"] == "final", timeout)
    app.worker.wait_idle(timeout)
    app.overlay_worker.wait_idle(timeout)


def one_edit(app, rec: Recorder, kind: str, cells, with_target: bool, drag_interval: float = 0.05) -> dict:
    """Do one edit like the browser would and return its latencies (ms)."""
    N = app.state.design.shape[1]
    rec.clear()
    handler = []
    if kind == "click":
        i, j = cells[0]
        ev = types.SimpleNamespace(instance_index=i * N + j, client=None, client_id=0, ray_origin=None, ray_direction=None)
        t_click = time.perf_counter()
        app._on_board_click(ev)
        handler.append(time.perf_counter() - t_click)
    else:  # a drag stroke: start on the first cell, one update per further cell, release on the last
        phases = ["start"] + ["update"] * (len(cells) - 1) + ["end"]
        for k, (phase, cell) in enumerate(zip(phases, list(cells) + [cells[-1]])):
            if k:
                time.sleep(drag_interval)  # the user's pace across the cells
            t = time.perf_counter()
            with app.state.lock:
                app.drag_cell(0, phase, cell[0] * N + cell[1])
            handler.append(time.perf_counter() - t)
            if phase != "end":
                t_click = t  # latency counts from the last event that changed the pattern
    v = app.state.version
    settle(app, rec, with_target)
    pv = rec.first(lambda e, i: e == "shape" and i["version"] == v and i["preset"] == "preview")
    fi = rec.first(lambda e, i: e == "shape" and i["version"] == v and i["preset"] == "final")
    row = {
        "handler_ms": 1e3 * max(handler),
        "handler_total_ms": 1e3 * sum(handler),
        "preview_solve_ms": 1e3 * pv["solve_s"] if pv else float("nan"),
        "preview_scene_ms": 1e3 * pv["scene_s"] if pv else float("nan"),
        "click_to_preview_ms": 1e3 * (pv["t"] - t_click) if pv else float("nan"),
        "final_solve_ms": 1e3 * fi["solve_s"] if fi else float("nan"),
        "final_scene_ms": 1e3 * fi["scene_s"] if fi else float("nan"),
        "click_to_final_ms": 1e3 * (fi["t"] - t_click) if fi else float("nan"),
        # per edit, not a difference of medians: the repeats alternate between two patterns (the cell
        # on, then off) whose solves take different times
        "outside_solver_ms": 1e3 * (pv["t"] - t_click - pv["solve_s"]) if pv else float("nan"),
    }
    if with_target:
        o1 = rec.first(lambda e, i: e == "overlay" and i["version"] == v)
        of = rec.first(lambda e, i: e == "overlay" and i["version"] == v and i["preset"] == "final")
        row.update(
            {
                "click_to_first_colormap_ms": 1e3 * (o1["t"] - t_click) if o1 else float("nan"),
                "click_to_final_colormap_ms": 1e3 * (of["t"] - t_click) if of else float("nan"),
                "preview_deviation_ms": 1e3 * o1["compute_s"] if o1 and o1["preset"] == "preview" else float("nan"),
                "deviation_ms": 1e3 * of["compute_s"] if of else float("nan"),
                "colormap_scene_ms": 1e3 * of["scene_s"] if of else float("nan"),
                "overlays_per_edit": sum(1 for e, i in rec.events if e == "overlay"),
            }
        )
    row["shapes_per_edit"] = sum(1 for e, i in rec.events if e == "shape")
    return row


def connect_sink(port: int) -> threading.Thread:
    """A websocket client that reads and drops everything the server sends, so the server serialises and
    sends every scene update as it would for an open browser tab (no rendering, no CPU taken from the
    server beyond reading the socket)."""
    import viser
    from websockets.sync.client import connect

    ready = threading.Event()

    def run():
        try:
            with connect(f"ws://127.0.0.1:{port}", subprotocols=[f"viser-v{viser.__version__}"], max_size=None) as ws:
                ready.set()
                while True:
                    ws.recv()
        except Exception:  # the server stopped
            ready.set()

    th = threading.Thread(target=run, name="bench-ws-sink", daemon=True)
    th.start()
    ready.wait(10)
    return th


def make_app(cls, design_mod, with_target: bool, pattern_kind: str, idle: float, client: bool, tmp: Path):
    d = design_mod.default_design(target=with_target)
    d = d.with_pattern(start_pattern(pattern_kind))
    # autosave on, as in the real app (its thread writes the design after edits)
    app = cls(design=d, port=0, autosave_path=Path(tempfile.mkdtemp(dir=tmp)) / "autosave.json", shadows=False, idle_seconds=idle)
    rec = Recorder()
    app.trace = rec
    app.start()
    if client:
        connect_sink(app.port)
    settle(app, rec, with_target, timeout=120.0)
    if with_target and app.target is None:
        raise RuntimeError(f"{cls.__module__}: the calf target did not load ({app.target_error})")
    return app, rec


def startup_probe(variant: str, baseline: str | None) -> dict:
    """In this (fresh) process: open a 9 x 9 design without a target, wait as ``main`` does before it
    reports the address (the baseline did not wait), click a cell at once, then choose the calf target."""
    import json

    tmp = Path(tempfile.mkdtemp(prefix="snagstudio-app-probe-"))
    if variant == "work":
        from snagstudio.app import server as srv
        from snagstudio.app import state as stm

        cls = srv.SnagStudioApp
    else:
        name = head_package(baseline, tmp)
        importlib.import_module(f"{name}.overlay").TARGETS_DIR = ROOT / "assets" / "targets"
        cls = traced_baseline_class(importlib.import_module(f"{name}.server"))
        stm = importlib.import_module(f"{name}.state")
    t0 = time.perf_counter()
    app = cls(design=stm.default_design(target=False), port=0, autosave_path=None, shadows=False)
    rec = Recorder()
    app.trace = rec
    app.start()
    t_started = time.perf_counter()
    if hasattr(app, "wait_ready"):
        app.wait_ready()
    t_ready = time.perf_counter()
    rec.clear()
    ev = types.SimpleNamespace(instance_index=2 * 9 + 2, client=None, client_id=0)
    t_click = time.perf_counter()
    app._on_board_click(ev)
    v = app.state.version
    rec.wait_for(lambda e, i: e == "shape" and i["version"] == v, 120)
    t_shape = rec.first(lambda e, i: e == "shape" and i["version"] == v)["t"]
    settle(app, rec, False, 120)
    rec.clear()
    t_sel = time.perf_counter()
    app.select_target("calf_9x9")
    rec.wait_for(lambda e, i: e == "overlay", 120)
    t_ov = rec.first(lambda e, i: e == "overlay")["t"]
    app.stop()
    out = {
        "start_s": t_started - t0,
        "ready_wait_s": t_ready - t_started,
        "first_click_to_shape_ms": 1e3 * (t_shape - t_click),
        "first_target_to_colormap_ms": 1e3 * (t_ov - t_sel),
    }
    print("PROBE " + json.dumps(out), flush=True)
    return out


def run_probe(variant: str, baseline: str | None) -> dict:
    """:func:`startup_probe` in a subprocess."""
    import json

    env = dict(os.environ)
    cmd = [sys.executable, __file__, "--probe", variant] + (["--baseline", baseline] if baseline else [])
    out = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600)
    for line in out.stdout.splitlines():
        if line.startswith("PROBE "):
            return json.loads(line[6:])
    raise RuntimeError(f"startup probe failed:\n{out.stdout[-2000:]}\n{out.stderr[-2000:]}")


def median(vals):
    vals = [v for v in vals if v == v]
    return statistics.median(vals) if vals else float("nan")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeat", type=int, default=7)
    ap.add_argument("--idle", type=float, default=0.6, help="app's pause before the final solve (s); 0.6 default")
    ap.add_argument("--baseline", default=None, help="git revision of snagstudio/app to compare with (e.g. HEAD)")
    ap.add_argument("--drag-interval", type=float, default=0.05, help="seconds between drag events")
    ap.add_argument("--no-client", action="store_true", help="no websocket client connected (nothing is sent)")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "app_latency.md"))
    ap.add_argument("--no-startup", action="store_true", help="skip the start-up probes")
    ap.add_argument("--probe", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.probe:
        startup_probe(args.probe, args.baseline)
        return 0

    from snagstudio.app import server as work_server
    from snagstudio.app import state as work_state

    variants = [("work", work_server.SnagStudioApp, work_state)]
    tmp = Path(tempfile.mkdtemp(prefix="snagstudio-app-bench-"))
    if args.baseline:
        name = head_package(args.baseline, tmp)
        base_server = importlib.import_module(f"{name}.server")
        base_state = importlib.import_module(f"{name}.state")
        # the copy lives outside the repo: point it at the shipped targets
        importlib.import_module(f"{name}.overlay").TARGETS_DIR = ROOT / "assets" / "targets"
        variants.insert(0, (f"base {args.baseline}", traced_baseline_class(base_server), base_state))

    load0 = os.getloadavg()
    t_start = time.perf_counter()
    results = []  # (variant, scenario, target, row)
    for sname, pkind, kind, cells in SCENARIOS:
        for with_target in (True, False):
            apps = [(label, *make_app(cls, dmod, with_target, pkind, args.idle, not args.no_client, tmp)) for label, cls, dmod in variants]
            try:
                for _rep in range(args.repeat):
                    for label, app, rec in apps:  # interleaved: load changes hit both variants alike
                        results.append((label, sname, with_target, one_edit(app, rec, kind, cells, with_target, args.drag_interval)))
            finally:
                for _label, app, _rec in apps:
                    app.stop()
            print(f"done: {sname}, target={with_target}", flush=True)
    probes = []
    if not args.no_startup:
        for label, _cls, _d in variants:
            variant = "work" if label == "work" else "base"
            probes.append((label, run_probe(variant, args.baseline)))
            print(f"probe done: {label}", flush=True)
    load1 = os.getloadavg()
    wall = time.perf_counter() - t_start

    keys = [
        "handler_ms",
        "outside_solver_ms",
        "preview_solve_ms",
        "preview_scene_ms",
        "click_to_preview_ms",
        "final_solve_ms",
        "final_scene_ms",
        "click_to_final_ms",
        "click_to_first_colormap_ms",
        "click_to_final_colormap_ms",
        "preview_deviation_ms",
        "deviation_ms",
        "colormap_scene_ms",
        "overlays_per_edit",
    ]
    table = []
    for sname, _p, _k, _c in SCENARIOS:
        for with_target in (True, False):
            for label, _cls, _d in variants:
                rows = [r for v, s, t, r in results if v == label and s == sname and t == with_target]
                table.append(
                    {
                        "variant": label,
                        "scenario": sname,
                        "target": "calf_9x9" if with_target else "none",
                        **{k: median([r.get(k, float("nan")) for r in rows]) for k in keys},
                    }
                )

    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    with open(out.with_suffix(".csv"), "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=["variant", "scenario", "target"] + keys)
        w.writeheader()
        for row in table:
            w.writerow({k: (f"{v:.2f}" if isinstance(v, float) else v) for k, v in row.items()})

    def f(v, nd=0):
        return "–" if v != v else f"{v:.{nd}f}"

    lines = [
        "# App latency: click to shape, 9 x 9 sheet",
        "",
        f"`python benchmarks/app_latency.py --repeat {args.repeat}" + (f" --baseline {args.baseline}" if args.baseline else "") + "`",
        "",
        f"Machine: {machine()}; load average at start {load0[0]:.2f} / {load0[1]:.2f} / {load0[2]:.2f}, "
        f"at end {load1[0]:.2f} / {load1[1]:.2f} / {load1[2]:.2f} (1/5/15 min); run took {wall:.0f} s.",
        "",
        "How it was measured: the real `SnagStudioApp` in-process (viser on a free 127.0.0.1 port, "
        + (
            "no browser; a websocket client that reads and drops every message is connected, so the server "
            "serialises and sends each update as for an open tab"
            if not args.no_client
            else "no client connected"
        )
        + "; shadows off; autosave on), the click handler called as viser calls it "
        "(`_on_board_click` with an instance index; a drag is `drag_cell` start, 2 updates, end, "
        f"{1e3 * args.drag_interval:.0f} ms apart). Every time is a `time.perf_counter()` "
        "difference; the app's stamps come from its `trace` hook (`SnagStudioApp._emit`), the baseline's from "
        "subclass wrappers around the same methods. Medians of "
        f"{args.repeat} repeats per row (a toggle's repeats alternate between the cell on and off, two patterns "
        "with different solve times); variants interleaved edit by edit. Each edit waits until the previous "
        "one has settled (final shape and colormap shown). The final solve starts after the app's idle pause "
        f'({args.idle:.1f} s), which is included in "to final". "to preview" counts from the start of the '
        "(last) click handler to the end of the scene update of that edit's preview shape (solve + scene "
        "update + waking the worker). Times in ms.",
        "",
        "| variant | edit | target | handler | outside solver | preview solve | preview scene | **to preview** | final solve "
        "| final scene | to final | to 1st colormap | to final colormap | deviation preview / final "
        "| colormap scene | colormaps/edit |",
        "|---|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in table:
        lines.append(
            f"| {r['variant']} | {r['scenario']} | {r['target']} | {f(r['handler_ms'], 1)} | "
            f"{f(r['outside_solver_ms'], 1)} | "
            f"{f(r['preview_solve_ms'])} | {f(r['preview_scene_ms'], 1)} | **{f(r['click_to_preview_ms'])}** | "
            f"{f(r['final_solve_ms'])} | {f(r['final_scene_ms'], 1)} | {f(r['click_to_final_ms'])} | "
            f"{f(r['click_to_first_colormap_ms'])} | {f(r['click_to_final_colormap_ms'])} | "
            f"{f(r['preview_deviation_ms'], 1)} / {f(r['deviation_ms'], 1)} | {f(r['colormap_scene_ms'], 1)} | "
            f"{f(r['overlays_per_edit'], 1)} |"
        )
    work_rows = [r for r in table if r["variant"] == "work"]
    over = [r["outside_solver_ms"] for r in work_rows]
    base_over = [r["outside_solver_ms"] for r in table if r["variant"] != "work"]
    lines += [
        "",
        f'Server side outside the solver (per edit "to preview" minus its "preview solve": handler, '
        f"waking the worker, scene update; medians): work {min(over):.1f} to {max(over):.1f} ms"
        + (f", baseline {min(base_over):.1f} to {max(base_over):.1f} ms" if base_over else "")
        + ". In a drag this also holds the wait for the previous cell's solve (until it notices, at its next Newton "
        "iteration, that it was superseded). Edits under the 100 ms bar (to preview): "
        f"{sum(r['click_to_preview_ms'] < 100 for r in work_rows)} of {len(work_rows)}; the preview solve "
        f"itself takes {min(r['preview_solve_ms'] for r in work_rows):.0f} to "
        f"{max(r['preview_solve_ms'] for r in work_rows):.0f} ms.",
    ]
    if len(variants) > 1:
        lines += [
            "",
            "Ratios base / work (medians):",
            "",
            "| edit | target | handler | outside solver | preview scene | to preview | to final colormap | colormap scene |",
            "|---|---|---:|---:|---:|---:|---:|---:|",
        ]
        for k in range(0, len(table), 2):
            b, w = table[k], table[k + 1]

            def ratio(key):
                return f"{b[key] / w[key]:.1f}x" if w[key] == w[key] and w[key] > 0 and b[key] == b[key] else "–"

            lines.append(
                f"| {w['scenario']} | {w['target']} | {ratio('handler_ms')} | {ratio('outside_solver_ms')} | "
                f"{ratio('preview_scene_ms')} | "
                f"{ratio('click_to_preview_ms')} | {ratio('click_to_final_colormap_ms')} | "
                f"{ratio('colormap_scene_ms')} |"
            )
    if probes:
        lines += [
            "",
            'Start-up (each in a fresh process; a 9 x 9 design without a target). "wait before '
            'ready" is what `snagstudio app` now waits (warm-up: first solve + deviation kernels) before it '
            "prints the address; then a cell is clicked at once and later the calf target chosen:",
            "",
            "| variant | start() s | wait before ready s | first click → shape ms | first target → colormap ms |",
            "|---|---:|---:|---:|---:|",
        ]
        for label, r in probes:
            lines.append(
                f"| {label} | {r['start_s']:.2f} | {r['ready_wait_s']:.2f} "
                f"| {r['first_click_to_shape_ms']:.0f} | {r['first_target_to_colormap_ms']:.0f} |"
            )
    out.write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    import shutil

    shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
