"""Benchmark (a script, not a test): constrained_qp's re-solves with and without the
relaxation's multipliers as their dual warm start (``warm_duals``), on one closed-loop run
of the bundled 50-agent scene. Every call's screened solve is run both ways in the same
process, in alternating order (the first of the two pays for fresh memory), and the run
goes on with the cold answers; prints the active_set calls' seconds, QPs and steps by
row count and warm start, the screened solves' seconds, and the largest difference
between the two answers (m).

    .venv/bin/python tests/formulations/bench_cqp_warm_duals.py [K]
"""

from __future__ import annotations

import sys
import time
from collections import Counter

import numpy as np

import mps_opt.formulations.constrained_qp as cqp
import mps_opt.solvers.active_set as active_set
from mps_opt.data.loading import BUNDLED_SCENARIO, iter_scenarios
from mps_opt.memory import keep_freed_memory
from mps_opt.sim.config import resolve_run_config
from mps_opt.sim.loop import Simulator


def main(K: int = 32) -> None:
    keep_freed_memory()
    seconds, qps, steps = Counter(), Counter(), Counter()
    mode = {"now": None}
    solve_qp, screened = active_set.ActiveSetBackend.solve_qp, cqp._solve_screened

    def timed_solve_qp(self, qp, **kw):
        t0 = time.perf_counter()
        res = solve_qp(self, qp, **kw)
        key = (mode["now"], qp.num_constraints, qp.initial_dual is not None)
        seconds[key] += time.perf_counter() - t0
        B = qp.batch_shape[0]
        qps[key] += B
        steps[key] += res.extras["mean_iterations"] * B
        return res

    calls = [0]
    worst = [0.0]

    def both(cfg, *args):
        calls[0] += 1
        ways = [("warm", True), ("cold", False)]
        out = {}
        for name, warm in ways if calls[0] % 2 else ways[::-1]:
            mode["now"] = name
            t0 = time.perf_counter()
            out[name] = screened(cfg.model_copy(update={"warm_duals": warm}), *args)
            seconds[name] += time.perf_counter() - t0
        a, b = out["warm"][0], out["cold"][0]
        if len(a):
            worst[0] = max(worst[0], float(np.abs(a - b).max()))
        same = [str(s) for s in out["warm"][1]] == [str(s) for s in out["cold"][1]]
        assert same, "statuses differ"
        return out["cold"]

    active_set.ActiveSetBackend.solve_qp = timed_solve_qp
    cqp._solve_screened = both
    try:
        sim = Simulator(resolve_run_config(formulation="constrained_qp",
                                           sim={"rollouts": K, "candidates": 60,
                                                "replan_every": 10}))
        sim.run(next(iter_scenarios(str(BUNDLED_SCENARIO))))
    finally:
        active_set.ActiveSetBackend.solve_qp, cqp._solve_screened = solve_qp, screened
    print(f"K = {K}, {calls[0]} screened solves, largest difference {worst[0]:.1e} m")
    print(f"{'way':5s} {'rows':>5s} {'warm start':>10s} {'QPs':>7s} {'steps':>9s} {'s':>7s}")
    for key in sorted((k for k in qps), key=lambda k: (k[1], k[0], k[2])):
        print(f"{key[0]:5s} {key[1]:5d} {str(key[2]):>10s} {qps[key]:7d} {steps[key]:9.0f} "
              f"{seconds[key]:7.2f}")
    for name in ("warm", "cold"):
        print(f"screened solves, {name}: {seconds[name]:.2f} s")


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 32)
