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

FAR = 1.0e7  # sentinel coordinate: every field is 0 there


def resample_polyline(points: np.ndarray, spacing: float) -> np.ndarray:
    """[Q, 2] points along a polyline [P, 2] at equal arc-length steps of at most
    ``spacing`` (m), both ends included. Repeated vertices are dropped."""
    p = np.asarray(points, dtype=np.float64)[:, :2]
    if len(p) == 0:
        return np.zeros((0, 2))
    seg = np.linalg.norm(np.diff(p, axis=0), axis=1)
    keep = np.concatenate([[True], seg > 1e-9])
    p = p[keep]
    if len(p) == 1:
        return p.copy()
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))])
    n = max(int(np.ceil(s[-1] / spacing)), 1)
    t = np.linspace(0.0, s[-1], n + 1)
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
    grid_origin: [2] lower-left corner of the grid; cell: cell size (m);
    table: [Gx, Gy, k] int indices into ``padded`` ([Q + 1, 2], last row the sentinel).
    table_xy: [Gx * Gy, k, 2] float32 the same points' coordinates (one gather per lookup).
    """

    points: np.ndarray
    padded: np.ndarray
    tree: cKDTree | None
    grid_origin: np.ndarray
    cell: float
    table: np.ndarray
    table_xy: np.ndarray | None = None
    table_d0: np.ndarray | None = None  # [Gx * Gy] distance of the cell center's nearest point

    def __post_init__(self):
        if self.table_xy is None:
            object.__setattr__(self, "table_xy", self.padded[self.table.reshape(
                -1, self.table.shape[-1])])
        if self.table_d0 is None:
            Gx, Gy = self.table.shape[:2]
            gx = self.grid_origin[0] + (np.arange(Gx) + 0.5) * self.cell
            gy = self.grid_origin[1] + (np.arange(Gy) + 0.5) * self.cell
            centers = np.stack(np.meshgrid(gx, gy, indexing="ij"), -1).reshape(-1, 1, 2)
            d0 = np.sqrt(((self.table_xy - centers) ** 2).sum(-1)).min(-1)
            object.__setattr__(self, "table_d0", d0.astype(np.float32))

    @classmethod
    def build(cls, points: np.ndarray, cell: float = 1.0, neighbors: int = 8,
              radius: float = 10.0, margin: float = 50.0) -> "RoadEdgeIndex":
        """Index ``points`` [Q, 2]; the grid covers their bounding box plus ``margin``
        (states farther out see no points); ``radius`` bounds the neighbor search."""
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        Q = len(pts)
        padded = np.concatenate([pts, [[FAR, FAR]]]).astype(np.float32)
        if Q == 0:
            return cls(pts, padded, None, np.zeros(2), cell,
                       np.zeros((1, 1, neighbors), np.int32))
        lo = pts.min(0) - margin
        hi = pts.max(0) + margin
        shape = np.ceil((hi - lo) / cell).astype(int) + 1
        gx = lo[0] + (np.arange(shape[0]) + 0.5) * cell
        gy = lo[1] + (np.arange(shape[1]) + 0.5) * cell
        centers = np.stack(np.meshgrid(gx, gy, indexing="ij"), -1).reshape(-1, 2)
        tree = cKDTree(pts)
        k = min(neighbors, Q)
        _, idx = tree.query(centers, k=k, distance_upper_bound=radius + cell * 0.7072,
                            workers=2)
        idx = np.asarray(idx).reshape(len(centers), k)
        idx = np.where(idx >= Q, Q, idx)  # missing neighbors -> sentinel
        if k < neighbors:
            idx = np.concatenate([idx, np.full((len(idx), neighbors - k), Q)], 1)
        table = idx.reshape(shape[0], shape[1], neighbors).astype(np.int32)
        return cls(pts, padded, tree, lo, cell, table)

    def cells(self, xy: np.ndarray) -> np.ndarray:
        """[M] flat grid cell of states xy [M, 2]; -1 outside the grid."""
        g = (np.asarray(xy, dtype=np.float32) - self.grid_origin.astype(np.float32)) \
            * np.float32(1.0 / self.cell)
        g = np.floor(g, out=g)
        Gx, Gy = self.table.shape[:2]
        inside = (g[:, 0] >= 0) & (g[:, 0] < Gx) & (g[:, 1] >= 0) & (g[:, 1] < Gy)
        flat = g[:, 0].astype(np.int32) * np.int32(Gy) + g[:, 1].astype(np.int32)
        return np.where(inside, flat, -1)

    def lower_bound_distance(self, cells: np.ndarray) -> np.ndarray:
        """[M] a lower bound (m) on the distance from any point of each cell to its nearby
        points (inf outside the grid)."""
        d = self.table_d0[np.maximum(cells, 0)] - np.float32(self.cell * 0.70711)
        return np.where(cells >= 0, d, np.float32(np.inf))

    def nearby(self, xy: np.ndarray) -> np.ndarray:
        """[M, k, 2] nearby points (float32, frame) of states xy [M, 2] (the sentinel
        outside the grid)."""
        c = self.cells(xy)
        out = self.table_xy[np.maximum(c, 0)]
        out[c < 0] = FAR
        return out
