"""``two_step`` (the paper): smooth every agent of every candidate with the configured
least-squares backend, freeze, score with all factors (f_O and f_C included), draw j*
from softmin(E / temperature) per rollout."""

from __future__ import annotations

import time
from collections import Counter

import numpy as np

from mps_opt.factors.graph import (CandidateBatch, EdgeSettings, FactorWeights, Scorer,
                                   field_params, prepare)
from mps_opt.formulations.base import FormulationConfig, Refinement, SolverSlot
from mps_opt.formulations.selection import softmin_draw
from mps_opt.problems import ProblemClass, SmoothingProblem, SolveStatus
from mps_opt.proposals.base import ProposalSet
from mps_opt.scene import STEP_SECONDS, SceneHistory


class TwoStepConfig(FormulationConfig):
    name: str = "two_step"


def empty_refinement(K: int, J: int, N: int, F: int, status: SolveStatus) -> Refinement:
    """The answer when there is nothing to refine (no agents or no candidates)."""
    from mps_opt.factors.graph import FACTOR_TYPES

    return Refinement(np.zeros((K, N, F, 4)), np.zeros(K, np.int64),
                      np.zeros((K, J)) if N == 0 else np.full((K, J), np.inf),
                      {k: np.zeros((K, J)) for k in FACTOR_TYPES},
                      {status.value: K}, 0, {})


def selected_world(states: np.ndarray, chosen: np.ndarray, batch: CandidateBatch) -> np.ndarray:
    """[K, N, F, 4] the chosen candidates' states in the world frame (float64)."""
    K = states.shape[0]
    return frame_to_world(states[np.arange(K), chosen], batch)


def frame_to_world(traj: np.ndarray, batch: CandidateBatch) -> np.ndarray:
    """[K, N, F, 4] scene-frame states -> world frame (float64); absent agents are held
    where they are, at zero velocity."""
    traj = np.array(traj, dtype=np.float64)
    traj[..., :2] += batch.origin
    absent = ~batch.present
    if absent.any():
        held = batch.current[..., :2] + batch.origin
        traj[absent] = np.concatenate(
            [np.repeat(held[absent][:, None], traj.shape[2], 1),
             np.zeros(traj[absent].shape[:-1] + (2,))], -1)
    return traj


def scorer_from(config: FormulationConfig) -> Scorer:
    return Scorer(FactorWeights.from_config(config.weights, STEP_SECONDS),
                  field_params(config.field), EdgeSettings.from_config(config.field),
                  threads=config.threads)


def unusable_candidates(batch: CandidateBatch) -> np.ndarray:
    """[K, J] candidates with no usable agent although some agents are present."""
    return ~batch.usable.any(-1) & batch.present.any(-1)[:, None]


def status_counts(res, total: int, non_finite: int = 0) -> dict[str, int]:
    """SolveStatus value -> count of a SolveResult's items (``total`` if it has one status),
    plus ``non_finite_solution`` for the trajectories replaced after the solve."""
    counts = Counter(res.statuses.ravel().tolist()) if res.statuses is not None \
        else Counter({res.status.value: total})
    counts = {str(getattr(k, "value", k)): int(v) for k, v in counts.items()}
    if non_finite:
        counts["non_finite_solution"] = non_finite
    return counts


class TwoStep:
    """Smooth (closed_form, gauss_newton, ...) -> score -> softmin."""

    Config = TwoStepConfig
    name = "two_step"
    problem_class = ProblemClass.LEAST_SQUARES
    solvers = {"backend": SolverSlot("solver", ProblemClass.LEAST_SQUARES)}

    def __init__(self, config: TwoStepConfig, backend):
        """``backend``: a constructed least-squares solver backend (the smoothing)."""
        self.config = config
        self.backend = backend
        self.scorer = scorer_from(self.config)

    def smooth(self, batch: CandidateBatch):
        """SolveResult with solution [K, J, N, F, 4] (frame)."""
        K, J, N, F = batch.shape
        problem = SmoothingProblem(
            anchors=batch.anchors, goals=batch.goals,
            current=np.broadcast_to(batch.current[:, None], (K, J, N, 4)),
            weights=self.scorer.weights.smoothing)
        return self.backend.solve(problem)

    def smooth_with_fallback(self, batch: CandidateBatch):
        """(SolveResult, states [K, J, N, F, 4], non-finite count): the smoothed states,
        with trajectories a failed backend left non-finite replaced by the anchors (and
        counted, whatever status the backend gave them)."""
        res = self.smooth(batch)
        states = np.asarray(res.solution)
        non_finite = 0
        if not np.isfinite(states).all():
            fd = batch.finite_difference_states()
            non_finite = int((~np.isfinite(states).all((-1, -2)) & batch.present[:, None]).sum())
            states = np.where(np.isfinite(states), states, fd)
        return res, states, non_finite

    def refine(self, history: SceneHistory, proposals: ProposalSet,
               rng: np.random.Generator) -> Refinement:
        t0 = time.perf_counter()
        K, J, N, F = proposals.anchors.shape[:4]
        if N == 0 or J == 0:
            rng.random(K)  # keep the generator stream independent of the scene
            return empty_refinement(K, J, N, F, SolveStatus.SKIPPED)
        batch = prepare(history, proposals, STEP_SECONDS)
        t1 = time.perf_counter()
        res, states, non_finite = self.smooth_with_fallback(batch)
        t2 = time.perf_counter()
        totals, _ = self.scorer.energies(states, batch, history.scenario)
        E = sum(totals.values())
        E = np.where(unusable_candidates(batch) | ~np.isfinite(E), np.inf, E)
        t3 = time.perf_counter()
        chosen, _ = softmin_draw(E, self.config.temperature, rng)
        traj = selected_world(states, chosen, batch)
        t4 = time.perf_counter()
        counts = status_counts(res, K * J * N, non_finite)
        return Refinement(traj, chosen, E, totals, counts,
                          batch.fallbacks + non_finite, {"prepare": t1 - t0, "smooth": t2 - t1,
                                            "score": t3 - t2, "select": t4 - t3},
                          res.iterations)
