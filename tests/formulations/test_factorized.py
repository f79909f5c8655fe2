"""The factorized selection: pairwise f_C tables against the joint scorer, BP against
brute force, inference invariants, and a crossing that joint samples cannot solve."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from mps_opt.factors.fields import FieldParams
from mps_opt.factors.graph import prepare
from mps_opt.factors.pairwise import pair_tables
from mps_opt.factors.scoring import collision_energy
from mps_opt.formulations.discrete_mrf import (BIG, PairwiseMRF, colouring, gibbs, icm,
                                               min_sum_bp)
from mps_opt.build import build_formulation, load_formulation
from mps_opt.formulations.factorized import FactorizedConfig, unique_candidates
from mps_opt.proposals.base import ProposalSet

from .scenes import line, make_scene


# ----------------------------------------------------------------------------- MRF

def random_mrf(edges, N, L, seed=0, G=1):
    rng = np.random.default_rng(seed)
    unary = rng.uniform(0, 3, (G, N, L)).astype(np.float32)
    e = np.asarray(edges, np.int64)
    graph = np.repeat(np.arange(G), len(e))
    first, second = np.tile(e[:, 0], G), np.tile(e[:, 1], G)
    table = rng.uniform(0, 4, (len(graph), L, L)).astype(np.float32)
    return PairwiseMRF(unary, graph, first, second, table)


def brute_force(mrf: PairwiseMRF):
    """(min-marginals [N, L], best assignment [N]) of graph 0 by enumeration."""
    _, N, L = mrf.unary.shape
    xs = np.array(list(itertools.product(range(L), repeat=N)))
    E = np.array([mrf.energy(x[None])[0] for x in xs])
    mm = np.full((N, L), np.inf)
    for n in range(N):
        for a in range(L):
            mm[n, a] = E[xs[:, n] == a].min()
    return mm, xs[np.argmin(E)], E.min()


@pytest.mark.parametrize("damping", [0.0, 0.5])
def test_bp_on_a_tree_equals_brute_force(damping):
    # a tree of 6 nodes (with one branching node), 3 labels
    mrf = random_mrf([(0, 1), (1, 2), (1, 3), (3, 4), (3, 5)], N=6, L=3, seed=3)
    bp = min_sum_bp(mrf, iterations=200, damping=damping, tolerance=1e-6)
    mm, best, emin = brute_force(mrf)
    assert bp.converged
    # beliefs are the min-marginals up to one constant per node
    got = bp.beliefs[0] - bp.beliefs[0].min(-1, keepdims=True)
    want = mm - mm.min(-1, keepdims=True)
    np.testing.assert_allclose(got, want, atol=1e-3)
    np.testing.assert_array_equal(bp.assignment[0], best)
    assert abs(mrf.energy(bp.assignment)[0] - emin) < 1e-4


def test_energy_counts_every_edge_once_and_padding_is_forbidden():
    mrf = random_mrf([(0, 1), (1, 2)], N=3, L=2, seed=1)
    x = np.array([[1, 0, 1]])
    want = (mrf.unary[0, 0, 1] + mrf.unary[0, 1, 0] + mrf.unary[0, 2, 1]
            + mrf.table[0, 1, 0] + mrf.table[1, 0, 1])
    assert mrf.energy(x)[0] == pytest.approx(want, rel=1e-6)
    unary = mrf.unary.copy()
    unary[0, 1, 1] = BIG  # label 1 of node 1 does not exist
    padded = PairwiseMRF(unary, mrf.graph, mrf.first, mrf.second, mrf.table)
    assert min_sum_bp(padded, 20).assignment[0, 1] == 0


def test_colouring_separates_neighbours_and_icm_never_climbs():
    rng = np.random.default_rng(0)
    N, G = 12, 3
    pairs = [(i, j) for i in range(N) for j in range(i + 1, N) if rng.random() < 0.35]
    mrf = random_mrf(pairs, N=N, L=4, seed=2, G=G)
    col = colouring(mrf)
    assert (col[mrf.graph, mrf.first] != col[mrf.graph, mrf.second]).all()
    x0 = rng.integers(0, 4, (G, N))
    x, _ = icm(mrf, x0, col, sweeps=50)
    assert (mrf.energy(x) <= mrf.energy(x0) + 1e-9).all()
    # a local minimum: no single node can move down
    cond = mrf.conditional(x)
    cur = np.take_along_axis(cond, x[..., None], 2)[..., 0]
    assert (cond.min(-1) >= cur - 1e-5).all()


def test_gibbs_is_deterministic_per_seed_and_samples_the_conditional():
    mrf = random_mrf([(0, 1), (1, 2), (2, 3)], N=4, L=3, seed=5, G=4)
    col = colouring(mrf)
    x0 = np.zeros((4, 4), np.int64)
    a = gibbs(mrf, x0, col, 1.0, 3, np.random.default_rng(7))
    b = gibbs(mrf, x0, col, 1.0, 3, np.random.default_rng(7))
    np.testing.assert_array_equal(a, b)
    # at temperature 0 a sweep is a coordinate-descent sweep
    g0 = gibbs(mrf, x0, col, 0.0, 30, np.random.default_rng(7))
    i0, _ = icm(mrf, x0, col, 30)
    assert mrf.energy(g0).max() <= mrf.energy(x0).max() + 1e-9
    np.testing.assert_allclose(mrf.energy(g0), mrf.energy(i0), atol=1e-4)
    # a single free node: the empirical distribution follows exp(-E)
    lone = PairwiseMRF(np.array([[[0.0, 1.0, 2.0]]], np.float32), np.zeros(0, np.int64),
                       np.zeros(0, np.int64), np.zeros(0, np.int64),
                       np.zeros((0, 3, 3), np.float32))
    G = 4000
    many = PairwiseMRF(np.repeat(lone.unary, G, 0), lone.graph, lone.first, lone.second,
                       lone.table)
    draws = gibbs(many, np.zeros((G, 1), np.int64), np.zeros((G, 1), np.int64), 1.0, 1,
                  np.random.default_rng(0))[:, 0]
    freq = np.bincount(draws, minlength=3) / G
    want = np.exp(-np.arange(3.0)) / np.exp(-np.arange(3.0)).sum()
    np.testing.assert_allclose(freq, want, atol=0.03)


# ----------------------------------------------------------------------------- tables

def _smoothed(formulation, history, proposals):
    batch = prepare(history, proposals, 0.1)
    states = np.asarray(formulation.smooth(batch).solution)
    return batch, states


def test_pair_tables_sum_to_the_joint_collision_energy(real_scenario):
    """For every joint sample j, the tables at j's candidates sum to collision_energy."""
    from mps_opt.data.agents import sim_agent_indices
    from mps_opt.kinematics import heading_from_velocity
    from mps_opt.proposals.registry import build_proposal
    from mps_opt.scene import initial_history

    history = initial_history(real_scenario, sim_agent_indices(real_scenario), 2)
    proposals = build_proposal("lane_graph").propose(history, 40, 12, np.random.default_rng(0))
    f = build_formulation(FactorizedConfig(prior_weight=0.0))
    batch, states = _smoothed(f, history, proposals)
    K, J, N, F = batch.shape
    fields = f.scorer.fields
    h = heading_from_velocity(states[..., 2:], np.broadcast_to(batch.heading0[:, None], (K, J, N)),
                               fields.min_speed).astype(np.float32)
    joint = collision_energy(states[..., :2], h, batch.length, batch.width, fields,
                             batch.present).sum(-1)  # [K, J]
    rep, count, slot = unique_candidates(batch, cap=J)
    assert (slot >= 0).all() and (count.sum(1) == J).all()
    su = states[np.arange(K)[:, None, None], rep, np.arange(N)[None, None, :]]
    hu = h[np.arange(K)[:, None, None], rep, np.arange(N)[None, None, :]]
    pt = pair_tables(su[..., :2], hu, count > 0, batch.length, batch.width, fields, batch.present)
    assert pt.num_edges > 0 and joint.max() > 0  # the scene has close pairs
    from_tables = np.zeros((K, J))
    for j in range(J):
        e = np.arange(pt.num_edges)
        from_tables[:, j] = np.bincount(
            pt.rollout, weights=pt.table[e, slot[pt.rollout, j, pt.first], slot[pt.rollout, j, pt.second]],
            minlength=K)
    np.testing.assert_allclose(from_tables, joint, rtol=2e-4, atol=2e-3)


def test_factorized_joint_energies_equal_two_step(real_scenario):
    """Without the prior, the energy of a joint sample is two_step's energy of it."""
    from mps_opt.data.agents import sim_agent_indices
    from mps_opt.proposals.registry import build_proposal
    from mps_opt.scene import initial_history

    history = initial_history(real_scenario, sim_agent_indices(real_scenario), 2)
    proposals = build_proposal("lane_graph").propose(history, 30, 10, np.random.default_rng(1))
    two = load_formulation("two_step").refine(history, proposals, np.random.default_rng(0))
    fac = load_formulation("factorized", overrides={"prior_weight": 0.0, "max_candidates": 10}
                           ).refine(history, proposals, np.random.default_rng(0))
    np.testing.assert_allclose(fac.energies, two.energies, rtol=2e-4, atol=2e-3)
    for k in ("obstacle", "collision", "motion"):
        np.testing.assert_allclose(fac.factor_energies[k], two.factor_energies[k],
                                   rtol=2e-4, atol=2e-3)
    assert fac.trajectory.shape == two.trajectory.shape and np.isfinite(fac.trajectory).all()
    assert fac.info["energy_icm"] <= fac.info["energy_best_joint"] + 1e-6


# ----------------------------------------------------------------------------- crossing

def _ramp(v0, v1, accel, F, dt=0.1):
    """[F] arc length of a constant acceleration from v0 to v1, then constant speed."""
    t = np.arange(1, F + 1) * dt
    tau = abs(v1 - v0) / accel
    a = np.sign(v1 - v0) * accel
    tt = np.minimum(t, tau)
    return v0 * tt + 0.5 * a * tt * tt + np.maximum(t - tau, 0) * v1


def crossing_scene(pairs=10, F=40, seed=0, J=60):
    """``pairs`` crossings far apart: in each, agent A drives east and agent B north at
    10 m/s, 20 m before the crossing point. Each agent's two modes, drawn independently
    with p = 1/2 per joint sample, are equally smooth: ``early`` (up to 12 m/s) and
    ``late`` (down to 8 m/s). Two agents of a pair in the same mode meet at the crossing,
    so a joint sample is collision-free only if every pair drew opposite modes (2^-pairs)."""
    starts, vel = [], []
    for p in range(pairs):
        c = np.array([200.0 * p, 0.0])
        starts += [c + [-20.0, 0.0], c + [0.0, -20.0]]
        vel += [[10.0, 0.0], [0.0, 10.0]]
    starts, vel = np.array(starts), np.array(vel)
    states = np.c_[starts, vel]
    sc, history = make_scene(states)
    N = len(states)
    u = vel / 10.0
    early = starts[:, None] + _ramp(10.0, 12.0, 3.0, F)[None, :, None] * u[:, None]
    late = starts[:, None] + _ramp(10.0, 8.0, 3.0, F)[None, :, None] * u[:, None]
    rng = np.random.default_rng(seed)
    pick = rng.random((J, N)) < 0.5
    anchors = np.where(pick[..., None, None], early[None], late[None])  # [J, N, F, 2]
    a = anchors[None]
    props = ProposalSet(anchors=a, goals=a[..., -1, :].copy(), log_prob=np.zeros((1, J)),
                        valid=np.ones((1, J, N), bool))
    same = pick[:, 0::2] == pick[:, 1::2]  # [J, pairs]
    return sc, history, props, same


def _min_gap(traj):
    """Smallest centre distance over time between the two agents of each crossing."""
    return np.linalg.norm(traj[0::2, :, :2] - traj[1::2, :, :2], axis=-1).min(1)


def test_crossing_factorized_finds_a_collision_free_assignment():
    sc, history, props, same = crossing_scene()
    assert same.any(1).all()  # every one of the 60 joint samples has a meeting pair
    two = load_formulation("two_step").refine(history, props, np.random.default_rng(0))
    fac = load_formulation("factorized", overrides={"temperature": 0.0}).refine(
        history, props, np.random.default_rng(0))
    gaps = _min_gap(fac.trajectory[0])
    assert gaps.min() > 3.5, gaps  # boxes 4.5 x 2 m crossing at right angles stay apart
    assert fac.info["energy_selected"] < fac.info["energy_best_joint"] - 5.0
    # two_step can only pick one of the joint samples, where some pair meets
    assert _min_gap(two.trajectory[0]).min() < 1.0


def test_factorized_is_deterministic_per_seed():
    sc, history, props, _ = crossing_scene(pairs=4, J=20)
    f = load_formulation("factorized")
    a = f.refine(history, props, np.random.default_rng(3))
    b = f.refine(history, props, np.random.default_rng(3))
    np.testing.assert_array_equal(a.trajectory, b.trajectory)
