"""The road-edge spatial index: one module for every consumer of a map's road edges.

A road map's edges are indexed here once and shared: the proposals' off-road test, the
obstacle factor f_O, the keep-on-road half-planes of the constrained formulations and
the official-style nearest-segment search of the metrics all read their structures from
this module. Every structure derived from a road map is cached *with that map*
(:func:`per_map`: the entries die with the map, so a reused ``id()`` never sees a stale
one), and structures derived from an index are cached on the index object.

- :class:`EdgeSegments` (:func:`edge_segments`): the 2-D segments of the edge polylines
  in map order, with labelled sample points along them (:meth:`EdgeSegments.samples`) and
  a nearest-segment test for the off-road side (:meth:`EdgeSegments.offroad`).
- :class:`RoadEdgeIndex` (:func:`point_index`): the edges resampled to a fixed spacing
  with a per-cell table of the nearby points (f_O).
- :class:`RoadEdgeGrid` (:func:`road_edge_grid`): the nearest non-degenerate segment of
  every grid cell, with exact half-planes (keep-on-road constraints).
- :func:`nearest_segment`: the exact nearest segment by a KD-tree proposal and a
  certifying bound (metrics: road-edge distance, lane matching).

All positions are meters (x, y) in the map's frame unless a function says otherwise.
WOMD road-edge polylines keep the road on their port (left) side.
"""

from __future__ import annotations

import threading
import weakref
from collections import OrderedDict
from dataclasses import dataclass, field
from typing import Any, Callable

import numba
import numpy as np
from scipy.spatial import cKDTree

from mps_opt.spatial import MAX_RESAMPLED_SEGMENT, OccupiedCells, dense_row, segment_steps

FAR = 1.0e7  # sentinel coordinate: every field is 0 there
OFFROAD_SEARCH = 50.0  # m; no road edge this near: on-road (the proposals' test)
LONG_SEGMENT = 1.5  # m; segments longer than this are compared exhaustively
KNN = (8, 32, 128, 512)  # candidate counts tried before comparing all segments
QUERY_BLOCK = 4096
OUTER_BLOCK = 32768
MAPS_KEPT = 16  # road maps whose derived structures are kept (least recently used out)


# ------------------------------------------------------------------ per-map cache

_lock = threading.RLock()
_maps: "OrderedDict[int, tuple[weakref.ref, dict]]" = OrderedDict()


def _forget(mid: int, ref: weakref.ref, lock=_lock, maps=_maps) -> None:
    # bound as defaults: at interpreter exit the module's globals may already be None
    with lock:
        hit = maps.get(mid)
        if hit is not None and hit[0] is ref:
            del maps[mid]


def per_map(road_map, key: tuple, build: Callable[[], Any]) -> Any:
    """``build()`` once per (road map, key), kept while the map lives.

    The entry of a map holds a weak reference to it whose callback drops the entry when
    the map is freed, so the ``id()`` of a freed map (which Python may reuse) can never
    serve another map's structures; an entry is also checked to refer to this very map.
    At most MAPS_KEPT maps are kept (least recently used first out)."""
    mid = id(road_map)
    with _lock:
        hit = _maps.get(mid)
        if hit is None or hit[0]() is not road_map:
            ref = weakref.ref(road_map, lambda r, mid=mid, forget=_forget: forget(mid, r))
            hit = _maps[mid] = (ref, {})
        _maps.move_to_end(mid)
        while len(_maps) > MAPS_KEPT:
            _maps.popitem(last=False)
        store = hit[1]
        if key in store:
            return store[key]
    value = build()  # outside the lock: builds of different maps run in parallel
    with _lock:
        return store.setdefault(key, value)


def _on(obj, key: tuple, build: Callable[[], Any]) -> Any:
    """``build()`` once per key, cached in ``obj._derived`` (held by the object)."""
    store = obj._derived
    if key not in store:
        store.setdefault(key, build())
    return store[key]


# ------------------------------------------------------------------ segments

@dataclass(frozen=True)
class EdgeSegments:
    """The 2-D segments of a road map's edge polylines (those with >= 2 points), in map
    order. start, end: [S, 2] (m). Zero-length segments are kept (see
    :meth:`nondegenerate`)."""

    start: np.ndarray
    end: np.ndarray
    _derived: dict = field(default_factory=dict, compare=False, repr=False)

    @property
    def num_segments(self) -> int:
        return self.start.shape[0]

    def nondegenerate(self) -> tuple[np.ndarray, np.ndarray]:
        """(start, end) [S', 2] of the segments longer than 1 micrometre."""
        if self.num_segments == 0:
            return self.start, self.end
        keep = np.hypot(*(self.end - self.start).T) > 1e-6
        return self.start[keep], self.end[keep]

    def sample_tree(self) -> tuple[cKDTree | None, np.ndarray]:
        """(cKDTree, segment [Q]) of the midpoints of 1 m pieces of every segment."""
        def build():
            if self.num_segments == 0:
                return None, np.zeros(0, np.int64)
            pts, seg = segment_samples(self.start, self.end, 1.0, centered=True)
            return cKDTree(pts), seg
        return _on(self, ("midpoints", 1.0), build)

    def offroad(self, xy: np.ndarray) -> np.ndarray:
        """[...] bool: the point lies on the off-road side of its nearest road-edge
        segment (road edges keep the road on their left, so a point is off-road when the
        cross product (end - start) x (point - start) is negative). The nearest segment
        is the best of those of the 4 nearest samples (:meth:`sample_tree`); points with
        no sample within OFFROAD_SEARCH count as on-road. No altitude, no convexity
        handling at polyline vertices."""
        shape = xy.shape[:-1]
        q = xy.reshape(-1, 2)
        tree, sample_segment = self.sample_tree()
        if tree is None or len(q) == 0:
            return np.zeros(shape, dtype=bool)
        kq = min(4, len(sample_segment))
        _, nn = tree.query(q, k=kq, distance_upper_bound=OFFROAD_SEARCH)
        nn = nn.reshape(len(q), kq)
        found = nn < len(sample_segment)
        seg = sample_segment[np.where(found, nn, 0)]       # [Q, k]
        a, b = self.start[seg], self.end[seg]
        ab = b - a
        ap = q[:, None] - a
        t = np.clip((ap * ab).sum(-1) / np.maximum((ab * ab).sum(-1), 1e-12), 0.0, 1.0)
        d = np.linalg.norm(ap - ab * t[..., None], axis=-1)
        d = np.where(found, d, np.inf)
        best = np.argmin(d, axis=1)
        rows = np.arange(len(q))
        cross = ab[rows, best, 0] * ap[rows, best, 1] - ab[rows, best, 1] * ap[rows, best, 0]
        off = (cross < 0) & found[rows, best]
        return off.reshape(shape)


def segment_samples(start: np.ndarray, end: np.ndarray, step: float,
                    centered: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """(points [Q, 2], segment [Q]) sampled along segments start, end [S, 2] every
    ``step`` (m) or finer (:func:`~mps_opt.spatial.segment_steps` pieces per segment):
    the pieces' end points, both segment ends included, or with ``centered`` the pieces'
    midpoints."""
    d = end - start
    if centered:
        n = segment_steps(np.linalg.norm(d, axis=1), step)
        seg = np.repeat(np.arange(len(start)), n)
        frac = (np.arange(n.sum()) - np.repeat(np.cumsum(n) - n, n) + 0.5)
        frac = frac / np.repeat(n, n)
        return start[seg] + d[seg] * frac[:, None], seg
    per = segment_steps(np.hypot(d[:, 0], d[:, 1]), step)
    seg = np.repeat(np.arange(len(start)), per + 1)
    frac = np.concatenate([np.linspace(0.0, 1.0, k + 1) for k in per])
    return start[seg] + frac[:, None] * d[seg], seg


def edge_segments(road_map) -> EdgeSegments:
    """The :class:`EdgeSegments` of a road map (cached with the map)."""
    def build():
        starts, ends = [], []
        for e in road_map.road_edges:
            p = np.asarray(e.points, float)[:, :2]
            if len(p) >= 2:
                starts.append(p[:-1])
                ends.append(p[1:])
        if not starts:
            return EdgeSegments(np.zeros((0, 2)), np.zeros((0, 2)))
        return EdgeSegments(np.concatenate(starts), np.concatenate(ends))
    return per_map(road_map, ("segments",), build)


# ------------------------------------------------------------------ resampled points (f_O)

def resample_polyline(points: np.ndarray, spacing: float) -> np.ndarray:
    """[Q, 2] points along a polyline [P, 2] at equal arc-length steps of at most
    ``spacing`` (m), both ends included. Repeated vertices are dropped. If a segment is
    longer than MAX_RESAMPLED_SEGMENT (corrupt geometry), each segment is resampled on its
    own and that one contributes its end vertices only."""
    p = np.asarray(points, dtype=np.float64)[:, :2]
    if len(p) == 0:
        return np.zeros((0, 2))
    seg = np.linalg.norm(np.diff(p, axis=0), axis=1)
    keep = np.concatenate([[True], seg > 1e-9])
    p = p[keep]
    if len(p) == 1:
        return p.copy()
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))])
    if np.all(np.diff(s) <= MAX_RESAMPLED_SEGMENT):
        n = max(int(np.ceil(s[-1] / spacing)), 1)
        t = np.linspace(0.0, s[-1], n + 1)
    else:
        steps = segment_steps(np.diff(s), spacing)
        t = np.concatenate([[0.0]] + [np.linspace(a, b, k + 1)[1:] for a, b, k
                                      in zip(s[:-1], s[1:], steps)])
    return np.stack([np.interp(t, s, p[:, 0]), np.interp(t, s, p[:, 1])], -1)


def road_edge_points(road_map, spacing: float = 0.5) -> np.ndarray:
    """[Q, 2] all road edges of a RoadMap resampled to ``spacing`` (m, world frame)."""
    parts = [resample_polyline(e.points, spacing) for e in road_map.road_edges]
    parts = [q for q in parts if len(q)]
    return np.concatenate(parts) if parts else np.zeros((0, 2))


@dataclass(frozen=True)
class RoadEdgeIndex:
    """Road-edge points in a local frame with a cKDTree and a per-cell neighbor table.

    points: [Q, 2] (m, frame = world - origin). tree: cKDTree of points.
    grid_origin: [2] lower-left corner of the grid; cell: cell size (m).
    occupied: the cells with a point within the search radius of their center (other
    cells see only the sentinel); row u of the tables below is the cell occupied.keys[u].
    table: [U, k] int indices into ``padded`` ([Q + 1, 2], last row the sentinel).
    table_xy: [U, k, 2] float32 the same points' coordinates (one gather per lookup).
    table_d0: [U] float32 distance of each cell center's nearest point.
    Memory is O(Q * (radius / cell)^2), whatever the map's extent.
    """

    points: np.ndarray
    padded: np.ndarray
    tree: cKDTree | None
    grid_origin: np.ndarray
    cell: float
    occupied: OccupiedCells
    table: np.ndarray
    table_xy: np.ndarray
    table_d0: np.ndarray

    @classmethod
    def build(cls, points: np.ndarray, cell: float = 1.0, neighbors: int = 8,
              radius: float = 10.0, margin: float = 50.0) -> "RoadEdgeIndex":
        """Index ``points`` [Q, 2]; the grid covers their bounding box plus ``margin``
        (states farther out see no points); ``radius`` bounds the neighbor search."""
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        Q = len(pts)
        padded = np.concatenate([pts, [[FAR, FAR]]]).astype(np.float32)
        if Q == 0:
            lo = np.zeros(2)
            occ = OccupiedCells.from_keys(lo, cell, (1, 1), np.zeros(0, np.int64))
            return cls(pts, padded, None, lo, cell, occ, np.zeros((0, neighbors), np.int32),
                       np.zeros((0, neighbors, 2), np.float32), np.zeros(0, np.float32))
        lo = pts.min(0) - margin
        hi = pts.max(0) + margin
        shape = tuple(int(v) for v in np.ceil((hi - lo) / cell).astype(np.int64) + 1)
        reach = radius + cell * 0.7072
        occ = OccupiedCells.near(pts, lo, cell, shape, reach)
        centers = occ.centers()
        tree = cKDTree(pts)
        k = min(neighbors, Q)
        _, idx = tree.query(centers, k=k, distance_upper_bound=reach, workers=2)
        idx = np.asarray(idx).reshape(len(centers), k)
        # cells with no point in reach hold only sentinels: drop them (same lookups)
        keep = idx[:, 0] < Q
        occ, centers, idx = occ.subset(keep), centers[keep], idx[keep]
        idx = np.where(idx >= Q, Q, idx)  # missing neighbors -> sentinel
        if k < neighbors:
            idx = np.concatenate([idx, np.full((len(idx), neighbors - k), Q)], 1)
        table = idx.astype(np.int32)
        table_xy = padded[table]
        d0 = np.sqrt(((table_xy - centers[:, None, :]) ** 2).sum(-1)).min(-1)
        return cls(pts, padded, tree, lo, cell, occ, table, table_xy, d0.astype(np.float32))

    def cells(self, xy: np.ndarray) -> np.ndarray:
        """[M] row (into the tables) of the cell of states xy [M, 2]; -1 where the cell
        sees no point."""
        g = (np.asarray(xy, dtype=np.float32) - self.grid_origin.astype(np.float32)) \
            * np.float32(1.0 / self.cell)
        return self.occupied.rows(np.floor(g, out=g))

    def lower_bound_distance(self, cells: np.ndarray) -> np.ndarray:
        """[M] a lower bound (m) on the distance from any point of each cell to its nearby
        points (inf where the cell sees no point)."""
        if len(self.table_d0) == 0:
            return np.full(np.shape(cells), np.float32(np.inf))
        d = self.table_d0[np.maximum(cells, 0)] - np.float32(self.cell * 0.70711)
        return np.where(cells >= 0, d, np.float32(np.inf))

    def nearby(self, xy: np.ndarray) -> np.ndarray:
        """[M, k, 2] nearby points (float32, frame) of states xy [M, 2] (the sentinel
        where the cell sees no point)."""
        c = self.cells(xy)
        if len(self.table_xy) == 0:
            return np.full((len(c), self.table.shape[1], 2), np.float32(FAR))
        out = self.table_xy[np.maximum(c, 0)]
        out[c < 0] = FAR
        return out


def point_index(road_map, origin: np.ndarray, spacing: float = 0.5, cell: float = 1.0,
                neighbors: int = 8, radius: float = 10.0) -> RoadEdgeIndex:
    """The :class:`RoadEdgeIndex` of a road map's edges resampled every ``spacing`` (m),
    in the frame at ``origin`` [2] (cached with the map per origin and settings)."""
    origin = np.asarray(origin, dtype=np.float64)
    key = ("points", tuple(origin.tolist()), float(spacing), float(cell), int(neighbors),
           round(float(radius), 1))

    def build():
        pts = road_edge_points(road_map, spacing) - origin
        return RoadEdgeIndex.build(pts, cell, neighbors, radius)
    return per_map(road_map, key, build)


# ------------------------------------------------------------------ nearest-segment grid

@dataclass(frozen=True)
class RoadEdgeGrid:
    """Road-edge segments with a nearest-segment grid, for linearized keep-on-road
    half-planes.

    The half-plane of a segment that keeps a point on the road is ``n . p >= n . c``
    with ``n`` the segment's left unit normal and ``c`` the closest point of the segment.
    Finding the nearest segment of millions of points by a k-d tree query each time is
    too slow, so every cell of a ``cell``-metre grid stores the segment nearest to its
    center (a cKDTree query over points resampled along the segments). A point then
    looks its segment up in O(1); the error of the choice is at most a cell diagonal,
    and the half-plane itself is computed exactly from the chosen segment. Only the cells
    near a segment are stored (:class:`OccupiedCells`).

    start, end, normal: [S, 2] segment end points and left unit normals (m).
    origin: [2] lower-left corner of the grid; cell: cell size (m);
    occupied: the cells with a segment within ``radius + cell`` of their center;
    nearest: [U] segment index of each occupied cell."""

    start: np.ndarray
    end: np.ndarray
    normal: np.ndarray
    origin: np.ndarray
    cell: float
    radius: float
    occupied: OccupiedCells
    nearest: np.ndarray
    _derived: dict = field(default_factory=dict, compare=False, repr=False)

    @property
    def num_segments(self) -> int:
        return self.start.shape[0]

    def segment_of(self, points: np.ndarray) -> np.ndarray:
        """[...] nearest segment index of points [..., 2] (-1 where none is near)."""
        if self.num_segments == 0:
            return np.full(points.shape[:-1], -1, np.int64)
        g = np.floor((points[..., :2] - self.origin) * (1.0 / self.cell))
        row = self.occupied.rows(g.reshape(-1, 2)).reshape(points.shape[:-1])
        return np.where(row >= 0, self.nearest[np.maximum(row, 0)], -1)

    def exact_half_planes(self, points: np.ndarray, max_distance: float | None = None):
        """Like :meth:`half_planes` but with the exact nearest segment at any distance (a
        k-d tree over points every 0.1 m along the segments) and the signed *distance*
        to it: the normal is the unit vector from the closest point towards the road
        side, so the clearance is continuous in the point (used where a merit must be
        continuous: a radius cut-off would make a far off-road point jump from no
        violation to a large one as it approaches the edge).

        ``max_distance``: a caller that uses only the points within it of their edge
        (|clearance| <= max_distance) may say so; the k-d tree search is then bounded
        (it prunes more), farther points may come back not found, and every point
        within it comes back as without the bound. (A point at distance d from its
        nearest segment has a sample within sqrt(d^2 + 0.05^2) < d + 0.1: the search
        bound is max_distance + 0.1.)"""
        shape = points.shape[:-1]
        flat = points.reshape(-1, 2)
        normal = np.zeros_like(flat)
        closest = np.zeros_like(flat)
        clearance = np.full(flat.shape[0], np.inf)
        found = np.zeros(flat.shape[0], bool)
        if self.num_segments and len(flat):
            tree, seg_of = _dense_tree(self)
            dist, idx = tree.query(flat) if max_distance is None else tree.query(
                flat, distance_upper_bound=float(max_distance) + _DENSE_STEP)
            ok = np.isfinite(dist)
            i = np.flatnonzero(ok)
            sgi = seg_of[idx[ok]]
            p = flat[i]
            a, d, n = self.start[sgi], self.end[sgi] - self.start[sgi], self.normal[sgi]
            t = np.clip(np.einsum("ij,ij->i", p - a, d) /
                        np.maximum(np.einsum("ij,ij->i", d, d), 1e-12), 0.0, 1.0)
            c = a + t[:, None] * d
            off = p - c
            dd = np.sqrt(np.einsum("ij,ij->i", off, off))
            side = np.where(np.einsum("ij,ij->i", off, n) >= 0, 1.0, -1.0)
            unit = np.where(dd[:, None] > 1e-9, off / np.maximum(dd, 1e-12)[:, None] *
                            side[:, None], n)
            normal[i], closest[i], clearance[i], found[i] = unit, c, side * dd, True
        return (normal.reshape(shape + (2,)), closest.reshape(shape + (2,)),
                clearance.reshape(shape), found.reshape(shape))

    def half_planes(self, points: np.ndarray):
        """Half-planes at points [..., 2]: (normal [..., 2], closest point [..., 2],
        clearance [...] = n . (p - c), found [...]); found is False where no segment is
        within ``radius`` (normal and point are then zeros, clearance inf). Only points
        with a segment in their cell are evaluated; where the grid has a dense cell table
        (a box of moderate size), lookup and projection are one compiled pass (the same
        float64 operations in the same order as the array code)."""
        shape = points.shape[:-1]
        flat = np.ascontiguousarray(points.reshape(-1, 2), dtype=np.float64)
        normal = np.zeros_like(flat)
        closest = np.zeros_like(flat)
        clearance = np.full(flat.shape[0], np.inf)
        found = np.zeros(flat.shape[0], bool)
        if self.occupied.dense is not None and self.num_segments and len(flat):
            from mps_opt.compiled import launch

            f64 = lambda a: np.ascontiguousarray(a, np.float64)  # noqa: E731
            segments = _on(self, ("kernel_segments",), lambda: (
                np.ascontiguousarray(self.nearest, np.int64), f64(self.start),
                f64(self.end - self.start), f64(self.normal)))
            Gx, Gy = self.occupied.shape
            launch(_half_plane_pass, (flat, self.occupied.dense, f64(self.origin),
                                      1.0 / self.cell, int(Gx), int(Gy), *segments,
                                      float(self.radius) ** 2, normal, closest, clearance,
                                      found))
        else:
            seg = self.segment_of(flat)
            idx = np.flatnonzero(seg >= 0)
            p, s = flat[idx], seg[idx]
            a, d, n = self.start[s], self.end[s] - self.start[s], self.normal[s]
            t = np.clip(np.einsum("ij,ij->i", p - a, d) /
                        np.maximum(np.einsum("ij,ij->i", d, d), 1e-12), 0.0, 1.0)
            c = a + t[:, None] * d
            off = p - c
            near = np.einsum("ij,ij->i", off, off) <= self.radius ** 2
            idx, n, c, off = idx[near], n[near], c[near], off[near]
            normal[idx], closest[idx], found[idx] = n, c, True
            clearance[idx] = np.einsum("ij,ij->i", off, n)
        return (normal.reshape(shape + (2,)), closest.reshape(shape + (2,)),
                clearance.reshape(shape), found.reshape(shape))


@numba.njit(cache=True, parallel=True)
def _half_plane_pass(pts, dense, origin, inv_cell, Gx, Gy, nearest, start, d, nrm, r2,
                     normal, closest, clearance, found):
    """:meth:`RoadEdgeGrid.half_planes` for points pts [M, 2] with the dense cell table
    dense [Gx * Gy + 1] (the row of each cell, -1: none; cell = floor((p - origin) *
    inv_cell) as :meth:`OccupiedCells.rows`), in place in normal, closest [M, 2],
    clearance, found [M] (left as they are where no segment is within r2 = radius^2)."""
    for i in numba.prange(pts.shape[0]):
        x = pts[i, 0]
        y = pts[i, 1]
        row = dense_row(dense, origin[0], origin[1], inv_cell, Gx, Gy, x, y)
        if row < 0:
            continue
        s = nearest[row]
        if s < 0:
            continue
        ax, ay = start[s, 0], start[s, 1]
        dx, dy = d[s, 0], d[s, 1]
        t = ((x - ax) * dx + (y - ay) * dy) / max(dx * dx + dy * dy, 1e-12)
        t = min(max(t, 0.0), 1.0)
        cx = ax + t * dx
        cy = ay + t * dy
        ox = x - cx
        oy = y - cy
        if not (ox * ox + oy * oy <= r2):
            continue
        normal[i, 0] = nrm[s, 0]
        normal[i, 1] = nrm[s, 1]
        closest[i, 0] = cx
        closest[i, 1] = cy
        clearance[i] = ox * nrm[s, 0] + oy * nrm[s, 1]
        found[i] = True


_DENSE_STEP = 0.1  # m between the samples of exact_half_planes' k-d tree (at most)


def _dense_tree(grid: RoadEdgeGrid):
    """(cKDTree, segment index per point) of points every 0.1 m along the segments
    (cached on the grid)."""
    def build():
        pts, seg_id = segment_samples(grid.start, grid.end, _DENSE_STEP)
        return cKDTree(pts), seg_id
    return _on(grid, ("dense", _DENSE_STEP), build)


def road_edge_grid(road_map, cell: float = 1.0, radius: float = 5.0) -> RoadEdgeGrid:
    """The grid of a road map's non-degenerate edge segments (cached with the map per
    cell and radius)."""
    return per_map(road_map, ("grid", float(cell), float(radius)),
                   lambda: _build_grid(edge_segments(road_map), cell, radius))


def _build_grid(segments: EdgeSegments, cell: float, radius: float) -> RoadEdgeGrid:
    start, end = segments.nondegenerate()
    d = end - start
    length = np.maximum(np.hypot(d[:, 0], d[:, 1]), 1e-12)
    normal = np.stack([-d[:, 1], d[:, 0]], -1) / length[:, None]
    if len(start) == 0:
        occ = OccupiedCells.from_keys(np.zeros(2), cell, (1, 1), np.zeros(0, np.int64))
        return RoadEdgeGrid(start, end, normal, np.zeros(2), cell, radius, occ,
                            np.zeros(0, np.int64))
    # points every cell/4 along each segment, labelled with their segment
    pts, seg_id = segment_samples(start, end, 0.25 * cell)
    lo = pts.min(0) - radius - cell
    hi = pts.max(0) + radius + cell
    shape = tuple(int(v) for v in np.ceil((hi - lo) / cell).astype(np.int64))
    occ = OccupiedCells.near(pts, lo, cell, shape, radius + cell)
    dist, idx = cKDTree(pts).query(occ.centers(), distance_upper_bound=radius + cell)
    keep = np.isfinite(dist)  # a cell with no segment in reach is left out
    return RoadEdgeGrid(start, end, normal, lo, cell, radius, occ.subset(keep),
                        seg_id[idx[keep]].astype(np.int64))


# ------------------------------------------------------------------ exact nearest segment

def nearest_segment(queries: np.ndarray, refs: np.ndarray, lb_offset: np.ndarray,
                    distance) -> np.ndarray:
    """Index of the segment minimising ``distance(qi, cand)`` for each query.

    queries: [P, D]; refs: [M, D] one reference point per segment; ``distance(qi, cand)``
    takes query indices [p] and candidate segment indices [p, c] and returns [p, c]; it
    must satisfy distance(q, s) >= |q - refs[s]| - lb_offset[s]. Ties go to the lowest
    index. Returns [P] int64. Queries are processed in blocks (bounded memory).
    """
    if len(refs) == 0:
        raise ValueError("no segments")
    tree = cKDTree(refs[lb_offset <= LONG_SEGMENT]) if (lb_offset <= LONG_SEGMENT).any() else None
    out = np.empty(len(queries), dtype=np.int64)
    for q0 in range(0, len(queries), OUTER_BLOCK):
        q1 = min(len(queries), q0 + OUTER_BLOCK)
        out[q0:q1] = _nearest_block(queries, np.arange(q0, q1), refs, lb_offset, distance,
                                    tree)
    return out


def _nearest_block(queries, block, refs, lb_offset, distance, tree) -> np.ndarray:
    P, M = len(block), len(refs)
    long_ = np.flatnonzero(lb_offset > LONG_SEGMENT)
    short = np.flatnonzero(lb_offset <= LONG_SEGMENT)
    best_d = np.full(P, np.inf)
    best_i = np.full(P, M, dtype=np.int64)

    def consider(qi, cand):  # qi [p] block rows, cand [p, c] segment indices, ascending
        d = distance(block[qi], cand)
        j = d.argmin(axis=1)
        rows = np.arange(len(qi))
        dj, ij = d[rows, j], cand[rows, j]
        better = (dj < best_d[qi]) | ((dj == best_d[qi]) & (ij < best_i[qi]))
        best_d[qi[better]] = dj[better]
        best_i[qi[better]] = ij[better]

    if len(long_):
        step = max(1, QUERY_BLOCK * 16 // len(long_))
        for q0 in range(0, P, step):
            qi = np.arange(q0, min(P, q0 + step))
            consider(qi, np.broadcast_to(long_, (len(qi), len(long_))))
    if len(short):
        off_max = lb_offset[short].max()
        todo = np.arange(P)
        for k in KNN:
            if len(todo) == 0:
                break
            k = min(k, len(short))
            dk, ik = tree.query(queries[block[todo]], k=k)
            dk, ik = dk.reshape(len(todo), k), ik.reshape(len(todo), k)
            cand = np.sort(short[ik], axis=1)
            step = max(1, QUERY_BLOCK * 16 // k)
            for q0 in range(0, len(todo), step):
                consider(todo[q0:q0 + step], cand[q0:q0 + step])
            if k == len(short):
                todo = todo[:0]
                break
            # Certified when every short segment beyond the k nearest references is
            # provably farther: |q - ref| - offset > best for every offset <= off_max.
            todo = todo[dk[:, -1] - off_max <= best_d[todo]]
        step = max(1, QUERY_BLOCK * 16 // len(short))
        for q0 in range(0, len(todo), step):
            qi = todo[q0:q0 + step]
            consider(qi, np.broadcast_to(short, (len(qi), len(short))))
    return best_i
