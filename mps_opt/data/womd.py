"""Waymo Open Motion Dataset ``Scenario`` protos <-> :class:`Scenario` containers.

The proto classes come from the waymo-open-dataset package (installed ``--no-deps``;
importing its ``protos`` needs protobuf only, no TensorFlow).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Iterator

import numpy as np

from mps_opt.data.tfrecord import iter_records, write_records
from mps_opt.data.types import (
    Lane,
    Polyline,
    RoadMap,
    Scenario,
    StopSign,
    Tracks,
    TrafficLights,
)
from mps_opt.errors import InputError


def _protos():
    try:
        from waymo_open_dataset.protos import scenario_pb2
    except ImportError as e:  # pragma: no cover - depends on the install
        raise ImportError(
            "the Waymo protos are missing: pip install --no-deps "
            "waymo-open-dataset-tf-2-12-0==1.6.7"
        ) from e
    return scenario_pb2


def _points(polyline) -> np.ndarray:
    if len(polyline) == 0:
        return np.zeros((0, 3))
    return np.array([(p.x, p.y, p.z) for p in polyline], dtype=np.float64)


def scenario_from_proto(proto, source: str = "") -> Scenario:
    """Convert a ``scenario_pb2.Scenario`` into a :class:`Scenario`."""
    num_steps = len(proto.timestamps_seconds)
    num_tracks = len(proto.tracks)
    fields = ("center_x", "center_y", "center_z", "length", "width", "height", "heading",
              "velocity_x", "velocity_y")
    arr = np.zeros((len(fields), num_tracks, num_steps))
    valid = np.zeros((num_tracks, num_steps), dtype=bool)
    for i, track in enumerate(proto.tracks):
        if len(track.states) != num_steps:
            raise InputError(source, f"track {track.id} has {len(track.states)} states, "
                                     f"expected {num_steps}")
        for t, s in enumerate(track.states):
            if s.valid:
                valid[i, t] = True
                arr[:, i, t] = (s.center_x, s.center_y, s.center_z, s.length, s.width,
                                s.height, s.heading, s.velocity_x, s.velocity_y)
    tracks = Tracks(
        x=arr[0], y=arr[1], z=arr[2], length=arr[3], width=arr[4], height=arr[5],
        heading=arr[6], vx=arr[7], vy=arr[8], valid=valid,
        object_id=np.array([t.id for t in proto.tracks], dtype=np.int64),
        object_type=np.array([t.object_type for t in proto.tracks], dtype=np.int8),
    )

    lanes, road_lines, road_edges, crosswalks, stop_signs, speed_bumps, driveways = (
        [], [], [], [], [], [], [])
    for mf in proto.map_features:
        kind = mf.WhichOneof("feature_data")
        if kind == "lane":
            ln = mf.lane
            lanes.append(Lane(
                id=mf.id, points=_points(ln.polyline), lane_type=ln.type,
                speed_limit_mph=ln.speed_limit_mph, interpolating=ln.interpolating,
                entry_lanes=tuple(ln.entry_lanes), exit_lanes=tuple(ln.exit_lanes),
                left_neighbors=tuple(n.feature_id for n in ln.left_neighbors),
                right_neighbors=tuple(n.feature_id for n in ln.right_neighbors),
            ))
        elif kind == "road_line":
            road_lines.append(Polyline(mf.id, _points(mf.road_line.polyline), mf.road_line.type))
        elif kind == "road_edge":
            road_edges.append(Polyline(mf.id, _points(mf.road_edge.polyline), mf.road_edge.type))
        elif kind == "crosswalk":
            crosswalks.append(Polyline(mf.id, _points(mf.crosswalk.polygon)))
        elif kind == "speed_bump":
            speed_bumps.append(Polyline(mf.id, _points(mf.speed_bump.polygon)))
        elif kind == "driveway":
            driveways.append(Polyline(mf.id, _points(mf.driveway.polygon)))
        elif kind == "stop_sign":
            p = mf.stop_sign.position
            stop_signs.append(StopSign(mf.id, np.array([p.x, p.y, p.z]), tuple(mf.stop_sign.lane)))
    road_map = RoadMap(tuple(lanes), tuple(road_lines), tuple(road_edges), tuple(crosswalks),
                       tuple(stop_signs), tuple(speed_bumps), tuple(driveways))

    width = max([len(d.lane_states) for d in proto.dynamic_map_states] + [0])
    lane_id = np.zeros((num_steps, width), dtype=np.int64)
    state = np.zeros((num_steps, width), dtype=np.int8)
    stop_point = np.zeros((num_steps, width, 3))
    tl_valid = np.zeros((num_steps, width), dtype=bool)
    for t, dyn in enumerate(proto.dynamic_map_states[:num_steps]):
        for k, ls in enumerate(dyn.lane_states):
            lane_id[t, k] = ls.lane
            state[t, k] = ls.state
            stop_point[t, k] = (ls.stop_point.x, ls.stop_point.y, ls.stop_point.z)
            tl_valid[t, k] = True
    lights = TrafficLights(lane_id, state, stop_point, tl_valid)

    if num_tracks and not 0 <= proto.sdc_track_index < num_tracks:
        raise InputError(source, f"sdc_track_index {proto.sdc_track_index} out of range")
    return Scenario(
        scenario_id=proto.scenario_id,
        timestamps=np.array(proto.timestamps_seconds),
        current_time_index=proto.current_time_index,
        tracks=tracks,
        road_map=road_map,
        traffic_lights=lights,
        sdc_index=proto.sdc_track_index,
        tracks_to_predict=np.array([p.track_index for p in proto.tracks_to_predict], np.int64),
        tracks_to_predict_difficulty=np.array(
            [p.difficulty for p in proto.tracks_to_predict], np.int64),
        objects_of_interest=np.array(list(proto.objects_of_interest), np.int64),
        source=source,
    )


def _set_points(polyline, pts: np.ndarray) -> None:
    for x, y, z in pts:
        p = polyline.add()
        p.x, p.y, p.z = float(x), float(y), float(z)


def scenario_to_proto(scenario: Scenario):
    """Build a ``scenario_pb2.Scenario`` from a container (lane boundaries are not kept)."""
    scenario_pb2 = _protos()
    out = scenario_pb2.Scenario()
    out.scenario_id = scenario.scenario_id
    out.timestamps_seconds.extend(float(t) for t in scenario.timestamps)
    out.current_time_index = int(scenario.current_time_index)
    out.sdc_track_index = int(scenario.sdc_index)
    tr = scenario.tracks
    for i in range(tr.num_tracks):
        track = out.tracks.add()
        track.id = int(tr.object_id[i])
        track.object_type = int(tr.object_type[i])
        for t in range(tr.num_steps):
            s = track.states.add()
            if tr.valid[i, t]:
                s.center_x, s.center_y, s.center_z = tr.x[i, t], tr.y[i, t], tr.z[i, t]
                s.length, s.width, s.height = tr.length[i, t], tr.width[i, t], tr.height[i, t]
                s.heading = tr.heading[i, t]
                s.velocity_x, s.velocity_y = tr.vx[i, t], tr.vy[i, t]
                s.valid = True
    m = scenario.road_map
    for lane in m.lanes:
        mf = out.map_features.add()
        mf.id = lane.id
        mf.lane.speed_limit_mph = lane.speed_limit_mph
        mf.lane.type = lane.lane_type
        mf.lane.interpolating = lane.interpolating
        _set_points(mf.lane.polyline, lane.points)
        mf.lane.entry_lanes.extend(lane.entry_lanes)
        mf.lane.exit_lanes.extend(lane.exit_lanes)
        for n in lane.left_neighbors:
            mf.lane.left_neighbors.add().feature_id = n
        for n in lane.right_neighbors:
            mf.lane.right_neighbors.add().feature_id = n
    for group, attr, has_type in (
        (m.road_lines, "road_line", True), (m.road_edges, "road_edge", True),
        (m.crosswalks, "crosswalk", False), (m.speed_bumps, "speed_bump", False),
        (m.driveways, "driveway", False),
    ):
        for feat in group:
            mf = out.map_features.add()
            mf.id = feat.id
            msg = getattr(mf, attr)
            if has_type:
                msg.type = feat.subtype
                _set_points(msg.polyline, feat.points)
            else:
                _set_points(msg.polygon, feat.points)
    for ss in m.stop_signs:
        mf = out.map_features.add()
        mf.id = ss.id
        mf.stop_sign.lane.extend(ss.lanes)
        p = mf.stop_sign.position
        p.x, p.y, p.z = (float(v) for v in ss.position)
    tl = scenario.traffic_lights
    for t in range(scenario.num_steps):
        dyn = out.dynamic_map_states.add()
        for k in np.flatnonzero(tl.valid[t]) if tl.valid.shape[0] > t else []:
            ls = dyn.lane_states.add()
            ls.lane = int(tl.lane_id[t, k])
            ls.state = int(tl.state[t, k])
            ls.stop_point.x, ls.stop_point.y, ls.stop_point.z = (float(v) for v in tl.stop_point[t, k])
    for idx, diff in zip(scenario.tracks_to_predict, np.resize(
            scenario.tracks_to_predict_difficulty, len(scenario.tracks_to_predict))):
        rp = out.tracks_to_predict.add()
        rp.track_index = int(idx)
        rp.difficulty = int(diff)
    out.objects_of_interest.extend(int(i) for i in scenario.objects_of_interest)
    return out


def iter_scenario_protos(path: str | os.PathLike) -> Iterator:
    """Yield ``scenario_pb2.Scenario`` protos of a TFRecord file, with clear errors."""
    _protos()  # the missing-package error before any record is read
    for index, payload in enumerate(iter_records(path)):
        yield _parse(path, index, payload)


def _parse(path, index: int, payload: bytes):
    from google.protobuf.message import DecodeError

    proto = _protos().Scenario()
    try:
        proto.ParseFromString(payload)
    except DecodeError:
        raise InputError(path, "record is not a Scenario proto", index) from None
    if not proto.scenario_id or not proto.timestamps_seconds:
        raise InputError(path, "record is not a Scenario proto (no scenario_id or "
                               "timestamps)", index)
    return proto


def load_tfrecord_scenario(path: str | os.PathLike, index: int) -> Scenario:
    """The scenario of record ``index`` alone: the file's record offsets are indexed once
    (:func:`record_offsets`), then only this record is read and decoded."""
    from mps_opt.data.tfrecord import read_record

    proto = _parse(path, index, read_record(path, index))
    try:
        return scenario_from_proto(proto, source=f"{path}")
    except (ValueError, IndexError) as e:
        raise InputError(path, f"invalid Scenario: {e}", index) from None


def record_scenario_id(path: str | os.PathLike, index: int) -> str:
    """The scenario id of record ``index`` (the proto is decoded, not converted)."""
    from mps_opt.data.tfrecord import read_record

    return _parse(path, index, read_record(path, index)).scenario_id


def iter_tfrecord_scenarios(path: str | os.PathLike) -> Iterator[Scenario]:
    for index, proto in enumerate(iter_scenario_protos(path)):
        try:
            yield scenario_from_proto(proto, source=f"{path}")
        except (ValueError, IndexError) as e:
            raise InputError(path, f"invalid Scenario: {e}", index) from None


def write_tfrecord_scenarios(path: str | os.PathLike, scenarios) -> int:
    """Write scenarios (containers or protos) as one TFRecord file."""
    def payloads():
        for s in scenarios:
            proto = s if hasattr(s, "SerializeToString") else scenario_to_proto(s)
            yield proto.SerializeToString()

    return write_records(Path(path), payloads())
