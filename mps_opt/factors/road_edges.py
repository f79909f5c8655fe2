"""Road-edge points for f_O: resampled to a fixed spacing, indexed for fast lookups.

"Nearby road-edge points" of a state are, by definition here, the ``neighbors``
resampled points nearest (Euclidean, through a scipy cKDTree) to the center of the
state's grid cell (size ``cell``), among those within ``radius`` of it. The table of
nearby points per cell is built once per (scenario, settings) and a lookup is a gather,
so scoring 10^7 states costs a few array passes. A grid cell with fewer points is padded
with a far sentinel (field 0).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from mps_opt.spatial import MAX_RESAMPLED_SEGMENT, OccupiedCells, segment_steps

FAR = 1.0e7  # sentinel coordinate: every field is 0 there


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
