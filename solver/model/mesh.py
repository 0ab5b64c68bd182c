"""mesh.py
-----------
The N5B8 bar & hinge mesh of a trivial shape (paper section 3, docs/model.md "Bar & hinge mesh").

Each square gets 4 corner nodes + 1 centre node and 4 triangles (c_k, c_k+1, centre). Bars sit on every
triangle edge (4 cell edges, shared with neighbours, and 4 half-diagonals per square). A hinge sits on
every edge shared by two triangles: on cell edges type I (ribbon bending), on half-diagonals type II
(ribbon twisting).

Stiffness, eq. (1) and (2) of the paper:

    K_B = C_B E t_eff³ / (12 (1 − ν²)) · (L_B / t_eff)^(1/3)
          type I:  t_eff = t,          L_B = a
          type II: t_eff = 2^(1/3) t,  L_B = a / √2
    K_A = Σ_triangles C_A E (2t) S / (C L_A (1 − ν)) · (h / L_A)^(1/3),   h = 2 S / L_A
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .elements import bar_lengths, dihedral_angle
from .material import Material
from .snags import WALL, TrivialShape

TYPE_I, TYPE_II = 1, 2


@dataclass(frozen=True)
class BarHingeMesh:
    """Bar & hinge model of a trivial shape.

    Attributes
    ----------
    X0 : (n, 3) float
        Trivial-shape node positions, mm: corner nodes (TrivialShape order), then one centre per square.
    node_kind : (n,) int8
        0 substrate, 1 top, 2 wall (centres of wall squares).
    n_corner : int
        Number of corner nodes; nodes ``>= n_corner`` are square centres.
    triangles : (T, 3) int
        Square q gives triangles 4q .. 4q+3, each (c_k, c_k+1, centre_q).
    triangle_kind : (T,) int8
    bars : (n_bars, 2) int
    L0 : (n_bars,) float
        Stress-free bar lengths (the trivial shape's).
    K_A : (n_bars,) float
        Bar stiffness, N/mm.
    hinges : (n_hinges, 4) int
        Nodes (i, j, k, l) of every hinge, axis j–k.
    hinge_type : (n_hinges,) int8
        TYPE_I (cell edge) or TYPE_II (half-diagonal).
    K_B : (n_hinges,) float
        Hinge stiffness, N·mm/rad.
    theta0 : (n_hinges,) float
        Trivial-shape dihedral angles (π flat; π/2 or 3π/2 at walls and folds).
    """

    X0: np.ndarray
    node_kind: np.ndarray
    n_corner: int
    triangles: np.ndarray
    triangle_kind: np.ndarray
    bars: np.ndarray
    L0: np.ndarray
    K_A: np.ndarray
    hinges: np.ndarray
    hinge_type: np.ndarray
    K_B: np.ndarray
    theta0: np.ndarray

    @property
    def n_nodes(self) -> int:
        return len(self.X0)


def hinge_stiffness(material: Material, L_B: np.ndarray, hinge_type: np.ndarray) -> np.ndarray:
    """Eq. (1): K_B of hinges of length ``L_B (n,) float`` and type ``(n,) int``."""
    m = material
    t_eff = np.where(hinge_type == TYPE_I, m.t, 2.0 ** (1.0 / 3.0) * m.t)
    D_eff = m.E * t_eff**3 / (12.0 * (1.0 - m.nu**2))
    return m.C_B * D_eff * (L_B / t_eff) ** (1.0 / 3.0)


def bar_stiffness_per_triangle(material: Material, tri_xyz: np.ndarray) -> np.ndarray:
    """Eq. (2) for the 3 edges of each triangle.

    Parameters
    ----------
    tri_xyz : (T, 3, 3) float
        Vertex positions of each triangle.

    Returns
    -------
    K : (T, 3) float
        Stiffness contributed to edge (v0 v1), (v1 v2), (v2 v0).
    """
    m = material
    edges = np.roll(tri_xyz, -1, axis=1) - tri_xyz
    L_A = np.linalg.norm(edges, axis=2)
    S = 0.5 * np.linalg.norm(np.cross(edges[:, 0], -edges[:, 2]), axis=1)
    C = L_A.sum(axis=1)
    h = 2.0 * S[:, None] / L_A
    Y_eff = m.E * 2.0 * m.t
    return m.C_A * Y_eff * S[:, None] / (C[:, None] * L_A * (1.0 - m.nu)) * (h / L_A) ** (1.0 / 3.0)


def bar_hinge_mesh(trivial: TrivialShape, material: Material) -> BarHingeMesh:
    """Build the N5B8 bar & hinge mesh of ``trivial`` with ``material``'s stiffness."""
    quads = trivial.quads
    Q = len(quads)
    n_corner = len(trivial.nodes)
    centres = trivial.nodes[quads].mean(axis=1)
    X0 = np.concatenate([trivial.nodes, centres])
    centre_kind = np.where(trivial.quad_kind == WALL, WALL, trivial.quad_kind)
    node_kind = np.concatenate([trivial.node_kind, centre_kind]).astype(np.int8)

    z = n_corner + np.arange(Q)
    triangles = np.stack([quads, np.roll(quads, -1, axis=1), np.repeat(z[:, None], 4, axis=1)], axis=2).reshape(-1, 3)
    triangle_kind = np.repeat(trivial.quad_kind, 4).astype(np.int8)

    # directed triangle edges (v0 v1), (v1 v2), (v2 v0); the third vertex is opposite
    de = np.stack([triangles, np.roll(triangles, -1, axis=1)], axis=2).reshape(-1, 2)
    opposite = np.roll(triangles, -2, axis=1).reshape(-1)
    und = np.sort(de, axis=1)
    # unique rows through one integer key (same order as np.unique(axis=0), 30 x faster)
    n_nodes = len(X0)
    key, inv = np.unique(und[:, 0] * n_nodes + und[:, 1], return_inverse=True)
    bars = np.stack(np.divmod(key, n_nodes), axis=1)
    inv = inv.reshape(-1)
    K_tri = bar_stiffness_per_triangle(material, X0[triangles]).reshape(-1)
    K_A = np.bincount(inv, weights=K_tri, minlength=len(bars))
    L0 = bar_lengths(X0, bars)

    count = np.bincount(inv, minlength=len(bars))
    if count.max() > 2:
        raise ValueError("trivial shape is not a manifold surface: an edge is shared by more than two triangles")
    order = np.argsort(inv, kind="stable")
    inv_s = inv[order]
    first = np.flatnonzero(np.r_[True, inv_s[1:] != inv_s[:-1]])
    pair = first[count[inv_s[first]] == 2]
    tA, tB = order[pair], order[pair + 1]
    j, k = de[tA, 0], de[tA, 1]
    hinges = np.stack([opposite[tA], j, k, opposite[tB]], axis=1)
    is_cell_edge = (j < n_corner) & (k < n_corner)
    hinge_type = np.where(is_cell_edge, TYPE_I, TYPE_II).astype(np.int8)
    L_B = np.linalg.norm(X0[k] - X0[j], axis=1)
    K_B = hinge_stiffness(material, L_B, hinge_type)
    theta0 = dihedral_angle(X0, hinges)
    # flat hinges are exactly flat in the trivial shape; keep π exactly so that they start stress-free
    theta0 = np.where(np.abs(theta0 - np.pi) < 1e-9, np.pi, theta0)
    return BarHingeMesh(
        X0=X0,
        node_kind=node_kind,
        n_corner=n_corner,
        triangles=triangles,
        triangle_kind=triangle_kind,
        bars=bars,
        L0=L0,
        K_A=K_A,
        hinges=hinges,
        hinge_type=hinge_type,
        K_B=K_B,
        theta0=theta0,
    )
