"""Snag Studio's core: weaves, snag trivial shapes, the bar & hinge model and self-morphing.

>>> import solver
>>> shape = solver.solve([[0, 0, 0], [0, 1, 0], [0, 0, 0]])
>>> shape.grid.shape
(4, 4, 3)
"""

from .model.material import MYLAR, Material
from .model.weave import Weave, sheet
from .model.snags import KIND_NAMES, SUBSTRATE, TOP, WALL, NoTrivialShape, TrivialShape, snag_blocks, trivial_shape
from .model.mesh import TYPE_I, TYPE_II, BarHingeMesh, bar_hinge_mesh
from .morph import (PRESETS, Alternative, RestShape, SelfMorphing, SolveCancelled, SolverError, SolverOptions,
                    alternatives, refine, solve)

__version__ = "0.1.0"

__all__ = [
    "MYLAR", "Material", "Weave", "sheet", "KIND_NAMES", "SUBSTRATE", "TOP", "WALL", "NoTrivialShape", "TrivialShape",
    "snag_blocks", "trivial_shape", "TYPE_I", "TYPE_II", "BarHingeMesh", "bar_hinge_mesh", "PRESETS",
    "RestShape", "SelfMorphing", "SolveCancelled", "SolverError", "SolverOptions", "refine", "solve", "Alternative",
    "alternatives",
]
