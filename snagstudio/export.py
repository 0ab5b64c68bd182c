"""export.py
-------------
Shape export: a rest shape (or any triangle surface with per-node fields) to the files other tools
read. The writing itself is done by trimesh (PLY, OBJ, STL, GLB) and meshio (VTU); this module only
gathers the arrays, checks them and picks the writer by suffix.

Every file is written atomically (temp file in the same folder, then rename), so a failed export
never leaves half a file behind, and bad input raises ValueError before anything is written.
"""

from __future__ import annotations

import io
import os
from pathlib import Path

import numpy as np

from snagstudio.patterns import write_atomic

#: suffixes :func:`write_shape` and :func:`write_mesh` understand
SHAPE_SUFFIXES = (".npz", ".ply", ".obj", ".stl", ".vtu", ".glb")

#: RGBA vertex colours by node kind (substrate, top, wall) for viewers of GLB/PLY files
KIND_COLOURS = np.array([[150, 170, 190, 255], [235, 140, 50, 255], [90, 160, 90, 255]], dtype=np.uint8)


def _suffix(path: Path) -> str:
    suffix = path.suffix.lower()
    if suffix not in SHAPE_SUFFIXES:
        raise ValueError(
            f"cannot export {path}: unknown suffix {path.suffix!r}; use one of {', '.join(SHAPE_SUFFIXES)}"
        )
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
            nodes, [("triangle", triangles)], point_data=dict(point_data),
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
    extra = _check_fields(fields, len(nodes), "per-node")
    clash = set(extra) & set(out)
    if clash:
        raise ValueError(f"extra field name(s) {sorted(clash)} clash with the built-in fields")
    out.update(extra)
    return out


def write_shape(shape, path, fields=None) -> Path:
    """Write a rest shape to ``path``; the suffix picks the format.

    Parameters
    ----------
    shape : RestShape
        ``nodes`` (n, 3) float mm, ``triangles`` (T, 3) int, ``node_kind`` (n,) int8,
        ``triangle_kind`` (T,) int8, ``trivial_nodes`` (n, 3) float (the last three optional).
    path : str or PathLike
        ``.npz`` (all arrays, numpy), ``.ply``, ``.obj``, ``.stl``, ``.glb`` (trimesh) or ``.vtu``
        (meshio, with per-node ``node_kind``, ``displacement`` and ``fields`` and per-triangle
        ``triangle_kind``).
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
        import meshio

        m = meshio.read(path)
        return np.asarray(m.points, dtype=np.float64), m.get_cells_type("triangle").astype(np.int64)
    import trimesh

    kwargs = {"maintain_order": True} if suffix == ".obj" else {}
    loaded = trimesh.load(path, process=False, force="mesh", **kwargs)
    return np.asarray(loaded.vertices, dtype=np.float64), np.asarray(loaded.faces, dtype=np.int64)
