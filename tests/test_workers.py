"""fork_map: forked workers give the answers of a plain loop, in its order, and lose no
work when a worker dies."""

import logging
import os

import numpy as np
import pytest

from mps_opt.workers import can_fork, fork_map

pytestmark = pytest.mark.skipif(not can_fork(), reason="needs forked workers (Linux)")


def test_fork_map_gives_the_loop_answers_in_order_from_other_processes():
    parent = os.getpid()
    rng = np.random.default_rng(0)
    data = rng.normal(size=(200, 50))  # inherited by the workers, not pickled
    items = list(range(23))

    def task(i):
        return i, os.getpid(), float(np.linalg.norm(data[i:i + 5] @ data[i:i + 5].T))

    out = fork_map(task, items, 2)
    assert [o[0] for o in out] == items
    assert [o[2] for o in out] == [task(i)[2] for i in items]
    assert out[0][1] != parent and fork_map(task, items, 2, warm=1)[0][1] == parent
    assert {o[1] for o in out[1:]} - {parent}  # the rest in workers


def test_fork_map_one_process_or_few_items_runs_here():
    parent = os.getpid()
    assert fork_map(lambda w: os.getpid(), range(5), 1) == [parent] * 5
    assert fork_map(lambda w: os.getpid(), range(1), 2) == [parent]


def test_fork_map_raises_a_task_error():
    def task(w):
        if w == 4:
            raise ValueError("task 4 failed")
        return w

    with pytest.raises(ValueError, match="task 4 failed"):
        fork_map(task, range(10), 2)


def test_fork_map_runs_the_tasks_of_a_dead_worker_here(caplog):
    parent = os.getpid()

    def task(w):
        if w == 5 and os.getpid() != parent:
            os._exit(1)  # a worker killed mid-task (out of memory, a crash in C)
        return w * w

    with caplog.at_level(logging.WARNING, logger="mps_opt.workers"):
        out = fork_map(task, range(12), 2)
    assert out == [w * w for w in range(12)]
    assert "worker process died" in caplog.text


def test_forked_ipopt_worker_keeps_the_solvers_it_inherited():
    # a worker must not destroy its parent's CasADi solvers (their destructors remove
    # the files of the parent's compiled code): it holds them until it exits
    from mps_opt.solvers.ipopt_ import IpoptBackend

    backend = IpoptBackend()
    backend._nlp_cache[("key",)] = object()
    out = fork_map(lambda w: len(backend._inherited), range(4), 2)
    assert out == [1, 1, 1, 1]
    assert backend._inherited == []


def _report_can_fork(queue):
    queue.put(can_fork())


def test_no_forked_workers_from_a_daemonic_process():
    import multiprocessing as mp

    ctx = mp.get_context("fork")
    queue = ctx.Queue()
    p = ctx.Process(target=_report_can_fork, args=(queue,), daemon=True)
    p.start()
    assert queue.get(timeout=30) is False
    p.join()


def test_candidate_map_falls_back_to_threads_where_no_process_can_be_forked(monkeypatch):
    import threading
    from types import SimpleNamespace

    import mps_opt.workers as W
    from mps_opt.formulations._joint import candidate_map

    monkeypatch.setattr(W, "can_fork", lambda: False)
    cfg = SimpleNamespace(candidate_workers=2, candidate_pool="processes")

    def task(w):
        return w, os.getpid(), threading.current_thread() is threading.main_thread()

    out = candidate_map(task, list(range(6)), cfg)
    assert [o[0] for o in out] == list(range(6)) and {o[1] for o in out} == {os.getpid()}
    assert not any(o[2] for o in out)  # on the candidate threads
    # threads_ok=False (nlp): one at a time, here
    assert all(o[2] for o in candidate_map(task, list(range(6)), cfg, threads_ok=False))
