"""Immutable, typed containers for one driving scenario.

Everything here is plain numpy held in frozen dataclasses; arrays are made read-only at
construction so a container can be shared between stages without defensive copies.

Axis conventions (see STYLE): per-track arrays are ``[num_tracks, num_steps]``; positions
are meters in the scenario's world frame, headings radians in ``[-pi, pi]``, velocities
m/s, sizes meters. Every array travels with a ``valid`` mask of the same leading shape;
invalid entries hold zeros (never NaN, never the -10000 sentinels of some JSON files).
"""

from __future__ import annotations

import dataclasses
import enum
from dataclasses import dataclass, field

import numpy as np


MAX_COORDINATE = 1.0e7  # m; no real map's world coordinates go beyond +-1e7 (UTM-sized)


def check_points(points: np.ndarray, what: str, field_name: str = "points") -> None:
    """ValueError naming ``what`` and the field if points [P, D] (m) hold a NaN/Inf or an
    x/y beyond +-MAX_COORDINATE (corrupt geometry that the spatial indexes cannot use)."""
    p = np.asarray(points, dtype=np.float64)
    if p.size == 0:
        return
    p = p.reshape(len(p), -1)
    bad = ~np.isfinite(p)
    if bad.any():
        v, c = np.argwhere(bad)[0]
        raise ValueError(f"{what}: {field_name} has {p[v, c]} at vertex {v} "
                         f"(coordinate {'xyz'[c] if c < 3 else c})")
    far = np.abs(p[:, :2]) > MAX_COORDINATE
    if far.any():
        v, c = np.argwhere(far)[0]
        raise ValueError(f"{what}: {field_name} {'xy'[c]} = {p[v, c]:.6g} m at vertex {v} is "
                         f"beyond +-{MAX_COORDINATE:.0e} m (no real map has such coordinates)")


class ObjectType(enum.IntEnum):
    """Track object types, numbered as in ``scenario_pb2.Track.ObjectType``."""

    UNSET = 0
    VEHICLE = 1
    PEDESTRIAN = 2
    CYCLIST = 3
    OTHER = 4


class MapFeatureType(str, enum.Enum):
    LANE = "lane"
    ROAD_LINE = "road_line"
    ROAD_EDGE = "road_edge"
    STOP_SIGN = "stop_sign"
    CROSSWALK = "crosswalk"
    SPEED_BUMP = "speed_bump"
    DRIVEWAY = "driveway"


class SignalState(enum.IntEnum):
    """Traffic-signal lane states, numbered as in ``map_pb2.TrafficSignalLaneState``."""

    UNKNOWN = 0
    ARROW_STOP = 1
    ARROW_CAUTION = 2
    ARROW_GO = 3
    STOP = 4
    CAUTION = 5
    GO = 6
    FLASHING_STOP = 7
    FLASHING_CAUTION = 8


def _frozen(a, dtype=None) -> np.ndarray:
    arr = np.array(a, dtype=dtype, copy=True)
    arr.setflags(write=False)
    return arr


def _freeze_fields(obj, dtypes: dict[str, object]) -> None:
    for name, dtype in dtypes.items():
        object.__setattr__(obj, name, _frozen(getattr(obj, name), dtype))


@dataclass(frozen=True)
class Tracks:
    """Logged object states, ``[num_tracks, num_steps]`` per field.

    x, y, z: box center (m). length, width, height: box size (m). heading: yaw (rad).
    vx, vy: velocity (m/s). valid: the step was observed. object_id: ``[num_tracks]``
    track ids; object_type: ``[num_tracks]`` :class:`ObjectType` values.
    """

    x: np.ndarray
    y: np.ndarray
    z: np.ndarray
    length: np.ndarray
    width: np.ndarray
    height: np.ndarray
    heading: np.ndarray
    vx: np.ndarray
    vy: np.ndarray
    valid: np.ndarray
    object_id: np.ndarray
    object_type: np.ndarray

    STATE_FIELDS = ("x", "y", "z", "length", "width", "height", "heading", "vx", "vy")

    def __post_init__(self):
        dtypes = {f: np.float64 for f in self.STATE_FIELDS}
        dtypes.update(valid=bool, object_id=np.int64, object_type=np.int8)
        _freeze_fields(self, dtypes)
        shape = self.valid.shape
        if len(shape) != 2:
            raise ValueError(f"Tracks.valid must be [num_tracks, num_steps], got {shape}")
        for f in self.STATE_FIELDS:
            if getattr(self, f).shape != shape:
                raise ValueError(f"Tracks.{f} has shape {getattr(self, f).shape}, expected {shape}")
        if self.object_id.shape != shape[:1] or self.object_type.shape != shape[:1]:
            raise ValueError("Tracks.object_id / object_type must be [num_tracks]")
        for f in self.STATE_FIELDS:
            v = getattr(self, f)
            bad = self.valid & ~np.isfinite(v)
            if f in ("x", "y"):
                bad |= self.valid & (np.abs(v) > MAX_COORDINATE)
            if bad.any():
                i, t = np.argwhere(bad)[0]
                raise ValueError(f"object {int(self.object_id[i])}: {f} = {v[i, t]:.6g} at "
                                 f"valid step {t} (not finite or beyond +-"
                                 f"{MAX_COORDINATE:.0e} m)")

    @property
    def num_tracks(self) -> int:
        return self.valid.shape[0]

    @property
    def num_steps(self) -> int:
        return self.valid.shape[1]

    @property
    def xy(self) -> np.ndarray:
        """[num_tracks, num_steps, 2] positions (m)."""
        return np.stack([self.x, self.y], axis=-1)

    @property
    def xyz(self) -> np.ndarray:
        return np.stack([self.x, self.y, self.z], axis=-1)

    @property
    def velocity(self) -> np.ndarray:
        """[num_tracks, num_steps, 2] velocities (m/s)."""
        return np.stack([self.vx, self.vy], axis=-1)

    def index_of(self, object_ids) -> np.ndarray:
        """Track indices of the given object ids (KeyError naming the first unknown id)."""
        lookup = {int(i): k for k, i in enumerate(self.object_id)}
        out = []
        for i in np.asarray(object_ids).ravel():
            if int(i) not in lookup:
                raise KeyError(f"object id {int(i)} is not a track of this scenario")
            out.append(lookup[int(i)])
        return np.asarray(out, dtype=np.int64)


@dataclass(frozen=True)
class Lane:
    """A lane center polyline. points: [P, 3] (m). speed_limit_mph: 0 when unknown."""

    id: int
    points: np.ndarray
    lane_type: int = 0
    speed_limit_mph: float = 0.0
    interpolating: bool = False
    entry_lanes: tuple[int, ...] = ()
    exit_lanes: tuple[int, ...] = ()
    left_neighbors: tuple[int, ...] = ()
    right_neighbors: tuple[int, ...] = ()

    def __post_init__(self):
        _freeze_fields(self, {"points": np.float64})


@dataclass(frozen=True)
class Polyline:
    """A typed polyline or polygon of the map: road line, road edge, crosswalk, speed bump,
    driveway. points: [P, 3] (m); ``subtype`` is the proto's line/edge type (0 if none)."""

    id: int
    points: np.ndarray
    subtype: int = 0

    def __post_init__(self):
        _freeze_fields(self, {"points": np.float64})


@dataclass(frozen=True)
class StopSign:
    id: int
    position: np.ndarray  # [3]
    lanes: tuple[int, ...] = ()

    def __post_init__(self):
        _freeze_fields(self, {"position": np.float64})


@dataclass(frozen=True)
class RoadMap:
    """Map features grouped by type."""

    lanes: tuple[Lane, ...] = ()
    road_lines: tuple[Polyline, ...] = ()
    road_edges: tuple[Polyline, ...] = ()
    crosswalks: tuple[Polyline, ...] = ()
    stop_signs: tuple[StopSign, ...] = ()
    speed_bumps: tuple[Polyline, ...] = ()
    driveways: tuple[Polyline, ...] = ()

    def __post_init__(self):
        checks = [(f"{group.name[:-1]} feature {feature.id}",  # road_edges -> road_edge
                   "position" if isinstance(feature, StopSign) else "points",
                   feature.position.reshape(1, -1) if isinstance(feature, StopSign)
                   else feature.points)
                  for group in dataclasses.fields(self) for feature in getattr(self, group.name)]
        pts = [p.reshape(len(p), -1) for _, _, p in checks if p.size]
        if not pts:
            return
        # one pass over every point (NaN fails the <=); the per-feature search only when
        # something is wrong
        xy = np.concatenate([p[:, :2] for p in pts])
        rest = np.concatenate([p[:, 2:].ravel() for p in pts])
        if not ((np.abs(xy) <= MAX_COORDINATE).all() and np.isfinite(rest).all()):
            for what, field_name, points in checks:
                check_points(points, what, field_name)

    def counts(self) -> dict[str, int]:
        return {
            MapFeatureType.LANE.value: len(self.lanes),
            MapFeatureType.ROAD_LINE.value: len(self.road_lines),
            MapFeatureType.ROAD_EDGE.value: len(self.road_edges),
            MapFeatureType.STOP_SIGN.value: len(self.stop_signs),
            MapFeatureType.CROSSWALK.value: len(self.crosswalks),
            MapFeatureType.SPEED_BUMP.value: len(self.speed_bumps),
            MapFeatureType.DRIVEWAY.value: len(self.driveways),
        }

    def lane_by_id(self) -> dict[int, Lane]:
        return {lane.id: lane for lane in self.lanes}

    def road_edge_points(self) -> tuple[np.ndarray, np.ndarray]:
        """All road-edge vertices concatenated: points [P, 3] and polyline index [P]."""
        if not self.road_edges:
            return np.zeros((0, 3)), np.zeros((0,), dtype=np.int64)
        pts = np.concatenate([e.points for e in self.road_edges], axis=0)
        idx = np.concatenate(
            [np.full(len(e.points), k, dtype=np.int64) for k, e in enumerate(self.road_edges)]
        )
        return pts, idx


@dataclass(frozen=True)
class TrafficLights:
    """Traffic-signal states per step, padded to the largest number of lanes controlled
    at any step. lane_id: [num_steps, L] int64; state: [num_steps, L] :class:`SignalState`;
    stop_point: [num_steps, L, 3] (m); valid: [num_steps, L]."""

    lane_id: np.ndarray
    state: np.ndarray
    stop_point: np.ndarray
    valid: np.ndarray

    def __post_init__(self):
        _freeze_fields(
            self, {"lane_id": np.int64, "state": np.int8, "stop_point": np.float64, "valid": bool}
        )
        bad = self.valid & ~np.isfinite(self.stop_point).all(-1)
        if bad.any():
            t, k = np.argwhere(bad)[0]
            raise ValueError(f"traffic light of lane {int(self.lane_id[t, k])}: stop_point "
                             f"is not finite at step {t}")

    @classmethod
    def empty(cls, num_steps: int) -> "TrafficLights":
        return cls(
            lane_id=np.zeros((num_steps, 0)),
            state=np.zeros((num_steps, 0)),
            stop_point=np.zeros((num_steps, 0, 3)),
            valid=np.zeros((num_steps, 0), dtype=bool),
        )


@dataclass(frozen=True)
class Scenario:
    """One scenario: logged tracks, map, traffic lights and the challenge metadata.

    ``sdc_index``, ``tracks_to_predict`` are track indices; ``objects_of_interest`` are
    object ids, as in the Scenario proto. ``source`` names the file it came from.
    """

    scenario_id: str
    timestamps: np.ndarray  # [num_steps] seconds
    current_time_index: int
    tracks: Tracks
    road_map: RoadMap
    traffic_lights: TrafficLights
    sdc_index: int
    tracks_to_predict: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    tracks_to_predict_difficulty: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    objects_of_interest: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    source: str = ""

    def __post_init__(self):
        _freeze_fields(
            self,
            {
                "timestamps": np.float64,
                "tracks_to_predict": np.int64,
                "tracks_to_predict_difficulty": np.int64,
                "objects_of_interest": np.int64,
            },
        )
        if self.timestamps.shape != (self.tracks.num_steps,):
            raise ValueError(
                f"timestamps has {self.timestamps.shape}, expected ({self.tracks.num_steps},)"
            )
        if not 0 <= self.sdc_index < max(self.tracks.num_tracks, 1):
            raise ValueError(f"sdc_index {self.sdc_index} out of range")

    @property
    def num_steps(self) -> int:
        return self.tracks.num_steps

    @property
    def sdc_id(self) -> int:
        return int(self.tracks.object_id[self.sdc_index])

    def replace(self, **changes) -> "Scenario":
        return dataclasses.replace(self, **changes)
