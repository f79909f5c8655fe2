"""Simulated rollouts: arrays <-> ``ScenarioRollouts`` protos, files, and validation
against the challenge specification (32 rollouts, 80 steps, the sim-agent set, finite)."""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mps_opt.data.agents import sim_agent_ids
from mps_opt.data.types import Scenario
from mps_opt.errors import InputError, RolloutsError

NUM_ROLLOUTS = 32
NUM_SIM_STEPS = 80


@dataclass(frozen=True)
class Rollouts:
    """K joint rollouts of N agents over T simulated steps (T = 80 for the challenge).

    object_id: [N] ids of the simulated agents. x, y, z, heading: [K, N, T] (m, rad).
    """

    scenario_id: str
    object_id: np.ndarray
    x: np.ndarray
    y: np.ndarray
    z: np.ndarray
    heading: np.ndarray

    def __post_init__(self):
        for name, dtype in (("object_id", np.int64), ("x", np.float64), ("y", np.float64),
                            ("z", np.float64), ("heading", np.float64)):
            arr = np.array(getattr(self, name), dtype=dtype, copy=True)
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)
        shape = self.x.shape
        if len(shape) != 3:
            raise RolloutsError(f"rollout arrays must be [rollouts, agents, steps], got {shape}")
        for name in ("y", "z", "heading"):
            if getattr(self, name).shape != shape:
                raise RolloutsError(f"rollouts.{name} has shape {getattr(self, name).shape}, "
                                    f"expected {shape}")
        if self.object_id.shape != (shape[1],):
            raise RolloutsError(f"{len(self.object_id)} object ids for {shape[1]} agents")

    @property
    def num_rollouts(self) -> int:
        return self.x.shape[0]

    @property
    def num_agents(self) -> int:
        return self.x.shape[1]

    @property
    def num_steps(self) -> int:
        return self.x.shape[2]


def _submission_pb2():
    from waymo_open_dataset.protos import sim_agents_submission_pb2

    return sim_agents_submission_pb2


def rollouts_to_proto(rollouts: Rollouts):
    pb = _submission_pb2()
    out = pb.ScenarioRollouts(scenario_id=rollouts.scenario_id)
    for k in range(rollouts.num_rollouts):
        scene = out.joint_scenes.add()
        for i, oid in enumerate(rollouts.object_id):
            traj = scene.simulated_trajectories.add()
            traj.object_id = int(oid)
            traj.center_x.extend(rollouts.x[k, i].tolist())
            traj.center_y.extend(rollouts.y[k, i].tolist())
            traj.center_z.extend(rollouts.z[k, i].tolist())
            traj.heading.extend(rollouts.heading[k, i].tolist())
    return out


def rollouts_from_proto(proto, source: str = "") -> Rollouts:
    """Arrays of a ``ScenarioRollouts``; every joint scene must list the same agents and
    steps (the agents are put in the order of the first scene)."""
    if not proto.joint_scenes:
        raise RolloutsError(f"{source or 'rollouts'}: ScenarioRollouts has no joint scenes")
    ids = [t.object_id for t in proto.joint_scenes[0].simulated_trajectories]
    order = {oid: i for i, oid in enumerate(ids)}
    if len(order) != len(ids):
        raise RolloutsError(f"{source or 'rollouts'}: duplicate object ids in a joint scene")
    steps = len(proto.joint_scenes[0].simulated_trajectories[0].center_x) if ids else 0
    K, N = len(proto.joint_scenes), len(ids)
    arr = np.zeros((4, K, N, steps))
    for k, scene in enumerate(proto.joint_scenes):
        if sorted(t.object_id for t in scene.simulated_trajectories) != sorted(ids):
            raise RolloutsError(f"{source or 'rollouts'}: joint scene {k} simulates other "
                                "agents than joint scene 0")
        for t in scene.simulated_trajectories:
            i = order[t.object_id]
            cols = (t.center_x, t.center_y, t.center_z, t.heading)
            if any(len(c) != steps for c in cols):
                raise RolloutsError(
                    f"{source or 'rollouts'}: object {t.object_id} in joint scene {k} has "
                    f"{[len(c) for c in cols]} steps (x, y, z, heading), expected {steps}")
            for f, c in enumerate(cols):
                arr[f, k, i] = c
    return Rollouts(proto.scenario_id, np.array(ids, dtype=np.int64), *arr)


def read_binproto_bytes(path: Path, what: str = "a ScenarioRollouts binproto") -> bytes:
    """The bytes of a binproto file; InputError for a missing, directory or empty file."""
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise InputError(path, "no such file") from None
    except IsADirectoryError:
        raise InputError(path, f"is a directory, expected {what}") from None
    if not data:
        raise InputError(path, f"empty file, expected {what}")
    return data


def read_rollouts(path: str | os.PathLike) -> Rollouts:
    """Read a ``ScenarioRollouts`` binproto file."""
    from google.protobuf.message import DecodeError

    path = Path(path)
    data = read_binproto_bytes(path)
    proto = _submission_pb2().ScenarioRollouts()
    try:
        proto.ParseFromString(data)
    except DecodeError:
        raise InputError(path, "not a ScenarioRollouts binproto") from None
    if not proto.scenario_id or not proto.joint_scenes:
        raise InputError(path, "not a ScenarioRollouts binproto (no scenario_id or joint scenes)")
    try:
        return rollouts_from_proto(proto, source=str(path))
    except RolloutsError as e:
        raise InputError(path, str(e).removeprefix(f"{path}: ")) from None


def write_rollouts(path: str | os.PathLike, rollouts: Rollouts) -> Path:
    """Write atomically (temp file + rename), so a killed run leaves no partial file."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    tmp.write_bytes(rollouts_to_proto(rollouts).SerializeToString())
    os.replace(tmp, path)
    return path


def validate_rollouts(rollouts: Rollouts, scenario: Scenario, *,
                      num_rollouts: int = NUM_ROLLOUTS,
                      num_steps: int = NUM_SIM_STEPS) -> None:
    """Raise :class:`RolloutsError` saying what is wrong, as the official spec checks it."""
    if rollouts.scenario_id != scenario.scenario_id:
        raise RolloutsError(f"rollouts are of scenario {rollouts.scenario_id!r}, "
                            f"not {scenario.scenario_id!r}")
    if rollouts.num_rollouts != num_rollouts:
        raise RolloutsError(f"{rollouts.num_rollouts} rollouts, the challenge needs {num_rollouts}")
    if rollouts.num_steps != num_steps:
        raise RolloutsError(f"{rollouts.num_steps} steps per rollout, the challenge needs {num_steps}")
    expected = set(int(i) for i in sim_agent_ids(scenario))
    got = set(int(i) for i in rollouts.object_id)
    if got != expected:
        missing = sorted(expected - got)
        extra = sorted(got - expected)
        parts = []
        if missing:
            parts.append(f"missing sim agents {missing[:10]}{' ...' if len(missing) > 10 else ''}")
        if extra:
            parts.append(f"objects that are not sim agents {extra[:10]}{' ...' if len(extra) > 10 else ''}")
        raise RolloutsError("wrong agent set: " + "; ".join(parts))
    for name in ("x", "y", "z", "heading"):
        bad = ~np.isfinite(getattr(rollouts, name))
        if bad.any():
            k, i, t = np.argwhere(bad)[0]
            raise RolloutsError(f"non-finite {name} at rollout {k}, object "
                                f"{int(rollouts.object_id[i])}, step {t}")
