"""graph.py
------------
Connected components of an undirected graph, the one graph routine the model needs (snag blocks are the
4-connected components of marked cells; a snag's top slots are grouped by the walls that join them).

C union-find from the compiled extension (:mod:`solver.backend` chooses), or SciPy's
``connected_components``; both number the components by their smallest vertex, so the result is the same.
"""

from __future__ import annotations

import numpy as np

from .. import backend as _backend

__all__ = ["components", "components_scipy"]


def components_scipy(n: int, s0: np.ndarray, s1: np.ndarray) -> tuple[int, np.ndarray]:
    """SciPy version of :func:`components` (the fallback and its test oracle)."""
    # (imported here: where the C extension runs, a solve never needs scipy.sparse.csgraph)
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    g = coo_matrix((np.ones(len(s0)), (s0, s1)), shape=(n, n))
    m, labels = connected_components(g, directed=False)
    return int(m), labels


def components(n: int, s0: np.ndarray, s1: np.ndarray, backend: str = "auto") -> tuple[int, np.ndarray]:
    """Connected components of the undirected graph on ``n`` vertices with edges (s0[e], s1[e]) (int arrays):
    their number and the label (n,) of every vertex, numbered by smallest vertex as
    ``scipy.sparse.csgraph.connected_components`` numbers them (C union-find, or SciPy; same result)."""
    c = _backend.extension("_ckernels") if _backend.resolve(backend) == "c" else None
    if c is None:
        return components_scipy(n, s0, s1)
    s0 = np.ascontiguousarray(s0, dtype=np.int64).reshape(-1)
    s1 = np.ascontiguousarray(s1, dtype=np.int64).reshape(-1)
    if len(s0) != len(s1) or (len(s0) and (min(s0.min(), s1.min()) < 0 or max(s0.max(), s1.max()) >= n)):
        raise ValueError(f"components: edges must join vertices in [0, {n})")
    labels = np.empty(n, dtype=np.int64)
    return int(c.components(int(n), s0, s1, labels)), labels
