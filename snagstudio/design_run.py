"""design_run.py
----------------
One inverse-design run, as a library function: target -> fitness (paper eq. (4), :mod:`solver.design.fitness`) ->
search (:func:`solver.design.search.run_search`: ``descent`` by default, or the paper's GA) -> the best
pattern re-solved at the final preset, with every file a run keeps in its folder.

:func:`run_design` is what ``snagstudio design`` (:mod:`snagstudio.cmd_design`) and the web app's Inverse tab
(:mod:`snagstudio.app.ga`) both run. A run writes to its folder, updated after every generation or search step
so that it can always be resumed:

* ``checkpoint.npz``: the full search state (cache of fitness values with the solver version that made
  them; the GA's population and random-generator state);
* ``run.json``: what the run is (target file and its SHA-256, weave, λ, presets, method and its options);
* ``history.csv``: per generation or step ``generation,best,mean,evaluations,requests,time``;

and at the end:

* ``best.txt``: the best pattern, in the format ``snagstudio solve`` reads: the ``#``/``.`` grid
  for a sheet, the per-face form with its ``[weave SPEC]`` line for other weaves;
* ``design.json``: the best pattern as a design file (weave, material, the target, the final preset), which
  ``snagstudio export`` turns into the fabrication sheet with the deviation from the target (not written for
  a weave given as a ``Weave`` object, which has no spec);
* ``best_shape.ply``: its rest shape at the ``final`` preset;
* ``convergence.png``: best and mean fitness per generation (the paper's Fig. S2), or against solves;
* ``summary.json``: best fitness and its parts, stop reason, solves, cache hit rate, time, unsolved patterns.

``max_solves`` (cache hits are free) and ``time_limit`` end the search cleanly with the best pattern found;
both count the whole run, including what came before a resume, so resuming with a larger budget goes on from
where it stopped. ``callback`` sees the state after every generation or step; ``should_stop`` ends the run
(it can be resumed).
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import json
import logging
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from snagstudio.patterns import format_pattern_text, write_atomic

log = logging.getLogger(__name__)

CHECKPOINT, RUN, HISTORY = "checkpoint.npz", "run.json", "history.csv"
END_FILES = ("best.txt", "design.json", "best_shape.ply", "convergence.png", "summary.json")  # written when a run ends
HISTORY_COLUMNS = ("generation", "best", "mean", "evaluations", "requests", "time")
#: keys every run.json of a design run has (:func:`run_design` writes them before the first solve)
RUN_KEYS = ("target", "target_sha256", "weave", "n_cells", "lam", "preset", "material")


def is_run_file(path) -> bool:
    """Whether ``path`` is a design run's ``run.json``: a JSON object with :data:`RUN_KEYS`. A run stopped
    before its first checkpoint leaves one; a file of the user's with that name is not one."""
    try:
        data = json.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return False
    return isinstance(data, dict) and all(k in data for k in RUN_KEYS)


def parse_size(text: str) -> tuple[int, int]:
    """``"9x9"`` (or ``"9"``) -> (9, 9); ValueError naming the bad text."""
    parts = str(text).lower().replace("×", "x").split("x")
    try:
        dims = tuple(int(p) for p in parts)
    except ValueError:
        raise ValueError(f"--size must look like 9x9, got {text!r}") from None
    if len(dims) == 1:
        dims = dims * 2
    if len(dims) != 2 or min(dims) < 1:
        raise ValueError(f"--size must be two positive integers like 9x9, got {text!r}")
    return dims


def load_target(target):
    """(vertices (m, 3) float mm, faces (f, 3) int, label str) from a path or arrays."""
    if isinstance(target, (str, Path)):
        path = Path(target)
        if not path.exists():
            from snagstudio.errors import InputError

            raise InputError(f"target file {path} does not exist")
        from snagstudio import targets as targets_io  # the target loader (units, largest piece, checks)

        loaded = targets_io.load_target(path)
        V, F = _vertices_faces(loaded)
        return V, F, str(path)
    V, F = _vertices_faces(target)
    return V, F, "<arrays>"


def _vertices_faces(obj):
    if hasattr(obj, "vertices") and hasattr(obj, "faces"):
        return np.asarray(obj.vertices, dtype=np.float64), np.asarray(obj.faces, dtype=np.int64)
    if isinstance(obj, (tuple, list)) and len(obj) >= 2:
        return np.asarray(obj[0], dtype=np.float64), np.asarray(obj[1], dtype=np.int64)
    raise ValueError(f"target must be a file, a mesh with .vertices/.faces or (vertices, faces), got {type(obj).__name__}")


def _sha256(V, F) -> str:
    h = hashlib.sha256()
    h.update(np.ascontiguousarray(V, dtype=np.float64).tobytes())
    h.update(np.ascontiguousarray(F, dtype=np.int64).tobytes())
    return h.hexdigest()


def npz_bytes(arrays: dict) -> bytes:
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


def history_csv(history: dict) -> str:
    rows = [",".join(HISTORY_COLUMNS)]
    for i in range(len(history["generation"])):
        rows.append(
            f"{history['generation'][i]},{history['best'][i]:.10g},{history['mean'][i]:.10g},"
            f"{history['evaluations'][i]},{history['requests'][i]},{history['time'][i]:.4f}"
        )
    return "\n".join(rows) + "\n"


def plot_convergence(history: dict, path, title: str = "", x: str = "generation") -> Path:
    """Best and mean fitness per generation (paper Fig. S2), or against ``x="evaluations"`` (solves), to a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import matplotlib.ticker

    fig, ax = plt.subplots(figsize=(5.0, 3.6), dpi=120)
    g = np.asarray(history[x])
    ax.plot(g, history["mean"], ".", color="tab:blue", ms=3, label="mean fitness")
    ax.plot(g, history["best"], ".", color="k", ms=4, label="best fitness")
    vals = np.asarray(history["mean"] + history["best"], dtype=float)
    if vals.min() > 0 and vals.max() / vals.min() > 50:  # penalised patterns inflate the mean
        ax.set_yscale("log")
    ax.xaxis.set_major_locator(matplotlib.ticker.MaxNLocator(integer=True))
    ax.set_xlabel("generation" if x == "generation" else "solves")
    ax.set_ylabel("fitness value")
    if title:
        ax.set_title(title, fontsize=9)
    ax.legend(frameon=False)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    write_atomic(path, buf.getvalue())
    return Path(path)


@dataclass
class DesignResult:
    """What :func:`run_design` found.

    Attributes
    ----------
    pattern : (M, N) bool for a sheet, (P,) bool for other weaves
        Best snag pattern (after the final re-solve of the top candidates).
    fitness : float
        Its fitness at the final preset.
    parts : dict
        ``deviation`` (mm²), ``sparsity`` (Σθ), ``lam``, ``hausdorff`` (mm) of the best pattern.
    ga : solver.design.state.GAResult
    out : Path
    """

    pattern: np.ndarray
    fitness: float
    parts: dict
    ga: object
    out: Path
    weave: object = None
    shape: object = None


def resolve_options(ga_options=None, population: int | None = None, generations: int | None = None, seed: int | None = None):
    """The GA options of a run: ``ga_options`` (paper defaults when None) with the given overrides.

    One rule for every path: ``population``, ``generations`` and ``seed`` replace the fields of
    ``ga_options`` when given (not None). The elite count and the seeded rows follow the population
    size by the paper's proportions (:func:`solver.design.state.paper_proportions`: 5 % elites, half the
    population seeded) unless they were set explicitly in ``ga_options``; an explicit value that
    does not fit the population is a ValueError naming both.

    Returns
    -------
    solver.design.state.GAOptions
    """
    from solver.design.state import GAOptions

    base = ga_options if ga_options is not None else GAOptions()
    if not isinstance(base, GAOptions):
        raise ValueError(f"ga_options must be a solver.design.state.GAOptions, got {type(base).__name__}")
    changes = {k: v for k, v in (("population_size", population), ("max_generations", generations), ("seed", seed)) if v is not None}
    try:
        return base.replace(**changes) if changes else base
    except ValueError as exc:
        raise ValueError(f"{exc} (population {population} given to design, ga_options {base!r})") from None


def run_design(
    target,
    size=(9, 9),
    out="design-out",
    *,
    weave=None,
    population: int | None = None,
    generations: int | None = None,
    lam: float = 0.3,
    seed: int | None = None,
    dask: str | object | None = None,
    resume: bool = False,
    workers: int | None = None,
    preset: str = "final",
    final_preset: str = "final",
    top_k: int = 5,
    material=None,
    ga_options=None,
    search_options=None,
    start=None,
    progress: bool = True,
    callback=None,
    should_stop=None,
    check_fit: bool = False,
    method: str | None = None,
    max_solves: int | None = None,
    time_limit: float | None = None,
) -> DesignResult:
    """Run an inverse design and write its files (see the module docstring).

    Parameters
    ----------
    target : path, mesh with ``.vertices``/``.faces``, or (vertices (m, 3) float mm, faces (f, 3) int)
    size : (M, N) or "MxN"
        Sheet size in cells (ignored when ``weave`` is given).
    out : path
        Output folder (created).
    weave : str, dict or Weave, optional
        The weave to design instead of an M x N sheet: a spec such as ``"cone:5"``, ``"saddle:7"``,
        ``"column:3x3x5"`` (:func:`snagstudio.design.parse_weave_spec`), its dict, or a
        :class:`solver.weave.Weave` (then ``best.txt`` has no ``[weave]`` line and ``snagstudio
        solve`` needs ``--weave``).
    population, generations, seed : int, optional
        Population size, maximum generations, random seed. Each one given replaces that field of
        ``ga_options``; left out, it comes from ``ga_options`` (or the paper's 200, 100, 0).
        See :func:`resolve_options` for how elites and seeded rows follow the population.
    lam : float
        Sparsity weight λ (paper: 0.3).
    dask : str or dask.distributed.Client, optional
        Scheduler address (or a client) of an existing Dask cluster to evaluate on.
    resume : bool
        Continue from ``out/checkpoint.npz``; the run must be the same (target, weave, λ, preset).
        Without ``generations`` (and ``ga_options``) it runs to the checkpoint's own maximum;
        a larger ``generations`` extends it.
    workers : int, optional
        Local process-pool size (default: all cores). ``1`` evaluates in this process.
    preset : str
        Solver preset during the search (default ``final``; ``preview`` is about 1.5 x faster but ranks
        differently, see docs/inverse.md); when it differs from ``final_preset`` the ``top_k`` best patterns are
        re-solved at ``final_preset``, otherwise only the best one (for its mesh).
    ga_options : solver.design.state.GAOptions, optional
        All GA settings (paper defaults when omitted); ``population``/``generations``/``seed``
        given here override their fields.
    search_options : solver.design.search.SearchOptions, optional
        Settings of the ``descent`` method (default ``SearchOptions(method, seed)``); a
        resumed run keeps its checkpoint's.
    start : array-like, optional
        A pattern the ``descent`` method refines first (``SearchOptions(start=...)``): (M, N) for a sheet or
        (P,) for any weave, 0/1 or bool. Not with ``paper-ga`` or ``resume`` (the checkpoint keeps its own).
    progress : bool
        Show a tqdm progress bar with the best fitness.
    callback : callable(GAState or SearchState) -> bool or None
        Called after every generation (paper-ga) or after solves, at most every 0.5 s (other methods);
        True stops the run (it can be resumed).
    should_stop : callable () -> bool
        Polled after every generation (e.g. ``threading.Event().is_set``).
    check_fit : bool
        Refuse (ValueError) a sheet whose flat size is less than half or more than twice the target's
        (:func:`check_weave_fits_target`): its fitness would not say how well it makes the target.
    method : str, optional
        ``"descent"`` or ``"paper-ga"`` (:data:`solver.design.search.METHODS`). Default: the
        checkpoint's method on resume, ``"paper-ga"`` when GA settings (``population``, ``generations``,
        ``ga_options``) are given, else :data:`solver.design.search.DEFAULT_METHOD`.
    max_solves : int, optional
        End the search after this many solves (cache hits free), counted over the whole run.
    time_limit : float, optional
        End the search after this many seconds of search, counted over the whole run.
    """
    from solver.design.fitness import SnagFitness
    from solver.design.search import DEFAULT_METHOD, METHODS, SearchOptions, load_state, method_of, run_search
    from snagstudio.errors import UsageError

    options = resolve_options(ga_options, population, generations, seed)  # bad settings fail first
    if method is not None and method not in METHODS:
        raise UsageError(f"--method must be one of {', '.join(METHODS)}, got {method!r}")
    if max_solves is not None and (isinstance(max_solves, bool) or not isinstance(max_solves, (int, np.integer)) or max_solves < 1):
        raise UsageError(f"--max-solves must be a positive integer, got {max_solves!r}")
    if time_limit is not None and not (isinstance(time_limit, (int, float)) and time_limit > 0):
        raise UsageError(f"--time-limit must be a positive number of seconds, got {time_limit!r}")
    ga_settings = population is not None or generations is not None or ga_options is not None
    if method not in (None, "paper-ga") and ga_settings:
        raise UsageError(f"--population, --generations and GA options are settings of --method paper-ga, not of {method!r}")
    weave, spec = _resolve_weave(weave, size)
    out = Path(out)
    V, F, label = load_target(target)
    if check_fit and weave.grid_shape is not None:
        check_weave_fits_target(weave, material, V, what=spec or weave.name, target=label)
    fitness = SnagFitness(V, F, weave, material=material, lam=lam, preset=preset)
    run_info = {
        "target": label,
        "target_sha256": _sha256(V, F),
        # sheets keep their size (the app reads it); other weaves are named by their spec
        "size": list(weave.grid_shape) if weave.grid_shape is not None else None,
        "weave": spec if spec is not None else f"<{weave.name} of {weave.n_cells} cells>",
        "n_cells": int(weave.n_cells),
        "lam": float(lam),
        "preset": preset,
        "material": fitness.material.to_dict(),
    }

    ckpt_path = out / CHECKPOINT
    resume_state = None
    if resume:
        if not ckpt_path.is_file():
            from snagstudio.errors import InputError

            raise InputError(f"--resume: no checkpoint {ckpt_path}")
        old = json.loads((out / RUN).read_text()) if (out / RUN).is_file() else {}
        options_of = {
            "target_sha256": "--target",
            "size": "--size",
            "weave": "--weave",
            "lam": "--lam",
            "preset": "--preset",
            "material": "the material options",
        }
        for key, option in options_of.items():
            if key in old and old[key] != run_info[key]:
                what = (
                    f"target {old.get('target')!r}, not this target's content ({label})"
                    if key == "target_sha256"
                    else f"{key} {old[key]!r}, this one {run_info[key]!r}"
                )
                raise UsageError(f"--resume: checkpoint in {out} is for a different run ({what}); leave {option} out to continue that run")
        try:
            import zipfile

            if not zipfile.is_zipfile(ckpt_path):  # numpy would call any other file "pickled data"
                raise ValueError("not an .npz file (damaged or written by another program)")
            with np.load(ckpt_path) as z:
                resume_state = load_state(z)
        except (OSError, ValueError, KeyError, EOFError) as exc:  # not an npz, damaged, or another program's
            from snagstudio.errors import InputError

            raise InputError(f"--resume: {ckpt_path} is not a usable checkpoint: {exc}") from None
        if method is not None and method != method_of(resume_state):
            raise UsageError(f"--resume: the checkpoint in {out} is of method {method_of(resume_state)!r}, not {method!r}")
        method = method_of(resume_state)
        if resume_state.n_genes != weave.n_cells:
            raise ValueError(f"--resume: checkpoint has {resume_state.n_genes} cells, the {run_info['weave']} weave has {weave.n_cells}")
        from solver.design.ga import check_version
        from snagstudio.errors import InputError

        try:
            check_version(resume_state.fitness_version, fitness.version)
        except ValueError as exc:
            raise InputError(f"--resume: {ckpt_path}: {exc}") from None
        # the checkpoint fixes the population and the random stream: a different value cannot be honoured
        kept_population = resume_state.options.population_size if method == "paper-ga" else None
        for name, given, kept in (("population", population, kept_population), ("seed", seed, resume_state.options.seed)):
            if given is not None and given != kept:
                raise UsageError(
                    f"--resume: the checkpoint in {out} has {name} {kept}; --{name} {given} cannot "
                    f"change it (leave --{name} out, or start a new run in another --out folder)"
                )
        if method == "paper-ga" and generations is None and ga_options is None:
            # nothing asked for: continue to the checkpoint's own end, not the paper's 100
            options = options.replace(max_generations=resume_state.options.max_generations)
    if method is None:
        method = "paper-ga" if ga_settings else DEFAULT_METHOD
    start_cells = None
    if start is not None:
        if method == "paper-ga":
            raise UsageError("--start is a setting of --method descent (the paper's GA starts from its own population)")
        if resume:
            raise UsageError("--start cannot change a resumed run: the checkpoint keeps the start it was made with")
        try:
            start_cells = tuple(int(c) for c in np.flatnonzero(weave.pattern_to_theta(start)))
        except ValueError as exc:
            raise UsageError(f"--start: {exc} (the {run_info['weave']} weave has {weave.n_cells} cells)") from None
    if method == "paper-ga" and resume_state is None and max_solves is not None and max_solves < options.population_size:
        raise UsageError(f"--max-solves {max_solves} is smaller than the GA's first generation ({options.population_size} patterns)")
    if method != "paper-ga":
        if resume_state is not None:
            options = resume_state.options
        elif search_options is not None:
            if not isinstance(search_options, SearchOptions):
                raise ValueError(f"search_options must be a solver.design.search.SearchOptions, got {type(search_options).__name__}")
            options = dataclasses.replace(search_options, method=method)
        else:
            options = SearchOptions(method=method, seed=0 if seed is None else seed)
        if start_cells is not None:
            options = dataclasses.replace(options, start=start_cells)
    client, own_client = _dask_client(dask)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        from snagstudio.errors import OutputError

        if own_client:
            client.close()
        raise OutputError(f"--out {out}: cannot make the folder ({exc.strerror or exc})") from None

    # what this run uses: on resume the checkpoint's options with the maximum generations asked for
    if method == "paper-ga":
        used = resume_state.options.replace(max_generations=options.max_generations) if resume_state else options
    else:
        used = options
    run_info["method"] = method
    run_info["ga" if method == "paper-ga" else "search"] = used.to_dict()
    run_info["final_preset"], run_info["top"] = final_preset, int(top_k)
    # files of the run's end describe a state this run is about to change; a new run also drops the old
    # checkpoint and history, so that an interrupt before its first generation leaves no mix of two runs
    for name in END_FILES + (() if resume_state is not None else (CHECKPOINT, HISTORY)):
        (out / name).unlink(missing_ok=True)
    write_atomic(out / RUN, json.dumps(run_info, indent=2) + "\n")

    executor = client if client is not None else ("serial" if workers == 1 else "process")

    bar = None
    if progress:
        from tqdm import tqdm

        # generation 0 (the initial population) then generations 1..max: the bar counts the latter, as
        # --generations does; it shows 0/G once generation 0 is scored
        if method == "paper-ga" and max_solves is None:
            bar = tqdm(
                total=options.max_generations,
                desc="design",
                unit="gen",
                initial=min(resume_state.generation, options.max_generations) if resume_state else 0,
            )
        else:  # a bar of solves against the budget
            bar = tqdm(total=max_solves, desc=f"design ({method})", unit="solve")

    last = [resume_state]

    def on_generation(state):
        # checkpoint first, so an interrupt right after never loses this generation
        write_atomic(ckpt_path, npz_bytes(state.to_arrays()))
        last[0] = state
        write_atomic(out / HISTORY, history_csv(state.history))
        h = state.history
        if bar is not None and h["evaluations"]:
            done = state.generation if bar.unit == "gen" else h["evaluations"][-1]
            if done > bar.n:
                bar.update(done - bar.n)
            bar.set_postfix(best=f"{h['best'][-1]:.5g}", solves=h["evaluations"][-1])
        return callback(state) if callback is not None else None

    t0 = time.perf_counter()
    try:
        res = run_search(
            fitness,
            weave.n_cells,
            method,
            options=options,
            weave=weave,
            max_solves=max_solves,
            time_limit=time_limit,
            executor=executor,
            n_workers=workers,
            resume=resume_state,
            callback=on_generation,
            should_stop=should_stop,
        )
    except KeyboardInterrupt:
        # Ctrl-C or SIGTERM (the workers are already ended): keep the best found so far beside the checkpoint
        state = last[0]
        if state is not None and state.best_theta is not None:
            comment = (
                f"snagstudio design: interrupted after generation {state.generation}; search fitness "
                f"{state.best_score:.6g} ({preset}, not re-solved at {final_preset}); target {label}"
            )
            write_atomic(out / "best.txt", format_best(weave, np.asarray(state.best_theta, bool), spec, comment))
        raise
    finally:
        if bar is not None:
            bar.close()
        if own_client:
            client.close()
    search_time = time.perf_counter() - t0

    # final re-solve of the best few at the final preset (the search may use the faster preset)
    final = SnagFitness(V, F, weave, material=material, lam=lam, preset=final_preset)
    final.prepare()
    thetas, vals = res.top(top_k if preset != final_preset else 1)
    if len(thetas) and vals[0] == res.best_score:
        thetas[0] = res.best_theta  # the best as the search asked for it (a start's frame), not its orbit's key
    evals = [final.evaluate(t) for t in thetas]
    order = int(np.argmin([e.value for e in evals]))
    best = evals[order]
    pattern = weave.theta_to_pattern(thetas[order])

    comment = f"snagstudio design: fitness {best.value:.6g} ({final_preset}); target {label}"
    write_atomic(out / "best.txt", format_best(weave, thetas[order], spec, comment))
    if spec is not None:  # a Weave object given without its spec cannot be written as a design
        from solver.model.material import Material
        from snagstudio.design import Design, parse_weave_spec
        from snagstudio.design_file import save_design

        save_design(
            Design(
                parse_weave_spec(spec),
                thetas[order],
                material=material if material is not None else Material(),
                target=str(Path(target).resolve()) if isinstance(target, (str, Path)) else None,
                preset=final_preset,
                name=f"best of {out.name}",
                notes=comment,
            ),
            out / "design.json",
        )
    if best.shape is not None:
        from snagstudio.export import write_shape

        write_shape(best.shape, out / "best_shape.ply")
    what = f"{weave.grid_shape[0]}x{weave.grid_shape[1]} sheet" if weave.grid_shape is not None else (spec or weave.name)
    plot_convergence(
        res.state.history,
        out / "convergence.png",
        title=f"{what}, λ = {lam}, {method}",
        x="generation" if method == "paper-ga" else "evaluations",
    )
    parts = {"deviation": best.deviation, "sparsity": best.sparsity, "lam": float(lam), "hausdorff": best.hausdorff}
    summary = {
        "weave": run_info["weave"],
        "method": method,
        "best_fitness": best.value,
        "best_fitness_search": res.best_score,
        "parts": parts,
        "final_candidates": [{"fitness": e.value, "failed": e.failed} for e in evals],
        "reason": res.reason,
        "generations": res.state.generation,
        "solves": res.n_evaluations,
        "requests": res.n_requests,
        "cache_hit_rate": res.cache_hit_rate,
        "search_time_s": search_time,
        "unsolved": [{"pattern": k.hex(), "reason": v} for k, v in res.state.failures.items()],
    }
    write_atomic(out / "summary.json", json.dumps(summary, indent=2) + "\n")
    return DesignResult(pattern=pattern, fitness=best.value, parts=parts, ga=res, out=out, weave=weave, shape=best.shape)


def _dask_client(dask):
    """(client or None, whether this run owns it) of a ``dask`` argument; a missing ``dist`` extra or
    an unreachable scheduler is a ValueError naming the fix."""
    if dask is None:
        return None, False
    if not isinstance(dask, str):
        return dask, False
    from snagstudio.errors import UsageError

    try:
        from distributed import Client
    except ImportError:
        raise UsageError("--dask needs the Dask extra: pip install 'snagstudio[dist]'") from None
    try:
        return Client(dask, timeout="10s"), True
    except (OSError, TimeoutError, ValueError) as exc:
        raise UsageError(f"--dask {dask}: cannot reach a Dask scheduler there ({exc})") from None


def check_weave_fits_target(weave, material, V, what: str = "the weave", target: str = "the target") -> None:
    """ValueError when the flat weave is less than half or more than twice the target's size.

    Sizes are bounding-box diagonals: the weave's lattice points (cell units) times the cell pitch
    ``a = w + d`` (mm), and the target's vertices ``V`` (m, 3) mm. The fitness measures the sheet
    against the target surface, so a sheet much smaller than the target "fits" anywhere on it and one
    much larger cannot fit at all: either way its value says nothing about making the target.
    """
    from solver.model.material import Material

    a = (material if material is not None else Material()).a
    pts = np.asarray(weave.points, dtype=np.float64)
    weave_mm = float(np.linalg.norm(np.ptp(pts, axis=0))) * a
    target_mm = float(np.linalg.norm(np.ptp(np.asarray(V, dtype=np.float64), axis=0)))
    ratio = weave_mm / target_mm if target_mm > 0 else float("inf")
    if 0.5 <= ratio <= 2.0:
        return
    hint = ""
    if weave.grid_shape is not None:
        M, N = weave.grid_shape
        k = target_mm / float(np.hypot(M, N) * a)  # scale the sheet, keep its aspect
        hint = f"; a sheet of about --size {max(1, round(M * k))}x{max(1, round(N * k))} matches it"
    from snagstudio.errors import UsageError

    raise UsageError(
        f"{what} is {weave_mm:.1f} mm across flat, {target} {target_mm:.1f} mm: its fitness would not "
        f"say how well it makes the target{hint}"
    )


def _resolve_weave(weave, size):
    """(Weave, spec text or None) of a run: the ``weave`` spec / Weave, or an M x N sheet from ``size``."""
    from solver.model.weave import Weave
    from snagstudio.design import build_weave, parse_weave_spec, weave_spec_text

    if weave is None:
        M, N = parse_size(size) if isinstance(size, str) else tuple(int(v) for v in size)
        weave = f"sheet:{M}x{N}"
    if isinstance(weave, Weave):
        return weave, None
    parsed = parse_weave_spec(weave)
    return build_weave(parsed), weave_spec_text(parsed)


def format_best(weave, theta, spec, comment: str) -> str:
    """Text of ``best.txt``: the ``#``/``.`` grid for a sheet, else the per-face form naming its weave.

    Parameters
    ----------
    weave : Weave
    theta : (P,) bool
    spec : str or None
        Weave spec for the ``[weave SPEC]`` line (3D weaves).
    comment : str
    """
    from snagstudio.patterns3d import format_face_pattern

    if weave.grid_shape is not None:
        return format_pattern_text(weave.theta_to_pattern(theta), comment=comment)
    return format_face_pattern(weave, theta, comment=comment, spec=spec)
