"""The MPC loop's mechanics with small stand-in proposal models and formulations, so
that each property (R steps executed per plan, determinism, heading rule, fallbacks) is
checked on its own. End-to-end runs with the real formulations are in test_simulate.py."""

from __future__ import annotations

import numpy as np
import pytest

from mps_opt.formulations.base import Refinement
from mps_opt.problems import ProblemClass
from mps_opt.proposals.base import ProposalSet
from mps_opt.rollouts import validate_rollouts
from mps_opt.sim.config import resolve_run_config
from mps_opt.kinematics import heading_from_velocity
from mps_opt.sim.loop import Simulator, rollout_groups


class NoisyCV:
    """Constant velocity plus a random lateral drift per sample (rng-dependent)."""

    name = "noisy_cv"

    def __init__(self):
        self.calls = []

    def propose(self, history, horizon, num_samples, rng):
        self.calls.append(history.step)
        K, N = history.num_rollouts, history.num_agents
        s0 = history.current_state
        t = np.arange(1, horizon + 1) * history.dt
        drift = rng.normal(0, 0.5, size=(K, num_samples, N, 1, 2))
        anchors = (s0[:, None, :, None, :2] + t[None, None, None, :, None] * s0[:, None, :, None, 2:]
                   + drift * t[None, None, None, :, None])
        return ProposalSet(anchors, anchors[..., -1, :], np.zeros((K, num_samples)),
                           np.ones((K, num_samples, N), bool))


class PickRandom:
    """Uses a candidate's anchors as the trajectory, drawn with the rng."""

    name = "pick_random"
    problem_class = ProblemClass.LEAST_SQUARES

    def __init__(self, fail_at_step=None):
        self.fail_at_step = fail_at_step

    def refine(self, history, proposals, rng):
        if history.step == self.fail_at_step:
            raise RuntimeError("injected solver failure")
        K, J, N, F, _ = proposals.anchors.shape
        j = rng.integers(0, J, size=K)
        a = proposals.anchors[np.arange(K), j]  # [K, N, F, 2]
        prev = np.concatenate([history.xy[:, :, -1:], a[:, :, :-1]], axis=2)
        traj = np.concatenate([a, (a - prev) / history.dt], axis=-1)
        e = np.zeros((K, J))
        return Refinement(traj, j, e, {}, {"optimal": K * N}, 0, {"smooth": 0.0})


def _config(**sim):
    return resolve_run_config(formulation="two_step", sim=sim)


def _sim(config, **kw):
    return Simulator(config, proposal_model=kw.get("proposal", NoisyCV()),
                     formulation=kw.get("formulation", PickRandom()))


def test_rollouts_have_the_challenge_shape_and_pass_validation(real_scenario):
    config = _config(rollouts=32, candidates=4)
    rollouts, stats = _sim(config).run(real_scenario)
    assert rollouts.x.shape == (32, 50, 80)
    validate_rollouts(rollouts, real_scenario)
    assert stats.replans == 8
    assert np.all(np.abs(rollouts.heading) <= np.pi)


@pytest.mark.parametrize("replan_every", [1, 3, 10])
def test_replans_every_r_steps(real_scenario, replan_every):
    prop = NoisyCV()
    config = _config(rollouts=2, candidates=3, replan_every=replan_every)
    _sim(config, proposal=prop).run(real_scenario)
    now = real_scenario.current_time_index
    expected = list(range(now, now + 80, replan_every))
    assert prop.calls == expected


def test_first_step_continues_from_the_logged_current_state(real_scenario):
    config = _config(rollouts=2, candidates=3)
    rollouts, _ = _sim(config).run(real_scenario)
    tr = real_scenario.tracks
    from mps_opt.data import sim_agent_indices

    idx = sim_agent_indices(real_scenario)
    now = real_scenario.current_time_index
    step = np.hypot(rollouts.x[:, :, 0] - tr.x[idx, now], rollouts.y[:, :, 0] - tr.y[idx, now])
    speed = np.hypot(tr.vx[idx, now], tr.vy[idx, now])
    # one 0.1 s step from "now": within the speed times dt plus the proposal's drift
    assert np.all(step <= speed * 0.1 + 0.2)
    np.testing.assert_allclose(rollouts.z, np.broadcast_to(tr.z[idx, now][None, :, None],
                                                           rollouts.z.shape))


def test_same_seed_same_rollouts_other_seed_differs(real_scenario):
    config = _config(rollouts=3, candidates=5, seed=7)
    a, _ = _sim(config).run(real_scenario)
    b, _ = _sim(config).run(real_scenario)
    c, _ = _sim(_config(rollouts=3, candidates=5, seed=8)).run(real_scenario)
    assert np.array_equal(a.x, b.x) and np.array_equal(a.heading, b.heading)
    assert not np.array_equal(a.x, c.x)


def test_rollout_groups_split_and_are_deterministic(real_scenario):
    assert [list(g) for g in rollout_groups(5, 2)] == [[0, 1], [2, 3], [4]]
    assert [list(g) for g in rollout_groups(5, 0)] == [[0, 1, 2, 3, 4]]
    config = _config(rollouts=4, candidates=3, rollout_group=2)
    a, _ = _sim(config).run(real_scenario)
    b, _ = _sim(config).run(real_scenario)
    assert np.array_equal(a.x, b.x)
    assert not np.array_equal(a.x[:2], a.x[2:])  # groups draw from different streams


def test_injected_failure_mid_rollout_is_recorded_and_the_rollout_completes(real_scenario):
    config = _config(rollouts=2, candidates=3)
    now = real_scenario.current_time_index
    rollouts, stats = _sim(config, formulation=PickRandom(fail_at_step=now + 30)).run(real_scenario)
    validate_rollouts(rollouts, real_scenario, num_rollouts=2)
    assert stats.status_counts["exception"] == 1
    assert stats.fallbacks == 2 * 50
    assert "injected solver failure" in stats.errors[0]


def test_heading_follows_velocity_and_is_held_when_slow():
    v = np.array([[[1.0, 0.0], [0.0, 0.1], [0.0, 2.0], [-3.0, 0.0]]])  # [1, T=4, 2]
    h = heading_from_velocity(v, np.array([0.3]), min_speed=0.5)
    np.testing.assert_allclose(h[0], [0.0, 0.0, np.pi / 2, np.pi])
    h = heading_from_velocity(v[:, 1:2], np.array([0.3]), min_speed=0.5)
    np.testing.assert_allclose(h[0], [0.3])


@pytest.mark.parametrize("policy", ["log_replay", "constant_velocity", "mps"])
def test_ego_policies_drive_the_sdc_separately(real_scenario, policy):
    from mps_opt.data import sim_agent_indices

    config = _config(rollouts=2, candidates=3, ego_policy=policy)
    rollouts, _ = _sim(config).run(real_scenario)
    sdc = int(np.flatnonzero(sim_agent_indices(real_scenario) == real_scenario.sdc_index)[0])
    tr = real_scenario.tracks
    now = real_scenario.current_time_index
    if policy == "log_replay":
        fut = tr.valid[real_scenario.sdc_index, now + 1:]
        np.testing.assert_allclose(rollouts.x[:, sdc, fut], np.broadcast_to(
            tr.x[real_scenario.sdc_index, now + 1:][fut], (2, fut.sum())))
    elif policy == "constant_velocity":
        t = np.arange(1, 81) * 0.1
        np.testing.assert_allclose(rollouts.x[0, sdc],
                                   tr.x[real_scenario.sdc_index, now] + t * tr.vx[real_scenario.sdc_index, now])
    validate_rollouts(rollouts, real_scenario, num_rollouts=2)
