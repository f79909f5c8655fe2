"""Per-scenario map structures shared by the proposal models, built once and cached.

:func:`map_index` returns a :class:`MapIndex` for a scenario: lane polylines with arc
length and unit tangents, a KD-tree over all lane points, lane successors as indices,
the road-edge segments of the shared index (:mod:`mps_opt.map.road_edges`) for the
off-road test, and a cache of successor routes. The index is cached with the road map
(:func:`~mps_opt.map.road_edges.per_map`), so no other map ever gets a stale entry.

All positions are meters in the scenario's world frame (x, y only).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from mps_opt.data.types import RoadMap, Scenario
from mps_opt.map.road_edges import EdgeSegments, edge_segments, per_map

MPH_TO_MPS = 0.44704
GRID_STEP = 0.5  # m, arc-length spacing of Route.grid


@dataclass(frozen=True)
class Route:
    """A sequence of lanes followed end to end.

    lanes: lane indices (not ids). points: [P, 2] (m). s: [P] arc length from the start
    of the first lane (m), strictly increasing. stop_sign_s: arc lengths of the stop signs
    that control a lane of the route. lane_start_s: [len(lanes)] arc length where each
    lane begins. grid: [Q, 2] the route resampled at arc lengths ``k * GRID_STEP``,
    k = 0..Q-1 (the last point may lie past the end, straight along the last tangent),
    so the point at arc length s is found without a search. end_tangent: [2] unit.
    """

    lanes: tuple[int, ...]
    points: np.ndarray
    s: np.ndarray
    lane_start_s: np.ndarray
    stop_sign_s: np.ndarray
    grid: np.ndarray
    end_tangent: np.ndarray

    @property
    def length(self) -> float:
        return float(self.s[-1])


@dataclass
class MapIndex:
    """Lane and road-edge lookup structures of one road map (see module docstring)."""

    road_map: RoadMap
    lane_ids: np.ndarray                 # [L] int64
    lane_id_to_index: dict[int, int]
    lane_points: list[np.ndarray]        # L x [P_l, 2]
    lane_s: list[np.ndarray]             # L x [P_l] arc length (m)
    lane_length: np.ndarray              # [L] (m)
    lane_speed_limit: np.ndarray         # [L] (m/s), 0 when unknown
    lane_type: np.ndarray                # [L]
    lane_exits: list[tuple[int, ...]]    # L x successor lane indices
    pt_xy: np.ndarray                    # [Ptot, 2] every lane point
    pt_lane: np.ndarray                  # [Ptot] lane index of each point
    pt_s: np.ndarray                     # [Ptot] arc length along its lane
    pt_tangent: np.ndarray               # [Ptot, 2] unit tangent
    lane_tree: cKDTree | None
    stop_signs_by_lane: dict[int, list[np.ndarray]]  # lane index -> stop sign xy
    edges: EdgeSegments                  # road-edge segments (the shared index)
    routes: list[Route] = field(default_factory=list)
    stop_projection: dict[tuple, float] = field(default_factory=dict)  # (route, x, y) -> s
    _route_of_lanes: dict[tuple[int, ...], int] = field(default_factory=dict)
    _routes_from: dict[tuple[int, int], tuple[int, ...]] = field(default_factory=dict)

    # ----------------------------------------------------------------- routes
    def routes_from(self, lane: int, distance: float, max_routes: int = 6,
                    max_depth: int = 8) -> tuple[int, ...]:
        """Route indices starting at ``lane`` that cover ``distance`` m from the lane's
        start (or end at a dead end / the depth limit). Depth-first over ``exit_lanes``
        in map order, at most ``max_routes``; cached per 20 m of distance."""
        bucket = int(np.ceil(max(distance, 1.0) / 20.0))
        key = (lane, bucket)
        hit = self._routes_from.get(key)
        if hit is not None:
            return hit
        need = bucket * 20.0
        found: list[tuple[int, ...]] = []
        stack: list[tuple[tuple[int, ...], float]] = [((lane,), float(self.lane_length[lane]))]
        while stack and len(found) < max_routes:
            seq, covered = stack.pop()
            exits = [e for e in self.lane_exits[seq[-1]] if e not in seq]
            if covered >= need or not exits or len(seq) >= max_depth:
                found.append(seq)
                continue
            # Reversed so that the first exit is explored first (map order).
            for e in reversed(exits):
                stack.append((seq + (e,), covered + float(self.lane_length[e])))
        out = tuple(self._route_index(seq) for seq in found)
        self._routes_from[key] = out
        return out

    def _route_index(self, lanes: tuple[int, ...]) -> int:
        idx = self._route_of_lanes.get(lanes)
        if idx is not None:
            return idx
        pts = [self.lane_points[lanes[0]]]
        starts = [0.0]
        for ln in lanes[1:]:
            p = self.lane_points[ln]
            # Successive lanes share their junction point: drop the duplicate.
            if np.hypot(*(p[0] - pts[-1][-1])) < 1e-3:
                p = p[1:]
            starts.append(float(_arc(np.concatenate(pts))[-1]) if len(p) else starts[-1])
            if len(p):
                pts.append(p)
        xy = np.concatenate(pts)
        s = _arc(xy)
        keep = np.concatenate([[True], np.diff(s) > 1e-6])
        xy, s = xy[keep], s[keep]
        if len(xy) == 1:  # degenerate lane: give it a tiny extent along +x
            xy = np.concatenate([xy, xy + [[1e-3, 0.0]]])
            s = np.array([0.0, 1e-3])
        stop_s = []
        for ln, s0 in zip(lanes, starts):
            for pos in self.stop_signs_by_lane.get(ln, ()):
                stop_s.append(_project_s(xy, s, pos))
        tan = xy[-1] - xy[-2]
        tan = tan / max(float(np.linalg.norm(tan)), 1e-9)
        q = np.arange(int(np.ceil(s[-1] / GRID_STEP)) + 1) * GRID_STEP
        grid = np.stack([np.interp(q, s, xy[:, 0]), np.interp(q, s, xy[:, 1])], -1)
        grid = grid + np.maximum(q - s[-1], 0.0)[:, None] * tan
        if len(grid) < 2:
            grid = np.concatenate([grid, grid[-1:] + GRID_STEP * tan])
        route = Route(lanes=lanes, points=xy, s=s, lane_start_s=np.asarray(starts),
                      stop_sign_s=np.asarray(sorted(stop_s), dtype=np.float64),
                      grid=grid, end_tangent=tan)
        self.routes.append(route)
        self._route_of_lanes[lanes] = len(self.routes) - 1
        return len(self.routes) - 1

    # ---------------------------------------------------------------- offroad
    def offroad(self, xy: np.ndarray) -> np.ndarray:
        """[...] bool: off the road side of the nearest road-edge segment (see
        :meth:`mps_opt.map.road_edges.EdgeSegments.offroad`)."""
        return self.edges.offroad(xy)


def _arc(xy: np.ndarray) -> np.ndarray:
    if len(xy) == 0:
        return np.zeros(0)
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])


def _project_s(xy: np.ndarray, s: np.ndarray, p: np.ndarray) -> float:
    """Arc length of the projection of point p [2] onto polyline (xy, s)."""
    a, b = xy[:-1], xy[1:]
    ab = b - a
    t = np.clip(((p - a) * ab).sum(-1) / np.maximum((ab * ab).sum(-1), 1e-12), 0, 1)
    d = np.linalg.norm(a + ab * t[:, None] - p, axis=1)
    k = int(np.argmin(d))
    return float(s[k] + t[k] * (s[k + 1] - s[k]))


def project_on_route(route: Route, p: np.ndarray) -> float:
    return _project_s(route.points, route.s, np.asarray(p, dtype=np.float64)[:2])


def _tangents(xy: np.ndarray) -> np.ndarray:
    if len(xy) < 2:
        return np.tile([[1.0, 0.0]], (len(xy), 1))
    d = np.diff(xy, axis=0)
    d = np.concatenate([d, d[-1:]], axis=0)
    n = np.linalg.norm(d, axis=1, keepdims=True)
    return np.where(n > 1e-9, d / np.maximum(n, 1e-9), [1.0, 0.0])


def build_map_index(road_map: RoadMap) -> MapIndex:
    """Build the lookup structures of one road map (no caching; see :func:`map_index`)."""
    lanes = road_map.lanes
    ids = np.array([ln.id for ln in lanes], dtype=np.int64)
    id2i = {int(i): k for k, i in enumerate(ids)}
    pts = [np.asarray(ln.points, dtype=np.float64)[:, :2] for ln in lanes]
    s_list = [_arc(p) for p in pts]
    length = np.array([s[-1] if len(s) else 0.0 for s in s_list])
    exits = [tuple(id2i[e] for e in ln.exit_lanes if e in id2i) for ln in lanes]
    nonempty = [k for k, p in enumerate(pts) if len(p)]
    if nonempty:
        pt_xy = np.concatenate([pts[k] for k in nonempty])
        pt_lane = np.concatenate([np.full(len(pts[k]), k) for k in nonempty]).astype(np.int64)
        pt_s = np.concatenate([s_list[k] for k in nonempty])
        pt_tan = np.concatenate([_tangents(pts[k]) for k in nonempty])
        tree = cKDTree(pt_xy)
    else:
        pt_xy, pt_lane = np.zeros((0, 2)), np.zeros(0, np.int64)
        pt_s, pt_tan, tree = np.zeros(0), np.zeros((0, 2)), None
    stops: dict[int, list[np.ndarray]] = {}
    for sign in road_map.stop_signs:
        for lid in sign.lanes:
            if lid in id2i:
                stops.setdefault(id2i[lid], []).append(np.asarray(sign.position)[:2])
    edges = edge_segments(road_map)
    edges.sample_tree()  # built with the rest (the off-road test's KD-tree)
    return MapIndex(
        road_map=road_map, lane_ids=ids, lane_id_to_index=id2i, lane_points=pts,
        lane_s=s_list, lane_length=length,
        lane_speed_limit=np.array([ln.speed_limit_mph * MPH_TO_MPS for ln in lanes]),
        lane_type=np.array([ln.lane_type for ln in lanes], dtype=np.int64),
        lane_exits=exits, pt_xy=pt_xy, pt_lane=pt_lane, pt_s=pt_s, pt_tangent=pt_tan,
        lane_tree=tree, stop_signs_by_lane=stops, edges=edges,
    )


def map_index(scenario: Scenario) -> MapIndex:
    """The cached :class:`MapIndex` of a scenario (built on first use, kept with its road
    map)."""
    return per_map(scenario.road_map, ("proposal_map_index",),
                   lambda: build_map_index(scenario.road_map))
