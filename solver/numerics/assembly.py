"""assembly.py
---------------
Global vectors and sparse matrices from per-element arrays, through one small COO structure whose
index maps (element DOFs → CSC slots, fixed DOFs dropped) are computed once per mesh topology.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from .kernels import element_slots, pair_slots, unique_pair_keys


def element_dofs(connectivity: np.ndarray) -> np.ndarray:
    """(n_elem, n_en) node indices -> (n_elem, 3 n_en) DOF indices (x, y, z per node)."""
    return (3 * connectivity[:, :, None] + np.arange(3)).reshape(len(connectivity), -1)


def free_numbering(n_dof: int, fixed_dofs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Free DOFs (n_free,) int in order, and the free index of every DOF (n_dof,) int, -1 where fixed."""
    free_mask = np.ones(n_dof, dtype=bool)
    free_mask[fixed_dofs] = False
    free = np.flatnonzero(free_mask)
    free_of = np.full(n_dof, -1, dtype=np.int64)
    free_of[free] = np.arange(len(free))
    return free, free_of


@dataclass(frozen=True)
class Assembler:
    """Sums element vectors/matrices into free-DOF vectors and CSC matrices.

    Attributes
    ----------
    n_dof : int
        All DOFs (3 per node).
    free : (n_free,) int
        Unconstrained DOFs, in order.
    dofs : list of (n_elem, n_edof) int
        DOFs of each element group (bars, hinges).
    slot : list of (n_elem * n_edof²,) int
        CSC data slot of every element-matrix entry; -1 where a row or column is fixed or, with
        ``upper``, where the entry lies below the diagonal.
    indptr, indices : CSC structure of the free-DOF matrix (its upper triangle with ``upper``).
    upper : bool
        Assemble only the upper triangle (what an LDLᵀ factorization reads).
    """

    n_dof: int
    free: np.ndarray
    free_of: np.ndarray
    dofs: list
    slot: list
    indptr: np.ndarray
    indices: np.ndarray
    upper: bool = False

    @classmethod
    def build(
        cls, n_nodes: int, groups: list[np.ndarray], fixed_dofs: np.ndarray, upper: bool = False, backend: str = "auto"
    ) -> "Assembler":
        """Index maps of a mesh from its node pairs (its oracle is ``tests/oracles.py``'s ``assembler_reference``: same result).

        Every element couples all its nodes, so the sparsity is that of the node graph with each node
        pair expanded to a 3 x 3 DOF block. Only the node pairs are sorted (one unique over
        n_elem · n_en² keys instead of n_elem · (3 n_en)²); CSC positions inside a block follow by
        counting: free DOFs keep the order of (node, component).

        Parameters
        ----------
        n_nodes : int
        groups : list of (n_elem, n_en) int
            Element connectivities (bars, hinges).
        fixed_dofs : (k,) int
        upper : bool
            Keep only the upper triangle (row <= column).
        backend : "auto", "c" or "numpy"
            Who runs the setup kernels (:mod:`solver.backend`; the same result).
        """
        n_dof = 3 * n_nodes
        free, free_of = free_numbering(n_dof, fixed_dofs)
        n_free = len(free)
        # node pairs (i row node, j column node) of every element, unique in column-major order
        pair_keys = [(c[:, None, :] * n_nodes + c[:, :, None]).reshape(-1) for c in groups]  # key j*n + i
        uniq, inv = unique_pair_keys(np.concatenate(pair_keys).astype(np.int64), n_nodes, backend=backend)
        pj, pi = np.divmod(uniq, n_nodes)
        indptr, pslot, indices = pair_slots(pi, pj, free_of, n_free, upper, backend=backend)
        # element entry (a, b) of the (3 n_en)² matrix: node pair (a // 3, b // 3), components (a % 3, b % 3)
        slot, dofs, start = [], [], 0
        for g in groups:
            ne = g.shape[1]
            n_pairs = len(g) * ne * ne
            pe = inv[start : start + n_pairs]  # [elem, row node ia, column node ib], flattened
            start += n_pairs
            # entry (a, b) with a = 3 ia + p (row), b = 3 ib + q (column): pslot[pair, p, q]
            slot.append(element_slots(pe, pslot, len(g), ne, backend=backend))
            dofs.append(element_dofs(g))
        return cls(n_dof=n_dof, free=free, free_of=free_of, dofs=dofs, slot=slot, indptr=indptr, indices=indices, upper=upper)

    @property
    def diagonal_slots(self) -> np.ndarray:
        """(n_free,) int: CSC data slot of every diagonal entry."""
        cols = np.repeat(np.arange(self.n_free), np.diff(self.indptr))
        return np.flatnonzero(self.indices == cols)

    @property
    def _valid(self) -> list:
        # positions of entries with free row and column, and their slots (cached: topology only)
        cache = self.__dict__.get("_valid_cache")
        if cache is None:
            cache = [(np.flatnonzero(s >= 0), s[s >= 0]) for s in self.slot]
            object.__setattr__(self, "_valid_cache", cache)
        return cache

    @property
    def n_free(self) -> int:
        return len(self.free)

    def derived(self, key: str, build):
        """``build()``, computed once per assembler: topology-only data that every solve of this mesh
        derives from the maps the same way (e.g. the compiled kernels' block kinds, the tangent's CSC
        pattern). The result is shared and must not be modified."""
        cache = self.__dict__.get("_derived_cache")
        if cache is None:
            cache = {}
            object.__setattr__(self, "_derived_cache", cache)
        out = cache.get(key)
        if out is None:
            out = cache[key] = build()
        return out

    def vector(self, element_vectors: list[np.ndarray]) -> np.ndarray:
        """Sum element vectors (n_elem, n_edof) per group into a (n_dof,) vector."""
        out = np.zeros(self.n_dof)
        for d, f in zip(self.dofs, element_vectors):
            out += np.bincount(d.reshape(-1), weights=f.reshape(-1), minlength=self.n_dof)
        return out

    def matrix(self, element_matrices: list[np.ndarray]) -> sp.csc_matrix:
        """Sum element matrices (n_elem, n_edof, n_edof) per group into the free-DOF CSC matrix
        (its upper triangle if ``upper``)."""
        nnz = len(self.indices)
        data = np.zeros(nnz)
        for (take, s), K in zip(self._valid, element_matrices):
            data += np.bincount(s, weights=K.reshape(-1)[take], minlength=nnz)
        return sp.csc_matrix((data, self.indices, self.indptr), shape=(self.n_free, self.n_free))


def assemble_matrix_naive(n_nodes: int, groups, element_matrices, fixed_dofs) -> np.ndarray:
    """Dense loop-over-elements assembly: the slow, obvious oracle for :meth:`Assembler.matrix`."""
    n_dof = 3 * n_nodes
    K = np.zeros((n_dof, n_dof))
    for conn, Ke in zip(groups, element_matrices):
        for e in range(len(conn)):
            d = element_dofs(conn[e : e + 1])[0]
            for a in range(len(d)):
                for b in range(len(d)):
                    K[d[a], d[b]] += Ke[e, a, b]
    free = np.setdiff1d(np.arange(n_dof), fixed_dofs)
    return K[np.ix_(free, free)]
