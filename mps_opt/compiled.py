"""Launching the compiled (numba) kernels of every layer: one launch at a time, a bounded
thread count, and a fallback when numba's on-disk cache cannot be read.

The scorer's kernels (:mod:`mps_opt.factors._kernels`) and the solver kernels
(:mod:`mps_opt.solvers._ipm_kernel`) share this module, so the rule holds across layers:
numba's fallback threading layer (workqueue) must not run two parallel launches at once
(a formulation may score in one thread while a backend solves in another), so every
launch holds one process-wide lock; the kernels are parallel inside. Serial kernels (scp's
pair pass, which runs inside forked candidate workers) go through :func:`run_serial`,
without the lock.
"""

from __future__ import annotations

import os
import pickle
import threading
from contextlib import contextmanager

import numba

_LAUNCH = threading.Lock()
_UNCACHED: dict = {}


def _fresh_launch_lock() -> None:
    global _LAUNCH
    _LAUNCH = threading.Lock()


# a forked child (mps_opt.workers) gets a free launch lock: the fork waits for a launch in
# progress in another thread, and the child's copy of the lock, held by no thread of the
# child, is replaced
os.register_at_fork(before=lambda: _LAUNCH.acquire(), after_in_parent=lambda: _LAUNCH.release(),
                    after_in_child=_fresh_launch_lock)


@contextmanager
def kernel_threads(n: int):
    """Launches of this thread use at most ``n`` threads (numba's pool size caps it)."""
    prev = numba.get_num_threads()
    numba.set_num_threads(max(1, min(int(n), numba.config.NUMBA_NUM_THREADS)))
    try:
        yield
    finally:
        numba.set_num_threads(prev)


def _call(kernel, args, **options):
    """``kernel(*args)``; a cache file that cannot be read (cut by a concurrent writer, or
    stale after an upgrade) is not fatal: the kernel is compiled afresh in this process,
    without the cache, with the njit ``options``."""
    fn = _UNCACHED.get(kernel, kernel)
    try:
        return fn(*args)
    except (pickle.UnpicklingError, EOFError, OSError):
        if fn is not kernel:
            raise
        fn = _UNCACHED[kernel] = numba.njit(**options)(kernel.py_func)
        return fn(*args)


def launch(kernel, args):
    """Run a cached ``numba.njit(parallel=True, cache=True)`` kernel, one launch at a
    time (see :func:`_call` for an unreadable cache)."""
    with _LAUNCH:
        return _call(kernel, args, parallel=True)


def run_serial(kernel, args):
    """Run a cached serial ``numba.njit(cache=True, nogil=True)`` kernel (no parallel
    layer, so no launch lock: it may run in forked workers and in several threads at
    once; see :func:`_call` for an unreadable cache)."""
    return _call(kernel, args, nogil=True)
