"""ScenarioNet / MetaDrive ``ScenarioDescription`` pickles: the field mapping, the 91-step
window, the evaluated-agent rule, databases, the restricted unpickler (hostile and
truncated files -> exit 2), the real copy in tests/data and the TFRecord round trip."""

from __future__ import annotations

import json
import os
import pickle
import warnings

import numpy as np
import pytest

from io_paths import TESTS_DATA
from mps_opt.cli import main
from mps_opt.data import eval_agent_ids, load_scenario, scenario_files, sim_agent_ids
from mps_opt.data.agents import wosac_mismatch
from mps_opt.data.scenarionet import (
    WINDOW_ENV, RestrictedUnpickler, load_pickle, load_scenarionet, scenario_from_description,
)
from mps_opt.data.types import ObjectType, SignalState
from mps_opt.errors import InputError

REAL_PKL = TESTS_DATA / "scenarionet" / "sd_waymo_v1.2_eb4b91b10ca94ff2.pkl"


def run(capsys, *argv):
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def assert_one_line_error(code, err, *fragments):
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert "Traceback" not in err
    for f in fragments:
        assert f in lines[0], lines[0]


def _track(kind, T, x0, vx, valid=None, size=(4.5, 2.0, 1.6), column=False):
    t = np.arange(T)
    pos = np.stack([x0 + vx * 0.1 * t, np.full(T, 2.0), np.full(T, 0.5)], axis=1)
    valid = np.ones(T, bool) if valid is None else valid
    sz = [np.full((T, 1) if column else T, s, np.float32) for s in size]
    return {
        "type": kind,
        "state": {
            "position": pos.astype(np.float32), "heading": np.full(T, 0.25, np.float32),
            "velocity": np.tile([vx, 0.0], (T, 1)).astype(np.float32),
            "length": sz[0], "width": sz[1], "height": sz[2], "valid": valid,
        },
        "metadata": {"type": kind, "track_length": T},
    }


def make_description(T=91, current=10, ttp=True, dt=0.1):
    """A tiny synthetic scene: 3 tracks (SDC vehicle '7', pedestrian '12', cyclist '30'),
    two lanes (100 -> 101), a road line, a road edge, a crosswalk, a stop sign and a
    traffic light on lane 101."""
    ped_valid = np.ones(T, bool)
    ped_valid[:3] = False
    states = ["LANE_STATE_STOP"] * T
    states[T - 1] = "LANE_STATE_GO"
    states[0] = None
    meta = {
        "scenario_id": "synthetic01", "sdc_id": "7", "dataset": "waymo",
        "ts": (np.arange(T) * dt).astype(np.float32), "current_time_index": current,
        "objects_of_interest": ["30"],
        "tracks_to_predict": ({"12": {"track_index": 1, "track_id": "12", "difficulty": 2,
                                      "object_type": "PEDESTRIAN"}} if ttp else {}),
    }
    return {
        "id": "synthetic01", "version": "v1.2", "length": T, "metadata": meta,
        "tracks": {
            "7": _track("VEHICLE", T, 0.0, 5.0),
            "12": _track("PEDESTRIAN", T, 10.0, 1.0, valid=ped_valid, size=(0.8, 0.8, 1.8),
                         column=True),
            "30": _track("CYCLIST", T, -20.0, 4.0, size=(1.9, 0.7, 1.7)),
        },
        "map_features": {
            "100": {"type": "LANE_SURFACE_STREET", "polyline": np.array([[0, 0, 0], [50, 0, 0]], np.float32),
                    "speed_limit_mph": 25.0, "interpolating": False, "entry_lanes": [],
                    "exit_lanes": [101], "left_neighbor": [{"feature_id": "102"}],
                    "right_neighbor": []},
            "101": {"type": "LANE_FREEWAY", "polyline": np.array([[50, 0], [90, 0]], np.float32),
                    "speed_limit_kmh": 100.0, "entry_lanes": [100], "exit_lanes": []},
            "102": {"type": "LANE_BIKE_LANE", "polyline": np.array([[0, 3, 0], [50, 3, 0]], np.float32),
                    "entry_lanes": [], "exit_lanes": [999]},  # 999: no such feature
            "5": {"type": "ROAD_LINE_SOLID_DOUBLE_YELLOW", "polyline": np.array([[0, 1.5, 0], [50, 1.5, 0]], np.float32)},
            "6": {"type": "ROAD_EDGE_BOUNDARY", "polyline": np.array([[0, -2, 0], [90, -2, 0]], np.float32)},
            "8": {"type": "CROSSWALK", "polygon": np.array([[40, -2, 0], [44, -2, 0], [44, 5, 0], [40, 5, 0]], np.float32)},
            "9": {"type": "STOP_SIGN", "position": np.array([48.0, -1.0, 0.0], np.float32), "lane": [100]},
            "11": {"type": "SPEED_BUMP", "polygon": np.array([[20, -2, 0], [21, -2, 0], [21, 2, 0]], np.float32)},
            "13": {"type": "DRIVEWAY", "polygon": np.array([[60, -5, 0], [62, -5, 0], [62, -2, 0]], np.float32)},
        },
        "dynamic_map_states": {
            "101": {"type": "TRAFFIC_LIGHT", "lane": 101, "stop_point": np.array([50.0, 0.0, 0.0], np.float32),
                    "state": {"object_state": states}, "metadata": {}},
        },
    }


def write_pickle(path, obj, protocol=4):
    path.write_bytes(pickle.dumps(obj, protocol=protocol))
    return path


def test_every_field_maps(tmp_path):
    desc = make_description()
    s = load_scenarionet(write_pickle(tmp_path / "scene.pkl", desc), window_start=None)
    tr = s.tracks
    assert s.scenario_id == "synthetic01" and s.source.endswith("scene.pkl")
    assert s.num_steps == 91 and s.current_time_index == 10
    np.testing.assert_allclose(s.timestamps, np.arange(91) * 0.1, atol=1e-6)
    assert tr.object_id.tolist() == [7, 12, 30]
    assert tr.object_type.tolist() == [ObjectType.VEHICLE, ObjectType.PEDESTRIAN, ObjectType.CYCLIST]
    assert s.sdc_index == 0 and s.sdc_id == 7
    np.testing.assert_allclose(tr.x[0, :3], [0.0, 0.5, 1.0], atol=1e-5)
    np.testing.assert_allclose(tr.y[2], 2.0)
    np.testing.assert_allclose(tr.z[0], 0.5)
    np.testing.assert_allclose(tr.vx[2], 4.0)
    np.testing.assert_allclose(tr.heading[0], 0.25, atol=1e-6)
    np.testing.assert_allclose(tr.length[1, 3:], 0.8, atol=1e-6)  # [T, 1] column read as [T]
    np.testing.assert_allclose(tr.height[2], 1.7, atol=1e-6)
    assert not tr.valid[1, :3].any() and tr.valid[1, 3:].all()
    assert tr.x[1, :3].tolist() == [0.0, 0.0, 0.0]  # invalid entries hold zeros
    # The file names tracks_to_predict: the pedestrian, difficulty 2.
    assert s.tracks_to_predict.tolist() == [1] and s.tracks_to_predict_difficulty.tolist() == [2]
    assert s.objects_of_interest.tolist() == [30]
    assert sim_agent_ids(s).tolist() == [7, 12, 30]
    assert eval_agent_ids(s).tolist() == [7, 12]

    m = s.road_map
    lanes = m.lane_by_id()
    assert sorted(lanes) == [100, 101, 102]
    assert lanes[100].exit_lanes == (101,) and lanes[101].entry_lanes == (100,)
    assert lanes[100].left_neighbors == (102,) and lanes[102].exit_lanes == ()
    assert (lanes[100].lane_type, lanes[101].lane_type, lanes[102].lane_type) == (2, 1, 3)
    assert lanes[100].speed_limit_mph == 25.0
    assert lanes[101].speed_limit_mph == pytest.approx(100.0 / 1.609344)
    np.testing.assert_allclose(lanes[101].points, [[50, 0, 0], [90, 0, 0]])  # 2-D -> z = 0
    assert [(p.id, p.subtype) for p in m.road_lines] == [(5, 7)]
    assert [(p.id, p.subtype) for p in m.road_edges] == [(6, 1)]
    assert [p.id for p in m.crosswalks] == [8] and m.crosswalks[0].points.shape == (4, 3)
    assert [p.id for p in m.speed_bumps] == [11] and [p.id for p in m.driveways] == [13]
    assert len(m.stop_signs) == 1 and m.stop_signs[0].lanes == (100,)
    np.testing.assert_allclose(m.stop_signs[0].position, [48, -1, 0])

    tl = s.traffic_lights
    assert tl.state.shape == (91, 1)
    assert not tl.valid[0, 0] and tl.valid[1:, 0].all()  # None = unobserved
    assert tl.state[10, 0] == SignalState.STOP and tl.state[90, 0] == SignalState.GO
    assert tl.lane_id[10, 0] == 101
    np.testing.assert_allclose(tl.stop_point[10, 0], [50, 0, 0])
    assert wosac_mismatch(s) is None


def test_long_scene_is_cut_to_a_91_step_window(tmp_path, monkeypatch):
    desc = make_description(T=150, current=0)
    path = write_pickle(tmp_path / "long.pkl", desc)
    monkeypatch.delenv(WINDOW_ENV, raising=False)
    s = load_scenarionet(path)
    assert s.num_steps == 91 and s.current_time_index == 10
    np.testing.assert_allclose(s.tracks.x[0, 0], 0.0)
    s20 = load_scenarionet(path, window_start=20)
    np.testing.assert_allclose(s20.tracks.x[0, 0], 20 * 0.5, atol=1e-5)
    np.testing.assert_allclose(s20.timestamps[[0, 90]], [0.0, 9.0], atol=1e-5)
    monkeypatch.setenv(WINDOW_ENV, "59")
    np.testing.assert_allclose(load_scenarionet(path).tracks.x[0, 0], 59 * 0.5, atol=1e-5)
    monkeypatch.setenv(WINDOW_ENV, "full")
    full = load_scenarionet(path)
    assert full.num_steps == 150 and full.current_time_index == 10
    assert "150 steps" in wosac_mismatch(full)
    with pytest.raises(InputError, match="window start 60 leaves no 91-step window"):
        load_scenarionet(path, window_start=60)
    monkeypatch.setenv(WINDOW_ENV, "soon")
    with pytest.raises(InputError, match=WINDOW_ENV):
        load_scenarionet(path)


def test_chosen_eval_agents_without_tracks_to_predict(tmp_path):
    desc = make_description(ttp=False)
    T = 91
    # A parked car (does not move) and a far moving car: only the latter qualifies.
    desc["tracks"]["40"] = _track("VEHICLE", T, 5.0, 0.0)
    desc["tracks"]["41"] = _track("VEHICLE", T, 300.0, 6.0)
    s = scenario_from_description(desc, source="mem.pkl")
    ids = s.tracks.object_id[s.tracks_to_predict].tolist()
    # The pedestrian is not valid over the whole window; the cyclist is an object of
    # interest, so it comes first; the far car next; the parked car never.
    assert ids == [30, 41]
    assert s.tracks_to_predict_difficulty.tolist() == [0, 0]
    assert eval_agent_ids(s).tolist() == [7, 30, 41]


def test_other_rates_are_flagged_by_the_metrics(tmp_path):
    from mps_opt.metrics import compute_metrics
    from mps_opt.metrics.synthetic import log_drift_rollouts

    s = load_scenarionet(write_pickle(tmp_path / "nusc.pkl", make_description(dt=0.5)),
                         window_start=None)
    assert "0.5 s, not 0.1 s" in wosac_mismatch(s)
    with pytest.warns(UserWarning, match=r"nusc\.pkl: WOSAC metrics assume"):
        compute_metrics(s, log_drift_rollouts(s), "2024")


def test_numpy2_pickle_names_load(tmp_path):
    # A protocol-2 pickle names globals as text, so a numpy-2 style module path can be
    # written into it; the unpickler must map both numpy.core and numpy._core.
    raw = pickle.dumps({"a": np.arange(3.0)}, protocol=2)
    for module in (b"numpy.core.multiarray", b"numpy._core.multiarray"):
        for known in (b"numpy.core.multiarray", b"numpy._core.multiarray"):
            raw = raw.replace(known, module)
        (tmp_path / "np.pkl").write_bytes(raw)
        np.testing.assert_array_equal(load_pickle(tmp_path / "np.pkl")["a"], [0.0, 1.0, 2.0])


class _Hostile:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def test_hostile_pickle_never_runs(tmp_path, capsys):
    marker = tmp_path / "pwned"
    desc = make_description()
    desc["metadata"]["evil"] = _Hostile(marker)
    path = write_pickle(tmp_path / "evil.pkl", desc)
    code, _, err = run(capsys, "inspect", path)
    assert_one_line_error(code, err, str(path), "system", "refused")
    assert not marker.exists()
    with pytest.raises(pickle.UnpicklingError):
        RestrictedUnpickler(open(path, "rb")).load()
    assert not marker.exists()
    # The same attack through a database summary and through simulate.
    db = tmp_path / "db"
    db.mkdir()
    write_pickle(db / "dataset_summary.pkl", {"x.pkl": _Hostile(marker)})
    code, _, err = run(capsys, "simulate", db, "--rollouts", 2, "--out", tmp_path / "o")
    assert_one_line_error(code, err, "dataset_summary.pkl", "refused")
    assert not marker.exists()


def test_truncated_and_wrong_pickles(tmp_path, capsys):
    good = pickle.dumps(make_description(), protocol=4)
    cut = tmp_path / "cut.pkl"
    cut.write_bytes(good[: len(good) // 2])
    code, _, err = run(capsys, "inspect", cut)
    assert_one_line_error(code, err, str(cut), "pickle")
    junk = tmp_path / "junk.pkl"
    junk.write_bytes(b"this is not a pickle at all")
    code, _, err = run(capsys, "inspect", junk)
    assert_one_line_error(code, err, str(junk), "corrupt pickle")
    other = write_pickle(tmp_path / "list.pkl", [1, 2, 3])
    code, _, err = run(capsys, "inspect", other)
    assert_one_line_error(code, err, str(other), "ScenarioDescription")
    bad_sdc = make_description()
    bad_sdc["metadata"]["sdc_id"] = "nope"
    path = write_pickle(tmp_path / "sdc.pkl", bad_sdc)
    code, _, err = run(capsys, "inspect", path)
    assert_one_line_error(code, err, str(path), "sdc_id 'nope'")


def test_database_folder(tmp_path, capsys):
    db = tmp_path / "db"
    (db / "part_0").mkdir(parents=True)
    a, b = make_description(), make_description()
    b["metadata"]["scenario_id"] = "synthetic02"
    write_pickle(db / "part_0" / "sd_a.pkl", a)
    write_pickle(db / "sd_b.pkl", b)
    write_pickle(db / "dataset_summary.pkl", {"sd_a.pkl": {"id": "a"}, "sd_b.pkl": {"id": "b"}})
    write_pickle(db / "dataset_mapping.pkl", {"sd_a.pkl": "part_0", "sd_b.pkl": ""})
    assert scenario_files([db]) == [db / "part_0" / "sd_a.pkl", db / "sd_b.pkl"]
    assert scenario_files([db / "dataset_summary.pkl"]) == scenario_files([db])
    code, out, _ = run(capsys, "inspect", db, "--json")
    assert code == 0
    assert [json.loads(line)["scenario_id"] for line in out.splitlines()] == [
        "synthetic01", "synthetic02"]
    # A plain folder of scene pickles (no summary) lists them too.
    assert scenario_files([db / "part_0"]) == [db / "part_0" / "sd_a.pkl"]
    # A summary naming a missing scene is an error naming the summary.
    write_pickle(db / "dataset_summary.pkl", {"sd_missing.pkl": {}})
    code, _, err = run(capsys, "inspect", db)
    assert_one_line_error(code, err, "dataset_summary.pkl", "sd_missing.pkl")


def test_real_pickle_inspect(capsys):
    code, out, _ = run(capsys, "inspect", REAL_PKL, "--json")
    assert code == 0
    got = json.loads(out)
    assert got["scenario_id"] == "eb4b91b10ca94ff2" and got["sdc_id"] == 51
    assert got["num_steps"] == 91
    # The 199-step scene cut to steps 0..90: 37 of 45 tracks are valid in the window,
    # 25 at step 10; the file names no tracks_to_predict, so the rule picks 4 + the SDC.
    assert (got["num_tracks"], got["num_sim_agents"], got["num_eval_agents"]) == (37, 25, 5)
    assert got["map_features"]["lane"] == 107 and got["map_features"]["road_edge"] == 33
    s = load_scenario(REAL_PKL)
    assert s.traffic_lights.valid.any() and wosac_mismatch(s) is None


def test_convert_round_trip(tmp_path, capsys):
    pytest.importorskip("waymo_open_dataset.protos.scenario_pb2")
    out = tmp_path / "real.tfrecord"
    code, text, _ = run(capsys, "convert", REAL_PKL, "--out", out)
    assert code == 0 and "wrote 1 scenario" in text
    a, b = load_scenario(REAL_PKL), load_scenario(out)
    assert a.scenario_id == b.scenario_id
    assert a.tracks.num_tracks == b.tracks.num_tracks
    assert sim_agent_ids(a).tolist() == sim_agent_ids(b).tolist()
    assert eval_agent_ids(a).tolist() == eval_agent_ids(b).tolist()
    assert a.sdc_id == b.sdc_id
    assert a.road_map.counts() == b.road_map.counts()
    np.testing.assert_allclose(a.tracks.x, b.tracks.x, atol=1e-3)  # proto floats
    np.testing.assert_array_equal(a.traffic_lights.state, b.traffic_lights.state)


def test_agent_sets_match_official_specs(tmp_path):
    specs = pytest.importorskip("waymo_open_dataset.utils.sim_agents.submission_specs")
    from mps_opt.data.womd import scenario_to_proto

    sim = specs.ChallengeType.SIM_AGENTS
    for s in (load_scenario(REAL_PKL), scenario_from_description(make_description(), "mem.pkl"),
              scenario_from_description(make_description(ttp=False), "mem.pkl")):
        proto = scenario_to_proto(s)
        assert sim_agent_ids(s).tolist() == list(specs.get_sim_agent_ids(proto, sim))
        assert eval_agent_ids(s).tolist() == list(specs.get_evaluation_sim_agent_ids(proto, sim))
