"""Constant-velocity proposals with optional Gaussian noise on speed and heading.

Each sample j of agent n in rollout k moves in a straight line from the current position
at speed ``|v| + speed_noise * e1`` (m/s, clipped at 0) in the direction of the current
velocity rotated by ``heading_noise * e2`` (rad), e1, e2 ~ N(0, 1) drawn per (k, j, n).
With zero noise every sample is the same line. The goal is the last anchor. log_prob is
the sum over agents of the standard-normal log density of the drawn noise (0 without
noise: the distribution is a point mass).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mps_opt.kinematics import constant_velocity_positions
from mps_opt.proposals.base import ProposalSet
from mps_opt.scene import SceneHistory

_LOG_2PI = float(np.log(2 * np.pi))


def constant_velocity_anchors(xy: np.ndarray, speed: np.ndarray, direction: np.ndarray,
                              horizon: int, dt: float) -> np.ndarray:
    """[..., F, 2] straight-line anchors: xy [..., 2] + speed [...] * direction [..., 2]
    (unit) * t, t = dt * (1..F)."""
    return constant_velocity_positions(xy, speed[..., None] * direction, horizon, dt)


def current_direction(history: SceneHistory, min_speed: float = 0.2) -> tuple[np.ndarray, np.ndarray]:
    """Speed [K, N] (m/s) and unit direction [K, N, 2] of motion at "now": the velocity
    direction when moving faster than ``min_speed``, else the box heading."""
    v = history.velocity[:, :, -1]
    speed = np.linalg.norm(v, axis=-1)
    h = history.heading[:, :, -1]
    hd = np.stack([np.cos(h), np.sin(h)], -1)
    moving = speed > min_speed
    direction = np.where(moving[..., None], v / np.maximum(speed, 1e-9)[..., None], hd)
    return speed, direction


@dataclass
class ConstantVelocityProposal:
    """Straight lines at the current velocity. speed_noise (m/s), heading_noise (rad)."""

    speed_noise: float = 0.0
    heading_noise: float = 0.0
    name: str = "constant_velocity"

    def __post_init__(self):
        if self.speed_noise < 0 or self.heading_noise < 0:
            raise ValueError("constant_velocity: speed_noise and heading_noise must be >= 0")

    def propose(self, history: SceneHistory, horizon: int, num_samples: int,
                rng: np.random.Generator) -> ProposalSet:
        K, N = history.num_rollouts, history.num_agents
        J = int(num_samples)
        speed, direction = current_direction(history)
        xy = history.xy[:, :, -1]
        log_prob = np.zeros((K, J))
        sp = np.broadcast_to(speed[:, None], (K, J, N))
        dirs = np.broadcast_to(direction[:, None], (K, J, N, 2))
        if self.speed_noise > 0 or self.heading_noise > 0:
            e = rng.standard_normal((2, K, J, N))
            sp = np.maximum(sp + self.speed_noise * e[0], 0.0)
            a = self.heading_noise * e[1]
            c, s = np.cos(a), np.sin(a)
            dirs = np.stack([c * dirs[..., 0] - s * dirs[..., 1],
                             s * dirs[..., 0] + c * dirs[..., 1]], -1)
            used = [e[i] for i, sd in enumerate((self.speed_noise, self.heading_noise)) if sd > 0]
            log_prob = sum((-0.5 * (u * u) - 0.5 * _LOG_2PI).sum(-1) for u in used)
        anchors = constant_velocity_anchors(
            np.broadcast_to(xy[:, None], (K, J, N, 2)), sp, dirs, horizon, history.dt)
        return ProposalSet(
            anchors=anchors, goals=anchors[..., -1, :].copy(), log_prob=log_prob,
            valid=np.ones((K, J, N), dtype=bool))
