"""Snag Studio's core: weaves, snag trivial shapes, the bar & hinge model, self-morphing, deviation from a
target and inverse design.

>>> import solver
>>> shape = solver.solve([[0, 0, 0], [0, 1, 0], [0, 0, 0]])
>>> shape.grid.shape
(4, 4, 3)

Layers, bottom first; a module imports only its own layer and those below (``tests/test_layers.py`` checks
this, with imports inside functions counted):

1. :mod:`solver.backend` which compiled extension runs (``solver/_ckernels.c``, ``solver/_cgeometry.c``, or
   their numpy fallbacks).
2. :mod:`solver.model` what a woven sheet with snags is: material, weave, 3D weaves, ribbons, snags and
   their trivial shape, the bar & hinge mesh and its elements.
3. :mod:`solver.numerics` kernels of the energy, residual and tangent, their assembly, the block pattern
   and the sparse factorization.
4. :mod:`solver.morph` the self-morphing solve (options, system, Newton, path following, stability,
   :func:`solve`), and beside it, independent of it, :mod:`solver.geometry` (triangles, the box tree, point
   grids, :class:`~solver.geometry.target.Target` and its trackers, registration, smoothing and filling,
   analytic target surfaces).
5. :mod:`solver.measure` deviation of a rest shape from a target (paper eq. (4)) and curvature.
6. :mod:`solver.design` inverse design: fitness, searches, the paper's GA, executors.

This module is the public API, above all layers.
"""

from .model.material import MYLAR, Material
from .model.weave import Weave, sheet
from .model.snags import KIND_NAMES, SUBSTRATE, TOP, WALL, NoTrivialShape, TrivialShape, snag_blocks, trivial_shape
from .model.mesh import TYPE_I, TYPE_II, BarHingeMesh, bar_hinge_mesh
from .morph import PRESETS, Alternative, RestShape, SelfMorphing, SolveCancelled, SolverError, SolverOptions, alternatives, refine, solve

__version__ = "0.1.0"

__all__ = [
    "MYLAR",
    "Material",
    "Weave",
    "sheet",
    "KIND_NAMES",
    "SUBSTRATE",
    "TOP",
    "WALL",
    "NoTrivialShape",
    "TrivialShape",
    "snag_blocks",
    "trivial_shape",
    "TYPE_I",
    "TYPE_II",
    "BarHingeMesh",
    "bar_hinge_mesh",
    "PRESETS",
    "RestShape",
    "SelfMorphing",
    "SolveCancelled",
    "SolverError",
    "SolverOptions",
    "refine",
    "solve",
    "Alternative",
    "alternatives",
]
