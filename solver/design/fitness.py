"""fitness.py
-------------
The inverse-design fitness of the paper (eq. (4)):

    L(θ) = (1/Q) Σ_q d_q² + λ Σ_p θ_p

θ is the binary design vector (one entry per cell), the rest shape of θ is solved
(:func:`solver.solve`), its snag tops and walls are removed (the smoothed surface, paper Fig. S1,
:func:`solver.geometry.smooth.smoothed_surface`), the remaining Q substrate nodes are registered rigidly to the
target and d_q is the exact distance from node q to the target surface in mm
(:func:`solver.measure.deviation.shape_deviation`). λ = 0.3 by default.

**Unsolvable patterns.** When the solver cannot reach a rest shape (:class:`solver.SolverError`, a
singular system, non-finite nodes) or leaves nothing to compare (every cell snagged, so no substrate
remains), the pattern gets the penalty

    L = D² + λ Σ_p θ_p,     D = diagonal of the target's bounding box (mm),

i.e. it scores as if every node were one target diagonal away, worse than any registered rest shape
that overlaps the target. The penalty is deterministic (the GA stays reproducible), the reason is
returned in :attr:`FitnessEvaluation.failed` and logged (INFO here; :func:`solver.design.ga.run_ga` logs
each failed pattern once as a WARNING and keeps it in its checkpoint), and the run goes on.

:class:`SnagFitness` is picklable and light: it carries the target (a :class:`solver.geometry.target.Target`
with its search trees, built once in the calling process) and is sent to each worker process once
(process-pool initializer or Dask scatter), never per evaluation.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np

from .. import morph as _morph  # (solve looked up at call time, so that it can be replaced)
from ..geometry.smooth import smoothed_surface
from ..geometry.target import Target
from ..measure.deviation import deviation
from ..model.material import Material
from ..model.snags import NoTrivialShape
from ..model.weave import Weave
from .state import FitnessRecord, pack
from .symmetry import weave_symmetries

log = logging.getLogger(__name__)

__all__ = ["SnagFitness", "FitnessEvaluation", "DEFAULT_LAMBDA", "SOLVER_VERSION"]

#: the paper's sparsity weight λ
DEFAULT_LAMBDA = 0.3

#: Which rest shapes the solver gives (its equilibrium rule). Every fitness value carries it
#: (:attr:`SnagFitness.version`, stored in the search checkpoints with their caches), and a checkpoint
#: made under another version is not resumed: its cached values belong to other rest shapes. Change it
#: whenever a change of the solver moves rest shapes (not for round-off). "2": rest shapes are stable
#: equilibria (:mod:`solver.morph.stability`; symmetric patterns leave an unstable symmetric branch).
SOLVER_VERSION = "2"


@dataclass
class FitnessEvaluation:
    """One fitness evaluation with its parts.

    Attributes
    ----------
    value : float
        L(θ), mm² (+ λ per snag).
    deviation : float
        (1/Q) Σ d_q², mm² (NaN when unsolved).
    sparsity : int
        Σ θ_p, the number of snag cells.
    hausdorff : float
        max_q d_q, mm (NaN when unsolved).
    failed : str or None
        Why no rest shape was found; ``value`` is then the penalty.
    shape : RestShape or None
        The solved rest shape (kept only by :meth:`SnagFitness.evaluate`).
    distance : (Q,) float or None
        d_q of every smoothed-surface node, mm.
    points : (V, 3) float or None
        The rest shape's lattice points (:attr:`RestShape.point_positions`) in the registered pose, target
        frame, mm; NaN where a lattice point has no substrate node.
    """

    value: float
    deviation: float
    sparsity: int
    hausdorff: float
    failed: str | None = None
    shape: object = None
    distance: np.ndarray | None = None
    points: np.ndarray | None = None


class SnagFitness:
    """Paper eq. (4) as a callable on design vectors, for :func:`solver.design.ga.run_ga`.

    Parameters
    ----------
    target_vertices : (m, 3) float
        Target surface vertices, mm, in any pose (registration takes care of it).
    target_faces : (f, 3) int
    weave : Weave
        The weave whose cells θ marks.
    material : Material, optional
        Paper's Mylar by default.
    lam : float
        Sparsity weight λ (paper: 0.3), mm² per snag cell.
    preset : str
        Solver preset (``"final"``; ``"preview"`` follows the same path to a looser residual and, on the
        9 x 9 calf run, ranked the same at about the same cost, docs/inverse.md).
    register_options : dict, optional
        Passed to the registration (see :func:`solver.measure.deviation.deviation`).
    penalty : float, optional
        Deviation term of an unsolvable pattern, mm²; default the squared target diagonal.
    """

    def __init__(
        self,
        target_vertices,
        target_faces,
        weave: Weave,
        material: Material | None = None,
        lam: float = DEFAULT_LAMBDA,
        preset: str = "final",
        register_options: dict | None = None,
        penalty: float | None = None,
        name: str = "target",
    ):
        if not isinstance(weave, Weave):
            raise ValueError(f"weave must be a solver.Weave, got {type(weave).__name__}")
        material = Material() if material is None else material
        if not isinstance(material, Material):
            raise ValueError(f"material must be a solver.Material, got {type(material).__name__}")
        if not (isinstance(lam, (int, float)) and math.isfinite(lam) and lam >= 0):
            raise ValueError(f"sparsity weight lam must be a finite number >= 0, got {lam!r}")
        if preset not in _morph.PRESETS:
            raise ValueError(f"unknown solver preset {preset!r}; choose from {sorted(_morph.PRESETS)}")
        self.target = target_vertices if isinstance(target_vertices, Target) else Target(target_vertices, target_faces, name=name)
        self.weave, self.material, self.lam, self.preset = weave, material, float(lam), preset
        self.register_options = dict(register_options or {})
        lo, hi = self.target.bounds
        diag = float(np.linalg.norm(hi - lo))
        self.penalty = diag * diag if penalty is None else float(penalty)
        self._symmetries = None
        if not (math.isfinite(self.penalty) and self.penalty > 0):
            raise ValueError(f"penalty must be a positive finite number of mm², got {penalty!r}")

    @property
    def version(self) -> str:
        """What computes this fitness's values: the solver's rest-shape rule (:data:`SOLVER_VERSION`)."""
        return f"solver {SOLVER_VERSION}"

    def symmetries(self):
        """The weave's symmetries that map rest shapes to rigid motions of themselves
        (:class:`solver.design.symmetry.Symmetries`, from :func:`solver.design.symmetry.weave_symmetries`): L takes the same
        value on a pattern and its images. Computed once (a few solves)."""
        if self._symmetries is None:
            self._symmetries = weave_symmetries(self.weave, self.material)
        return self._symmetries

    @property
    def n_genes(self) -> int:
        """Length P of the design vector (cells of the weave)."""
        return self.weave.n_cells

    def prepare(self) -> None:
        """Per-worker warm-up (the target arrives with its trees; nothing to rebuild)."""

    def evaluate(self, theta, keep_shape: bool = True) -> FitnessEvaluation:
        """L(θ) with its parts.

        Parameters
        ----------
        theta : (P,) bool, or a pattern accepted by :meth:`Weave.pattern_to_theta`
        keep_shape : bool
            Keep the rest shape and per-node distances in the result.

        Returns
        -------
        FitnessEvaluation
        """
        theta = self.weave.pattern_to_theta(theta)
        n_snags = int(theta.sum())
        sparsity = self.lam * n_snags
        try:
            shape = _morph.solve(theta, weave=self.weave, material=self.material, preset=self.preset)
            if not np.all(np.isfinite(shape.nodes)):
                raise _morph.SolverError("rest shape has non-finite node positions", {"reason": "non-finite"})
        except (_morph.SolverError, NoTrivialShape, np.linalg.LinAlgError, FloatingPointError) as exc:
            return self._unsolved(theta, sparsity, n_snags, f"{type(exc).__name__}: {exc}")
        try:
            # the smoothed surface and its registration only: shape_deviation (the reference, same values)
            # would also compute the mean ribbon length L̄ for δ/L̄ colormaps, which L(θ) does not use
            # (0.6 ms of a ~100 ms evaluation on a 9 x 9 sheet, measured in docs/inverse.md)
            dev = deviation(smoothed_surface(shape).nodes, self.target, **self.register_options)
        except ValueError as exc:  # e.g. every cell snagged: no substrate left to compare
            return self._unsolved(theta, sparsity, n_snags, f"no deviation: {exc}")
        value = float(dev.mean_squared) + sparsity
        points = np.asarray(shape.point_positions, dtype=np.float64) @ dev.rotation.T + dev.translation
        return FitnessEvaluation(
            value=value,
            deviation=float(dev.mean_squared),
            sparsity=n_snags,
            hausdorff=float(dev.hausdorff),
            shape=shape if keep_shape else None,
            distance=np.asarray(dev.distance) if keep_shape else None,
            points=points,
        )

    def _unsolved(self, theta, sparsity, n_snags, reason) -> FitnessEvaluation:
        """The documented penalty D² + λ Σθ, logged."""
        # INFO here: run_ga logs every failure once as a WARNING in the main process
        log.info("pattern %s (%d snags): %s; penalty %g mm² used", pack(theta).hex(), n_snags, reason, self.penalty)
        return FitnessEvaluation(value=self.penalty + sparsity, deviation=math.nan, sparsity=n_snags, hausdorff=math.nan, failed=reason)

    def __call__(self, theta) -> FitnessRecord:
        """The searches' view: value, failure reason and the registered lattice points ((V, 3) float, a few
        kB: small to send back from a worker)."""
        ev = self.evaluate(theta, keep_shape=False)
        return FitnessRecord(ev.value, ev.failed, ev.points)

    def signed_residual(self, points) -> tuple[np.ndarray, np.ndarray]:
        """Signed distance of registered points to the target along the closest face's normal.

        Parameters
        ----------
        points : (V, 3) float
            Target frame, mm; NaN rows are skipped.

        Returns
        -------
        s : (V,) float
            (y - c) . n, mm, with c the closest target point and n its face's unit normal (NaN where the
            point is NaN): the point-to-plane residual whose first-order change under a small move δy of the
            point is n . δy.
        normals : (V, 3) float
            n (NaN where the point is NaN).
        """
        y = np.asarray(points, dtype=np.float64)
        ok = np.all(np.isfinite(y), axis=1)
        s = np.full(len(y), np.nan)
        n = np.full(y.shape, np.nan)
        if ok.any():
            _, c, f = self.target.closest(y[ok])
            n[ok] = self.target.normals[f]
            s[ok] = np.einsum("ij,ij->i", y[ok] - c, n[ok])
        return s, n

    def __repr__(self) -> str:
        return f"SnagFitness({self.target!r}, {self.weave.n_cells} cells, lam={self.lam}, preset={self.preset!r})"
