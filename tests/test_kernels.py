"""The compiled, fused bar & hinge kernels (solver/kernels.py) against the numpy reference kernels
(solver/elements.py) assembled by solver/assembly.py."""

import numpy as np
import pytest

import solver
from solver import kernels
from solver.material import Material
from solver.morph import SelfMorphing, _prepare
from solver.weaves3d import cone

pytestmark = pytest.mark.skipif(not kernels.available(), reason="numba not importable")


def _models(weave, theta, material=None):
    _, mesh, fixed, _, asm = _prepare(weave, theta, material or Material(), None)
    return mesh, SelfMorphing(mesh, fixed, asm, kernels="numpy"), SelfMorphing(mesh, fixed, asm, kernels="numba")


CASES = {
    "sheet 7x7 two blocks": (solver.sheet(7, 7), np.r_[np.zeros(16, bool), [1, 1], np.zeros(13, bool), [1],
                                                       np.zeros(17, bool)]),
    "cone n=3 one snag": (cone(3), np.eye(27, dtype=bool)[13]),
}


ASSEMBLE_KERNELS = ["numba"] + (["c"] if kernels._c_assemble_available() else [])


@pytest.mark.parametrize("assemble_kernel", ASSEMBLE_KERNELS)
@pytest.mark.parametrize("name", list(CASES))
@pytest.mark.parametrize("lam", [0.0, 0.37, 1.0])
def test_fused_kernels_match_numpy_reference(name, lam, assemble_kernel, monkeypatch):
    monkeypatch.setattr(kernels, "ASSEMBLE_KERNEL", assemble_kernel)
    weave, theta = CASES[name]
    mesh, ref, fast = _models(weave, theta)
    assert fast.fused.kernel == assemble_kernel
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


@pytest.mark.parametrize("assemble_kernel", ASSEMBLE_KERNELS)
@pytest.mark.parametrize("name", list(CASES))
def test_mixed_tangent_matches_numpy_reference(name, assemble_kernel, monkeypatch):
    """The mixed tangent (geometric bar stiffness from given bar forces) is the same in both kernels, and
    giving the bar forces at x reproduces the plain tangent."""
    monkeypatch.setattr(kernels, "ASSEMBLE_KERNEL", assemble_kernel)
    weave, theta = CASES[name]
    mesh, ref, fast = _models(weave, theta)
    rng = np.random.default_rng(11)
    x = mesh.X0 + rng.normal(scale=0.2, size=mesh.X0.shape)
    dx = rng.normal(scale=0.05, size=x.shape)
    r_plain, K_plain = fast.residual(x, 0.6)
    for model in (ref, fast):
        model.mixed = True
        model.step_taken(x - dx, dx)
    assert ref.bar_force is not None  # numpy and compiled predicted bar forces, to rounding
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


@pytest.mark.parametrize("name", list(CASES))
def test_compiled_line_search_trial_is_the_numpy_one_bit_for_bit(name):
    """The compiled line-search trial builds dx and x + dx exactly as numpy does, and its energy is the compiled
    energy kernel's at x + dx, bit for bit (the solver's results must not change with it); the numpy model's
    trial is the numpy reference energy there."""
    weave, theta = CASES[name]
    mesh, ref, fast = _models(weave, theta)
    rng = np.random.default_rng(3)
    x = mesh.X0 + rng.normal(scale=0.2, size=mesh.X0.shape)
    d = rng.normal(scale=0.05, size=fast.asm.n_free)
    for alpha in (1.0, 0.5 ** 7, 0.3):
        dx = np.zeros_like(x)
        dx.reshape(-1)[fast.asm.free] = alpha * d
        E1, x1, dx1 = fast.trial_energy(x, d, alpha, 0.6)
        assert np.array_equal(dx1, dx) and np.array_equal(x1, x + dx)
        assert E1 == sum(fast.energy(x + dx, 0.6))
        E0, x0, dx0 = ref.trial_energy(x, d, alpha, 0.6)
        assert np.array_equal(dx0, dx) and np.array_equal(x0, x + dx)
        assert E0 == sum(ref.energy(x + dx, 0.6)) and E1 == pytest.approx(E0, rel=1e-12)


@pytest.mark.parametrize("name", list(CASES))
@pytest.mark.parametrize("mixed", [True, False])
def test_fused_trial_is_the_trial_then_the_assembly_bit_for_bit(name, mixed, monkeypatch):
    """The line search's trial fused with the next assembly (trial_assemble) gives exactly what trial_energy,
    predicted_bar_force (mixed tangent) and assemble give called one after the other, and the energies that
    assemble now accumulates are the energy kernel's."""
    from solver import _kernels_numba

    monkeypatch.setattr(kernels, "ASSEMBLE_KERNEL", "numba")  # (bit for bit: the numba twins of each other)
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
            assert (Eb, Es) == (Eb0, Es0) and np.array_equal(x1, x0) and np.array_equal(dx, dx0)
            bf0 = f.predicted_bar_force(x, dx0) if mixed else None
            assert (bf is None) == (not mixed) and (bf0 is None or np.array_equal(bf, bf0))
            r0, data0 = f.assemble(x0, th, stiffness, bar_force=bf0)
            assert np.array_equal(r, r0)
            assert (data is None and data0 is None) if not stiffness else np.array_equal(data, data0)
            Eb2, Es2, r2, data2 = _kernels_numba.assemble_energy(
                x0, f.bars, f.L0, f.K_A, f.bar_slot, f.hinges, th, f.K_B, f.hinge_slot, f.hinge_blk, f.free_of,
                f.n_free, f.nnz, stiffness, kernels._NO_FORCE if bf0 is None else bf0)
            assert (Eb2, Es2) == f.energy(x0, th) and np.array_equal(r2, r0)
            assert np.array_equal(data2, data0 if stiffness else np.zeros(0))
    # the model's wrapper: Π as trial_energy sums it, the tangent as residual builds it after step_taken
    fast.mixed = mixed
    E1, x1, dx, (r, K, bf) = fast.trial_residual(x, d, 1.0, 0.6, stiffness=True)
    E0, x0, dx0 = fast.trial_energy(x, d, 1.0, 0.6)
    fast.step_taken(x, dx0)
    r0, K0 = fast.residual(x0, 0.6)
    assert E1 == E0 and np.array_equal(r, r0) and np.array_equal(K.data, K0.data)
    assert np.array_equal(K.indices, K0.indices) and np.array_equal(K.indptr, K0.indptr) and K.shape == K0.shape
    assert (bf is None and fast.bar_force is None) if not mixed else np.array_equal(bf, fast.bar_force)


@pytest.mark.parametrize("name", list(CASES))
def test_compiled_load_derivative_matches_numpy_reference(name):
    """∂r/∂λ from the compiled hinge kernel equals the numpy one, and equals r(x, 1) − r(x, 0): the residual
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


def test_solve_with_either_kernel_gives_the_same_rest_shape():
    p = np.zeros((7, 7), bool)
    p[3, 2:5] = True
    a = solver.solve(p, kernels="numpy")
    b = solver.solve(p, kernels="numba")
    assert a.stats["iterations"] == b.stats["iterations"]
    assert np.abs(a.nodes - b.nodes).max() < 1e-9


def test_unknown_kernel_name_is_an_error():
    with pytest.raises(ValueError, match="kernels"):
        solver.solve(np.eye(3, dtype=bool), kernels="fortran")


def test_environment_switch_falls_back_to_numpy_kernels():
    import os
    import subprocess
    import sys

    env = {**os.environ, "SNAGSTUDIO_KERNELS": "numpy"}
    code = ("import numpy as np, solver; from solver import kernels; "
            "s = solver.solve(np.eye(3, dtype=bool)); "
            "print(kernels.available(), s.stats['relative_residual'] <= 1e-8)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, env=env)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["False", "True"]
    # asking for the compiled kernels when they are switched off is an error, not a silent fallback
    code = "import numpy as np, solver; solver.solve(np.eye(3, dtype=bool), kernels='numba')"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, env=env)
    assert out.returncode != 0 and "kernels='numba'" in out.stderr and "SNAGSTUDIO_KERNELS" in out.stderr


@pytest.mark.parametrize("n", [1, 7, 189, 4000])
def test_unique_pair_keys_is_numpy_unique(n):
    """The assembler's compiled node-pair unique (two counting sorts) against np.unique."""
    from solver.kernels import unique_pair_keys

    keys = np.random.default_rng(n).integers(0, n * n, 30_000)
    uniq, inv = unique_pair_keys(keys, n)
    ref, ref_inv = np.unique(keys, return_inverse=True)
    assert np.array_equal(uniq, ref) and np.array_equal(inv, ref_inv.reshape(-1))


def test_element_slots_is_the_numpy_gather():
    """The assembler's compiled slot map against the NumPy gather it replaces."""
    from solver.kernels import element_slots

    rng = np.random.default_rng(5)
    for ne in (2, 4):
        pe = rng.integers(0, 50, 30 * ne * ne)
        pslot = rng.integers(-1, 900, (50, 3, 3))
        ref = pslot[pe.reshape(30, ne, ne)].transpose(0, 1, 3, 2, 4).reshape(-1)
        assert np.array_equal(element_slots(pe, pslot, 30, ne), ref)


@pytest.mark.parametrize("upper", [True, False])
def test_pair_slots_is_the_numpy_construction(upper):
    """The compiled CSC structure and block slots of node pairs equal the NumPy construction, with fixed DOFs."""
    from solver.assembly import free_numbering, pair_slots_numpy
    from solver.kernels import pair_slots

    rng = np.random.default_rng(2)
    n = 40
    keys = np.unique(np.concatenate([rng.integers(0, n * n, 300), np.arange(n) * (n + 1)]))  # + every diagonal pair
    if upper:
        keys = keys[keys // n >= keys % n]  # column node >= row node
    pj, pi = np.divmod(keys, n)
    _, free_of = free_numbering(3 * n, rng.choice(3 * n, 7, replace=False))
    n_free = int((free_of >= 0).sum())
    got = pair_slots(pi, pj, free_of, n_free, upper)
    ref = pair_slots_numpy(pi, pj, free_of, n_free, upper)
    for a, b in zip(got, ref):
        assert a.dtype == np.int64 and np.array_equal(a, b)
    assert (got[1] >= 0).sum() == len(got[2]) > 0


def test_block_kinds_of_hinge_slots():
    """Which node blocks of each hinge are stored (none, all, some): the compiled count against numpy, on a
    sheet whose support fixes DOFs (so blocks with some entries stored occur) and whose upper-triangle
    storage leaves half the off-diagonal blocks out."""
    weave, theta = CASES["sheet 7x7 two blocks"]
    _, _, fast = _models(weave, theta)
    slot = fast.fused.hinge_slot
    stored = (slot.reshape(-1, 4, 3, 4, 3) >= 0).sum(axis=(2, 4)).reshape(-1, 16)
    ref = np.where(stored == 0, 0, np.where(stored == 9, 1, 2))
    assert np.array_equal(fast.fused.hinge_blk, ref)
    assert set(np.unique(ref)) == {0, 1, 2}


def test_compiled_free_step_and_max_abs_diff_are_numpy_bit_for_bit():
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
    assert kernels.max_abs_diff(x, y) == float(np.max(np.abs(x - y)))
    assert kernels.max_abs_diff(pred, np.zeros(pred.shape)) == float(np.max(np.abs(pred)))
    y[3, 1] = np.nan
    assert np.isnan(kernels.max_abs_diff(x, y)) and np.isnan(kernels.max_abs_diff(y, x))


@pytest.mark.skipif(not kernels._c_assemble_available(), reason="solver._ckernels not built or SNAGSTUDIO_C_KERNELS=0")
@pytest.mark.parametrize("name", list(CASES))
def test_c_assembly_is_the_numba_one_to_roundoff(name, monkeypatch):
    """solver/_ckernels.c's residual, tangent and energies against the numba kernel's, with and without the tangent,
    with the bar forces at x and with given (mixed-tangent) ones, at λ where hinges are stressed."""
    weave, theta = CASES[name]
    _, mesh, fixed, _, asm = _prepare(weave, theta, Material(), None)
    fs = {}
    for k in ("numba", "c"):
        monkeypatch.setattr(kernels, "ASSEMBLE_KERNEL", k)
        fs[k] = kernels.FusedSystem(mesh, asm)
        assert fs[k].kernel == k
    rng = np.random.default_rng(5)
    x = mesh.X0 + rng.normal(scale=0.2, size=mesh.X0.shape)
    th = mesh.theta0 + 0.8 * (np.pi - mesh.theta0)
    force = fs["numba"].predicted_bar_force(x, rng.normal(scale=0.05, size=x.shape))
    for stiffness in (True, False):
        for bar_force in (None, force):
            r0, d0 = fs["numba"].assemble(x, th, stiffness, bar_force)
            r1, d1 = fs["c"].assemble(x, th, stiffness, bar_force)
            assert np.abs(r1 - r0).max() <= 1e-13 * np.abs(r0).max()
            if stiffness:
                assert np.abs(d1 - d0).max() <= 1e-13 * np.abs(d0).max()
            else:
                assert d0 is None and d1 is None
    Eb, Es = fs["numba"].energy(x, th)
    r0, d0, Eb0, Es0 = fs["numba"].assemble_energy(x, th, True)
    assert (Eb0, Es0) == (Eb, Es)  # (numba: the energy kernel's bits)
    r1, d1, Eb1, Es1 = fs["c"].assemble_energy(x, th, True)
    assert Eb1 == pytest.approx(Eb, rel=1e-13) and Es1 == pytest.approx(Es, rel=1e-13)
    assert np.abs(r1 - r0).max() <= 1e-13 * np.abs(r0).max() and np.abs(d1 - d0).max() <= 1e-13 * np.abs(d0).max()


def test_c_kernels_are_built_where_there_is_a_compiler():
    """`pip install -e .` compiles solver/_ckernels.c (optional: without a compiler the numba kernels run); a
    silently failed build would only cost speed, so it is caught here."""
    import shutil
    import sysconfig

    from solver import ckernels

    from pathlib import Path

    cc = (sysconfig.get_config_var("CC") or "").split()
    if not ckernels.ENABLED or not cc or shutil.which(cc[0]) is None:
        pytest.skip("C kernels turned off, or no C compiler")
    if not (Path(sysconfig.get_paths()["include"]) / "Python.h").exists():
        pytest.skip("no Python headers to build the extension against")
    assert ckernels.module() is not None, "solver._ckernels is not built: run `pip install -e .`"
    assert kernels._c_assemble_available()


@pytest.mark.skipif(not kernels._c_assemble_available(), reason="solver._ckernels not built or SNAGSTUDIO_C_KERNELS=0")
def test_c_entry_points_reject_bad_calls_clearly():
    """The extension's Python entry points check their argument count, buffers and lengths before any kernel runs."""
    from solver import ckernels

    m = ckernels.module()
    with pytest.raises(TypeError, match="assemble takes 18 arguments"):
        m.assemble(1, 2, 3)
    with pytest.raises(TypeError, match="solve_free takes 10 arguments"):
        m.solve_free()
    with pytest.raises(ValueError, match="b and x differ in length"):
        m.solve_free(1, 0, 0, 0, 0, 0, 0, 0, np.zeros(3), np.zeros(2))
    with pytest.raises(ValueError, match="are required"):
        m.assemble(0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, np.zeros((1, 3)), None, 1, None, np.zeros(1), None, None)
    weave, theta = CASES["sheet 7x7 two blocks"]
    _, mesh, fixed, _, asm = _prepare(weave, theta, Material(), None)
    f = kernels.FusedSystem(mesh, asm)
    assert f.kernel == "c"
    with pytest.raises(ValueError, match="positions"):  # (the C kernel would read out of bounds)
        f.assemble(mesh.X0[:-1], mesh.theta0)
    with pytest.raises(ValueError, match="stress-free angles"):
        f.assemble(mesh.X0, mesh.theta0[:-1])
    with pytest.raises(ValueError, match="bar forces"):
        f.assemble(mesh.X0, mesh.theta0, bar_force=np.zeros(3))
    with pytest.raises((TypeError, BufferError, ValueError)):
        m.assemble(0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, np.zeros((2, 3))[:, 0], np.zeros(1), 0, None, np.zeros(1), None, None)
