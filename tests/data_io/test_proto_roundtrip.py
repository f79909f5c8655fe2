"""Container <-> Scenario proto round trip, field by field."""

from __future__ import annotations

import numpy as np
import pytest

from io_paths import ALL_JSON, ALL_TFRECORDS, ids
from mps_opt.data import load_scenario
from mps_opt.data.types import Scenario
from mps_opt.data.womd import scenario_from_proto, scenario_to_proto


def _lights_by_step(tl):
    return [sorted((int(l), int(s), tuple(p)) for l, s, p, v in
                   zip(tl.lane_id[t], tl.state[t], tl.stop_point[t], tl.valid[t]) if v)
            for t in range(tl.valid.shape[0])]


def assert_same(a: Scenario, b: Scenario, *, rtol=0.0, atol=0.0):
    assert a.scenario_id == b.scenario_id
    assert a.current_time_index == b.current_time_index and a.sdc_index == b.sdc_index
    np.testing.assert_array_equal(a.timestamps, b.timestamps)
    for f in ("tracks_to_predict", "tracks_to_predict_difficulty", "objects_of_interest"):
        np.testing.assert_array_equal(getattr(a, f), getattr(b, f), err_msg=f)
    for f in ("valid", "object_id", "object_type"):
        np.testing.assert_array_equal(getattr(a.tracks, f), getattr(b.tracks, f), err_msg=f)
    for f in a.tracks.STATE_FIELDS:
        np.testing.assert_allclose(getattr(a.tracks, f), getattr(b.tracks, f), rtol=rtol,
                                   atol=atol, err_msg=f)
    for group in ("lanes", "road_lines", "road_edges", "crosswalks", "stop_signs",
                  "speed_bumps", "driveways"):
        fa, fb = getattr(a.road_map, group), getattr(b.road_map, group)
        assert len(fa) == len(fb), group
        for x, y in zip(fa, fb):
            for name in x.__dataclass_fields__:
                va, vb = getattr(x, name), getattr(y, name)
                if isinstance(va, np.ndarray):
                    np.testing.assert_array_equal(va, vb, err_msg=f"{group}.{name}")
                else:
                    assert va == vb, f"{group}.{name}"
    assert _lights_by_step(a.traffic_lights) == _lights_by_step(b.traffic_lights)


@pytest.mark.parametrize("path", ALL_TFRECORDS, ids=ids(ALL_TFRECORDS))
def test_tfrecord_scenario_round_trip_is_exact(path):
    s = load_scenario(path)
    assert_same(scenario_from_proto(scenario_to_proto(s)), s)


@pytest.mark.parametrize("path", ALL_JSON, ids=ids(ALL_JSON))
def test_json_scenario_round_trip(path):
    s = load_scenario(path)
    once = scenario_from_proto(scenario_to_proto(s))
    # Sizes, heading and velocity are float32 in the proto: equal to float32 precision.
    assert_same(once, s, rtol=1e-6, atol=1e-6)
    assert_same(scenario_from_proto(scenario_to_proto(once)), once)  # then a fixed point
