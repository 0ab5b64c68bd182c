"""Independent checks of rest-shape stability, shared by tests/test_branches.py and benchmarks/branches.py.

The solver decides stability from the inertia of a sparse block LDLᵀ and leaves unstable equilibria by inverse
iteration, a push and a line-search Newton descent. These oracles do neither: the tangent's eigenvalues come from
a dense ``numpy.linalg.eigvalsh``, and minima from SciPy's trust-region Newton–Krylov minimiser (Steihaug–Toint
with Lanczos, which follows negative curvature out of saddles), on the numpy element kernels.
"""

from __future__ import annotations

import numpy as np
import scipy.optimize as so

import solver
from solver.numerics.assembly import Assembler
from solver.model.mesh import bar_hinge_mesh
from solver.morph import SelfMorphing, support_dofs
from solver.model.snags import trivial_shape
from solver.morph.stability import symmetric_full


def numpy_system(shape: solver.RestShape) -> SelfMorphing:
    """The bar & hinge system of ``shape``'s design with the numpy kernels and the same 3-2-1 support."""
    trivial = trivial_shape(shape.weave, shape.theta, shape.material.a)
    mesh = bar_hinge_mesh(trivial, shape.material)
    fixed, _ = support_dofs(mesh, trivial, shape.weave, shape.stats["support_quad"])
    asm = Assembler.build(mesh.n_nodes, [mesh.bars, mesh.hinges], fixed, upper=True)
    return SelfMorphing(mesh, fixed, asm, kernels="numpy", nodes=None)


def dense_eigenvalues(shape: solver.RestShape, nodes: np.ndarray | None = None) -> np.ndarray:
    """(n_free,) ascending eigenvalues of the free-DOF tangent stiffness at ``nodes`` (default: the rest shape),
    λ = 1, from a dense eigvalsh."""
    model = numpy_system(shape)
    x = shape.nodes if nodes is None else nodes
    _, K = model.residual(np.array(x, dtype=np.float64), 1.0)
    return np.linalg.eigvalsh(symmetric_full(K).toarray())


def minimise(shape: solver.RestShape, start: np.ndarray, gtol: float = 1e-9, maxiter: int = 3000):
    """Minimise Π at λ = 1 from ``start`` (n_nodes, 3) with SciPy's ``trust-krylov``; returns (nodes, Π, result)."""
    model = numpy_system(shape)
    free = model.asm.free
    x0 = np.array(start, dtype=np.float64)

    def full(u):
        x = x0.copy()
        x.reshape(-1)[free] = u
        return x

    cache = {}

    def system(u):
        key = u.tobytes()
        if key not in cache:
            cache.clear()
            x = full(u)
            r, K = model.residual(x, 1.0)
            cache[key] = (model.total_energy(x, 1.0), r, symmetric_full(K))
        return cache[key]

    res = so.minimize(
        lambda u: system(u)[0],
        x0.reshape(-1)[free].copy(),
        jac=lambda u: system(u)[1],
        hessp=lambda u, p: system(u)[2] @ p,
        method="trust-krylov",
        options={"gtol": gtol, "maxiter": maxiter},
    )
    x = full(res.x)
    return x, model.total_energy(x, 1.0), res


def perturb(nodes: np.ndarray, amplitude: float, seed: int) -> np.ndarray:
    """``nodes`` (n, 3) plus seeded normal noise of standard deviation ``amplitude`` mm."""
    return nodes + amplitude * np.random.default_rng(seed).standard_normal(nodes.shape)
