"""Benchmark (a script, not a test): where scp's OSQP time goes, on one closed-loop run of
the bundled 50-agent scene with one candidate worker (so that every QP passes through
this process).

Every component QP of the run is recorded by the kind of solve it got from its session:
an update of the previous solver object (same sparsity pattern), a new set-up for the
same agents with the rho that session adapted to, or a first set-up (with or without
remembered multipliers as its dual warm start). Then the large ones (five agents or
more) that needed a set-up are solved again here, one at a time, in alternating order:
- by OSQP as in the run (same settings, rho and warm start);
- by OSQP with the multipliers of its own answer as the dual warm start (the best any
  dual warm start could do: x still starts at the linearization point);
- by PIQP and by Clarabel (interior point; no warm start), at 1e-5 tolerances.

Prints seconds, iterations, and the sum of the objectives (lower is better; OSQP's
answers violate rows by up to ~1e-2 at its 1e-4 tolerances, so theirs come out lower).

    .venv/bin/python tests/formulations/bench_scp_qps.py [K]
"""

from __future__ import annotations

import sys
import time
from collections import defaultdict

import numpy as np

import mps_opt.solvers.osqp_ as osqp_backend
from mps_opt.data.loading import BUNDLED_SCENARIO, iter_scenarios
from mps_opt.memory import keep_freed_memory
from mps_opt.sim.config import resolve_run_config
from mps_opt.sim.loop import Simulator
from mps_opt.solvers.registry import get_backend

BIG = 5  # agents: components at least this large are re-solved


def _objective(qp, x) -> float:
    return float(0.5 * x @ (qp.P @ x) + qp.q @ x)


def _max_violation(qp, x) -> float:
    Ax = qp.A @ x
    return float(max(np.maximum(qp.l - Ax, 0).max(), np.maximum(Ax - qp.u, 0).max()))


def main(K: int = 8) -> None:
    keep_freed_memory()
    kinds = defaultdict(lambda: [0, 0.0, 0])  # kind -> [QPs, seconds, iterations]
    again = []
    solve = osqp_backend.OsqpSession.solve

    def recorded(self, qp):
        item = self._item
        reuse = item is not None and item.same_pattern(qp)
        rho = None if reuse or item is None else item.rho()
        t0 = time.perf_counter()
        res = solve(self, qp)
        dt = time.perf_counter() - t0
        big = qp.num_variables >= BIG * 4 * 80
        kind = ("update" if reuse else "new rows, same agents" if rho is not None
                else "first, with duals" if qp.initial_dual is not None else "first, no duals")
        for key in (kind, ("big " if big else "small ") + kind):
            kinds[key][0] += 1
            kinds[key][1] += dt
            kinds[key][2] += res.iterations
        if big and not reuse:
            again.append((qp, rho, self.config, kind))
        return res

    osqp_backend.OsqpSession.solve = recorded
    try:
        sim = Simulator(resolve_run_config(
            formulation="scp", overrides={"formulation.candidate_workers": 1},
            sim={"rollouts": K, "candidates": 60, "replan_every": 10}))
        scenario = next(iter_scenarios(str(BUNDLED_SCENARIO)))
        t0 = time.perf_counter()
        sim.run(scenario)
        wall = time.perf_counter() - t0
    finally:
        osqp_backend.OsqpSession.solve = solve
    print(f"scp, K = {K}, one candidate worker: {wall:.2f} s")
    print(f"{'solve kind':34s} {'QPs':>6s} {'seconds':>8s} {'iterations':>10s}")
    for key in sorted(kinds):
        n, s, it = kinds[key]
        print(f"{key:34s} {n:6d} {s:8.2f} {it / n:10.1f}")

    def osqp(qp, rho, cfg, dual):
        item = osqp_backend._OsqpItemSolver(
            qp, cfg if rho is None else cfg.with_options({"rho": rho}))
        x, _, it = item.solve_item(qp.q, qp.l, qp.u, None, None, qp.initial, dual)
        return x, it

    piqp = get_backend("piqp", eps_abs=1e-5, eps_rel=1e-5, eps_duality_gap_abs=1e-5,
                       eps_duality_gap_rel=1e-5, kkt_solver="sparse_ldlt")
    clarabel = get_backend("clarabel", tol_gap_abs=1e-5, tol_gap_rel=1e-5, tol_feas=1e-5,
                           threads=1)
    ways = {
        "osqp as in the run": lambda qp, rho, cfg: osqp(qp, rho, cfg, qp.initial_dual),
        "osqp, its own answer's duals": lambda qp, rho, cfg: osqp(qp, rho, cfg, own[id(qp)]),
        "piqp": lambda qp, rho, cfg: (lambda r: (np.asarray(r.solution), r.iterations))(
            piqp.solve(qp)),
        "clarabel": lambda qp, rho, cfg: (lambda r: (np.asarray(r.solution), r.iterations))(
            clarabel.solve(qp)),
    }
    own = {}
    for qp, rho, cfg, _ in again:  # the answers' multipliers, for the second way
        item = osqp_backend._OsqpItemSolver(
            qp, cfg if rho is None else cfg.with_options({"rho": rho}))
        item.solve_item(qp.q, qp.l, qp.u, None, None, qp.initial, qp.initial_dual)
        own[id(qp)] = item.last_dual
    for group in ("first, no duals", None):
        items = [a for a in again if group is None or a[3] == group]
        print(f"\nre-solved here: {len(items)} QPs of {BIG}+ agents that needed a set-up"
              + (f" ({group})" if group else " (all kinds)"))
        print(f"{'way':30s} {'seconds':>8s} {'iterations':>10s} {'objective sum':>16s} "
              f"{'max violation':>13s}")
        names = list(ways)
        totals = {n: [0.0, 0, 0.0, 0.0] for n in names}
        for r, (qp, rho, cfg, _) in enumerate(items):
            for name in names if r % 2 == 0 else names[::-1]:  # alternating order
                t0 = time.perf_counter()
                x, it = ways[name](qp, rho, cfg)
                tot = totals[name]
                tot[0] += time.perf_counter() - t0
                tot[1] += it
                tot[2] += _objective(qp, x)
                tot[3] = max(tot[3], _max_violation(qp, x))
        for name in names:
            s, it, obj, v = totals[name]
            print(f"{name:30s} {s:8.2f} {it / max(len(items), 1):10.1f} {obj:16.3f} "
                  f"{v:13.1e}")


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 8)
