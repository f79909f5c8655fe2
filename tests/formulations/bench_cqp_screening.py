"""Benchmark (a script, not a test): constrained_qp with this tree's family screening and
compiled road-edge half-planes against those of an earlier commit (default e01048b^:
the most common family set first, then every row; half-planes in array code), and this
tree with the active-set kernel given signed (int64) sparse indices as before, full
closed-loop runs on the bundled 50-agent scene in one process, alternating, each round
after a two_step run (the reference of the ratios).

    .venv/bin/python tests/formulations/bench_cqp_screening.py [K] [repeats] [REV]

The earlier code is read with ``git show REV:...`` and only its ``_solve_screened`` and
``RoadEdgeGrid.half_planes`` are swapped in (the rest is this tree's; the earlier commit's
kernel took int64 indices, so it runs with those). Prints wall and
CPU seconds and the QP stage's seconds per run, and the largest difference between the
two rollouts (m).
"""

from __future__ import annotations

import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np

import mps_opt.formulations.constrained_qp as cqp
import mps_opt.map.road_edges as road_edges
from mps_opt.data.loading import BUNDLED_SCENARIO, iter_scenarios
from mps_opt.sim.config import resolve_run_config
from mps_opt.sim.loop import Simulator

REPO = Path(__file__).resolve().parents[2]


def _function(rev: str, path: str, start: str, end: str, module, **names) -> object:
    """The function whose source runs from ``start`` to ``end`` in ``path`` at ``rev``,
    compiled in a copy of ``module``'s namespace (``names`` replacing some of it)."""
    src = subprocess.run(["git", "show", f"{rev}:{path}"], cwd=REPO, check=True,
                         capture_output=True, text=True).stdout
    body = textwrap.dedent(src[src.index(start):src.index(end)])
    ns = {**vars(module), **names}
    exec(body, ns)  # noqa: S102 - the project's own earlier source
    return ns[start.split("(")[0].split()[-1]]


def main(K: int = 2, repeats: int = 3, rev: str = "e01048b^") -> None:
    scenario = next(iter_scenarios(str(BUNDLED_SCENARIO)))
    old_screened = _function(rev, "mps_opt/formulations/constrained_qp.py",
                             "def _solve_screened(", "def batch_weights(", cqp,
                             # it took the iteration count alone (no multipliers)
                             _solve_chunks=lambda *a: cqp._solve_chunks(*a)[0])
    old_planes = _function(rev, "mps_opt/map/road_edges.py",
                           "    def half_planes(self, points: np.ndarray):",
                           "def _dense_tree(grid: RoadEdgeGrid):", road_edges)
    new = (cqp._solve_screened, road_edges.RoadEdgeGrid.half_planes)
    old = (old_screened, old_planes)
    import mps_opt.solvers._active_set_kernel as kernel

    unsigned = kernel.solve_batch

    names = kernel._solve_batch.py_func.__code__.co_varnames
    ip, ic = names.index("indptr"), names.index("cols")

    def signed(*args):  # A's row pointers and columns as int64, as before
        args = list(args)
        args[ip], args[ic] = args[ip].astype(np.int64), args[ic].astype(np.int64)
        unsigned(*args)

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
        print(f"two_step       {ref:7.2f} s", flush=True)
        for name, (screened, planes), launch in (("this tree", new, unsigned),
                                                 ("int64 indices", new, signed),
                                                 (rev, old, signed)):
            cqp._solve_screened, road_edges.RoadEdgeGrid.half_planes = screened, planes
            kernel.solve_batch = launch
            t0, c0 = time.perf_counter(), time.process_time()
            ro, stats = constrained.run(scenario)
            wall = time.perf_counter() - t0
            print(f"{name:14s} {wall:7.2f} s wall {time.process_time() - c0:7.2f} s cpu "
                  f"qp {stats.seconds.get('refine.qp', 0.0):6.2f} s  x two_step "
                  f"{wall / ref:5.2f}  fallbacks {stats.fallbacks}", flush=True)
            rollouts.setdefault(name, ro)
    cqp._solve_screened, road_edges.RoadEdgeGrid.half_planes = new
    kernel.solve_batch = unsigned
    a = rollouts["this tree"]
    for other in ("int64 indices", rev):
        b = rollouts[other]
        d = max(float(np.nanmax(np.abs(getattr(a, f) - getattr(b, f)))) for f in ("x", "y"))
        print(f"largest |x, y| difference, this tree against {other}: {d:.3g} m")


if __name__ == "__main__":
    args = sys.argv[1:]
    main(int(args[0]) if args else 2, int(args[1]) if len(args) > 1 else 3,
         args[2] if len(args) > 2 else "e01048b^")
