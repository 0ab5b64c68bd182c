"""smooth.py
-------------
The smoothed simulated surface (paper, Fig. S1): a rest shape with its snag tops and walls removed, so
that the snags themselves do not count as deviation from a target. Only the substrate is kept.

For display the snag holes can be filled: lattice points inside snag blocks (which have no substrate
node) get harmonic positions, the average of their lattice neighbours, with the substrate nodes on the
block boundary held fixed; every marked cell then becomes a square of 4 triangles around its centre.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components
from scipy.sparse.linalg import spsolve

__all__ = ["SmoothedSurface", "smoothed_surface", "filled_surface", "harmonic_fill"]

_SUBSTRATE = 0


@dataclass(frozen=True)
class SmoothedSurface:
    """A triangle surface made from part of a rest shape.

    Attributes
    ----------
    nodes : (Q, 3) float
        mm.
    triangles : (T, 3) int
        Into ``nodes``.
    node_index : (Q,) int
        Rest-shape node of each node, -1 for nodes made by hole filling (filled lattice points and
        cell centres).
    filled : (T,) bool
        True for triangles that fill a snag hole (display only).
    """

    nodes: np.ndarray
    triangles: np.ndarray
    node_index: np.ndarray
    filled: np.ndarray

    def to_trimesh(self):
        """As a :class:`trimesh.Trimesh` (imported lazily)."""
        import trimesh

        return trimesh.Trimesh(self.nodes, self.triangles, process=False)


def _substrate_part(shape) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    nodes = np.asarray(shape.nodes, dtype=np.float64)
    tri = np.asarray(shape.triangles, dtype=np.int64)
    kind = np.asarray(shape.triangle_kind)
    if nodes.ndim != 2 or nodes.shape[1] != 3:
        raise ValueError(f"shape.nodes must be (n, 3), got {nodes.shape}")
    if tri.ndim != 2 or tri.shape[1] != 3 or kind.shape != (len(tri),):
        raise ValueError(f"shape.triangles (T, 3) and shape.triangle_kind (T,) do not match: {tri.shape}, {kind.shape}")
    keep = kind == _SUBSTRATE
    if not keep.any():
        raise ValueError("the rest shape has no substrate triangles: every cell is snagged, nothing to compare")
    sub = tri[keep]
    used = np.unique(sub)
    new_id = np.full(len(nodes), -1, dtype=np.int64)
    new_id[used] = np.arange(len(used))
    return nodes[used], new_id[sub], used


def smoothed_surface(shape) -> SmoothedSurface:
    """The rest shape with snag tops and walls removed (substrate triangles and their nodes only).

    Parameters
    ----------
    shape : RestShape
        Needs ``nodes`` (n, 3) float, ``triangles`` (T, 3) int and ``triangle_kind`` (T,) int
        (0 substrate, 1 top, 2 wall).

    Returns
    -------
    SmoothedSurface
        Nodes in increasing rest-shape node order; no filled triangles.
    """
    nodes, tri, used = _substrate_part(shape)
    return SmoothedSurface(nodes=nodes, triangles=tri, node_index=used, filled=np.zeros(len(tri), dtype=bool))


def _lattice_laplacian(weave) -> sp.csr_matrix:
    edges, _ = weave.edges
    V = len(weave.points)
    ones = np.ones(len(edges))
    A = sp.coo_matrix((np.r_[ones, ones], (np.r_[edges[:, 0], edges[:, 1]], np.r_[edges[:, 1], edges[:, 0]])), shape=(V, V)).tocsr()
    return A


def harmonic_fill(weave, point_positions) -> np.ndarray:
    """Fill NaN lattice points with harmonic positions (each the mean of its lattice neighbours).

    Parameters
    ----------
    weave : Weave
    point_positions : (V, 3) float
        Known positions, NaN rows unknown.

    Returns
    -------
    (V, 3) float
        Known rows unchanged, unknown rows solved from the sparse graph Laplacian (one solve).
    """
    X = np.array(point_positions, dtype=np.float64)
    V = len(weave.points)
    if X.shape != (V, 3):
        raise ValueError(f"point_positions must be ({V}, 3) for this weave, got {X.shape}")
    unknown = np.isnan(X).any(axis=1)
    if not unknown.any():
        return X
    A = _lattice_laplacian(weave)
    # every group of unknown points must touch a known one, or there is nothing to interpolate from
    Auu = A[unknown][:, unknown]
    n_comp, lab = connected_components(Auu, directed=False)
    touches = np.zeros(n_comp, dtype=bool)
    rows = np.flatnonzero(np.asarray(A[unknown][:, ~unknown].sum(axis=1)).ravel() > 0)
    touches[lab[rows]] = True
    if not touches.all():
        p = int(np.flatnonzero(unknown)[np.flatnonzero(~touches[lab])[0]])
        raise ValueError(f"lattice point {p} lies in a region with no substrate node around it; cannot fill")
    deg = np.asarray(A.sum(axis=1)).ravel()
    L = sp.diags(deg[unknown]) - Auu
    rhs = A[unknown][:, ~unknown] @ X[~unknown]
    X[unknown] = np.asarray(spsolve(L.tocsc(), rhs)).reshape(-1, 3)
    return X


def filled_surface(shape) -> SmoothedSurface:
    """For display: the smoothed surface with its snag holes filled.

    Parameters
    ----------
    shape : RestShape
        Also needs ``weave``, ``theta`` (P,) bool and ``point_positions`` (V, 3) float (NaN where a lattice
        point has no substrate node).

    Returns
    -------
    SmoothedSurface
        The substrate part first (as :func:`smoothed_surface`), then the filled lattice points and one
        centre node per marked cell; ``filled`` marks the 4 triangles of every marked cell.
    """
    base = smoothed_surface(shape)
    weave = shape.weave
    theta = np.asarray(shape.theta, dtype=bool)
    if theta.shape != (weave.n_cells,):
        raise ValueError(f"shape.theta must be ({weave.n_cells},) bool, got {theta.shape}")
    marked = np.flatnonzero(theta)
    if len(marked) == 0:
        return base
    pp = np.asarray(shape.point_positions, dtype=np.float64)
    X = harmonic_fill(weave, pp)
    # lattice point -> node of the output: substrate nodes where they exist, new nodes for filled points
    pn = np.asarray(shape.trivial.point_node, dtype=np.int64)
    out_of_rest = np.full(len(shape.nodes), -1, dtype=np.int64)
    out_of_rest[base.node_index] = np.arange(len(base.node_index))
    point_out = np.where(pn >= 0, out_of_rest[np.maximum(pn, 0)], -1)
    corners = weave.cells[marked]  # (K, 4) lattice points of the holes
    need = np.unique(corners[point_out[corners] < 0])
    point_out[need] = len(base.nodes) + np.arange(len(need))
    n0 = len(base.nodes) + len(need)
    centres = X[corners].mean(axis=1)
    c_id = n0 + np.arange(len(marked))
    q = point_out[corners]
    tri = np.stack([q, np.roll(q, -1, axis=1), np.repeat(c_id[:, None], 4, axis=1)], axis=2).reshape(-1, 3)
    nodes = np.concatenate([base.nodes, X[need], centres])
    return SmoothedSurface(
        nodes=nodes,
        triangles=np.concatenate([base.triangles, tri]),
        node_index=np.concatenate([base.node_index, pn[need], np.full(len(marked), -1, dtype=np.int64)]),
        filled=np.concatenate([base.filled, np.ones(len(tri), dtype=bool)]),
    )
