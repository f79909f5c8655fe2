"""The formulation interface: how the factor graph of one MPS call becomes problems,
and the refined, selected answer it returns.

The simulator calls ``build_formulation(formulation_config, solver_config)`` once and
then ``refine(history, proposals, rng)`` at every replan with all K rollouts batched.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from mps_opt.factors.graph import FACTOR_TYPES
from mps_opt.problems import ProblemClass, SmoothingWeights
from mps_opt.proposals.base import ProposalSet
from mps_opt.scene import SceneHistory

__all__ = ["FACTOR_TYPES", "FactorWeightsConfig", "FieldConfig", "Formulation",
           "FormulationConfig", "Refinement"]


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
      e.g. the factorized selection's energies per stage and BP convergence.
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

    def refine(self, history: SceneHistory, proposals: ProposalSet,
               rng: np.random.Generator) -> Refinement: ...


# ----------------------------------------------------------------------------- configs

class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class FactorWeightsConfig(_Strict):
    """Weights of the factors (paper defaults). Energy = weight * |r|^2."""

    motion: float = Field(1.0, ge=0)
    goal: float = Field(1.0, ge=0)
    linear_motion: float = Field(1.0, ge=0)
    velocity_change: float = Field(2.0, ge=0)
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
    """

    length_scale: float = Field(1.0, gt=0)
    width_scale: float = Field(1.0, gt=0)
    cutoff: float = Field(3.0, gt=0)
    road_edge_spacing: float = Field(0.5, gt=0)
    obstacle_neighbors: int = Field(8, ge=1)
    grid_cell: float = Field(1.0, gt=0)
    min_speed: float = Field(0.5, ge=0)


class FormulationConfig(_Strict):
    """Fields every formulation preset has. Subclasses add their own."""

    name: str
    solver: str = "closed_form"
    dt: float = Field(0.1, gt=0)
    temperature: float = Field(1.0, ge=0)  # softmin temperature; 0 -> argmin
    threads: int = Field(2, ge=1)  # threads of the scoring stage (f_O beside f_C)
    weights: FactorWeightsConfig = FactorWeightsConfig()
    field: FieldConfig = FieldConfig()
