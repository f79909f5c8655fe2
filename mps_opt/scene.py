"""What a policy sees at one replan: the agents' past, batched over rollouts.

The closed-loop simulator builds a :class:`SceneHistory` at every replan from the logged
history (steps 0..current_time_index) followed by what has been simulated so far; the
proposal model and the formulation read only this (never the logged future).

Axis order: rollout K, agent N, time H (history steps, oldest first, the last one is
"now"), feature.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from mps_opt.data.types import Scenario


# The simulation step (s): the 10 Hz of the Waymo Open Motion Dataset logs and of the
# challenge's rollouts. The loop and every formulation use this one value.
STEP_SECONDS = 0.1

@dataclass(frozen=True)
class SceneHistory:
    """Past states of the N simulated agents in K rollouts.

    scenario: the static scene (map, traffic lights, logged tracks, metadata). Only the
      map, traffic-light states up to ``step`` and per-agent constants may be used.
    agent_index: [N] track indices of the simulated agents in ``scenario.tracks``.
    step: the scenario step index of "now" (10 at the first replan).
    xy: [K, N, H, 2] positions (m). z: [K, N] height of the box center (m), held.
    velocity: [K, N, H, 2] (m/s). heading: [K, N, H] (rad, wrapped to [-pi, pi]).
    valid: [K, N, H] observed (logged history) or simulated (always valid).
    length, width, height: [N] box size (m) at the current logged step.
    agent_type: [N] ObjectType values.
    dt: step length (s).
    """

    scenario: Scenario
    agent_index: np.ndarray
    step: int
    xy: np.ndarray
    z: np.ndarray
    velocity: np.ndarray
    heading: np.ndarray
    valid: np.ndarray
    length: np.ndarray
    width: np.ndarray
    height: np.ndarray
    agent_type: np.ndarray
    dt: float = STEP_SECONDS

    @property
    def num_rollouts(self) -> int:
        return self.xy.shape[0]

    @property
    def num_agents(self) -> int:
        return self.xy.shape[1]

    @property
    def current_state(self) -> np.ndarray:
        """[K, N, 4] s^0 = [x, y, vx, vy] at "now"."""
        return np.concatenate([self.xy[:, :, -1], self.velocity[:, :, -1]], axis=-1)

    @property
    def current_heading(self) -> np.ndarray:
        return self.heading[:, :, -1]

    def replace(self, **changes) -> "SceneHistory":
        return dataclasses.replace(self, **changes)


def initial_history(scenario: Scenario, agent_index: np.ndarray, num_rollouts: int,
                    dt: float = STEP_SECONDS) -> SceneHistory:
    """The logged history up to the current step, repeated for every rollout.

    Invalid logged steps are zero with ``valid`` False; the current step is valid for
    every sim agent by definition.
    """
    tr = scenario.tracks
    now = scenario.current_time_index
    sl = (agent_index, slice(0, now + 1))
    xy = np.stack([tr.x[sl], tr.y[sl]], -1)
    vel = np.stack([tr.vx[sl], tr.vy[sl]], -1)
    rep = lambda a: np.repeat(a[None], num_rollouts, axis=0)  # noqa: E731
    return SceneHistory(
        scenario=scenario,
        agent_index=np.asarray(agent_index, dtype=np.int64),
        step=now,
        xy=rep(xy),
        z=rep(tr.z[agent_index, now]),
        velocity=rep(vel),
        heading=rep(tr.heading[sl]),
        valid=rep(tr.valid[sl]),
        length=tr.length[agent_index, now].copy(),
        width=tr.width[agent_index, now].copy(),
        height=tr.height[agent_index, now].copy(),
        agent_type=tr.object_type[agent_index].copy(),
        dt=dt,
    )
