"""diagnostics.py
--------------
What a solve reports about its shape besides the shape: bar strains (:func:`bar_strains`, the small-strain
limit :data:`LARGE_STRAIN`), triangle areas against the trivial shape's and the crushed square cells
(:func:`crushed_square`) that explain a failed solve of ribbons too thick for their pitch.
"""

from __future__ import annotations


import numpy as np

from ..model.elements import bar_lengths
from ..model.material import Material
from ..model.mesh import BarHingeMesh
from ..model.snags import KIND_NAMES, TrivialShape
from ..model.weave import Weave
from .options import SolverError


#: A triangle whose area falls below this fraction of its trivial-shape area counts as crushed.
CRUSHED_AREA = 1e-3

#: Bar strains above this leave the small strains the bar & hinge model is calibrated for (the paper's
#: Mylar weaves: 1.6-4 %; ribbons of thickness t ≳ 0.05 a: 6-37 %): ``stats["max_bar_strain"]``.
LARGE_STRAIN = 0.10


def bar_strains(mesh: BarHingeMesh, x: np.ndarray) -> np.ndarray:
    """(n_bars,) float: engineering strain L / L0 − 1 of every bar at positions ``x`` (n_nodes, 3)."""
    return bar_lengths(x, mesh.bars) / mesh.L0 - 1.0


def max_bar_strain(mesh: BarHingeMesh, x: np.ndarray) -> float:
    """Largest |bar strain| at ``x`` (``stats["max_bar_strain"]``)."""
    return float(np.abs(bar_strains(mesh, x)).max()) if len(mesh.bars) else 0.0


def triangle_area_ratios(mesh: BarHingeMesh, x: np.ndarray) -> np.ndarray:
    """(T,) float: area of every mesh triangle at ``x`` (n_nodes, 3) over its trivial-shape area."""

    def area(X):
        t = mesh.triangles
        return 0.5 * np.linalg.norm(np.cross(X[t[:, 1]] - X[t[:, 0]], X[t[:, 2]] - X[t[:, 0]]), axis=1)

    return area(x) / area(mesh.X0)


def crushed_square(mesh: BarHingeMesh, trivial: TrivialShape, weave: Weave, x: np.ndarray) -> dict | None:
    """The most crushed square of the shape ``x`` (n_nodes, 3), or None when no triangle is crushed.

    Returns a dict: ``triangle``, ``square`` (index into ``trivial.quads``), ``kind`` ("substrate", "top",
    "wall"), ``cell`` (the weave cell; for a wall the snag cell it stands on), ``label`` (the cell as a
    user addresses it), ``block`` (-1 for substrate) and ``area_ratio``.
    """
    if not np.all(np.isfinite(x)):
        return None
    ratio = triangle_area_ratios(mesh, x)
    tri = int(np.argmin(ratio))
    if not ratio[tri] < CRUSHED_AREA:
        return None
    q = tri // 4  # square q gives triangles 4q .. 4q + 3 (mesh.bar_hinge_mesh)
    cell = int(trivial.quad_cell[q])
    if weave.grid_shape is not None:
        r, c = divmod(cell, weave.grid_shape[1])
        label = f"cell {cell} (row {r}, column {c})"
    else:
        label = f"cell {cell}"
    return {
        "triangle": tri,
        "square": q,
        "kind": KIND_NAMES[int(trivial.quad_kind[q])],
        "cell": cell,
        "label": label,
        "block": int(trivial.quad_block[q]),
        "area_ratio": float(ratio[tri]),
    }


def crush_message(exc: SolverError, mesh: BarHingeMesh, trivial: TrivialShape, weave: Weave, material: Material) -> SolverError:
    """``exc`` with the diagnosis added when the failed Newton iterate crushed a square (thick ribbons)."""
    d = exc.diagnostics
    crushed = crushed_square(mesh, trivial, weave, d["last_iterate"]) if "last_iterate" in d else None
    if crushed is None:
        return exc
    strain = max_bar_strain(mesh, d["last_equilibrium"]) if "last_equilibrium" in d else np.nan
    where = (
        f"a {crushed['kind']} square of snag block {crushed['block']} on {crushed['label']}"
        if crushed["block"] >= 0
        else f"the substrate square of {crushed['label']}"
    )
    msg = (
        f"{exc} -- the weave crushes: the last Newton iterate squeezes a triangle of {where} to "
        f"{crushed['area_ratio']:.1e} of its area, and at the last equilibrium bars were already stretched "
        f"or compressed by up to {100 * strain:.0f} % (about 2-4 % in the paper's Mylar weaves). The ribbons "
        f"are too thick for their pitch (t / a = {material.t / material.a:.3g}): their bending stiffness "
        f"outweighs their stretching, and the bar & hinge model, made for thin ribbons at small strains, "
        f"finds no equilibrium past this point. Thinner ribbons or a larger pitch (w + d) bring the weave "
        f"back into its range (docs/solver.md, 'Ribbons too thick for their pitch')."
    )
    return type(exc)(msg, {**d, "crushed": crushed, "max_bar_strain": float(strain)})
