"""Sparse factorization backends of the tangent stiffness (solver/numerics/linsolve.py)."""

from __future__ import annotations

import sys

import numpy as np
import pytest
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from solver import backend
from solver.numerics import blockpattern, linsolve
from solver.morph.stability import negative_pivots
from solver.numerics.blockpattern import BlockPattern, have_cholmod
from solver.numerics.linsolve import Factor, symmetric_full, upper_to_lower_map
from oracles import dense_solve_reference, upper_to_lower_reference

BACKENDS = ["block", "qdldl", "superlu", "auto"] + (["cholmod"] if have_cholmod() else [])
needs_cholmod = pytest.mark.skipif(not have_cholmod(), reason="scikit-sparse (CHOLMOD) not installed")


def sheet_like(m: int, seed: int, shift: float = 0.0) -> sp.csc_matrix:
    """Upper triangle of an SPD (shift=0) stiffness-like matrix: 3 DOF per node of an m x m grid,
    coupled to the 8 neighbours (like bars and hinges), minus ``shift`` I.

    Returns (3 m², 3 m²) CSC float64 with explicit zeros kept in the pattern.
    """
    rng = np.random.default_rng(seed)
    ij = np.arange(m * m).reshape(m, m)
    pairs = [(ij[:-1, :], ij[1:, :]), (ij[:, :-1], ij[:, 1:]), (ij[:-1, :-1], ij[1:, 1:]), (ij[1:, :-1], ij[:-1, 1:])]
    a = np.concatenate([p[0].ravel() for p in pairs])
    b = np.concatenate([p[1].ravel() for p in pairs])
    n = 3 * m * m
    # element stiffness B Bᵀ per edge (6 x 6 PSD) summed: SPD after a small diagonal
    B = rng.normal(size=(len(a), 6, 3))
    Ke = B @ B.transpose(0, 2, 1)
    dofs = np.concatenate([3 * a[:, None] + np.arange(3), 3 * b[:, None] + np.arange(3)], axis=1)
    r = np.repeat(dofs, 6, axis=1).ravel()
    c = np.tile(dofs, (1, 6)).ravel()
    K = sp.coo_matrix((Ke.ravel(), (r, c)), shape=(n, n)).tocsc()
    K = K + sp.identity(n, format="csc") * (0.1 - shift)
    U = sp.triu(K, format="csc")
    U.sort_indices()
    return U


def indefinite(m: int, seed: int) -> sp.csc_matrix:
    """A sheet-like matrix shifted so that it is clearly indefinite but well away from singular."""
    U = sheet_like(m, seed)
    ev = np.linalg.eigvalsh(symmetric_full(U).toarray())
    # shift to the middle of the widest gap among the 10 lowest eigenvalues: a few negative pivots
    k = int(np.argmax(np.diff(ev[:10])))
    sigma = 0.5 * (ev[k] + ev[k + 1])
    return sheet_like(m, seed, shift=sigma)


def rel_err(x, y):
    return float(np.linalg.norm(x - y) / np.linalg.norm(y))


def consecutive_nodes(U: sp.csc_matrix) -> BlockPattern:
    """Node blocks of DOFs 0-2, 3-5, ... (the last node padded with fixed DOFs)."""
    n = U.shape[0]
    free_of = np.full(3 * (-(-n // 3)), -1)
    free_of[:n] = np.arange(n)
    return BlockPattern(free_of, U.indptr, U.indices)


def make_factor(U: sp.csc_matrix, backend: str) -> Factor:
    """Factor(U, backend); the block backend gets node blocks of consecutive DOFs and must take them."""
    if backend != "block":
        return Factor(U, backend=backend)
    f = Factor(U, backend="block", nodes=consecutive_nodes(U))
    assert f.backend == "block"
    return f


def with_fixed(U: sp.csc_matrix, fixed: np.ndarray, node_order: np.ndarray) -> tuple[sp.csc_matrix, np.ndarray]:
    """The free-DOF upper triangle of U with ``fixed`` DOFs dropped and the free DOFs numbered node by
    node in ``node_order`` (components in order), and its ``free_of`` map."""
    n_nodes = U.shape[0] // 3
    free_of = np.full(3 * n_nodes, -1)
    dofs = (3 * np.asarray(node_order)[:, None] + np.arange(3)).reshape(-1)
    dofs = dofs[~np.isin(dofs, fixed)]
    free_of[dofs] = np.arange(len(dofs))
    full = symmetric_full(U)[dofs][:, dofs]
    Uf = sp.triu(full, format="csc")
    Uf.sort_indices()
    return Uf, free_of


def test_upper_to_lower_map_matches_scipy_transpose():
    U = sheet_like(5, 0)
    U.data[::7] = 0.0  # explicit zeros must stay in the pattern
    ip, ix, take = upper_to_lower_map(U)
    ref = upper_to_lower_reference(U)
    assert np.array_equal(ip, ref.indptr) and np.array_equal(ix, ref.indices)
    assert np.array_equal(U.data[take], ref.data)
    assert len(take) == U.nnz


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("kind", ["spd", "indefinite"])
def test_backend_matches_spsolve(backend, kind):
    U = sheet_like(7, 1) if kind == "spd" else indefinite(7, 1)
    b = np.random.default_rng(2).normal(size=U.shape[0])
    full = symmetric_full(U)
    x_ref = spla.spsolve(full, b)
    f = make_factor(U, backend)
    assert f.ok
    x = f.solve(b)
    assert rel_err(x, x_ref) < 1e-9
    assert rel_err(x, dense_solve_reference(U, b)) < 1e-9
    if f.backend == "cholmod":
        assert f.positive_definite is (kind == "spd")
        assert f.used == ("cholmod-llt" if kind == "spd" else "cholmod-ldlt")
    if f.backend == "block":
        assert f.used == "block" and f.positive_definite is (kind == "spd")


@pytest.mark.parametrize("backend", BACKENDS)
def test_refactor_reuses_analysis_and_follows_values(backend):
    """New values on the same pattern, switching SPD → indefinite → SPD, as Newton iterations do."""
    rng = np.random.default_rng(3)
    mats = [sheet_like(6, 4), indefinite(6, 5), sheet_like(6, 6)]
    f = make_factor(mats[0], backend)
    for U in mats:
        # same pattern, new arrays (like K.copy() for a shifted step)
        assert np.array_equal(U.indptr, mats[0].indptr) and np.array_equal(U.indices, mats[0].indices)
        assert f.refactor(U)
        b = rng.normal(size=U.shape[0])
        assert rel_err(f.solve(b), spla.spsolve(symmetric_full(U), b)) < 1e-9


@pytest.mark.parametrize("backend", BACKENDS)
def test_new_pattern_is_reanalysed(backend):
    f = make_factor(sheet_like(4, 0), backend)
    U = sheet_like(6, 1)  # bigger, different pattern
    assert f.refactor(U)
    if backend == "block":  # the node blocks given were those of the old pattern
        assert f.backend in ("qdldl", "superlu") and f.used != "block"
    b = np.ones(U.shape[0])
    assert rel_err(f.solve(b), spla.spsolve(symmetric_full(U), b)) < 1e-9


def path_laplacian(n: int) -> sp.csc_matrix:
    """Upper triangle of the path-graph Laplacian: PSD, singular (constant null vector); integer
    entries, so every elimination order meets an exactly zero last pivot."""
    d = np.full(n, 2.0)
    d[[0, -1]] = 1.0
    A = sp.diags([d, -np.ones(n - 1)], [0, 1], format="csc")
    A.sort_indices()
    return A


def grid_laplacian(m: int, seed: int) -> sp.csc_matrix:
    """Upper triangle of a randomly weighted m x m grid-graph Laplacian: singular, and elimination
    leaves a last pivot at roundoff level (of either sign) instead of an exact zero."""
    rng = np.random.default_rng(seed)
    ij = np.arange(m * m).reshape(m, m)
    a = np.concatenate([ij[:-1, :].ravel(), ij[:, :-1].ravel()])
    b = np.concatenate([ij[1:, :].ravel(), ij[:, 1:].ravel()])
    w = rng.uniform(0.5, 2.0, len(a))
    n = m * m
    W = sp.coo_matrix((w, (a, b)), shape=(n, n))
    W = W + W.T
    A = (sp.diags(np.asarray(W.sum(axis=1)).ravel()) - W).tocsc()
    U = sp.triu(A, format="csc")
    U.sort_indices()
    return U


def zero_dof(m: int) -> sp.csc_matrix:
    """A sheet-like indefinite matrix with one DOF that nothing holds (its row and column all zero,
    kept as explicit entries): singular."""
    U = indefinite(m, 7).tolil()
    k = 5
    U[k, :] = 0.0
    U[:, k] = 0.0
    U = U.tocsc()
    U = U + sp.csc_matrix(([1e-300], ([k], [k])), shape=U.shape)  # keep the diagonal slot in the pattern
    U.data[U.data == 1e-300] = 0.0
    return U


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize(
    "make",
    [lambda: path_laplacian(40), lambda: zero_dof(5)] + [lambda s=s: grid_laplacian(12, s) for s in range(4)],
    ids=["path-laplacian", "zero-dof"] + [f"grid-laplacian-{s}" for s in range(4)],
)
def test_singular_gives_ok_false_never_nan(backend, make, request):
    U = make()
    f = make_factor(U, backend)
    if f.backend == "qdldl" and f.ok:
        # QDLDL exposes its pivots only through an O(nnz L) copy (60 ms at 10k DOF), so it flags exact
        # zero pivots only; a roundoff-level one passes, and must then still give finite numbers
        assert "grid" in request.node.callspec.id
        assert np.all(np.isfinite(f.solve(np.ones(U.shape[0]))))
        return
    assert f.ok is False and f.used == ""
    if f.backend == "cholmod":
        assert f.positive_definite is False
    with pytest.raises(ValueError, match="singular"):
        f.solve(np.ones(U.shape[0]))
    # and it recovers on a good matrix of the same pattern
    good = U.copy()
    good.data = good.data + np.where(U.indices == np.repeat(np.arange(U.shape[0]), np.diff(U.indptr)), 1.0, 0.0)
    assert f.refactor(good)
    x = f.solve(np.ones(U.shape[0]))
    assert np.all(np.isfinite(x))
    assert rel_err(x, spla.spsolve(symmetric_full(good), np.ones(U.shape[0]))) < 1e-8


def test_bad_input_is_rejected_clearly():
    U = sheet_like(3, 0)
    with pytest.raises(ValueError, match="unknown linear-solver backend 'mumps'"):
        Factor(U, backend="mumps")
    with pytest.raises(ValueError, match="CSC"):
        Factor(U.tocsr())
    with pytest.raises(ValueError, match="square"):
        Factor(sp.csc_matrix(np.ones((3, 4))))
    with pytest.raises(ValueError, match="shape"):
        Factor(U).solve(np.ones(U.shape[0] + 1))


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("value", [np.nan, np.inf, -np.inf])
def test_non_finite_entry_is_named_and_keeps_the_factorization(backend, value):
    U = sheet_like(3, 0)
    f = make_factor(U, backend)
    b = np.ones(U.shape[0])
    x0 = f.solve(b)
    for entry in (10, len(U.data) - 1):  # (the block backend finds it while copying the values in)
        bad = U.copy()
        bad.data[entry] = value
        col = int(np.searchsorted(U.indptr, entry, side="right") - 1)
        with pytest.raises(ValueError, match=f"row {U.indices[entry]}, column {col}"):
            f.refactor(bad)
        assert f.ok  # the previous factorization is still there
        assert np.array_equal(f.solve(b), x0)
    assert rel_err(x0, spla.spsolve(symmetric_full(U), b)) < 1e-9


def test_auto_picks_by_size_and_falls_back_when_cholmod_missing(monkeypatch):
    small, big = sheet_like(3, 0), sheet_like(6, 0)
    monkeypatch.setattr(linsolve, "CHOLMOD_MIN_DOF", 100)
    assert Factor(small).backend == "qdldl"  # 27 DOF
    assert Factor(big).backend == ("cholmod" if have_cholmod() else "qdldl")  # 108 DOF
    monkeypatch.setitem(sys.modules, "sksparse", None)  # as if scikit-sparse were not installed
    monkeypatch.setitem(sys.modules, "sksparse.cholmod", None)
    f = Factor(big, backend="cholmod")
    assert f.backend == "qdldl" and f.ok
    monkeypatch.setitem(sys.modules, "qdldl", None)
    f = Factor(big, backend="cholmod")
    assert f.backend == "superlu" and f.ok
    b = np.ones(big.shape[0])
    assert rel_err(f.solve(b), spla.spsolve(symmetric_full(big), b)) < 1e-9


@pytest.fixture(scope="module")
def sheet_stiffness():
    """Free-DOF tangent stiffness of a real 13x13 several-blocks sheet (~1.5k DOF) at λ = 0.3."""
    from solver.model.material import Material
    from solver.morph import SelfMorphing, prepare
    from solver.model.weave import sheet

    M = 13
    p = np.zeros((M, M), dtype=bool)
    p[5:8, 5:8] = True
    p[2, 3:6] = True
    w = sheet(M, M)
    _, mesh, fixed, _, asm = prepare(w, w.pattern_to_theta(p), Material(), None)
    m = SelfMorphing(mesh, fixed, asm)
    r, K = m.residual(mesh.X0.copy(), 0.3)
    return K, r, BlockPattern(asm.free_of, asm.indptr, asm.indices)


@pytest.mark.parametrize("backend", BACKENDS)
def test_real_sheet_newton_step(backend, sheet_stiffness):
    """On a real sheet every backend gives the Newton step SuperLU gives, and it descends."""
    K, r, nodes = sheet_stiffness
    f = Factor(K, backend=backend, nodes=nodes if backend == "block" else None)
    assert f.ok and (f.backend == "block") == (backend == "block")
    d = -f.solve(r)
    d_ref = -spla.spsolve(symmetric_full(K), r)
    assert rel_err(d, d_ref) < 1e-7
    # and K shifted into indefiniteness (as past a limit point) still solves, via LDLᵀ with CHOLMOD
    Ks = K.copy()
    diag = np.flatnonzero(Ks.indices == np.repeat(np.arange(K.shape[0]), np.diff(K.indptr)))
    Ks.data[diag] -= 0.3 * np.median(Ks.data[diag])
    assert f.refactor(Ks)
    x = f.solve(r)
    full = symmetric_full(Ks)
    assert np.linalg.norm(full @ x - r) < 1e-8 * np.linalg.norm(r) * np.linalg.cond(full.toarray(), 1) ** 0.5 + 1e-12
    if f.backend in ("cholmod", "block"):
        assert f.positive_definite is False


def square_and_strip() -> np.ndarray:
    """A 9 x 9 pattern with a 3 x 3 block and a 1 x 3 strip."""
    p = np.zeros((9, 9), dtype=bool)
    p[3:6, 3:6] = True
    p[1, 2:5] = True
    return p


def spy_on_refactor(monkeypatch) -> list:
    """A list that gets ``Factor.used`` after every refactor from now on."""
    used = []
    orig = linsolve.Factor.refactor

    def spy(self, K):
        ok = orig(self, K)
        used.append(self.used)
        return ok

    monkeypatch.setattr(linsolve.Factor, "refactor", spy)
    return used


@needs_cholmod
def test_solver_gives_same_rest_shape_with_cholmod(monkeypatch):
    """solver.solve on a 9x9 sheet with CHOLMOD forced (threshold 0) lands where it lands with QDLDL."""
    import solver

    p = square_and_strip()
    used = spy_on_refactor(monkeypatch)
    monkeypatch.setattr(linsolve, "have_block", lambda: False)  # the size-based choice
    monkeypatch.setattr(linsolve, "CHOLMOD_MIN_DOF", 10**9)
    # (final: both report definiteness, so both take the mixed tangent; to final's tolerance they meet)
    ref = solver.solve(p, preset="final")
    assert set(used) == {"qdldl"} and ref.stats["mixed_off"] is None
    used.clear()
    monkeypatch.setattr(linsolve, "CHOLMOD_MIN_DOF", 0)
    rs = solver.solve(p, preset="final")
    assert used and set(used) <= {"cholmod-llt", "cholmod-ldlt"}
    assert np.max(np.abs(rs.nodes - ref.nodes)) < 1e-6 * np.ptp(ref.nodes)
    assert abs(rs.energy - ref.energy) <= 1e-8 * abs(ref.energy)


# ---------------------------------------------------------------------------- node-block LDLᵀ
@pytest.mark.parametrize("kind", ["spd", "indefinite"])
def test_block_with_fixed_dofs_and_any_node_order(kind):
    """Free DOFs numbered node by node in a random order, one node fully fixed and two partly (as the
    3-2-1 support leaves them): the block factorization solves like a dense solve and like QDLDL."""
    U = sheet_like(6, 8) if kind == "spd" else indefinite(6, 8)
    order = np.random.default_rng(9).permutation(36)
    Uf, free_of = with_fixed(U, np.array([0, 1, 2, 4, 5, 20]), order)
    nodes = BlockPattern(free_of, Uf.indptr, Uf.indices)
    f = Factor(Uf, nodes=nodes)
    assert f.backend == "block" and f.used == "block"
    assert f.positive_definite is (kind == "spd")
    b = np.random.default_rng(10).normal(size=Uf.shape[0])
    assert rel_err(f.solve(b), dense_solve_reference(Uf, b)) < 1e-10
    assert rel_err(f.solve(b), Factor(Uf, backend="qdldl").solve(b)) < 1e-10


@pytest.mark.parametrize("backend", BACKENDS)
def test_solve_finite_is_solve_or_none(backend):
    """solve_finite (the Newton loop's: the block backend checks finiteness in its compiled gather pass)
    gives solve's solution bit for bit, and None where that solution holds inf or NaN."""
    U = sheet_like(5, 3)
    f = make_factor(U, backend)
    b = np.random.default_rng(4).normal(size=U.shape[0])
    x = f.solve_finite(b)
    assert x is not None and np.array_equal(x, f.solve(b))
    assert np.array_equal(f.solve_finite(b, negate=True), -f.solve(b))
    for bad in (np.inf, np.nan):
        b2 = b.copy()
        b2[7] = bad
        assert not np.all(np.isfinite(f.solve(b2)))
        assert f.solve_finite(b2) is None and f.solve_finite(b2, negate=True) is None
    with pytest.raises(ValueError, match="shape"):
        f.solve_finite(b[:-1])


@pytest.mark.parametrize("backend", ["block", "qdldl"])
def test_inertia_flag_follows_the_eigenvalues(backend):
    for seed in range(4):
        U = indefinite(5, seed) if seed % 2 else sheet_like(5, seed)
        f = make_factor(U, backend)
        assert f.used == backend
        w = np.linalg.eigvalsh(symmetric_full(U).toarray())
        assert f.positive_definite is bool(w.min() > 0)
        assert negative_pivots(f) == int(np.sum(w < 0))


def test_block_zero_pivot_block_falls_back_to_superlu():
    """K = [[0, I], [I, 0]] (two nodes) is nonsingular, but every block elimination order meets a zero
    pivot block: the refactor goes on with SuperLU, which pivots."""
    A = np.zeros((6, 6))
    A[:3, 3:] = A[3:, :3] = np.eye(3)
    U = sp.triu(sp.csc_matrix(A), format="csc")
    U = U + sp.csc_matrix((np.full(6, 1e-300), (np.arange(6), np.arange(6))), shape=(6, 6))  # diagonal slots
    U.data[U.data == 1e-300] = 0.0
    f = make_factor(U, "block")
    assert f.ok and f.used == "superlu"
    b = np.arange(1.0, 7.0)
    assert rel_err(f.solve(b), np.linalg.solve(A, b)) < 1e-12


def test_block_pattern_rejects_bad_node_maps():
    U = sheet_like(3, 0)
    with pytest.raises(ValueError, match="3 DOFs per node"):
        BlockPattern(np.arange(26), U.indptr, U.indices)
    dup = np.arange(27)
    dup[5] = 4
    with pytest.raises(ValueError, match="27 free DOFs"):
        BlockPattern(dup, U.indptr, U.indices)
    with pytest.raises(ValueError, match="BlockPattern"):
        Factor(U, nodes=np.arange(27))


def test_block_unavailable_falls_back_by_size(monkeypatch):
    U = sheet_like(3, 0)
    nodes = consecutive_nodes(U)
    assert Factor(U, nodes=nodes).backend == "block"
    monkeypatch.setattr(linsolve, "have_block", lambda: False)
    f = Factor(U, nodes=nodes)
    assert f.backend == "qdldl" and f.ok
    assert Factor(U, backend="block").backend == "qdldl"  # no node structure given


def test_solver_gives_same_rest_shape_with_block_and_qdldl(monkeypatch):
    """solver.solve uses the block factorization by default and lands where QDLDL lands. Both report
    definiteness (the inertia of D), so with the plain tangent and with the default mixed one the two take the
    same factorizations and differ by rounding only."""
    import solver
    from solver import morph

    p = square_and_strip()
    used = spy_on_refactor(monkeypatch)
    plain = dict(mixed=False, **morph.PLAIN_STEPS)
    rs_plain = solver.solve(p, **plain)
    rs = solver.solve(p)
    assert set(used) == {"block"} and rs.stats["mixed_off"] is None and rs_plain.stats["mixed_off"] is None
    used.clear()
    morph.clear_prepared()
    ref_plain = solver.solve(p, backend="numpy", **plain)  # (numpy: QDLDL factors)
    ref = solver.solve(p, backend="numpy")
    assert set(used) == {"qdldl"} and ref.stats["mixed_off"] is None
    assert rs_plain.stats["factorizations"] == ref_plain.stats["factorizations"]
    assert np.max(np.abs(rs_plain.nodes - ref_plain.nodes)) < 1e-9 * np.ptp(ref.nodes)
    assert rs.stats["factorizations"] == ref.stats["factorizations"] < ref_plain.stats["factorizations"]
    assert np.max(np.abs(rs.nodes - ref.nodes)) < 1e-9 * np.ptp(ref.nodes)
    morph.clear_prepared()


@needs_cholmod
@pytest.mark.parametrize("kind", ["spd", "indefinite"])
def test_block_with_nested_dissection_order(monkeypatch, kind):
    """Big sheets order the node graph by CHOLMOD's nested dissection: still a permutation, still the solve."""
    monkeypatch.setattr(blockpattern, "BLOCK_ND_MIN_NODES", 0)
    U = sheet_like(8, 11) if kind == "spd" else indefinite(8, 11)
    nodes = consecutive_nodes(U)
    assert np.array_equal(np.sort(nodes.perm), np.arange(64))
    monkeypatch.setattr(blockpattern, "BLOCK_ND_MIN_NODES", 10**9)
    assert not np.array_equal(nodes.perm, consecutive_nodes(U).perm)  # another order than AMD's
    f = Factor(U, nodes=nodes)
    assert f.used == "block"
    b = np.random.default_rng(12).normal(size=U.shape[0])
    assert rel_err(f.solve(b), dense_solve_reference(U, b)) < 1e-10


# ---------------------------------------------------------------------------- two-thread block factorization
def test_subtree_split_of_small_trees():
    from solver.numerics.blockpattern import subtree_split

    # 0, 1 -> 2; 3, 4 -> 5; 2, 5 -> 6 (the lowest node of the top separator); 6 -> 7 (root)
    assert subtree_split(np.array([2, 2, 6, 5, 5, 6, 7, -1])) == (3, 6)
    # three subtrees below the separator: the first cut of the best balance
    assert subtree_split(np.array([1, 6, 3, 6, 5, 6, 7, -1])) == (2, 6)
    assert subtree_split(np.array([1, 2, 3, -1])) is None  # a path: nothing to split
    assert subtree_split(np.array([2, 2, -1, 4, -1])) == (3, 5)  # two trees, no tail


def _split_oracle(etree):
    """Every (s, e) checked by its definition: no node before s has its parent in [s, e)."""
    n = len(etree)
    best = (0, None)
    for s in range(1, n):
        e = s
        while e < n and not np.any((etree[:s] >= s) & (etree[:s] <= e)):
            e += 1
        if min(s, e - s) > best[0]:
            best = (min(s, e - s), (s, e))
    return best


def test_subtree_split_matches_its_definition_on_random_trees():
    from solver.numerics.blockpattern import subtree_split

    rng = np.random.default_rng(17)
    for _ in range(200):
        n = int(rng.integers(2, 30))
        etree = np.array([int(rng.integers(k + 1, n + 1)) if k < n - 1 else n for k in range(n)])
        etree[etree == n] = -1  # (a parent after its child, or a root)
        run, split = _split_oracle(etree)
        got = subtree_split(etree, min_share=0.0)
        assert got == split if split is not None else got is None, (etree, got, split)


@needs_cholmod
@pytest.mark.parametrize("kind", ["spd", "indefinite"])
def test_block_factor_on_two_threads_is_bit_for_bit_the_sequential_one(monkeypatch, kind):
    monkeypatch.setattr(blockpattern, "BLOCK_ND_MIN_NODES", 0)
    monkeypatch.setattr(blockpattern, "BLOCK_THREADS_MIN_NODES", 0)
    U = sheet_like(12, 13) if kind == "spd" else indefinite(12, 13)
    nodes = consecutive_nodes(U)
    assert nodes.split is not None
    s, e = nodes.split
    assert 0.3 < s / e < 0.7  # nested dissection: two halves of about the same size
    b = np.random.default_rng(14).normal(size=U.shape[0])
    out = {}
    for threads in (1, 2):
        f = Factor(U, nodes=nodes, threads=threads)
        f.refactor(U)  # twice: the work arrays are clean after each
        out[threads] = (f._blk["Lx"].copy(), f._blk["Dinv"].copy(), f.solve(b), f.positive_definite)
    np.testing.assert_array_equal(out[1][0], out[2][0])
    np.testing.assert_array_equal(out[1][1], out[2][1])
    np.testing.assert_array_equal(out[1][2], out[2][2])
    assert out[1][3] is out[2][3] is (kind == "spd")
    assert rel_err(out[2][2], dense_solve_reference(U, b)) < 1e-10


@needs_cholmod
def test_block_factor_on_two_threads_recovers_from_a_zero_pivot_in_one_half(monkeypatch):
    monkeypatch.setattr(blockpattern, "BLOCK_ND_MIN_NODES", 0)
    monkeypatch.setattr(blockpattern, "BLOCK_THREADS_MIN_NODES", 0)
    U = sheet_like(12, 15)
    nodes = consecutive_nodes(U)
    s, e = nodes.split
    # zero one node of the second half entirely (its rows and columns): an exactly singular pivot block there
    node = int(nodes.perm[s + 2])
    bad = U.copy()
    cols = np.repeat(np.arange(U.shape[0]), np.diff(U.indptr))
    hit = (U.indices // 3 == node) | (cols // 3 == node)
    bad.data[hit] = 0.0
    f = Factor(U, nodes=nodes, threads=2)
    f.refactor(bad)
    assert not (f.ok and f.used == "block")  # the block factorization gave up (SuperLU's verdict follows)
    assert f.refactor(U) and f.used == "block"  # and the next refactor is clean
    b = np.random.default_rng(16).normal(size=U.shape[0])
    assert rel_err(f.solve(b), dense_solve_reference(U, b)) < 1e-10


def test_ldl_threads_setting_is_read_from_the_environment(monkeypatch):
    from solver import backend

    monkeypatch.setenv("SNAGSTUDIO_LDL_THREADS", "1")
    assert backend._threads_from_environment() == 1
    monkeypatch.setenv("SNAGSTUDIO_LDL_THREADS", "two")
    with pytest.raises(ValueError, match="SNAGSTUDIO_LDL_THREADS"):
        backend._threads_from_environment()
    monkeypatch.delenv("SNAGSTUDIO_LDL_THREADS")
    assert backend._threads_from_environment() in (1, 2)
    with pytest.raises(ValueError, match="threads"):
        Factor(sheet_like(3, 0), threads=0)
    assert Factor(sheet_like(3, 0), threads=1).threads == 1


def test_ga_workers_factor_on_one_thread():
    from solver import backend
    from solver.design import executors

    try:
        backend.set_default_threads(2)
        assert Factor(sheet_like(3, 0)).threads == 2
        executors._one_thread_per_worker()
        assert backend.threads() == 1 and Factor(sheet_like(3, 0)).threads == 1
        assert Factor(sheet_like(3, 0), threads=2).threads == 2  # (an argument overrides the default)
    finally:
        backend.set_default_threads(None)


# ---------------------------------------------------------------------------------------------- C kernels
needs_c = pytest.mark.skipif(backend.extension("_ckernels") is None, reason="solver._ckernels not built")


def block_ldl_dense_reference(U: sp.csc_matrix, nodes: BlockPattern):
    """Dense numpy block LDLᵀ of the node-permuted matrix that the block factorization works on (fixed DOFs: 1 on
    the diagonal): (L (n, n, 3, 3) strictly block-lower, D (n, 3, 3)), right-looking, no pivoting across blocks."""
    n = nodes.n
    A = np.zeros((3 * n, 3 * n))
    full = symmetric_full(U).toarray()
    A[np.ix_(nodes.pos, nodes.pos)] = full
    fixed = np.setdiff1d(np.arange(3 * n), nodes.pos)
    A[fixed, fixed] = 1.0
    S = A.reshape(n, 3, n, 3).transpose(0, 2, 1, 3).copy()  # S[i, j] = block (i, j)
    L = np.zeros((n, n, 3, 3))
    D = np.zeros((n, 3, 3))
    for k in range(n):
        D[k] = S[k, k]
        Lk = S[k + 1 :, k] @ np.linalg.inv(D[k])  # (n - k - 1, 3, 3)
        L[k + 1 :, k] = Lk
        S[k + 1 :, k + 1 :] -= np.einsum("iab,bc,jdc->ijad", Lk, D[k], Lk)
    return L, D


@needs_c
@pytest.mark.parametrize("kind", ["spd", "indefinite", "fixed"])
@pytest.mark.parametrize("threads", [1, 2])
def test_c_block_factor_is_the_dense_numpy_block_ldlt(monkeypatch, kind, threads):
    """The C factorization's L, D⁻¹ and inertia against a dense numpy block LDLᵀ of the same permuted matrix, on
    one thread and on two (a split of the elimination tree): L's blocks outside the symbolic pattern (Lp, Li)
    are zero, those inside match to roundoff, ``_blk["Dinv"]`` holds the inverse pivot blocks."""
    if threads == 2:
        monkeypatch.setattr(blockpattern, "BLOCK_ND_MIN_NODES", 0 if have_cholmod() else 10**9)
        monkeypatch.setattr(blockpattern, "BLOCK_THREADS_MIN_NODES", 0)
    U = indefinite(10, 21) if kind == "indefinite" else sheet_like(10, 21)
    if kind == "fixed":
        U, free_of = with_fixed(U, np.array([0, 1, 2, 4, 5, 20]), np.random.default_rng(22).permutation(100))
        nodes = BlockPattern(free_of, U.indptr, U.indices)
    else:
        nodes = consecutive_nodes(U)
    f = Factor(U, nodes=nodes, threads=threads)
    f.refactor(U)  # twice: the work arrays are clean after each
    assert f.used == "block" and f.kernel == "c" and f.threads == threads
    L, D = block_ldl_dense_reference(U, nodes)
    Dinv = f._blk["Dinv"]
    assert Dinv.shape == (nodes.n, 3, 3) and Dinv.dtype == np.float64
    assert np.abs(Dinv - np.linalg.inv(D)).max() <= 1e-10 * np.abs(np.linalg.inv(D)).max()
    got = np.zeros_like(L)
    for c in range(nodes.n):
        q = slice(nodes.Lp[c], nodes.Lp[c + 1])
        got[f._blk["Li"][q], c] = f._blk["Lx"][q]
    assert np.abs(got - L).max() <= 1e-10 * np.abs(L).max()
    pd = all(np.all(np.linalg.eigvalsh(0.5 * (Dk + Dk.T)) > 0) for Dk in D)
    assert f.positive_definite is pd is (kind != "indefinite")
    b = np.random.default_rng(23).normal(size=U.shape[0])
    assert rel_err(f.solve(b), dense_solve_reference(U, b)) < 1e-10


@needs_c
def test_c_kernel_meets_an_exactly_singular_pivot_block_and_recovers():
    """A node whose rows and columns are zero: the block factorization gives up there (SuperLU's verdict
    follows), and the next refactor starts on clean work arrays."""
    U = sheet_like(6, 30)
    nodes = consecutive_nodes(U)
    bad = U.copy()
    cols = np.repeat(np.arange(U.shape[0]), np.diff(U.indptr))
    bad.data[(U.indices // 3 == 7) | (cols // 3 == 7)] = 0.0
    b = np.random.default_rng(31).normal(size=U.shape[0])
    f = Factor(U, nodes=nodes)
    f.refactor(bad)
    assert not (f.ok and f.used == "block")
    assert f.refactor(U) and f.used == "block"
    assert rel_err(f.solve(b), dense_solve_reference(U, b)) < 1e-10


@needs_c
@pytest.mark.parametrize("negate", [False, True])
def test_c_solve_finds_non_finite_solutions(negate):
    """The C triangular solves (snag_ldl_solve_free) against a dense solve: −x with negate, a non-contiguous
    right-hand side, and None from solve_finite where the solution holds NaN or inf."""
    U, free_of = with_fixed(sheet_like(7, 40), np.array([0, 1, 2, 4, 5, 20]), np.random.default_rng(41).permutation(49))
    nodes = BlockPattern(free_of, U.indptr, U.indices)
    b = np.random.default_rng(42).normal(size=U.shape[0])
    fc = Factor(U, nodes=nodes)
    assert fc.used == "block"
    xc = fc.solve_finite(b, negate=negate)
    assert rel_err(xc, (-1 if negate else 1) * dense_solve_reference(U, b)) < 1e-10
    assert np.array_equal(fc.solve(b[::-1].copy()[::-1]), fc.solve(b))
    for bad in (np.inf, np.nan):
        b2 = b.copy()
        b2[5] = bad
        assert fc.solve_finite(b2, negate=negate) is None


@needs_c
def test_scatter_is_the_numpy_assignment_and_finds_non_finite_values():
    """The values' copy into the node blocks (C scatter) against numpy's Ab.flat[dst] = data, mirrors included."""
    U, free_of = with_fixed(sheet_like(5, 3), np.array([0, 1, 2, 7]), np.random.default_rng(4).permutation(25))
    nodes = BlockPattern(free_of, U.indptr, U.indices)
    f = Factor(U, nodes=nodes)
    ref = np.zeros((nodes.nA, 3, 3))
    ref.reshape(-1)[nodes.ones] = 1.0
    ref.reshape(-1)[nodes.dst] = U.data
    sym = nodes.dst_sym >= 0
    ref.reshape(-1)[nodes.dst_sym[sym]] = U.data[sym]
    np.testing.assert_array_equal(f._blk["Ab"], ref)
    fn, fixed = f._scatter
    bad = U.data.copy()
    bad[17] = np.nan
    assert fn(*fixed, bad) == 17 and fn(*fixed, U.data) == -1
    with pytest.raises(ValueError, match="wrong length"):
        fn(*fixed, U.data[:-1])
