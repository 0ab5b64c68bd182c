"""export.py
-------------
Shape export: a rest shape (or any triangle surface with per-node fields) to the files other tools
read. The writing itself is done by trimesh (PLY, OBJ, STL, GLB) and meshio (VTU); this module only
gathers the arrays, checks them and picks the writer by suffix.

:func:`write_shape` writes the rest shape; :func:`write_smoothed` writes its smoothed surface
(``solver.geometry.smooth.smoothed_surface``: substrate only, snag tops and walls removed) or the hole-filled
display surface (``solver.geometry.smooth.filled_surface``), with per-node node kind, displacement and, when a
target is given, the deviation to it (``solver.measure.deviation.shape_deviation``).

Every file is written atomically (temp file in the same folder, then rename), so a failed export
never leaves half a file behind, and bad input raises ValueError before anything is written.
"""

from __future__ import annotations

import contextlib
import io
import os
import re
from pathlib import Path

import numpy as np

from snagstudio.patterns import write_atomic

#: suffixes :func:`write_shape` and :func:`write_mesh` understand
SHAPE_SUFFIXES = (".npz", ".ply", ".obj", ".stl", ".vtu", ".glb")

#: RGBA vertex colours by node kind (substrate, top, wall, filled) for viewers of GLB/PLY files
KIND_COLOURS = np.array([[150, 170, 190, 255], [235, 140, 50, 255], [90, 160, 90, 255], [205, 205, 215, 255]], dtype=np.uint8)

#: ``node_kind`` of nodes that hole filling made (smoothed-surface export only)
FILLED = 3


def _suffix(path: Path) -> str:
    suffix = path.suffix.lower()
    if suffix not in SHAPE_SUFFIXES:
        raise ValueError(f"cannot export {path}: unknown suffix {path.suffix!r}; use one of {', '.join(SHAPE_SUFFIXES)}")
    return suffix


def _check_fields(fields, n: int, what: str) -> dict[str, np.ndarray]:
    """Per-node (or per-triangle) arrays: name -> (n,) or (n, k) numeric."""
    out: dict[str, np.ndarray] = {}
    for name, value in (fields or {}).items():
        if not isinstance(name, str) or not name.isidentifier():
            raise ValueError(f"{what} field name {name!r} must be a plain identifier (letters, digits, _)")
        arr = np.asarray(value)
        if arr.dtype.kind not in "biuf":
            raise ValueError(f"{what} field {name!r} must be numeric, got dtype {arr.dtype}")
        if arr.ndim not in (1, 2) or arr.shape[0] != n:
            raise ValueError(f"{what} field {name!r} has shape {arr.shape}, expected ({n},) or ({n}, k)")
        if arr.dtype.kind == "f" and not np.isfinite(arr).all():
            bad = int(np.flatnonzero(~np.isfinite(arr.reshape(n, -1)).all(axis=1))[0])
            raise ValueError(f"{what} field {name!r} is not finite at entry {bad}")
        out[name] = arr
    return out


def _check_mesh(nodes, triangles) -> tuple[np.ndarray, np.ndarray]:
    nodes = np.asarray(nodes, dtype=np.float64)
    triangles = np.asarray(triangles)
    if nodes.ndim != 2 or nodes.shape[1] != 3 or len(nodes) == 0:
        raise ValueError(f"mesh nodes must be (n, 3) with n > 0, got shape {nodes.shape}")
    if not np.isfinite(nodes).all():
        bad = int(np.flatnonzero(~np.isfinite(nodes).all(axis=1))[0])
        raise ValueError(f"mesh node {bad} is not finite: {nodes[bad]}")
    if triangles.ndim != 2 or triangles.shape[1] != 3 or len(triangles) == 0 or triangles.dtype.kind not in "iu":
        raise ValueError(f"mesh triangles must be (T, 3) int with T > 0, got shape {triangles.shape} {triangles.dtype}")
    if triangles.min() < 0 or triangles.max() >= len(nodes):
        bad = int(np.flatnonzero((triangles < 0).any(axis=1) | (triangles >= len(nodes)).any(axis=1))[0])
        raise ValueError(f"mesh triangle {bad} indexes nodes {triangles[bad].tolist()}, only {len(nodes)} exist")
    return nodes, triangles.astype(np.int64)


def write_mesh(nodes, triangles, path, point_data=None, cell_data=None) -> Path:
    """Write a triangle surface with optional per-node and per-triangle fields.

    Parameters
    ----------
    nodes : (n, 3) float
        Node positions, mm.
    triangles : (T, 3) int
        Node indices of each triangle.
    path : str or PathLike
        Output file; the suffix picks the format (see :data:`SHAPE_SUFFIXES`).
    point_data : dict of str -> (n,) or (n, k) numeric, optional
        Per-node fields. Kept by VTU (point data), PLY (vertex properties, scalars only) and NPZ.
        A field named ``node_kind`` also colours GLB/PLY vertices.
    cell_data : dict of str -> (T,) or (T, k) numeric, optional
        Per-triangle fields. Kept by VTU (cell data) and NPZ.

    Returns
    -------
    Path
        The file written.

    Raises
    ------
    ValueError
        Unknown suffix, bad array shapes, non-finite values, or a missing output folder.
    """
    path = Path(path)
    suffix = _suffix(path)
    nodes, triangles = _check_mesh(nodes, triangles)
    point_data = _check_fields(point_data, len(nodes), "per-node")
    cell_data = _check_fields(cell_data, len(triangles), "per-triangle")
    if not path.parent.is_dir():
        raise ValueError(f"cannot export {path}: folder {path.parent} does not exist")

    if suffix == ".npz":
        buf = io.BytesIO()
        arrays = {"nodes": nodes, "triangles": triangles}
        arrays.update({f"node_{k}": v for k, v in point_data.items()})
        arrays.update({f"triangle_{k}": v for k, v in cell_data.items()})
        np.savez_compressed(buf, **arrays)
        write_atomic(path, buf.getvalue())
    elif suffix == ".vtu":
        import meshio

        mesh = meshio.Mesh(
            nodes,
            [("triangle", triangles)],
            point_data=dict(point_data),
            cell_data={k: [v] for k, v in cell_data.items()},
        )
        # meshio writes to a path only; write next to the target, then rename
        tmp = path.with_name(f".{path.stem}.tmp{os.getpid()}.vtu")
        try:
            meshio.write(tmp, mesh, file_format="vtu")
            os.replace(tmp, path)
        finally:
            if tmp.exists():
                tmp.unlink()
    else:
        import trimesh

        # process=False: keep node order and duplicates so files match the solver's node numbering
        mesh = trimesh.Trimesh(vertices=nodes, faces=triangles, process=False)
        if "node_kind" in point_data and suffix in (".glb", ".ply"):
            kind = np.clip(point_data["node_kind"].astype(np.int64), 0, len(KIND_COLOURS) - 1)
            mesh.visual.vertex_colors = KIND_COLOURS[kind]
        if suffix == ".ply":
            # PLY vertex properties are scalars; split vector fields into name_0, name_1, ...
            for name, value in point_data.items():
                cols = value.reshape(len(nodes), -1)
                if cols.shape[1] == 1:
                    mesh.vertex_attributes[name] = cols[:, 0]
                else:
                    for k in range(cols.shape[1]):
                        mesh.vertex_attributes[f"{name}_{k}"] = cols[:, k]
        file_type = suffix[1:]
        kwargs = {"digits": 10} if suffix == ".obj" else {}
        data = mesh.export(file_type=file_type, **kwargs)
        write_atomic(path, data if isinstance(data, (bytes, str)) else bytes(data))
    return path


def _shape_arrays(shape) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]:
    """nodes (n,3), triangles (T,3), node_kind (n,), triangle_kind (T,), trivial_nodes (n,3) or None."""
    missing = [name for name in ("nodes", "triangles") if getattr(shape, name, None) is None]
    if missing:
        raise ValueError(f"cannot export shape: it has no {', '.join(missing)}")
    nodes, triangles = _check_mesh(shape.nodes, shape.triangles)
    n, T = len(nodes), len(triangles)
    node_kind = getattr(shape, "node_kind", None)
    node_kind = np.zeros(n, dtype=np.int8) if node_kind is None else np.asarray(node_kind)
    if node_kind.shape != (n,):
        raise ValueError(f"shape.node_kind has shape {node_kind.shape}, expected ({n},)")
    tri_kind = getattr(shape, "triangle_kind", None)
    tri_kind = np.zeros(T, dtype=np.int8) if tri_kind is None else np.asarray(tri_kind)
    if tri_kind.shape != (T,):
        raise ValueError(f"shape.triangle_kind has shape {tri_kind.shape}, expected ({T},)")
    trivial = getattr(shape, "trivial_nodes", None)
    if trivial is not None:
        trivial = np.asarray(trivial, dtype=np.float64)
        if trivial.shape != nodes.shape:
            raise ValueError(f"shape.trivial_nodes has shape {trivial.shape}, nodes have {nodes.shape}")
    return nodes, triangles, node_kind.astype(np.int8), tri_kind.astype(np.int8), trivial


def shape_fields(shape, fields=None) -> dict[str, np.ndarray]:
    """Per-node fields written with a rest shape.

    Parameters
    ----------
    shape : RestShape
        Needs ``nodes`` (n, 3), ``triangles`` (T, 3); uses ``node_kind`` (n,) and
        ``trivial_nodes`` (n, 3) when present.
    fields : dict of str -> (n,) or (n, k), optional
        Extra per-node fields, e.g. ``{"deviation": d}`` (n,) float mm.

    Returns
    -------
    dict
        ``node_kind`` (n,) int8 (0 substrate, 1 top, 2 wall), ``displacement`` (n, 3) float
        (rest minus trivial position, mm; only when the shape has trivial nodes), then ``fields``.
    """
    nodes, _, node_kind, _, trivial = _shape_arrays(shape)
    out: dict[str, np.ndarray] = {"node_kind": node_kind}
    if trivial is not None:
        out["displacement"] = nodes - trivial
    return _with_extra_fields(out, fields, len(nodes))


def _with_extra_fields(point_data: dict, fields, n: int) -> dict[str, np.ndarray]:
    """``point_data`` (the built-in per-node fields of n nodes) and the caller's ``fields``, checked
    (:func:`_check_fields`) and not reusing a built-in name."""
    extra = _check_fields(fields, n, "per-node")
    clash = set(extra) & set(point_data)
    if clash:
        raise ValueError(f"extra field name(s) {sorted(clash)} clash with the built-in fields")
    return {**point_data, **extra}


def write_shape(shape, path, fields=None) -> Path:
    """Write a rest shape to ``path``; the suffix picks the format.

    Parameters
    ----------
    shape : RestShape
        ``nodes`` (n, 3) float mm, ``triangles`` (T, 3) int, ``node_kind`` (n,) int8,
        ``triangle_kind`` (T,) int8, ``trivial_nodes`` (n, 3) float (the last three optional).
    path : str or PathLike
        ``.npz`` (all arrays, numpy), ``.ply``, ``.obj``, ``.stl``, ``.glb`` (trimesh) or ``.vtu``
        (meshio, with per-node ``node_kind``, ``displacement`` and ``fields`` and the per-triangle
        kind as ``kind``; NPZ prefixes them ``node_`` and ``triangle_``).
    fields : dict of str -> (n,) or (n, k) numeric, optional
        Extra per-node fields such as ``deviation`` to the target.

    Returns
    -------
    Path

    Raises
    ------
    ValueError
        Unknown suffix or inconsistent arrays; nothing is written then.
    """
    path = Path(path)
    _suffix(path)
    point_data = shape_fields(shape, fields)
    nodes, triangles, _, tri_kind, trivial = _shape_arrays(shape)
    if path.suffix.lower() == ".npz" and trivial is not None:
        point_data = {**point_data, "trivial": trivial}
    return write_mesh(nodes, triangles, path, point_data=point_data, cell_data={"kind": tri_kind})


def read_mesh(path) -> tuple[np.ndarray, np.ndarray]:
    """Read a surface written by :func:`write_mesh` back (for checks and re-import).

    Parameters
    ----------
    path : str or PathLike

    Returns
    -------
    nodes : (n, 3) float
        As stored; for STL (which has no shared vertices) the 3 T triangle corners.
    triangles : (T, 3) int
    """
    path = Path(path)
    suffix = _suffix(path)
    if not path.is_file():
        raise ValueError(f"cannot read mesh {path}: no such file")
    if suffix == ".npz":
        with np.load(path) as data:
            return data["nodes"], data["triangles"]
    if suffix == ".vtu":
        from snagstudio.targets import meshio_read

        m = meshio_read(path)
        return np.asarray(m.points, dtype=np.float64), m.get_cells_type("triangle").astype(np.int64)
    import trimesh

    kwargs = {"maintain_order": True} if suffix == ".obj" else {}
    loaded = trimesh.load(path, process=False, force="mesh", **kwargs)
    return np.asarray(loaded.vertices, dtype=np.float64), np.asarray(loaded.faces, dtype=np.int64)


# ------------------------------------------------------------------------------- smoothed surface


def _trivial_stand_in(shape):
    """The shape's trivial configuration with the same topology, so :func:`solver.geometry.smooth.filled_surface`
    of it gives the trivial position of every filled node (the fill is linear in the positions)."""
    import types

    pn = np.asarray(shape.trivial.point_node, dtype=np.int64)
    tn = np.asarray(shape.trivial_nodes, dtype=np.float64)
    pp = np.where((pn >= 0)[:, None], tn[np.maximum(pn, 0)], np.nan)
    return types.SimpleNamespace(
        nodes=tn,
        triangles=shape.triangles,
        triangle_kind=shape.triangle_kind,
        weave=shape.weave,
        theta=shape.theta,
        trivial=shape.trivial,
        point_positions=pp,
    )


def smoothed_export(shape, *, filled: bool = False, target=None, deviation=None, frame: str = "shape"):
    """Arrays of the smoothed (or hole-filled) surface of a rest shape, with its per-node fields.

    Parameters
    ----------
    shape : RestShape
        ``nodes`` (n, 3), ``triangles`` (T, 3), ``triangle_kind`` (T,), ``node_kind`` (n,) and
        ``trivial_nodes`` (n, 3); ``filled=True`` also needs ``weave``, ``theta``, ``trivial`` and
        ``point_positions`` (the full RestShape contract).
    filled : bool
        False: :func:`solver.geometry.smooth.smoothed_surface` (what the deviation is measured on).
        True: :func:`solver.geometry.smooth.filled_surface` (snag holes filled, for display).
    target : solver.geometry.target.Target, optional
        Measure the deviation to it (rigid registration of the smoothed nodes, then exact distances).
        Filled nodes are measured in the same pose.
    deviation : solver.measure.deviation.Deviation, optional
        A deviation already computed by :func:`solver.measure.deviation.shape_deviation` for this shape (saves
        registering again when several files are written). Needs ``target`` too when ``filled``.
    frame : {"shape", "target"}
        Coordinates of the written nodes: the rest shape's frame, or registered onto the target.

    Returns
    -------
    surface : solver.geometry.smooth.SmoothedSurface
        With ``nodes`` (Q, 3) float mm in the chosen frame, ``triangles`` (S, 3) int.
    point_data : dict
        ``node_kind`` (Q,) int8 (0 substrate, 3 = :data:`FILLED` for nodes made by hole filling),
        ``rest_node`` (Q,) int64 (rest-shape node, -1 for made nodes), ``displacement`` (Q, 3) float
        mm (rest minus trivial position; filled nodes: the fill of the displacements); with a target
        also ``deviation`` (Q,) float mm and, when the mean ribbon length L̄ is known,
        ``deviation_normalized`` (Q,) float (δ/L̄).
    cell_data : dict
        ``filled`` (S,) int8: 1 for the triangles that fill a snag hole.
    deviation : solver.measure.deviation.Deviation or None
        The deviation used (computed here when only ``target`` was given).

    Raises
    ------
    ValueError
        Inconsistent shape arrays, a deviation of another surface, a bad ``frame``.
    """
    from solver.geometry.smooth import filled_surface, smoothed_surface

    if frame not in ("shape", "target"):
        raise ValueError(f"frame must be 'shape' or 'target', got {frame!r}")
    nodes, _, node_kind, _, trivial = _shape_arrays(shape)
    if trivial is None:
        raise ValueError("cannot export the smoothed surface: the shape has no trivial_nodes (no displacement)")
    surf = filled_surface(shape) if filled else smoothed_surface(shape)
    # filled_surface numbers the substrate part (the nodes of the unfilled triangles) first
    base_n = int(np.unique(surf.triangles[~surf.filled]).size)
    Q = len(surf.nodes)
    made = np.arange(Q) >= base_n
    if filled and made.any():
        # exact: the same fill applied to the trivial positions
        disp = surf.nodes - filled_surface(_trivial_stand_in(shape)).nodes
    else:
        disp = surf.nodes - trivial[surf.node_index]
    kind = np.where(made, FILLED, node_kind[np.maximum(surf.node_index, 0)]).astype(np.int8)
    point_data = {"node_kind": kind, "rest_node": np.where(made, -1, surf.node_index).astype(np.int64), "displacement": disp}
    if deviation is None and target is not None:
        from solver.measure.deviation import shape_deviation

        deviation = shape_deviation(shape, target)
    out_nodes = surf.nodes
    if deviation is not None:
        d = np.asarray(deviation.distance, dtype=np.float64)
        if d.shape != (base_n,):
            raise ValueError(
                f"the deviation has {d.size} nodes, the smoothed surface of this shape has {base_n}: it was computed for another shape"
            )
        R, t = np.asarray(deviation.rotation), np.asarray(deviation.translation)
        if made.any():
            if target is None:
                raise ValueError("the filled surface has nodes the deviation does not cover: pass target as well")
            d = np.concatenate([d, target.distance(surf.nodes[made] @ R.T + t)])
        point_data["deviation"] = d
        if deviation.mean_ribbon_length is not None:
            point_data["deviation_normalized"] = d / float(deviation.mean_ribbon_length)
        if frame == "target":
            out_nodes = surf.nodes @ R.T + t
            point_data["displacement"] = disp @ R.T  # vectors turn with the nodes
    elif frame == "target":
        raise ValueError("frame='target' needs a target or a deviation to register onto")
    from dataclasses import replace

    surf = replace(surf, nodes=out_nodes)
    return surf, point_data, {"filled": surf.filled.astype(np.int8)}, deviation


def write_smoothed(shape, path, *, filled: bool = False, target=None, deviation=None, frame: str = "shape", fields=None) -> Path:
    """Write the smoothed surface of a rest shape (or its hole-filled display surface).

    Parameters
    ----------
    shape : RestShape
    path : str or PathLike
        The suffix picks the format (``.npz``, ``.ply``, ``.obj``, ``.stl``, ``.glb``, ``.vtu``). VTU and
        NPZ keep every field; PLY keeps scalar fields (vectors split into ``name_0``..); GLB and PLY are
        coloured by ``node_kind``.
    filled, target, deviation, frame
        See :func:`smoothed_export`.
    fields : dict of str -> (Q,) or (Q, k) numeric, optional
        Extra per-node fields, in the written surface's node order.

    Returns
    -------
    Path

    Raises
    ------
    ValueError
        Bad suffix, inconsistent arrays or fields; nothing is written then.
    """
    path = Path(path)
    _suffix(path)
    surf, point_data, cell_data, _ = smoothed_export(shape, filled=filled, target=target, deviation=deviation, frame=frame)
    point_data = _with_extra_fields(point_data, fields, len(surf.nodes))
    return write_mesh(surf.nodes, surf.triangles, path, point_data=point_data, cell_data=cell_data)


# ------------------------------------------------------------------- output paths of the command line


def _existing_ancestor(path: Path) -> Path:
    """``path`` itself or its nearest ancestor that exists (``.`` for a relative path of new folders)."""
    for p in [path, *path.parents]:
        if p.exists() or p.is_symlink():
            return p
    return Path(".")


def _probe_writable(folder: Path, shown: Path, option: str) -> None:
    """OutputError naming ``shown`` unless a file can be made (and removed) in ``folder``: the permission
    bits do not tell (root, read-only mounts, /proc)."""
    import tempfile

    from snagstudio.errors import OutputError

    try:
        fd, tmp = tempfile.mkstemp(prefix=".probe-", dir=folder)
    except OSError as exc:
        raise OutputError(f"{option} {shown}: cannot write in folder {folder} ({exc.strerror or exc})") from None
    os.close(fd)
    os.unlink(tmp)


def check_output_file(out, option: str = "--out") -> None:
    """OutputError, before any work, when ``out`` cannot become a file: a folder, a parent that is a file
    or missing, or a folder where no file can be made."""
    from snagstudio.errors import OutputError

    out = Path(out)
    if out.is_dir():
        raise OutputError(f"{option} {out} is a folder; give a file name such as {out / 'shape.ply'}")
    parent = out.parent
    if not parent.exists():
        found = _existing_ancestor(parent)
        if found.exists() and not found.is_dir():
            raise OutputError(f"{option} {out}: {found} is a file, not a folder")
        raise OutputError(f"{option} {out}: folder {parent} does not exist")
    if not parent.is_dir():
        raise OutputError(f"{option} {out}: {parent} is a file, not a folder")
    _probe_writable(parent, out, option)


def check_output_folder(out, option: str = "--out") -> None:
    """OutputError, before any work, when ``out`` cannot become a folder of files: it is a file, one of
    its ancestors is a file, or the folder (or the nearest existing ancestor it would be made in) takes
    no new files. Makes nothing."""
    from snagstudio.errors import OutputError

    out = Path(out)
    found = _existing_ancestor(out)
    if found == out and not out.is_dir():
        raise OutputError(f"{option} {out} is a file, not a folder")
    if not found.is_dir():
        raise OutputError(f"{option} {out}: {found} is a file, not a folder")
    _probe_writable(found, out, option)


def check_not_inputs(outputs, inputs, out, option: str = "--out") -> None:
    """OutputError naming ``option out`` when one of ``outputs`` (files a command is about to replace or
    remove) is one of ``inputs`` (files it reads): the same file by path, symlink or hard link."""
    from snagstudio.errors import OutputError

    ins = [Path(i) for i in inputs if i is not None and Path(i).is_file()]
    for o in outputs:
        o = Path(o)
        if not o.is_file():
            continue
        for i in ins:
            if os.path.samefile(o, i):
                same = "" if o.resolve() == i.resolve() else f" (the same file as {o.name})"
                raise OutputError(f"{option} {out} would replace the input {i}{same}; choose another {option}")


#: hidden folder a :class:`StagedFolder` writes into: ``.staged-HOST-PID-START-XXXX`` names the host and the
#: process that made it (START: the process's start time in clock ticks since boot, ``x`` where /proc is
#: missing), so that a later command can tell one left by a killed process (``kill -9``) from one in use
STAGED_NAME = re.compile(r"\.staged-(?P<host>[A-Za-z0-9._]+)-(?P<pid>\d+)-(?P<start>\d+|x)-[A-Za-z0-9_]+")


def _host() -> str:
    """This machine's name in the characters a staged folder's name allows (no ``-``)."""
    import socket

    return re.sub(r"[^A-Za-z0-9.]", "_", socket.gethostname()) or "_"


def _start_time(pid: int) -> str | None:
    """Start time of process ``pid`` (clock ticks since boot, field 22 of /proc/PID/stat), None without /proc."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    return stat[stat.rindex(")") + 2 :].split()[19]


def stale_staged_owner(name: str) -> int | None:
    """The PID of the process that made the staged folder ``name`` when that process has provably ended
    (it was made on this host and no process has that PID, or the one that has it started at another
    time), else None: a folder of a live process, of another host (a shared disk) or not named by
    :data:`STAGED_NAME` is never taken for stale."""
    m = STAGED_NAME.fullmatch(name)
    if m is None or m["host"] != _host():
        return None
    pid = int(m["pid"])
    if pid <= 0:
        return None
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return pid
    except OSError:  # PermissionError: a process of another user has that PID, alive
        pass
    start = _start_time(pid)
    return pid if m["start"] != "x" and start is not None and start != m["start"] else None


@contextlib.contextmanager
def signals_deferred():
    """SIGINT and SIGTERM that arrive in the block take effect when it ends (their handlers run then), so
    that moving staged files into place, or removing them, is never cut short half-way. Outside the
    main thread (where handlers cannot be set) the block runs as is."""
    import signal
    import threading

    if threading.current_thread() is not threading.main_thread():
        yield
        return
    pending: list[int] = []
    old = {}
    try:
        for sig in (signal.SIGINT, signal.SIGTERM):
            old[sig] = signal.signal(sig, lambda signum, frame: pending.append(signum))
        yield
    finally:
        for sig, handler in old.items():
            signal.signal(sig, handler)
        for sig in dict.fromkeys(pending):
            handler = old[sig]
            if callable(handler):
                handler(sig, None)
            elif handler == signal.SIG_DFL:
                os.kill(os.getpid(), sig)


#: record, in an output folder, of the files the commands wrote there: ``{"written": {"export": [names], ...}}``.
#: A later run of a command replaces or removes only files its own list names (docs/cli.md)
MANIFEST = ".snagstudio-files.json"


def read_manifest(out) -> dict[str, list[str]]:
    """Command -> names of the files it wrote in ``out``, from ``out/MANIFEST``; empty when there is none
    or it cannot be read (then no file in ``out`` is known to be a command's)."""
    import json

    try:
        data = json.loads((Path(out) / MANIFEST).read_text(encoding="utf-8"))
        written = data["written"]
        return {str(c): [str(n) for n in names] for c, names in written.items() if isinstance(names, list)}
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        return {}


def _write_manifest(out: Path, written: dict[str, list[str]]) -> None:
    import json

    data = {
        "format": "snagstudio-files",
        "version": 1,
        "about": "files snagstudio commands wrote in this folder: a later run replaces or removes only these",
        "written": {c: sorted(set(n)) for c, n in sorted(written.items()) if n},
    }
    write_atomic(out / MANIFEST, json.dumps(data, indent=1) + "\n")


class StagedFolder:
    """Write a set of files into ``out`` all at once: ``with StagedFolder(out) as st:`` gives an empty
    hidden folder ``st.dir`` inside ``out`` to write into; on leaving the block its files are moved into
    ``out`` (replacing files of the same names) and, with ``remove_unwritten``, the files of ``out``
    matching ``names`` that were not written this time are removed.

    ``names`` (a regular expression, or a collection of file names) and ``command`` say which files of
    ``out`` the command writes: such a file that ``out``'s :data:`MANIFEST` does not list as written by
    an earlier run of ``command`` (a file of the user's that happens to have that name) is not replaced
    or removed: OutputError naming it on entering, before any work, unless ``overwrite``. On success the
    manifest lists the command's files.

    On any exception, Ctrl-C and SIGTERM included, nothing in ``out`` changes: the hidden folder, and
    any folder this made, are removed (a signal that arrives while files are moved in or removed takes
    effect when that is done). The hidden folder's name (:data:`STAGED_NAME`) names the process that
    made it: one left by a process that was killed (``kill -9``) is removed by the next StagedFolder
    into ``out`` that succeeds (:func:`stale_staged_owner`). After the block ``st.files`` lists the
    files in ``out`` written this time."""

    def __init__(
        self, out, names=None, command: str = "", remove_unwritten: bool = False, overwrite: bool = False, log=None, option: str = "--out"
    ):
        self.out, self.command, self.log, self.option = Path(out), command, log, option
        if names is None:
            self._match = lambda name: False
        elif hasattr(names, "fullmatch"):
            self._match = lambda name: names.fullmatch(name) is not None
        else:
            self._match = frozenset(names).__contains__
        self.remove_unwritten, self.overwrite = remove_unwritten, overwrite
        self.dir: Path | None = None
        self.files: list[Path] = []
        self._made: Path | None = None
        self._allowed: set[str] = set()

    def _check_names(self) -> None:
        """OutputError naming the files of ``out`` this would replace or remove without knowing them to be
        its own: not listed for ``command`` in the manifest (nor, with ``overwrite``, seen on entering)."""
        from snagstudio.errors import OutputError

        if not self.out.is_dir():
            return
        ours = set(read_manifest(self.out).get(self.command, [])) | self._allowed
        found = [p for p in sorted(self.out.iterdir()) if self._match(p.name)]
        folders = [p.name for p in found if p.is_dir() and not p.is_symlink()]
        if folders:
            raise OutputError(
                f"{self.option} {self.out}: {', '.join(folders)} is a folder where {self.command} writes a file; "
                f"move it or choose another {self.option}"
            )
        foreign = [p.name for p in found if p.name not in ours]
        if foreign and not self.overwrite:
            what = "replace or remove" if self.remove_unwritten else "replace"
            raise OutputError(
                f"{self.option} {self.out} holds {', '.join(foreign)}, which this {self.command} would {what} but no earlier "
                f"{self.command} wrote there (the folder's {MANIFEST} does not list it): move it, choose another "
                f"{self.option}, or give --overwrite to {what} it"
            )

    def __enter__(self) -> "StagedFolder":
        import tempfile

        from snagstudio.errors import OutputError

        check_output_folder(self.out, self.option)
        self._check_names()
        if self.overwrite and self.out.is_dir():  # what --overwrite was given for; a file made during the run is not
            self._allowed = {p.name for p in self.out.iterdir() if self._match(p.name)}
        for p in [self.out, *self.out.parents]:  # the outermost folder this makes, removed on failure
            if p.exists():
                break
            self._made = p
        with signals_deferred():  # a Ctrl-C between making the folder and returning it would leave it
            try:
                self.out.mkdir(parents=True, exist_ok=True)
                prefix = f".staged-{_host()}-{os.getpid()}-{_start_time(os.getpid()) or 'x'}-"
                self.dir = Path(tempfile.mkdtemp(prefix=prefix, dir=self.out))
            except OSError as exc:
                self._remove_made()
                raise OutputError(f"{self.option} {self.out}: cannot write there ({exc.strerror or exc})") from None
        return self

    def _remove_made(self) -> None:
        import shutil

        if self.dir is not None:
            shutil.rmtree(self.dir, ignore_errors=True)
        if self._made is not None:
            shutil.rmtree(self._made, ignore_errors=True)

    def _remove_stale_staged(self) -> None:
        """Remove the hidden folders that processes which have ended left in ``out``."""
        import shutil

        for p in sorted(self.out.iterdir()):
            if p == self.dir or p.is_symlink() or not p.is_dir():
                continue
            pid = stale_staged_owner(p.name)
            if pid is not None:
                shutil.rmtree(p, ignore_errors=True)
                if self.log is not None:
                    self.log(f"removed {p} (left by process {pid}, which was stopped before it finished)")

    def __exit__(self, exc_type, exc, tb) -> bool:
        import shutil

        with signals_deferred():
            if exc_type is not None:
                self._remove_made()
                return False
            try:
                self._check_names()  # a file of that name made while the command ran is the user's too
                staged = sorted(p for p in self.dir.iterdir() if p.is_file())
                names = {p.name for p in staged}
                manifest = read_manifest(self.out)
                if self.command:  # listed before they are moved in: a kill -9 half-way leaves them known
                    _write_manifest(self.out, {**manifest, self.command: [*manifest.get(self.command, []), *names]})
                for p in staged:
                    os.replace(p, self.out / p.name)
                if self.remove_unwritten:
                    for old in sorted(self.out.iterdir()):
                        if old.is_file() and old.name not in names and self._match(old.name):
                            old.unlink()
                            if self.log is not None:
                                self.log(f"removed {old} (an earlier {self.command}'s file that this one does not write)")
                if self.command:
                    kept = [n for n in [*manifest.get(self.command, []), *names] if (self.out / n).is_file()]
                    _write_manifest(self.out, {**manifest, self.command: kept})
            except BaseException:
                self._remove_made()
                raise
            shutil.rmtree(self.dir, ignore_errors=True)
            self._remove_stale_staged()
        self.files = [self.out / n for n in sorted(names)]
        return False
