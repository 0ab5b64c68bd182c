"""ckernels.py
-------------
The C kernels of ``solver/_ckernels.c`` through ctypes: the block LDLᵀ's numeric factorization
(:mod:`solver.linsolve`) and the fused residual and tangent (:mod:`solver.kernels`). Both have a numba twin
that stays the fallback and the tests' oracle.

The extension is built by ``pip install -e .`` (``setup.py``; optional: where it does not build, the numba
kernels run). ``SNAGSTUDIO_C_KERNELS=0`` turns the C kernels off. ctypes releases the GIL during the call,
which the factorization's second thread relies on.
"""

from __future__ import annotations

import ctypes
import os

_LIB: list = []  # [ctypes.CDLL or None], looked up on first use

#: False when ``SNAGSTUDIO_C_KERNELS=0`` (read at import)
ENABLED = os.environ.get("SNAGSTUDIO_C_KERNELS", "1").strip() != "0"

_P, _I = ctypes.c_void_p, ctypes.c_int64
#: argument types of the exported functions
SIGNATURES = {
    "snag_ldl_factor_rows": (_I, [_I, _I] + [_P] * 15),
    "snag_ldl_solve_free": (_I, [_I, _P, _P, _P, _P, _I, _P, _P, _I, _P, _P]),
    "snag_assemble": (None, [_P, _I, _P, _P, _P, _P, _I, _P, _P, _P, _P, _P, _P, _I, _P, _P, _P, _P]),
}


def library():
    """The loaded shared library of ``solver._ckernels``, or None (not built, cannot be loaded, or turned off)."""
    if not _LIB:
        lib = None
        if ENABLED:
            try:
                import importlib.util

                spec = importlib.util.find_spec(f"{__package__}._ckernels")
                if spec is not None and spec.origin:
                    lib = ctypes.CDLL(spec.origin)
                    for name, (res, args) in SIGNATURES.items():
                        fn = getattr(lib, name)
                        fn.restype, fn.argtypes = res, args
            except (ImportError, OSError, AttributeError):
                lib = None
        _LIB.append(lib)
    return _LIB[0]


def function(name: str):
    """The ctypes function ``name`` of :func:`library`, or None."""
    lib = library()
    return None if lib is None else getattr(lib, name)
