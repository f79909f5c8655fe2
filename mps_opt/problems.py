"""Backend-neutral problem types and the shared solve result.

Formulations build these; solver backends solve them; neither imports the other.

Variables of one trajectory (one agent of one candidate): for steps t = 1..F the state
``s^t = [x, y, vx, vy]``; the known current state ``s^0`` is data, not a variable. The
array layout of a batched solution is ``[..., F, 4]`` with the batch axes in the fixed
order (rollout, candidate, agent).
"""

from __future__ import annotations

import dataclasses
import enum
from dataclasses import dataclass, field
from typing import Any

import numpy as np


class ProblemClass(str, enum.Enum):
    LEAST_SQUARES = "least_squares"  # linear or nonlinear least squares (smoothing)
    QP = "qp"  # convex quadratic program with linear constraints
    NLP = "nlp"  # general nonlinear program


class SolveStatus(str, enum.Enum):
    OPTIMAL = "optimal"
    OPTIMAL_INACCURATE = "optimal_inaccurate"
    MAX_ITERATIONS = "max_iterations"
    TIME_LIMIT = "time_limit"
    INFEASIBLE = "infeasible"
    NUMERICAL_ERROR = "numerical_error"
    INVALID_INPUT = "invalid_input"  # non-finite data, no agents, ...
    SKIPPED = "skipped"  # nothing to solve (e.g. no refinement)

    @property
    def ok(self) -> bool:
        return self in (SolveStatus.OPTIMAL, SolveStatus.OPTIMAL_INACCURATE, SolveStatus.SKIPPED)


@dataclass(frozen=True)
class SmoothingWeights:
    """Weights of the quadratic factors (paper defaults) and the step length dt (s)."""

    motion: float = 1.0  # f_M: s_xy^t - a^t, t = 1..F-1
    goal: float = 1.0  # f_G: s_xy^F - g
    linear_motion: float = 1.0  # f_L: s_xy^t - (s_xy^(t-1) + s_v^(t-1) dt)
    velocity_change: float = 2.0  # f_A: s_v^t - s_v^(t-1)
    dt: float = 0.1


@dataclass(frozen=True)
class SmoothingProblem:
    """The smooth part of the factor graph (f_M, f_G, f_L, f_A), batched.

    It is linear least squares in the states and separable per trajectory and per axis.

    anchors: [B..., F, 2] anchor positions a^1..a^F (m); a^F is not used by f_M.
    goals: [B..., 2] goal g (m).
    current: [B..., 4] known state s^0 = [x, y, vx, vy].
    valid: [B...] trajectories to solve; invalid ones are returned as given by ``initial``.
    initial: optional [B..., F, 4] starting point for iterative backends.
    """

    anchors: np.ndarray
    goals: np.ndarray
    current: np.ndarray
    weights: SmoothingWeights = SmoothingWeights()
    valid: np.ndarray | None = None
    initial: np.ndarray | None = None

    problem_class = ProblemClass.LEAST_SQUARES

    @property
    def horizon(self) -> int:
        return self.anchors.shape[-2]

    @property
    def batch_shape(self) -> tuple[int, ...]:
        return self.anchors.shape[:-2]


@dataclass(frozen=True)
class SolveResult:
    """What every backend returns.

    solution: the solved variables ([B..., F, 4] for trajectory problems).
    status: one status for the whole call; ``statuses`` optionally per batch item.
    iterations: iterations of the backend (max over the batch where batched).
    seconds: wall time of the solve (set-up included unless ``extras`` says otherwise).
    extras: backend-specific details (objective, primal residual, setup time, ...).
    """

    solution: np.ndarray
    status: SolveStatus
    iterations: int
    seconds: float
    backend: str
    statuses: np.ndarray | None = None
    extras: dict[str, Any] = field(default_factory=dict)

    def replace(self, **changes) -> "SolveResult":
        return dataclasses.replace(self, **changes)
