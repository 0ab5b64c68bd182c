"""api.py
------
The entry points and what they return: :func:`solve` (pattern → :class:`RestShape`), :func:`refine` (a
``preview`` shape on to ``final`` without the path again) and :func:`alternatives` (the other stable shapes a
multistable design settles in, :class:`Alternative`).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace

import numpy as np

from .. import backend as _backend
from ..model.material import Material
from ..model.mesh import BarHingeMesh
from ..model.snags import TrivialShape
from ..model.weave import Weave, sheet
from .options import PLAIN_STEPS, PRESETS, SolveCancelled, SolverError, SolverOptions
from .system import SelfMorphing, backend_arg, prepare_all
from .newton import newton
from .path import self_morph
from .diagnostics import crush_message, max_bar_strain


@dataclass
class RestShape:
    """A solved rest shape and everything needed to use it.

    Attributes
    ----------
    weave : Weave
    material : Material
    theta : (P,) bool
    trivial : TrivialShape
    mesh : BarHingeMesh
    nodes : (n, 3) float
        Rest positions of all mesh nodes, mm.
    triangles : (T, 3) int
    triangle_kind : (T,) int8
    node_kind : (n,) int8
    energy : float
        Total potential energy Π at the rest shape, N·mm.
    energies : dict
        ``bending``, ``stretching`` parts.
    stats : dict
        Increments, iterations, residual history, timings.
    """

    weave: Weave
    material: Material
    theta: np.ndarray
    trivial: TrivialShape
    mesh: BarHingeMesh
    nodes: np.ndarray
    energy: float
    energies: dict
    stats: dict = field(default_factory=dict)
    branch_states: list = field(default_factory=list, repr=False)
    _alternatives: list | None = field(default=None, repr=False, compare=False)

    @property
    def stable(self) -> bool:
        """True: the tangent stiffness at the rest shape is positive definite (``stats["stable"]``)."""
        return bool(self.stats.get("stable", False))

    @property
    def alternatives(self) -> list["Alternative"]:
        """The shapes a maker of this design could meet besides the rest shape (:func:`alternatives`), computed on
        first use; empty when the path never lost stability."""
        if self._alternatives is None:
            self._alternatives = alternatives(self)
        return self._alternatives

    @property
    def trivial_nodes(self) -> np.ndarray:
        """(n, 3) float: the same nodes in the trivial shape."""
        return self.mesh.X0

    @property
    def triangles(self) -> np.ndarray:
        return self.mesh.triangles

    @property
    def triangle_kind(self) -> np.ndarray:
        return self.mesh.triangle_kind

    @property
    def node_kind(self) -> np.ndarray:
        return self.mesh.node_kind

    @property
    def point_positions(self) -> np.ndarray:
        """(V, 3) float: rest position of every weave lattice point's substrate node, NaN where none."""
        pn = self.trivial.point_node
        out = np.full((len(pn), 3), np.nan)
        out[pn >= 0] = self.nodes[pn[pn >= 0]]
        return out

    @property
    def grid(self) -> np.ndarray:
        """(M+1, N+1, 3) float for sheets: substrate corner nodes, NaN where a grid point has none."""
        if self.weave.grid_shape is None:
            raise AttributeError("grid is defined for rectangular sheets only; use point_positions")
        M, N = self.weave.grid_shape
        return self.point_positions.reshape(M + 1, N + 1, 3)

    @property
    def pattern(self) -> np.ndarray:
        return self.weave.theta_to_pattern(self.theta)


def _resolve_options(preset: str | SolverOptions, overrides: dict) -> SolverOptions:
    """The SolverOptions of a preset name or object with keyword overrides (validated)."""
    if isinstance(preset, SolverOptions):
        options = preset
    else:
        if preset not in PRESETS:
            raise ValueError(f"unknown solver preset {preset!r}; choose from {sorted(PRESETS)}")
        options = PRESETS[preset]
    if overrides:
        bad = set(overrides) - set(SolverOptions.__dataclass_fields__)
        if bad:
            raise ValueError(f"unknown solver option(s): {sorted(bad)}")
        options = replace(options, **overrides)
    return options


def solve(
    pattern,
    weave: Weave | None = None,
    material: Material | None = None,
    preset: str | SolverOptions = "final",
    *,
    support: int | None = None,
    backend: str = "auto",
    kernels: str | None = None,
    should_stop=None,
    **overrides,
) -> RestShape:
    """Rest shape of a snagged weave.

    Parameters
    ----------
    pattern : (M, N) array-like of 0/1 or bool (sheet), or (P,) for any weave
    weave : Weave, optional
        Defaults to a flat sheet of the pattern's shape.
    material : Material, optional
        Defaults to the paper's Mylar.
    preset : "final", "preview", "reference" or a SolverOptions
    support : int, optional
        Square (index into the trivial shape's quads) carrying the 3-2-1 support.
    backend : "auto", "c" or "numpy"
        Who computes (:mod:`solver.backend`): ``"c"``, the C extension (bar & hinge kernels fused with assembly,
        node-block LDLᵀ; the default where it was built), or ``"numpy"``, the batched numpy kernels of
        :mod:`solver.model.elements` with QDLDL (same rest shape to roundoff).
    kernels : str, optional
        The old name of ``backend``; ``"numba"`` means ``"c"`` (with a DeprecationWarning).
    should_stop : callable () -> bool, optional
        Polled once per Newton iteration; when it returns True the solve ends with :class:`SolveCancelled`
        (a live editor abandons a superseded solve this way instead of waiting for it).
    **overrides
        Any :class:`SolverOptions` field, e.g. ``tol=1e-10``.

    Raises
    ------
    ValueError
        Bad pattern, weave or material.
    SolverError
        The solver could not converge; ``.diagnostics`` tells why.
    SolveCancelled
        ``should_stop()`` returned True.
    """
    t0 = time.perf_counter()
    material = Material() if material is None else material
    if not isinstance(material, Material):
        raise ValueError(f"material must be a solver.Material, got {type(material).__name__}")
    if weave is None:
        arr = np.asarray(pattern)
        if arr.ndim != 2:
            raise ValueError(f"a pattern for a sheet must be 2D (M, N), got shape {arr.shape}; pass weave= for other weaves")
        if arr.size == 0:
            raise ValueError("snag pattern is empty")
        weave = sheet(*arr.shape)
    options = _resolve_options(preset, overrides)
    theta = weave.pattern_to_theta(pattern)
    backend = _backend.resolve(backend_arg(backend, kernels))
    trivial, mesh, fixed, quad, asm, blocks = prepare_all(weave, theta, material, support, backend)
    model = SelfMorphing(mesh, fixed, asm, backend=backend, nodes=blocks)
    model.should_stop = should_stop
    t_setup = time.perf_counter() - t0
    try:
        x, stats = self_morph(model, options)
    except SolveCancelled:
        raise
    except SolverError as exc:
        diagnosed = crush_message(exc, mesh, trivial, weave, material)
        if diagnosed is exc:
            raise
        raise diagnosed from exc
    Eb, Es = model.energy(x, 1.0)
    stats.update(
        setup_time=t_setup,
        total_time=time.perf_counter() - t0,
        support_quad=quad,
        support=support,
        backend=backend,
        n_dof=model.asm.n_free,
        preset=preset if isinstance(preset, str) else "custom",
        max_bar_strain=max_bar_strain(mesh, x),
    )
    return RestShape(
        weave=weave,
        material=material,
        theta=theta,
        trivial=trivial,
        mesh=mesh,
        nodes=x,
        energy=Eb + Es,
        energies={"bending": Eb, "stretching": Es},
        stats=stats,
        branch_states=model.branch_states,
    )


def refine(shape: RestShape, preset: str | SolverOptions = "final", *, should_stop=None, **overrides) -> RestShape:
    """The rest shape of ``shape``'s design at a stricter preset, continuing ``shape``'s last Newton iteration.

    ``preview`` and ``final`` follow the same path and differ only in the residual they stop at and in the
    iterations the last increment may take, so a ``final`` solve of a design already solved at ``preview``
    repeats the preview's computation up to its last iterate and then iterates on at λ = 1. This carries
    that last iterate on instead: a few Newton iterations rather than the whole path (the app's settled
    solve after a preview). It does so only where it is that computation: ``shape``'s options equal the
    target's except for ``tol`` (no looser) and ``final_iter``; the last increment stays within the target's
    iteration budget; the extra iterations move no node by as much as the margin the last increment had to
    the jump check. Otherwise, or if the continuation does not converge, it solves the design afresh with
    the target options (``solve``). The result matches a fresh ``final`` solve to its tolerance, not bit for
    bit: the continuation starts from the tangent at the preview's shape (tests/test_solver.py).

    Parameters
    ----------
    shape : RestShape
        A rest shape from :func:`solve` (any preset).
    preset, should_stop, **overrides
        As for :func:`solve`.

    Returns
    -------
    RestShape
        Its ``stats`` are those of ``shape`` carried on (iterations, factorizations, residual and energy
        histories extended) with ``refined_from`` (``shape``'s preset) and ``refine_time`` added, or a fresh
        solve's.
    """
    t0 = time.perf_counter()
    options = _resolve_options(preset, overrides)
    st = shape.stats
    name = preset if isinstance(preset, str) else "custom"

    def fresh() -> RestShape:
        return solve(
            shape.theta,
            weave=shape.weave,
            material=shape.material,
            preset=options,
            support=st.get("support"),
            backend=st.get("backend", "auto"),
            should_stop=should_stop,
        )

    src, last = st.get("options"), st.get("last_increment")
    if not isinstance(src, SolverOptions) or last is None or "reference_force" not in st:
        return fresh()
    target = options
    if st.get("mixed_off") is not None:  # the same linear solver would drop the mixed tangent again
        target = replace(options, mixed=False, **PLAIN_STEPS)
    if replace(src, tol=target.tol, final_iter=target.final_iter) != target or target.tol > src.tol:
        return fresh()
    budget = (target.snap_iter if last["snap"] else target.final_iter) - last["iterations"]
    if budget < 0:
        return fresh()
    trivial, mesh, fixed, quad, asm, blocks = prepare_all(
        shape.weave, shape.theta, shape.material, st.get("support"), st.get("backend", "auto")
    )
    model = SelfMorphing(mesh, fixed, asm, backend=st.get("backend", "auto"), nodes=blocks)
    model.should_stop = should_stop
    model.mixed = src.mixed and st.get("mixed_dropped_at") is None
    model.plain_if_indefinite = src.plain_if_indefinite
    f_ref = float(st["reference_force"])
    x0 = np.array(shape.nodes, dtype=np.float64)
    hist: list = []
    energies: list = []
    x, converged, its, _ = newton(model, x0, 1.0, target.tol * f_ref, budget, hist, energies)
    moved = float(np.max(np.abs(x - x0))) if len(x0) else 0.0
    if not (converged and np.all(np.isfinite(x)) and moved < last["jump_margin"]):
        return fresh()
    # the same rule as solve(): a rest shape is stable (its plain tangent positive definite)
    model.step_taken(x, None)
    _, K = model.residual(x, 1.0)
    model.apply_inverse(K, np.zeros(K.shape[0]))
    unstable = model.instability(K)
    if unstable and target.stable:
        return fresh()
    stats = dict(st)
    stats.update(
        iterations=st["iterations"] + its,
        factorizations=st.get("factorizations", 0) + model.n_factorizations,
        residual_history=list(st["residual_history"]) + [h / f_ref for h in hist],
        energy_history=list(st["energy_history"]) + [(1.0, energies)],
        relative_residual=hist[-1] / f_ref,
        last_increment={**last, "iterations": last["iterations"] + its, "jump_margin": last["jump_margin"] - moved},
        options=target,
        preset=name,
        refined_from=st.get("preset"),
        max_bar_strain=max_bar_strain(mesh, x),
        refine_time=time.perf_counter() - t0,
        total_time=time.perf_counter() - t0,
        setup_time=0.0,
        stable=not unstable,
    )
    Eb, Es = model.energy(x, 1.0)
    return RestShape(
        weave=shape.weave,
        material=shape.material,
        theta=shape.theta,
        trivial=shape.trivial,
        mesh=shape.mesh,
        nodes=x,
        energy=Eb + Es,
        energies={"bending": Eb, "stretching": Es},
        stats=stats,
        branch_states=shape.branch_states,
    )


@dataclass
class Alternative:
    """One shape a maker of a design could meet (:func:`alternatives`).

    Attributes
    ----------
    name : str
        ``"rest shape"``, ``"left equilibrium"`` (the unstable state the path left at a branch switch, followed on
        to λ = 1: what a solver without the stability check reports) or ``"other stable state"``.
    nodes : (n, 3) float
        Positions of all mesh nodes, mm (the same mesh as the rest shape).
    energy : float
        Π, N·mm.
    stable : bool
        Its tangent stiffness is positive definite.
    margin : float
        ``energy`` minus the rest shape's energy, N·mm.
    mirror_images : int
        How many stable states of the same energy and shape up to an isometry it stands for (the rest shape of a
        mirror-symmetric pattern and its mirror image: 2).
    lam : float
        λ where the path left this branch (1.0 for the rest shape).
    """

    name: str
    nodes: np.ndarray
    energy: float
    stable: bool
    margin: float
    mirror_images: int = 1
    lam: float = 1.0


def _same_up_to_isometry(a: np.ndarray, b: np.ndarray, tol: float) -> bool:
    """True when the node sets ``a`` and ``b`` (n, 3) have the same sorted distances to their centroids (to ``tol``
    mm): mirror images and rigid motions of one shape pass, different shapes of one mesh do not."""
    da = np.sort(np.linalg.norm(a - a.mean(axis=0), axis=1))
    db = np.sort(np.linalg.norm(b - b.mean(axis=0), axis=1))
    return bool(np.max(np.abs(da - db)) <= tol)


def alternatives(shape: RestShape, preset: str | SolverOptions | None = None) -> list[Alternative]:
    """Every shape of ``shape``'s design that its solve met, distinct up to mirror images, rest shape first.

    Where the path lost stability, the solve switched to the stable branch the lowest eigenvector's + sign leads to
    (``shape.stats["switches"]``). This follows the branches it left, each from its λ to λ = 1: the unstable
    equilibrium (the symmetric state of a mirror-symmetric pattern, with ``margin`` = ΔΠ by which it lies above the
    rest shape; friction between ribbons may hold a real sheet near it when that is small) and the − sign's
    stable branch (on a mirror-symmetric pattern the rest shape's mirror image, counted in ``mirror_images``;
    otherwise another stable state, listed). ``preset``: the solver options (default: those of the solve).

    Returns
    -------
    list of Alternative
        Empty when no branch switch happened (the rest shape is the only state the path met).
    """
    if not shape.branch_states:
        return []
    options = _resolve_options(preset, {}) if preset is not None else shape.stats.get("options")
    if not isinstance(options, SolverOptions):
        options = PRESETS["final"]
    rest = Alternative("rest shape", shape.nodes, shape.energy, shape.stable, 0.0)
    out = [rest]
    trivial, mesh, fixed, quad, asm, blocks = prepare_all(shape.weave, shape.theta, shape.material, shape.stats.get("support"))
    scale = float(np.max(np.abs(shape.nodes - shape.nodes.mean(axis=0))))
    for bs in shape.branch_states:
        for name, start, opts in (
            ("left equilibrium", bs["unstable"], replace(options, stable=False)),
            ("other stable state", None, options),
        ):
            model = SelfMorphing(mesh, fixed, asm, kernels=shape.stats.get("kernels", "auto"), nodes=blocks)
            if start is None:
                x0 = bs["unstable"].copy()
                free = x0.reshape(-1)
                free[asm.free] -= 0.01 * float(np.max(mesh.L0)) * bs["direction"]  # (the - sign's side)
                start = x0
            try:
                x, st = self_morph(model, opts, start=(start, bs["lambda"]))
            except SolverError:
                continue
            Eb, Es = model.energy(x, 1.0)
            alt = Alternative(name, x, Eb + Es, bool(st.get("stable")), Eb + Es - shape.energy, lam=bs["lambda"])
            same = next(
                (
                    o
                    for o in out
                    if o.stable == alt.stable
                    and abs(o.energy - alt.energy) <= 1e-9 * abs(o.energy)
                    and _same_up_to_isometry(o.nodes, alt.nodes, 1e-6 * max(scale, 1.0))
                ),
                None,
            )
            if same is None:
                out.append(alt)
            elif same is not alt and np.max(np.abs(same.nodes - alt.nodes)) > 1e-6 * max(scale, 1.0):
                same.mirror_images += 1
    return out
