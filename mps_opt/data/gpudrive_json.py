"""GPUDrive / Nocturne JSON scenarios -> :class:`Scenario`.

The files were converted from WOMD by those projects and differ in what they carry
(some hold z, height, type and ids, some not; headings in degrees or radians); this reader detects each variant:

- ``objects[i]``: per-step ``position`` {x, y[, z]}, ``velocity`` {x, y}, ``heading``,
  ``valid``; per-object ``length``, ``width`` and optionally ``height``, ``type``, ``id``.
  Missing z -> 0; missing height -> 0; missing type -> vehicle; missing ids -> the object
  index. Steps that are not valid, or hold the -10000 sentinel position, become
  ``valid=False`` with zeros.
- Heading unit: degrees when any valid |heading| exceeds 2*pi (+1e-3); when every heading
  is within 2*pi, the unit that better agrees with the velocity direction of moving
  objects (> 2 m/s) is chosen, radians on a tie. Headings are wrapped to [-pi, pi].
- ``roads[j]``: ``geometry`` (points) and ``type``; ``map_element_id`` (the GPUDrive
  MapElementIds, which give the proto's lane / road-line / road-edge subtypes) and ``id``
  when present, else the feature's index in ``roads`` is its id.
- ``tl_states``: {lane_id: {state: [...], x, y, z, time_index: [...]}} -> TrafficLights.
- ``metadata`` (optional): ``sdc_track_index``, ``tracks_to_predict`` ([{track_index,
  difficulty}] or plain indices), ``objects_of_interest``.

Without metadata (documented choices): the SDC is an object flagged by ``is_sdc`` /
``sdc`` / ``isSdc`` / ``is_av`` if any; otherwise the last object when it is valid at the
current step (both converters put the SDC last: true in every shared file that has
metadata), else the first object valid at the current step. ``tracks_to_predict`` and
``objects_of_interest`` are empty, so only the SDC is an evaluation agent.
``scenario_id`` falls back to the file name without its suffix. Steps are 0.1 s apart
with ``current_time_index`` 10.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from mps_opt.data.types import (
    Lane, ObjectType, Polyline, RoadMap, Scenario, SignalState, StopSign, Tracks,
    TrafficLights,
)
from mps_opt.errors import InputError

CURRENT_TIME_INDEX = 10
STEP_SECONDS = 0.1
SENTINEL = -10000.0

_OBJECT_TYPES = {
    "vehicle": ObjectType.VEHICLE, "car": ObjectType.VEHICLE,
    "pedestrian": ObjectType.PEDESTRIAN, "cyclist": ObjectType.CYCLIST,
    "bicycle": ObjectType.CYCLIST, "other": ObjectType.OTHER, "unset": ObjectType.UNSET,
}
_SDC_FLAGS = ("is_sdc", "sdc", "isSdc", "is_av")

# GPUDrive MapElementIds -> (road type, proto subtype). Lanes: TYPE_UNDEFINED 0,
# FREEWAY 1, SURFACE_STREET 2, BIKE_LANE 3. Road lines: proto type = id - 5.
# Road edges: BOUNDARY 1, MEDIAN 2 = id - 14.
_ROAD_TYPES = ("lane", "road_line", "road_edge", "crosswalk", "stop_sign", "speed_bump",
               "driveway")


def _subtype(kind: str, element_id) -> int:
    if element_id is None:
        return 0
    e = int(element_id)
    if kind == "lane" and 0 <= e <= 3:
        return e
    if kind == "road_line" and 6 <= e <= 13:
        return e - 5
    if kind == "road_edge" and e in (15, 16):
        return e - 14
    return 0


def _signal_state(path, lane, value) -> int:
    name = str(value).strip().lower().removeprefix("lane_state_")
    try:
        return int(SignalState[name.upper()])
    except KeyError:
        raise InputError(path, f"tl_states[{lane!r}]: unknown signal state {value!r}") from None


def _wrap(angle: np.ndarray) -> np.ndarray:
    return (angle + np.pi) % (2 * np.pi) - np.pi


def _heading_in_degrees(heading: np.ndarray, valid: np.ndarray, vx: np.ndarray,
                        vy: np.ndarray) -> bool:
    h = heading[valid]
    if h.size == 0:
        return False
    if np.abs(h).max() > 2 * np.pi + 1e-3:
        return True
    moving = valid & (np.hypot(vx, vy) > 2.0)
    if not moving.any():
        return False
    course = np.arctan2(vy[moving], vx[moving])
    err_rad = np.abs(_wrap(heading[moving] - course)).mean()
    err_deg = np.abs(_wrap(np.deg2rad(heading[moving]) - course)).mean()
    return bool(err_deg < err_rad)


def _load(path: Path) -> dict:
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise InputError(path, "no such file") from None
    except IsADirectoryError:
        raise InputError(path, "is a directory, expected a JSON scenario") from None
    except UnicodeDecodeError:
        raise InputError(path, "not a JSON file (not UTF-8 text)") from None
    except OSError as e:
        raise InputError(path, f"cannot read: {e.strerror}") from None
    if not text.strip():
        raise InputError(path, "empty file, expected a JSON scenario")
    try:
        data = json.loads(text)
    except json.JSONDecodeError as e:
        raise InputError(path, f"not valid JSON (line {e.lineno}, column {e.colno}: {e.msg})") from None
    if not isinstance(data, dict):
        raise InputError(path, f"expected a JSON object at the top level, got {type(data).__name__}")
    if not isinstance(data.get("objects"), list) or not data["objects"]:
        raise InputError(path, "missing or empty 'objects' list (not a GPUDrive/Nocturne scenario?)")
    return data


def _tracks(path: Path, objects: list) -> tuple[Tracks, bool]:
    """Tracks and whether headings were in degrees."""
    first = objects[0]
    if not isinstance(first, dict) or not isinstance(first.get("position"), list):
        raise InputError(path, "objects[0] has no 'position' list")
    T, N = len(first["position"]), len(objects)
    x, y, z, head, vx, vy = (np.zeros((N, T)) for _ in range(6))
    valid = np.zeros((N, T), dtype=bool)
    size = np.zeros((3, N))
    ids = np.arange(N, dtype=np.int64)
    types = np.full(N, int(ObjectType.VEHICLE), dtype=np.int8)
    for i, obj in enumerate(objects):
        where = f"objects[{i}]"
        if not isinstance(obj, dict):
            raise InputError(path, f"{where} is not an object")
        for key in ("position", "heading", "velocity", "valid"):
            seq = obj.get(key)
            if not isinstance(seq, list):
                raise InputError(path, f"{where} has no '{key}' list")
            if len(seq) != T:
                raise InputError(path, f"{where} has {len(seq)} '{key}' steps, expected {T} "
                                       "(inconsistent step counts)")
        try:
            pos = obj["position"]
            x[i] = [p["x"] for p in pos]
            y[i] = [p["y"] for p in pos]
            z[i] = [p.get("z", 0.0) for p in pos]
            vel = obj["velocity"]
            vx[i] = [v["x"] for v in vel]
            vy[i] = [v["y"] for v in vel]
            head[i] = obj["heading"]
            valid[i] = [bool(v) for v in obj["valid"]]
            size[:, i] = (obj["length"], obj["width"], obj.get("height", 0.0))
        except (KeyError, TypeError, ValueError) as e:
            raise InputError(path, f"{where}: malformed or missing field ({type(e).__name__}: {e})") from None
        if not np.all(np.isfinite(size[:, i])):
            raise InputError(path, f"{where}: malformed length/width/height {obj.get('length')!r}, "
                                   f"{obj.get('width')!r}, {obj.get('height', 0.0)!r}")
        if "id" in obj:
            ids[i] = int(obj["id"])
        if "type" in obj:
            t = _OBJECT_TYPES.get(str(obj["type"]).lower().removeprefix("type_"))
            if t is None:
                raise InputError(path, f"{where}: unknown object type {obj['type']!r}")
            types[i] = int(t)
    if len(set(ids.tolist())) != N:
        raise InputError(path, "object ids are not unique")
    # Sentinel positions mark unobserved steps even where 'valid' says otherwise.
    sentinel = np.isclose(x, SENTINEL) & np.isclose(y, SENTINEL)
    # a NaN at a step marked valid is an error (Tracks checks it), never a silent drop
    valid &= ~sentinel
    degrees = _heading_in_degrees(head, valid, vx, vy)
    if degrees:
        head = np.deg2rad(head)
    head = _wrap(head)
    m = valid.astype(np.float64)
    fields = {k: np.where(valid, v, 0.0) for k, v in
              dict(x=x, y=y, z=z, heading=head, vx=vx, vy=vy).items()}
    tracks = Tracks(
        **fields, length=size[0][:, None] * m, width=size[1][:, None] * m,
        height=size[2][:, None] * m, valid=valid, object_id=ids, object_type=types,
    )
    return tracks, degrees


def _points(path, where: str, geometry) -> np.ndarray:
    if isinstance(geometry, dict):  # a stop sign may hold a single point
        geometry = [geometry]
    if not isinstance(geometry, list):
        raise InputError(path, f"{where}: 'geometry' is not a list of points")
    try:
        return np.array([(p["x"], p["y"], p.get("z", 0.0)) for p in geometry],
                        dtype=np.float64).reshape(-1, 3)
    except (KeyError, TypeError, AttributeError) as e:
        raise InputError(path, f"{where}: malformed point ({type(e).__name__}: {e})") from None


def _road_map(path: Path, roads) -> RoadMap:
    if roads is None:
        return RoadMap()
    if not isinstance(roads, list):
        raise InputError(path, "'roads' is not a list")
    groups: dict[str, list] = {k: [] for k in _ROAD_TYPES}
    for j, road in enumerate(roads):
        where = f"roads[{j}]"
        if not isinstance(road, dict) or "type" not in road:
            raise InputError(path, f"{where} has no 'type'")
        kind = str(road["type"]).lower()
        if kind not in groups:
            continue  # e.g. 'none' / unknown map elements carry nothing the metrics use
        fid = int(road.get("id", j))
        pts = _points(path, where, road.get("geometry", []))
        sub = _subtype(kind, road.get("map_element_id"))
        if kind == "lane":
            groups[kind].append(Lane(id=fid, points=pts, lane_type=sub))
        elif kind == "stop_sign":
            position = pts[0] if len(pts) else np.zeros(3)
            groups[kind].append(StopSign(id=fid, position=position))
        else:
            groups[kind].append(Polyline(id=fid, points=pts, subtype=sub))
    ids = [f.id for g in groups.values() for f in g]
    if len(set(ids)) != len(ids):
        raise InputError(path, "map feature ids are not unique")
    return RoadMap(
        lanes=tuple(groups["lane"]), road_lines=tuple(groups["road_line"]),
        road_edges=tuple(groups["road_edge"]), crosswalks=tuple(groups["crosswalk"]),
        stop_signs=tuple(groups["stop_sign"]), speed_bumps=tuple(groups["speed_bump"]),
        driveways=tuple(groups["driveway"]),
    )


def _traffic_lights(path: Path, tl_states, num_steps: int) -> TrafficLights:
    if not tl_states:
        return TrafficLights.empty(num_steps)
    if isinstance(tl_states, list):  # a list of per-lane dicts carrying 'lane_id'
        tl_states = {str(d.get("lane_id", k)): d for k, d in enumerate(tl_states)}
    if not isinstance(tl_states, dict):
        raise InputError(path, "'tl_states' is neither an object nor a list")
    L = len(tl_states)
    lane_id = np.zeros((num_steps, L), dtype=np.int64)
    state = np.zeros((num_steps, L), dtype=np.int8)
    stop = np.zeros((num_steps, L, 3))
    valid = np.zeros((num_steps, L), dtype=bool)
    for k, (lane, d) in enumerate(tl_states.items()):
        where = f"tl_states[{lane!r}]"
        try:
            states = list(d["state"])
            times = list(d.get("time_index", range(len(states))))
            xs, ys = list(d["x"]), list(d["y"])
            zs = list(d.get("z", [0.0] * len(states)))
            lid = int(lane)
        except (KeyError, TypeError, ValueError) as e:
            raise InputError(path, f"{where}: malformed ({type(e).__name__}: {e})") from None
        if not len(states) == len(times) == len(xs) == len(ys) == len(zs):
            raise InputError(path, f"{where}: state, time_index, x, y, z differ in length")
        for s, t, px, py, pz in zip(states, times, xs, ys, zs):
            t = int(t)
            if not 0 <= t < num_steps:
                raise InputError(path, f"{where}: time_index {t} outside 0..{num_steps - 1}")
            lane_id[t, k], state[t, k] = lid, _signal_state(path, lane, s)
            stop[t, k], valid[t, k] = (px, py, pz), True
    return TrafficLights(lane_id, state, stop, valid)


def _choose_sdc(objects: list, valid: np.ndarray) -> int:
    for i, obj in enumerate(objects):
        if any(bool(obj.get(flag)) for flag in _SDC_FLAGS):
            return i
    t = min(CURRENT_TIME_INDEX, valid.shape[1] - 1)
    if valid[-1, t]:
        return valid.shape[0] - 1
    now = np.flatnonzero(valid[:, t])
    return int(now[0]) if now.size else 0


def _metadata(path: Path, meta, objects: list, tracks: Tracks):
    """(sdc_index, tracks_to_predict, difficulty, objects_of_interest)."""
    N = tracks.num_tracks
    if not isinstance(meta, dict):
        return _choose_sdc(objects, tracks.valid), [], [], []
    try:
        sdc = int(meta["sdc_track_index"]) if "sdc_track_index" in meta else _choose_sdc(objects, tracks.valid)
        ttp, diff = [], []
        for entry in meta.get("tracks_to_predict", []):
            if isinstance(entry, dict):
                ttp.append(int(entry["track_index"]))
                diff.append(int(entry.get("difficulty", 0)))
            else:
                ttp.append(int(entry))
                diff.append(0)
        ooi = [int(i) for i in meta.get("objects_of_interest", [])]
    except (KeyError, TypeError, ValueError) as e:
        raise InputError(path, f"metadata: malformed ({type(e).__name__}: {e})") from None
    if not 0 <= sdc < N:
        raise InputError(path, f"metadata.sdc_track_index {sdc} outside 0..{N - 1}")
    bad = [i for i in ttp if not 0 <= i < N]
    if bad:
        raise InputError(path, f"metadata.tracks_to_predict index {bad[0]} outside 0..{N - 1}")
    return sdc, ttp, diff, ooi


def load_json_scenario(path: str | os.PathLike) -> Scenario:
    """Read one GPUDrive/Nocturne JSON scenario (see the module doc for the conventions).

    Raises :class:`InputError` naming the file and the problem (not JSON, no objects,
    inconsistent step counts, malformed fields, out-of-range metadata).
    """
    path = Path(path)
    data = _load(path)
    try:
        return _scenario(path, data)
    except ValueError as e:  # a container's own checks (non-finite geometry, ...)
        raise InputError(path, str(e)) from None


def _scenario(path: Path, data: dict) -> Scenario:
    tracks, _ = _tracks(path, data["objects"])
    road_map = _road_map(path, data.get("roads"))
    lights = _traffic_lights(path, data.get("tl_states"), tracks.num_steps)
    sdc, ttp, diff, ooi = _metadata(path, data.get("metadata"), data["objects"], tracks)
    scenario_id = data.get("scenario_id") or path.stem
    return Scenario(
        scenario_id=str(scenario_id),
        timestamps=np.arange(tracks.num_steps) * STEP_SECONDS,
        current_time_index=CURRENT_TIME_INDEX,
        tracks=tracks,
        road_map=road_map,
        traffic_lights=lights,
        sdc_index=sdc,
        tracks_to_predict=np.array(ttp, dtype=np.int64),
        tracks_to_predict_difficulty=np.array(diff, dtype=np.int64),
        objects_of_interest=np.array(ooi, dtype=np.int64),
        source=str(path),
    )


def json_scenario_id(path: str | os.PathLike) -> str:
    """The scenario id :func:`load_json_scenario` gives a file, from the parsed JSON alone
    (no tracks or map built)."""
    path = Path(path)
    return str(_load(path).get("scenario_id") or path.stem)


def heading_unit(path: str | os.PathLike) -> str:
    """'deg' or 'rad': the heading unit :func:`load_json_scenario` detects for a file."""
    path = Path(path)
    _, degrees = _tracks(path, _load(path)["objects"])
    return "deg" if degrees else "rad"
