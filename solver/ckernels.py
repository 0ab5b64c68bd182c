"""ckernels.py
-------------
The C kernels of ``solver/_ckernels.c``: the block LDLᵀ's numeric factorization and triangular solves
(:mod:`solver.linsolve`) and the fused residual and tangent (:mod:`solver.kernels`). Each has a numba twin that
stays the fallback and the tests' oracle.

The extension is built by ``pip install -e .`` (``setup.py``; optional: where it does not build, the numba
kernels run). ``SNAGSTUDIO_C_KERNELS=0`` turns the C kernels off. Its functions take the arrays that are fixed
for a pattern as addresses (``ndarray.ctypes.data``, taken once by the caller, which keeps the arrays alive) and
the arrays of one call as buffers; each runs with the GIL released.
"""

from __future__ import annotations

import os

_MODULE: list = []  # [the extension module, or None], imported on first use

#: False when ``SNAGSTUDIO_C_KERNELS=0`` (read at import)
ENABLED = os.environ.get("SNAGSTUDIO_C_KERNELS", "1").strip() != "0"


def module():
    """The extension module ``solver._ckernels``, or None (not built, or turned off)."""
    if not _MODULE:
        mod = None
        if ENABLED:
            try:
                from . import _ckernels as mod
            except ImportError:
                mod = None
        _MODULE.append(mod)
    return _MODULE[0]


def function(name: str):
    """The C kernel ``name`` (``"factor_rows"``, ``"solve_free"``, ``"assemble"``) of :func:`module`, or None."""
    mod = module()
    return None if mod is None else getattr(mod, name, None)
