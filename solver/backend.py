"""backend.py
-------------
Which implementation of the hot kernels runs: ``"c"``, the compiled extensions that ``pip install`` builds
from ``solver/*.c``, or ``"numpy"``, the batched numpy formulas that are also the tests' oracle.

The choice is made in one place. Code that runs kernels takes a ``backend=`` argument (``"auto"``, ``"c"`` or
``"numpy"``) and resolves it here; ``"auto"`` is the C backend where its extension was built, else numpy.
The environment variable ``SNAGSTUDIO_BACKEND`` (``c`` or ``numpy``), read once, changes what ``"auto"``
means, e.g. to run a whole program on the numpy fallback.

The geometry kernels (``solver/_cgeometry.c``) are chosen the same way, by :func:`geometry_backend`.

The thread count of the block factorization is chosen here too (:func:`threads`): a ``threads=`` argument of
:class:`solver.numerics.linsolve.Factor`, else the process default, which is ``SNAGSTUDIO_LDL_THREADS`` (read once) or 2
where the process may use two cores; a process of many workers sets it to 1 with :func:`set_default_threads`.
"""

from __future__ import annotations

import importlib
import os

ENV = "SNAGSTUDIO_BACKEND"
THREADS_ENV = "SNAGSTUDIO_LDL_THREADS"
CHOICES = ("auto", "c", "numpy")

_EXTENSIONS: dict[str, object] = {}
_DEFAULT: list[str] = []
_THREADS: list[int] = []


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
    if backend == "numba":
        raise ValueError(
            f"backend 'numba' is gone: the compiled kernels are the C extension's, backend='c' (or 'auto'); choose from {CHOICES}"
        )
    if backend not in ("c", "numpy"):
        raise ValueError(f"backend must be one of {CHOICES}, got {backend!r}")
    if backend == "c" and extension("_ckernels") is None:
        raise ValueError(
            "backend='c' asked for, but the C extension solver._ckernels was not built (pip install -e . builds it; it needs a C compiler)"
        )
    return backend


def _threads_from_environment() -> int:
    env = os.environ.get(THREADS_ENV, "").strip()
    if env:
        try:
            return max(1, int(env))
        except ValueError:
            raise ValueError(f"{THREADS_ENV} must be a whole number, got {env!r}") from None
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    return 2 if cores >= 2 else 1


def threads(n: int | None = None) -> int:
    """Threads of the block factorization (1 or 2) for a ``threads=`` argument ``n``; None: the process default
    (:func:`set_default_threads`, else ``SNAGSTUDIO_LDL_THREADS``, else 2 where two cores are usable)."""
    if n is not None:
        if isinstance(n, bool) or not isinstance(n, (int,)) or n < 1:
            raise ValueError(f"threads must be a whole number >= 1, got {n!r}")
        return min(int(n), 2)
    if not _THREADS:
        _THREADS.append(min(_threads_from_environment(), 2))
    return _THREADS[0]


def set_default_threads(n: int | None) -> None:
    """Set the process default of :func:`threads` (e.g. 1 in a pool's workers, which already fill the cores);
    None: back to ``SNAGSTUDIO_LDL_THREADS`` or the cores."""
    _THREADS.clear()
    if n is not None:
        _THREADS.append(threads(n))


def geometry_backend(backend: str | None = "auto") -> str:
    """``"c"`` or ``"numpy"``: which geometry kernels (closest points, grids, registration:
    :mod:`solver.geometry`) a ``backend=`` argument selects.

    ``"auto"`` (or None) follows :func:`solver.backend.default` (``SNAGSTUDIO_BACKEND``), and is
    ``"numpy"`` where the extension ``solver._cgeometry`` was not built; ``"c"`` without it is a
    ValueError.
    """
    if backend is None or backend == "auto":
        if default() == "numpy":
            return "numpy"
        return "c" if extension("_cgeometry") is not None else "numpy"
    if backend == "numpy":
        return "numpy"
    if backend == "c":
        if extension("_cgeometry") is None:
            raise ValueError(
                "backend='c' asked for, but the C extension solver._cgeometry was not built "
                "(pip install -e . builds it; it needs a C compiler)"
            )
        return "c"
    raise ValueError(f"backend must be one of {CHOICES}, got {backend!r}")


def cgeometry():
    """The extension module ``solver._cgeometry`` (only called once :func:`geometry_backend` said "c")."""
    return extension("_cgeometry")
