"""``scp``: all agents of a candidate jointly, smoothing plus collision and road-edge
terms, by sequential convex programming (see :mod:`mps_opt.formulations._scp` for the
merit, the convexification and the trust-region rule).

Only the best ``refine_top`` (M) candidates of each rollout after two_step scoring are
refined; the refined ones are re-scored with every factor (the Gaussian f_O and f_C
included) and j* is drawn by softmin among them. A candidate whose QPs all fail keeps
its two_step states (fallback), with the backend's status counted.

The candidates are independent problems: ``candidate_workers`` of them are refined at
once, each whole by one worker, and their results are folded in the candidates' order,
so the answers do not depend on the count or the pool (``candidate_pool``: forked
processes, the default, or threads; see
:class:`~mps_opt.formulations.base.CandidateWorkersConfig`). The road-edge grid and the
overlapping pairs of each rollout are built before the candidates, in the calling
process, and inherited by the workers.
"""

from __future__ import annotations

import numpy as np
from pydantic import Field

from mps_opt.formulations._joint import overlapping_now, refine_jointly, road_setup, two_step_for
from mps_opt.formulations._scp import CandidateScene, SCPSettings, scp_candidate, warm_pairs
from mps_opt.formulations.base import CandidateWorkersConfig, FormulationConfig, SolverSlot
from mps_opt.problems import ProblemClass
from mps_opt.scene import STEP_SECONDS


class SCPConfig(FormulationConfig, SCPSettings, CandidateWorkersConfig):
    """The scp preset: the shared factor settings, the SCP algorithm's knobs
    (:class:`~mps_opt.formulations._scp.SCPSettings`, passed to it as they are) and what
    is refined."""

    name: str = "scp"
    solver: str = "osqp"  # the QP backend of the convexified subproblems
    smoother: str = "closed_form"  # the two_step smoothing before the joint refinement
    refine_top: int = Field(1, ge=1)  # M: candidates per rollout refined jointly
    road_agent_types: list[str] = ["vehicle"]
    road_radius: float = Field(5.0, gt=0)
    road_grid_cell: float = Field(1.0, gt=0)
    # options passed to the backend's solve for the subproblems (keys of its config):
    # SCP steps need far less accuracy than the smoothing agreement tests
    qp_options: dict[str, float | int | bool | str] = {"eps_abs": 1e-4, "eps_rel": 1e-4,
                                                       "max_iter": 20000}


class SCP:
    Config = SCPConfig
    name = "scp"
    problem_class = ProblemClass.QP
    solvers = {"backend": SolverSlot("solver", ProblemClass.QP),
               "smoother": SolverSlot("smoother", ProblemClass.LEAST_SQUARES)}

    def __init__(self, config: SCPConfig, backend, smoother):
        """``backend``: the QP backend of the subproblems; ``smoother``: the
        least-squares backend of the two_step smoothing before the joint refinement."""
        self.config = config
        self.backend = backend
        self.two_step = two_step_for(self.config, smoother)
        c = self.config
        known = set(type(self.backend.config).model_fields)
        self._qp_options = {k: v for k, v in c.qp_options.items() if k in known}

    def refine(self, history, proposals, rng: np.random.Generator):
        c = self.config
        weights = c.weights.smoothing(STEP_SECONDS)
        cache: dict = {}

        def setup(batch, work):  # shared by the candidates, built before they are refined
            cache["road"] = road_setup(batch, history, c.road_agent_types, c.road_margin,
                                       c.road_radius, c.road_grid_cell)
            for k in sorted({k for k, _ in work}):
                cache[k] = overlapping_now(batch, k)
            if work:  # the compiled pair pass, loaded once here, not in every worker
                warm_pairs(scene_of(batch, *work[0]))

        def scene_of(batch, k, j):
            grid, kept, need = cache["road"]
            return CandidateScene(
                anchors=np.asarray(batch.anchors[k, j], np.float64),
                goals=np.asarray(batch.goals[k, j], np.float64), current=batch.current[k],
                heading0=batch.heading0[k], present=batch.present[k], length=batch.length,
                width=batch.width, road_kept=kept[k], road_need=need[k], grid=grid,
                origin=batch.origin, min_speed=c.field.min_speed, overlapping=cache[k])

        def one(batch, X0, k, j):
            scene = scene_of(batch, k, j)
            out = scp_candidate(X0, scene, weights, c, self.backend,
                                self._qp_options)
            info = {"iterations": out.iterations, "accepted": out.accepted,
                    "merit_start": out.merit_start, "merit": out.merit,
                    "violation_start": out.violation_start, "violation": out.violation,
                    "seconds": out.seconds, "status": out.status.value,
                    "reused": out.reused,
                    "certified": out.certified,
                    "skipped": out.skipped,
                    "fallback": out.accepted == 0 and not out.status.ok}
            return out.states, out.status, out.iterations, info

        return refine_jointly(self, history, proposals, rng, one, setup)
