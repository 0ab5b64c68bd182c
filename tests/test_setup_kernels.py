"""The block factorization's setup passes in C (solver/numerics/blockpattern.py) against numpy versions and definitions."""

import numpy as np
import pytest
import scipy.sparse as sp

from solver import backend, morph
from solver.numerics import blockpattern
from solver.model.material import Material
from solver.model.weave import sheet

pytestmark = pytest.mark.skipif(backend.extension("_ckernels") is None, reason="solver._ckernels not built")


def _assemblers(count=12, seed=0):
    rng = np.random.default_rng(seed)
    w, mat = sheet(9, 9), Material()
    for _ in range(count):
        theta = rng.random(81) < 0.3
        morph.clear_prepared()
        yield morph.prepare_all(w, theta, mat, None)[4]


def test_block_pattern_passes_match_numpy():
    for asm in _assemblers():
        free_of = asm.free_of.astype(np.int64)
        got = blockpattern.entry_nodes(free_of, asm.indptr, asm.indices)
        want = blockpattern.entry_nodes_numpy(free_of, asm.indptr, asm.indices)
        for g, w in zip(got, want):
            assert g.dtype == w.dtype
            np.testing.assert_array_equal(g, w)
        na, nb, pr, pc = want
        n = len(free_of) // 3
        perm = blockpattern.BlockPattern._order_reference(n, na, nb)
        np.testing.assert_array_equal(blockpattern.BlockPattern._order(n, na, nb), perm)  # AMD called directly
        pinv = np.empty(n, dtype=np.int64)
        pinv[perm] = np.arange(n)
        got = blockpattern.block_pattern(n, pinv[na], pinv[nb])
        for g, w in zip(got, blockpattern.block_pattern_numpy(n, pinv[na], pinv[nb])):
            assert g.dtype == w.dtype
            np.testing.assert_array_equal(g, w)
        blk = got[2]
        for g, w in zip(blockpattern.entry_slots(pinv, na, nb, pr, pc, blk), blockpattern.entry_slots_numpy(pinv, na, nb, pr, pc, blk)):
            assert g.dtype == w.dtype
            np.testing.assert_array_equal(g, w)


def test_block_pattern_of_random_pairs_matches_numpy_and_its_definition():
    rng = np.random.default_rng(7)
    for n in (1, 5, 60):
        a, b = rng.integers(0, n, 4 * n), rng.integers(0, n, 4 * n)
        Ap, Ai, blk, diag = blockpattern.block_pattern(n, a, b)
        for g, w in zip((Ap, Ai, blk, diag), blockpattern.block_pattern_numpy(n, a, b)):
            np.testing.assert_array_equal(g, w)
        col = np.repeat(np.arange(n), np.diff(Ap))
        assert np.array_equal(Ai[diag], np.arange(n)) and np.array_equal(col[diag], np.arange(n))
        assert np.array_equal(Ai[blk], np.minimum(a, b)) and np.array_equal(col[blk], np.maximum(a, b))
        assert len(set(zip(col, Ai))) == len(Ai)  # every block once
    with pytest.raises(ValueError, match="node pairs"):
        blockpattern.block_pattern(3, np.array([0, 3]), np.array([1, 1]))


def test_node_graph_is_sorted_block_pattern():
    for asm in _assemblers(4, seed=1):
        free_of = asm.free_of.astype(np.int64)
        na, nb, _, _ = blockpattern.entry_nodes_numpy(free_of, asm.indptr, asm.indices)
        n = len(free_of) // 3
        Gp, Gi, _, _ = blockpattern.block_pattern(n, na, nb, sorted_rows=True)
        Hp, Hi, _, _ = blockpattern.block_pattern_numpy(n, na, nb)
        H = sp.csc_matrix((np.ones(len(Hi)), Hi, Hp), shape=(n, n))
        H.sort_indices()
        np.testing.assert_array_equal(Gp, H.indptr)
        np.testing.assert_array_equal(Gi, H.indices)


def _etree_reference(n: int, Ap: np.ndarray, Ai: np.ndarray):
    """Elimination tree and column counts of L by their definition: a dense symbolic elimination of the
    pattern (parent of j = the first row below j in column j of L)."""
    S = np.zeros((n, n), dtype=bool)
    col = np.repeat(np.arange(n), np.diff(Ap))
    S[Ai, col] = S[col, Ai] = True
    for k in range(n):
        rows = np.flatnonzero(S[k + 1 :, k]) + k + 1
        S[np.ix_(rows, rows)] = True
    L = np.tril(S, -1)
    counts = L.sum(axis=0)
    etree = np.array([int(np.flatnonzero(L[:, j])[0]) if counts[j] else -1 for j in range(n)])
    return etree, counts


def test_etree_counts_match_their_definition():
    rng = np.random.default_rng(3)
    for asm in _assemblers(3, seed=2):
        bp = blockpattern.BlockPattern(asm.free_of, asm.indptr, asm.indices)
        etree, Lnz = blockpattern.etree_counts(bp.Ap, bp.Ai)
        ref_tree, ref_counts = _etree_reference(bp.n, bp.Ap, bp.Ai)
        np.testing.assert_array_equal(etree, ref_tree)
        np.testing.assert_array_equal(Lnz, ref_counts)
        np.testing.assert_array_equal(bp.etree, ref_tree)
    n = 40  # and a random pattern
    a, b = rng.integers(0, n, 70), rng.integers(0, n, 70)
    Ap, Ai, _, _ = blockpattern.block_pattern(n, a, b)
    for g, w in zip(blockpattern.etree_counts(Ap, Ai), _etree_reference(n, Ap, Ai)):
        np.testing.assert_array_equal(g, w)
