"""Benchmark (a script, not a test): the active-set kernel alone on the QPs of one
constrained_qp run (bundled scene, lane_graph proposals, K rollouts), with A's row
pointers and column indices as uint64 (what the backend passes) against int64 (before),
alternating, in one process.

    .venv/bin/python tests/solvers/bench_active_set_indices.py [K] [repeats]

Prints the kernel's seconds per pass over all captured batches, split into the batches
with a shared A (H = A C A') and those with per-item A values, and whether the two index
types gave the same answers bit for bit.
"""

from __future__ import annotations

import sys
import time

import numpy as np

import mps_opt.solvers._active_set_kernel as kernel
from mps_opt.data.loading import BUNDLED_SCENARIO, iter_scenarios
from mps_opt.sim.config import resolve_run_config
from mps_opt.sim.loop import Simulator


def main(K: int = 2, repeats: int = 3) -> None:
    captured = []
    launch = kernel.solve_batch

    def capture(*args):
        captured.append([np.copy(a) if isinstance(a, np.ndarray) else a for a in args])
        launch(*args)

    kernel.solve_batch = capture
    sim = Simulator(resolve_run_config(
        formulation="constrained_qp", proposal="lane_graph",
        sim={"rollouts": K, "candidates": 60, "replan_every": 10}))
    sim.run(next(iter_scenarios(str(BUNDLED_SCENARIO))))
    kernel.solve_batch = launch
    print(f"{len(captured)} kernel launches, "
          f"{sum(len(a[0]) for a in captured)} QPs", flush=True)

    names = kernel._solve_batch.py_func.__code__.co_varnames
    at = {k: names.index(k) for k in ("indptr", "cols", "H", "x", "status", "iters")}

    def run(dtype):
        seconds = {True: 0.0, False: 0.0}
        out = []
        for args in captured:
            a = [np.copy(x) if isinstance(x, np.ndarray) else x for x in args]
            for k in ("indptr", "cols"):
                a[at[k]] = a[at[k]].astype(dtype)
            t0 = time.perf_counter()
            kernel._solve_batch(*a)
            seconds[a[at["H"]].size > 0] += time.perf_counter() - t0
            out.append((a[at["x"]], a[at["status"]], a[at["iters"]]))
        return seconds, out

    run(np.uint64), run(np.int64)  # compiled (or loaded from the cache) before timing
    results = {}
    for _ in range(repeats):
        for name, dtype in (("uint64", np.uint64), ("int64", np.int64)):
            seconds, results[name] = run(dtype)
            print(f"{name:7s} shared A {seconds[True]:6.3f} s   per-item A {seconds[False]:6.3f} s",
                  flush=True)
    same = all(np.array_equal(x, y) and np.array_equal(s, t) and np.array_equal(i, j)
               for (x, s, i), (y, t, j) in zip(results["uint64"], results["int64"]))
    print("same answers, statuses and steps bit for bit:", same)


if __name__ == "__main__":
    a = sys.argv[1:]
    main(int(a[0]) if a else 2, int(a[1]) if len(a) > 1 else 3)
