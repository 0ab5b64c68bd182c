"""deviation.py
------------
Distance from a simulated surface to a target surface (paper eq. (4), ``docs/model.md`` "Measures").

For each node q of the smoothed simulated surface, ``d_q`` is the exact Euclidean distance from the node to the
target triangle mesh (not to points sampled on it) after a rigid registration
(:func:`solver.geometry.registration.register`). The paper calls ``d_q`` a "Hausdorff distance at each node";
strictly it is the one-sided point-to-surface distance, so the code calls it that, and the Hausdorff distance
proper is ``max_q d_q``.

* :func:`deviation` registers and measures; :func:`shape_deviation` does it for a rest shape's smoothed surface
  (:func:`solver.geometry.smooth.smoothed_surface`).
* :func:`mean_squared_deviation` is the paper's deviation term, :func:`normalized_deviation` δ/L̄ for colormaps.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..geometry.registration import register as _register
from ..geometry.smooth import smoothed_surface
from ..geometry.target import Target
from ..geometry.triangles import as_points
from ..model.ribbons import mean_ribbon_length as ribbon_length


def point_to_surface_distance(points, target: Target) -> np.ndarray:
    """(n,) float: exact distance from each point to ``target`` (no registration), mm."""
    return target.distance(points)


def mean_squared_deviation(distance) -> float:
    """The paper's "Deviation" term, (1/Q) sum_q d_q^2, mm^2."""
    d = np.asarray(distance, dtype=np.float64)
    return float(np.mean(d * d))


def normalized_deviation(distance, mean_ribbon_length: float) -> np.ndarray:
    """δ/L̄ for colormaps.

    Parameters
    ----------
    distance : (Q,) float
        Per-node deviation δ, mm.
    mean_ribbon_length : float
        L̄, the mean length of all ribbons, mm (``solver.model.ribbons.mean_ribbon_length``).

    Returns
    -------
    (Q,) float
    """
    L = float(mean_ribbon_length)
    if not math.isfinite(L) or L <= 0:
        raise ValueError(f"mean ribbon length must be a positive number of mm, got {mean_ribbon_length!r}")
    return np.asarray(distance, dtype=np.float64) / L


@dataclass(frozen=True)
class Deviation:
    """Per-node deviation of a simulated surface from a target after rigid registration.

    Attributes
    ----------
    distance : (Q,) float
        d_q, mm: exact distance from each registered node to the target surface.
    closest : (Q, 3) float
        Closest target point of each node (target frame), mm.
    face : (Q,) int
        Target face of each closest point.
    points : (Q, 3) float
        The nodes after registration (target frame), mm.
    rotation : (3, 3) float
    translation : (3,) float
        ``points = nodes @ rotation.T + translation``.
    mean_squared : float
        (1/Q) sum d_q^2, mm^2 (the fitness's Deviation term).
    hausdorff : float
        max_q d_q, mm (the one-sided Hausdorff distance, simulated → target).
    rms : float
        sqrt(mean_squared), mm.
    mean_ribbon_length : float or None
        L̄ if given, mm.
    registration : object or None
        The :class:`solver.geometry.registration.Registration`, when one was run.
    """

    distance: np.ndarray
    closest: np.ndarray
    face: np.ndarray
    points: np.ndarray
    rotation: np.ndarray
    translation: np.ndarray
    mean_squared: float
    hausdorff: float
    rms: float
    mean_ribbon_length: float | None = None
    registration: object = None

    @property
    def normalized(self) -> np.ndarray:
        """(Q,) float: δ/L̄ (needs ``mean_ribbon_length``)."""
        if self.mean_ribbon_length is None:
            raise ValueError("no mean ribbon length given: pass mean_ribbon_length to get δ/L̄")
        return normalized_deviation(self.distance, self.mean_ribbon_length)


def deviation(points, target: Target, *, register: bool = True, mean_ribbon_length: float | None = None, **register_options) -> Deviation:
    """Register ``points`` rigidly to ``target`` and measure the per-node distance.

    Parameters
    ----------
    points : (Q, 3) float
        Nodes of the smoothed simulated surface, mm.
    target : Target
    register : bool
        False measures the nodes where they are.
    mean_ribbon_length : float, optional
        L̄, kept for :attr:`Deviation.normalized`.
    **register_options
        Passed to :func:`solver.geometry.registration.register` (``initial``, ``global_search``, ...).

    Returns
    -------
    Deviation
    """
    points = as_points(points, "simulated nodes")
    if mean_ribbon_length is not None:
        normalized_deviation(0.0, mean_ribbon_length)  # validate early, before any work
    if register:
        reg = _register(points, target, **register_options)
        R, t, y = reg.rotation, reg.translation, reg.points
        d, c, f = reg.distance, reg.closest, reg.face
    else:
        if register_options:
            raise ValueError(f"registration options given with register=False: {sorted(register_options)}")
        reg, R, t, y = None, np.eye(3), np.zeros(3), points
        d, c, f = target.closest(points)
    ms = mean_squared_deviation(d)
    return Deviation(
        distance=d,
        closest=c,
        face=f,
        points=y,
        rotation=R,
        translation=t,
        mean_squared=ms,
        hausdorff=float(d.max()),
        rms=math.sqrt(ms),
        mean_ribbon_length=mean_ribbon_length,
        registration=reg,
    )


def shape_deviation(shape, target: Target, *, mean_ribbon_length: float | None = None, **options) -> Deviation:
    """Deviation of a rest shape's smoothed surface (snag tops and walls removed) from ``target``.

    Parameters
    ----------
    shape : RestShape
        Anything with ``nodes``, ``triangles`` and ``triangle_kind`` (see :func:`solver.geometry.smooth.smoothed_surface`).
    target : Target
    mean_ribbon_length : float, optional
        L̄ for δ/L̄; when omitted it is computed (:func:`solver.model.ribbons.mean_ribbon_length`) from
        ``shape.weave``, ``shape.theta`` and ``shape.material``.
    **options
        Passed to :func:`deviation`.

    Returns
    -------
    Deviation
        One entry per node of the smoothed surface, in :attr:`SmoothedSurface.nodes` order.
    """
    surface = smoothed_surface(shape)
    if mean_ribbon_length is None and all(hasattr(shape, a) for a in ("weave", "theta", "material")):
        mean_ribbon_length = float(ribbon_length(shape.weave, shape.theta, shape.material))
    return deviation(surface.nodes, target, mean_ribbon_length=mean_ribbon_length, **options)
