"""JSON -> Scenario-proto TFRecord: the official protos parse it back and it reads back
into the same container; the official metrics score it (slow, marked official)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from io_paths import LOCAL_JSON, UNIQUE_JSON
from mps_opt.data import load_scenario
from mps_opt.data.agents import sim_agent_indices
from mps_opt.data.convert import json_to_tfrecord
from mps_opt.data.tfrecord import iter_records
from mps_opt.data.womd import iter_tfrecord_scenarios
from mps_opt.errors import InputError
from mps_opt.rollouts import Rollouts

scenario_pb2 = pytest.importorskip("waymo_open_dataset.protos.scenario_pb2")


def test_convert_all_json_and_parse_with_official_protos(tmp_path):
    out = tmp_path / "converted.tfrecord"
    assert json_to_tfrecord(UNIQUE_JSON, out) == len(UNIQUE_JSON)
    payloads = list(iter_records(out))
    assert len(payloads) == len(UNIQUE_JSON)
    for path, payload in zip(UNIQUE_JSON, payloads):
        proto = scenario_pb2.Scenario()
        proto.ParseFromString(payload)  # the official message class reads it
        s = load_scenario(path)
        assert proto.scenario_id == s.scenario_id
        assert len(proto.tracks) == s.tracks.num_tracks
        assert len(proto.timestamps_seconds) == 91 and proto.current_time_index == 10
        assert proto.sdc_track_index == s.sdc_index
        assert [t.id for t in proto.tracks] == s.tracks.object_id.tolist()
        assert sum(len(t.states) for t in proto.tracks) == 91 * s.tracks.num_tracks
        kinds = [mf.WhichOneof("feature_data") for mf in proto.map_features]
        assert kinds.count("road_edge") == len(s.road_map.road_edges)
        assert kinds.count("lane") == len(s.road_map.lanes)
        assert len(proto.dynamic_map_states) == 91
    back = list(iter_tfrecord_scenarios(out))
    for path, b in zip(UNIQUE_JSON, back):
        s = load_scenario(path)
        np.testing.assert_array_equal(b.tracks.valid, s.tracks.valid)
        np.testing.assert_allclose(b.tracks.x, s.tracks.x)
        np.testing.assert_allclose(b.tracks.heading, s.tracks.heading, atol=1e-6)


def test_bad_input_leaves_no_output(tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text("{}")
    out = tmp_path / "o.tfrecord"
    with pytest.raises(InputError, match="bad.json"):
        json_to_tfrecord([LOCAL_JSON[0], bad], out)
    assert not out.exists()
    with pytest.raises(InputError, match="repeat"):
        json_to_tfrecord([LOCAL_JSON[0], LOCAL_JSON[0]], out)


def test_convert_cli(tmp_path):
    import argparse

    from mps_opt.cli import convert

    # Through the module's own parser (the dispatcher lists it once "convert" is in COMMANDS).
    parser = argparse.ArgumentParser()
    convert.register(parser.add_subparsers(dest="command"))
    out = tmp_path / "c.tfrecord"
    args = parser.parse_args(["convert", *map(str, LOCAL_JSON), "--out", str(out)])
    assert args.func(args) == 0
    assert len(list(iter_records(out))) == 2


def log_replay(scenario, num_rollouts: int = 32) -> Rollouts:
    """The logged future repeated; invalid log steps hold the last valid state."""
    idx = sim_agent_indices(scenario)
    tr, t0 = scenario.tracks, scenario.current_time_index
    cols = []
    for name in ("x", "y", "z", "heading"):
        a = getattr(tr, name)[idx].copy()
        for t in range(1, a.shape[1]):  # forward fill along time (agents vectorized)
            a[:, t] = np.where(tr.valid[idx, t], a[:, t], a[:, t - 1])
        cols.append(np.broadcast_to(a[None, :, t0 + 1:], (num_rollouts,) + a[:, t0 + 1:].shape))
    return Rollouts(scenario.scenario_id, tr.object_id[idx], *cols)


@pytest.mark.official
def test_official_metrics_score_a_converted_json(tmp_path):
    from mps_opt.official import evaluate_official

    out = tmp_path / "c.tfrecord"
    json_to_tfrecord([LOCAL_JSON[0]], out)
    proto = scenario_pb2.Scenario.FromString(next(iter_records(out)))
    scenario = next(iter_tfrecord_scenarios(out))
    values = evaluate_official(proto, log_replay(scenario), "2025")
    assert values["_package"] == "1.6.7"
    assert all(math.isfinite(v) for k, v in values.items() if not k.startswith("_"))
    assert 0.0 < values["metametric"] <= 1.0
    # Replaying the log: no displacement where the log is valid.
    assert values["average_displacement_error"] < 1e-3
    assert values["min_average_displacement_error"] < 1e-3
