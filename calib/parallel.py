"""Independent pieces of a calibration run in forked processes, so every allotted core works.

The multi-view calibration is a chain of small NumPy/SciPy problems (pair verification, vanishing
points per image, one reconstruction per start hypothesis) whose Python overhead holds the GIL:
threads do not help, processes do. `run_forked` runs zero-argument callables in children made with
POSIX `fork`, so they see the parent's memory (images, features) without pickling it; only the
results travel back (pickled). Each callable must be deterministic on its own (seeded), so the
results are those of running them one after the other - which is what happens where fork is
unavailable or only one CPU is allotted - exactly, except that numba's multithreaded kernels run
on fewer threads in a child (their float64 reductions then sum in another order).

CPUs allotted (`worker_count`): `CALIB_WORKERS` if set; else 1 inside a daemonic process (a
multiprocessing pool worker may not fork children); else the CPUs this process may run on, capped
by `OMP_NUM_THREADS` where set (Ray and job schedulers set it to a task's share).
"""

from __future__ import annotations

import logging
import multiprocessing
import os
import signal
import sys
from typing import Callable, Sequence, TypeVar

logger = logging.getLogger(__name__)

T = TypeVar("T")

_TASKS: Sequence[Callable[[], object]] | None = None  # what forked children run (inherited, not pickled)


def worker_count() -> int:
    """CPUs this process may use for `run_forked` (see the module docstring)."""
    env = os.environ.get("CALIB_WORKERS", "").strip()
    if env:
        try:
            return max(1, int(env))
        except ValueError:
            logger.warning("CALIB_WORKERS=%r is not an integer; using one process", env)
            return 1
    if multiprocessing.current_process().daemon:
        return 1
    try:
        n = len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        n = os.cpu_count() or 1
    omp = os.environ.get("OMP_NUM_THREADS", "").strip()
    if omp.isdigit() and int(omp) > 0:
        n = min(n, int(omp))
    return max(1, n)


def _run_task(index: int) -> object:
    assert _TASKS is not None
    return _TASKS[index]()


def run_forked(tasks: Sequence[Callable[[], T]], workers: int | None = None) -> list[T]:
    """[task() for task in tasks], spread over up to `workers` (default `worker_count()`) forked
    processes, longest-first order being the caller's job. An exception in a task is raised here."""
    global _TASKS
    n = min(len(tasks), worker_count() if workers is None else max(1, workers))
    if n <= 1 or "fork" not in multiprocessing.get_all_start_methods() or _TASKS is not None:
        return [task() for task in tasks]  # serial (also when already inside a forked task)
    _TASKS = tasks
    pool = multiprocessing.get_context("fork").Pool(n, initializer=_child_setup, initargs=(n,))
    try:
        results = pool.map(_run_task, range(len(tasks)), chunksize=1)
        pool.close()  # the children exit on their own
        return results
    except BaseException:
        pool.terminate()
        raise
    finally:
        pool.join()
        _TASKS = None


def _child_setup(n_processes: int) -> None:
    """In each child: the default SIGTERM action (libraries such as pycolmap install a handler that
    prints a stack trace), and numba's parallel kernels on this child's share of the threads (the
    processes share the cores; numba is touched only when the parent has imported it)."""
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    numba = sys.modules.get("numba")
    if numba is not None:
        numba.set_num_threads(max(1, numba.config.NUMBA_NUM_THREADS // n_processes))
