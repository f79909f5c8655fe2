"""Open-loop evaluation of a proposal model against the logged future.

From the scenario's "now" (``current_time_index``), one call to ``propose`` with K
rollouts, J samples and horizon F; scored against the logged future of the evaluated
agents (SDC + tracks_to_predict that are sim agents), valid logged steps only:

- min_ade: mean over agents (and rollouts) of the minimum over J samples of the mean
  displacement (m) over the agent's valid future steps.
- min_fde: the same with the displacement at the agent's last valid future step.
- offroad_fraction: fraction of anchor points of the sim-agent vehicles (all samples,
  rollouts, steps) on the off-road side of their nearest road-edge segment
  (:meth:`MapIndex.offroad`).
- seconds: wall time of the propose call (after one untimed warm-up call by default);
  cpu_seconds: the process CPU time of that call (less sensitive to a loaded machine).
"""

from __future__ import annotations

import time

import numpy as np

from mps_opt.data.agents import eval_agent_indices, sim_agent_indices
from mps_opt.data.types import ObjectType, Scenario
from mps_opt.proposals.base import ProposalModel
from mps_opt.proposals.map_index import map_index
from mps_opt.scene import initial_history


def open_loop_metrics(model: ProposalModel, scenario: Scenario, num_samples: int = 60,
                      horizon: int = 80, num_rollouts: int = 1, seed: int = 0,
                      agents: str = "eval", warmup: bool = True) -> dict:
    """Scores of one propose call (see the module docstring); keys proposal, scenario_id,
    min_ade, min_fde, offroad_fraction, seconds, cpu_seconds, num_agents. ``agents``: ``"eval"`` (SDC +
    tracks_to_predict) or ``"all"`` (every sim agent with a valid logged future)."""
    if agents not in ("eval", "all"):
        raise ValueError(f"agents must be 'eval' or 'all', got {agents!r}")
    sim = sim_agent_indices(scenario)
    hist = initial_history(scenario, sim, num_rollouts)
    map_index(scenario)  # build the per-scenario cache outside the timed call
    if warmup:  # one untimed call: per-scenario caches, torch's first-call set-up
        model.propose(hist, horizon, num_samples, np.random.default_rng(seed + 1))
    rng = np.random.default_rng(seed)
    t0, c0 = time.perf_counter(), time.process_time()
    ps = model.propose(hist, horizon, num_samples, rng)
    seconds, cpu_seconds = time.perf_counter() - t0, time.process_time() - c0

    now = scenario.current_time_index
    tr = scenario.tracks
    steps = np.arange(now + 1, now + 1 + horizon)
    inside = steps < tr.num_steps
    ev = eval_agent_indices(scenario) if agents == "eval" else sim
    pos_of = {int(t): i for i, t in enumerate(sim)}
    cols = np.array([pos_of[int(t)] for t in ev if int(t) in pos_of], dtype=np.int64)
    rows = sim[cols]
    st = steps[inside]
    gt = np.stack([tr.x[rows][:, st], tr.y[rows][:, st]], -1)       # [E, F', 2]
    gv = tr.valid[rows][:, st]                                        # [E, F']
    has = gv.any(1)
    a = ps.anchors[:, :, cols][..., inside, :]                         # [K, J, E, F', 2]
    d = np.linalg.norm(a - gt, axis=-1)                               # [K, J, E, F']
    ade = (d * gv).sum(-1) / np.maximum(gv.sum(-1), 1)
    last = np.where(has, gv.shape[1] - 1 - np.argmax(gv[:, ::-1], axis=1), 0)
    fde = d[..., np.arange(len(cols)), last]
    ok = ps.valid[:, :, cols]
    min_ade = np.where(ok, ade, np.inf).min(1)[:, has].mean() if has.any() else float("nan")
    min_fde = np.where(ok, fde, np.inf).min(1)[:, has].mean() if has.any() else float("nan")

    veh = np.asarray(tr.object_type[sim]) == int(ObjectType.VEHICLE)
    va = ps.anchors[:, :, veh]
    off = map_index(scenario).offroad(va)
    vmask = np.broadcast_to(ps.valid[:, :, veh][..., None], off.shape)
    offroad = float(off[vmask].mean()) if vmask.any() else float("nan")
    return {
        "proposal": getattr(model, "name", type(model).__name__),
        "scenario_id": scenario.scenario_id,
        "min_ade": float(min_ade),
        "min_fde": float(min_fde),
        "offroad_fraction": offroad,
        "seconds": float(seconds),
        "cpu_seconds": float(cpu_seconds),
        "num_agents": int(has.sum()),
    }
