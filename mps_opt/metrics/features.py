"""Per-step metric features of the logged scene and of every rollout, computed together.

Sample 0 is the log (its future validity is the log's), samples 1..K are the rollouts (valid
at every simulated step). Every sample carries the 11 logged history steps in front of its
80 future steps, so finite differences at the first future steps use the history; the
features are then cut to the future steps. Box sizes are the log's at the current step.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np

from mps_opt.data.agents import eval_agent_ids, sim_agent_indices, wosac_mismatch
from mps_opt.data.types import ObjectType, Scenario
from mps_opt.errors import MpsOptError, RolloutsError
from mps_opt.metrics import interaction, kinematics, road
from mps_opt.rollouts import Rollouts

STEP_SECONDS = 0.1


def f32(a) -> np.ndarray:
    """Rounded to float32 (returned as float64): the official code converts every
    coordinate of the scenario and of the submission (whose proto stores float32) to
    float32 tensors, and a rounding of 0.5 mm at 8 km from the origin can move a value
    across a histogram edge."""
    return np.asarray(a, dtype=np.float32).astype(np.float64)
MAP_BLOCK = 40_000  # agent-steps per block of the map features


@dataclass(frozen=True)
class SceneSamples:
    """Log + rollouts of the simulated agents, with the logged history prepended.

    x, y, z, heading: [S, N, H+F] (m, rad), S = 1 + K; valid: [S, N, H+F]; log_valid:
    [N, H+F]; length, width, height: [N] (m, at the current step); object_type,
    object_id: [N]; eval_index: [E] indices into N; current: the current step H-1.
    """

    x: np.ndarray
    y: np.ndarray
    z: np.ndarray
    heading: np.ndarray
    valid: np.ndarray
    log_valid: np.ndarray
    length: np.ndarray
    width: np.ndarray
    height: np.ndarray
    object_type: np.ndarray
    object_id: np.ndarray
    eval_index: np.ndarray
    current: int

    @property
    def num_rollouts(self) -> int:
        return self.x.shape[0] - 1


def scene_samples(scenario: Scenario, rollouts: Rollouts) -> SceneSamples:
    """Align the rollouts with the scenario's sim agents (track order)."""
    tr = scenario.tracks
    cur = scenario.current_time_index
    mismatch = wosac_mismatch(scenario)
    if mismatch:  # e.g. a nuScenes or nuPlan scene: the scores are not comparable
        warnings.warn(f"{scenario.source or scenario.scenario_id}: {mismatch}", stacklevel=3)
    idx = sim_agent_indices(scenario)
    ids = tr.object_id[idx]
    pos = {int(o): i for i, o in enumerate(rollouts.object_id)}
    missing = [int(o) for o in ids if int(o) not in pos]
    if missing or len(pos) != len(ids):
        extra = sorted(set(pos) - set(int(o) for o in ids))
        raise RolloutsError(f"rollouts of {rollouts.scenario_id!r} do not simulate the sim "
                            f"agents of the scenario: missing {missing[:10]}, "
                            f"extra {extra[:10]}")
    F = rollouts.num_steps
    if cur + 1 + F > tr.num_steps:
        raise RolloutsError(f"{F} rollout steps but the scenario has only "
                            f"{tr.num_steps - cur - 1} future steps to score them against")
    T = cur + 1 + F
    order = np.array([pos[int(o)] for o in ids], dtype=np.int64)
    K = rollouts.num_rollouts

    def stack(log_field, sim_field):
        log = f32(log_field[idx, :T])
        sim = np.concatenate([np.broadcast_to(log[None, :, :cur + 1], (K, len(idx), cur + 1)),
                              f32(sim_field[:, order])], axis=2)
        return np.concatenate([log[None], sim], axis=0)

    log_valid = tr.valid[idx, :T]
    valid = np.concatenate([
        log_valid[None],
        np.concatenate([np.broadcast_to(log_valid[None, :, :cur + 1], (K, len(idx), cur + 1)),
                        np.ones((K, len(idx), F), dtype=bool)], axis=2)], axis=0)
    eval_ids = eval_agent_ids(scenario)
    where = {int(o): i for i, o in enumerate(ids)}
    not_sim = [int(o) for o in eval_ids if int(o) not in where]
    if not_sim:
        raise RolloutsError(f"evaluated agents {not_sim} are not valid at the current step")
    return SceneSamples(
        x=stack(tr.x, rollouts.x), y=stack(tr.y, rollouts.y), z=stack(tr.z, rollouts.z),
        heading=stack(tr.heading, rollouts.heading), valid=valid, log_valid=log_valid,
        length=f32(tr.length[idx, cur]), width=f32(tr.width[idx, cur]),
        height=f32(tr.height[idx, cur]),
        object_type=tr.object_type[idx], object_id=ids,
        eval_index=np.array([where[int(o)] for o in eval_ids], dtype=np.int64), current=cur)


@dataclass(frozen=True)
class Features:
    """Future-step features of the evaluated agents, [S, E, F] each (sample 0 = log).

    valid: [E, F] log validity of the future steps. ade: [K, E] (m) over every valid
    logged step, history included. object_type: [E].
    """

    valid: np.ndarray
    object_type: np.ndarray
    ade: np.ndarray
    linear_speed: np.ndarray
    linear_acceleration: np.ndarray
    angular_speed: np.ndarray
    angular_acceleration: np.ndarray
    distance_to_nearest_object: np.ndarray
    time_to_collision: np.ndarray
    distance_to_road_edge: np.ndarray
    traffic_light_violation: np.ndarray | None

    @property
    def collision_per_step(self) -> np.ndarray:
        return self.distance_to_nearest_object < interaction.COLLISION_DISTANCE_THRESHOLD

    @property
    def offroad_per_step(self) -> np.ndarray:
        return self.distance_to_road_edge > road.OFFROAD_DISTANCE_THRESHOLD

    @property
    def is_vehicle(self) -> np.ndarray:
        return self.object_type == ObjectType.VEHICLE


def compute_features(scenario: Scenario, rollouts: Rollouts, *,
                     traffic_lights: bool = True,
                     distance_cap: float | None = None) -> Features:
    """All features the scorer needs. ``distance_cap``: see
    :func:`interaction.distance_to_nearest_object`."""
    sm = scene_samples(scenario, rollouts)
    ev = sm.eval_index
    fut = slice(sm.current + 1, None)

    # Kinematics of the evaluated agents on history + future, then cut.
    kin = kinematics.kinematic_features(sm.x[:, ev], sm.y[:, ev], sm.z[:, ev],
                                        sm.heading[:, ev], STEP_SECONDS)
    speed, accel, ang_speed, ang_accel = (k[..., fut] for k in kin)

    # ADE over every valid logged step of the whole sequence (zero error in the history).
    lv = sm.log_valid[ev]
    err = np.sqrt((sm.x[1:, ev] - sm.x[0, ev]) ** 2 + (sm.y[1:, ev] - sm.y[0, ev]) ** 2
                  + (sm.z[1:, ev] - sm.z[0, ev]) ** 2)
    ade = np.where(lv, err, 0.0).sum(-1) / lv.sum(-1)

    # Interactions among all simulated objects, future steps only (distances are per step;
    # the speed used by time to collision is the planar central difference).
    xf, yf, hf, vf = sm.x[..., fut], sm.y[..., fut], sm.heading[..., fut], sm.valid[..., fut]
    dist = interaction.distance_to_nearest_object(xf, yf, hf, sm.length, sm.width, vf, ev,
                                                  cap=distance_cap)
    planar = kinematics.kinematic_features(sm.x, sm.y, np.zeros_like(sm.x), sm.heading,
                                           STEP_SECONDS)[0][..., fut]
    ttc = interaction.time_to_collision(xf, yf, hf, planar, sm.length, sm.width, vf, ev)

    # Map, in blocks of samples so memory stays bounded for many agents.
    if not any(len(e.points) >= 2 for e in scenario.road_map.road_edges):
        # The official code raises too ("Missing road edges").
        raise MpsOptError(f"scenario {scenario.scenario_id!r} has no road edges: the "
                          "offroad features (and so the official metric) are undefined")
    edges = road.RoadEdges.from_polylines([f32(e.points) for e in scenario.road_map.road_edges])
    lanes = (road.LaneSegments.from_lanes(scenario.road_map.lanes) if traffic_lights
             else None)
    S, E, T = sm.x.shape[0], len(ev), sm.x.shape[2]
    dre = np.empty((S, E, T - sm.current - 1))
    tl = np.zeros((S, E, T - sm.current - 1), dtype=bool) if traffic_lights else None
    step = max(1, MAP_BLOCK // max(1, E * T))
    for s0 in range(0, S, step):
        b = slice(s0, min(S, s0 + step))
        dre[b] = road.distance_to_road_edge(
            xf[b][:, ev], yf[b][:, ev], sm.z[b][:, ev][..., fut], hf[b][:, ev],
            sm.length[ev], sm.width[ev], sm.height[ev], vf[b][:, ev], edges)
        if traffic_lights:
            tl[b] = road.red_light_violation(sm.x[b][:, ev], sm.y[b][:, ev],
                                             sm.valid[b][:, ev], lanes,
                                             scenario.traffic_lights)[..., fut]
    return Features(valid=lv[:, fut], object_type=sm.object_type[ev], ade=ade,
                    linear_speed=speed, linear_acceleration=accel, angular_speed=ang_speed,
                    angular_acceleration=ang_accel, distance_to_nearest_object=dist,
                    time_to_collision=ttc, distance_to_road_edge=dre,
                    traffic_light_violation=tl)
