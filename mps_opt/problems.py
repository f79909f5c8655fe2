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


def _float_csc(M):
    """M as a float64 CSC matrix with sorted indices: M itself where it is one already
    (a caller that builds many QPs on one cached matrix keeps that object, and backends
    may cache what they derive from it), else a CSC copy."""
    import scipy.sparse as sp

    if isinstance(M, sp.csc_matrix) and M.dtype == np.float64 and M.has_sorted_indices:
        return M
    M = sp.csc_matrix(M, dtype=np.float64)
    M.sort_indices()
    return M


@dataclass(frozen=True)
class QuadraticProgram:
    """A convex QP ``minimize 0.5 x'Px + q'x  subject to  l <= Ax <= u``, batched.

    The batch items share one sparsity pattern (so a backend sets up once and then only
    updates vectors / matrix values per item).

    P: scipy.sparse [n, n], symmetric; backends use its upper triangle. Stored as CSC.
    A: scipy.sparse [m, n] (m may be 0). Stored as CSC with sorted indices.
    q: [B..., n] or [n]; l, u: [B..., m] or [m] (``+-inf`` for a missing side).
    A_values: optional [B..., nnz(A)] per-item values of A in A's CSC data order.
    P_values: optional [B..., nnz(triu(P))] per-item values of the upper triangle of P in
      CSC data order.
    valid: optional [B...] items to solve; the others get ``initial`` (or zeros) and the
      status SKIPPED.
    initial: optional [B..., n] warm start.
    initial_dual: optional [B..., m] warm start of the row multipliers, in OSQP's sign
      convention (negative where the lower bound binds, positive at the upper, zero on
      inactive rows); backends without a dual warm start ignore it. Those that report
      multipliers put them in ``extras["dual"]`` in the same convention.
    variable_shape: when set, the first prod(variable_shape) variables are reshaped to
      ``[B..., *variable_shape]`` in the result's ``solution`` (the full x goes to
      ``extras["x"]``); e.g. ``(F, 4)`` for a trajectory.
    offset: optional [B..., *variable_shape] added to the reshaped solution (the lowering
      solves in a frame local to the current state and shifts back with this).
    constant: optional [B...] objective constant (so 0.5 x'Px + q'x + constant is the
      energy of the factor graph the QP came from).
    """

    P: Any
    q: np.ndarray
    A: Any
    l: np.ndarray
    u: np.ndarray
    A_values: np.ndarray | None = None
    P_values: np.ndarray | None = None
    valid: np.ndarray | None = None
    initial: np.ndarray | None = None
    initial_dual: np.ndarray | None = None
    variable_shape: tuple[int, ...] | None = None
    offset: np.ndarray | None = None
    constant: np.ndarray | None = None

    problem_class = ProblemClass.QP

    def __post_init__(self):
        P, A = _float_csc(self.P), _float_csc(self.A)
        n = P.shape[0]
        if P.shape != (n, n) or A.shape[1] != n:
            raise ValueError(f"QuadraticProgram: P {P.shape} and A {A.shape} do not match")
        m = A.shape[0]
        q = np.asarray(self.q, dtype=np.float64)
        l = np.asarray(self.l, dtype=np.float64)
        u = np.asarray(self.u, dtype=np.float64)
        if q.shape[-1:] != (n,) or l.shape[-1:] != (m,) or u.shape[-1:] != (m,):
            raise ValueError(f"QuadraticProgram: q {q.shape}, l {l.shape}, u {u.shape} do "
                             f"not match n={n}, m={m}")
        object.__setattr__(self, "P", P)
        object.__setattr__(self, "A", A)
        object.__setattr__(self, "q", q)
        object.__setattr__(self, "l", l)
        object.__setattr__(self, "u", u)
        if self.initial_dual is not None and np.shape(self.initial_dual)[-1] != m:
            raise ValueError(f"QuadraticProgram: initial_dual has "
                             f"{np.shape(self.initial_dual)[-1]} values per item, A has {m} rows")
        if self.A_values is not None and np.shape(self.A_values)[-1] != A.nnz:
            raise ValueError(f"QuadraticProgram: A_values has {np.shape(self.A_values)[-1]} "
                             f"values per item, A has {A.nnz} nonzeros")

    @property
    def num_variables(self) -> int:
        return self.P.shape[0]

    @property
    def num_constraints(self) -> int:
        return self.A.shape[0]

    @property
    def batch_shape(self) -> tuple[int, ...]:
        shapes = [self.q.shape[:-1], self.l.shape[:-1], self.u.shape[:-1]]
        for extra in (self.A_values, self.P_values, self.valid, self.initial,
                      self.initial_dual):
            if extra is not None:
                shapes.append(np.shape(extra)[:-1] if extra is not self.valid
                              else np.shape(extra))
        return np.broadcast_shapes(*shapes)

    def item(self, name: str, flat_index: int) -> np.ndarray | None:
        """The vector ``name`` (q, l, u, A_values, P_values, initial, initial_dual) of one
        batch item, broadcasting the unbatched ones."""
        a = getattr(self, name)
        if a is None:
            return None
        a = np.asarray(a, dtype=np.float64)
        if a.ndim > 1:  # contiguous copies: C backends read raw memory
            a = np.broadcast_to(a, self.batch_shape + a.shape[-1:]).reshape(
                -1, a.shape[-1])[flat_index]
        return np.ascontiguousarray(a)

    def replace(self, **changes) -> "QuadraticProgram":
        return dataclasses.replace(self, **changes)


@dataclass(frozen=True)
class TrajectoryNLP:
    """The whole MPS factor graph of one joint candidate as a nonlinear program.

    Variables: the states ``s_i^t = [x, y, vx, vy]`` of the agents with ``valid`` set,
    over F steps (positions local to each agent's current position inside the backend).
    Objective: the smoothing factors f_M, f_G, f_L, f_A of those agents, plus the
    obstacle factor f_O over the listed road-edge points and the collision factor f_C
    over the listed ordered pairs, as Gaussian fields (mps_opt.factors.fields) with the
    max over points replaced by a smooth maximum (the backend's docstring says which).

    anchors: [N, F, 2], goals: [N, 2], current: [N, 4] (one frame, e.g. the scene frame).
    valid: [N] agents that are variables; the others stay at ``initial`` and must not
      appear in ``pairs``.
    initial: [N, F, 4] warm start, e.g. the smoothed proposal.
    heading: [N, F] headings the fields and boxes are rotated to (held fixed, rad).
    length, width: [N] box sizes (m).
    edge_points: [N, F, P, 2] road-edge points near each agent-step; ``edge_mask``
      [N, F, P] marks the real ones.
    pairs: [Q, 3] int (i, j, t): agent j's 9 box points in agent i's field at step t
      (ordered; list both orders for f_C as scored).
    length_scale, width_scale: field sigmas = scale * (length / 2, width / 2), at least
      5 cm (as mps_opt.factors.fields.FieldParams).
    smooth_max_temperature: tau of the log-mean-exp smooth max
      ``tau * log(mean exp(z / tau))``.
    """

    anchors: np.ndarray
    goals: np.ndarray
    current: np.ndarray
    valid: np.ndarray
    initial: np.ndarray
    heading: np.ndarray
    length: np.ndarray
    width: np.ndarray
    edge_points: np.ndarray
    edge_mask: np.ndarray
    pairs: np.ndarray
    weights: SmoothingWeights = SmoothingWeights()
    obstacle_weight: float = 1.0
    collision_weight: float = 1.0
    length_scale: float = 1.0
    width_scale: float = 1.0
    smooth_max_temperature: float = 0.05

    problem_class = ProblemClass.NLP
