"""Helpers of the metric tests: reference rollouts (s1 copied into tests/data/reference,
s2 from ../shared/reference when present) and their scenarios."""

from __future__ import annotations

import functools
import json
import os
from pathlib import Path

import pytest

TESTS = Path(__file__).resolve().parents[1]
DATA = TESTS / "data"
LOCAL_REF = DATA / "reference"


def shared_dir() -> Path | None:
    env = os.environ.get("MPS_OPT_SHARED")
    for cand in ([Path(env)] if env else []) + [TESTS.parent.parent / "shared",
                                                TESTS.parent / ".." / "shared"]:
        if (cand / "reference").is_dir() and (cand / "data" / "womd").is_dir():
            return cand.resolve()
    return None


SHARED = shared_dir()


def reference_cases() -> list[tuple[str, Path]]:
    """(name, json path): s1_* from the local copy, the rest from ../shared."""
    cases = {p.stem: p for p in sorted(LOCAL_REF.glob("*.json"))}
    if SHARED is not None:
        for p in sorted((SHARED / "reference").glob("*.json")):
            cases.setdefault(p.stem, p)
    return sorted(cases.items())


@functools.lru_cache(maxsize=None)
def scenario_by_id(scenario_id: str):
    from mps_opt.data import load_scenario

    local = DATA / f"{scenario_id}.tfrecord"
    if local.is_file():
        return load_scenario(local)
    if SHARED is not None:
        path = SHARED / "data" / "womd" / "tfrecord" / f"{scenario_id}.tfrecord"
        if path.is_file():
            return load_scenario(path)
    pytest.skip(f"scenario {scenario_id} is not available (needs ../shared)")


@functools.lru_cache(maxsize=None)
def reference(path: Path) -> tuple[dict, object]:
    from mps_opt.rollouts import read_rollouts

    ref = json.loads(path.read_text())
    return ref, read_rollouts(path.with_name(path.stem + ".rollouts.binproto"))


def tiny_scenario(x, y, *, heading=None, valid=None, length=4.0, width=2.0, height=1.5,
                  object_type=None, tracks_to_predict=(), edges=None, lanes=(), lights=None):
    """A hand-made 91-step scenario. x, y: [N, 91] (m); track 0 is the SDC. ``edges``:
    road-edge point lists (default: one long straight edge far below, along +x)."""
    import numpy as np

    from mps_opt.data.types import (Polyline, RoadMap, Scenario, Tracks, TrafficLights)

    x = np.asarray(x, float)
    N, T = x.shape
    ones = np.ones((N, T))
    heading = np.zeros((N, T)) if heading is None else np.asarray(heading, float)
    valid = np.ones((N, T), bool) if valid is None else np.asarray(valid, bool)
    tracks = Tracks(x=x, y=np.asarray(y, float), z=ones * height / 2, length=ones * length,
                    width=ones * width, height=ones * height, heading=heading,
                    vx=np.zeros((N, T)), vy=np.zeros((N, T)), valid=valid,
                    object_id=np.arange(100, 100 + N),
                    object_type=np.ones(N, np.int8) if object_type is None else object_type)
    if edges is None:
        edges = [np.array([[-1000.0, -50.0, 0.0], [1000.0, -50.0, 0.0]])]
    road_map = RoadMap(road_edges=tuple(Polyline(i, np.asarray(e, float))
                                        for i, e in enumerate(edges)), lanes=tuple(lanes))
    return Scenario(scenario_id="tiny", timestamps=np.arange(T) * 0.1, current_time_index=10,
                    tracks=tracks, road_map=road_map,
                    traffic_lights=lights if lights is not None else TrafficLights.empty(T),
                    sdc_index=0, tracks_to_predict=np.asarray(tracks_to_predict, np.int64))


def rollouts_from_log(scenario, num_rollouts=2, dx=0.0, dy=0.0):
    """Rollouts repeating the logged future of the sim agents, shifted by (dx, dy)."""
    import numpy as np

    from mps_opt.data.agents import sim_agent_indices
    from mps_opt.rollouts import Rollouts

    tr, idx = scenario.tracks, sim_agent_indices(scenario)
    fut = slice(scenario.current_time_index + 1, None)
    rep = lambda a: np.repeat(a[idx, fut][None], num_rollouts, axis=0)  # noqa: E731
    return Rollouts(scenario.scenario_id, tr.object_id[idx], rep(tr.x) + dx, rep(tr.y) + dy,
                    rep(tr.z), rep(tr.heading))
