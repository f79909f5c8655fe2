"""Simple rollouts for checking metrics: the logged future with a random drift, and
constant velocity from the current state. Not a policy; test and benchmark inputs only."""

from __future__ import annotations

import numpy as np

from mps_opt.data.agents import sim_agent_indices
from mps_opt.data.types import Scenario
from mps_opt.rollouts import NUM_ROLLOUTS, NUM_SIM_STEPS, Rollouts


def _held_future(scenario: Scenario, steps: int) -> tuple[np.ndarray, ...]:
    """Logged future x, y, z, heading [N, steps] of the sim agents; a step where the log is
    invalid holds the last valid state (the current step is always valid)."""
    tr, cur = scenario.tracks, scenario.current_time_index
    idx = sim_agent_indices(scenario)
    span = slice(cur, cur + 1 + steps)
    valid = tr.valid[idx, span]
    last = np.maximum.accumulate(np.where(valid, np.arange(valid.shape[1]), 0), axis=1)
    out = []
    for f in (tr.x, tr.y, tr.z, tr.heading):
        v = f[idx, span]
        out.append(np.take_along_axis(v, last, axis=1)[:, 1:])
    return tuple(out)


def log_drift_rollouts(scenario: Scenario, *, num_rollouts: int = NUM_ROLLOUTS,
                       steps: int = NUM_SIM_STEPS, drift: float = 0.3,
                       heading_drift: float = 0.02, seed: int = 0) -> Rollouts:
    """The held logged future plus a random walk: per-step xy increments with standard
    deviation ``drift`` * 0.1 m * sqrt(step count) growth, heading increments ``heading_drift``
    rad. ``drift=0`` gives the log replay."""
    rng = np.random.default_rng(seed)
    x, y, z, h = _held_future(scenario, steps)
    K, N = num_rollouts, len(x)
    walk = np.cumsum(rng.normal(0.0, drift * 0.1, (2, K, N, steps)), axis=-1)
    hwalk = np.cumsum(rng.normal(0.0, heading_drift, (K, N, steps)), axis=-1)
    heading = (h[None] + hwalk + np.pi) % (2 * np.pi) - np.pi
    return Rollouts(scenario.scenario_id, scenario.tracks.object_id[sim_agent_indices(scenario)],
                    x[None] + walk[0], y[None] + walk[1], np.broadcast_to(z, (K, N, steps)),
                    heading)


def constant_velocity_rollouts(scenario: Scenario, *, num_rollouts: int = NUM_ROLLOUTS,
                               steps: int = NUM_SIM_STEPS, speed_noise: float = 0.0,
                               seed: int = 0) -> Rollouts:
    """Every agent keeps its current velocity vector and heading; with ``speed_noise`` each
    rollout scales the velocity by 1 + N(0, speed_noise)."""
    rng = np.random.default_rng(seed)
    tr, cur = scenario.tracks, scenario.current_time_index
    idx = sim_agent_indices(scenario)
    dt = 0.1
    t = dt * np.arange(1, steps + 1)
    K, N = num_rollouts, len(idx)
    scale = 1.0 + rng.normal(0.0, speed_noise, (K, N, 1)) if speed_noise else np.ones((K, N, 1))
    x = tr.x[idx, cur][None, :, None] + scale * tr.vx[idx, cur][None, :, None] * t
    y = tr.y[idx, cur][None, :, None] + scale * tr.vy[idx, cur][None, :, None] * t
    z = np.broadcast_to(tr.z[idx, cur][None, :, None], (K, N, steps))
    h = np.broadcast_to(tr.heading[idx, cur][None, :, None], (K, N, steps))
    return Rollouts(scenario.scenario_id, tr.object_id[idx], x, y, z, h)


def red_light_rollouts(scenario: Scenario, *, num_rollouts: int = NUM_ROLLOUTS,
                       steps: int = NUM_SIM_STEPS, fraction: float = 0.5, speed: float = 4.0,
                       seed: int = 0) -> Rollouts:
    """Log-drift rollouts in which, with probability ``fraction`` per rollout and evaluated
    vehicle, the vehicle instead drives along a lane that has a red signal at the current
    step, from 15-16 m before its stop point at ``speed`` to 2.5 ``speed`` m/s (so it runs the
    light when the signal stays red). Without red signals this is :func:`log_drift_rollouts`."""
    from mps_opt.data.agents import eval_agent_ids
    from mps_opt.data.types import ObjectType

    base = log_drift_rollouts(scenario, num_rollouts=num_rollouts, steps=steps, seed=seed)
    tl, cur = scenario.traffic_lights, scenario.current_time_index
    red = [(int(tl.lane_id[cur, k]), tl.stop_point[cur, k])
           for k in np.flatnonzero(tl.valid[cur]) if int(tl.state[cur, k]) in (1, 4)]
    lanes = scenario.road_map.lane_by_id()
    red = [(lanes[i], p) for i, p in red if i in lanes and len(lanes[i].points) >= 2]
    if not red:
        return base
    rng = np.random.default_rng(seed + 1)
    x, y, z, h = (np.array(a) for a in (base.x, base.y, base.z, base.heading))
    col = {int(o): i for i, o in enumerate(base.object_id)}
    tr = scenario.tracks
    vehicles = [col[int(o)] for o in eval_agent_ids(scenario)
                if tr.object_type[tr.index_of([o])[0]] == ObjectType.VEHICLE]
    for k in range(num_rollouts):
        for i in vehicles:
            if rng.random() >= fraction:
                continue
            lane, stop = red[rng.integers(len(red))]
            pts = lane.points
            arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts[:, :2], axis=0),
                                                                  axis=1))])
            s_stop = arc[np.argmin(np.linalg.norm(pts[:, :2] - stop[:2], axis=1))]
            v = speed * rng.uniform(1.0, 2.5)
            s = s_stop - 15.0 - rng.uniform(0.0, 1.0) + v * 0.1 * np.arange(1, steps + 1)
            # Along the lane, extended straight before its start and after its end (a
            # controlled lane usually starts at its stop line).
            seg = np.clip(np.searchsorted(arc, s, side="right") - 1, 0, len(pts) - 2)
            d = pts[seg + 1] - pts[seg]
            u = (s - arc[seg]) / np.maximum(arc[seg + 1] - arc[seg], 1e-9)
            p = pts[seg] + u[:, None] * d
            x[k, i], y[k, i], z[k, i] = p[:, 0], p[:, 1], p[:, 2]
            h[k, i] = np.arctan2(d[:, 1], d[:, 0])
    return Rollouts(base.scenario_id, base.object_id, x, y, z, h)
