"""scp and nlp on hand-made scenes: they lower the f_O + f_C energy and the number of
overlapping boxes compared with two_step; failures are statuses with the two_step
fallback; the CasADi objective mirrors the numpy factor definitions."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from mps_opt.kinematics import heading_from_velocity
from mps_opt.factors.graph import prepare
from mps_opt.formulations._boxes import count_overlaps, separation
from mps_opt.formulations.base import FactorWeightsConfig, FieldConfig
from mps_opt.formulations.constrained_qp import ConstrainedQPConfig, LimitsConfig, TypeLimits
from mps_opt.formulations.nlp import NLPConfig, candidate_nlp
from mps_opt.formulations.scp import SCPConfig
from mps_opt.formulations.two_step import TwoStepConfig
from mps_opt.problems import SolveResult, SolveStatus
from mps_opt.factors.symbolic import nlp_energies
from mps_opt.build import build_formulation

from .scenes import line, make_scene, proposals_from

F = 30


def _collision_scene():
    # two cars head-on, 0.5 m lateral offset: the anchors run through each other
    sc, hist = make_scene([[0.0, 0.0, 10.0, 0.0], [40.0, 0.5, -10.0, 0.0]])
    anchors = np.stack([line([0, 0], [10, 0], F), line([40, 0.5], [-10, 0], F)])[None]
    return sc, hist, proposals_from(anchors)


def _road_scene():
    # a car whose anchors drift over a road edge along y = -2 (road on the left, y > -2)
    edge = np.array([[-50.0, -2.0], [150.0, -2.0]])
    sc, hist = make_scene([[0.0, 0.0, 10.0, 0.0]], road_edges=[edge])
    anchors = line([0, 0], [10.0, -0.8], F)[None, None]
    return sc, hist, proposals_from(anchors)


def _overlaps(ref, hist):
    tr = ref.trajectory[0]
    h = heading_from_velocity(tr[..., 2:], hist.current_heading[0], 0.5)
    return count_overlaps(tr[..., :2], h, hist.length, hist.width)


def _offroad_steps(ref):
    return int((ref.trajectory[0, 0, :, 1] - 1.0 < -2.0).sum())  # half width 1 m


def _of(ref):
    j = ref.chosen[0]
    return ref.factor_energies["obstacle"][0, j] + ref.factor_energies["collision"][0, j]


# the paper's weights prefer a near miss over swerving in this scene (f_C <= 1 per pair
# and step); a heavier collision weight makes separation the lower-energy answer
W = FactorWeightsConfig(collision=20.0, obstacle=20.0)


# scp and nlp at argmin selection with the heavier weights W
JOINT = pytest.mark.parametrize("make", [
    lambda: build_formulation(SCPConfig(temperature=0.0, weights=W)),
    lambda: build_formulation(NLPConfig(temperature=0.0, weights=W)),
], ids=["scp", "nlp"])


def _two(weights=W):
    return build_formulation(TwoStepConfig(temperature=0.0, weights=weights))


@JOINT
def test_collision_course(make):
    sc, hist, props = _collision_scene()
    two = _two().refine(hist, props, np.random.default_rng(0))
    form = make()
    out = form.refine(hist, props, np.random.default_rng(0))
    assert _overlaps(two, hist) > 0
    assert _overlaps(out, hist) < _overlaps(two, hist)
    assert _of(out) < _of(two)
    assert out.fallbacks == 0 and sum(out.status_counts.values()) == 1


def test_scp_removes_every_overlap_and_keeps_paper_weights_working():
    sc, hist, props = _collision_scene()
    two = _two(FactorWeightsConfig()).refine(hist, props, np.random.default_rng(0))
    form = build_formulation(SCPConfig(temperature=0.0))
    out = form.refine(hist, props, np.random.default_rng(0))
    assert _overlaps(out, hist) == 0 < _overlaps(two, hist)
    assert _of(out) < _of(two)
    info = out.info["candidates"][0]
    assert info["status"] == "optimal" and info["iterations"] <= 10
    assert info["violation"] < 1e-3 < info["violation_start"]


@JOINT
def test_road_edge_crossing(make):
    sc, hist, props = _road_scene()
    two = _two().refine(hist, props, np.random.default_rng(0))
    out = make().refine(hist, props, np.random.default_rng(0))
    assert _offroad_steps(two) > 5
    assert _offroad_steps(out) < _offroad_steps(two)
    assert _of(out) < _of(two)


def test_scp_keeps_box_on_road():
    sc, hist, props = _road_scene()
    out = build_formulation(SCPConfig(temperature=0.0)).refine(hist, props, np.random.default_rng(0))
    assert _offroad_steps(out) == 0


def test_only_the_best_m_candidates_are_refined_and_selectable():
    sc, hist = make_scene([[0.0, 0.0, 10.0, 0.0], [40.0, 0.5, -10.0, 0.0]])
    a = [np.stack([line([0, 0], [10, 0.3 * j], F), line([40, 0.5], [-10, 0], F)]) for j in range(4)]
    props = proposals_from(np.stack(a))
    out = build_formulation(SCPConfig(temperature=1.0, refine_top=2)).refine(hist, props, np.random.default_rng(3))
    assert np.isfinite(out.energies).sum() == 2
    assert np.isfinite(out.energies[0, out.chosen[0]])


class _Failing:
    """A QP backend whose every solve fails numerically."""

    name = "failing"
    from mps_opt.problems import ProblemClass as _PC

    problem_classes = frozenset({_PC.QP, _PC.LEAST_SQUARES})

    def solve(self, problem, **kw):
        n = problem.num_variables
        batch = problem.batch_shape
        return SolveResult(np.full(batch + (n,), np.nan), SolveStatus.NUMERICAL_ERROR, 0, 0.0,
                           "failing", statuses=np.full(batch, SolveStatus.NUMERICAL_ERROR,
                                                       dtype=object) if batch else None)


def test_scp_failing_backend_falls_back_to_two_step():
    sc, hist, props = _collision_scene()
    form = build_formulation(SCPConfig(temperature=0.0))
    form.backend = _Failing()
    out = form.refine(hist, props, np.random.default_rng(0))
    two = build_formulation(TwoStepConfig(temperature=0.0)).refine(hist, props, np.random.default_rng(0))
    assert out.status_counts == {"numerical_error": 1}
    assert out.fallbacks == 1
    np.testing.assert_allclose(out.trajectory, two.trajectory, atol=1e-4)


def test_nlp_iteration_cap_is_a_status_never_an_exception():
    sc, hist, props = _collision_scene()
    from mps_opt.solvers.registry import get_backend

    form = build_formulation(NLPConfig(temperature=0.0, weights=W), get_backend("ipopt", max_iter=1).config)
    out = form.refine(hist, props, np.random.default_rng(0))
    assert set(out.status_counts) <= {"max_iterations", "optimal"}
    assert np.isfinite(out.trajectory).all()


def test_nlp_non_finite_data_is_invalid_input():
    sc, hist, props = _collision_scene()
    form = build_formulation(NLPConfig(temperature=0.0))
    batch = prepare(hist, props, 0.1)
    X0 = form.two_step.smooth(batch).solution[0, 0].astype(np.float64)
    nlp = candidate_nlp(form.config, batch, sc, form.two_step.scorer, X0, 0, 0)
    bad = dataclasses.replace(nlp, initial=np.where(np.arange(F)[None, :, None] == 3, np.nan,
                                                    nlp.initial))
    res = form.backend.solve(bad)
    assert res.status == SolveStatus.INVALID_INPUT


def test_constrained_qp_infeasible_is_a_status_with_fallback():
    # a car at 10 m/s, 3 m from an edge across its path, may brake at 0.5 m/s^2 only
    edge = np.array([[3.0 + 2.25, -50.0], [3.0 + 2.25, 50.0]])  # road on the left: x < 5.25
    sc, hist = make_scene([[0.0, 0.0, 10.0, 0.0]], road_edges=[edge])
    props = proposals_from(line([0, 0], [10, 0], F)[None, None])
    cfg = ConstrainedQPConfig(temperature=0.0, limits=LimitsConfig(
        acceleration=TypeLimits(vehicle=0.5)))
    out = build_formulation(cfg).refine(hist, props, np.random.default_rng(0))
    assert out.fallbacks == 1
    assert "infeasible" in out.status_counts or any(
        k in out.status_counts for k in ("max_iterations", "numerical_error"))
    two = build_formulation(TwoStepConfig(temperature=0.0)).refine(hist, props, np.random.default_rng(0))
    np.testing.assert_allclose(out.trajectory, two.trajectory, atol=1e-3)


def test_casadi_objective_mirrors_numpy_factors():
    # three cars close together near an edge; exact max in CasADi vs mps_opt.factors
    edge = np.array([[-50.0, -2.5], [150.0, -2.5]])
    sc, hist = make_scene([[0.0, 0.0, 8.0, 0.0], [5.0, 1.5, 6.0, 0.5], [12.0, -1.0, 3.0, 0.0]],
                          road_edges=[edge])
    anchors = np.stack([line([0, 0], [8, 0], F), line([5, 1.5], [6, -0.5], F),
                        line([12, -1], [3, 0.2], F)])[None]
    props = proposals_from(anchors)
    cfg = NLPConfig(field=FieldConfig(cutoff=12.0), pair_buffer=50.0)
    form = build_formulation(cfg)
    batch = prepare(hist, props, 0.1)
    X0 = form.two_step.smooth(batch).solution[0, 0].astype(np.float64)
    X = X0 + np.random.default_rng(0).normal(scale=0.3, size=X0.shape)
    # built at X itself, so the road-edge points are the scorer's (nearby points of X's
    # grid cells) and the headings are X's
    nlp = candidate_nlp(cfg, batch, sc, form.two_step.scorer, X, 0, 0)
    ours = nlp_energies(nlp, X, smooth=False)
    totals, _ = form.two_step.scorer.energies(X[None, None], batch, sc)
    smooth = sum(totals[k][0, 0] for k in ("motion", "goal", "linear_motion", "velocity_change"))
    assert ours["smooth"] == pytest.approx(smooth, rel=1e-4)
    assert ours["collision"] == pytest.approx(totals["collision"][0, 0], rel=1e-3, abs=1e-4)
    assert totals["obstacle"][0, 0] > 0.1
    assert ours["obstacle"] == pytest.approx(totals["obstacle"][0, 0], rel=1e-3, abs=1e-4)
    # the smooth maximum is a lower bound within tau * log(points)
    soft = nlp_energies(nlp, X, smooth=True)
    assert soft["collision"] <= ours["collision"] + 1e-9
    assert soft["collision"] >= ours["collision"] * 0.5


def test_separation_matches_hand_cases():
    # two axis-aligned 4x2 boxes 5 m apart along x: 1 m gap; overlapping by 1 m
    sep, axis = separation(np.array([5.0, 0]), np.zeros(2), 0.0, 0.0, 4.0, 2.0, 4.0, 2.0)
    assert sep == pytest.approx(1.0) and np.allclose(axis, [1, 0])
    sep, _ = separation(np.array([3.0, 0]), np.zeros(2), 0.0, 0.0, 4.0, 2.0, 4.0, 2.0)
    assert sep == pytest.approx(-1.0)
    # rotated 90 degrees: the other box is 2 wide along x now
    sep, _ = separation(np.array([3.5, 0]), np.zeros(2), np.pi / 2, 0.0, 4.0, 2.0, 4.0, 2.0)
    assert sep == pytest.approx(0.5)


def _real_scene_inputs(rollouts=1, horizon=40, candidates=6, seed=1):
    """(history, lane-graph proposals) of the real scene of the solver tests."""
    from mps_opt.data.agents import sim_agent_indices
    from mps_opt.data.loading import load_scenario
    from mps_opt.proposals.lane_graph import LaneGraphProposal
    from mps_opt.scene import initial_history

    from solvers.common import REAL

    sc = load_scenario(REAL)
    hist = initial_history(sc, sim_agent_indices(sc), rollouts)
    return hist, LaneGraphProposal().propose(hist, horizon, candidates,
                                             np.random.default_rng(seed))


def test_scp_real_scene_leaves_only_logged_overlaps():
    from mps_opt.formulations._boxes import overlapping_pairs
    from mps_opt.formulations._joint import overlapping_now

    hist, props = _real_scene_inputs()
    two = build_formulation(TwoStepConfig(temperature=0.0)).refine(hist, props, np.random.default_rng(0))
    form = build_formulation(SCPConfig(temperature=0.0))
    out = form.refine(hist, props, np.random.default_rng(0))
    assert out.fallbacks == 0 and out.info["candidates"][0]["iterations"] <= 15
    tr = out.trajectory[0]
    h = heading_from_velocity(tr[..., 2:], hist.current_heading[0], 0.5)
    i, j, t, _ = overlapping_pairs(tr[..., :2], h, hist.length, hist.width)
    logged = overlapping_now(prepare(hist, props, 0.1), 0)
    assert all((a, b) in logged for a, b in zip(i.tolist(), j.tolist()))
    assert len(i) < _overlaps(two, hist)


class _PlainSolves:
    """The osqp backend seen through ``solve`` only (no sessions): every QP a new set-up."""

    name = "plain_osqp"

    def __init__(self):
        from mps_opt.solvers.registry import get_backend

        self.inner = get_backend("osqp")
        self.config = self.inner.config
        self.problem_classes = self.inner.problem_classes

    def solve(self, problem, **kw):
        return self.inner.solve(problem, **kw)


def test_scp_rounds_reuse_osqp_solvers_with_the_same_quality():
    sc, hist, props = _collision_scene()
    form = build_formulation(SCPConfig(temperature=0.0))
    out = form.refine(hist, props, np.random.default_rng(0))
    plain = build_formulation(SCPConfig(temperature=0.0))
    plain.backend = _PlainSolves()
    ref = plain.refine(hist, props, np.random.default_rng(0))
    a, b = out.info["candidates"][0], ref.info["candidates"][0]
    assert a["reused"] > 0 and b["reused"] == 0
    assert a["status"] == b["status"] == "optimal"
    assert a["merit"] <= a["merit_start"]
    # warm starts change OSQP's answers within its tolerance, so the iterates differ: the
    # merits agree within SCP's own stopping tolerance (a predicted decrease below it stops)
    tol = form.config.tolerance * (1.0 + abs(b["merit"]))
    assert abs(a["merit"] - b["merit"]) <= tol
    assert a["violation"] < 1e-3 and b["violation"] < 1e-3


def test_scp_sessions_give_the_same_answers_on_threads():
    # one session per component, used by one thread at a time: solving the components of
    # a round concurrently changes nothing
    hist, props = _real_scene_inputs()
    one = build_formulation(SCPConfig(temperature=0.0)).refine(hist, props, np.random.default_rng(0))
    two = build_formulation(SCPConfig(temperature=0.0, qp_threads=2)).refine(
        hist, props, np.random.default_rng(0))
    assert one.info["candidates"][0]["reused"] > 0
    np.testing.assert_array_equal(one.trajectory, two.trajectory)
    assert one.info["candidates"][0]["merit"] == two.info["candidates"][0]["merit"]



def _same_refinement(a, b):
    np.testing.assert_array_equal(a.trajectory, b.trajectory)
    np.testing.assert_array_equal(a.chosen, b.chosen)
    np.testing.assert_array_equal(a.energies, b.energies)
    assert a.status_counts == b.status_counts and a.fallbacks == b.fallbacks
    # everything but the timings ("seconds", "build_seconds")
    drop = lambda c: {k: v for k, v in c.items() if not k.endswith("seconds")}  # noqa: E731
    assert [drop(c) for c in a.info["candidates"]] == [drop(c) for c in b.info["candidates"]]


@pytest.mark.parametrize("pool, workers", [("threads", 3), ("processes", 2)])
def test_scp_candidate_workers_give_the_same_answers_in_the_same_order(pool, workers):
    # each candidate is refined whole by one worker (a thread, or a forked process) and
    # the results are folded in the order of the candidates: the workers change no
    # answer, statistic or order
    from mps_opt.workers import can_fork

    if pool == "processes" and not can_fork():
        pytest.skip("needs fork")
    hist, props = _real_scene_inputs(rollouts=2, horizon=30, candidates=4, seed=2)
    out = {}
    for key, n in (("one", 1), (pool, workers)):
        cfg = SCPConfig(temperature=1.0, refine_top=2, candidate_workers=n,
                        candidate_pool=pool)
        out[key] = build_formulation(cfg).refine(hist, props, np.random.default_rng(0))
    assert len(out["one"].info["candidates"]) == 4
    _same_refinement(out["one"], out[pool])


def test_nlp_candidates_on_forked_workers_give_the_same_answers():
    # the NLPs are solved in the workers, the exact-energy check of each answer in this
    # process after them (settle): the same answers, statuses and energies as one by one
    from mps_opt.formulations.nlp import NLPConfig
    from mps_opt.workers import can_fork

    if not can_fork():
        pytest.skip("needs fork")
    hist, props = _real_scene_inputs(rollouts=2, horizon=30, candidates=4, seed=2)
    out = {}
    for pool, n in (("threads", 1), ("processes", 2)):
        cfg = NLPConfig(temperature=1.0, refine_top=2, candidate_workers=n, candidate_pool=pool)
        out[pool] = build_formulation(cfg).refine(hist, props, np.random.default_rng(0))
    assert len(out["threads"].info["candidates"]) == 4
    assert all("energy" in c for c in out["threads"].info["candidates"])
    _same_refinement(out["threads"], out["processes"])


def test_candidate_threads_is_the_earlier_name_of_candidate_workers():
    assert SCPConfig(candidate_threads=3).candidate_workers == 3


def test_scp_heading_rounds_stop_when_the_refresh_changes_little(monkeypatch):
    # another heading round runs after a converged one only when the refreshed headings
    # raise the merit by more than the stopping tolerance; otherwise the refinement ends
    import mps_opt.formulations._scp as S
    import mps_opt.formulations.scp as SCP_MOD
    from mps_opt.problems import SolveStatus as St

    per_candidate = []  # per candidate: (merit at the round's start, its end, status, accepted)
    rounds, candidate = S._rounds, SCP_MOD.scp_candidate

    def spy_rounds(X, scene, weights, s, *a):
        out = rounds(X, scene, weights, s, *a)
        per_candidate[-1][0].append((S.merit(X, scene, weights, s)[0], out[4], out[1], out[3]))
        return out

    def spy_candidate(*a, **k):
        per_candidate.append(([], None))
        out = candidate(*a, **k)
        per_candidate[-1] = (per_candidate[-1][0], out)
        return out

    monkeypatch.setattr(S, "_rounds", spy_rounds)
    monkeypatch.setattr(SCP_MOD, "scp_candidate", spy_candidate)
    # 12 candidates: the rule fires on a few (two here; it needs a round that converged
    # and a refresh that changes the merit by little)
    hist, props = _real_scene_inputs(rollouts=2, candidates=6)
    # one candidate at a time: the spies append to per_candidate in call order
    cfg = SCPConfig(temperature=0.0, refine_top=6, candidate_workers=1)
    build_formulation(cfg).refine(hist, props, np.random.default_rng(0))
    tol = lambda f: cfg.tolerance * (1.0 + abs(f))  # noqa: E731
    ended_early = 0
    assert len(per_candidate) == 12
    for calls, out in per_candidate:
        for (_, f_end, status, _), (f_start, *_) in zip(calls, calls[1:]):
            if status == St.OPTIMAL:
                assert f_start - f_end > tol(f_end)
        _, f_end, status, acc = calls[-1]
        # out.merit: the merit with the headings refreshed at the result
        if (len(calls) < cfg.heading_rounds and status == St.OPTIMAL and acc > 0
                and out.violation > 1e-3 and out.iterations < cfg.max_iterations):
            assert out.merit - f_end <= tol(f_end)
            ended_early += 1
    assert ended_early > 0


class _Waiting(_PlainSolves):
    """osqp solves that also pass ``wait`` seconds of wall time, idle (``busy``: spent
    computing instead), as a loaded machine or a slow QP would."""

    def __init__(self, wait: float, busy: bool = False):
        super().__init__()
        self.wait, self.busy, self.calls = wait, busy, 0

    def solve(self, problem, **kw):
        import time

        self.calls += 1
        if self.busy:
            end = time.thread_time() + self.wait
            while time.thread_time() < end:
                pass
        else:
            time.sleep(self.wait)
        return super().solve(problem, **kw)


def test_scp_time_limit_counts_cpu_seconds_not_wall_seconds():
    # the limit is the candidate's own CPU time: idle wall time (a loaded machine) never
    # cuts a candidate, CPU time spent in its QPs does
    sc, hist, props = _collision_scene()

    def run(backend):
        form = build_formulation(SCPConfig(temperature=0.0, time_limit=0.5))
        form.backend = backend
        out = form.refine(hist, props, np.random.default_rng(0))
        return out.info["candidates"][0], backend.calls

    idle, calls = run(_Waiting(0.6))
    assert calls > 1 and idle["status"] == "optimal"  # > 0.6 s of wall time per QP
    busy, calls = run(_Waiting(0.6, busy=True))
    assert calls == 1 and busy["status"] == "time_limit"


def test_candidate_threads_stop_at_an_error_and_run_no_queued_candidate():
    # an exception in one candidate reaches the caller; candidates still queued are not run
    # (Executor.map cancels them when its results are abandoned)
    import threading

    from mps_opt.formulations._joint import thread_map, thread_pool

    started = []
    gate = threading.Event()

    def fn(w):
        started.append(w)
        if w == 0:
            raise RuntimeError("candidate 0 failed")
        gate.wait(5.0)
        return w

    with pytest.raises(RuntimeError, match="candidate 0 failed"):
        try:
            thread_map(fn, list(range(50)), 2, "candidate")
        finally:
            gate.set()
    # the pool runs its queue in order: once a task submitted now has run, every candidate
    # that was not cancelled has started
    thread_pool("candidate", 2).submit(lambda: None).result()
    assert len(started) < 50
    assert thread_map(lambda w: w * w, list(range(7)), 2, "candidate") == [w * w for w in range(7)]


def test_settled_components_are_already_at_their_qp_optimum(monkeypatch):
    # every component that _settled leaves out is solved here anyway (clarabel, to high
    # accuracy): its optimum is the current iterate, up to what a gradient of 1e-3 allows
    import mps_opt.formulations._scp as S
    from mps_opt.solvers.registry import get_backend

    hist, props = _real_scene_inputs()
    rounds = []
    settled = S._settled

    def record(*args):
        flags = settled(*args)
        grad = args[-2]  # [N, 4F]
        rounds.append((grad.shape[1] // 4, flags, []))
        return np.zeros_like(flags)  # solve every component

    build = S._component_qp

    def keep_qp(X, scene, weights, s, radius, agents, *rest):
        qp = build(X, scene, weights, s, radius, agents, *rest)
        rounds[-1][2].append((agents, qp))
        return qp

    monkeypatch.setattr(S, "_settled", record)
    monkeypatch.setattr(S, "_component_qp", keep_qp)
    # every iteration builds the QPs of every unsettled component (no stop certified, no
    # component left out, by the decrease bound)
    build_formulation(SCPConfig(temperature=0.0, settled_gradient=1e-3,
                                stop_bound=False, skip_bound=0.0)).refine(
        hist, props, np.random.default_rng(0))
    clarabel = get_backend("clarabel")
    checked = 0
    for F, flags, qps in rounds:
        assert len(flags) == len(qps)
        for (agents, qp), flag in zip(qps, flags):
            if not flag:
                continue
            res = clarabel.solve(qp)
            assert res.status.ok
            x = np.asarray(res.solution).reshape(-1)
            x0 = qp.initial
            assert np.all(x0[len(agents) * 4 * F:] == 0)  # no row violated at X
            obj = lambda v: 0.5 * v @ (qp.P @ v) + qp.q @ v  # noqa: E731
            # at most this much lower anywhere (measured: 5.6e-7, moves of 0.2 mm at most)
            assert obj(x0) - obj(x) <= 1e-5
            assert np.abs(x - x0)[: len(agents) * 4 * F].max() < 1e-3
            checked += 1
    assert checked >= 5


def _qps_and_candidates(monkeypatch, hist, props, **settings):
    """(QPs solved, per-candidate info) of an scp refinement, one candidate at a time,
    of ``refine_top`` (6 unless set) candidates per rollout, with ``settings``."""
    import mps_opt.formulations._scp as S

    solve_all = S._solve_all
    count = [0]

    def counting(solvers, qps, threads):
        count[0] += len(qps)
        return solve_all(solvers, qps, threads)

    monkeypatch.setattr(S, "_solve_all", counting)
    cfg = SCPConfig(temperature=0.0, candidate_workers=1, **{"refine_top": 6, **settings})
    res = build_formulation(cfg).refine(hist, props, np.random.default_rng(0))
    return count[0], res.info["candidates"]


def test_settled_gradient_solves_fewer_qps_to_the_same_merit(monkeypatch):
    hist, props = _real_scene_inputs()
    # one candidate; no component left out by the decrease bound (it would leave out the
    # settled ones)
    (n0, (a,)), (n1, (b,)) = (
        _qps_and_candidates(monkeypatch, hist, props, refine_top=1, settled_gradient=tol,
                            skip_bound=0.0) for tol in (0.0, 1e-3))
    assert n1 < n0
    assert a["status"] == b["status"] == "optimal"
    tol = SCPConfig().tolerance * (1.0 + abs(a["merit"]))
    assert abs(a["merit"] - b["merit"]) <= tol
    assert b["violation"] <= a["violation"] + 1e-3


def test_scp_row_keys_name_each_row_once_and_carry_duals_to_new_set_ups(monkeypatch):
    import mps_opt.formulations._scp as S

    hist, props = _real_scene_inputs()
    keys_of, qps = [], []
    row_keys, build = S._row_keys, S._component_qp

    def keep_keys(*a):
        keys_of.append(row_keys(*a))
        return keys_of[-1]

    def keep_qp(*a):
        qps.append(build(*a))
        return qps[-1]

    monkeypatch.setattr(S, "_row_keys", keep_keys)
    monkeypatch.setattr(S, "_component_qp", keep_qp)
    build_formulation(SCPConfig(temperature=0.0, candidate_workers=1)).refine(
        hist, props, np.random.default_rng(0))
    assert len(keys_of) == len(qps) > 10
    warm = 0
    for keys, qp in zip(keys_of, qps):
        assert len(keys) == qp.num_constraints == len(np.unique(keys))
        if qp.initial_dual is not None:
            warm += 1
            assert qp.initial_dual.shape == (qp.num_constraints,)
    assert warm > 0


def test_scp_dual_memory_keeps_the_last_multiplier_of_each_row():
    from mps_opt.formulations._scp import _Solvers
    from mps_opt.solvers.registry import get_backend

    mem = _Solvers(get_backend("osqp"), {})
    assert mem.initial_dual(np.array([3, 1])) is None  # nothing seen yet
    mem.remember(np.array([9, 2, 5]), np.array([-1.0, -2.0, 0.5]))
    np.testing.assert_array_equal(mem.initial_dual(np.array([5, 7, 9])), [0.5, 0.0, -1.0])
    mem.remember(np.array([7, 9]), np.array([-3.0, -4.0]))  # 9 replaced, 7 added
    np.testing.assert_array_equal(mem.initial_dual(np.array([2, 7, 9, 100])),
                                  [-2.0, -3.0, -4.0, 0.0])
    assert mem.initial_dual(np.array([0, 4, 100])) is None  # none of these seen


def test_decrease_bound_is_never_below_the_predicted_decrease(monkeypatch):
    # the dual bound certifies a round's stop without its QPs, and leaves out components
    # by their own bounds: both must hold for whatever the QPs answer, and the total be
    # tight enough to fire where they would stop
    import mps_opt.formulations._scp as S

    hist, props = _real_scene_inputs(rollouts=2, candidates=6)
    seen = []
    bound, predicted = S.decrease_bound, S.predicted_decrease
    build, solve_all = S._component_qp, S._solve_all

    def spy_bound(*a):
        f, s = a[11], a[14]
        total, per = bound(*a)
        seen.append({"bound": total, "per": per, "tol": s.tolerance * (1.0 + abs(f)),
                     "qps": []})
        return np.inf, per  # never stop by the bound: solve the QPs, see what they predict

    def spy_qp(*a):
        seen[-1]["qps"].append(build(*a))
        return seen[-1]["qps"][-1]

    def spy_solve(solvers, qps, threads):
        seen[-1]["results"] = solve_all(solvers, qps, threads)
        return seen[-1]["results"]

    def spy_predicted(*a):
        seen[-1]["predicted"] = predicted(*a)
        return seen[-1]["predicted"]

    for name, spy in (("decrease_bound", spy_bound), ("_component_qp", spy_qp),
                      ("_solve_all", spy_solve), ("predicted_decrease", spy_predicted)):
        monkeypatch.setattr(S, name, spy)
    build_formulation(SCPConfig(temperature=0.0, refine_top=6, candidate_workers=1,
                                skip_bound=0.0)).refine(hist, props, np.random.default_rng(0))
    both = [e for e in seen if "predicted" in e]
    assert len(both) >= 100  # 130 iterations, 33 of them stops, 21 certified (measured)
    for e in both:  # rounding only: both differences of merits of the same size
        assert e["bound"] >= e["predicted"] - 1e-9 * e["tol"]
        # each component's share: its L1 model (smoothing up to a constant, the exact
        # penalty on its linearized rows) at X minus at its QP's answer
        assert len(e["per"]) == len(e["qps"]) == len(e["results"])
        for qp, res, b in zip(e["qps"], e["results"], e["per"]):
            ns = int(np.isinf(qp.u).sum()) // 2  # rows with slacks, then their bounds
            nv = qp.num_variables - ns

            def model(x):
                z = np.concatenate([x[:nv], np.zeros(ns)])
                return (0.5 * z @ (qp.P @ z) + qp.q[:nv] @ z[:nv]
                        + SCPConfig().penalty * np.maximum(qp.l[:ns] - (qp.A @ z)[:ns], 0.0).sum())

            x = np.asarray(res.solution).reshape(-1)
            assert b >= model(qp.initial) - model(x) - 1e-9 * e["tol"]
    stops = [e for e in both if e["predicted"] <= e["tol"]]
    fired = [e for e in stops if e["bound"] <= e["tol"]]
    assert len(stops) >= 20 and len(fired) >= len(stops) // 2
    # never on an iteration whose QPs go on (that would change the answer)
    assert all(e["predicted"] <= e["tol"] for e in both if e["bound"] <= e["tol"])


def test_stop_bound_solves_fewer_qps_to_the_same_merit(monkeypatch):
    # the stop is the same; the QPs it skips would have left their duals and sessions to
    # later heading rounds, so those rounds' answers may move within the QP tolerance
    hist, props = _real_scene_inputs(rollouts=2, candidates=6)
    n0, a = _qps_and_candidates(monkeypatch, hist, props, stop_bound=False)
    n1, b = _qps_and_candidates(monkeypatch, hist, props, stop_bound=True)
    assert n1 < n0
    assert sum(c["certified"] for c in b) > 0 and sum(c["certified"] for c in a) == 0
    for ca, cb in zip(a, b):
        assert ca["status"] == cb["status"]
        tol = SCPConfig().tolerance * (1.0 + abs(ca["merit"]))
        assert abs(ca["merit"] - cb["merit"]) <= tol


def test_skip_bound_solves_fewer_qps_to_no_higher_merit(monkeypatch):
    # components whose QPs could lower the model by at most a tenth of the stopping
    # tolerance (together) keep their states: far fewer QPs, and no higher merits
    hist, props = _real_scene_inputs(rollouts=2, candidates=6)
    n0, a = _qps_and_candidates(monkeypatch, hist, props, skip_bound=0.0)
    n1, b = _qps_and_candidates(monkeypatch, hist, props, skip_bound=0.1)
    assert n1 < 0.6 * n0  # measured: 333 QPs against 849
    assert sum(c["skipped"] for c in b) > 0 and sum(c["skipped"] for c in a) == 0
    # a candidate's SCP is non-convex: other QPs on the way can end at another local
    # optimum, lower or higher (measured: 1935 against 2318, 1328 against 1271); over the
    # candidates the merit is no higher than their stopping tolerances allow (measured:
    # 31,848 against 32,264)
    tol = sum(SCPConfig().tolerance * (1.0 + abs(c["merit"])) for c in a)
    assert sum(c["merit"] for c in b) <= sum(c["merit"] for c in a) + tol
