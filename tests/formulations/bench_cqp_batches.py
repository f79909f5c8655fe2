"""Benchmark (a script, not a test): constrained_qp with this tree's QP batches (at most
QP_CHUNK trajectories per backend call, statuses counted per kind, the start-side test
of the road half-planes per component) against those of an earlier commit (default
1d128a4: one backend call per family set, a Python loop over the statuses), full
closed-loop runs on the bundled 50-agent scene in one process, alternating, each round
after a two_step run (the reference of the ratios).

    .venv/bin/python tests/formulations/bench_cqp_batches.py [K] [repeats] [REV]

Only ``solve_constrained``, ``_solve_screened`` and ``trajectory_limits`` of REV's
``constrained_qp.py`` are swapped in (the rest is this tree's). Prints wall and CPU
seconds per run, the peak resident memory so far (it only grows: the first run of each
kind is the one to read), and whether the two runs' rollouts are the same bit for bit.
"""

from __future__ import annotations

import resource
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np

import mps_opt.formulations.constrained_qp as cqp
from mps_opt.data.loading import BUNDLED_SCENARIO, iter_scenarios
from mps_opt.sim.config import resolve_run_config
from mps_opt.sim.loop import Simulator

REPO = Path(__file__).resolve().parents[2]
PATH = "mps_opt/formulations/constrained_qp.py"
NAMES = ("trajectory_limits", "solve_constrained", "_solve_screened")
SPANS = (("def trajectory_limits(", "def solve_constrained("),
         ("def solve_constrained(", "def distinct_rows("),
         ("def _solve_screened(", "def batch_weights("))


def main(K: int = 32, repeats: int = 2, rev: str = "1d128a4") -> None:
    scenario = next(iter_scenarios(str(BUNDLED_SCENARIO)))
    new = tuple(getattr(cqp, n) for n in NAMES)
    src = subprocess.run(["git", "show", f"{rev}:{PATH}"], cwd=REPO, check=True,
                         capture_output=True, text=True).stdout
    ns = dict(vars(cqp))  # one namespace: REV's functions call each other
    for a, b in SPANS:
        exec(textwrap.dedent(src[src.index(a):src.index(b)]), ns)  # noqa: S102
    old = tuple(ns[n] for n in NAMES)

    def simulator(formulation):
        return Simulator(resolve_run_config(
            formulation=formulation, proposal="lane_graph",
            sim={"rollouts": K, "candidates": 60, "replan_every": 10}))

    two_step, constrained = simulator("two_step"), simulator("constrained_qp")
    two_step.run(scenario)  # start-up costs
    rollouts = {}
    for _ in range(repeats):
        t0 = time.perf_counter()
        two_step.run(scenario)
        ref = time.perf_counter() - t0
        print(f"two_step   {ref:7.2f} s", flush=True)
        for name, fns in (("this tree", new), (rev, old)):
            for n, f in zip(NAMES, fns):
                setattr(cqp, n, f)
            t0, c0 = time.perf_counter(), time.process_time()
            ro, _ = constrained.run(scenario)
            wall = time.perf_counter() - t0
            peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e6
            print(f"{name:10s} {wall:7.2f} s wall {time.process_time() - c0:7.2f} s cpu  "
                  f"x two_step {wall / ref:5.2f}  peak RSS so far {peak:.2f} GB", flush=True)
            rollouts.setdefault(name, ro)
    for n, f in zip(NAMES, new):
        setattr(cqp, n, f)
    a, b = rollouts["this tree"], rollouts[rev]
    same = all(np.array_equal(getattr(a, f), getattr(b, f), equal_nan=True)
               for f in ("x", "y", "z", "heading"))
    print(f"rollouts of this tree and {rev} identical: {same}")


if __name__ == "__main__":
    args = sys.argv[1:]
    main(int(args[0]) if args else 32, int(args[1]) if len(args) > 1 else 2,
         args[2] if len(args) > 2 else "1d128a4")
