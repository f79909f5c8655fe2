"""Benchmark (a script, not a test): nlp with one NLP per group of agents
(``split_components: true``, the default) against the one joint NLP, full closed-loop
runs on the bundled 50-agent scene in one process, alternating, after two two_step runs
(the second is the warm reference of the ratios).

    .venv/bin/python tests/formulations/bench_nlp_groups.py [K] [repeats]

Prints wall and CPU seconds per run, the ratio to the warm two_step and the largest
difference between the split and joint rollouts (m).
"""

from __future__ import annotations

import sys
import time

import numpy as np

from mps_opt.data.loading import BUNDLED_SCENARIO, iter_scenarios
from mps_opt.sim.config import resolve_run_config
from mps_opt.sim.loop import Simulator


def main(K: int = 2, repeats: int = 2) -> None:
    scenario = next(iter_scenarios(str(BUNDLED_SCENARIO)))

    def simulator(formulation, **overrides):
        return Simulator(resolve_run_config(
            formulation=formulation, proposal="lane_graph",
            sim={"rollouts": K, "candidates": 60, "replan_every": 10}, overrides=overrides))

    two = simulator("two_step")
    split = simulator("nlp")
    joint = simulator("nlp", **{"formulation.split_components": "false"})
    runs = [("two_step (cold)", two), ("two_step", two)]
    runs += [r for _ in range(repeats) for r in (("nlp split", split), ("nlp joint", joint))]
    print(f"| run | wall s | cpu s | x two_step |  (K = {K}, bundled scene, lane_graph)")
    print("|---|---|---|---|")
    ref = None
    xy = {}
    for name, sim in runs:
        t0, c0 = time.perf_counter(), time.process_time()
        rollouts, _ = sim.run(scenario)
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        if name == "two_step":
            ref = wall
        xy[name] = np.stack([rollouts.x, rollouts.y], -1)
        print(f"| {name} | {wall:.2f} | {cpu:.2f} | {wall / ref:.1f} |" if ref else
              f"| {name} | {wall:.2f} | {cpu:.2f} | - |", flush=True)
    diff = np.nanmax(np.abs(xy["nlp split"] - xy["nlp joint"]))
    print(f"largest |split - joint| of the rollouts' positions: {diff:.4f} m")


if __name__ == "__main__":
    main(*[int(a) for a in sys.argv[1:3]])
