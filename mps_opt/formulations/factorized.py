"""``factorized``: choose one candidate *per agent* instead of one joint sample.

two_step scores J joint samples, each drawing every agent's mode independently, and
keeps one whole sample: with many agents almost every sample has some conflicting pair,
and fixing that pair means throwing away the sample. Here, after the same per-agent
smoothing, every agent chooses among its own candidates (the J samples' trajectories of
that agent, identical ones merged), jointly with its neighbours on the graph of agent pairs
that can touch, in the spirit of joint-forecasting models that select per-agent candidates
by belief propagation:

    E(x) = sum_i U_i(x_i) + sum_{i<m} P_im(x_i, x_m)
    U_i(a) = f_M + f_G + f_L + f_A + f_O of agent i's candidate a
             - prior_weight * temperature * log(count_i(a))
    P_im   = w_C * the pairwise f_C table (mps_opt.factors.pairwise)

``count_i(a)`` is how many of the J joint samples gave agent i that trajectory: the
proposal's own probability of the mode, estimated by its samples, so that
``p(x) ~ prod_i count_i(x_i) exp(-E_paper(x) / T)`` is the softmin of two_step spread
over all J^N combinations. For an assignment that takes every agent from one joint sample
j, E(x) equals two_step's energy of sample j.

Inference per rollout (vectorized over rollouts, agents and edges):
1. start: the best of the J joint samples under E;
2. damped loopy min-sum belief propagation (``iterations``, ``damping``); its
   belief-argmin assignment replaces the start where its energy is lower;
3. coordinate descent (ICM) by colour classes to a local minimum (``icm_sweeps``);
4. ``sample_sweeps`` sweeps of Gibbs sampling at the softmin ``temperature``, so the K
   rollouts are draws from p(x) near its mode rather than K copies of the minimum.

The energies per stage and the BP convergence of every call are returned in
``Refinement.info`` (and written to run.json by the simulator).
"""

from __future__ import annotations

import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np
from pydantic import Field

from mps_opt.kinematics import heading_from_velocity
from mps_opt.factors.graph import FACTOR_TYPES, CandidateBatch, prepare
from mps_opt.factors.pairwise import pair_tables
from mps_opt.factors.scoring import obstacle_energy
from mps_opt.factors.smooth import SMOOTH_FACTORS, smoothing_energies
from mps_opt.formulations.base import FormulationConfig, Refinement
from mps_opt.formulations.discrete_mrf import (BIG, PairwiseMRF, colouring, gibbs, icm,
                                               min_sum_bp)
from mps_opt.formulations.two_step import (TwoStep, empty_refinement, frame_to_world,
                                           status_counts)
from mps_opt.problems import ProblemClass, SolveStatus
from mps_opt.proposals.base import ProposalSet
from mps_opt.scene import STEP_SECONDS, SceneHistory

class FactorizedConfig(FormulationConfig):
    name: str = "factorized"
    max_candidates: int = Field(24, ge=1)  # distinct candidates kept per agent (most drawn)
    prior_weight: float = Field(1.0, ge=0)  # weight of log(count) (the proposal's prior)
    iterations: int = Field(10, ge=0)  # BP iterations (0: no BP)
    damping: float = Field(0.5, ge=0, lt=1)
    tolerance: float = Field(1e-3, gt=0)  # BP stops when no message moves more
    icm_sweeps: int = Field(10, ge=0)
    sample_sweeps: int = Field(2, ge=0)  # Gibbs sweeps at `temperature` after ICM
    pair_radius: float | None = Field(None, gt=0)  # m; None: every pair that can touch
    pair_steps: int | None = Field(None, ge=1)  # f_C over the first steps only (None: all)


def unique_candidates(batch: CandidateBatch, cap: int):
    """Merge identical candidates of each agent.

    Two samples give agent n the same candidate when their anchors and goal are
    bit-identical (the smoothing is per agent, so the refined states then agree too).
    Returns (rep [K, M, N] sample index j of each slot, count [K, M, N] samples per slot
    (0: padding), slot [K, J, N] the slot of each sample (-1: dropped by the cap)), slots
    ordered by count (then first sample), at most ``cap`` per agent.
    """
    K, J, N, F = batch.shape
    # an exact hash: integer multiply-add wraps mod 2^64, so equal bits give equal keys
    w = np.random.default_rng(12345).integers(1, 2**62, size=2 * F + 3, dtype=np.int64) | 1
    keys = np.empty((K, J, N), np.int64)
    step = max(1, (1 << 22) // max(1, J * N * (2 * F + 3)))
    for k0 in range(0, K, step):
        a = batch.anchors[k0:k0 + step].reshape(-1, N, 2 * F).view(np.int32).astype(np.int64)
        g = batch.goals[k0:k0 + step].reshape(-1, N, 2).view(np.int32).astype(np.int64)
        u = batch.usable[k0:k0 + step].reshape(-1, N, 1).astype(np.int64)
        keys[k0:k0 + step] = (np.concatenate([a, g, u], -1) @ w).reshape(-1, J, N)
    kt = keys.transpose(0, 2, 1)  # [K, N, J]
    order = np.argsort(kt, -1, kind="stable")  # equal keys keep sample order
    ks = np.take_along_axis(kt, order, -1)
    new = np.ones(ks.shape, bool)
    new[..., 1:] = ks[..., 1:] != ks[..., :-1]
    gid_sorted = np.cumsum(new, -1) - 1  # group of each sorted sample
    gid = np.empty_like(gid_sorted)
    np.put_along_axis(gid, order, gid_sorted, -1)  # [K, N, J] group per sample
    ngroups = gid_sorted[..., -1] + 1
    # per group: count and first sample (the sort was stable: first = smallest j)
    Gmax = int(ngroups.max())
    count = np.zeros((K, N, Gmax), np.int64)
    first = np.full((K, N, Gmax), J, np.int64)
    kk, nn = np.meshgrid(np.arange(K), np.arange(N), indexing="ij")
    flat = ((kk[..., None] * N + nn[..., None]) * Gmax + gid).ravel()
    count.ravel()[:] = np.bincount(flat, minlength=K * N * Gmax)
    np.minimum.at(first.ravel(), flat, np.broadcast_to(np.arange(J), gid.shape).ravel())
    # slots: groups by count (descending), then first sample
    key = -count * (J + 1) + first  # smaller is better; padding groups have count 0
    order_g = np.argsort(key, -1, kind="stable")
    M = int(min(cap, Gmax))
    top = order_g[..., :M]  # [K, N, M] group ids in slot order
    cnt = np.take_along_axis(count, top, -1)
    rep = np.take_along_axis(first, top, -1)
    rep = np.where(cnt > 0, rep, rep[..., :1])  # padding slots point at slot 0's sample
    slot_of_group = np.full((K, N, Gmax), -1, np.int64)
    np.put_along_axis(slot_of_group, top, np.broadcast_to(np.arange(M), top.shape), -1)
    slot_of_group = np.where(count > 0, slot_of_group, -1)
    slot = np.take_along_axis(slot_of_group, gid, -1)  # [K, N, J]
    return (rep.transpose(0, 2, 1).copy(), cnt.transpose(0, 2, 1).copy(),
            slot.transpose(0, 2, 1).copy())


def _gather(a: np.ndarray, rep: np.ndarray) -> np.ndarray:
    """a [K, J, N, ...] at rep [K, M, N] -> [K, M, N, ...]."""
    K, M, N = rep.shape
    return a[np.arange(K)[:, None, None], rep, np.arange(N)[None, None, :]]


class Factorized(TwoStep):
    """two_step's smoothing, then per-agent selection on the pairwise factor graph."""

    Config = FactorizedConfig
    name = "factorized"
    problem_class = ProblemClass.LEAST_SQUARES

    def __init__(self, config: FactorizedConfig, backend):
        super().__init__(config, backend)

    def refine(self, history: SceneHistory, proposals: ProposalSet,
               rng: np.random.Generator) -> Refinement:
        cfg: FactorizedConfig = self.config
        t0 = time.perf_counter()
        K, J, N, F = proposals.anchors.shape[:4]
        if N == 0 or J == 0:
            rng.random((K, max(N, 1)))
            return empty_refinement(K, J, N, F, SolveStatus.SKIPPED)
        batch = prepare(history, proposals, STEP_SECONDS)
        t1 = time.perf_counter()
        res, states, non_finite = self.smooth_with_fallback(batch)
        t2 = time.perf_counter()
        rep, count, slot = unique_candidates(batch, cfg.max_candidates)
        M = rep.shape[1]
        su = _gather(states, rep)  # [K, M, N, F, 4]
        valid = count > 0
        valid[:, 0] |= True  # every agent keeps one slot (absent agents: held anyway)
        unary_parts, pairs, secs = self._energies(su, rep, valid, batch, history.scenario)
        t3 = time.perf_counter()
        pres = batch.present[:, None, :]
        unary = sum(unary_parts.values())
        unary = np.where(pres, unary, 0.0)
        if cfg.temperature > 0 and cfg.prior_weight > 0:
            unary = unary - cfg.prior_weight * cfg.temperature * np.log(np.maximum(count, 1))
        unary = np.where(valid & (pres | (np.arange(M) == 0)[None, :, None]), unary, BIG)
        mrf = PairwiseMRF(np.ascontiguousarray(unary.transpose(0, 2, 1), dtype=np.float32),
                          pairs.rollout, pairs.first, pairs.second,
                          self.weights_collision * pairs.table)
        x, energies, joint_E, best_j, info = self._infer(mrf, slot, rng)
        t4 = time.perf_counter()
        traj_frame = su[np.arange(K)[:, None], x, np.arange(N)[None, :]]  # [K, N, F, 4]
        traj = frame_to_world(traj_frame, batch)
        factor_E = self._joint_factor_energies(unary_parts, mrf, slot)
        counts = status_counts(res, K * J * N, non_finite)
        info.update(edges=int(pairs.num_edges), labels=int(M),
                    distinct_per_agent=round(float(valid.sum(1).mean()), 2))
        t5 = time.perf_counter()
        return Refinement(traj, best_j, joint_E, factor_E, counts, batch.fallbacks + non_finite,
                          {"prepare": t1 - t0, "smooth": t2 - t1, "score": t3 - t2,
                           **{f"score.{k}": v for k, v in secs.items()},
                           "select": t4 - t3, "assemble": t5 - t4},
                          res.iterations, info)

    @property
    def weights_collision(self) -> np.float32:
        return np.float32(self.scorer.weights.collision)

    def _energies(self, su, rep, valid, batch: CandidateBatch, scenario):
        """(unary factor -> [K, M, N] weighted, PairTables (unweighted), seconds)."""
        cfg: FactorizedConfig = self.config
        scorer = self.scorer
        K, M, N, F, _ = su.shape
        h0 = np.broadcast_to(batch.heading0[:, None], (K, M, N))
        h = heading_from_velocity(su[..., 2:], h0, scorer.fields.min_speed).astype(np.float32)
        xy = su[..., :2]
        index = scorer.road_index(batch, scenario)
        secs = {}

        def timed(name, job):
            s = time.perf_counter()
            out = job()
            secs[name] = time.perf_counter() - s
            return out

        jobs = {
            "obstacle": lambda: scorer.weights.obstacle * obstacle_energy(
                xy, h, batch.length, batch.width, index, scorer.fields, batch.present),
            "pairs": lambda: pair_tables(xy, h, valid, batch.length, batch.width,
                                         scorer.fields, batch.present, cfg.pair_radius,
                                         cfg.pair_steps),
        }
        if cfg.threads > 1:
            with ThreadPoolExecutor(2) as pool:
                futs = {k: pool.submit(timed, k, j) for k, j in jobs.items()}
                out = {k: f.result() for k, f in futs.items()}
        else:
            out = {k: timed(k, j) for k, j in jobs.items()}
        cur = np.broadcast_to(batch.current[:, None].astype(np.float32), (K, M, N, 4))
        s = time.perf_counter()
        sm = smoothing_energies(su, _gather(batch.anchors, rep), _gather(batch.goals, rep),
                                cur, scorer.weights.smoothing)
        secs["smooth_energy"] = time.perf_counter() - s
        parts = {k: np.asarray(sm[k], np.float64) for k in SMOOTH_FACTORS}
        parts["obstacle"] = np.asarray(out["obstacle"], np.float64)
        return parts, out["pairs"], secs

    def _infer(self, mrf: PairwiseMRF, slot: np.ndarray, rng: np.random.Generator):
        """(x [K, N], stage energies, joint energies [K, J], best joint sample [K], info)."""
        cfg: FactorizedConfig = self.config
        K, N, M = mrf.unary.shape
        J = slot.shape[1]
        # the J joint samples as assignments; a sample with a dropped slot is not one
        xj = np.maximum(slot, 0).transpose(1, 0, 2)  # [J, K, N]
        joint_E = np.stack([mrf.energy(xj[j]) for j in range(J)], 1)  # [K, J]
        joint_E = np.where((slot >= 0).all(-1), joint_E, np.inf)
        best_j = np.argmin(joint_E, 1)
        x = xj[best_j, np.arange(K)]
        e_start = mrf.energy(x)
        info: dict = {"energy_best_joint": float(e_start.mean())}
        if cfg.iterations > 0 and len(mrf.graph):
            bp = min_sum_bp(mrf, cfg.iterations, cfg.damping, cfg.tolerance)
            xb = bp.assignment
            eb = mrf.energy(xb)
            x = np.where((eb < e_start)[:, None], xb, x)
            info.update(bp_iterations=bp.iterations, bp_converged=bp.converged,
                        bp_residuals=[round(r, 4) for r in bp.residuals],
                        bp_energies=[round(e, 3) for e in bp.energies],
                        energy_bp=float(eb.mean()),
                        bp_better=int((eb < e_start).sum()))
        colours = colouring(mrf)
        if cfg.icm_sweeps > 0:
            x, sweeps = icm(mrf, x, colours, cfg.icm_sweeps)
            info["icm_sweeps"] = sweeps
        info["energy_icm"] = float(mrf.energy(x).mean())
        if cfg.sample_sweeps > 0:
            x = gibbs(mrf, x, colours, cfg.temperature, cfg.sample_sweeps, rng)
        else:
            rng.random((K, N))  # the generator advances the same way either way
        e_final = mrf.energy(x)
        info["energy_selected"] = float(e_final.mean())
        info["colours"] = int(colours.max()) + 1 if colours.size else 0
        return x, e_final, joint_E, best_j.astype(np.int64), info

    def _joint_factor_energies(self, unary_parts, mrf: PairwiseMRF, slot) -> dict:
        """factor -> [K, J] energies of the J joint samples (for run comparisons)."""
        K, J, N = slot.shape
        s = np.maximum(slot, 0)
        kk = np.arange(K)[:, None, None]
        nn = np.arange(N)[None, None, :]
        out = {}
        for k, v in unary_parts.items():
            out[k] = v[kk, s, nn].sum(-1)
        if len(mrf.graph):
            e = np.arange(len(mrf.graph))
            col = np.stack([mrf.table[e, s[mrf.graph, j, mrf.first], s[mrf.graph, j, mrf.second]]
                            for j in range(J)], 1)  # [E, J]
            coll = np.zeros((K, J))
            np.add.at(coll, mrf.graph, col)
        else:
            coll = np.zeros((K, J))
        out["collision"] = coll
        return {k: out.get(k, np.zeros((K, J))) for k in FACTOR_TYPES}
