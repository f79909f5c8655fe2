"""no_refinement and two_step on the real scenario and on bad input."""

from __future__ import annotations

import numpy as np
import pytest

from mps_opt.cli.bench_solvers import cv_like_anchors
from mps_opt.factors import FACTOR_TYPES
from mps_opt.build import load_formulation
from mps_opt.problems import SmoothingProblem
from mps_opt.scene import STEP_SECONDS
from mps_opt.proposals.base import ProposalSet

from solvers.common import dense_reference

J, F = 4, 20


def proposals(history, rng, noise=True, J=J, F=F):
    cur = history.current_state
    anchors, goals = cv_like_anchors(cur, history.current_heading, J, F, 0.1, rng,
                                     1.0 if noise else 0.0, 0.1 if noise else 0.0)
    K, N = cur.shape[:2]
    return ProposalSet(anchors, goals, np.zeros((K, J)), np.ones((K, J, N), bool))


def check_refinement(r, K, N):
    assert r.trajectory.shape == (K, N, F, 4)
    assert np.isfinite(r.trajectory).all()
    assert r.chosen.shape == (K,) and ((r.chosen >= 0) & (r.chosen < J)).all()
    assert r.energies.shape == (K, J)
    assert set(r.factor_energies) == set(FACTOR_TYPES)
    for v in r.factor_energies.values():
        assert v.shape == (K, J) and (v >= 0).all()


@pytest.mark.parametrize("solver", ["closed_form", "gauss_newton"])
def test_two_step_on_real_scene(real_history, solver):
    K, N = real_history.num_rollouts, real_history.num_agents
    p = proposals(real_history, np.random.default_rng(0))
    f = load_formulation("two_step", solver)
    r = f.refine(real_history, p, np.random.default_rng(1))
    check_refinement(r, K, N)
    assert np.isfinite(r.energies).all()
    assert sum(r.status_counts.values()) == K * J * N and r.status_counts.get("optimal")
    assert {"smooth", "score", "select"} <= set(r.seconds)
    total = sum(r.factor_energies.values())
    np.testing.assert_allclose(r.energies, total)
    # the chosen trajectory is the smoothing optimum of the chosen candidate: it agrees
    # with an independent dense least-squares solve of that problem (world frame, float64;
    # the backend works in float32 in the scene frame: measured ~1e-5 m apart)
    k = np.arange(K)
    present = np.isfinite(real_history.current_state).all(-1)
    assert present.any()
    weights = f.config.weights.smoothing(STEP_SECONDS)
    chosen = SmoothingProblem(p.anchors[k, r.chosen][present], p.goals[k, r.chosen][present],
                              real_history.current_state[present], weights)
    optimum = dense_reference(chosen)
    assert np.abs(r.trajectory[present][..., :2] - optimum[..., :2]).max() < 1e-3
    assert np.abs(r.trajectory[present][..., 2:] - optimum[..., 2:]).max() < 1e-3
    # ... and the same draw gives the same answer (the rng is the only randomness)
    again = f.refine(real_history, p, np.random.default_rng(1))
    assert (again.chosen == r.chosen).all()
    np.testing.assert_array_equal(again.trajectory, r.trajectory)


def test_two_step_solvers_agree(real_history):
    p = proposals(real_history, np.random.default_rng(2))
    a = load_formulation("two_step", "closed_form").refine(real_history, p, np.random.default_rng(3))
    b = load_formulation("two_step", "gauss_newton").refine(real_history, p, np.random.default_rng(3))
    np.testing.assert_allclose(a.energies, b.energies, rtol=1e-3, atol=1e-3)
    assert (a.chosen == b.chosen).all()
    assert np.abs(a.trajectory - b.trajectory).max() < 1e-2


def test_two_step_keeps_constant_velocity_lines(real_history):
    cur = real_history.current_state  # anchors exactly on s0's constant-velocity line
    t = 0.1 * np.arange(1, F + 1)
    a = cur[:, None, :, None, :2] + cur[:, None, :, None, 2:] * t[:, None]
    a = np.repeat(a, J, 1)
    K, N = cur.shape[:2]
    p = ProposalSet(a, a[..., -1, :].copy(), np.zeros((K, J)), np.ones((K, J, N), bool))
    r = load_formulation("two_step").refine(real_history, p, np.random.default_rng(0))
    k = np.arange(real_history.num_rollouts)
    np.testing.assert_allclose(r.trajectory[..., :2], p.anchors[k, r.chosen], atol=2e-3)
    assert r.factor_energies["motion"].max() < 1e-3


def test_two_step_avoids_a_colliding_candidate(real_history):
    """Candidate 0 puts agent 0 on top of agent 1 for the whole horizon; at temperature 0
    two_step never picks it, and its collision energy is the largest."""
    p = proposals(real_history, np.random.default_rng(5), noise=False)
    anchors = p.anchors.copy()
    cur = real_history.current_state
    anchors[:, 0, 0] = cur[:, 1, None, :2]
    anchors[:, 0, 1] = cur[:, 1, None, :2]
    p = ProposalSet(anchors, anchors[..., -1, :].copy(), p.log_prob, p.valid)
    f = load_formulation("two_step", overrides={"temperature": 0.0})
    r = f.refine(real_history, p, np.random.default_rng(0))
    assert (r.chosen != 0).all()
    coll = r.factor_energies["collision"]
    assert (coll[:, 0] > coll[:, 1:].max(1) + 10).all()


def test_no_refinement_uses_the_anchors(real_history):
    K, N = real_history.num_rollouts, real_history.num_agents
    p = proposals(real_history, np.random.default_rng(6))
    f = load_formulation("no_refinement", overrides={"score": True})
    r = f.refine(real_history, p, np.random.default_rng(7))
    check_refinement(r, K, N)
    k = np.arange(K)
    np.testing.assert_allclose(r.trajectory[..., :2], p.anchors[k, r.chosen], atol=2e-3)
    first_v = (p.anchors[k, r.chosen][:, :, 0] - real_history.current_state[..., :2]) / 0.1
    np.testing.assert_allclose(r.trajectory[:, :, 0, 2:], first_v, atol=5e-2)
    assert r.factor_energies["motion"].max() == 0.0  # used as proposed
    assert r.factor_energies["collision"].sum() > 0  # but still scored
    # uniform draw: independent of the energies, deterministic per seed
    r2 = f.refine(real_history, p, np.random.default_rng(7))
    assert (r2.chosen == r.chosen).all()
    expected = np.random.default_rng(7).integers(0, J, size=K)
    assert (r.chosen == expected).all()
    # the preset skips the scoring (the draw does not use it) and draws the same
    r3 = load_formulation("no_refinement").refine(real_history, p, np.random.default_rng(7))
    assert (r3.chosen == r.chosen).all() and r3.factor_energies["collision"].sum() == 0
    np.testing.assert_array_equal(r3.trajectory, r.trajectory)


@pytest.mark.parametrize("name", ["two_step", "no_refinement"])
def test_bad_proposals_fall_back(real_history, name):
    K, N = real_history.num_rollouts, real_history.num_agents
    p = proposals(real_history, np.random.default_rng(8))
    anchors = p.anchors.copy()
    anchors[0, 1, 3, 5] = np.nan
    anchors[1, 2, 7] = np.inf
    valid = p.valid.copy()
    valid[0, 0, 0] = False
    p = ProposalSet(anchors, p.goals, p.log_prob, valid)
    r = load_formulation(name).refine(real_history, p, np.random.default_rng(0))
    check_refinement(r, K, N)
    assert r.fallbacks == 3
    assert np.isfinite(r.energies).all()


@pytest.mark.parametrize("name", ["two_step", "no_refinement"])
def test_agent_with_all_invalid_history(real_history, name):
    K, N = real_history.num_rollouts, real_history.num_agents
    xy = real_history.xy.copy()
    vel = real_history.velocity.copy()
    valid = real_history.valid.copy()
    xy[:, 4] = np.nan
    vel[:, 4] = np.nan
    valid[:, 4] = False
    h = real_history.replace(xy=xy, velocity=vel, valid=valid)
    p = proposals(real_history, np.random.default_rng(9))
    r = load_formulation(name).refine(h, p, np.random.default_rng(0))
    check_refinement(r, K, N)


@pytest.mark.parametrize("name", ["two_step", "no_refinement"])
def test_zero_agents(real_scenario, name):
    from mps_opt.scene import initial_history

    h = initial_history(real_scenario, np.zeros(0, np.int64), 3)
    p = ProposalSet(np.zeros((3, J, 0, F, 2)), np.zeros((3, J, 0, 2)), np.zeros((3, J)),
                    np.zeros((3, J, 0), bool))
    r = load_formulation(name).refine(h, p, np.random.default_rng(0))
    assert r.trajectory.shape == (3, 0, F, 4) and r.chosen.shape == (3,)
