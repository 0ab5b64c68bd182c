"""linsolve.py
---------------
Sparse symmetric factorization of the free-DOF tangent stiffness, reused across Newton iterations.

The sparsity pattern is fixed per topology, so the fill-reducing ordering and symbolic analysis are
done once and every ``refactor`` redoes only the numeric factorization.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla


class Factor:
    """LDLᵀ factorization of the symmetric free-DOF tangent stiffness.

    Uses QDLDL (its fill-reducing ordering and symbolic analysis are done once per topology and reused by
    ``update``); falls back to SuperLU on the full matrix when QDLDL is missing or meets a zero pivot.
    """

    def __init__(self, upper_csc: sp.csc_matrix):
        self._qd = None
        self._lu = None
        self.refactor(upper_csc)

    def refactor(self, upper_csc: sp.csc_matrix) -> bool:
        self._lu = None
        try:
            import qdldl

            if self._qd is None:
                self._qd = qdldl.Solver(upper_csc, upper=True)
            else:
                self._qd.update(upper_csc, upper=True)
            self.ok = True
            return True
        except ImportError:
            pass
        except ValueError:  # zero pivot: singular in QDLDL's ordering
            self._qd = None
        full = (upper_csc + sp.triu(upper_csc, k=1, format="csc").T).tocsc()
        try:
            self._lu = spla.splu(full)
            self.ok = True
        except RuntimeError:
            self.ok = False
        return self.ok

    def solve(self, b: np.ndarray) -> np.ndarray:
        if self._lu is not None:
            return self._lu.solve(b)
        return self._qd.solve(b)
