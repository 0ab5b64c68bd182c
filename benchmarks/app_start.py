"""Time from launching the app's process to the default design's shape on screen, as a new user starts it.

    python benchmarks/app_start.py [--python python3] [--repeat 3] [--cwd DIR] [--out FILE]

Each run launches a new process of the given interpreter (e.g. a fresh virtualenv's ``bin/python``, for a fresh
install) that does what ``snagstudio app`` does with its defaults (the 9 x 9 design with the calf target; no
autosave, no shadows) and stamps, against the launch: *shape*, when the first rest shape is in the scene (the
app's ``"shape"`` trace event, ``SnagStudioApp._emit``); *ready*, when :meth:`SnagStudioApp.wait_ready` returns,
i.e. when ``main`` would print the address (the first shape and the target's deviation computed once).
Interpreter start and imports are included. Prints one line per run and a markdown table (``--out``).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

CHILD = r"""
import json, os, sys, threading, time
t_launch = float(os.environ["APP_START_T0"])
from snagstudio.app import server as srv
from snagstudio.app.state import default_design
t_import = time.time()
got = {}
done = threading.Event()
def trace(event, info):
    if event == "shape" and "shape" not in got:
        got["shape"] = time.time()
        done.set()
app = srv.SnagStudioApp(design=default_design(), port=0, autosave_path=None, shadows=False)
app.trace = trace
app.start()
done.wait(300)
app.wait_ready()
t_ready = time.time()
app.stop()
print("APPSTART " + json.dumps({"imports": t_import - t_launch, "shape": got.get("shape", float("nan")) - t_launch,
                                "ready": t_ready - t_launch, "solver": sys.modules["solver"].__file__}), flush=True)
"""


def one(python: str, cwd: str | None) -> dict:
    env = {**os.environ, "APP_START_T0": repr(time.time())}
    out = subprocess.run([python, "-c", CHILD], cwd=cwd, env=env, capture_output=True, text=True, timeout=600)
    for line in out.stdout.splitlines():
        if line.startswith("APPSTART "):
            return json.loads(line[9:])
    raise RuntimeError(f"probe failed:\n{out.stdout[-2000:]}\n{out.stderr[-3000:]}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--python", default=sys.executable)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--cwd", default=None)
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    runs = []
    for i in range(args.repeat):
        load = os.getloadavg()[0]
        r = one(args.python, args.cwd)
        r["load"] = load
        runs.append(r)
        print(
            f"run {i + 1}: imports {r['imports']:.2f} s, shape {r['shape']:.2f} s, ready {r['ready']:.2f} s "
            f"(load {load:.1f}; {r['solver']})",
            flush=True,
        )
    tree = args.cwd or str(Path(runs[0]["solver"]).parent.parent)
    commit = subprocess.run(["git", "-C", tree, "log", "-1", "--format=%h"], capture_output=True, text=True).stdout.strip()
    from snagstudio.provenance import cpu_model

    lines = [
        f"`python benchmarks/app_start.py --python {args.python} --repeat {args.repeat}` on "
        f"{time.strftime('%Y-%m-%d %H:%M')} UTC, tree {tree} at {commit or '?'}, {cpu_model() or 'unknown CPU'}, "
        f"{os.cpu_count()} cores (shared); seconds from the launch:",
        "",
        "| run | imports done | first shape | ready | load (1 min) |",
        "|---:|---:|---:|---:|---:|",
    ]
    for i, r in enumerate(runs):
        lines.append(f"| {i + 1} | {r['imports']:.2f} | {r['shape']:.2f} | {r['ready']:.2f} | {r['load']:.1f} |")
    lines += [
        "",
        f"Median first shape {statistics.median(r['shape'] for r in runs):.2f} s, ready "
        f"{statistics.median(r['ready'] for r in runs):.2f} s.",
    ]
    text = "\n".join(lines) + "\n"
    print(text)
    if args.out:
        Path(args.out).write_text(text)


if __name__ == "__main__":
    sys.exit(main())
