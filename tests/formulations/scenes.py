"""Hand-made scenes for the formulation tests: a few agents driving at constant velocity
through the logged history, optional straight road edges, and proposals given as
explicit anchors."""

from __future__ import annotations

import numpy as np

from mps_opt.data.types import ObjectType, Polyline, RoadMap, Scenario, TrafficLights, Tracks
from mps_opt.proposals.base import ProposalSet
from mps_opt.scene import initial_history

NOW = 10
STEPS = 91


def make_scene(states, sizes=None, types=None, road_edges=(), dt=0.1):
    """Scenario and SceneHistory (K = 1) of agents with current states [N, 4]
    (x, y, vx, vy) that moved at constant velocity during the history. road_edges:
    polylines [P, 2] with the road on their left."""
    states = np.asarray(states, float)
    N = len(states)
    sizes = np.asarray(sizes if sizes is not None else [[4.5, 2.0]] * N, float)
    types = np.asarray(types if types is not None else [int(ObjectType.VEHICLE)] * N)
    t = (np.arange(STEPS) - NOW) * dt
    x = states[:, 0:1] + states[:, 2:3] * t
    y = states[:, 1:2] + states[:, 3:4] * t
    heading = np.repeat(np.arctan2(states[:, 3], states[:, 2])[:, None], STEPS, 1)
    full = lambda v: np.repeat(np.asarray(v, float)[:, None], STEPS, 1)  # noqa: E731
    tracks = Tracks(x=x, y=y, z=np.zeros((N, STEPS)), length=full(sizes[:, 0]),
                    width=full(sizes[:, 1]), height=full([1.5] * N), heading=heading,
                    vx=full(states[:, 2]), vy=full(states[:, 3]),
                    valid=np.ones((N, STEPS), bool), object_id=np.arange(N) + 100,
                    object_type=types)
    edges = tuple(Polyline(id=i, points=np.c_[np.asarray(p, float), np.zeros(len(p))])
                  for i, p in enumerate(road_edges))
    sc = Scenario(scenario_id="handmade", timestamps=np.arange(STEPS) * dt,
                  current_time_index=NOW, tracks=tracks, road_map=RoadMap(road_edges=edges),
                  traffic_lights=TrafficLights.empty(STEPS), sdc_index=0)
    return sc, initial_history(sc, np.arange(N), 1, dt)


def proposals_from(anchors):
    """ProposalSet (K = 1) from anchors [J, N, F, 2]; goals are the last anchors."""
    a = np.asarray(anchors, float)[None]
    J, N = a.shape[1:3]
    return ProposalSet(anchors=a, goals=a[..., -1, :].copy(), log_prob=np.zeros((1, J)),
                       valid=np.ones((1, J, N), bool))


def line(start, velocity, F, dt=0.1):
    """[F, 2] constant-velocity anchors from start (the position at "now")."""
    t = np.arange(1, F + 1)[:, None] * dt
    return np.asarray(start, float) + t * np.asarray(velocity, float)
