"""``nlp``: the whole factor graph of a candidate (f_M, f_G, f_L, f_A, f_O, f_C of every
agent) as CasADi NLPs solved by IPOPT (one per independent group of agents, see below),
warm-started at the smoothed (two_step) proposal. The paper's max over points is the log-mean-exp smooth maximum (see
:mod:`mps_opt.factors.symbolic`); headings of fields and boxes are held at the warm
start.

Only the best ``refine_top`` (M) candidates of each rollout after two_step scoring are
refined; the refined ones are re-scored with the exact factors (mps_opt.factors) and j*
is drawn by softmin among them. The NLP holds the agents that have a collision pair
(centres within reach of each other's field, plus ``pair_buffer``) or road-edge points
near them at the warm start; the others keep their smoothing optimum (exact: without
f_O / f_C terms an agent's optimum is its smoothing optimum). A solve that fails, or
whose refined energy is higher than the warm start's, keeps the two_step states
(fallback) and counts its status.

The objective is a sum over agents (smoothing, f_O) and over pairs (f_C), so agents
that share no pair, directly or through others, are independent problems. With
``split_components`` (the default) each group of agents linked by pairs is its own NLP
and the agents without a pair share one more (:func:`agent_groups`): the same
stationarity conditions as the one joint NLP, but each group stops when it has
converged instead of iterating until the slowest one has, and the factorizations are
smaller. On the bundled scene (K = 2, lane_graph) a candidate's NLP had 8-16 groups;
the largest held 14-36 of ~48 agents. A group whose solve fails keeps its warm start
(the others keep their answers); the candidate reports the first failing group's
status, or the best status when none failed.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Literal

import numpy as np
from pydantic import Field

from mps_opt.factors.graph import edge_index
from mps_opt.formulations._joint import refine_jointly, two_step_for
from mps_opt.formulations.base import CandidateWorkersConfig, FormulationConfig, SolverSlot
from mps_opt.problems import ProblemClass, SolveStatus, TrajectoryNLP
from mps_opt.scene import STEP_SECONDS


class NLPConfig(FormulationConfig, CandidateWorkersConfig):
    name: str = "nlp"
    solver: str = "ipopt"
    smoother: str = "closed_form"
    refine_top: int = Field(1, ge=1)
    smooth_max_temperature: float = Field(0.05, gt=0)
    pair_buffer: float = Field(2.0, ge=0)  # m added to the pair / edge-point reach
    # CPU s per candidate (IPOPT max_cpu_time): a guard; the solver's max_iter ends the solves
    max_cpu_time: float = Field(60.0, gt=0)
    # an NLP stopped by max_iter / max_cpu_time: its iterate is used (when it does not
    # raise the exact energy), or the candidate falls back to its smoothed warm start
    on_max_iterations: Literal["use", "fallback"] = "use"
    # one NLP per group of agents linked by collision pairs (exact: the objective is
    # separable over the groups), else one NLP for the whole candidate
    split_components: bool = True


def agent_groups(nlp: TrajectoryNLP) -> list[np.ndarray]:
    """[N] bool masks, one per connected group of the agents with ``valid`` set under
    the pairs (largest first), then one mask for every valid agent without a pair (a
    pair-free agent's objective involves no other agent)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    valid = np.asarray(nlp.valid, bool)
    N = len(valid)
    pairs = np.asarray(nlp.pairs, np.int64).reshape(-1, 3)
    paired = np.zeros(N, bool)
    paired[pairs[:, 0]] = paired[pairs[:, 1]] = True
    paired &= valid
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(N, N))
    _, label = connected_components(graph, directed=False)
    labels, sizes = np.unique(label[paired], return_counts=True)
    groups = [paired & (label == c) for c in labels[np.argsort(-sizes, kind="stable")]]
    if (valid & ~paired).any():
        groups.append(valid & ~paired)
    return groups


def _group_nlp(nlp: TrajectoryNLP, mask: np.ndarray) -> TrajectoryNLP:
    """The NLP of the agents ``mask`` (a union of groups of :func:`agent_groups`)."""
    pairs = np.asarray(nlp.pairs, np.int64).reshape(-1, 3)
    return dataclasses.replace(nlp, valid=np.asarray(nlp.valid, bool) & mask,
                               pairs=pairs[mask[pairs[:, 0]]])


def candidate_nlp(cfg: NLPConfig, batch, scenario, scorer, X0, k: int, j: int) -> TrajectoryNLP:
    """The TrajectoryNLP of candidate (k, j) warm-started at X0 [N, F, 4] (scene frame)."""
    K, J, N, F = batch.shape
    fields = scorer.fields
    H = scorer.headings(X0[None, None].astype(np.float32),
                        _one(batch, k)).reshape(N, F).astype(np.float64)
    length, width = batch.length, batch.width
    reach = fields.reach(length, width) + cfg.pair_buffer
    half_diag = 0.5 * np.hypot(length, width)
    present = batch.present[k]
    iu, ju = np.nonzero(present[:, None] & present[None, :] & ~np.eye(N, dtype=bool))
    d2 = ((X0[iu, :, :2] - X0[ju, :, :2]) ** 2).sum(-1)  # [P, F]
    near = d2 < ((reach[iu] + half_diag[ju]) ** 2)[:, None]
    p, t = np.nonzero(near)
    pairs = np.stack([iu[p], ju[p], t], -1).astype(np.int64)
    radius = float(reach.max()) + 1.0
    index = edge_index(scenario, batch.origin, scorer.edges, radius)
    pts = index.nearby(X0[..., :2].reshape(-1, 2)).astype(np.float64)  # [N*F, k, 2]
    P = pts.shape[1]
    pts = pts.reshape(N, F, P, 2)
    dist2 = ((pts - X0[:, :, None, :2]) ** 2).sum(-1)
    mask = (dist2 < (reach[:, None, None] ** 2)) & present[:, None, None]
    active = mask.any((1, 2))
    if len(pairs):
        active[pairs[:, 0]] = active[pairs[:, 1]] = True
    w = cfg.weights
    return TrajectoryNLP(
        anchors=np.asarray(batch.anchors[k, j], np.float64),
        goals=np.asarray(batch.goals[k, j], np.float64), current=batch.current[k],
        valid=active, initial=X0, heading=H, length=length, width=width,
        edge_points=pts, edge_mask=mask, pairs=pairs, weights=w.smoothing(STEP_SECONDS),
        obstacle_weight=w.obstacle, collision_weight=w.collision,
        length_scale=fields.length_scale, width_scale=fields.width_scale,
        smooth_max_temperature=cfg.smooth_max_temperature)


def _one(batch, k):
    """The batch restricted to rollout k and one candidate (for the heading helper)."""
    return dataclasses.replace(batch, current=batch.current[k:k + 1],
                               heading0=batch.heading0[k:k + 1],
                               present=batch.present[k:k + 1],
                               anchors=batch.anchors[k:k + 1, :1], goals=batch.goals[k:k + 1, :1],
                               usable=batch.usable[k:k + 1, :1])


class NLP:
    Config = NLPConfig
    name = "nlp"
    problem_class = ProblemClass.NLP
    solvers = {"backend": SolverSlot("solver", ProblemClass.NLP),
               "smoother": SolverSlot("smoother", ProblemClass.LEAST_SQUARES)}

    def __init__(self, config: NLPConfig, backend, smoother):
        """``backend``: an NLP backend; ``smoother``: the least-squares backend of the
        two_step warm start."""
        self.config = config
        self.backend = backend
        self.two_step = two_step_for(self.config, smoother)
        self._warmed = False  # a candidate was refined in this process (see refine)

    def refine(self, history, proposals, rng: np.random.Generator):
        cfg = self.config
        scorer = self.two_step.scorer

        def one(batch, X0, k, j):
            nlp = candidate_nlp(cfg, batch, history.scenario, scorer, X0, k, j)
            X, status, iterations, usable, info = self._solve_groups(nlp, X0)
            return X, status, iterations, dict(info, usable=usable)

        def settle(batch, work, states, outs):
            # in this process, after the candidates' workers: the compiled scoring
            # kernels must not run in a forked worker (numba's OpenMP layer ends it)
            done = []
            for (k, j), (X, status, iterations, info) in zip(work, outs):
                X0 = states[k, j]
                usable = info.pop("usable")
                if usable:  # never worse than the warm start on the exact energies
                    # warm start and solution scored as two candidates of one batch (one
                    # scorer call; candidates are scored independently)
                    e0, e1 = sum(scorer.energies(np.stack([X0, X])[None], _sub(batch, k, j),
                                                 history.scenario)[0].values())[0]
                    usable = bool(e1 <= e0)
                    info.update(energy_start=float(e0), energy=float(e1))
                info["fallback"] = not usable
                done.append(((X if usable else X0), status, iterations, info))
            return done

        # threads_ok=False: CasADi's functions called from two threads at once crash the
        # process (the per-term kernels are shared), so on threads the candidates run one
        # at a time. warm: the first call refines one candidate here before forking, so
        # the per-term kernels it compiles (once per process) are inherited instead of
        # compiled in each worker
        warm = 0 if self._warmed else 1
        self._warmed = True
        return refine_jointly(self, history, proposals, rng, one, settle=settle,
                              threads_ok=False, warm=warm)

    def _usable(self, res) -> bool:
        stopped = res.status in (SolveStatus.MAX_ITERATIONS, SolveStatus.TIME_LIMIT)
        return (res.status in (SolveStatus.OPTIMAL, SolveStatus.OPTIMAL_INACCURATE)
                or (stopped and self.config.on_max_iterations == "use")) \
            and np.isfinite(np.asarray(res.solution)).all()

    def _solve_groups(self, nlp: TrajectoryNLP, X0: np.ndarray):
        """(states [N, F, 4], status, iterations, usable, info) of the candidate's NLP,
        solved whole or per group of :func:`agent_groups` (see the module docstring).
        The candidate's ``max_cpu_time`` is shared: each group gets what the groups
        before it left, counted in the CPU seconds of this process that their solves
        took (IPOPT's own ``max_cpu_time`` is process CPU time too; wall seconds would
        cut more groups the more the machine is loaded); a group left with none is not
        solved and keeps its warm start, status TIME_LIMIT."""
        cfg = self.config
        groups = agent_groups(nlp) if cfg.split_components else []
        if len(groups) <= 1:
            res = self.backend.solve(nlp, max_cpu_time=cfg.max_cpu_time)
            info = {"iterations": res.iterations, "seconds": res.seconds,
                    "status": res.status.value, **{k: v for k, v in res.extras.items()
                                                   if isinstance(v, (int, float))}}
            return np.asarray(res.solution), res.status, res.iterations, self._usable(res), info
        X = np.array(X0, dtype=np.float64)
        statuses, iterations, seconds, cpu, failed = [], 0, 0.0, 0.0, 0
        sums: dict = {}
        for mask in groups:
            left = cfg.max_cpu_time - cpu
            if left <= 0:
                statuses.append(SolveStatus.TIME_LIMIT)
                failed += 1
                continue
            c0 = time.process_time()
            res = self.backend.solve(_group_nlp(nlp, mask), max_cpu_time=left)
            cpu += time.process_time() - c0
            statuses.append(res.status)
            iterations = max(iterations, res.iterations)
            seconds += res.seconds
            for k, v in res.extras.items():
                if isinstance(v, (int, float)):
                    sums[k] = sums.get(k, 0) + v
            if self._usable(res):
                X[mask] = np.asarray(res.solution)[mask]
            else:
                failed += 1
        # the first status that is neither optimal nor inaccurate, else the worse of those
        status = next((s for s in statuses if s not in (SolveStatus.OPTIMAL,
                                                        SolveStatus.OPTIMAL_INACCURATE)),
                      SolveStatus.OPTIMAL_INACCURATE
                      if SolveStatus.OPTIMAL_INACCURATE in statuses else SolveStatus.OPTIMAL)
        info = {"iterations": iterations, "seconds": seconds, "status": status.value,
                **sums, "groups": len(groups), "groups_failed": failed}
        return X, status, iterations, failed < len(groups), info


def _sub(batch, k, j):
    """The batch restricted to rollout k and candidate j, twice (J = 2)."""
    jj = [j, j]
    return dataclasses.replace(_one(batch, k), anchors=batch.anchors[k:k + 1, jj],
                               goals=batch.goals[k:k + 1, jj],
                               usable=batch.usable[k:k + 1, jj])
