"""weaves3d.py
--------------
3D plain weaves (paper section 2.2, after Tu & Filipov 2025): surfaces of unit-square cells on the
integer lattice, placed flat and glued at 90° folds. This *is* their trivial shape; the solver's
self-morphing then rounds it off (``docs/model.md``, "Weave").

* :func:`cone` - three n × n sectors around a valence-3 vertex (a cube corner); n = 7 gives the
  paper's 21 ribbons of 2n cells.
* :func:`saddle` - six n × n sectors around a valence-6 vertex (a zig-zag of six quadrants);
  n = 7 gives 42 ribbons.
* :func:`column` - the surface of an a × b × h box, closed by its cover or open at the top.
* :func:`lattice_weave` - any surface of unit squares on the integer lattice.
* :func:`polycube_surface` - the boundary of a union of unit cubes.

Every cell has ccw corners about its outward normal, a stable id (its row in ``cells``) and an
address (face or sector, row, col). Points shared by cells are merged: one lattice point per position.
"""

from __future__ import annotations

import numpy as np

from .ribbons import edge_neighbours
from .weave import Weave

_E = np.eye(3, dtype=np.int64)


def _check_size(name: str, v) -> int:
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
        raise ValueError(f"{name} must be a positive integer, got {v!r}")
    return int(v)


def _grid_face(origin, u, v, nu: int, nv: int) -> tuple[np.ndarray, np.ndarray]:
    """Corners of an nu × nv grid of unit squares spanned by lattice directions u (rows), v (cols).

    Returns
    -------
    corners : (nu * nv, 4, 3) int64
        ccw about ``u × v``; square (r, c) is row ``r * nv + c``.
    rc : (nu * nv, 2) int64
        (row, col) of each square.
    """
    origin, u, v = (np.asarray(x, dtype=np.int64) for x in (origin, u, v))
    r, c = np.meshgrid(np.arange(nu), np.arange(nv), indexing="ij")
    r, c = r.ravel(), c.ravel()
    dr = np.array([0, 1, 1, 0])
    dc = np.array([0, 0, 1, 1])
    corners = origin + (r[:, None] + dr)[..., None] * u + (c[:, None] + dc)[..., None] * v
    return corners, np.stack([r, c], axis=1)


def lattice_weave(squares, address=None, name: str = "polycube") -> Weave:
    """A weave from unit squares on the integer lattice.

    Parameters
    ----------
    squares : (P, 4, 3) int-valued array or (P, 5) int array
        Either the four corners of every square, counter-clockwise about its outward normal, or rows
        ``(x, y, z, axis, sign)``: the square perpendicular to ``axis`` (0, 1, 2) whose lowest corner is
        (x, y, z), with outward normal ``sign`` (+1 / -1) along that axis.
    address : (P, 3) int, optional
        (face, row, col) of every square; by default (plane, u, v) where plane numbers the distinct
        (axis, sign, level) planes and (u, v) are lattice coordinates in that plane from its lowest square.
    name : str

    Returns
    -------
    Weave
        ``points`` merged (one per lattice position), ``cells`` in the order given.

    Raises
    ------
    ValueError
        Naming the square that is not a unit lattice square, repeats another, shares an edge with
        more than one other square, or is oriented against its neighbour.
    """
    sq = np.asarray(squares)
    if sq.dtype == object or sq.dtype.kind not in "biuf":
        raise ValueError(f"squares must be a numeric array, got dtype {sq.dtype}")
    if sq.ndim == 2 and sq.shape[1] == 5:
        sq = _squares_from_rows(sq)
    if sq.ndim != 3 or sq.shape[1:] != (4, 3) or len(sq) == 0:
        raise ValueError(f"squares must be (P, 4, 3) corners or (P, 5) rows (x, y, z, axis, sign), got shape {sq.shape}")
    if not np.isfinite(sq).all():
        p = int(np.flatnonzero(~np.isfinite(sq).all(axis=(1, 2)))[0])
        raise ValueError(f"square {p} has a non-finite corner")
    corners = np.rint(sq).astype(np.int64)
    off = np.abs(sq - corners).max(axis=(1, 2))
    if (off > 1e-9).any():
        p = int(np.flatnonzero(off > 1e-9)[0])
        raise ValueError(f"square {p} has corners off the integer lattice: {sq[p].tolist()}")
    # unit, axis-aligned, right-angled, closed: c1 - c0 and c3 - c0 unit axis steps, perpendicular
    e1, e3 = corners[:, 1] - corners[:, 0], corners[:, 3] - corners[:, 0]
    ok = (np.abs(e1).sum(1) == 1) & (np.abs(e3).sum(1) == 1) & ((e1 * e3).sum(1) == 0)
    ok &= (corners[:, 2] == corners[:, 1] + e3).all(axis=1)
    if not ok.all():
        p = int(np.flatnonzero(~ok)[0])
        raise ValueError(f"square {p} is not a unit lattice square with corners in order: {corners[p].tolist()}")

    pts, inverse = np.unique(corners.reshape(-1, 3), axis=0, return_inverse=True)
    cells = inverse.reshape(-1, 4)
    key = np.sort(cells, axis=1)
    _, inv, cnt = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    inv = inv.reshape(-1)
    if (cnt > 1).any():
        who = np.flatnonzero(inv == np.flatnonzero(cnt > 1)[0])
        raise ValueError(f"squares {who.tolist()} are the same square {corners[who[0]].tolist()}")

    if address is None:
        address = _plane_address(corners)
    address = np.asarray(address)
    if address.shape != (len(cells), 3) or address.dtype.kind not in "iu":
        raise ValueError(f"address must be ({len(cells)}, 3) int, got {address.shape} {address.dtype}")
    a_uni, a_cnt = np.unique(address, axis=0, return_counts=True)
    if (a_cnt > 1).any():
        dup = a_uni[np.flatnonzero(a_cnt > 1)[0]]
        who = np.flatnonzero((address == dup).all(axis=1))
        raise ValueError(f"cells {who.tolist()} share the address (face, row, col) = {tuple(int(v) for v in dup)}")

    weave = Weave(points=pts.astype(np.float64), cells=cells, address=address, grid_shape=None, name=name)
    nbr, nbr_edge = edge_neighbours(weave)  # raises if an edge has more than two cells
    # neighbours must run their shared edge in opposite directions (one outward side)
    p, k = np.nonzero(nbr >= 0)
    q, kq = nbr[p, k], nbr_edge[p, k]
    same_dir = cells[p, k] == cells[q, kq]
    if same_dir.any():
        i = int(np.flatnonzero(same_dir)[0])
        raise ValueError(
            f"cells {int(p[i])} and {int(q[i])} are oriented against each other across their shared edge "
            f"(their outward normals disagree); reverse the corner order of one of them"
        )
    return weave


def _squares_from_rows(rows: np.ndarray) -> np.ndarray:
    """(P, 5) rows (x, y, z, axis, sign) -> (P, 4, 3) ccw corners."""
    rows = np.asarray(rows)
    if (np.abs(rows - np.rint(rows)) > 1e-9).any():
        p = int(np.flatnonzero((np.abs(rows - np.rint(rows)) > 1e-9).any(axis=1))[0])
        raise ValueError(f"square {p}: rows (x, y, z, axis, sign) must be integers, got {rows[p].tolist()}")
    rows = np.rint(rows).astype(np.int64)
    axis, sign = rows[:, 3], rows[:, 4]
    bad = ~np.isin(axis, (0, 1, 2)) | ~np.isin(sign, (-1, 1))
    if bad.any():
        p = int(np.flatnonzero(bad)[0])
        raise ValueError(f"square {p}: axis must be 0, 1 or 2 and sign +1 or -1, got {rows[p].tolist()}")
    u = _E[(axis + 1) % 3]
    v = _E[(axis + 2) % 3]
    # u x v = +e_axis; swap for an outward normal along -e_axis
    neg = sign < 0
    u[neg], v[neg] = v[neg].copy(), u[neg].copy()
    o = rows[:, :3]
    return np.stack([o, o + u, o + u + v, o + v], axis=1)


def _plane_address(corners: np.ndarray) -> np.ndarray:
    """(P, 3) int64 default address: (plane, u, v) from the square's plane and lattice position."""
    e1, e3 = corners[:, 1] - corners[:, 0], corners[:, 3] - corners[:, 0]
    n = np.cross(e1, e3)
    axis = np.abs(n).argmax(axis=1)
    sign = n[np.arange(len(n)), axis]
    lo = corners.min(axis=1)
    level = lo[np.arange(len(n)), axis]
    _, plane = np.unique(np.stack([axis, sign, level], axis=1), axis=0, return_inverse=True)
    plane = plane.reshape(-1)
    uv = np.stack([lo[np.arange(len(n)), (axis + 1) % 3], lo[np.arange(len(n)), (axis + 2) % 3]], axis=1)
    base = np.full((plane.max() + 1, 2), np.iinfo(np.int64).max)
    np.minimum.at(base, plane, uv)
    uv = uv - base[plane]
    return np.column_stack([plane, uv]).astype(np.int64)


def vertex_weave(rays, n: int, name: str = "vertex") -> Weave:
    """Sectors of n × n cells around one lattice vertex at the origin.

    Sector k lies between lattice rays ``rays[k]`` and ``rays[k + 1]`` (cyclically); its cell (i, j)
    spans ``[i, i+1] rays[k] + [j, j+1] rays[k+1]``, so its outward normal is ``rays[k] × rays[k+1]``
    and neighbouring sectors share a ray. Address (k, i, j).

    Parameters
    ----------
    rays : (K, 3) int
        Unit lattice directions, consecutive ones perpendicular.
    n : int
    """
    n = _check_size("sector size n", n)
    rays = np.asarray(rays, dtype=np.int64)
    K = len(rays)
    corners, addr = [], []
    for k in range(K):  # K sectors (3 or 6), not a loop over cells
        c, rc = _grid_face(np.zeros(3, dtype=np.int64), rays[k], rays[(k + 1) % K], n, n)
        corners.append(c)
        addr.append(np.column_stack([np.full(len(rc), k), rc]))
    return lattice_weave(np.concatenate(corners), np.concatenate(addr), name=name)


def cone(n: int = 7) -> Weave:
    """Three n × n sectors around a valence-3 vertex: the corner of the cube [-n, 0]^3.

    Sector k has outward normal ``+e_{(k+2) % 3}`` (z, x, y) and the apex points along (1, 1, 1);
    the cyclic permutation x -> y -> z maps sector k onto sector k + 1 cell by cell. There are 3n
    open ribbons of 2n cells each, every one crossing one fold.
    """
    return vertex_weave(-_E, n, name="cone")


def saddle(n: int = 7) -> Weave:
    """Six n × n sectors around a valence-6 vertex: the zig-zag of quadrants between the rays
    +x, +y, +z, -x, -y, -z. There are 6n open ribbons of 2n cells."""
    return vertex_weave(np.concatenate([_E, -_E]), n, name="saddle")


def column(a: int = 3, b: int | None = None, h: int = 5, cover: bool = True) -> Weave:
    """The surface of the box [0, a] × [0, b] × [0, h] (cell units): a square basket with its cover.

    Faces (address face id): 0 base (z = 0), 1 side y = 0, 2 side x = a, 3 side y = b, 4 side x = 0,
    5 cover (z = h, only with ``cover=True``). On the sides, rows run around the box (ccw seen from +z)
    and cols run up. Normals point out of the box. With the cover the weave is closed: every edge has
    two cells and every ribbon is closed.
    """
    a = _check_size("column base a", a)
    b = a if b is None else _check_size("column base b", b)
    h = _check_size("column height h", h)
    X, Y, Z = _E
    faces = [
        ((0, b, 0), X, -Y, a, b),  # base, normal x × -y = -z
        ((0, 0, 0), X, Z, a, h),  # y = 0, normal -y
        ((a, 0, 0), Y, Z, b, h),  # x = a, normal +x
        ((a, b, 0), -X, Z, a, h),  # y = b, normal +y
        ((0, b, 0), -Y, Z, b, h),  # x = 0, normal -x
    ]
    if cover:
        faces.append(((0, 0, h), X, Y, a, b))  # cover, normal +z
    corners, addr = [], []
    for f, (o, u, v, nu, nv) in enumerate(faces):  # 5 or 6 faces
        c, rc = _grid_face(o, u, v, nu, nv)
        corners.append(c)
        addr.append(np.column_stack([np.full(len(rc), f), rc]))
    return lattice_weave(np.concatenate(corners), np.concatenate(addr), name="column" if cover else "basket")


def polycube_surface(voxels, name: str = "polycube") -> Weave:
    """The boundary of a union of unit cubes, normals pointing out of the solid.

    Parameters
    ----------
    voxels : (K, 3) int
        Lowest corner of every unit cube.

    Raises
    ------
    ValueError
        If a voxel repeats, or the boundary is not a surface (two cubes touching only along an edge).
    """
    vox = np.asarray(voxels)
    if vox.ndim != 2 or vox.shape[1] != 3 or len(vox) == 0 or vox.dtype.kind not in "iu":
        raise ValueError(f"voxels must be a non-empty (K, 3) int array, got {vox.shape} {vox.dtype}")
    vox = vox.astype(np.int64)
    uni, cnt = np.unique(vox, axis=0, return_counts=True)
    if (cnt > 1).any():
        raise ValueError(f"voxel {uni[np.flatnonzero(cnt > 1)[0]].tolist()} is listed twice")
    rows = []
    for axis in range(3):  # six face directions
        for sign in (-1, 1):
            nb = vox + sign * _E[axis]
            # a face is on the boundary when the neighbouring cube across it is absent
            present = _member(nb, vox)
            o = vox[~present] + (sign > 0) * _E[axis]
            rows.append(np.column_stack([o, np.full(len(o), axis), np.full(len(o), sign)]))
    return lattice_weave(np.concatenate(rows), name=name)


def _member(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(len(a),) bool: rows of a that are rows of b."""
    both = np.concatenate([b, a])
    _, inv = np.unique(both, axis=0, return_inverse=True)
    inv = inv.reshape(-1)
    return np.isin(inv[len(b) :], inv[: len(b)])
