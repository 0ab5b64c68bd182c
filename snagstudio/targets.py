"""targets.py
--------------
Target surfaces from files: load STL/PLY/OBJ (and anything trimesh or meshio reads) as a
:class:`solver.geometry.target.Target`, in mm, optionally keeping only the largest connected piece; and cut
a patch the size of a sheet around a point of a larger scan.

Patch cutting (:func:`cut_patch`): the centre is snapped to the surface; geodesic distances from it
along mesh edges (Dijkstra) and a discrete exponential map (Schmidt et al. 2006: tangent coordinates
carried from vertex to vertex along the shortest-path tree, the tangent frame turned with the normal)
give every nearby vertex a position (u, v) in the plane the sheet would be unrolled into. Faces whose
centroid (u, v) lies in the square |u|, |v| <= size/2 form the patch; u runs along ``axis``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from solver.geometry.target import Target

__all__ = ["UNITS", "load_mesh", "load_target", "largest_piece", "cut_patch", "Patch", "save_mesh"]

UNITS = {"mm": 1.0, "cm": 10.0, "m": 1000.0, "in": 25.4, "inch": 25.4}
# outside this range of bounding-box diagonal (mm) a file is almost surely in the wrong units
MIN_SIZE_MM, MAX_SIZE_MM = 1.0, 10_000.0


def _scale(units: str, scale: float | None) -> float:
    if units not in UNITS:
        raise ValueError(f"unknown units {units!r}; use one of {sorted(UNITS)}")
    s = UNITS[units] * (1.0 if scale is None else float(scale))
    if not math.isfinite(s) or s <= 0:
        raise ValueError(f"scale must be a positive number, got {scale!r}")
    return s


def meshio_read(path: Path):
    """``meshio.read(path)``, with what meshio prints kept out of the console: on a file it cannot read, meshio
    prints its complaint and calls ``sys.exit(1)`` (it would end the command, or silently a server thread);
    that becomes a ValueError carrying the complaint."""
    import contextlib
    import io

    import meshio

    said = io.StringIO()
    try:
        with contextlib.redirect_stdout(said), contextlib.redirect_stderr(said):
            return meshio.read(str(path))
    except SystemExit:
        raise ValueError(" ".join(said.getvalue().split()) or "meshio could not read the file") from None


def load_mesh(path, *, units: str = "mm", scale: float | None = None, largest: bool = False, check_size: bool = True):
    """Read a triangle mesh file into a :class:`trimesh.Trimesh` in mm.

    Parameters
    ----------
    path : str or Path
    units : str
        Units of the file: "mm" (default), "cm", "m", "in".
    scale : float, optional
        Extra factor applied after the units.
    largest : bool
        Keep only the largest connected piece (by area), e.g. to drop a marker sphere.
    check_size : bool
        Refuse meshes whose bounding-box diagonal is outside 1 mm .. 10 m after scaling.

    Raises
    ------
    FileNotFoundError
        No such file.
    ValueError
        Empty file, no triangles, non-finite coordinates, absurd size, unreadable format.
    """
    import trimesh

    from snagstudio.errors import InputError

    path = Path(path)
    if path.is_dir():
        raise InputError(f"target file {str(path)!r} is a folder, not a mesh file")
    if not path.is_file():
        raise FileNotFoundError(f"target file {str(path)!r} does not exist")
    s = _scale(units, scale)
    if path.stat().st_size == 0:
        raise ValueError(f"target file {str(path)!r} is empty")
    mesh, note, trimesh_err, meshio_err = None, None, None, None  # the errors: what each reader raised
    try:
        loaded = trimesh.load(str(path), force="mesh", process=False)
        if isinstance(loaded, trimesh.Trimesh):
            mesh = loaded
        else:
            note = f"trimesh read a {type(loaded).__name__}, not a triangle mesh"
    except Exception as exc:  # a broken or unknown file; meshio gets a chance next
        trimesh_err = f"{exc}"
        if "unexpected length" in str(exc) or isinstance(exc, (EOFError, IndexError)):
            trimesh_err = f"the file is cut short or damaged ({exc})"
    if mesh is None or len(mesh.faces) == 0:
        try:
            m = meshio_read(path)
            tri = [c.data for c in m.cells if c.type == "triangle"]
            quad = [c.data for c in m.cells if c.type == "quad"]
            faces = [np.asarray(t) for t in tri] + [np.asarray(q)[:, [0, 1, 2]] for q in quad] + [np.asarray(q)[:, [0, 2, 3]] for q in quad]
            if faces:
                mesh = trimesh.Trimesh(np.asarray(m.points)[:, :3], np.concatenate(faces), process=False)
        except Exception as exc:
            meshio_err = f"{exc}"
    if mesh is None or len(mesh.faces) == 0 or len(mesh.vertices) == 0:
        if trimesh_err and "cut short" in trimesh_err:
            raise InputError(f"target file {str(path)!r} cannot be read: {trimesh_err}")
        if trimesh_err and meshio_err:  # trimesh's reason only: meshio's repeats the path
            kind = path.suffix.lstrip(".").upper() or "mesh"
            raise InputError(f"target file {str(path)!r} is not a {kind} mesh that trimesh or meshio can read ({trimesh_err})")
        reasons = [r for r in (note or trimesh_err, meshio_err and f"meshio: {meshio_err}") if r]
        why = f" ({'; '.join(reasons)})" if reasons else ""
        raise InputError(f"target file {str(path)!r} holds no triangles: not a surface mesh{why}")
    v = np.asarray(mesh.vertices, dtype=np.float64)
    f = np.asarray(mesh.faces)
    if f.size and (f.min() < 0 or f.max() >= len(v)):
        k = int(np.flatnonzero((f < 0).any(axis=1) | (f >= len(v)).any(axis=1))[0])
        raise InputError(
            f"target file {str(path)!r}: face {k} uses vertex {int(f[k].max())} (counted from 0), but the file has only {len(v)} vertices"
        )
    bad = ~np.isfinite(v).all(axis=1)
    if bad.any():
        raise ValueError(f"target file {str(path)!r}: vertex {int(np.flatnonzero(bad)[0])} has non-finite coordinates")
    mesh = trimesh.Trimesh(v * s, np.asarray(mesh.faces), process=True)  # merge duplicate vertices (STL)
    if len(mesh.faces) == 0:
        raise ValueError(f"target file {str(path)!r}: no faces left after removing degenerate ones")
    if largest:
        mesh = largest_piece(mesh)
    diag = float(np.linalg.norm(mesh.extents))
    if check_size and not MIN_SIZE_MM <= diag <= MAX_SIZE_MM:
        hint = " (in metres? pass units='m')" if diag < MIN_SIZE_MM else " (wrong units?)"
        raise ValueError(
            f"target file {str(path)!r} is {diag:.4g} mm across after scaling by {s:g}; "
            f"expected {MIN_SIZE_MM:g} mm .. {MAX_SIZE_MM:g} mm{hint}"
        )
    mesh.metadata["name"] = path.stem
    return mesh


def largest_piece(mesh):
    """The connected piece of largest area of a :class:`trimesh.Trimesh`."""
    pieces = mesh.split(only_watertight=False)
    if len(pieces) <= 1:
        return mesh
    areas = np.array([p.area for p in pieces])
    return pieces[int(np.argmax(areas))]  # argmax: the first on ties, so the choice is reproducible


def load_target(path, *, units: str = "mm", scale: float | None = None, largest: bool = False, check_size: bool = True) -> Target:
    """Read a mesh file as a :class:`solver.geometry.target.Target` (see :func:`load_mesh` for options)."""
    mesh = load_mesh(path, units=units, scale=scale, largest=largest, check_size=check_size)
    return Target(np.asarray(mesh.vertices), np.asarray(mesh.faces), name=mesh.metadata["name"])


def save_mesh(path, vertices, faces) -> None:
    """Write a triangle mesh (format from the file extension, e.g. .ply, .stl)."""
    import trimesh

    trimesh.Trimesh(np.asarray(vertices), np.asarray(faces), process=False).export(str(path))


@dataclass(frozen=True)
class Patch:
    """A patch cut from a larger surface.

    Attributes
    ----------
    vertices : (V, 3) float
        mm, in the frame of the source mesh.
    faces : (F, 3) int
    uv : (V, 2) float
        Unrolled (exponential-map) coordinates of the vertices, mm.
    center : (3,) float
        Surface point the patch is centred on.
    normal : (3,) float
        Surface normal there.
    axis : (3,) float
        Direction of u at the centre.
    size : float
        Side of the square, mm.
    source_faces : (F,) int
        Face of the source mesh of every patch face.
    """

    vertices: np.ndarray
    faces: np.ndarray
    uv: np.ndarray
    center: np.ndarray
    normal: np.ndarray
    axis: np.ndarray
    size: float
    source_faces: np.ndarray

    def target(self, name: str = "patch") -> Target:
        return Target(self.vertices, self.faces, name=name)

    def describe(self) -> dict:
        """How the patch was cut, for notes and JSON."""
        return {
            "center_mm": np.round(self.center, 3).tolist(),
            "normal": np.round(self.normal, 4).tolist(),
            "axis_u": np.round(self.axis, 4).tolist(),
            "size_mm": self.size,
            "faces": int(len(self.faces)),
            "vertices": int(len(self.vertices)),
        }


def _transport(e: np.ndarray, n_from: np.ndarray, n_to: np.ndarray) -> np.ndarray:
    """Turn vectors e (m, 3) by the smallest rotations taking unit normals n_from to n_to."""
    c = np.einsum("ij,ij->i", n_from, n_to)
    k = np.cross(n_from, n_to)
    denom = np.maximum(1.0 + c, 1e-12)
    out = e * c[:, None] + np.cross(k, e) + k * (np.einsum("ij,ij->i", k, e) / denom)[:, None]
    out -= n_to * np.einsum("ij,ij->i", out, n_to)[:, None]
    return out / np.maximum(np.linalg.norm(out, axis=1, keepdims=True), 1e-300)


def cut_patch(mesh, center, size: float = 94.5, *, axis=None) -> Patch:
    """Cut a square patch of side ``size`` (geodesic, unrolled) around a point of a surface.

    Parameters
    ----------
    mesh : trimesh.Trimesh or Target
    center : (3,) float
        A point on or near the surface, mm; it is moved to the closest surface point.
    size : float
        Side of the square, mm. Default 94.5 mm, a 9 x 9 Mylar sheet (9 cells x 10.5 mm).
    axis : (3,) float, optional
        Direction of the patch's u side at the centre (projected onto the tangent plane); default: the
        mesh's longest principal axis (a limb's length).

    Returns
    -------
    Patch
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import dijkstra

    target = mesh if isinstance(mesh, Target) else Target(np.asarray(mesh.vertices), np.asarray(mesh.faces))
    size = float(size)
    if not math.isfinite(size) or size <= 0:
        raise ValueError(f"patch size must be a positive number of mm, got {size!r}")
    c = np.asarray(center, dtype=np.float64).reshape(-1)
    if c.shape != (3,) or not np.isfinite(c).all():
        raise ValueError(f"patch centre must be 3 finite coordinates, got {center!r}")
    V, F = target.vertices, target.faces
    d0, p0, f0 = target.closest(c[None])
    p0, f0 = p0[0], int(f0[0])
    n0 = target.normals[f0]
    a = target.axes[:, 0] if axis is None else np.asarray(axis, dtype=np.float64).reshape(3)
    e1 = a - n0 * (a @ n0)
    if np.linalg.norm(e1) < 1e-6:
        raise ValueError("patch axis is parallel to the surface normal at the centre; give another axis")
    e1 /= np.linalg.norm(e1)

    # graph: mesh edges plus a source node (index nV) joined to the 3 corners of the centre face
    nV = len(V)
    e = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
    e = np.unique(np.sort(e, axis=1), axis=0)
    w = np.linalg.norm(V[e[:, 0]] - V[e[:, 1]], axis=1)
    src_e = np.stack([np.full(3, nV), F[f0]], axis=1)
    src_w = np.linalg.norm(V[F[f0]] - p0, axis=1) + 1e-12
    rows = np.r_[e[:, 0], e[:, 1], src_e[:, 0], src_e[:, 1]]
    cols = np.r_[e[:, 1], e[:, 0], src_e[:, 1], src_e[:, 0]]
    G = coo_matrix((np.r_[w, w, src_w, src_w], (rows, cols)), shape=(nV + 1, nV + 1)).tocsr()
    reach = size * math.sqrt(0.5) * 1.5 + 1e-9  # corners of the square, plus slack for zig-zag paths
    dist, pred = dijkstra(G, indices=nV, limit=reach, return_predecessors=True)
    inside = np.flatnonzero(np.isfinite(dist[:nV]))
    # discrete exponential map, one shortest-path-tree level at a time (all vertices of a level at once)
    Vx = np.vstack([V, p0])
    Nx = np.vstack([target.vertex_normals, n0])
    uv = np.full((nV + 1, 2), np.nan)
    E1 = np.full((nV + 1, 3), np.nan)
    uv[nV], E1[nV] = 0.0, e1
    done = np.zeros(nV + 1, dtype=bool)
    done[nV] = True
    todo = inside
    while len(todo):
        par = pred[todo]
        ready = done[par]
        if not ready.any():
            break
        q, p = todo[ready], par[ready]
        np_, nq = Nx[p], Nx[q]
        e1p = E1[p]
        e2p = np.cross(np_, e1p)
        step = Vx[q] - Vx[p]
        du = np.stack([np.einsum("ij,ij->i", step, e1p), np.einsum("ij,ij->i", step, e2p)], axis=1)
        ln = np.linalg.norm(du, axis=1, keepdims=True)
        du = du * (np.linalg.norm(step, axis=1, keepdims=True) / np.maximum(ln, 1e-300))  # keep edge length
        uv[q] = uv[p] + du
        E1[q] = _transport(e1p, np_, nq)
        done[q] = True
        todo = todo[~ready]
    uv = uv[:nV]
    ok = np.isfinite(uv).all(axis=1)
    face_ok = ok[F].all(axis=1)
    cuv = np.where(face_ok[:, None], np.nan_to_num(uv)[F].mean(axis=1), np.inf)
    keep = np.flatnonzero(face_ok & (np.abs(cuv) <= size / 2).all(axis=1))
    if len(keep) == 0:
        raise ValueError("the patch is empty: the centre is far from the surface or size is too small")
    # keep the piece of the cut that holds the centre face (a square can reach across a gap)
    import trimesh

    sub = trimesh.Trimesh(V, F[keep], process=False)
    labels = trimesh.graph.connected_component_labels(sub.face_adjacency, node_count=len(keep))
    where = np.flatnonzero(keep == f0)
    if len(where):
        keep = keep[labels == labels[where[0]]]
    used, inv = np.unique(F[keep], return_inverse=True)
    return Patch(vertices=V[used], faces=inv.reshape(-1, 3), uv=uv[used], center=p0, normal=n0, axis=e1, size=size, source_faces=keep)
