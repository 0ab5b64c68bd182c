"""The paper's scaling study (section 4, Fig. 4 a-f): its runs.

Two snags on an M × M sheet: a symmetric N × N square at the centre ("square", left column of
Fig. 4) and a 1 × N strip along y at the centre ("strip", right column). Panels:

    a, b   κ against M/N for several N (t, E of Mylar)
    c, d   κ against t (a range around the Mylar thickness t0), fixed M, several N
    e, f   κ against E/E0 (E0 = Mylar), fixed M, several N

Every run is an independent ``solver.solve``; runs shared by several panels (e.g. t = t0 and E = E0)
are solved once (:func:`build_jobs`), in a process pool (:func:`run_study`). A run's row holds its parameters,
solver stats and κ_x, κ_y of every measure (``solver.measure.curvature.MEASURES``) on both node sets (all substrate
nodes, and "offsnag": substrate nodes not on a snag's boundary either); :func:`write_csv` and :func:`read_csv`
keep them in ``runs.csv``. The model is not tuned: Mylar defaults and the solver preset given.
"""

from __future__ import annotations

import csv
import os
import time
from pathlib import Path

import numpy as np

PANELS = {
    "a": ("square", "M/N"),
    "b": ("strip", "M/N"),
    "c": ("square", "t"),
    "d": ("strip", "t"),
    "e": ("square", "E/E0"),
    "f": ("strip", "E/E0"),
}


NODE_SETS = ("substrate", "offsnag")


def snag_pattern(snag: str, M: int, N: int) -> np.ndarray:
    """Centred N × N square or 1 × N strip along y on an M × M sheet.

    Returns
    -------
    pattern : (M, M) bool
    """
    if snag not in ("square", "strip"):
        raise ValueError(f"snag must be 'square' or 'strip', got {snag!r}")
    if N < 1 or M < N + 2:
        raise ValueError(f"snag size N={N} needs a sheet M >= N + 2 (substrate around it), got M={M}")
    if (M - N) % 2:
        raise ValueError(f"an N={N} snag cannot be centred on an M={M} sheet: M - N must be even")
    if snag == "strip" and M % 2 == 0:
        raise ValueError(f"a 1 x N strip cannot be centred on an even sheet (M={M})")
    p = np.zeros((M, M), dtype=bool)
    c = (M - N) // 2
    if snag == "square":
        p[c : c + N, c : c + N] = True
    else:
        p[(M - 1) // 2, c : c + N] = True  # one cell wide in x, N long in y
    return p


def build_jobs(panels, N_values, M_values, M_fixed, t_factors, E_factors) -> list[dict]:
    """All runs of the study, each once, with the panels that use it.

    Returns
    -------
    jobs : list of dict
        keys snag, M, N, t_factor, E_factor, panels (str, e.g. "a;c;e").
    """
    unknown = [p for p in panels if p not in PANELS]
    if unknown:
        raise ValueError(f"unknown panel(s) {unknown}; choose from {', '.join(PANELS)}")
    jobs: dict[tuple, set] = {}

    def add(panel, snag, M, N, tf, ef):
        snag_pattern(snag, M, N)  # validate now, before any solving
        jobs.setdefault((snag, M, N, float(tf), float(ef)), set()).add(panel)

    for panel in panels:
        snag, xq = PANELS[panel]
        for N in N_values:
            if xq == "M/N":
                Ms = [M for M in M_values if M >= N + 2 and (M - N) % 2 == 0]
                if not Ms:
                    raise ValueError(f"panel {panel}: no sheet size in {list(M_values)} fits N={N} (need M >= N + 2, M - N even)")
                for M in Ms:
                    add(panel, snag, M, N, 1.0, 1.0)
            elif xq == "t":
                for tf in t_factors:
                    add(panel, snag, M_fixed, N, tf, 1.0)
            else:
                for ef in E_factors:
                    add(panel, snag, M_fixed, N, 1.0, ef)
    return [dict(snag=k[0], M=k[1], N=k[2], t_factor=k[3], E_factor=k[4], panels=";".join(sorted(v))) for k, v in sorted(jobs.items())]


def run_job(job: dict, preset: str = "final", stable: bool = True) -> dict:
    """Solve one run and measure it (top level so a process pool can pickle it). ``stable=False``: the path's end
    point instead of the stable rest shape (``solver.SolverOptions.stable``), for comparison."""
    import solver
    from solver.measure.curvature import all_curvatures, snag_corner_mask

    mat0 = solver.Material()
    mat = mat0.replace(t=mat0.t * job["t_factor"], E=mat0.E * job["E_factor"])
    pattern = snag_pattern(job["snag"], job["M"], job["N"])
    row = dict(job, M_over_N=job["M"] / job["N"], t=mat.t, E=mat.E, preset=preset, rule="stable" if stable else "path-end")
    t0 = time.perf_counter()
    try:
        shape = solver.solve(pattern, material=mat, preset=preset, stable=stable)
    except solver.SolverError as exc:
        row.update(status="failed", error=str(exc).replace("\n", " "), seconds=time.perf_counter() - t0)
        return row
    st = shape.stats
    row.update(
        status="ok",
        error="",
        seconds=time.perf_counter() - t0,
        increments=st.get("increments"),
        iterations=st.get("iterations"),
        relative_residual=st.get("relative_residual"),
        energy=shape.energy,
        stable_state=int(shape.stable),
        switches=len(st.get("switches", [])),
    )
    grid = shape.grid
    for nodes, exclude in (("substrate", None), ("offsnag", snag_corner_mask(pattern))):
        for measure, (kx, ky) in all_curvatures(grid, exclude).items():
            row[column("kx", measure, nodes)] = kx
            row[column("ky", measure, nodes)] = ky
    return row


def column(component: str, measure: str, nodes: str) -> str:
    """CSV column of one curvature: e.g. ``kx_circle`` or ``ky_local-all_offsnag``."""
    return f"{component}_{measure}" + ("" if nodes == "substrate" else f"_{nodes}")


def run_study(jobs: list[dict], workers: int = 2, preset: str = "final", progress: bool = True, stable: bool = True) -> list[dict]:
    """Run every job (in a pool of ``workers`` processes when > 1), with a tqdm progress bar.

    Returns
    -------
    rows : list of dict, in the order of ``jobs``.
    """
    from tqdm import tqdm

    rows: list = [None] * len(jobs)
    bar = tqdm(total=len(jobs), desc="scaling runs", unit="run", disable=not progress)
    if workers <= 1:
        for k, job in enumerate(jobs):
            rows[k] = run_job(job, preset, stable)
            bar.update()
    else:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor, as_completed

        # one BLAS thread per worker: the cores are shared by the runs, not by one run's BLAS
        saved = {k: os.environ.get(k) for k in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "SNAGSTUDIO_LDL_THREADS")}
        os.environ.update({k: "1" for k in saved})
        try:
            with ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn")) as pool:
                futures = {pool.submit(run_job, job, preset, stable): k for k, job in enumerate(jobs)}
                try:
                    for fut in as_completed(futures):
                        rows[futures[fut]] = fut.result()
                        bar.update()
                except BaseException:
                    # Ctrl-C, SIGTERM or a failed run: end the workers now; leaving the block would wait for their runs
                    for proc in list((getattr(pool, "_processes", None) or {}).values()):
                        proc.terminate()
                    pool.shutdown(wait=False, cancel_futures=True)
                    raise
        finally:
            for k, v in saved.items():
                if v is None:
                    os.environ.pop(k, None)
                else:
                    os.environ[k] = v
    bar.close()
    return rows


def write_csv(rows: list[dict], path: Path) -> None:
    """Every run, one row, the union of all keys as columns (failed runs have empty κ columns)."""
    keys: list = []
    for r in rows:
        keys.extend(k for k in r if k not in keys)
    with open(path, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=keys, restval="")
        w.writeheader()
        w.writerows(rows)


def read_csv(path: Path) -> list[dict]:
    """Rows written by :func:`write_csv`, numbers converted back (empty cells -> NaN)."""
    if not path.is_file():
        raise FileNotFoundError(f"no runs file {path}")
    text_cols = {"snag", "panels", "preset", "rule", "status", "error"}
    int_cols = {"M", "N", "increments", "iterations", "stable_state", "switches"}
    rows = []
    with open(path, newline="") as fh:
        for k, r in enumerate(csv.DictReader(fh)):
            row = {}
            for key, v in r.items():
                if key in text_cols:
                    row[key] = v
                elif key in int_cols:
                    row[key] = int(v) if v != "" else None
                else:
                    try:
                        row[key] = float(v) if v != "" else float("nan")
                    except ValueError:
                        raise ValueError(f"{path}: row {k + 2}, column {key}: not a number: {v!r}") from None
            rows.append(row)
    if not rows or "kx_circle" not in rows[0]:
        raise ValueError(f"{path} is not a runs.csv of snagstudio scaling (no kx_circle column)")
    return rows
