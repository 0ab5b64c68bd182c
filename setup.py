"""Build of the compiled extensions: solver._ckernels (C kernels of the solver) and solver._cgeometry (C kernels
of deviation and registration); metadata is in pyproject.toml.

The extensions are optional: where one does not build (no C compiler), the code falls back to its numpy
kernels and the solver factors with QDLDL (:mod:`solver.backend` says which backend runs). solver._cgeometry
gives the same bits as its plain Python reference only without fused multiply-adds, hence -ffp-contract=off
(MSVC does not contract by default).
"""

import sys

from setuptools import Extension, setup

args = ["/O2"] if sys.platform == "win32" else ["-O3"]
geometry_args = args if sys.platform == "win32" else args + ["-ffp-contract=off"]
setup(
    ext_modules=[
        Extension("solver._ckernels", ["solver/_ckernels.c"], extra_compile_args=args, optional=True),
        Extension("solver._cgeometry", ["solver/_cgeometry.c"], extra_compile_args=geometry_args, optional=True),
    ]
)
