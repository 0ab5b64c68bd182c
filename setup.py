"""Build of the one compiled extension, solver._ckernels (C kernels of the solver; metadata is in pyproject.toml).

The extension is optional: where it does not build (no C compiler), the solver runs its numpy kernels and
factors with QDLDL (:mod:`solver.backend` says which backend runs).
"""

import sys

from setuptools import Extension, setup

args = ["/O2"] if sys.platform == "win32" else ["-O3"]
setup(ext_modules=[Extension("solver._ckernels", ["solver/_ckernels.c"], extra_compile_args=args, optional=True)])
