"""Element kernels against finite differences, naive oracles and physical invariants."""

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

import solver
from solver.numerics.assembly import Assembler, assemble_matrix_naive
from solver.model.elements import (
    bar_energy,
    bar_force_stiffness,
    dihedral_angle,
    dihedral_angle_naive,
    dihedral_gradient_hessian,
    hinge_force_stiffness,
)
from solver.model.mesh import bar_hinge_mesh
from solver.morph import SelfMorphing, support_dofs
from oracles import assembler_reference


def _fd_gradient(f, x, eps=1e-6):
    g = np.zeros(x.size)
    for a in range(x.size):
        xp, xm = x.copy().reshape(-1), x.copy().reshape(-1)
        xp[a] += eps
        xm[a] -= eps
        g[a] = (f(xp.reshape(x.shape)) - f(xm.reshape(x.shape))) / (2 * eps)
    return g


def _random_hinge(rng):
    # a well-shaped hinge: edge j-k along a random axis, i and l off the axis
    x = rng.normal(size=(4, 3))
    x[2] = x[1] + rng.normal(size=3) + np.array([2.0, 0, 0])
    return x


@pytest.mark.parametrize("seed", range(5))
def test_hinge_gradient_and_hessian_match_finite_differences(seed):
    rng = np.random.default_rng(seed)
    x = _random_hinge(rng)
    h = np.array([[0, 1, 2, 3]])
    theta, g, H = dihedral_gradient_hessian(x, h)
    g_fd = _fd_gradient(lambda y: dihedral_angle(y, h)[0], x)
    np.testing.assert_allclose(g[0], g_fd, atol=1e-7 * max(1, np.abs(g).max()))
    H_fd = np.stack([_fd_gradient(lambda y: dihedral_gradient_hessian(y, h, hessian=False)[1][0, a], x) for a in range(12)])
    np.testing.assert_allclose(H[0], H_fd, atol=1e-6 * max(1, np.abs(H).max()))
    np.testing.assert_allclose(H[0], H[0].T, atol=1e-10)


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 2**31 - 1))
def test_atan2_angle_matches_liu_paulino_arccos(seed):
    x = _random_hinge(np.random.default_rng(seed))
    a = dihedral_angle(x, np.array([[0, 1, 2, 3]]))[0]
    b = dihedral_angle_naive(x, [0, 1, 2, 3])
    # arccos is inaccurate only near 0 and π; compare on the circle
    assert abs(np.angle(np.exp(1j * (a - b)))) < 1e-6


def test_flat_hinge_is_pi_and_folds_are_quarter_turns():
    x = np.array([[0.5, 1, 0], [0, 0, 0], [1, 0, 0], [0.5, -1, 0]], float)
    h = np.array([[0, 1, 2, 3]])
    assert dihedral_angle(x, h)[0] == pytest.approx(np.pi)
    up = x.copy()
    up[3] = [0.5, 0, 1]
    down = x.copy()
    down[3] = [0.5, 0, -1]
    angles = sorted([dihedral_angle(up, h)[0], dihedral_angle(down, h)[0]])
    np.testing.assert_allclose(angles, [np.pi / 2, 3 * np.pi / 2], atol=1e-12)


@pytest.mark.parametrize("seed", range(3))
def test_bar_force_and_stiffness_match_finite_differences(seed):
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(2, 3))
    bars = np.array([[0, 1]])
    L0, K = np.array([0.7]), np.array([3.0])
    f, Ke = bar_force_stiffness(x, bars, L0, K)
    np.testing.assert_allclose(f[0], _fd_gradient(lambda y: bar_energy(y, bars, L0, K)[0], x), atol=1e-7)
    K_fd = np.stack([_fd_gradient(lambda y: bar_force_stiffness(y, bars, L0, K, False)[0][0, a], x) for a in range(6)])
    np.testing.assert_allclose(Ke[0], K_fd, atol=1e-6)


def _snagged_model(M=5, cells=((2, 2),)):
    pat = np.zeros((M, M))
    for c in cells:
        pat[c] = 1
    w = solver.sheet(M)
    triv = solver.trivial_shape(w, pat, 10.5)
    mesh = bar_hinge_mesh(triv, solver.Material())
    fixed, _ = support_dofs(mesh, triv, w)
    return mesh, SelfMorphing(mesh, fixed)


def test_global_residual_and_stiffness_match_finite_differences():
    mesh, model = _snagged_model(4, ((1, 1),))
    rng = np.random.default_rng(0)
    x = mesh.X0 + rng.normal(scale=0.5, size=mesh.X0.shape)  # random, non-flat configuration
    lam = 0.6
    r, K = model.residual(x, lam)
    free = model.asm.free
    energy = lambda y: sum(model.energy(y, lam))  # noqa: E731
    g_fd = _fd_gradient(energy, x)[free]
    np.testing.assert_allclose(r, g_fd, atol=1e-6 * np.abs(r).max())
    K_up = K.toarray()
    K_full = np.triu(K_up) + np.triu(K_up, 1).T
    cols = []
    for dof in free[::7]:  # a sample of columns keeps the test quick

        def f(y, dof=dof):
            return model.residual(y, lam, stiffness=False)[0]

        xp, xm = x.copy().reshape(-1), x.copy().reshape(-1)
        xp[dof] += 1e-6
        xm[dof] -= 1e-6
        cols.append((model.residual(xp.reshape(-1, 3), lam, False)[0] - model.residual(xm.reshape(-1, 3), lam, False)[0]) / 2e-6)
    K_fd = np.stack(cols, axis=1)
    np.testing.assert_allclose(K_full[:, ::7], K_fd, atol=1e-5 * np.abs(K_full).max())


def test_fast_assembly_matches_naive_loop():
    mesh, model = _snagged_model(3, ((1, 1),))
    rng = np.random.default_rng(1)
    x = mesh.X0 + rng.normal(scale=0.3, size=mesh.X0.shape)
    _, Kb = bar_force_stiffness(x, mesh.bars, mesh.L0, mesh.K_A)
    _, Kh = hinge_force_stiffness(x, mesh.hinges, mesh.theta0, mesh.K_B)
    naive = assemble_matrix_naive(mesh.n_nodes, [mesh.bars, mesh.hinges], [Kb, Kh], model.fixed)
    full_asm = Assembler.build(mesh.n_nodes, [mesh.bars, mesh.hinges], model.fixed)
    np.testing.assert_allclose(full_asm.matrix([Kb, Kh]).toarray(), naive, atol=1e-9)
    up = model.asm.matrix([Kb, Kh]).toarray()
    np.testing.assert_allclose(up, np.triu(naive), atol=1e-9)


@pytest.mark.parametrize("upper", [True, False])
@pytest.mark.parametrize("case", ["sheet 6x5, blocks", "cone n=3, one snag"])
def test_node_pair_index_maps_match_the_plain_construction(case, upper):
    # Assembler.build (node pairs expanded to 3 x 3 blocks) against oracles.assembler_reference (one unique over all
    # element-matrix entries): the same CSC structure and the same slot of every element entry
    from solver.morph import prepare
    from solver.model.weaves3d import cone

    if case.startswith("sheet"):
        weave, theta = solver.sheet(6, 5), np.zeros(30, bool)
        theta[[0, 1, 12, 13, 29]] = True  # a corner block, a 1 x 2 block, the opposite corner
    else:
        weave, theta = cone(3), np.eye(27, dtype=bool)[13]
    _, mesh, fixed, _, _ = prepare(weave, theta, solver.Material(), None)
    a = Assembler.build(mesh.n_nodes, [mesh.bars, mesh.hinges], fixed, upper=upper)
    b = assembler_reference(mesh.n_nodes, [mesh.bars, mesh.hinges], fixed, upper=upper)
    assert np.array_equal(a.indptr, b.indptr) and np.array_equal(a.indices, b.indices)
    for sa, sb in zip(a.slot, b.slot):
        assert np.array_equal(sa, sb)
    assert np.array_equal(a.free, b.free) and np.array_equal(a.free_of, b.free_of)


@pytest.mark.parametrize("seed", range(3))
def test_rigid_motions_cost_no_energy(seed):
    mesh, model = _snagged_model(4, ((1, 1), (2, 2)))
    rng = np.random.default_rng(seed)
    x = mesh.X0 + rng.normal(scale=0.3, size=mesh.X0.shape)
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    if np.linalg.det(q) < 0:
        q[:, 0] *= -1
    moved = x @ q.T + rng.normal(size=3) * 50
    for lam in (0.0, 0.5, 1.0):
        np.testing.assert_allclose(model.energy(moved, lam), model.energy(x, lam), rtol=1e-9, atol=1e-9)
    # and the trivial shape itself stores no energy at λ = 0
    assert sum(model.energy(mesh.X0, 0.0)) == pytest.approx(0.0, abs=1e-12)


def test_stiffness_formulas_follow_the_paper():
    m = solver.Material()
    mesh, _ = _snagged_model(3, ())
    I = mesh.hinge_type == solver.TYPE_I
    D = m.E * m.t**3 / (12 * (1 - m.nu**2))
    np.testing.assert_allclose(mesh.K_B[I], m.C_B * D * (m.a / m.t) ** (1 / 3))
    t2 = 2 ** (1 / 3) * m.t
    D2 = m.E * t2**3 / (12 * (1 - m.nu**2))
    np.testing.assert_allclose(mesh.K_B[~I], m.C_B * D2 * (m.a / np.sqrt(2) / t2) ** (1 / 3))
    # a cell edge on the border belongs to one triangle: (a, a/√2, a/√2) right triangle
    S, C, L = m.a**2 / 4, m.a + np.sqrt(2) * m.a, m.a
    k_edge = m.C_A * m.E * 2 * m.t * S / (C * L * (1 - m.nu)) * ((2 * S / L) / L) ** (1 / 3)
    assert np.isclose(mesh.K_A, k_edge).sum() == 12  # the 12 border edges of a 3 x 3 sheet
    assert np.isclose(mesh.K_A, 2 * k_edge).sum() == 12  # the 12 interior cell edges
