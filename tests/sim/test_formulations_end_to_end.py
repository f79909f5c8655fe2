"""Every formulation and proposal model inside the closed loop on a tiny hand-made scene:
two cars driving toward each other in one lane between two road edges, and a pedestrian.

Each MPS call of the loop is recorded, and each formulation is held to what it promises,
recomputed independently of what it reports: no_refinement plays the anchors; two_step's
plans are smoothing optima (no more smoothing energy than their proposals); factorized
gives every agent one of its own smoothed candidates; constrained_qp keeps the limits
two_step breaks; scp's executed boxes never overlap; nlp never ends above its two_step
warm start. Every promise must be exercised at least once in the run.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest

from mps_opt.data.types import Lane, Polyline, RoadMap, Scenario, Tracks, TrafficLights
from mps_opt.factors.graph import prepare
from mps_opt.formulations.base import Refinement
from mps_opt.build import build_formulation
from mps_opt.formulations.two_step import TwoStep, TwoStepConfig
from mps_opt.metrics.collisions import collision_report
from mps_opt.proposals.base import ProposalSet
from mps_opt.rollouts import validate_rollouts
from mps_opt.scene import SceneHistory
from mps_opt.sim.config import resolve_run_config
from mps_opt.sim.loop import Simulator

S = 91


def tiny_scene() -> Scenario:
    t = np.arange(S) * 0.1
    # car A eastbound at 8 m/s from x=-30, car B westbound at 8 m/s from x=+30 (same y),
    # pedestrian walking north on the sidewalk above the upper road edge
    x = np.stack([-30 + 8 * t, 30 - 8 * t, 5 + 0 * t])
    y = np.stack([0 * t, 0.3 + 0 * t, 6 + 1.2 * t])
    vx = np.stack([8 + 0 * t, -8 + 0 * t, 0 * t])
    vy = np.stack([0 * t, 0 * t, 1.2 + 0 * t])
    heading = np.stack([0 * t, np.pi + 0 * t, np.pi / 2 + 0 * t])
    ones = np.ones((3, S))
    tracks = Tracks(x=x, y=y, z=0 * ones, length=ones * [[4.5], [4.5], [0.6]],
                    width=ones * [[2.0], [2.0], [0.6]], height=ones * [[1.6], [1.6], [1.8]],
                    heading=heading, vx=vx, vy=vy, valid=ones.astype(bool),
                    object_id=np.array([1, 2, 3]), object_type=np.array([1, 1, 2]))
    xs = np.linspace(-60, 60, 121)
    edge = lambda yy, d: np.stack([xs[::d], 0 * xs[::d] + yy, 0 * xs[::d]], -1)  # noqa: E731
    road_map = RoadMap(
        lanes=(Lane(10, np.stack([xs, 0 * xs, 0 * xs], -1), lane_type=2, speed_limit_mph=25.0),
               Lane(11, np.stack([xs[::-1], 0 * xs + 0.3, 0 * xs], -1), lane_type=2,
                    speed_limit_mph=25.0)),
        road_edges=(Polyline(20, edge(-4.0, 1), 1), Polyline(21, edge(4.0, -1), 1)),
    )
    return Scenario("tiny_head_on", t, 10, tracks, road_map, TrafficLights.empty(S), sdc_index=0,
                    tracks_to_predict=np.array([1]))


FORMULATIONS = [("no_refinement", None), ("two_step", "closed_form"), ("two_step", "gauss_newton"),
                ("factorized", None), ("constrained_qp", None), ("scp", None), ("nlp", None)]
SMOOTHING = ("motion", "goal", "linear_motion", "velocity_change")
OK_STATUSES = {"optimal", "optimal_inaccurate", "skipped"}


@dataclass(frozen=True)
class Call:
    history: SceneHistory
    proposals: ProposalSet
    refinement: Refinement


class Recorder:
    """The formulation the loop runs, keeping every call's input and answer."""

    def __init__(self, inner):
        self.inner = inner
        self.name, self.problem_class = inner.name, inner.problem_class
        self.calls: list[Call] = []

    def refine(self, history, proposals, rng):
        out = self.inner.refine(history, proposals, rng)
        self.calls.append(Call(history, proposals, out))
        return out


def reference_two_step(formulation) -> TwoStep:
    """two_step (closed form) with the formulation's own weights and fields."""
    cfg = formulation.config.model_dump()
    keep = {k: v for k, v in cfg.items() if k in TwoStepConfig.model_fields}
    return build_formulation(TwoStepConfig(**{**keep, "name": "two_step",
                                              "solver": "closed_form"}))


def smoothing(energies: dict) -> np.ndarray:
    return sum(energies[k] for k in SMOOTHING)


def run(formulation, solver):
    scene = tiny_scene()
    config = resolve_run_config(formulation=formulation, solver=solver,
                                proposal="constant_velocity",
                                sim={"rollouts": 2, "candidates": 3, "horizon": 20,
                                     "replan_every": 10},
                                overrides={"proposal.options.speed_noise": 1.0,
                                           "proposal.options.heading_noise": 0.05})
    built = Simulator(config).formulation
    rec = Recorder(built)
    rollouts, stats = Simulator(config, formulation=rec).run(scene)
    return scene, rollouts, stats, rec.calls, reference_two_step(built)


@pytest.mark.parametrize("formulation,solver", FORMULATIONS)
def test_every_formulation_runs_the_loop(formulation, solver):
    scene, rollouts, stats, calls, two = run(formulation, solver)
    validate_rollouts(rollouts, scene, num_rollouts=2)
    assert stats.replans == 8 * 1 == len(calls)  # one rollout group, 80 steps / R = 10
    assert not stats.errors, stats.errors
    assert set(stats.status_counts) <= OK_STATUSES, stats.status_counts
    rounds = []
    for i, c in enumerate(calls):
        r = c.refinement
        K = len(r.chosen)
        assert np.isfinite(r.trajectory).all()
        assert np.isfinite(r.energies[np.arange(K), r.chosen]).all()
        # the loop executes the first R = 10 steps of the chosen plan
        np.testing.assert_allclose(rollouts.x[:, :, 10 * i:10 * i + 10], r.trajectory[..., :10, 0])
        np.testing.assert_allclose(rollouts.y[:, :, 10 * i:10 * i + 10], r.trajectory[..., :10, 1])
        rounds.append(PROMISES[formulation](c, two, scene))
    # each promise is checked where it has something to show (it is not vacuous here)
    assert any(rounds), f"{formulation}: no call exercised what it promises"
    crashes = [p for r in collision_report(scene, rollouts)["rollouts"] for p in r["pairs"]]
    # hard separation constraints: the head-on cars never touch under scp. The others may
    # (as the log does): among 3 noisy constant-velocity candidates there is often none
    # that avoids the other car within the 2 s horizon
    if formulation == "scp":
        assert not crashes, crashes


def _batch(c: Call):
    return prepare(c.history, c.proposals, 0.1)


def executed_energies(c: Call, two: TwoStep, scene) -> dict[str, np.ndarray]:
    """Factor energies [K] of the chosen plans (``refinement.trajectory``) against their
    chosen candidates' anchors and goals, recomputed by the reference scorer (not the
    energies the formulation reports)."""
    r = c.refinement
    batch = _batch(c)
    K, J = batch.shape[:2]
    frame = np.asarray(r.trajectory, np.float64).copy()
    frame[..., :2] -= batch.origin
    # every slot j holds the chosen plan, so column j scores it against candidate j
    totals, _ = two.scorer.energies(np.repeat(frame[:, None], J, 1).astype(np.float32),
                                    batch, scene)
    k = np.arange(K)
    return {name: v[k, r.chosen] for name, v in totals.items()}


def _chosen(values: np.ndarray, c: Call) -> np.ndarray:
    return values[np.arange(len(c.refinement.chosen)), c.refinement.chosen]


def _no_refinement(c: Call, two, scene) -> bool:
    # the plan is the chosen candidate's anchors, unchanged
    r, k = c.refinement, np.arange(len(c.refinement.chosen))
    np.testing.assert_allclose(r.trajectory[..., :2], c.proposals.anchors[k, r.chosen], atol=1e-4)
    return True


def _two_step(c: Call, two, scene) -> bool:
    # the plan is the smoothing optimum of its candidate: its smoothing energy is no
    # higher than that of the proposal itself (anchors, finite-difference velocities),
    # and the energies the formulation reports are the plan's
    batch = _batch(c)
    raw, _ = two.scorer.energies(batch.finite_difference_states(), batch, scene)
    got = executed_energies(c, two, scene)
    raw_smooth = _chosen(smoothing(raw), c)
    assert (smoothing(got) <= raw_smooth * (1 + 1e-4) + 1e-5).all()
    np.testing.assert_allclose(sum(got.values()), _chosen(c.refinement.energies, c),
                               rtol=1e-3, atol=1e-4)
    return bool((smoothing(got) < raw_smooth - 1e-3).any())


def _factorized(c: Call, two, scene) -> bool:
    # every agent's plan is one of its own smoothed candidates (chosen per agent)
    r, K = c.refinement, len(c.refinement.chosen)
    batch = _batch(c)
    _, states, _ = two.smooth_with_fallback(batch)
    world = np.asarray(states, np.float64)
    world[..., :2] += batch.origin
    gap = np.abs(world - r.trajectory[:, None]).max((-1, -2))  # [K, J, N]
    assert (gap.min(1) < 1e-3).all(), gap.min(1)
    # non-vacuous where a plan combines agents of different joint samples
    return any(len({int(j) for j in gap[k].argmin(0)}) > 1 for k in range(K))


def _constrained_qp(c: Call, two, scene) -> bool:
    # the chosen plans keep the limits (speed, acceleration, road edges) that two_step's
    # plans of the same candidates break, at no less smoothing energy
    from mps_opt.formulations._constrained import violations
    from mps_opt.formulations.constrained_qp import ConstrainedQPConfig, trajectory_limits

    r = c.refinement
    K, N = len(r.chosen), c.history.num_agents
    batch = _batch(c)
    lim = trajectory_limits(ConstrainedQPConfig(), batch, c.history, scene)
    pick = {name: _chosen(np.asarray(v), c).reshape((K * N,) + np.shape(v)[3:])
            for name, v in lim.items()}
    cur = batch.current.reshape(K * N, 4)
    frame = np.asarray(r.trajectory, np.float64).copy()
    frame[..., :2] -= batch.origin
    v = violations(frame.reshape(K * N, -1, 4), cur, dt=0.1, **pick)
    assert max(x.max() for x in v.values()) < 1e-4, v
    _, states, _ = two.smooth_with_fallback(batch)
    unconstrained = _chosen(np.asarray(states, np.float64), c)
    got = executed_energies(c, two, scene)
    base, _ = two.scorer.energies(np.asarray(states), batch, scene)
    assert (smoothing(got) >= _chosen(smoothing(base), c) * (1 - 1e-4) - 1e-5).all()
    v2 = violations(unconstrained.reshape(K * N, -1, 4), cur, dt=0.1, **pick)
    return max(x.max() for x in v2.values()) > 1e-2  # two_step's plan breaks a limit


def _scp(c: Call, two, scene) -> bool:
    # the plans leave two_step's answer where boxes would touch: some call lowers the
    # collision energy of a plan (the run-level check shows no two executed boxes overlap)
    got = executed_energies(c, two, scene)
    base = two.refine(c.history, c.proposals, np.random.default_rng(0))
    before = _chosen(base.factor_energies["collision"], c)
    return bool(((before > 0.1) & (got["collision"] < before - 0.1)).any())


def _nlp(c: Call, two, scene) -> bool:
    # the refined plans' exact energy is never above their warm start (two_step's)
    got = sum(executed_energies(c, two, scene).values())
    base = _chosen(two.refine(c.history, c.proposals, np.random.default_rng(0)).energies, c)
    assert (got <= base * (1 + 1e-4) + 1e-5).all(), (got, base)
    return bool((got < base - 1e-2).any())


PROMISES = {"no_refinement": _no_refinement, "two_step": _two_step, "factorized": _factorized,
            "constrained_qp": _constrained_qp, "scp": _scp, "nlp": _nlp}


@pytest.mark.parametrize("proposal", ["constant_velocity", "lane_graph", "idm", "learned"])
def test_every_proposal_model_runs_the_loop(proposal):
    if proposal == "learned":
        pytest.importorskip("torch")
    scene = tiny_scene()
    config = resolve_run_config(formulation="two_step", proposal=proposal,
                                sim={"rollouts": 2, "candidates": 4, "horizon": 30})
    rollouts, stats = Simulator(config).run(scene)
    validate_rollouts(rollouts, scene, num_rollouts=2)
    assert not stats.errors, stats.errors
