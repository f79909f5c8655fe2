"""Benchmark of the joint scorer on real candidates (a script, not a test).

    PYTHONPATH=$PWD .venv/bin/python tests/factors/bench_scoring.py [K] [J] [repeats]

The bundled 50-agent scene, lane_graph proposals (K rollouts x J candidates, defaults 32
x 60, F = 80) smoothed in closed form (two_step's first stage). ``Scorer.energies`` (the
compiled kernels) and ``Scorer.energies_reference`` (the numpy forms they replaced) score
the same states side by side; the table gives the best of ``repeats`` calls (after one
warm-up call, which also builds the road-edge index), the ratio, and the largest
relative difference of the per-agent energies per factor.
"""

from __future__ import annotations

import sys
import time

import numpy as np


def main(K: int = 32, J: int = 60, repeats: int = 3) -> None:
    from formulations.bench_core_opt import smoothed_scene
    from mps_opt.build import load_formulation

    hist, _, batch, states = smoothed_scene(K, J)
    states = states.astype(np.float32)
    scorer = load_formulation("two_step").scorer
    scenario = hist.scenario
    rows = {}
    for name, fn in [("compiled", scorer.energies), ("numpy reference", scorer.energies_reference)]:
        fn(states, batch, scenario)
        best = np.inf
        for _ in range(repeats):
            t0 = time.perf_counter()
            _, per_agent = fn(states, batch, scenario)
            best = min(best, time.perf_counter() - t0)
        rows[name] = (best, per_agent)
    ref = rows["numpy reference"][1]
    got = rows["compiled"][1]
    diff = {k: float(np.abs(got[k] - ref[k]).max() / max(np.abs(ref[k]).max(), 1e-300))
            for k in ref}
    N = batch.shape[2]
    print(f"scorer on the bundled scene: K={K} J={J} N={N} F=80, best of {repeats}")
    print("| scorer | seconds per call | x compiled |")
    print("|---|---|---|")
    base = rows["compiled"][0]
    for name, (sec, _) in rows.items():
        print(f"| {name} | {sec:.3f} | {sec / base:.2f} |")
    print("largest relative difference per factor: "
          + ", ".join(f"{k} {v:.1e}" for k, v in diff.items()))


if __name__ == "__main__":
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # tests/: the scene helpers
    main(*(int(a) for a in sys.argv[1:4]))
