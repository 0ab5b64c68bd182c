"""The C bar & hinge kernels fused with assembly (solver/numerics/kernels.py, solver/_ckernels.c) against the numpy
reference kernels (solver/model/elements.py) assembled by solver/numerics/assembly.py, and the choice between them."""

import os
import subprocess
import sys

import numpy as np
import pytest

import solver
from solver import backend
from solver.numerics import kernels
from solver.model import graph
from solver.model.material import Material
from solver.morph import SelfMorphing, prepare
from solver.model.weaves3d import cone
from oracles import assembler_reference

needs_c = pytest.mark.skipif(backend.extension("_ckernels") is None, reason="solver._ckernels not built")


def _models(weave, theta, material=None):
    _, mesh, fixed, _, asm = prepare(weave, theta, material or Material(), None)
    return mesh, SelfMorphing(mesh, fixed, asm, backend="numpy"), SelfMorphing(mesh, fixed, asm, backend="c")


CASES = {
    "sheet 7x7 two blocks": (solver.sheet(7, 7), np.r_[np.zeros(16, bool), [1, 1], np.zeros(13, bool), [1], np.zeros(17, bool)]),
    "cone n=3 one snag": (cone(3), np.eye(27, dtype=bool)[13]),
}


@needs_c
@pytest.mark.parametrize("name", list(CASES))
@pytest.mark.parametrize("lam", [0.0, 0.37, 1.0])
def test_fused_kernels_match_numpy_reference(name, lam):
    weave, theta = CASES[name]
    mesh, ref, fast = _models(weave, theta)
    assert fast.fused.kernel == "c" and ref.fused is None
    rng = np.random.default_rng(abs(hash((name, lam))) % 2**32)
    # a distorted, non-flat configuration exercises every term of the hinge Hessian and the bar geometric stiffness
    x = mesh.X0 + rng.normal(scale=0.2, size=mesh.X0.shape)
    r0, K0 = ref.residual(x, lam)
    r1, K1 = fast.residual(x, lam)
    scale_r, scale_K = np.abs(r0).max(), np.abs(K0.data).max()
    assert np.abs(r1 - r0).max() <= 1e-12 * scale_r
    assert np.array_equal(K1.indices, K0.indices) and np.array_equal(K1.indptr, K0.indptr)
    assert np.abs(K1.data - K0.data).max() <= 1e-12 * scale_K
    r2, K2 = fast.residual(x, lam, stiffness=False)
    assert K2 is None and np.array_equal(r2, r1)
    Eb0, Es0 = ref.energy(x, lam)
    Eb1, Es1 = fast.energy(x, lam)
    assert Eb1 == pytest.approx(Eb0, rel=1e-12) and Es1 == pytest.approx(Es0, rel=1e-12)
    r3, K3, E3 = fast.residual_energy(x, lam)  # (the assembly's own energies)
    assert np.array_equal(r3, r1) and np.array_equal(K3.data, K1.data) and E3 == pytest.approx(Eb0 + Es0, rel=1e-12)


@needs_c
@pytest.mark.parametrize("name", list(CASES))
def test_mixed_tangent_matches_numpy_reference(name):
    """The mixed tangent (geometric bar stiffness from given bar forces) is the same in both backends, and
    giving the bar forces at x reproduces the plain tangent."""
    weave, theta = CASES[name]
    mesh, ref, fast = _models(weave, theta)
    rng = np.random.default_rng(11)
    x = mesh.X0 + rng.normal(scale=0.2, size=mesh.X0.shape)
    dx = rng.normal(scale=0.05, size=x.shape)
    r_plain, K_plain = fast.residual(x, 0.6)
    for model in (ref, fast):
        model.mixed = True
        model.step_taken(x - dx, dx)
    assert ref.bar_force is not None  # numpy and C predicted bar forces, to rounding
    assert np.abs(ref.bar_force - fast.bar_force).max() <= 1e-12 * np.abs(ref.bar_force).max()
    r0, K0 = ref.residual(x, 0.6)
    r1, K1 = fast.residual(x, 0.6)
    scale_K = np.abs(K0.data).max()
    assert np.abs(K1.data - K0.data).max() <= 1e-12 * scale_K
    # the residual is the exact gradient whatever the tangent
    assert np.abs(r1 - r_plain).max() <= 1e-12 * np.abs(r_plain).max()
    assert np.abs(K1.data - K_plain.data).max() > 1e-6 * scale_K  # the forces predicted from x - dx differ
    d = x[mesh.bars[:, 1]] - x[mesh.bars[:, 0]]
    fast.bar_force = mesh.K_A * (np.linalg.norm(d, axis=1) - mesh.L0)  # the forces at x itself
    _, K2 = fast.residual(x, 0.6)
    assert np.abs(K2.data - K_plain.data).max() <= 1e-12 * scale_K


@needs_c
@pytest.mark.parametrize("name", list(CASES))
def test_c_line_search_trial_is_the_numpy_one_bit_for_bit(name):
    """The C line-search trial builds dx and x + dx exactly as numpy does, and its energy is the C energy
    kernel's at x + dx, bit for bit; the numpy model's trial is the numpy reference energy there."""
    weave, theta = CASES[name]
    mesh, ref, fast = _models(weave, theta)
    rng = np.random.default_rng(3)
    x = mesh.X0 + rng.normal(scale=0.2, size=mesh.X0.shape)
    d = rng.normal(scale=0.05, size=fast.asm.n_free)
    for alpha in (1.0, 0.5**7, 0.3):
        dx = np.zeros_like(x)
        dx.reshape(-1)[fast.asm.free] = alpha * d
        E1, x1, dx1 = fast.trial_energy(x, d, alpha, 0.6)
        assert np.array_equal(dx1, dx) and np.array_equal(x1, x + dx)
        assert E1 == sum(fast.energy(x + dx, 0.6))
        E0, x0, dx0 = ref.trial_energy(x, d, alpha, 0.6)
        assert np.array_equal(dx0, dx) and np.array_equal(x0, x + dx)
        assert E0 == sum(ref.energy(x + dx, 0.6)) and E1 == pytest.approx(E0, rel=1e-12)


@needs_c
@pytest.mark.parametrize("name", list(CASES))
@pytest.mark.parametrize("mixed", [True, False])
def test_fused_trial_is_the_trial_then_the_assembly_bit_for_bit(name, mixed):
    """The line search's trial fused with the next assembly (trial_assemble) gives exactly what trial_energy,
    predicted_bar_force (mixed tangent) and assemble give called one after the other; its energies are those
    the assembly accumulates, the energy kernel's to roundoff."""
    weave, theta = CASES[name]
    mesh, _, fast = _models(weave, theta)
    f = fast.fused
    rng = np.random.default_rng(9)
    x = mesh.X0 + rng.normal(scale=0.2, size=mesh.X0.shape)
    d = rng.normal(scale=0.05, size=fast.asm.n_free)
    th = fast.theta_sf(0.6)
    for alpha in (1.0, 0.3):
        for stiffness in (True, False):
            Eb, Es, x1, dx, r, data, bf = f.trial_assemble(x, d, alpha, th, stiffness, mixed)
            Eb0, Es0, x0, dx0 = f.trial_energy(x, d, alpha, th)
            assert Eb == pytest.approx(Eb0, rel=1e-13) and Es == pytest.approx(Es0, rel=1e-13)
            assert np.array_equal(x1, x0) and np.array_equal(dx, dx0)
            bf0 = f.predicted_bar_force(x, dx0) if mixed else None
            assert (bf is None) == (not mixed) and (bf0 is None or np.array_equal(bf, bf0))
            r0, data0 = f.assemble(x0, th, stiffness, bar_force=bf0)
            assert np.array_equal(r, r0)
            assert (data is None and data0 is None) if not stiffness else np.array_equal(data, data0)
            r2, data2, Eb2, Es2 = f.assemble_energy(x0, th, stiffness, bf0)
            assert (Eb2, Es2) == (Eb, Es) and np.array_equal(r2, r0)
    # the model's wrapper: Π as trial_energy sums it, the tangent as residual builds it after step_taken
    fast.mixed = mixed
    E1, x1, dx, (r, K, bf) = fast.trial_residual(x, d, 1.0, 0.6, stiffness=True)
    E0, x0, dx0 = fast.trial_energy(x, d, 1.0, 0.6)
    fast.step_taken(x, dx0)
    r0, K0 = fast.residual(x0, 0.6)
    assert E1 == pytest.approx(E0, rel=1e-13) and np.array_equal(r, r0) and np.array_equal(K.data, K0.data)
    assert np.array_equal(K.indices, K0.indices) and np.array_equal(K.indptr, K0.indptr) and K.shape == K0.shape
    assert (bf is None and fast.bar_force is None) if not mixed else np.array_equal(bf, fast.bar_force)


@needs_c
@pytest.mark.parametrize("name", list(CASES))
def test_c_load_derivative_matches_numpy_reference(name):
    """∂r/∂λ from the C hinge kernel equals the numpy one, and equals r(x, 1) − r(x, 0): the residual
    is linear in λ (only the hinges' stress-free angles move)."""
    weave, theta = CASES[name]
    mesh, ref, fast = _models(weave, theta)
    x = mesh.X0 + np.random.default_rng(5).normal(scale=0.2, size=mesh.X0.shape)
    v0 = ref.load_derivative(x)
    v1 = fast.load_derivative(x)
    scale = np.abs(v0).max()
    assert scale > 0 and v1.shape == v0.shape == (fast.asm.n_free,)
    assert np.abs(v1 - v0).max() <= 1e-12 * scale
    r1, _ = fast.residual(x, 1.0, stiffness=False)
    r0, _ = fast.residual(x, 0.0, stiffness=False)
    assert np.abs((r1 - r0) - v1).max() <= 1e-9 * max(scale, np.abs(r1).max())


@needs_c
def test_fused_residual_is_gradient_of_fused_energy():
    weave, theta = CASES["sheet 7x7 two blocks"]
    mesh, _, fast = _models(weave, theta)
    x = mesh.X0 + np.random.default_rng(3).normal(scale=0.1, size=mesh.X0.shape)
    r, _ = fast.residual(x, 0.5, stiffness=False)
    free = fast.asm.free
    h = 1e-6
    for dof in free[np.random.default_rng(4).choice(len(free), 12, replace=False)]:
        xp, xm = x.copy(), x.copy()
        xp.reshape(-1)[dof] += h
        xm.reshape(-1)[dof] -= h
        fd = (sum(fast.energy(xp, 0.5)) - sum(fast.energy(xm, 0.5))) / (2 * h)
        assert fd == pytest.approx(r[fast.asm.free_of[dof]], rel=1e-5, abs=1e-6 * np.abs(r).max())


@needs_c
def test_solve_with_either_backend_gives_the_same_rest_shape():
    p = np.zeros((7, 7), bool)
    p[3, 2:5] = True
    a = solver.solve(p, backend="numpy")
    b = solver.solve(p, backend="c")
    assert a.stats["backend"] == "numpy" and b.stats["backend"] == "c"
    # (numpy's QDLDL reports definiteness as the block LDLᵀ does: the same path, rounding apart)
    assert a.stats["iterations"] == b.stats["iterations"] and a.stats["factorizations"] == b.stats["factorizations"]
    assert np.abs(a.nodes - b.nodes).max() < 1e-9 * np.ptp(b.nodes)
    c = solver.solve(p, backend="numpy", mixed=False, **solver.morph.PLAIN_STEPS)
    d = solver.solve(p, backend="c", mixed=False, **solver.morph.PLAIN_STEPS)
    assert c.stats["iterations"] == d.stats["iterations"] and np.abs(c.nodes - d.nodes).max() < 1e-9


def test_unknown_backend_name_is_an_error():
    with pytest.raises(ValueError, match="backend"):
        solver.solve(np.eye(3, dtype=bool), backend="fortran")
    with pytest.raises(ValueError, match="kernels"):
        solver.solve(np.eye(3, dtype=bool), kernels="fortran")
    with pytest.raises(ValueError, match="'numba' is gone"):
        solver.solve(np.eye(3, dtype=bool), backend="numba")


@needs_c
def test_old_kernels_argument_still_works():
    """``kernels=`` is backend='s old name: "numba" means the C backend now (with a DeprecationWarning)."""
    p = np.eye(3, dtype=bool)
    with pytest.warns(DeprecationWarning, match="backend='c'"):
        a = solver.solve(p, kernels="numba")
    b = solver.solve(p, kernels="numpy")
    assert a.stats["backend"] == "c" and b.stats["backend"] == "numpy"


def _run(code: str, env: dict) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, env={**os.environ, **env})


def test_environment_switch_falls_back_to_numpy():
    code = (
        "import numpy as np, solver; from solver import backend; "
        "s = solver.solve(np.eye(3, dtype=bool)); "
        "print(backend.default(), s.stats['backend'], s.stats['relative_residual'] <= 1e-8)"
    )
    out = _run(code, {"SNAGSTUDIO_BACKEND": "numpy"})
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["numpy", "numpy", "True"]
    out = _run(code, {"SNAGSTUDIO_BACKEND": "fortran"})
    assert out.returncode != 0 and "SNAGSTUDIO_BACKEND must be 'c' or 'numpy'" in out.stderr


def test_without_the_extension_the_numpy_backend_solves():
    """As where no C compiler built solver._ckernels: "auto" is numpy (QDLDL factors, and reports definiteness,
    so the mixed tangent is kept), "c" is a clear error."""
    code = (
        "import sys; sys.modules['solver._ckernels'] = None; sys.modules['numba'] = None\n"
        "import numpy as np, solver\n"
        "from solver import backend\n"
        "p = np.zeros((5, 5), bool); p[2, 2] = True\n"
        "s = solver.solve(p)\n"
        "print(backend.default(), s.stats['backend'], s.stats['relative_residual'] <= 1e-8, "
        "s.stats['mixed_off'] is None)\n"
        "solver.solve(p, backend='c')"
    )
    out = _run(code, {})
    assert out.stdout.split() == ["numpy", "numpy", "True", "True"], out.stderr
    assert out.returncode != 0 and "backend='c' asked for, but the C extension solver._ckernels was not built" in out.stderr


def test_solver_never_imports_numba():
    """A solve (C backend where built, and numpy) and the setup kernels run with numba made unimportable."""
    code = (
        "import sys; sys.modules['numba'] = None\n"
        "import numpy as np, solver\n"
        "p = np.zeros((5, 5), bool); p[2, 2] = True\n"
        "a = solver.solve(p); b = solver.solve(p, backend='numpy')\n"
        "print(a.stats['backend'], b.stats['backend'], a.stats['relative_residual'] <= 1e-8, "
        "'numba' in [m.split('.')[0] for m in sys.modules if sys.modules[m] is not None])"
    )
    out = _run(code, {})
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == [backend.default(), "numpy", "True", "False"]


# ---------------------------------------------------------------------------------------- setup kernels, C vs numpy
@needs_c
@pytest.mark.parametrize("n", [1, 7, 189, 4000])
def test_unique_pair_keys_is_numpy_unique(n):
    """The assembler's node-pair unique (two counting sorts in C) against np.unique."""
    keys = np.random.default_rng(n).integers(0, n * n, 30_000)
    uniq, inv = kernels.unique_pair_keys(keys, n, backend="c")
    ref, ref_inv = kernels.unique_pair_keys(keys, n, backend="numpy")
    assert np.array_equal(uniq, ref) and np.array_equal(inv, ref_inv)
    with pytest.raises(ValueError, match="keys"):
        kernels.unique_pair_keys(np.array([n * n]), n, backend="c")


@needs_c
def test_element_slots_is_the_numpy_gather():
    rng = np.random.default_rng(5)
    for ne in (2, 4):
        pe = rng.integers(0, 50, 30 * ne * ne)
        pslot = rng.integers(-1, 900, (50, 3, 3))
        ref = kernels.element_slots(pe, pslot, 30, ne, backend="numpy")
        assert np.array_equal(kernels.element_slots(pe, pslot, 30, ne, backend="c"), ref)
    with pytest.raises(ValueError, match="pslot"):
        kernels.element_slots(pe + 50, pslot, 30, 4, backend="c")


@needs_c
@pytest.mark.parametrize("upper", [True, False])
def test_pair_slots_is_the_numpy_construction(upper):
    """The C CSC structure and block slots of node pairs equal the NumPy construction, with fixed DOFs."""
    from solver.numerics.assembly import free_numbering

    rng = np.random.default_rng(2)
    n = 40
    keys = np.unique(np.concatenate([rng.integers(0, n * n, 300), np.arange(n) * (n + 1)]))  # + every diagonal pair
    if upper:
        keys = keys[keys // n >= keys % n]  # column node >= row node
    pj, pi = np.divmod(keys, n)
    _, free_of = free_numbering(3 * n, rng.choice(3 * n, 7, replace=False))
    n_free = int((free_of >= 0).sum())
    got = kernels.pair_slots(pi, pj, free_of, n_free, upper, backend="c")
    ref = kernels.pair_slots(pi, pj, free_of, n_free, upper, backend="numpy")
    for a, b in zip(got, ref):
        assert a.dtype == np.int64 and np.array_equal(a, b)
    assert (got[1] >= 0).sum() == len(got[2]) > 0


@needs_c
@pytest.mark.parametrize("seed", range(20))
def test_components_match_scipy(seed):
    rng = np.random.default_rng(seed)
    n = int(rng.integers(1, 300))
    m = int(rng.integers(0, 2 * n))
    s0, s1 = rng.integers(0, n, m), rng.integers(0, n, m)
    got_m, got = graph.components(n, s0, s1, backend="c")
    want_m, want = graph.components(n, s0, s1, backend="numpy")
    assert got_m == want_m
    np.testing.assert_array_equal(got, want)


@needs_c
def test_assembler_maps_are_the_same_with_either_backend():
    """Assembler.build with the C setup kernels and with the numpy ones, and its plain reference construction."""
    from solver.numerics.assembly import Assembler

    _, mesh, fixed, _, _ = prepare(*CASES["sheet 7x7 two blocks"], Material(), None)
    built = [Assembler.build(mesh.n_nodes, [mesh.bars, mesh.hinges], fixed, upper=True, backend=b) for b in ("c", "numpy")]
    ref = assembler_reference(mesh.n_nodes, [mesh.bars, mesh.hinges], fixed, upper=True)
    for a in built:
        assert np.array_equal(a.indptr, ref.indptr) and np.array_equal(a.indices, ref.indices)
        for s, t in zip(a.slot, ref.slot):
            assert np.array_equal(s, t)


@needs_c
def test_block_kinds_of_hinge_slots():
    """Which node blocks of each hinge are stored (none, all, some): the C count against numpy, on a sheet whose
    support fixes DOFs (so blocks with some entries stored occur) and whose upper-triangle storage leaves half the
    off-diagonal blocks out."""
    weave, theta = CASES["sheet 7x7 two blocks"]
    _, _, fast = _models(weave, theta)
    slot = fast.fused.hinge_slot
    ref = kernels.block_kinds(slot, 4, backend="numpy")
    assert np.array_equal(fast.fused.hinge_blk, ref) and np.array_equal(kernels.block_kinds(slot, 4, backend="c"), ref)
    assert set(np.unique(ref)) == {0, 1, 2}
    stored = (slot.reshape(-1, 4, 3, 4, 3) >= 0).sum(axis=(2, 4)).reshape(-1, 16)  # (by definition)
    assert np.array_equal(ref, np.where(stored == 0, 0, np.where(stored == 9, 1, 2)))


@needs_c
def test_c_free_step_and_max_abs_diff_are_numpy_bit_for_bit():
    """The predictor's step and the jump check's max |a − b| give numpy's bits (NaN propagates like np.max)."""
    weave, theta = CASES["sheet 7x7 two blocks"]
    mesh, ref, fast = _models(weave, theta)
    rng = np.random.default_rng(8)
    x = mesh.X0 + rng.normal(scale=0.2, size=mesh.X0.shape)
    v = rng.normal(size=fast.asm.n_free)
    pred = np.zeros_like(x)
    pred.reshape(-1)[fast.asm.free] = -0.37 * v
    for model in (fast, ref):
        x1, dx = model.free_step(x, v, -0.37)
        assert np.array_equal(dx, pred) and np.array_equal(x1, x + pred)
    y = x + rng.normal(scale=1e-3, size=x.shape)
    for b in ("c", "numpy"):
        assert kernels.max_abs_diff(x, y, b) == float(np.max(np.abs(x - y)))
        assert kernels.max_abs_diff(pred, np.zeros(pred.shape), b) == float(np.max(np.abs(pred)))
    y[3, 1] = np.nan
    assert np.isnan(kernels.max_abs_diff(x, y, "c")) and np.isnan(kernels.max_abs_diff(y, x, "c"))
    with pytest.raises(ValueError, match="shapes"):
        kernels.max_abs_diff(x, y[:-1], "c")


@needs_c
def test_c_energy_and_predicted_bar_forces_match_numpy():
    """The C energy kernel and predicted bar forces against the numpy formulas of solver.model.elements."""
    from solver.model.elements import bar_energy, hinge_energy

    for name in CASES:
        mesh, ref, fast = _models(*CASES[name])
        rng = np.random.default_rng(6)
        x = mesh.X0 + rng.normal(scale=0.2, size=mesh.X0.shape)
        th = fast.theta_sf(0.8)
        Eb, Es = fast.fused.energy(x, th)
        assert Eb == pytest.approx(hinge_energy(x, mesh.hinges, th, mesh.K_B).sum(), rel=1e-12)
        assert Es == pytest.approx(bar_energy(x, mesh.bars, mesh.L0, mesh.K_A).sum(), rel=1e-12)
        dx = rng.normal(scale=0.05, size=x.shape)
        ref.mixed = fast.mixed = True
        ref.step_taken(x, dx)
        assert np.abs(fast.fused.predicted_bar_force(x, dx) - ref.bar_force).max() <= 1e-12 * np.abs(ref.bar_force).max()


def test_c_kernels_are_built_where_there_is_a_compiler():
    """`pip install -e .` compiles solver/_ckernels.c (optional: without a compiler the numpy backend runs); a
    silently failed build would only cost speed, so it is caught here."""
    import shutil
    import sysconfig
    from pathlib import Path

    cc = (sysconfig.get_config_var("CC") or "").split()
    if not cc or shutil.which(cc[0]) is None:
        pytest.skip("no C compiler")
    if not (Path(sysconfig.get_paths()["include"]) / "Python.h").exists():
        pytest.skip("no Python headers to build the extension against")
    assert backend.extension("_ckernels") is not None, "solver._ckernels is not built: run `pip install -e .`"


@needs_c
def test_c_entry_points_reject_bad_calls_clearly():
    """The extension's Python entry points check their argument count, buffers and lengths before any kernel runs."""
    m = backend.extension("_ckernels")
    with pytest.raises(TypeError, match="assemble takes 18 arguments"):
        m.assemble(1, 2, 3)
    with pytest.raises(TypeError, match="solve_free takes 10 arguments"):
        m.solve_free()
    with pytest.raises(ValueError, match="b and x differ in length"):
        m.solve_free(1, 0, 0, 0, 0, 0, 0, 0, np.zeros(3), np.zeros(2))
    with pytest.raises(ValueError, match="are required"):
        m.assemble(0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, np.zeros((1, 3)), None, 1, None, np.zeros(1), None, None)
    with pytest.raises(TypeError, match="energy takes 9 arguments"):
        m.energy(np.zeros(3))
    with pytest.raises(TypeError, match="must be an array, got None"):
        m.max_abs_diff(None, np.zeros(3))
    with pytest.raises(ValueError, match="differ in size"):
        m.free_step(np.zeros(6), np.zeros(2), 1.0, np.zeros(3, dtype=np.int64), np.zeros(6), np.zeros(6))
    weave, theta = CASES["sheet 7x7 two blocks"]
    _, mesh, fixed, _, asm = prepare(weave, theta, Material(), None)
    f = kernels.FusedSystem(mesh, asm)
    assert f.kernel == "c"
    with pytest.raises(ValueError, match="positions"):  # (the C kernel would read out of bounds)
        f.assemble(mesh.X0[:-1], mesh.theta0)
    with pytest.raises(ValueError, match="stress-free angles"):
        f.assemble(mesh.X0, mesh.theta0[:-1])
    with pytest.raises(ValueError, match="bar forces"):
        f.assemble(mesh.X0, mesh.theta0, bar_force=np.zeros(3))
    with pytest.raises(ValueError, match="positions"):
        f.energy(mesh.X0[:-1], mesh.theta0)
    with pytest.raises(ValueError, match="step"):
        f.free_step(mesh.X0, np.zeros(3), 1.0)
    with pytest.raises(ValueError, match="hinge coefficients"):
        f.hinge_load(mesh.X0, np.zeros(2))
    with pytest.raises((TypeError, BufferError, ValueError)):
        m.assemble(0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, np.zeros((2, 3))[:, 0], np.zeros(1), 0, None, np.zeros(1), None, None)
