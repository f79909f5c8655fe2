"""Pairwise f_C tables: the collision energy of two agents for every pair of their
candidates, on the graph of agent pairs that can interact.

For one rollout, agents i < m with candidate sets indexed by a (for i) and b (for m),
each a trajectory of F steps with headings:

    P_im(a, b) = sum_t  v_im(a, b, t)^2 + v_mi(a, b, t)^2

where ``v_im`` is the largest field value of m's box points in i's field
(:mod:`mps_opt.factors.scoring`). Summed over the pairs of a joint assignment, P equals the
collision energy that :func:`~mps_opt.factors.scoring.collision_energy` gives that joint
sample (summed over agents): the factorized selection scores exactly the factor graph of
the paper, only over per-agent choices instead of J fixed joint samples.

Pruning is exact, as in the joint scorer: a pair (i, m) is an edge of the graph only if at
some step the bounding boxes of i's and m's candidates come within ``reach + half
diagonal``; within an edge, a step and candidate pair is evaluated only if the centres are
that close. The grid evaluation is a compiled kernel (numba), parallel over edges: every
edge's table is summed by one thread in step order, so results do not depend on the
number of threads.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mps_opt.factors.fields import FieldParams
from mps_opt.factors.scoring import pair_thresholds


@dataclass(frozen=True)
class PairTables:
    """The interaction graph of K rollouts and its f_C tables (unweighted).

    rollout, first, second: [E] int64: rollout k and agents i < m of each edge.
    table: [E, M, M] float32: P_im(a, b), a indexing i's candidates, b m's.
    """

    rollout: np.ndarray
    first: np.ndarray
    second: np.ndarray
    table: np.ndarray

    @property
    def num_edges(self) -> int:
        return len(self.rollout)


def pair_tables(xy: np.ndarray, heading: np.ndarray, valid: np.ndarray, length, width,
                params: FieldParams, present: np.ndarray | None = None,
                pair_radius: float | None = None, steps: int | None = None) -> PairTables:
    """f_C tables of every interacting pair of agents.

    xy: [K, M, N, F, 2] candidate positions (m, any common frame); heading: [K, M, N, F]
    (rad); valid: [K, M, N] candidate slot a of agent n is a real candidate (padding
    otherwise; padded slots get zero rows); length, width: [N] (m); present: [K, N]
    agents that take part (None: all). pair_radius: if set, only pairs whose first
    candidates start within this distance (m) are edges (None: every pair that can
    touch). steps: evaluate only the first ``steps`` steps (None: all F).
    """
    K, M, N, F = heading.shape
    if steps is not None:
        F = max(1, min(F, int(steps)))
        xy, heading = xy[..., :F, :], heading[..., :F]
    empty = PairTables(np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, np.int64),
                       np.zeros((0, M, M), np.float32))
    if N < 2 or K * M * F == 0:
        return empty
    valid = np.asarray(valid, bool)
    pres = np.ones((K, N), bool) if present is None else np.asarray(present, bool)
    thr = pair_thresholds(length, width, params)
    iu, ju = np.triu_indices(N, 1)
    # stage 1: per (k, agent, t) bounding box of the valid candidates -> near (k, pair, t)
    xy32 = np.asarray(xy, dtype=np.float32)
    vmask = valid[..., None, None]
    lo = np.where(vmask, xy32, np.float32(np.inf)).min(1)  # [K, N, F, 2]
    hi = np.where(vmask, xy32, np.float32(-np.inf)).max(1)
    thr_p = (thr[iu, ju] ** 2).astype(np.float32)
    pair_ok = pres[:, iu] & pres[:, ju] & valid.any(1)[:, iu] & valid.any(1)[:, ju]
    if pair_radius is not None:
        start = xy32[:, 0, :, 0]  # [K, N, 2] slot 0 is always a real candidate
        d0 = start[:, iu] - start[:, ju]
        pair_ok &= (d0 * d0).sum(-1) < np.float32(pair_radius) ** 2
    near = np.zeros((K, len(iu), F), bool)
    for k in range(K):  # per rollout: temporaries stay small
        ok = np.flatnonzero(pair_ok[k])
        if len(ok) == 0:
            continue
        a, b = iu[ok], ju[ok]
        gap = np.maximum(lo[k, b] - hi[k, a], lo[k, a] - hi[k, b])
        np.maximum(gap, 0, out=gap)
        near[k, ok] = np.einsum("ptc,ptc->pt", gap, gap) < thr_p[ok, None]
    edge_kp = np.argwhere(near.any(-1))  # [E, 2] (k, pair), sorted
    E = len(edge_kp)
    if E == 0:
        return empty
    ek, ep = edge_kp[:, 0], edge_kp[:, 1]
    ii, mm = iu[ep], ju[ep]
    # the near steps of each edge, as CSR rows (edges in order, steps ascending)
    en = near[ek, ep]  # [E, F]
    ptr = np.concatenate([[0], np.cumsum(en.sum(1))]).astype(np.int64)
    steps_of = np.nonzero(en)[1].astype(np.int64)
    # stage 2 (compiled): per edge and near step, the M x M grid of candidate pairs.
    # Layout [K, N, F, M]: the inner loops over candidates walk contiguous memory.
    pad = ~valid[..., None]  # padding slots get NaN positions: never near anything
    px = np.ascontiguousarray(np.where(pad, np.nan, xy32[..., 0]).transpose(0, 2, 3, 1),
                              dtype=np.float32)
    py = np.ascontiguousarray(np.where(pad, np.nan, xy32[..., 1]).transpose(0, 2, 3, 1),
                              dtype=np.float32)
    h = np.asarray(heading, dtype=np.float32).transpose(0, 2, 3, 1)
    cs = np.ascontiguousarray(np.cos(h))
    sn = np.ascontiguousarray(np.sin(h))
    vt = np.ascontiguousarray(valid.transpose(0, 2, 1))  # [K, N, M]
    length = np.asarray(length, dtype=np.float64)
    width = np.asarray(width, dtype=np.float64)
    sl, sw = params.sigmas(length, width)
    agent = np.stack([1.0 / sl, 1.0 / sw, 0.5 * length, 0.5 * width], 1).astype(np.float32)
    thr2 = (thr[ii, mm] ** 2).astype(np.float32)
    table = np.zeros((E, M, M), np.float32)
    from mps_opt.factors._kernels import fill_tables

    fill_tables(px, py, cs, sn, vt, agent, ek.astype(np.int64), ii.astype(np.int64),
                mm.astype(np.int64), ptr, steps_of, thr2, np.float32(params.cutoff ** 2), table)
    return PairTables(ek.astype(np.int64), ii.astype(np.int64), mm.astype(np.int64), table)
