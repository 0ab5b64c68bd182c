"""backend.py
-------------
Which implementation of the hot kernels runs: ``"c"``, the compiled extensions that ``pip install`` builds
from ``solver/*.c``, or ``"numpy"``, the batched numpy formulas that are also the tests' oracle.

The choice is made in one place. Code that runs kernels takes a ``backend=`` argument (``"auto"``, ``"c"`` or
``"numpy"``) and resolves it here; ``"auto"`` is the C backend where its extension was built, else numpy.
The environment variable ``SNAGSTUDIO_BACKEND`` (``c`` or ``numpy``), read once, changes what ``"auto"``
means, e.g. to run a whole program on the numpy fallback.
"""

from __future__ import annotations

import importlib
import os

ENV = "SNAGSTUDIO_BACKEND"
CHOICES = ("auto", "c", "numpy")

_EXTENSIONS: dict[str, object] = {}
_DEFAULT: list[str] = []


def extension(name: str):
    """The compiled extension module ``solver.<name>`` (e.g. ``"_ckernels"``), or None where it was not built."""
    if name not in _EXTENSIONS:
        try:
            _EXTENSIONS[name] = importlib.import_module(f"solver.{name}")
        except ImportError:
            _EXTENSIONS[name] = None
    return _EXTENSIONS[name]


def default() -> str:
    """What ``"auto"`` means: ``SNAGSTUDIO_BACKEND`` if set, else ``"c"`` where the extension is built."""
    if not _DEFAULT:
        env = os.environ.get(ENV, "").strip().lower()
        if env not in ("", "auto", "c", "numpy"):
            raise ValueError(f"{ENV} must be 'c' or 'numpy', got {env!r}")
        if env in ("", "auto"):
            env = "c" if extension("_ckernels") is not None else "numpy"
        _DEFAULT.append(env)
    return _DEFAULT[0]


def resolve(backend: str | None = "auto") -> str:
    """``"c"`` or ``"numpy"`` for a ``backend=`` argument; ValueError for an unknown name or a C backend that
    was not built."""
    if backend is None or backend == "auto":
        backend = default()
    if backend not in ("c", "numpy"):
        raise ValueError(f"backend must be one of {CHOICES}, got {backend!r}")
    if backend == "c" and extension("_ckernels") is None:
        raise ValueError("backend='c' asked for, but the C extension solver._ckernels was not built "
                         "(pip install -e . builds it; it needs a C compiler)")
    return backend
