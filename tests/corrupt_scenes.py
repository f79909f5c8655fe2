"""Small scenes built in the tests: the bundled real scenario with corrupt geometry (used
by the CLI, spatial-index and status tests)."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np

from mps_opt.data import load_scenario
from mps_opt.data.types import Polyline

TESTS_DATA = Path(__file__).resolve().parent / "data"
REAL = TESTS_DATA / "637f20cafde22ff8.tfrecord"
FAR = 4.0e6  # m: 4000 km


def real():
    return load_scenario(REAL)


def with_far_road_edge(scenario, far: float = FAR):
    """The scenario with one vertex of its first road edge moved ``far`` m east and one
    lone road-edge point ``far`` m south-east: a map spanning thousands of km."""
    rm = scenario.road_map
    e0 = rm.road_edges[0]
    p = np.array(e0.points)
    p[len(p) // 2, 0] += far
    lone = Polyline(999999, np.array([[far, -far, 0.0]]), 2)
    edges = (Polyline(e0.id, p, e0.subtype),) + rm.road_edges[1:] + (lone,)
    return scenario.replace(road_map=replace(rm, road_edges=edges))


def write_records(path: Path, payloads) -> Path:
    """Write raw payloads (bytes) as a TFRecord file (no validation of their content)."""
    from mps_opt.data.tfrecord import write_records as write

    write(Path(path), list(payloads))
    return Path(path)


def proto_of(scenario):
    from mps_opt.data.womd import scenario_to_proto

    return scenario_to_proto(scenario)


SMALL = ["--rollouts", "1", "--candidates", "3", "--horizon", "10", "--set", "sim.steps=10",
         "--proposal", "constant_velocity"]  # a closed loop of a second or two per scene


def shard(path: Path, n: int) -> Path:
    """A TFRecord of ``n`` copies of the bundled scenario, with ids s000, s001, ..."""
    proto = proto_of(real())
    payloads = []
    for i in range(n):
        proto.scenario_id = f"s{i:03d}"
        payloads.append(proto.SerializeToString())
    return write_records(path, payloads)
