"""Compiled setup paths (per-design topology work) against their numpy/SciPy references."""

import numpy as np
import pytest

from solver import kernels, linsolve, morph
from solver.material import Material
from solver.weave import sheet

pytestmark = pytest.mark.skipif(not kernels.available(), reason="numba not available")


@pytest.mark.parametrize("seed", range(20))
def test_components_match_scipy(seed):
    rng = np.random.default_rng(seed)
    n = int(rng.integers(1, 300))
    m = int(rng.integers(0, 2 * n))
    s0, s1 = rng.integers(0, n, m), rng.integers(0, n, m)
    got_m, got = kernels.components(n, s0, s1)
    want_m, want = kernels.components_scipy(n, s0, s1)
    assert got_m == want_m
    np.testing.assert_array_equal(got, want)


def _assemblers(count=12, seed=0):
    rng = np.random.default_rng(seed)
    w, mat = sheet(9, 9), Material()
    for _ in range(count):
        theta = rng.random(81) < 0.3
        morph._PREPARED.clear()
        yield morph._prepare_all(w, theta, mat, None)[4]


def test_block_pattern_passes_match_numpy():
    k = linsolve._ldl()
    for asm in _assemblers():
        free_of = asm.free_of.astype(np.int64)
        got = k.entry_nodes(free_of, asm.indptr.astype(np.int64), asm.indices.astype(np.int64))
        want = linsolve.entry_nodes_numpy(free_of, asm.indptr, asm.indices)
        for g, w in zip(got, want):
            assert g.dtype == w.dtype
            np.testing.assert_array_equal(g, w)
        na, nb, pr, pc = want
        n = len(free_of) // 3
        perm = linsolve.BlockPattern._order_reference(n, na, nb)
        np.testing.assert_array_equal(linsolve.BlockPattern._order(n, na, nb), perm)  # AMD called directly
        pinv = np.empty(n, dtype=np.int64)
        pinv[perm] = np.arange(n)
        _, _, blk, _ = k.block_pattern(n, pinv[na], pinv[nb])
        for g, w in zip(k.entry_slots(pinv, na, nb, pr, pc, blk), linsolve.entry_slots_numpy(pinv, na, nb, pr, pc, blk)):
            assert g.dtype == w.dtype
            np.testing.assert_array_equal(g, w)


def test_node_graph_is_sorted_block_pattern():
    import scipy.sparse as sp

    k = linsolve._ldl()
    for asm in _assemblers(4, seed=1):
        free_of = asm.free_of.astype(np.int64)
        na, nb, _, _ = linsolve.entry_nodes_numpy(free_of, asm.indptr, asm.indices)
        n = len(free_of) // 3
        Gp, Gi = k.node_graph(n, na, nb)
        Hp, Hi, _, _ = k.block_pattern(n, na, nb)
        H = sp.csc_matrix((np.ones(len(Hi)), Hi, Hp), shape=(n, n))
        H.sort_indices()
        np.testing.assert_array_equal(Gp, H.indptr)
        np.testing.assert_array_equal(Gi, H.indices)


def test_unique_pair_keys_match_numpy():
    rng = np.random.default_rng(3)
    for n in (1, 7, 273):
        keys = rng.integers(0, n * n, 5000).astype(np.int64)
        uniq, inv = kernels.unique_pair_keys(keys, n)
        u2, i2 = np.unique(keys, return_inverse=True)
        np.testing.assert_array_equal(uniq, u2)
        np.testing.assert_array_equal(inv, i2.reshape(-1))
