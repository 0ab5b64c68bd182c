"""executors.py
------------
Who evaluates the fitness of a batch of patterns: in this process, in a local process pool (``forkserver``
workers that end with their parent, one BLAS thread each) or on a Dask cluster. :class:`Evaluator` hides which,
keeps results in the order asked for and never evaluates a pattern twice; :func:`prepare_fitness` builds a
fitness's per-process structures once.
"""

from __future__ import annotations

import os
import time


from .. import backend
from .state import FitnessRecord, unpack


# ----------------------------------------------------------------------------------------------
# evaluation back ends
# ----------------------------------------------------------------------------------------------


def as_record(out) -> FitnessRecord:
    if isinstance(out, FitnessRecord):
        return out
    return FitnessRecord(float(out))


def prepare_fitness(fitness) -> None:
    """Build per-process acceleration structures once (fitness.prepare, if it has one)."""
    if not getattr(fitness, "_inverse_prepared", False):
        prep = getattr(fitness, "prepare", None)
        if callable(prep):
            prep()
        try:
            fitness._inverse_prepared = True
        except AttributeError:  # e.g. a plain function with __slots__-like restrictions
            pass


_WORKER_FITNESS = None  # the fitness of this pool worker, set once by the initializer

#: Start method of the local process pool. Not "fork": forking a parent that runs threads (the app's
#: server, a Dask client, BLAS pools) can copy a lock held by another thread into the child and hang it.
#: "forkserver" forks workers from a small clean server process; with the solver preloaded there, a
#: worker starts in milliseconds instead of re-importing numpy/scipy as "spawn" does.
DEFAULT_START_METHOD = "forkserver"
#: modules the fork server imports once, so that every worker forked from it has them ready
FORKSERVER_PRELOAD = ("numpy", "scipy.sparse", "scipy.spatial", "solver.design.fitness", "solver.morph")


def pool_context(method: str | None = None):
    """The ``multiprocessing`` context of the GA's process pool.

    Parameters
    ----------
    method : str, optional
        "forkserver" (default, :data:`DEFAULT_START_METHOD`), "spawn" or "fork". Where the platform
        has no fork server (Windows) the default falls back to "spawn".

    Returns
    -------
    multiprocessing.context.BaseContext
    """
    import multiprocessing

    available = multiprocessing.get_all_start_methods()
    if method is None:
        method = DEFAULT_START_METHOD if DEFAULT_START_METHOD in available else "spawn"
    if method not in available:
        raise ValueError(f"process start method {method!r} is not available here (choose from {available})")
    ctx = multiprocessing.get_context(method)
    if method == "forkserver":
        # only takes effect before the fork server first starts; later calls are harmless
        ctx.set_forkserver_preload(list(FORKSERVER_PRELOAD))
    return ctx


def _one_thread_per_worker() -> None:
    # the workers already fill the cores: a second factorization thread in each would only contend
    backend.set_default_threads(1)


def _exit_with_parent(parent_pid: int) -> None:
    """End this worker when the process that owns the pool is gone (also after ``kill -9`` of it,
    when no shutdown runs): a daemon thread waits on the parent's pidfd (Linux) or polls its pid."""
    import threading

    def wait_pidfd(fd):
        import select

        select.select([fd], [], [])
        os._exit(1)

    def poll():
        while True:
            time.sleep(1.0)
            try:
                os.kill(parent_pid, 0)
            except ProcessLookupError:
                os._exit(1)
            except PermissionError:  # alive, owned by someone else (cannot be our parent): keep going
                pass

    try:
        fd = os.pidfd_open(parent_pid)
        target, args = wait_pidfd, (fd,)
    except (AttributeError, OSError):  # no pidfd (not Linux >= 5.3)
        target, args = poll, ()
    threading.Thread(target=target, args=args, daemon=True, name="exit-with-parent").start()


def _pool_init(fitness, parent_pid: int | None = None) -> None:
    global _WORKER_FITNESS
    import signal

    # Ctrl-C reaches the whole process group: the pool's owner decides, a worker must not die mid-task
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    if parent_pid is not None:
        _exit_with_parent(parent_pid)
    _WORKER_FITNESS = fitness
    _one_thread_per_worker()
    prepare_fitness(fitness)


def _pool_eval(key: bytes, n_genes: int) -> FitnessRecord:
    return as_record(_WORKER_FITNESS(unpack(key, n_genes)))


def _dask_eval(key: bytes, n_genes: int, fitness) -> FitnessRecord:
    # ``fitness`` is the scattered object kept in the worker's memory: prepared once per worker
    _one_thread_per_worker()
    prepare_fitness(fitness)
    return as_record(fitness(unpack(key, n_genes)))


def _terminate_pool(pool) -> None:
    """Terminate the worker processes of a ``ProcessPoolExecutor`` and wait for them (2 s each at most).

    ``shutdown(cancel_futures=True)`` cancels only the tasks not yet started; a worker in the middle
    of a solve would run on (and keep the fork server and resource tracker alive) after its owner
    has stopped.
    """
    procs = list((getattr(pool, "_processes", None) or {}).values())
    for p in procs:
        try:
            p.terminate()
        except (OSError, ValueError, AttributeError):  # already gone or closed
            pass
    for p in procs:
        try:
            p.join(2.0)
            if p.is_alive():
                p.kill()
                p.join(2.0)
        except (OSError, ValueError, AttributeError, AssertionError):
            pass


class Evaluator:
    """Maps packed patterns to fitness records on the chosen back end (context manager)."""

    def __init__(self, fitness, n_genes, executor, n_workers, mp_context):
        self.fitness, self.n_genes = fitness, n_genes
        self.executor, self.n_workers, self.mp_context = executor, n_workers, mp_context
        self._pool = None
        self._client = None
        self._remote = None

    def __enter__(self):
        ex = self.executor
        if ex == "serial":
            prepare_fitness(self.fitness)
        elif ex == "process":
            from concurrent.futures import ProcessPoolExecutor

            n = self.n_workers or os.cpu_count() or 1
            ctx = pool_context(self.mp_context)
            # the fitness (with its target) goes to each worker once, via the initializer
            self._pool = ProcessPoolExecutor(max_workers=n, mp_context=ctx, initializer=_pool_init, initargs=(self.fitness, os.getpid()))
            self.n_workers = n
        elif hasattr(ex, "scatter") and hasattr(ex, "map") and hasattr(ex, "gather"):
            self._client = ex
            # broadcast once; every task then refers to the copy already in worker memory
            self._remote = ex.scatter(self.fitness, broadcast=True, hash=False)
        else:
            raise ValueError(f"executor must be 'serial', 'process' or a dask.distributed.Client, got {ex!r}")
        return self

    def __exit__(self, exc_type, exc, tb):
        if self._pool is not None:
            if exc_type is not None:
                # on Ctrl-C, SIGTERM or an error do not wait for the workers' current solves: end them
                # (the pool then fails the waiting futures with BrokenProcessPool; nobody waits on them)
                _terminate_pool(self._pool)
            self._pool.shutdown(wait=True)
        if self._client is not None and self._remote is not None:
            try:
                self._client.cancel(self._remote)
            except Exception:  # cluster may already be gone; nothing to release then
                pass
        return False

    def __call__(self, keys: list[bytes]) -> list[FitnessRecord]:
        if not keys:
            return []
        n = self.n_genes
        if self._pool is not None:
            # one task per pattern: a solve costs far more than the hand-off, and an interrupt
            # then waits for at most one solve per worker
            # submit, not map: map cancels its futures when interrupted, and the pool's manager thread
            # then fails on them (InvalidStateError) while the workers are ended in __exit__
            futures = [self._pool.submit(_pool_eval, k, n) for k in keys]
            return [f.result() for f in futures]
        if self._client is not None:
            futs = self._client.map(_dask_eval, keys, [n] * len(keys), fitness=self._remote, pure=False)
            return self._client.gather(futs)
        return [as_record(self.fitness(unpack(k, n))) for k in keys]
