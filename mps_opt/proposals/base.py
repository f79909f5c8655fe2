"""The proposal-model interface: J joint future samples per rollout.

A proposal model is any object with ``propose(history, horizon, num_samples, rng)``
returning a :class:`ProposalSet`. Deterministic for a given generator state.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

from mps_opt.scene import SceneHistory


@dataclass(frozen=True)
class ProposalSet:
    """J joint samples for each of K rollouts, N agents, horizon F.

    anchors: [K, J, N, F, 2] anchor positions a^1..a^F (m, world frame), a^t at step
      ``history.step + t``.
    goals: [K, J, N, 2] goal positions (m).
    log_prob: [K, J] log-probability of each joint sample (sum over agents' modes).
    valid: [K, J, N] the sample is usable for that agent (finite, from a real mode).
    """

    anchors: np.ndarray
    goals: np.ndarray
    log_prob: np.ndarray
    valid: np.ndarray

    def __post_init__(self):
        K, J, N, F, two = self.anchors.shape
        if two != 2 or self.goals.shape != (K, J, N, 2):
            raise ValueError(f"bad ProposalSet shapes: anchors {self.anchors.shape}, "
                             f"goals {self.goals.shape}")
        if self.log_prob.shape != (K, J) or self.valid.shape != (K, J, N):
            raise ValueError(f"bad ProposalSet shapes: log_prob {self.log_prob.shape}, "
                             f"valid {self.valid.shape}, expected ({K}, {J}) and ({K}, {J}, {N})")

    @property
    def num_samples(self) -> int:
        return self.anchors.shape[1]

    @property
    def horizon(self) -> int:
        return self.anchors.shape[3]


@runtime_checkable
class ProposalModel(Protocol):
    name: str

    def propose(self, history: SceneHistory, horizon: int, num_samples: int,
                rng: np.random.Generator) -> ProposalSet: ...
