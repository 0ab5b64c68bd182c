"""Inverse-design targets with a known answer, for the tests and the benchmarks that must find it again."""

from __future__ import annotations

import numpy as np

import solver
from solver.geometry.registration import rotation_matrix
from solver.geometry.smooth import filled_surface

NOISE = 0.05  # mm: Gaussian noise on every vertex of a target


def known_target(pattern, weave=None, rng=None, noise: float = NOISE) -> tuple[np.ndarray, np.ndarray]:
    """(vertices (m, 3) float mm, faces (f, 3) int): the rest shape of ``pattern`` (``solver.solve``, preset
    ``final``) with its snag holes filled (:func:`solver.geometry.smooth.filled_surface`, the surface the
    fitness smooths to), moved by a random rigid motion (rotation vector ~ N(0, 1) per axis, translation
    ~ N(0, 20 mm) per axis) and given N(0, ``noise``) mm on every vertex.

    pattern: (M, N) bool for a sheet (``weave`` None) or (P,) bool for ``weave``; rng: numpy Generator
    (default ``np.random.default_rng(0)``), drawn in that order: rotation, translation, noise.
    """
    surf = filled_surface(solver.solve(np.asarray(pattern, bool), weave=weave, preset="final"))
    rng = np.random.default_rng(0) if rng is None else rng
    R = rotation_matrix(rng.normal(size=3))
    V = surf.nodes @ R.T + rng.normal(scale=20.0, size=3) + rng.normal(scale=noise, size=surf.nodes.shape)
    return V, np.asarray(surf.triangles)
