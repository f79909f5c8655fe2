"""Shared steps of the joint formulations (scp, nlp): two_step first, pick the best M
candidates per rollout, refine each jointly, re-score, select among the refined.

The candidates that are not refined get energy inf (not selectable); their factor
energies stay the two_step ones. A refined candidate whose solve failed keeps its
smoothed (two_step) states, so the fallback of a failed joint solve is the two_step
result of that candidate.
"""

from __future__ import annotations

import dataclasses
import os
import time
from collections import Counter

import numpy as np

from mps_opt.data.types import ObjectType
from mps_opt.factors.graph import CandidateBatch, prepare
from mps_opt.formulations._boxes import half_extent, separation
from mps_opt.map.road_edges import road_edge_grid
from mps_opt.formulations.base import Refinement
from mps_opt.formulations.selection import softmin_draw
from mps_opt.formulations.two_step import (TwoStep, TwoStepConfig, empty_refinement,
                                           frame_to_world, unusable_candidates)
from mps_opt.problems import SolveStatus
from mps_opt.scene import STEP_SECONDS

TYPE_NAMES = {"vehicle": ObjectType.VEHICLE, "pedestrian": ObjectType.PEDESTRIAN,
              "cyclist": ObjectType.CYCLIST, "other": ObjectType.OTHER}


def two_step_for(config, smoother) -> TwoStep:
    """A two_step formulation with the factor settings of ``config``, smoothing with the
    constructed least-squares backend ``smoother``."""
    shared = {k: getattr(config, k) for k in ("temperature", "weights", "field")}
    return TwoStep(TwoStepConfig(name="two_step", solver=smoother.config.name, **shared),
                   smoother)


def road_setup(batch: CandidateBatch, history, agent_types, margin: float, radius: float,
               cell: float):
    """(grid or None, kept [K, N], need [K, N]) for keeping agents off road edges:
    kept = type listed, present and centre on the road now; need = min(margin, box
    clearance now) (m)."""
    K, J, N, F = batch.shape
    types = np.asarray(history.agent_type)
    sel = np.isin(types, [int(TYPE_NAMES[t]) for t in agent_types if t in TYPE_NAMES])
    kept = np.zeros((K, N), bool)
    need = np.full((K, N), margin)
    sc = history.scenario
    if not sel.any() or not len(sc.road_map.road_edges):
        return None, kept, need
    grid = road_edge_grid(sc.road_map, cell, radius)
    p0 = batch.current[..., :2] + batch.origin
    n, c, clear, found = grid.exact_half_planes(p0)
    found &= np.abs(clear) <= radius
    box = clear - half_extent(n, batch.heading0, batch.length, batch.width)
    kept = sel[None] & batch.present & (clear >= 0)  # on the road side of the nearest edge
    need = np.where(found, np.minimum(margin, box), margin)
    return grid, kept, need


def overlapping_now(batch: CandidateBatch, k: int) -> dict:
    """{(i, j): separation (m, < 0)} of the unordered pairs whose boxes overlap at the
    current state of rollout k."""
    N = batch.shape[2]
    iu, ju = np.triu_indices(N, 1)
    if len(iu) == 0:
        return {}
    c = batch.current[k, :, :2]
    h = batch.heading0[k]
    diag = 0.5 * np.hypot(batch.length, batch.width)
    near = ((c[iu] - c[ju]) ** 2).sum(-1) < (diag[iu] + diag[ju]) ** 2
    iu, ju = iu[near], ju[near]
    sep, _ = separation(c[iu], c[ju], h[iu], h[ju], batch.length[iu], batch.width[iu],
                        batch.length[ju], batch.width[ju])
    hit = sep < 0
    return dict(zip(zip(iu[hit].tolist(), ju[hit].tolist()), sep[hit].tolist()))


_POOLS: dict = {}  # thread pools by (purpose, size), made once per process
# a forked child (mps_opt.workers) has none of its parent's pool threads: it makes its own
os.register_at_fork(after_in_child=_POOLS.clear)


def thread_pool(purpose: str, threads: int):
    """The process's pool of ``threads`` threads for ``purpose``. Each purpose has its
    own pools: a task of one (a candidate) may wait on tasks of another (its QPs), which
    would deadlock in a shared pool whose threads are all waiting."""
    from concurrent.futures import ThreadPoolExecutor

    key = (purpose, threads)
    pool = _POOLS.get(key)
    if pool is None:
        pool = _POOLS[key] = ThreadPoolExecutor(threads, thread_name_prefix=purpose)
    return pool


def thread_map(fn, items: list, threads: int, purpose: str) -> list:
    """[fn(w) for w in items], in that order, by the ``purpose`` pool of ``threads``
    threads when > 1 (and more than one item)."""
    if threads <= 1 or len(items) <= 1:
        return [fn(w) for w in items]
    return list(thread_pool(purpose, threads).map(fn, items))


def candidate_map(fn, work: list, cfg, threads_ok: bool = True, warm: int = 0) -> list:
    """[fn(w) for w in work] by the workers of ``cfg`` (CandidateWorkersConfig fields;
    one at a time without them): forked processes (mps_opt.workers) or threads, also
    where no process can be forked (one at a time where ``threads_ok`` is False: work
    that must not run in two threads at once). ``warm``: candidates refined here before
    the fork (mps_opt.workers.fork_map)."""
    from mps_opt.workers import can_fork, fork_map

    workers = int(getattr(cfg, "candidate_workers", 1))
    if getattr(cfg, "candidate_pool", "threads") == "processes" and can_fork():
        return fork_map(fn, work, workers, warm)
    # threads where processes cannot be forked (see mps_opt.workers.can_fork)
    return thread_map(fn, work, workers if threads_ok else 1, "candidate")


def refine_jointly(formulation, history, proposals, rng, refine_one, setup=None,
                   settle=None, threads_ok: bool = True, warm: int = 0) -> Refinement:
    """two_step, then ``refine_one(batch, states [N, F, 4], k, j) -> (states, status,
    iterations, info)`` on the best ``formulation.config.refine_top`` candidates of each
    rollout, re-score, softmin among the refined. The candidates are refined by the
    workers of the config (:func:`candidate_map`; with threads ``refine_one`` must be
    safe to call concurrently); the results are folded in the same order either way.
    ``setup(batch, work)``, if given, runs first, in this process: what the candidates
    share (built there, it is inherited by forked workers instead of built in each).
    ``settle(batch, work, states, outs) -> outs``, if given, runs in this process on the
    workers' results (in the order of ``work``), before they are folded in: work that must
    not run in a forked worker (the compiled scoring kernels). ``threads_ok`` False: with
    the threads pool the candidates run one at a time (``refine_one`` is not thread-safe).
    ``warm``: candidates refined in this process before forked workers start (caches
    they fill, e.g. compiled kernels, are then inherited)."""
    t0 = time.perf_counter()
    cfg = formulation.config
    K, J, N, F = proposals.anchors.shape[:4]
    if N == 0 or J == 0:
        rng.random(K)
        return empty_refinement(K, J, N, F, SolveStatus.SKIPPED)
    two = formulation.two_step
    batch = prepare(history, proposals, STEP_SECONDS)
    res = two.smooth(batch)
    states = np.array(res.solution, dtype=np.float64)
    if not np.isfinite(states).all():
        states = np.where(np.isfinite(states), states, batch.finite_difference_states())
    totals, _ = two.scorer.energies(states, batch, history.scenario)
    E0 = sum(totals.values())
    E0 = np.where(unusable_candidates(batch) | ~np.isfinite(E0), np.inf, E0)
    t1 = time.perf_counter()
    M = max(1, min(int(cfg.refine_top), J))
    top = np.argsort(E0, axis=1, kind="stable")[:, :M]  # [K, M]
    counts: Counter = Counter()
    fallbacks = 0
    iterations = []
    infos = []
    kk = np.repeat(np.arange(K), M)
    jj = top.reshape(-1)
    # the refined candidates' states, [K M, N, F, 4]: a copy of these only, not of every
    # candidate's (two copies of [K, J, N, F, 4] cost ~0.1 s a replan at K = 32)
    sub_states = states[kk, jj]
    slots = np.flatnonzero(np.isfinite(E0[kk, jj]))  # the refined ones' rows of sub_states
    if len(slots) < K * M:
        counts[SolveStatus.SKIPPED.value] += K * M - len(slots)
    work = [(int(kk[s]), int(jj[s])) for s in slots]
    # the candidates are independent problems, each refined whole by one worker: the
    # answers do not depend on the workers (CandidateWorkersConfig)
    if setup is not None:
        setup(batch, work)  # before a fork: what the candidates share is built once
    outs = candidate_map(lambda kj: refine_one(batch, states[kj], *kj), work, cfg, threads_ok,
                         warm)
    if settle is not None:
        outs = settle(batch, work, states, outs)
    for s, (X, status, its, info) in zip(slots, outs):  # in the order of the work
        counts[SolveStatus(status).value] += 1
        iterations.append(its)
        infos.append(info)
        if info.get("fallback", False):
            fallbacks += 1
        sub_states[s] = X
    t2 = time.perf_counter()
    sub = dataclasses.replace(batch, anchors=batch.anchors[kk, jj].reshape(K, M, N, F, 2),
                              goals=batch.goals[kk, jj].reshape(K, M, N, 2),
                              usable=batch.usable[kk, jj].reshape(K, M, N))
    sub_states = sub_states.reshape(K, M, N, F, 4)
    sub_totals, _ = two.scorer.energies(sub_states, sub, history.scenario)
    E = np.full((K, J), np.inf)
    fe = {name: np.array(v, dtype=np.float64) for name, v in totals.items()}
    Esub = sum(sub_totals.values())
    E[kk, jj] = np.where(np.isfinite(E0[kk, jj]), Esub.reshape(-1), np.inf)
    for name, v in sub_totals.items():
        fe[name][kk, jj] = v.reshape(-1)
    chosen, _ = softmin_draw(E, cfg.temperature, rng)
    # the chosen states (its refined ones where it was refined), rounded to float32 as
    # every formulation's are
    pick = states[np.arange(K), chosen]
    refined_pick = top == chosen[:, None]  # [K, M]
    hit = refined_pick.any(1)
    pick[hit] = sub_states[hit, refined_pick[hit].argmax(1)]
    traj = frame_to_world(pick.astype(np.float32), batch)
    t3 = time.perf_counter()
    return Refinement(traj, chosen, E, fe, dict(counts), batch.fallbacks + fallbacks,
                      {"two_step": t1 - t0, "joint": t2 - t1, "select": t3 - t2},
                      int(max(iterations)) if iterations else 0,
                      {"candidates": infos})
