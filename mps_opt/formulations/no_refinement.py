"""``no_refinement`` (the paper's "MTR+RAND" row): one candidate uniformly at random per
rollout, used as proposed: the states are the anchors with velocities by finite
differences from the current position. The energies of every candidate are still
computed (``score: false`` skips them) so runs can be compared."""

from __future__ import annotations

import time

import numpy as np

from mps_opt.factors.graph import prepare
from mps_opt.formulations.base import FormulationConfig, Refinement
from mps_opt.formulations.selection import uniform_draw
from mps_opt.formulations.two_step import (empty_refinement, scorer_from, selected_world,
                                           unusable_candidates)
from mps_opt.problems import ProblemClass, SolveStatus
from mps_opt.proposals.base import ProposalSet
from mps_opt.scene import STEP_SECONDS, SceneHistory


class NoRefinementConfig(FormulationConfig):
    name: str = "no_refinement"
    score: bool = True


class NoRefinement:
    Config = NoRefinementConfig
    name = "no_refinement"
    problem_class = ProblemClass.LEAST_SQUARES  # nothing is solved

    solvers: dict = {}  # nothing is solved

    def __init__(self, config: NoRefinementConfig):
        self.config = config
        self.scorer = scorer_from(self.config)

    def refine(self, history: SceneHistory, proposals: ProposalSet,
               rng: np.random.Generator) -> Refinement:
        t0 = time.perf_counter()
        K, J, N, F = proposals.anchors.shape[:4]
        if N == 0 or J == 0:
            rng.integers(0, max(J, 1), size=K)
            return empty_refinement(K, J, N, F, SolveStatus.SKIPPED)
        chosen = uniform_draw(K, J, rng)
        batch = prepare(history, proposals, STEP_SECONDS)
        states = batch.finite_difference_states()
        t1 = time.perf_counter()
        totals, _ = self.scorer.energies(states, batch, history.scenario,
                                         smooth=self.config.score, score=self.config.score)
        E = sum(totals.values())
        E = np.where(unusable_candidates(batch), np.inf, E)
        t2 = time.perf_counter()
        traj = selected_world(states, chosen, batch)
        return Refinement(traj, chosen, E, totals, {SolveStatus.SKIPPED.value: K * J * N},
                          batch.fallbacks, {"prepare": t1 - t0, "score": t2 - t1,
                                            "select": time.perf_counter() - t2}, 0)
