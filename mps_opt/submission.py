"""Packing a WOSAC submission: validated ``ScenarioRollouts`` -> sharded
``SimAgentsChallengeSubmission`` files ``{prefix}.binproto-{i:05d}-of-{n:05d}`` -> tar.gz.

The metadata fields are the ones the challenge server requires; :class:`SubmissionMetadata`
checks them at construction (non-empty names, the closed-loop acknowledgement).
"""

from __future__ import annotations

import dataclasses
import os
import tarfile
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Mapping, Sequence

from mps_opt.data.types import Scenario
from mps_opt.errors import ConfigError, InputError, RolloutsError
from mps_opt.rollouts import Rollouts, rollouts_from_proto, rollouts_to_proto, validate_rollouts

SHARD_PATTERN = "{prefix}.binproto-{index:05d}-of-{count:05d}"


def _pb():
    from waymo_open_dataset.protos import sim_agents_submission_pb2

    return sim_agents_submission_pb2


@dataclass(frozen=True)
class SubmissionMetadata:
    """What the challenge wants to know about a method (all fields of the proto but the
    rollouts). ``num_model_parameters`` is a string as in the proto (e.g. ``"1.2M"``)."""

    account_name: str
    unique_method_name: str
    authors: tuple[str, ...]
    affiliation: str
    description: str
    method_link: str
    uses_lidar_data: bool = False
    uses_camera_data: bool = False
    uses_public_model_pretraining: bool = False
    public_model_names: tuple[str, ...] = ()
    num_model_parameters: str = "0"
    acknowledge_complies_with_closed_loop_requirement: bool = False

    _REQUIRED_TEXT = ("account_name", "unique_method_name", "affiliation", "description",
                      "method_link", "num_model_parameters")

    def __post_init__(self):
        for name in ("authors", "public_model_names"):
            value = getattr(self, name)
            if isinstance(value, str):
                value = (value,)
            object.__setattr__(self, name, tuple(str(v) for v in value))
        for name in self._REQUIRED_TEXT:
            value = getattr(self, name)
            if not isinstance(value, str) or not value.strip():
                raise ConfigError(f"submission metadata: '{name}' must be a non-empty string")
        if not self.authors or not all(a.strip() for a in self.authors):
            raise ConfigError("submission metadata: 'authors' must list at least one name")
        for name in ("uses_lidar_data", "uses_camera_data", "uses_public_model_pretraining",
                     "acknowledge_complies_with_closed_loop_requirement"):
            if not isinstance(getattr(self, name), bool):
                raise ConfigError(f"submission metadata: '{name}' must be true or false")
        if not self.acknowledge_complies_with_closed_loop_requirement:
            raise ConfigError("submission metadata: the challenge requires "
                              "'acknowledge_complies_with_closed_loop_requirement: true'")
        if self.uses_public_model_pretraining and not self.public_model_names:
            raise ConfigError("submission metadata: 'public_model_names' must name the "
                              "pretrained models when 'uses_public_model_pretraining' is true")

    @classmethod
    def from_dict(cls, data: Mapping, source: str = "submission metadata") -> "SubmissionMetadata":
        """Build from a mapping (e.g. parsed YAML); unknown or missing keys are errors."""
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - names)
        if unknown:
            raise ConfigError(f"{source}: unknown key(s) {unknown}; known: {sorted(names)}")
        try:
            return cls(**data)
        except TypeError as e:
            raise ConfigError(f"{source}: {e}") from None

    @classmethod
    def from_yaml(cls, path: str | os.PathLike) -> "SubmissionMetadata":
        import yaml

        path = Path(path)
        try:
            data = yaml.safe_load(path.read_text())
        except FileNotFoundError:
            raise InputError(path, "no such file") from None
        except yaml.YAMLError as e:
            raise InputError(path, f"not valid YAML: {e}") from None
        if not isinstance(data, dict):
            raise ConfigError(f"{path}: expected a mapping of metadata fields")
        return cls.from_dict(data, source=str(path))


def _as_proto(rollouts):
    return rollouts if hasattr(rollouts, "SerializeToString") else rollouts_to_proto(rollouts)


def validate_scenario_rollouts(rollouts, scenario: Scenario) -> None:
    """The official rules (32 rollouts, 80 steps, exactly the sim agents, finite values) on
    a :class:`Rollouts` or ``ScenarioRollouts`` proto; :class:`RolloutsError` says what is
    wrong, naming the scenario."""
    try:
        r = rollouts_from_proto(rollouts) if hasattr(rollouts, "SerializeToString") else rollouts
        validate_rollouts(r, scenario)
    except RolloutsError as e:
        raise RolloutsError(f"scenario {scenario.scenario_id}: {e}") from None


def build_submission(rollouts: Iterable[Rollouts], metadata: SubmissionMetadata):
    """One ``SimAgentsChallengeSubmission`` holding the given rollouts (not validated)."""
    pb = _pb()
    fields = dataclasses.asdict(metadata)
    out = pb.SimAgentsChallengeSubmission(
        submission_type=pb.SimAgentsChallengeSubmission.SIM_AGENTS_SUBMISSION,
        authors=list(fields.pop("authors")), public_model_names=list(fields.pop("public_model_names")),
        **fields,
    )
    out.scenario_rollouts.extend(_as_proto(r) for r in rollouts)
    return out


def write_submission(rollouts: Sequence, metadata: SubmissionMetadata,
                     out_dir: str | os.PathLike, *, scenarios: Mapping[str, Scenario] | None = None,
                     num_shards: int = 1, prefix: str = "submission") -> list[Path]:
    """Validate (when ``scenarios`` maps scenario id -> Scenario) and write the shards.

    Every rollout set must have a scenario in ``scenarios`` when given, and a scenario id
    may appear only once. Scenarios are dealt round-robin into ``num_shards`` files
    ``{prefix}.binproto-{i:05d}-of-{num_shards:05d}``, i = 0..num_shards-1, each written
    atomically. Returns the shard paths.
    """
    rollouts = list(rollouts)
    if not 1 <= num_shards <= max(len(rollouts), 1):
        raise ConfigError(f"num_shards must be in 1..{max(len(rollouts), 1)}, got {num_shards}")
    ids = [r.scenario_id for r in rollouts]
    dup = sorted({i for i in ids if ids.count(i) > 1})
    if dup:
        raise RolloutsError(f"scenario(s) {dup[:5]} appear more than once in the submission")
    if scenarios is not None:
        for r in rollouts:
            if r.scenario_id not in scenarios:
                raise RolloutsError(f"rollouts of scenario {r.scenario_id!r}, which is not "
                                    "among the given scenarios")
            validate_scenario_rollouts(r, scenarios[r.scenario_id])
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    for i in range(num_shards):
        shard = build_submission(rollouts[i::num_shards], metadata)
        path = out_dir / SHARD_PATTERN.format(prefix=prefix, index=i, count=num_shards)
        tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
        tmp.write_bytes(shard.SerializeToString())
        os.replace(tmp, path)
        paths.append(path)
    return paths


def pack_tar(shard_paths: Sequence[str | os.PathLike], tar_path: str | os.PathLike) -> Path:
    """The tar.gz the challenge server takes: the shard files at the archive's top level."""
    tar_path = Path(tar_path)
    tmp = tar_path.with_name(f".{tar_path.name}.tmp{os.getpid()}")
    with tarfile.open(tmp, "w:gz") as tar:
        for p in shard_paths:
            tar.add(Path(p), arcname=Path(p).name)
    os.replace(tmp, tar_path)
    return tar_path


def read_submission(path: str | os.PathLike):
    """Parse one shard file into a ``SimAgentsChallengeSubmission`` (InputError if not one)."""
    from google.protobuf.message import DecodeError

    path = Path(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise InputError(path, "no such file") from None
    proto = _pb().SimAgentsChallengeSubmission()
    try:
        proto.ParseFromString(data)
    except DecodeError:
        raise InputError(path, "not a SimAgentsChallengeSubmission binproto") from None
    if proto.submission_type != proto.SIM_AGENTS_SUBMISSION:
        raise InputError(path, "not a SimAgentsChallengeSubmission (submission_type unset)")
    return proto
