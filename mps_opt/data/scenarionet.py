"""ScenarioNet / MetaDrive ``ScenarioDescription`` pickles -> :class:`Scenario`.

ScenarioNet stores scenes of many datasets (WOMD, nuPlan, nuScenes, Argoverse 2, ...) in
one format: a pickled dict per scene, optionally gathered in a *database* folder holding
``dataset_summary.pkl`` (scene file name -> summary) and ``dataset_mapping.pkl`` (scene
file name -> folder relative to the database) next to the scene files.

**Safety.** A pickle can run arbitrary code while it is loaded, so every file is read by
:class:`RestrictedUnpickler`, which builds only plain containers (dict, list, tuple, set,
``collections.OrderedDict`` / ``defaultdict``, numbers, strings) and numpy arrays, dtypes
and scalars. Any other global (``os.system`` in a hostile ``__reduce__``, say) is refused
before it can be called: the load fails with an :class:`InputError` naming the file.

**The format** (keys used here; units as in the WOMD protos: m, rad, m/s):

- ``id``, ``version``, ``length`` (T) and ``metadata``: ``scenario_id``, ``sdc_id`` (a key
  of ``tracks``), ``ts`` [T] seconds, ``current_time_index``, ``dataset``,
  ``tracks_to_predict`` ({track id: {track_index, difficulty, ...}} or a list of ids),
  ``objects_of_interest`` (track ids).
- ``tracks``: {track id: {``type`` VEHICLE / PEDESTRIAN / CYCLIST / OTHER ..., ``state``:
  {``position`` [T, 2|3], ``heading`` [T] or [T, 1], ``velocity`` [T, 2], ``length`` /
  ``width`` / ``height`` [T] or [T, 1], ``valid`` [T]}}}. A missing velocity is the
  finite difference of the positions over ``ts``; a missing ``valid`` means every step.
- ``map_features``: {feature id: {``type``, ``polyline`` [P, 2|3] or ``polygon``, ...}}:
  ``LANE_*`` (``entry_lanes``, ``exit_lanes``, ``left_neighbor`` / ``right_neighbor``,
  ``speed_limit_mph`` or ``speed_limit_kmh``, ``interpolating``), ``ROAD_LINE_*``,
  ``ROAD_EDGE_*``, ``CROSSWALK``, ``SPEED_BUMP``, ``DRIVEWAY``, ``STOP_SIGN``
  (``position``, ``lane``). ``UNKNOWN`` is a lane of undefined type when it carries lane
  keys, else a road edge of unknown type (MetaDrive's ``BOUNDARY_UNKNOWN``); other types
  (e.g. sidewalks of other datasets) are skipped.
- ``dynamic_map_states``: {id: {``lane``, ``stop_point`` [3], ``state``: {``object_state``
  [T] of ``LANE_STATE_*`` or ``TRAFFIC_LIGHT_GREEN/YELLOW/RED/UNKNOWN`` strings, None where
  unobserved}}}.

Ids: track and map feature ids are the integers of their keys when every key is an
integer (true of WOMD); otherwise (nuPlan tokens, say) the position of the key in its dict.

**The 91-step window.** WOSAC scores 91-step scenes (1.1 s of history, current step 10,
8 s of future). A scene longer than 91 steps is cut to steps
``[window_start, window_start + 91)`` with current step 10 of the window;
``window_start`` is 0 unless given, and the environment variable
``MPS_OPT_SCENARIONET_WINDOW_START`` sets it for the command line (an integer, or
``full`` to keep the whole scene). A scene of at most 91 steps is kept whole, with the
file's ``current_time_index`` (10 when the file says 0 and the scene is long enough, as a
current step of 0 leaves no history). Timestamps start at 0 in the window. Tracks never
valid inside the window are dropped.

**Evaluated agents.** The file's ``tracks_to_predict`` are used when it names any (those
valid at the current step). Otherwise (as in 20-second training scenes) up to 8 tracks are
chosen by this rule: vehicles, pedestrians and cyclists other than the SDC, valid at every
step of the window, that move (their positions span at least 2 m over the window);
``objects_of_interest`` first, then the rest by distance to the SDC at the current step,
nearest first. With the SDC they form the evaluation agents of
:mod:`mps_opt.data.agents`, as the official ``submission_specs`` defines them.

**Other datasets.** nuPlan, nuScenes or AV2 scenes read, simulate and render like WOMD
ones; :func:`mps_opt.data.agents.wosac_mismatch` names the WOSAC assumptions (10 Hz, 91
steps) a scene breaks, and the metrics warn with it. No resampling is done.
"""

from __future__ import annotations

import codecs
import collections
import io
import os
import pickle
from pathlib import Path
from typing import Iterator

import numpy as np

from mps_opt.data.types import (
    Lane, ObjectType, Polyline, RoadMap, Scenario, SignalState, StopSign, Tracks,
    TrafficLights,
)
from mps_opt.errors import InputError

SUMMARY_FILE = "dataset_summary.pkl"
MAPPING_FILE = "dataset_mapping.pkl"
DATABASE_FILES = (SUMMARY_FILE, MAPPING_FILE)

WINDOW_STEPS = 91
WINDOW_CURRENT = 10
WINDOW_ENV = "MPS_OPT_SCENARIONET_WINDOW_START"
MAX_CHOSEN_EVAL = 8
MIN_MOVE_M = 2.0


def _numpy_reconstruct():
    # numpy 2 pickles name numpy._core, numpy 1 pickles numpy.core: serve both from
    # whichever this numpy has, so neither triggers a deprecation path.
    try:
        from numpy._core import multiarray
    except ImportError:  # numpy < 1.26
        from numpy.core import multiarray
    return multiarray._reconstruct, multiarray.scalar


_RECONSTRUCT, _SCALAR = _numpy_reconstruct()
_ALLOWED = {
    ("numpy", "ndarray"): np.ndarray,
    ("numpy", "dtype"): np.dtype,
    ("numpy.core.multiarray", "_reconstruct"): _RECONSTRUCT,
    ("numpy._core.multiarray", "_reconstruct"): _RECONSTRUCT,
    ("numpy.core.multiarray", "scalar"): _SCALAR,
    ("numpy._core.multiarray", "scalar"): _SCALAR,
    ("collections", "OrderedDict"): collections.OrderedDict,
    ("collections", "defaultdict"): collections.defaultdict,
    # Pickle protocols 0-2 have no bytes opcode and store bytes (numpy's array buffers
    # too) as codecs.encode(text, "latin1").
    ("_codecs", "encode"): codecs.encode,
    **{("builtins", t.__name__): t for t in (
        set, frozenset, complex, int, float, str, bytes, bytearray, list, dict, tuple, bool)},
}


class RestrictedUnpickler(pickle.Unpickler):
    """Unpickler that resolves only the globals plain containers and numpy arrays need.

    Anything else raises :class:`pickle.UnpicklingError` before the global is imported,
    so a hostile ``__reduce__`` never gets a callable to run.
    """

    def find_class(self, module: str, name: str):
        try:
            return _ALLOWED[(module, name)]
        except KeyError:
            raise pickle.UnpicklingError(
                f"pickle would construct {module}.{name}, refused (only plain containers "
                "and numpy arrays are allowed)") from None


def load_pickle(path: str | os.PathLike):
    """The object of one pickle file, read by :class:`RestrictedUnpickler`.

    Raises :class:`InputError` naming the file when it is missing, truncated, corrupt or
    would construct anything but containers and numpy arrays.
    """
    path = Path(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise InputError(path, "no such file") from None
    except IsADirectoryError:
        raise InputError(path, "is a directory, expected a ScenarioNet .pkl") from None
    except OSError as e:
        raise InputError(path, f"cannot read: {e.strerror}") from None
    if not data:
        raise InputError(path, "empty file, expected a ScenarioNet scenario pickle")
    try:
        return RestrictedUnpickler(io.BytesIO(data)).load()
    except pickle.UnpicklingError as e:
        msg = str(e)
        if "refused" in msg:
            raise InputError(path, msg) from None
        raise InputError(path, f"corrupt pickle ({msg})") from None
    except EOFError:
        raise InputError(path, "truncated pickle (ended before its STOP)") from None
    except Exception as e:  # malformed opcodes surface as many exception types
        raise InputError(path, f"corrupt pickle ({type(e).__name__}: {e})") from None


# --------------------------------------------------------------------------- database


def is_database(path: Path) -> bool:
    """Whether ``path`` is a ScenarioNet database folder or its summary file."""
    return (path.is_dir() and (path / SUMMARY_FILE).is_file()) or path.name == SUMMARY_FILE


def database_files(path: str | os.PathLike) -> list[Path]:
    """The scene files of a database (folder or ``dataset_summary.pkl``), in summary order.

    Each scene lives in ``<database>/<mapping[name]>/<name>`` (the database folder itself
    when the mapping is absent or does not name it).
    """
    path = Path(path)
    root = path.parent if path.name == SUMMARY_FILE else path
    summary = load_pickle(root / SUMMARY_FILE)
    if not isinstance(summary, dict):
        raise InputError(root / SUMMARY_FILE, "expected a dict of scene file names")
    mapping_path = root / MAPPING_FILE
    mapping = load_pickle(mapping_path) if mapping_path.exists() else {}
    if not isinstance(mapping, dict):
        raise InputError(mapping_path, "expected a dict of scene file name -> folder")
    out = []
    for name in summary:
        f = root / str(mapping.get(name, "")) / str(name)
        if not f.is_file():
            raise InputError(root / SUMMARY_FILE, f"names {name!r}, but {f} does not exist")
        out.append(f)
    if not out:
        raise InputError(root / SUMMARY_FILE, "the database lists no scenes")
    return out


# --------------------------------------------------------------------------- conversion

_TRACK_TYPES = {
    "VEHICLE": ObjectType.VEHICLE, "PEDESTRIAN": ObjectType.PEDESTRIAN,
    "CYCLIST": ObjectType.CYCLIST, "OTHER": ObjectType.OTHER, "UNSET": ObjectType.UNSET,
    "TRAFFIC_OBJECT": ObjectType.OTHER,
}
_LANE_TYPES = {"LANE_UNKNOWN": 0, "UNKNOWN": 0, "LANE_FREEWAY": 1,
               "LANE_SURFACE_STREET": 2, "LANE_BIKE_LANE": 3}
_ROAD_LINE_TYPES = {
    "UNKNOWN_LINE": 0, "ROAD_LINE_UNKNOWN": 0, "ROAD_LINE_BROKEN_SINGLE_WHITE": 1,
    "ROAD_LINE_SOLID_SINGLE_WHITE": 2, "ROAD_LINE_SOLID_DOUBLE_WHITE": 3,
    "ROAD_LINE_BROKEN_SINGLE_YELLOW": 4, "ROAD_LINE_BROKEN_DOUBLE_YELLOW": 5,
    "ROAD_LINE_SOLID_SINGLE_YELLOW": 6, "ROAD_LINE_SOLID_DOUBLE_YELLOW": 7,
    "ROAD_LINE_PASSING_DOUBLE_YELLOW": 8,
}
_ROAD_EDGE_TYPES = {"UNKNOWN": 0, "ROAD_EDGE_UNKNOWN": 0, "ROAD_EDGE_BOUNDARY": 1,
                    "ROAD_EDGE_MEDIAN": 2}
_LIGHT_ALIASES = {"TRAFFIC_LIGHT_GREEN": "GO", "TRAFFIC_LIGHT_YELLOW": "CAUTION",
                  "TRAFFIC_LIGHT_RED": "STOP", "TRAFFIC_LIGHT_UNKNOWN": "UNKNOWN"}
_LANE_KEYS = ("entry_lanes", "exit_lanes", "left_neighbor", "right_neighbor")
MPH_PER_KMH = 1.0 / 1.609344


def _id_map(keys) -> dict[str, int]:
    """str(key) -> int id: the key's integer when all keys are integers, else its index."""
    keys = [str(k) for k in keys]
    try:
        ids = [int(k) for k in keys]
    except ValueError:
        ids = list(range(len(keys)))
    return dict(zip(keys, ids))


def _array(path, where: str, value, shape_tail: tuple[int, ...] | None, T: int) -> np.ndarray:
    """``value`` as a float64 [T, *tail] array (a [T, 1] column counts as [T])."""
    try:
        a = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(path, f"{where}: not a numeric array") from None
    if shape_tail == () and a.ndim == 2 and a.shape[1] == 1:
        a = a[:, 0]
    if a.shape[:1] != (T,):
        raise InputError(path, f"{where}: {a.shape[0] if a.ndim else 'no'} steps, expected {T}")
    if shape_tail is not None and a.shape[1:] != shape_tail:
        raise InputError(path, f"{where}: shape {a.shape}, expected ({T}, {', '.join(map(str, shape_tail))})")
    return a


def _points(path, where: str, value) -> np.ndarray:
    """[P, 3] float64 points of a [P, 2] or [P, 3] polyline / polygon (z = 0 if 2-D)."""
    try:
        a = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(path, f"{where}: not a numeric point array") from None
    if a.size == 0:
        return np.zeros((0, 3))
    if a.ndim == 1 and a.shape[0] in (2, 3):
        a = a[None]
    if a.ndim != 2 or a.shape[1] not in (2, 3):
        raise InputError(path, f"{where}: points of shape {a.shape}, expected [P, 2] or [P, 3]")
    if a.shape[1] == 2:
        a = np.concatenate([a, np.zeros((len(a), 1))], axis=1)
    return a


def _wrap(angle: np.ndarray) -> np.ndarray:
    return (angle + np.pi) % (2 * np.pi) - np.pi


def _read_tracks(path, tracks: dict, T: int, ts: np.ndarray):
    """Per-track arrays [N, T] (dict of fields), valid [N, T], types [N], key list."""
    keys = list(tracks)
    N = len(keys)
    f = {k: np.zeros((N, T)) for k in Tracks.STATE_FIELDS}
    valid = np.zeros((N, T), dtype=bool)
    types = np.zeros(N, dtype=np.int8)
    for i, key in enumerate(keys):
        tr = tracks[key]
        where = f"tracks[{key!r}]"
        if not isinstance(tr, dict) or not isinstance(tr.get("state"), dict):
            raise InputError(path, f"{where} has no 'state' dict")
        st = tr["state"]
        for req in ("position", "heading"):
            if req not in st:
                raise InputError(path, f"{where}.state has no '{req}'")
        pos = _array(path, f"{where}.state.position", st["position"], None, T)
        if pos.ndim != 2 or pos.shape[1] not in (2, 3):
            raise InputError(path, f"{where}.state.position: shape {pos.shape}, expected [T, 2|3]")
        f["x"][i], f["y"][i] = pos[:, 0], pos[:, 1]
        if pos.shape[1] == 3:
            f["z"][i] = pos[:, 2]
        f["heading"][i] = _array(path, f"{where}.state.heading", st["heading"], (), T)
        if "velocity" in st:
            vel = _array(path, f"{where}.state.velocity", st["velocity"], (2,), T)
            f["vx"][i], f["vy"][i] = vel[:, 0], vel[:, 1]
        elif T > 1:
            f["vx"][i] = np.gradient(pos[:, 0], ts)
            f["vy"][i] = np.gradient(pos[:, 1], ts)
        for dim in ("length", "width", "height"):
            if dim in st:
                f[dim][i] = _array(path, f"{where}.state.{dim}", st[dim], (), T)
        valid[i] = (_array(path, f"{where}.state.valid", st["valid"], (), T) != 0
                    if "valid" in st else True)
        kind = str(tr.get("type", "UNSET")).upper().removeprefix("TYPE_")
        types[i] = int(_TRACK_TYPES.get(kind, ObjectType.OTHER))
    # Non-finite values mark unobserved steps; invalid entries hold zeros (types.py).
    for k in ("x", "y", "heading"):
        valid &= np.isfinite(f[k])
    f = {k: np.where(valid, np.nan_to_num(v), 0.0) for k, v in f.items()}
    f["heading"] = _wrap(f["heading"])
    return f, valid, types, keys


def _ref_ids(values, ids: dict[str, int]) -> tuple[int, ...]:
    """Feature references (ints, strings or neighbour dicts) -> known int ids, in order."""
    out = []
    for v in values if isinstance(values, (list, tuple, np.ndarray)) else ():
        key = str(v.get("feature_id", v.get("id"))) if isinstance(v, dict) else str(v)
        if key in ids:
            out.append(ids[key])
    return tuple(out)


def _read_map(path, features: dict) -> tuple[RoadMap, dict[str, int]]:
    ids = _id_map(features)
    groups: dict[str, list] = {k: [] for k in (
        "lanes", "road_lines", "road_edges", "crosswalks", "stop_signs", "speed_bumps",
        "driveways")}
    for key, feat in features.items():
        where = f"map_features[{key!r}]"
        if not isinstance(feat, dict):
            raise InputError(path, f"{where} is not a dict")
        fid = ids[str(key)]
        kind = str(feat.get("type", "")).upper()
        geometry = feat.get("polyline", feat.get("polygon"))
        is_lane = (kind.startswith("LANE_") and not kind.startswith("LANE_STATE")) or (
            kind == "UNKNOWN" and any(k in feat for k in _LANE_KEYS))
        if is_lane:
            if geometry is None:
                raise InputError(path, f"{where}: lane without a 'polyline'")
            mph = feat.get("speed_limit_mph")
            if mph is None and feat.get("speed_limit_kmh") is not None:
                mph = float(feat["speed_limit_kmh"]) * MPH_PER_KMH
            groups["lanes"].append(Lane(
                id=fid, points=_points(path, where, geometry),
                lane_type=_LANE_TYPES.get(kind, 0),
                speed_limit_mph=float(mph or 0.0),
                interpolating=bool(feat.get("interpolating", False)),
                entry_lanes=_ref_ids(feat.get("entry_lanes"), ids),
                exit_lanes=_ref_ids(feat.get("exit_lanes"), ids),
                left_neighbors=_ref_ids(feat.get("left_neighbor"), ids),
                right_neighbors=_ref_ids(feat.get("right_neighbor"), ids),
            ))
        elif kind == "STOP_SIGN":
            pos = _points(path, f"{where}.position", feat.get("position", np.zeros(3)))
            lanes = feat.get("lane", ())
            lanes = lanes if isinstance(lanes, (list, tuple, np.ndarray)) else [lanes]
            groups["stop_signs"].append(StopSign(
                id=fid, position=pos[0] if len(pos) else np.zeros(3),
                lanes=_ref_ids(lanes, ids)))
        elif geometry is None:
            continue  # a feature without geometry carries nothing the map uses
        elif kind in _ROAD_LINE_TYPES or kind.startswith("ROAD_LINE"):
            groups["road_lines"].append(Polyline(
                fid, _points(path, where, geometry), _ROAD_LINE_TYPES.get(kind, 0)))
        elif kind in _ROAD_EDGE_TYPES or kind.startswith("ROAD_EDGE"):
            groups["road_edges"].append(Polyline(
                fid, _points(path, where, geometry), _ROAD_EDGE_TYPES.get(kind, 0)))
        elif kind in ("CROSSWALK", "SPEED_BUMP", "DRIVEWAY"):
            group = {"CROSSWALK": "crosswalks", "SPEED_BUMP": "speed_bumps",
                     "DRIVEWAY": "driveways"}[kind]
            groups[group].append(Polyline(fid, _points(path, where, geometry)))
    return RoadMap(**{k: tuple(v) for k, v in groups.items()}), ids


def _signal(path, where: str, value) -> tuple[int, bool]:
    """(SignalState, observed) of one step's light state string (None = unobserved)."""
    if value is None:
        return 0, False
    name = str(value).upper()
    name = _LIGHT_ALIASES.get(name, name.removeprefix("LANE_STATE_"))
    try:
        return int(SignalState[name]), True
    except KeyError:
        raise InputError(path, f"{where}: unknown traffic light state {value!r}") from None


def _read_lights(path, states: dict, T: int, lane_ids: dict[str, int]) -> TrafficLights:
    L = len(states)
    lane_id = np.zeros((T, L), dtype=np.int64)
    state = np.zeros((T, L), dtype=np.int8)
    stop = np.zeros((T, L, 3))
    valid = np.zeros((T, L), dtype=bool)
    for k, (key, light) in enumerate(states.items()):
        where = f"dynamic_map_states[{key!r}]"
        if not isinstance(light, dict) or not isinstance(light.get("state"), dict):
            raise InputError(path, f"{where} has no 'state' dict")
        seq = light["state"].get("object_state")
        if seq is None or len(seq) != T:
            raise InputError(path, f"{where}.state.object_state: expected {T} steps")
        lane = str(light.get("lane", key) if light.get("lane") is not None else key)
        lane_id[:, k] = lane_ids.get(lane, _id_map([lane])[lane])
        pts = _points(path, f"{where}.stop_point", light.get("stop_point", np.zeros(3)))
        stop[:, k] = pts[0] if len(pts) else 0.0
        for t, v in enumerate(seq):
            state[t, k], valid[t, k] = _signal(path, where, v)
    lane_id[~valid] = 0
    stop[~valid] = 0.0
    return TrafficLights(lane_id, state, stop, valid)


def _packed(lights: TrafficLights, win: slice) -> TrafficLights:
    """The window's steps of ``lights``, each step's observed lanes moved to the front and
    the padding cut to the most lanes observed at one step (as types.TrafficLights says)."""
    valid = lights.valid[win]
    order = np.argsort(~valid, axis=1, kind="stable")  # observed first, file order kept
    width = int(valid.sum(axis=1).max(initial=0))
    order = order[:, :width]

    def take(a):
        return np.take_along_axis(a, order.reshape(order.shape + (1,) * (a.ndim - 2)), axis=1)

    return TrafficLights(take(lights.lane_id[win]), take(lights.state[win]),
                         take(lights.stop_point[win]), take(valid))


def _window(T: int, meta_current: int, start: int | None | str, path
            ) -> tuple[int, int, int]:
    """(first step, step count, current step within the window); see the module doc."""
    if start is None and T > WINDOW_STEPS:
        start = 0
    if start is None or start == "full":
        cur = meta_current if meta_current > 0 or T <= WINDOW_CURRENT else WINDOW_CURRENT
        return 0, T, min(cur, T - 1)
    if not 0 <= start <= T - WINDOW_STEPS:
        raise InputError(path, f"window start {start} leaves no {WINDOW_STEPS}-step window "
                               f"in a {T}-step scene (0..{max(T - WINDOW_STEPS, 0)} fit)")
    return start, WINDOW_STEPS, WINDOW_CURRENT


def choose_eval_tracks(xy: np.ndarray, valid: np.ndarray, types: np.ndarray, sdc: int,
                       current: int, preferred: np.ndarray,
                       limit: int = MAX_CHOSEN_EVAL) -> np.ndarray:
    """Track indices to evaluate when the file names none (the module doc's rule).

    xy: [N, T, 2] (m); valid: [N, T]; types: [N] ObjectType; preferred: [N] bool
    (objects of interest, taken first). Returns up to ``limit`` indices, int64.
    """
    agent_type = np.isin(types, [ObjectType.VEHICLE, ObjectType.PEDESTRIAN, ObjectType.CYCLIST])
    span = np.linalg.norm(xy.max(axis=1) - xy.min(axis=1), axis=-1)  # [N] m (all valid)
    ok = agent_type & valid.all(axis=1) & (span >= MIN_MOVE_M)
    ok[sdc] = False
    dist = np.linalg.norm(xy[:, current] - xy[sdc, current], axis=-1)
    cand = np.flatnonzero(ok)
    order = np.lexsort((dist[cand], ~preferred[cand]))  # preferred first, then nearest
    return cand[order][:limit].astype(np.int64)


def scenario_from_description(desc, source: str | os.PathLike = "",
                              window_start: int | None | str = None) -> Scenario:
    """Map one ``ScenarioDescription`` dict onto a :class:`Scenario` (see the module doc).

    window_start: first step of a 91-step window; None keeps scenes of up to 91 steps
    whole and cuts longer ones from step 0; "full" keeps every scene whole.
    """
    path = source
    if not isinstance(desc, dict):
        raise InputError(path, f"expected a ScenarioDescription dict, got {type(desc).__name__}")
    missing = [k for k in ("tracks", "map_features", "metadata") if not isinstance(desc.get(k), dict)]
    if missing:
        raise InputError(path, f"not a ScenarioNet scenario: no {', '.join(missing)} dict")
    meta, tracks = desc["metadata"], desc["tracks"]
    if not tracks:
        raise InputError(path, "the scenario has no tracks")
    first = next(iter(tracks.values()))
    try:
        T = int(desc.get("length") or len(first["state"]["position"]))
    except (KeyError, TypeError):
        raise InputError(path, "cannot tell the scene length (no 'length' and no track "
                               "positions)") from None
    ts = meta.get("ts")
    ts = (_array(path, "metadata.ts", ts, (), T) if ts is not None
          else np.arange(T) * 0.1)
    f, valid, types, keys = _read_tracks(path, tracks, T, ts)
    track_ids = _id_map(keys)

    sdc_key = str(meta.get("sdc_id", ""))
    if sdc_key not in track_ids:
        raise InputError(path, f"metadata.sdc_id {sdc_key!r} is not a key of 'tracks'")
    road_map, feature_ids = _read_map(path, desc["map_features"])
    dyn = desc.get("dynamic_map_states") or {}
    if not isinstance(dyn, dict):
        raise InputError(path, "'dynamic_map_states' is not a dict")
    lights = _read_lights(path, dyn, T, feature_ids)

    start, steps, cur = _window(T, int(meta.get("current_time_index", 0) or 0), window_start, path)
    win = slice(start, start + steps)
    keep = valid[:, win].any(axis=1)
    keep[keys.index(sdc_key)] = True
    index = np.flatnonzero(keep)
    kept_keys = [keys[i] for i in index]
    f = {k: v[index, win] for k, v in f.items()}
    valid = valid[index, win]
    types = types[index]
    sdc = kept_keys.index(sdc_key)
    if not valid[sdc, cur]:
        raise InputError(path, f"the SDC (track {sdc_key!r}) is not valid at the current step "
                               f"{start + cur}")
    position = {k: i for i, k in enumerate(kept_keys)}

    def track_indices(values) -> list[int]:
        return [position[str(v)] for v in values if str(v) in position]

    ttp_raw = meta.get("tracks_to_predict") or {}
    difficulty = {}
    if isinstance(ttp_raw, dict):
        for key, entry in ttp_raw.items():
            tid = str(entry.get("track_id", key)) if isinstance(entry, dict) else str(key)
            difficulty[tid] = int(entry.get("difficulty", 0)) if isinstance(entry, dict) else 0
    else:
        difficulty = {str(v): 0 for v in ttp_raw}
    ttp = [i for i in track_indices(difficulty) if valid[i, cur] and i != sdc]
    ooi = meta.get("objects_of_interest") or []
    ooi_idx = track_indices(ooi)
    diff = [difficulty[kept_keys[i]] for i in ttp]
    if not ttp:
        preferred = np.zeros(len(index), dtype=bool)
        preferred[ooi_idx] = True
        xy = np.stack([f["x"], f["y"]], axis=-1)
        ttp = choose_eval_tracks(xy, valid, types, sdc, cur, preferred).tolist()
        diff = [0] * len(ttp)
    object_id = np.array([track_ids[k] for k in kept_keys], dtype=np.int64)

    tl = _packed(lights, win)
    scenario_id = str(meta.get("scenario_id") or desc.get("id") or Path(str(source)).stem)
    return Scenario(
        scenario_id=scenario_id,
        timestamps=ts[win] - ts[start],
        current_time_index=cur,
        tracks=Tracks(**f, valid=valid, object_id=object_id, object_type=types),
        road_map=road_map,
        traffic_lights=tl,
        sdc_index=sdc,
        tracks_to_predict=np.array(ttp, dtype=np.int64),
        tracks_to_predict_difficulty=np.array(diff, dtype=np.int64),
        objects_of_interest=np.array([track_ids[kept_keys[i]] for i in ooi_idx], np.int64),
        source=str(source),
    )


def window_start_from_env() -> int | None | str:
    """The window start the environment asks for: an int, "full", or None (default)."""
    raw = os.environ.get(WINDOW_ENV, "").strip().lower()
    if not raw:
        return None
    if raw == "full":
        return "full"
    try:
        return int(raw)
    except ValueError:
        raise InputError(WINDOW_ENV, f"expected an integer step or 'full', got {raw!r}") from None


def load_scenarionet(path: str | os.PathLike, window_start: int | None | str = "env") -> Scenario:
    """Read one ScenarioNet scene pickle (see the module doc).

    window_start: first step of the 91-step window; "full" keeps the whole scene; None
    applies the default (cut scenes longer than 91 steps from step 0); "env" (default)
    reads :data:`WINDOW_ENV`, falling back to None.
    """
    path = Path(path)
    if window_start == "env":
        window_start = window_start_from_env()
    return scenario_from_description(load_pickle(path), source=path, window_start=window_start)


def iter_scenarionet(path: str | os.PathLike) -> Iterator[Scenario]:
    """Every scene of a pickle file, or of a database named by its summary file."""
    path = Path(path)
    files = database_files(path) if path.name == SUMMARY_FILE else [path]
    for f in files:
        yield load_scenarionet(f)
