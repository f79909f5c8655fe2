"""GPUDrive/Nocturne JSON reader: every available file, plus hand-made edge cases."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from io_paths import ALL_JSON, LOCAL_JSON, ids
from mps_opt.data import load_scenario
from mps_opt.data.gpudrive_json import heading_unit, load_json_scenario
from mps_opt.data.types import ObjectType, SignalState
from mps_opt.errors import InputError

# From ../shared/data/README.md (file -> scenario id or None, objects, heading unit).
README_TABLE = {
    "gpudrive_tfrecord-00000-of-01000_325.json": ("ef3a8f65142f41ac", 62, "rad"),
    "gpudrive_tfrecord-00000-of-01000_4.json": ("db4edc9bd0c9d18c", 81, "rad"),
    "gpudrive_tfrecord-00000-of-01000_222.json": ("1c365f15b70ebdbf", 25, "rad"),
    "gpudrive_tfrecord-00002-of-01000_407.json": ("bada21415c031740", 15, "rad"),
    "gpudrive_tfrecord-00000-of-00150_2a173b334be3d32c.json": ("2a173b334be3d32c", 15, "rad"),
    "gpudrive_tfrecord-00000-of-00150_2af8a17d6cee3f8.json": ("2af8a17d6cee3f8", 100, "rad"),
    "gpudrive_tfrecord-00005-of-00150_2bd577a009790706.json": ("2bd577a009790706", 65, "rad"),
    "gpudrive_tfrecord-ab2a72c63f8fd589.json": ("ab2a72c63f8fd589", 27, "deg"),
    "gpudrive_tfrecord-00001-of-01000_307.json": (None, 21, "deg"),
    "gpudrive_tfrecord-00031-of-01000_45.json": (None, 26, "deg"),
    "nocturne_example_scenario.json": (None, 45, "deg"),
}


@pytest.mark.parametrize("path", ALL_JSON, ids=ids(ALL_JSON))
def test_every_json_file(path: Path):
    raw = json.loads(path.read_text())
    s = load_json_scenario(path)
    sid, n_objects, unit = README_TABLE[path.name]
    assert s.scenario_id == (sid or path.stem)
    assert s.tracks.num_tracks == n_objects == len(raw["objects"])
    assert heading_unit(path) == unit
    assert s.num_steps == 91 and s.current_time_index == 10
    np.testing.assert_allclose(s.timestamps, np.arange(91) * 0.1)
    tr = s.tracks
    # Invalid steps hold zeros, never the -10000 sentinel; valid ones are real positions.
    for f in tr.STATE_FIELDS:
        assert np.all(getattr(tr, f)[~tr.valid] == 0.0), f
    assert not np.any(np.isclose(tr.x[tr.valid], -10000.0))
    assert np.all(np.abs(tr.heading) <= np.pi + 1e-9)
    # Headings (after unit detection) agree with the direction of motion of movers.
    speed = np.hypot(tr.vx, tr.vy)
    moving = tr.valid & (speed > 3.0) & (tr.object_type == ObjectType.VEHICLE)[:, None]
    err = np.abs(np.angle(np.exp(1j * (tr.heading - np.arctan2(tr.vy, tr.vx)))))[moving]
    assert moving.sum() > 20 and np.median(err) < 0.1
    # The raw file's valid flags survive (no sentinel positions in these files where valid).
    raw_valid = np.array([o["valid"] for o in raw["objects"]], dtype=bool)
    np.testing.assert_array_equal(tr.valid, raw_valid)
    # Ids, types, metadata as the file says (or the documented defaults).
    if "id" in raw["objects"][0]:
        assert tr.object_id.tolist() == [o["id"] for o in raw["objects"]]
    else:
        assert tr.object_id.tolist() == list(range(n_objects))
    meta = raw.get("metadata")
    if meta:
        assert s.sdc_index == meta["sdc_track_index"]
        assert s.tracks_to_predict.tolist() == [t["track_index"] for t in meta["tracks_to_predict"]]
        assert s.objects_of_interest.tolist() == meta["objects_of_interest"]
    else:
        assert s.sdc_index == n_objects - 1 and tr.valid[-1, 10]
        assert s.tracks_to_predict.size == 0
    # Roads: every road element lands in exactly one group.
    counts = s.road_map.counts()
    assert sum(counts.values()) == len(raw["roads"])
    for kind in counts:
        assert counts[kind] == sum(r["type"] == kind for r in raw["roads"]), kind
    if raw.get("tl_states"):
        lanes = {lane.id for lane in s.road_map.lanes}
        tl = s.traffic_lights
        assert tl.valid.any() and set(tl.lane_id[tl.valid].tolist()) <= lanes


def test_load_scenario_dispatches_json():
    s = load_scenario(LOCAL_JSON[0])
    assert s.scenario_id == "1c365f15b70ebdbf" and s.source.endswith(LOCAL_JSON[0].name)


def _object(T=91, *, heading=0.0, x0=0.0, z=True, **extra):
    pos = [{"x": x0 + t, "y": 2.0, **({"z": 1.5} if z else {})} for t in range(T)]
    obj = {"position": pos, "velocity": [{"x": 10.0, "y": 0.0}] * T,
           "heading": [heading] * T, "valid": [True] * T, "length": 4.0, "width": 2.0}
    obj.update(extra)
    return obj


def _write(tmp_path, data, name="s.json") -> Path:
    p = tmp_path / name
    p.write_text(json.dumps(data) if not isinstance(data, str) else data)
    return p


def test_hand_made_degrees_sentinels_defaults(tmp_path):
    a = _object(heading=90.0, z=False, type="cyclist")   # degrees: 90 > 2*pi
    a["valid"][3] = False
    a["position"][3] = {"x": -10000.0, "y": -10000.0}
    b = _object(heading=-180.0 + 0.0, z=False)            # no type -> vehicle
    b["position"][5] = {"x": -10000.0, "y": -10000.0}     # sentinel but flagged valid
    data = {"objects": [a, b], "roads": [
        {"geometry": [{"x": 0, "y": 0}, {"x": 1, "y": 0}], "type": "lane"},
        {"geometry": [{"x": 0, "y": 1}, {"x": 1, "y": 1}], "type": "road_edge"},
        {"geometry": [{"x": 5, "y": 5}], "type": "stop_sign"}],
        "tl_states": {"0": {"state": ["stop", "go"], "x": [1, 1], "y": [0, 0],
                            "time_index": [10, 11]}}}
    s = load_json_scenario(_write(tmp_path, data, "my_scene.json"))
    tr = s.tracks
    assert s.scenario_id == "my_scene"
    assert tr.object_id.tolist() == [0, 1]
    assert tr.object_type.tolist() == [ObjectType.CYCLIST, ObjectType.VEHICLE]
    np.testing.assert_allclose(tr.heading[0, tr.valid[0]], np.pi / 2)
    np.testing.assert_allclose(np.abs(tr.heading[1, tr.valid[1]]), np.pi)
    assert not tr.valid[0, 3] and tr.x[0, 3] == 0.0 and tr.length[0, 3] == 0.0
    assert not tr.valid[1, 5] and tr.valid[1].sum() == 90
    assert np.all(tr.z == 0.0) and np.all(tr.height == 0.0)
    assert tr.length[0, 0] == 4.0 and tr.width[1, 7] == 2.0
    assert s.sdc_index == 1 and s.tracks_to_predict.size == 0
    assert [l.id for l in s.road_map.lanes] == [0] and s.road_map.road_edges[0].id == 1
    np.testing.assert_allclose(s.road_map.stop_signs[0].position, [5, 5, 0])
    tl = s.traffic_lights
    assert tl.valid.shape == (91, 1) and tl.valid[:, 0].sum() == 2
    assert tl.state[10, 0] == SignalState.STOP and tl.state[11, 0] == SignalState.GO


def test_radians_when_small_headings_agree_with_velocity(tmp_path):
    # |heading| <= 2*pi everywhere, so the unit is decided by the direction of motion.
    obj = _object(heading=0.5)
    obj["velocity"] = [{"x": 10 * np.cos(0.5), "y": 10 * np.sin(0.5)}] * 91
    assert heading_unit(_write(tmp_path, {"objects": [obj]})) == "rad"
    obj = _object(heading=5.0)  # 5 degrees, moving nearly along +x
    obj["velocity"] = [{"x": 10 * np.cos(np.deg2rad(5)), "y": 10 * np.sin(np.deg2rad(5))}] * 91
    s = load_json_scenario(_write(tmp_path, {"objects": [obj]}, "d.json"))
    np.testing.assert_allclose(s.tracks.heading[0], np.deg2rad(5.0))


def test_sdc_flag_and_first_valid_fallback(tmp_path):
    objs = [_object(), _object(), _object()]
    objs[1]["is_sdc"] = True
    assert load_json_scenario(_write(tmp_path, {"objects": objs})).sdc_index == 1
    objs = [_object(), _object(), _object()]
    objs[2]["valid"][10] = False
    objs[0]["valid"][10] = False
    assert load_json_scenario(_write(tmp_path, {"objects": objs}, "b.json")).sdc_index == 1


@pytest.mark.parametrize("content, problem", [
    ("{not json", "not valid JSON"),
    ("", "empty file"),
    ("[1, 2]", "expected a JSON object"),
    (json.dumps({"roads": []}), "'objects'"),
    (json.dumps({"objects": []}), "'objects'"),
    (json.dumps({"objects": [_object(), _object(T=90)]}), "inconsistent step counts"),
    (json.dumps({"objects": [{**_object(), "type": "spaceship"}]}), "unknown object type"),
    (json.dumps({"objects": [_object(), {**_object(), "heading": 3}]}), "'heading'"),
    (json.dumps({"objects": [{**_object(), "length": None}]}), "malformed"),
    (json.dumps({"objects": [_object()], "metadata": {"sdc_track_index": 7}}), "sdc_track_index"),
    (json.dumps({"objects": [_object()], "tl_states": {"3": {"state": ["purple"], "x": [0],
                                                             "y": [0], "time_index": [0]}}}),
     "unknown signal state"),
    (json.dumps({"objects": [_object()], "tl_states": {"3": {"state": ["stop"], "x": [0],
                                                             "y": [0], "time_index": [95]}}}),
     "time_index 95"),
    (json.dumps({"objects": [_object(id=4), _object(id=4)]}), "ids are not unique"),
])
def test_bad_files_name_file_and_problem(tmp_path, content, problem):
    p = _write(tmp_path, content, "bad.json")
    with pytest.raises(InputError) as e:
        load_json_scenario(p)
    assert str(p) in str(e.value) and problem in str(e.value)


def test_missing_file_and_binary_file(tmp_path):
    with pytest.raises(InputError, match="no such file"):
        load_json_scenario(tmp_path / "nope.json")
    p = tmp_path / "bin.json"
    p.write_bytes(b"\xff\xfe\x00\x81" * 10)
    with pytest.raises(InputError, match="not a JSON file|not valid JSON"):
        load_json_scenario(p)
