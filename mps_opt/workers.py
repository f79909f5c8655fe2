"""Independent tasks on forked worker processes: for work whose Python holds the GIL.

A joint formulation refines a replan's candidates one by one; each is independent, and
its Python (building the QPs, the rows, the merit; CasADi's calls) holds the GIL, so
threads share one core for much of it. :func:`fork_map` runs the tasks on ``processes``
forked workers instead. Forking (not spawning) means that a worker starts with
everything the caller has in memory: the task function, a closure over the replan's
data, is not pickled, and neither are the scene, the road grid or the backends; only
each task's index goes to a worker and its result comes back pickled.

The answers are those of ``[fn(w) for w in items]``, in that order: a task is computed by
the same code on the same data in whichever process runs it.

- The first ``warm`` tasks run in the calling process before the fork, so caches that
  the tasks fill (kernels compiled on first use) are built once and inherited, not built
  again in every worker (and lost when it exits).
- An exception raised by a task reaches the caller (tasks not started are cancelled),
  as with a thread pool.
- A worker that dies (killed, out of memory) loses no work: the tasks whose results did
  not come back are run in the calling process, and a warning says how many.
- Off Linux, in a daemonic process (which may not have children) or a Ray process (see
  :func:`can_fork`), the tasks run in the calling process, in order.

Module state that a forked child must not inherit as it is (a lock held by a thread of
the parent, a thread pool whose threads do not exist in the child) is reset in the
child by ``os.register_at_fork`` in the module that owns it.
"""

from __future__ import annotations

import logging
import multiprocessing as mp
import os
import sys
import time
from typing import Callable, Sequence

log = logging.getLogger(__name__)

_TASKS: tuple | None = None  # (fn, items) of the fork_map in progress, inherited by workers


def cpu_seconds() -> float:
    """CPU seconds of this process and of its children that have ended (forked workers
    are waited for when their map ends): what a timing of work that used
    :func:`fork_map` should count (``time.process_time`` counts this process only)."""
    t = os.times()
    return time.process_time() + t.children_user + t.children_system


def can_fork() -> bool:
    """Whether :func:`fork_map` can use worker processes here: Linux (macOS has fork, but
    its system libraries are not safe to use in a forked child, which is why Python
    spawns there by default), this process may have children (it is not daemonic) and no
    Ray runtime is up in it (a Ray process runs gRPC threads, which a fork does not carry
    over safely)."""
    if not sys.platform.startswith("linux") or mp.current_process().daemon:
        return False
    ray = sys.modules.get("ray")
    return not (ray is not None and getattr(ray, "is_initialized", lambda: False)())


def _run(i: int):
    fn, items = _TASKS
    return fn(items[i])


def fork_map(fn: Callable, items: Sequence, processes: int, warm: int = 0) -> list:
    """[fn(w) for w in items], in that order, by ``processes`` forked workers when > 1
    (and more than ``warm`` + 1 items); see the module docstring."""
    global _TASKS
    items = list(items)
    n = len(items)
    if processes <= 1 or n <= warm + 1 or not can_fork():
        return [fn(w) for w in items]
    from concurrent.futures import ProcessPoolExecutor
    from concurrent.futures.process import BrokenProcessPool

    out: list = [fn(w) for w in items[:warm]]
    got = [True] * warm + [False] * (n - warm)
    out += [None] * (n - warm)
    _TASKS = (fn, items)
    pool = ProcessPoolExecutor(min(processes, n - warm), mp_context=mp.get_context("fork"))
    try:
        futures = [pool.submit(_run, i) for i in range(warm, n)]
        for i, f in zip(range(warm, n), futures):
            try:
                out[i] = f.result()
            except BrokenProcessPool:
                continue  # the tasks that finished before the worker died are kept
            got[i] = True
    finally:
        pool.shutdown(wait=True, cancel_futures=True)
        _TASKS = None
    lost = [i for i in range(n) if not got[i]]
    if lost:
        log.warning("a worker process died: %d of %d tasks are run in this process",
                    len(lost), n)
        for i in lost:
            out[i] = fn(items[i])
    return out
