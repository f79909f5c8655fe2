"""nlp's split into independent groups of agents (``split_components``) on a real scene:
the groups partition the NLP's agents with no pair across two groups, and the answer
solved group by group is a stationary point of the one joint NLP (its objective is a sum
over the groups), at the energy the joint solve reaches."""

from __future__ import annotations

import numpy as np
import pytest

from mps_opt.build import build_formulation
from mps_opt.factors.graph import prepare
from mps_opt.formulations.nlp import NLPConfig, agent_groups, candidate_nlp
from mps_opt.problems import SolveStatus


@pytest.fixture(scope="module")
def real_candidate():
    from mps_opt.data.agents import sim_agent_indices
    from mps_opt.data.loading import load_scenario
    from mps_opt.proposals.lane_graph import LaneGraphProposal
    from mps_opt.scene import initial_history

    from solvers.common import REAL

    sc = load_scenario(REAL)
    hist = initial_history(sc, sim_agent_indices(sc), 1)
    props = LaneGraphProposal().propose(hist, 40, 4, np.random.default_rng(1))
    form = build_formulation(NLPConfig(temperature=0.0))
    batch = prepare(hist, props, 0.1)
    X0 = form.two_step.smooth(batch).solution[0, 0].astype(np.float64)
    nlp = candidate_nlp(form.config, batch, sc, form.two_step.scorer, X0, 0, 0)
    return form, nlp, X0


def _gradient(nlp, states):
    """The joint NLP objective's gradient [n] at states [N, F, 4]."""
    from mps_opt.factors import symbolic

    x, p, f, grad_f, _ = symbolic.functions(nlp)
    sym = symbolic.prepare(nlp)
    xs = np.array(states, float)[sym.active]
    xs[..., :2] -= nlp.current[sym.active, None, :2]
    return np.asarray(grad_f(xs.reshape(-1), sym.data)[1]).ravel()


def test_groups_partition_the_agents_and_no_pair_crosses(real_candidate):
    _, nlp, _ = real_candidate
    groups = agent_groups(nlp)
    assert len(groups) > 1  # the real scene splits
    cover = np.sum(groups, axis=0)
    np.testing.assert_array_equal(cover, np.asarray(nlp.valid, int))
    label = np.argmax(np.stack(groups), 0)
    i, j = nlp.pairs[:, 0], nlp.pairs[:, 1]
    assert (label[i] == label[j]).all()
    # every group but the last is linked by pairs; the last may be the pair-free agents
    paired = np.zeros(len(label), bool)
    paired[i] = paired[j] = True
    assert all(paired[g].all() for g in groups[:-1])
    assert paired[groups[-1]].all() or not paired[groups[-1]].any()


def test_group_solves_are_stationary_for_the_joint_nlp(real_candidate):
    form, nlp, X0 = real_candidate
    X, status, _, usable, info = form._solve_groups(nlp, X0)
    assert usable and status == SolveStatus.OPTIMAL and info["groups"] > 1
    joint = form.backend.solve(nlp, max_cpu_time=form.config.max_cpu_time)
    assert joint.status == SolveStatus.OPTIMAL
    g_split = np.abs(_gradient(nlp, X)).max()
    g_start = np.abs(_gradient(nlp, X0)).max()
    assert g_split < 1e-6 * max(1.0, g_start) < g_start
    from mps_opt.factors.symbolic import nlp_energies

    e_split = sum(nlp_energies(nlp, X).values())
    e_joint = sum(nlp_energies(nlp, np.asarray(joint.solution)).values())
    assert e_split == pytest.approx(e_joint, rel=1e-6)


def test_unsplit_config_solves_one_nlp(real_candidate):
    form, nlp, X0 = real_candidate
    form1 = build_formulation(NLPConfig(temperature=0.0, split_components=False))
    X, status, _, usable, info = form1._solve_groups(nlp, X0)
    assert "groups" not in info and usable and status == SolveStatus.OPTIMAL
    joint = form1.backend.solve(nlp, max_cpu_time=form1.config.max_cpu_time)
    np.testing.assert_array_equal(X, np.asarray(joint.solution))



class _Fails:
    """The ipopt backend, except that every NLP holding one of ``agents`` fails (a
    status, the warm start as its solution)."""

    def __init__(self, inner, agents):
        self.inner, self.agents, self.config = inner, np.asarray(agents), inner.config

    def solve(self, nlp, **kw):
        from mps_opt.problems import SolveResult

        if np.asarray(nlp.valid, bool)[self.agents].any():
            return SolveResult(np.array(nlp.initial, float), SolveStatus.NUMERICAL_ERROR, 3,
                               0.01, "failing")
        return self.inner.solve(nlp, **kw)


def test_a_failed_group_keeps_its_warm_start_and_the_others_their_answers(real_candidate):
    form, nlp, X0 = real_candidate
    groups = agent_groups(nlp)
    big = groups[0]
    failing = build_formulation(NLPConfig(temperature=0.0))
    failing.backend = _Fails(form.backend, np.flatnonzero(big)[:1])
    X, status, _, usable, info = failing._solve_groups(nlp, X0)
    assert status == SolveStatus.NUMERICAL_ERROR and usable
    assert info["groups_failed"] == 1 and info["groups"] == len(groups)
    np.testing.assert_array_equal(X[big], X0[big])
    moved = np.abs(X - X0).max(axis=(1, 2)) > 1e-6
    assert moved[~big].any()
    # every group failing: nothing usable, so the candidate falls back
    failing.backend = _Fails(form.backend, np.arange(len(big)))
    _, status, _, usable, info = failing._solve_groups(nlp, X0)
    assert status == SolveStatus.NUMERICAL_ERROR and not usable
    assert info["groups_failed"] == len(groups)


class _Slow:
    """A backend whose solves report ``wall`` more seconds than they took (as on a loaded
    machine), or (``burn``) first spend that much CPU time."""

    def __init__(self, inner, wall: float, burn: bool = False):
        self.inner, self.wall, self.burn = inner, wall, burn
        self.name, self.problem_classes = inner.name, inner.problem_classes

    def solve(self, nlp, **kw):
        import time

        if self.burn:
            end = time.process_time() + self.wall
            while time.process_time() < end:
                pass
        res = self.inner.solve(nlp, **kw)
        return res.replace(seconds=res.seconds + self.wall)


def test_the_shared_time_budget_counts_cpu_seconds_not_wall_seconds(real_candidate):
    # the groups share max_cpu_time in CPU seconds: slow wall clocks leave every group
    # its solve; CPU time spent by the first group leaves the others none
    form, nlp, X0 = real_candidate
    groups = agent_groups(nlp)
    slow = build_formulation(NLPConfig(temperature=0.0, max_cpu_time=5.0))
    slow.backend = _Slow(form.backend, 100.0)
    _, status, _, usable, info = slow._solve_groups(nlp, X0)
    assert usable and info["groups_failed"] == 0 and info["groups"] == len(groups)
    assert info["seconds"] >= 100.0 * len(groups)  # the reported wall seconds stay wall
    busy = build_formulation(NLPConfig(temperature=0.0, max_cpu_time=0.5))
    busy.backend = _Slow(form.backend, 0.6, burn=True)
    _, status, _, usable, info = busy._solve_groups(nlp, X0)
    assert status == SolveStatus.TIME_LIMIT and info["groups_failed"] == len(groups) - 1
