"""Sim-agent / evaluation-agent selection equals the official submission_specs functions
on every shared scenario (TFRecords, and each JSON converted to a proto)."""

from __future__ import annotations

import pytest

from io_paths import ALL_JSON, ALL_TFRECORDS, ids
from mps_opt.data import load_scenario
from mps_opt.data.agents import eval_agent_ids, eval_agent_indices, sim_agent_ids, sim_agent_indices
from mps_opt.data.womd import iter_scenario_protos, scenario_from_proto, scenario_to_proto

submission_specs = pytest.importorskip("waymo_open_dataset.utils.sim_agents.submission_specs")
SIM = submission_specs.ChallengeType.SIM_AGENTS


def _check(scenario, proto):
    official_sim = list(submission_specs.get_sim_agent_ids(proto, SIM))
    official_eval = list(submission_specs.get_evaluation_sim_agent_ids(proto, SIM))
    assert sim_agent_ids(scenario).tolist() == official_sim  # same ids, same (track) order
    assert eval_agent_ids(scenario).tolist() == official_eval  # sorted, unique
    assert scenario.tracks.object_id[sim_agent_indices(scenario)].tolist() == official_sim
    assert scenario.tracks.object_id[eval_agent_indices(scenario)].tolist() == official_eval
    return len(official_sim), len(official_eval)


EXPECTED_SIM = {"637f20cafde22ff8": 50, "ee519cf571686d19": 84}  # ../shared/data/README.md


@pytest.mark.parametrize("path", ALL_TFRECORDS, ids=ids(ALL_TFRECORDS))
def test_tfrecords_match_official(path):
    for proto in iter_scenario_protos(path):
        n_sim, _ = _check(scenario_from_proto(proto), proto)
        assert n_sim == EXPECTED_SIM[proto.scenario_id]


@pytest.mark.parametrize("path", ALL_JSON, ids=ids(ALL_JSON))
def test_converted_json_matches_official(path):
    scenario = load_scenario(path)
    n_sim, n_eval = _check(scenario, scenario_to_proto(scenario))
    assert n_sim == int(scenario.tracks.valid[:, 10].sum()) and n_eval >= 1
