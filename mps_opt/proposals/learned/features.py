"""Agent-centric inputs of the learned proposal model (numpy only, no torch).

For each agent (focal) of each rollout, in the focal agent's frame at "now" (origin at
its position, x axis along its heading):

- agent: [B, H, C_AGENT] its last H history steps: x, y (/ POS_SCALE), vx, vy
  (/ VEL_SCALE), cos and sin of the relative heading, valid, type one-hot (vehicle,
  pedestrian, cyclist), length and width (/ 5 m).
- neighbors: the NB nearest other agents at "now" in the same rollout, as indices into
  the B rows of ``agent`` (each neighbor is encoded once, in its own frame):
  neighbor_index [B, NB], neighbor_pose [B, NB, 6] (its position / POS_SCALE, cos and sin
  of its heading, velocity / VEL_SCALE, in the focal frame), neighbor_valid [B, NB].
- map: the NM map chunks (polylines of P points, 1 m apart) whose centers are nearest.
  Each chunk is described once per scenario in its own frame (origin at its center, x
  along its direction): ``chunk_inputs`` [C, P, C_CHUNK] = x, y (/ CHUNK_SCALE), unit
  direction, type one-hot (lane, road line, road edge, crosswalk, other). Per focal agent:
  map_chunk [B, NM] (chunk indices), map_pose [B, NM, 4] (chunk center x, y / POS_SCALE
  and cos, sin of the chunk direction, in the focal frame), map_light [B, NM, 3]
  (traffic-light state of a lane chunk at "now": red, yellow, green), map_valid [B, NM].
  So the model encodes every chunk once per call, not once per agent.
- *_valid masks of the same leading shapes.

B = K * N (rollout-major). The map chunks of a scenario are built once and cached.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from mps_opt.data.types import ObjectType, RoadMap, Scenario, SignalState
from mps_opt.scene import SceneHistory

POS_SCALE = 20.0
VEL_SCALE = 10.0
C_AGENT = 12
C_CHUNK = 9
CHUNK_SCALE = 5.0
MAP_TYPES = ("lane", "road_line", "road_edge", "crosswalk", "other")
_RED = (int(SignalState.STOP), int(SignalState.ARROW_STOP), int(SignalState.FLASHING_STOP))
_YELLOW = (int(SignalState.CAUTION), int(SignalState.ARROW_CAUTION),
           int(SignalState.FLASHING_CAUTION))
_GREEN = (int(SignalState.GO), int(SignalState.ARROW_GO))


@dataclass(frozen=True)
class FeatureConfig:
    history_steps: int = 11
    num_neighbors: int = 8
    num_map: int = 32
    points_per_polyline: int = 10
    point_spacing: float = 1.0  # m


@dataclass(frozen=True)
class MapChunks:
    """Map polylines cut into chunks. xy, direction: [C, P, 2]; valid: [C, P];
    kind: [C] index into MAP_TYPES; lane_id: [C] (-1 when not a lane); center: [C, 2];
    heading: [C] direction of the chunk (first to last valid point; 0 for a point);
    inputs: [C, P, C_CHUNK] float32 chunk-frame features (see the module docstring)."""

    xy: np.ndarray
    direction: np.ndarray
    valid: np.ndarray
    kind: np.ndarray
    lane_id: np.ndarray
    center: np.ndarray
    heading: np.ndarray
    inputs: np.ndarray
    tree: cKDTree | None


_cache: "OrderedDict[tuple, tuple[RoadMap, MapChunks]]" = OrderedDict()
_lock = threading.Lock()


def _chunks_of(points: np.ndarray, closed: bool, P: int, spacing: float):
    pts = np.asarray(points, dtype=np.float64)[:, :2]
    if closed and len(pts) > 2:
        pts = np.concatenate([pts, pts[:1]])
    if len(pts) == 0:
        return []
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
    if s[-1] < 1e-6:
        q = np.zeros(1)
        res = pts[:1]
    else:
        q = np.arange(0.0, s[-1] + 1e-9, spacing)
        if s[-1] - q[-1] > 1e-3:
            q = np.append(q, s[-1])
        res = np.stack([np.interp(q, s, pts[:, 0]), np.interp(q, s, pts[:, 1])], -1)
    out = []
    step = P - 1  # consecutive chunks share an end point
    for a in range(0, max(len(res) - 1, 1), step):
        out.append(res[a:a + P])
    return out


def build_map_chunks(road_map: RoadMap, cfg: FeatureConfig = FeatureConfig()) -> MapChunks:
    P = cfg.points_per_polyline
    groups = [
        (0, [(ln.points, False, ln.id) for ln in road_map.lanes]),
        (1, [(pl.points, False, -1) for pl in road_map.road_lines]),
        (2, [(pl.points, False, -1) for pl in road_map.road_edges]),
        (3, [(pl.points, True, -1) for pl in road_map.crosswalks]),
        (4, [(pl.points, True, -1) for pl in road_map.speed_bumps]
            + [(pl.points, True, -1) for pl in road_map.driveways]
            + [(np.asarray(st.position)[None], False, -1) for st in road_map.stop_signs]),
    ]
    xy, valid, kind, lane_id = [], [], [], []
    for k, items in groups:
        for pts, closed, lid in items:
            for ch in _chunks_of(pts, closed, P, cfg.point_spacing):
                buf = np.zeros((P, 2))
                buf[:len(ch)] = ch
                v = np.zeros(P, dtype=bool)
                v[:len(ch)] = True
                xy.append(buf)
                valid.append(v)
                kind.append(k)
                lane_id.append(lid)
    if not xy:
        z = np.zeros((0, P, 2))
        return MapChunks(z, z, np.zeros((0, P), bool), np.zeros(0, np.int64),
                         np.zeros(0, np.int64), np.zeros((0, 2)), np.zeros(0),
                         np.zeros((0, P, C_CHUNK), np.float32), None)
    xy, valid = np.stack(xy), np.stack(valid)
    d = np.diff(xy, axis=1, append=xy[:, -1:])
    d[:, -1] = d[:, -2] if P > 1 else 0.0
    # The last valid point of a chunk takes its predecessor's direction.
    nvalid = valid.sum(1)
    last = np.maximum(nvalid - 1, 0)
    prev = np.maximum(nvalid - 2, 0)
    rows = np.arange(len(xy))
    d[rows, last] = d[rows, prev]
    n = np.linalg.norm(d, axis=-1, keepdims=True)
    direction = np.where(n > 1e-9, d / np.maximum(n, 1e-9), 0.0) * valid[..., None]
    center = (xy * valid[..., None]).sum(1) / np.maximum(nvalid, 1)[:, None]
    span = xy[rows, last] - xy[:, 0]
    heading = np.arctan2(span[:, 1], span[:, 0])
    c, s = np.cos(heading)[:, None], np.sin(heading)[:, None]
    local = _rotate(xy - center[:, None], c, s) / CHUNK_SCALE
    ldir = _rotate(direction, c, s)
    kind = np.asarray(kind)
    inputs = np.concatenate([local, ldir, np.broadcast_to(
        np.eye(len(MAP_TYPES))[kind][:, None], (len(xy), P, len(MAP_TYPES)))], -1)
    inputs = (inputs * valid[..., None]).astype(np.float32)
    return MapChunks(xy=xy, direction=direction, valid=valid, kind=kind,
                     lane_id=np.asarray(lane_id, dtype=np.int64), center=center,
                     heading=heading, inputs=inputs, tree=cKDTree(center))


def map_chunks(scenario: Scenario, cfg: FeatureConfig = FeatureConfig()) -> MapChunks:
    """Cached :func:`build_map_chunks` of a scenario (LRU of 8, checks map identity)."""
    key = (scenario.scenario_id, scenario.source, id(scenario.road_map), cfg)
    with _lock:
        hit = _cache.get(key)
        if hit is not None and hit[0] is scenario.road_map:
            _cache.move_to_end(key)
            return hit[1]
    built = build_map_chunks(scenario.road_map, cfg)
    with _lock:
        _cache[key] = (scenario.road_map, built)
        while len(_cache) > 8:
            _cache.popitem(last=False)
    return built


def _rotate(v: np.ndarray, c: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Rotate v [..., 2] by -angle given cos c and sin s broadcastable to v[..., 0]."""
    return np.stack([c * v[..., 0] + s * v[..., 1], -s * v[..., 0] + c * v[..., 1]], -1)


def _agent_channels(xy, vel, heading, valid, c, s, origin, h0, type_oh, size):
    """Channels [..., H, C_AGENT] of histories xy [..., H, 2] in frames (origin, h0)."""
    lxy = _rotate(xy - origin[..., None, :], c[..., None], s[..., None]) / POS_SCALE
    lv = _rotate(vel, c[..., None], s[..., None]) / VEL_SCALE
    rh = heading - h0[..., None]
    H = xy.shape[-2]
    feats = np.concatenate([
        lxy, lv, np.cos(rh)[..., None], np.sin(rh)[..., None], valid[..., None],
        np.broadcast_to(type_oh[..., None, :], lxy.shape[:-1] + (3,)),
        np.broadcast_to(size[..., None, :], lxy.shape[:-1] + (2,)),
    ], -1)
    assert feats.shape[-2] == H
    return feats * valid[..., None]


def build_features(history: SceneHistory, cfg: FeatureConfig = FeatureConfig()) -> dict:
    """Model inputs for all K * N agents (see the module docstring), float32, plus
    ``origin`` [K, N, 2] and ``heading`` [K, N] of the frames (float64)."""
    K, N = history.num_rollouts, history.num_agents
    H = cfg.history_steps
    take = min(H, history.xy.shape[2])
    pad = H - take

    def last(a, fill=0.0):
        a = a[:, :, -take:]
        if pad:
            widths = [(0, 0), (0, 0), (pad, 0)] + [(0, 0)] * (a.ndim - 3)
            a = np.pad(a, widths, constant_values=fill)
        return a

    xy, vel = last(history.xy), last(history.velocity)
    hd, valid = last(history.heading), last(history.valid, False).astype(bool)
    origin = history.xy[:, :, -1]
    h0 = history.heading[:, :, -1]
    c, s = np.cos(h0), np.sin(h0)
    types = np.asarray(history.agent_type)
    type_oh = np.stack([types == int(ObjectType.VEHICLE), types == int(ObjectType.PEDESTRIAN),
                        types == int(ObjectType.CYCLIST)], -1).astype(np.float64)  # [N, 3]
    size = np.stack([history.length, history.width], -1) / 5.0                      # [N, 2]

    agent = _agent_channels(xy, vel, hd, valid, c, s, origin, h0, type_oh[None], size[None])

    # Nearest neighbors at "now" within the same rollout.
    NB = cfg.num_neighbors
    d = np.linalg.norm(origin[:, :, None] - origin[:, None], axis=-1)      # [K, N, N]
    d[:, np.arange(N), np.arange(N)] = np.inf
    nb_count = min(NB, N - 1)
    nb_index = np.zeros((K, N, NB), dtype=np.int64)
    nb_pose = np.zeros((K, N, NB, 6))
    nb_valid = np.zeros((K, N, NB), dtype=bool)
    if nb_count > 0:
        nb = np.argsort(d, axis=-1)[:, :, :nb_count]                       # [K, N, nb]
        kidx = np.arange(K)[:, None, None]
        cc, ss = c[..., None], s[..., None]
        rel = _rotate(origin[kidx, nb] - origin[:, :, None], cc, ss) / POS_SCALE
        rv = _rotate(history.velocity[:, :, -1][kidx, nb], cc, ss) / VEL_SCALE
        rh = h0[kidx, nb] - h0[..., None]
        nb_index[:, :, :nb_count] = kidx * N + nb
        nb_pose[:, :, :nb_count] = np.concatenate(
            [rel, np.cos(rh)[..., None], np.sin(rh)[..., None], rv], -1)
        nb_valid[:, :, :nb_count] = True

    # Nearest map chunks: indices, poses in the focal frame, light states.
    ch = map_chunks(history.scenario, cfg)
    NM = cfg.num_map
    B = K * N
    m_idx = np.zeros((B, NM), dtype=np.int64)
    m_valid = np.zeros((B, NM), dtype=bool)
    m_pose = np.zeros((B, NM, 4))
    m_light = np.zeros((B, NM, 3))
    if ch.tree is not None:
        kq = min(NM, len(ch.center))
        _, ci = ch.tree.query(origin.reshape(-1, 2), k=kq)
        ci = ci.reshape(B, kq)
        cc, ss = c.reshape(-1)[:, None], s.reshape(-1)[:, None]
        rel = _rotate(ch.center[ci] - origin.reshape(-1, 2)[:, None], cc, ss) / POS_SCALE
        rh = ch.heading[ci] - h0.reshape(-1)[:, None]
        m_idx[:, :kq] = ci
        m_valid[:, :kq] = True
        m_pose[:, :kq] = np.concatenate([rel, np.cos(rh)[..., None], np.sin(rh)[..., None]], -1)
        m_light[:, :kq] = _light_state(history, ch.lane_id)[ci]
    f32 = np.float32
    return {
        "agent": agent.reshape(B, H, C_AGENT).astype(f32),
        "agent_valid": valid.reshape(B, H),
        "neighbor_index": nb_index.reshape(B, NB),
        "neighbor_pose": nb_pose.reshape(B, NB, 6).astype(f32),
        "neighbor_valid": nb_valid.reshape(B, NB),
        "map_chunk": m_idx,
        "map_pose": m_pose.astype(f32),
        "map_light": m_light.astype(f32),
        "map_valid": m_valid,
        "chunk_inputs": ch.inputs,
        "chunk_valid": ch.valid,
        "origin": origin,
        "heading": h0,
    }


def _light_state(history: SceneHistory, lane_id: np.ndarray) -> np.ndarray:
    """[C, 3] red / yellow / green one-hot of each chunk's lane at history.step."""
    out = np.zeros((len(lane_id), 3))
    tl = history.scenario.traffic_lights
    if tl.state.shape[1] == 0 or history.step >= tl.state.shape[0]:
        return out
    ok = tl.valid[history.step]
    ids, st = tl.lane_id[history.step][ok], tl.state[history.step][ok].astype(int)
    if not len(ids):
        return out
    order = np.argsort(ids)
    ids, st = ids[order], st[order]
    pos = np.clip(np.searchsorted(ids, lane_id), 0, len(ids) - 1)
    hit = (ids[pos] == lane_id) & (lane_id >= 0)
    state = np.where(hit, st[pos], -1)
    out[:, 0] = np.isin(state, _RED)
    out[:, 1] = np.isin(state, _YELLOW)
    out[:, 2] = np.isin(state, _GREEN)
    return out


def to_local(xy: np.ndarray, origin: np.ndarray, heading: np.ndarray) -> np.ndarray:
    """World points xy [B, ..., 2] into frames origin [B, 2], heading [B] (m)."""
    extra = xy.ndim - 2
    o = origin.reshape(origin.shape[:1] + (1,) * extra + (2,))
    c = np.cos(heading).reshape(heading.shape[:1] + (1,) * extra)
    s = np.sin(heading).reshape(heading.shape[:1] + (1,) * extra)
    return _rotate(xy - o, c, s)


def to_world(local: np.ndarray, origin: np.ndarray, heading: np.ndarray) -> np.ndarray:
    """Inverse of :func:`to_local`."""
    extra = local.ndim - 2
    o = origin.reshape(origin.shape[:1] + (1,) * extra + (2,))
    c = np.cos(heading).reshape(heading.shape[:1] + (1,) * extra)
    s = np.sin(heading).reshape(heading.shape[:1] + (1,) * extra)
    return np.stack([c * local[..., 0] - s * local[..., 1],
                     s * local[..., 0] + c * local[..., 1]], -1) + o
