"""The formulation interface: how the factor graph of one MPS call becomes problems,
and the refined, selected answer it returns.

A formulation class declares its config model (``Config``) and the solvers it is built
with (``solvers``: constructor argument -> :class:`SolverSlot`). The config layer
(:mod:`mps_opt.build`) resolves the presets, constructs those backends and passes them
in: ``cls(config, **backends)``. A formulation never reads YAML or looks up a registry.
The simulator then calls ``refine(history, proposals, rng)`` at every replan with all K
rollouts batched.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any, ClassVar, Literal, Mapping, Protocol, runtime_checkable

import numpy as np
from pydantic import AliasChoices, BaseModel, ConfigDict, Field, model_validator

from mps_opt.factors.fields import FieldParams
from mps_opt.factors.graph import FACTOR_TYPES
from mps_opt.problems import ProblemClass, SmoothingWeights
from mps_opt.proposals.base import ProposalSet
from mps_opt.scene import STEP_SECONDS, SceneHistory

__all__ = ["FACTOR_TYPES", "FactorWeightsConfig", "FieldConfig", "Formulation",
           "FormulationConfig", "Refinement", "SolverSlot"]


@dataclass(frozen=True)
class SolverSlot:
    """A solver backend a formulation is constructed with.

    field: the formulation config field that names the solver preset (``"solver"``:
      the run's ``solver`` section when one is given). problem_class: what the backend
      must solve (checked before any scenario runs). fixed: backend options the
      formulation relies on (e.g. float64 for an exact comparison), applied over the
      preset's.
    """

    field: str
    problem_class: ProblemClass
    fixed: Mapping[str, Any] = field(default_factory=lambda: MappingProxyType({}))


@dataclass(frozen=True)
class Refinement:
    """What ``Formulation.refine`` returns for K rollouts, J candidates, N agents, F steps.

    trajectory: [K, N, F, 4] selected, refined states [x, y, vx, vy] for steps
      now+1..now+F (m, m/s, world frame).
    chosen: [K] index of the chosen candidate j*.
    energies: [K, J] total energy of each candidate (inf where not usable).
    factor_energies: per factor type of ``FACTOR_TYPES``: [K, J].
    status_counts: SolveStatus value -> count over this call.
    fallbacks: solves (trajectories) that fell back (to anchors, constant velocity, ...).
    seconds: stage wall times, e.g. {"smooth": .., "score": .., "select": ..}.
    iterations: solver iterations (max over the call).
    info: formulation diagnostics of this call (JSON-ready: numbers, lists, strings),
      e.g. the factorized selection's energies per stage and BP convergence, scp's and
      nlp's per refined candidate (``candidates``: iterations, merit or energy, status,
      fallback), constrained_qp's count of trajectories solved as QPs
      (``qp_trajectories``). The simulator writes them to run.json (``selection``).
    """

    trajectory: np.ndarray
    chosen: np.ndarray
    energies: np.ndarray
    factor_energies: dict[str, np.ndarray]
    status_counts: dict[str, int]
    fallbacks: int
    seconds: dict[str, float]
    iterations: int = 0
    info: dict = field(default_factory=dict)


@runtime_checkable
class Formulation(Protocol):
    name: str
    problem_class: ProblemClass
    solvers: ClassVar[Mapping[str, SolverSlot]]

    def refine(self, history: SceneHistory, proposals: ProposalSet,
               rng: np.random.Generator) -> Refinement: ...


# ----------------------------------------------------------------------------- configs

class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class FactorWeightsConfig(_Strict):
    """Weights of the factors (paper defaults). Energy = weight * |r|^2. The smoothing
    weights' defaults are those of :class:`mps_opt.problems.SmoothingWeights`."""

    motion: float = Field(SmoothingWeights.motion, ge=0)
    goal: float = Field(SmoothingWeights.goal, ge=0)
    linear_motion: float = Field(SmoothingWeights.linear_motion, ge=0)
    velocity_change: float = Field(SmoothingWeights.velocity_change, ge=0)
    obstacle: float = Field(1.0, ge=0)
    collision: float = Field(1.0, ge=0)

    def smoothing(self, dt: float) -> SmoothingWeights:
        return SmoothingWeights(self.motion, self.goal, self.linear_motion,
                                self.velocity_change, dt)


class FieldConfig(_Strict):
    """Gaussian fields of f_O and f_C (see mps_opt.factors.fields for the definition).

    length_scale, width_scale: sigma along / across the heading, as multiples of half the
      agent's length / width. cutoff: the field is 0 beyond this Mahalanobis radius.
    road_edge_spacing: road edges resampled to this spacing (m).
    obstacle_neighbors: road-edge points evaluated per state (nearest to its grid cell).
    grid_cell: cell size (m) of the road-edge neighbor grid.
    min_speed: below this speed (m/s) the heading is held (not from the velocity).
    The field defaults are those of :class:`mps_opt.factors.fields.FieldParams`.
    """

    length_scale: float = Field(FieldParams.length_scale, gt=0)
    width_scale: float = Field(FieldParams.width_scale, gt=0)
    cutoff: float = Field(FieldParams.cutoff, gt=0)
    road_edge_spacing: float = Field(0.5, gt=0)
    obstacle_neighbors: int = Field(8, ge=1)
    grid_cell: float = Field(1.0, gt=0)
    min_speed: float = Field(FieldParams.min_speed, ge=0)


class CandidateWorkersConfig(_Strict):
    """How the joint formulations (scp, nlp) spread a replan's refined candidates: each
    candidate is refined whole by one worker and the results are folded in the
    candidates' order, so the answers do not depend on either setting."""

    # candidates refined at once (``candidate_threads``: the key's earlier name)
    candidate_workers: int = Field(2, ge=1, validation_alias=AliasChoices(
        "candidate_workers", "candidate_threads"))
    # processes: forked workers (mps_opt.workers), each with its own GIL; threads: one
    # process (the QP solves of OSQP release the GIL, the Python around them does not;
    # nlp's CasADi is not thread-safe, so nlp on threads runs one at a time). Where no
    # process can be forked (off Linux, a daemonic or a Ray process) threads are used.
    candidate_pool: Literal["processes", "threads"] = "processes"


class FormulationConfig(_Strict):
    """Fields every formulation preset has, with the shared defaults (the paper's factor
    weights and field settings) that every preset starts from. Subclasses add their own.

    The step length is not a setting: it is the data's, ``mps_opt.scene.STEP_SECONDS``.
    """

    @model_validator(mode="before")
    @classmethod
    def _step_is_fixed(cls, data: Any) -> Any:
        # config.yaml files written before the step was fixed hold ``dt: 0.1``
        if isinstance(data, dict) and "dt" in data:
            if data["dt"] != STEP_SECONDS:
                raise ValueError(f"key 'dt': dt is not a setting: the step is {STEP_SECONDS} "
                                 f"s, the 10 Hz of the data (got {data['dt']!r})")
            data = {k: v for k, v in data.items() if k != "dt"}
        return data

    name: str
    solver: str = "closed_form"
    temperature: float = Field(1.0, ge=0)  # softmin temperature; 0 -> argmin
    threads: int = Field(2, ge=1)  # threads of the compiled scoring kernels
    weights: FactorWeightsConfig = FactorWeightsConfig()
    field: FieldConfig = FieldConfig()
