"""Submission packing: metadata checks, validation (agreeing with the official
validate_scenario_rollouts), sharded SimAgentsChallengeSubmission files and the tar.gz."""

from __future__ import annotations

import dataclasses
import tarfile

import numpy as np
import pytest

from io_paths import LOCAL_SUBMISSION, LOCAL_TFRECORD
from mps_opt.data import load_scenario
from mps_opt.data.womd import iter_scenario_protos
from mps_opt.errors import ConfigError, RolloutsError
from mps_opt.rollouts import Rollouts, rollouts_from_proto, rollouts_to_proto
from mps_opt.submission import (
    SubmissionMetadata, pack_tar, read_submission, validate_scenario_rollouts, write_submission,
)

pb = pytest.importorskip("waymo_open_dataset.protos.sim_agents_submission_pb2")
submission_specs = pytest.importorskip("waymo_open_dataset.utils.sim_agents.submission_specs")

META = dict(account_name="me@example.com", unique_method_name="mps-opt-test",
            authors=("A. Author", "B. Author"), affiliation="Lab", description="test",
            method_link="https://example.com", num_model_parameters="0",
            acknowledge_complies_with_closed_loop_requirement=True)


@pytest.fixture(scope="module")
def official_rollouts():
    sub = pb.SimAgentsChallengeSubmission.FromString(LOCAL_SUBMISSION.read_bytes())
    return rollouts_from_proto(sub.scenario_rollouts[0])


@pytest.fixture(scope="module")
def scenario():
    return load_scenario(LOCAL_TFRECORD)


def test_metadata_checks():
    m = SubmissionMetadata(**META)
    assert m.authors == ("A. Author", "B. Author")
    with pytest.raises(dataclasses.FrozenInstanceError):
        m.account_name = "x"
    with pytest.raises(ConfigError, match="acknowledge"):
        SubmissionMetadata(**{**META, "acknowledge_complies_with_closed_loop_requirement": False})
    with pytest.raises(ConfigError, match="account_name"):
        SubmissionMetadata(**{**META, "account_name": " "})
    with pytest.raises(ConfigError, match="authors"):
        SubmissionMetadata(**{**META, "authors": ()})
    with pytest.raises(ConfigError, match="public_model_names"):
        SubmissionMetadata(**{**META, "uses_public_model_pretraining": True})
    with pytest.raises(ConfigError, match="unknown key"):
        SubmissionMetadata.from_dict({**META, "colour": "red"})
    with pytest.raises(ConfigError, match="must be true or false"):
        SubmissionMetadata(**{**META, "uses_lidar_data": "no"})


def test_metadata_from_yaml(tmp_path):
    import yaml

    p = tmp_path / "m.yaml"
    p.write_text(yaml.safe_dump({**META, "authors": list(META["authors"])}))
    assert SubmissionMetadata.from_yaml(p) == SubmissionMetadata(**META)


def _variant(r: Rollouts, **changes) -> Rollouts:
    return dataclasses.replace(r, **changes)


def _bad_variants(r: Rollouts):
    """(name, rollouts) that the official spec rejects."""
    return [
        ("31 rollouts", _variant(r, x=r.x[:31], y=r.y[:31], z=r.z[:31], heading=r.heading[:31])),
        ("79 steps", _variant(r, x=r.x[..., :79], y=r.y[..., :79], z=r.z[..., :79],
                              heading=r.heading[..., :79])),
        ("missing agent", _variant(r, object_id=r.object_id[1:], x=r.x[:, 1:], y=r.y[:, 1:],
                                   z=r.z[:, 1:], heading=r.heading[:, 1:])),
        ("extra agent", _variant(r, object_id=np.r_[r.object_id, 999999],
                                 **{f: np.concatenate([getattr(r, f), getattr(r, f)[:, :1]], 1)
                                    for f in ("x", "y", "z", "heading")})),
        ("wrong id", _variant(r, object_id=np.r_[r.object_id[:-1], 999999])),
    ]


def test_validation_agrees_with_official(official_rollouts, scenario):
    proto = next(iter_scenario_protos(LOCAL_TFRECORD))
    # Good: both accept.
    submission_specs.validate_scenario_rollouts(rollouts_to_proto(official_rollouts), proto)
    validate_scenario_rollouts(official_rollouts, scenario)
    for name, bad in _bad_variants(official_rollouts):
        with pytest.raises(ValueError):
            submission_specs.validate_scenario_rollouts(rollouts_to_proto(bad), proto)
        with pytest.raises(RolloutsError, match="637f20cafde22ff8"):
            validate_scenario_rollouts(bad, scenario)
        with pytest.raises(RolloutsError):  # the proto form too
            validate_scenario_rollouts(rollouts_to_proto(bad), scenario)


def test_non_finite_is_rejected_by_us(official_rollouts, scenario):
    # Stricter than the official check (which does not look at values): NaN would make the
    # server's metrics undefined.
    x = official_rollouts.x.copy()
    x[3, 2, 7] = np.nan
    with pytest.raises(RolloutsError, match="non-finite x at rollout 3"):
        validate_scenario_rollouts(_variant(official_rollouts, x=x), scenario)


def test_write_shards_and_tar(tmp_path, official_rollouts, scenario):
    meta = SubmissionMetadata(**META)
    other = _variant(official_rollouts, scenario_id="other")  # unvalidated second scenario
    paths = write_submission([official_rollouts, other], meta, tmp_path / "sub", num_shards=2)
    assert [p.name for p in paths] == ["submission.binproto-00000-of-00002",
                                      "submission.binproto-00001-of-00002"]
    shard = read_submission(paths[0])
    assert shard.submission_type == pb.SimAgentsChallengeSubmission.SIM_AGENTS_SUBMISSION
    assert shard.account_name == META["account_name"] and list(shard.authors) == list(META["authors"])
    assert shard.acknowledge_complies_with_closed_loop_requirement
    assert shard.num_model_parameters == "0" and shard.method_link == META["method_link"]
    assert [r.scenario_id for r in shard.scenario_rollouts] == ["637f20cafde22ff8"]
    assert [r.scenario_id for r in read_submission(paths[1]).scenario_rollouts] == ["other"]
    back = rollouts_from_proto(shard.scenario_rollouts[0])
    np.testing.assert_array_equal(back.x, official_rollouts.x)
    tar = pack_tar(paths, tmp_path / "submission.tar.gz")
    with tarfile.open(tar, "r:gz") as t:
        assert sorted(t.getnames()) == [p.name for p in paths]
        data = t.extractfile(paths[1].name).read()
    assert data == paths[1].read_bytes()


def test_write_validates_against_scenarios(tmp_path, official_rollouts, scenario):
    meta = SubmissionMetadata(**META)
    scenarios = {scenario.scenario_id: scenario}
    paths = write_submission([official_rollouts], meta, tmp_path, scenarios=scenarios)
    assert len(paths) == 1
    bad = _bad_variants(official_rollouts)[2][1]
    with pytest.raises(RolloutsError, match="missing sim agents"):
        write_submission([bad], meta, tmp_path / "b", scenarios=scenarios)
    with pytest.raises(RolloutsError, match="not among the given scenarios"):
        write_submission([_variant(official_rollouts, scenario_id="zz")], meta, tmp_path / "c",
                         scenarios=scenarios)
    with pytest.raises(RolloutsError, match="more than once"):
        write_submission([official_rollouts, official_rollouts], meta, tmp_path / "d")
    with pytest.raises(ConfigError, match="num_shards"):
        write_submission([official_rollouts], meta, tmp_path / "e", num_shards=2)
    assert not (tmp_path / "b").exists() or not list((tmp_path / "b").iterdir())
