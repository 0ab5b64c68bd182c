"""Where the cells of a weave go on paper (mm), the ribbon labels around the faces of a 3D weave and the
outline of the snag blocks. The app's pattern board lays the cells out the same way."""

from __future__ import annotations

import numpy as np


def cell_layout(weave, a: float):
    """Where every cell goes on paper: (P, 2) lower-left corner in mm and the (width, height) drawn.

    Sheets: cell (i, j) at (i a, j a). Other weaves: each face's (row, col) grid, faces side by side.
    """
    addr = weave.address
    face, row, col = addr[:, 0], addr[:, 1], addr[:, 2]
    n_faces = int(face.max()) + 1
    rows_per_face = np.zeros(n_faces, dtype=np.int64)
    np.maximum.at(rows_per_face, face, row + 1)
    gap = 0 if n_faces == 1 else 1
    start = np.concatenate([[0], np.cumsum(rows_per_face + gap)[:-1]])
    ll = np.stack([(start[face] + row) * a, col * a], axis=1).astype(np.float64)
    width = float((rows_per_face.sum() + gap * (n_faces - 1)) * a)
    height = float((col.max() + 1) * a)
    return ll, (width, height)


def face_ribbon_labels(weave, labels) -> list[tuple[int, str, int, str]]:
    """Where to write ribbon labels around the faces of a non-sheet weave.

    A ribbon runs along a face's columns where two cells (f, r, c) and (f, r, c + 1) share it, and
    along its rows where (f, r, c) and (f, r + 1, c) do. On paper (rows to the right, columns up) the
    first are vertical lines, labelled below the face at row r; the second horizontal ones, labelled
    left of the face at column c. A ribbon crossing a fold is labelled on every face it crosses, which
    tells which rows of two faces join.

    Parameters
    ----------
    weave : solver.Weave
    labels : (R,) str
        Ribbon labels in :func:`solver.model.ribbons.ribbons` order.

    Returns
    -------
    list of (face, "col" or "row", row or col index, label)
        "col": vertical ribbon of row ``index``; "row": horizontal ribbon of column ``index``. Sorted,
        one entry per (face, direction, index).
    """
    from solver.model.ribbons import ribbons

    rb = ribbons(weave)
    addr = weave.address
    lo = addr.min(axis=0)
    dims = addr.max(axis=0) - lo + 2  # one spare row and column so +1 never wraps
    cell_at = np.full(tuple(dims), -1, dtype=np.int64)
    f, r, c = (addr - lo).T
    cell_at[f, r, c] = np.arange(weave.n_cells)
    out = set()
    for direction, nb in (("col", cell_at[f, r, c + 1]), ("row", cell_at[f, r + 1, c])):
        p = np.flatnonzero(nb >= 0)
        q = nb[p]
        mine, theirs = rb.cell_ribbon[p], rb.cell_ribbon[q]
        # the ribbon both cells carry is the one running between them
        shared = np.where((mine[:, :1] == theirs).any(axis=1), mine[:, 0], mine[:, 1])
        pos = (r if direction == "col" else c)[p]
        for ff, ii, rr in zip(f[p].tolist(), pos.tolist(), shared.tolist()):
            out.add((ff + int(lo[0]), direction, ii + int(lo[1 if direction == "col" else 2]), str(labels[rr])))
    return sorted(out)


def boundary_segments(weave, theta, ll, a):
    """(B, 2, 2) mm: outline segments of the snag blocks, from neighbours in (face, row, col)."""
    addr = weave.address
    key = {tuple(v): p for p, v in enumerate(addr.tolist())}
    segs = []
    # per-cell lookups only (no geometry); the drawing is small next to the solve
    for p in np.flatnonzero(theta):
        f, r, c = addr[p]
        x0, y0 = ll[p]
        for dr, dc, seg in (
            (-1, 0, ((x0, y0), (x0, y0 + a))),
            (1, 0, ((x0 + a, y0), (x0 + a, y0 + a))),
            (0, -1, ((x0, y0), (x0 + a, y0))),
            (0, 1, ((x0, y0 + a), (x0 + a, y0 + a))),
        ):
            q = key.get((f, r + dr, c + dc))
            if q is None or not theta[q]:
                segs.append(seg)
    return np.array(segs, dtype=np.float64).reshape(-1, 2, 2)
