"""Every formulation and proposal model inside the closed loop on a tiny hand-made scene:
two cars driving toward each other in one lane between two road edges, and a pedestrian."""

from __future__ import annotations

import numpy as np
import pytest

from mps_opt.data.types import Lane, Polyline, RoadMap, Scenario, Tracks, TrafficLights
from mps_opt.rollouts import validate_rollouts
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


@pytest.mark.parametrize("formulation,solver", FORMULATIONS)
def test_every_formulation_runs_the_loop(formulation, solver):
    scene = tiny_scene()
    config = resolve_run_config(formulation=formulation, solver=solver,
                                proposal="constant_velocity",
                                sim={"rollouts": 2, "candidates": 3, "horizon": 20,
                                     "replan_every": 10},
                                overrides={"proposal.options.speed_noise": 1.0,
                                           "proposal.options.heading_noise": 0.05})
    rollouts, stats = Simulator(config).run(scene)
    validate_rollouts(rollouts, scene, num_rollouts=2)
    assert stats.replans == 8 * 1  # one rollout group, 80 steps / R = 10
    assert not stats.errors, stats.errors
    assert sum(stats.status_counts.values()) > 0
    # the cars keep moving along the road: after 8 s they have left their start
    travelled = np.hypot(rollouts.x[:, :2, -1] - scene.tracks.x[:2, 10],
                         rollouts.y[:, :2, -1] - scene.tracks.y[:2, 10])
    assert np.all(travelled > 10.0)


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
