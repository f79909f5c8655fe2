"""Road-edge segments with a nearest-segment grid, for linearized keep-on-road half-planes.

WOMD road-edge polylines are oriented with the road on their port (left) side (the
official offroad metric relies on it), so the half-plane of a segment that keeps a point
on the road is ``n . p >= n . c`` with ``n`` the segment's left unit normal and ``c`` the
closest point of the segment.

Finding the nearest segment of millions of points (K x J x N x F anchors) by a k-d tree
query each time is too slow, so the map is rasterized once per scenario: every cell of a
``cell``-metre grid stores the segment nearest to its center (a cKDTree query over points
resampled along the segments). A point then looks its segment up in O(1); the error of
the choice is at most a cell diagonal, and the half-plane itself is computed exactly from
the chosen segment. Only the cells near a segment are stored (:class:`OccupiedCells`),
and the resampling of a segment is capped (:func:`segment_steps`), so the memory is
bounded by the number of map points, not by the map's extent.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mps_opt.spatial import OccupiedCells, segment_steps


@dataclass(frozen=True)
class RoadEdgeGrid:
    """start, end, normal: [S, 2] segment end points and left unit normals (m).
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

    def exact_half_planes(self, points: np.ndarray):
        """Like :meth:`half_planes` but with the exact nearest segment at any distance (a
        k-d tree over points every 0.1 m along the segments) and the signed *distance*
        to it: the normal is the unit vector from the closest point towards the road
        side, so the clearance is continuous in the point (used where a merit must be
        continuous: a radius cut-off would make a far off-road point jump from no
        violation to a large one as it approaches the edge)."""
        shape = points.shape[:-1]
        flat = points.reshape(-1, 2)
        normal = np.zeros_like(flat)
        closest = np.zeros_like(flat)
        clearance = np.full(flat.shape[0], np.inf)
        found = np.zeros(flat.shape[0], bool)
        if self.num_segments and len(flat):
            tree, seg_of = _dense_tree(self)
            dist, idx = tree.query(flat)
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
        with a segment in their cell are evaluated."""
        shape = points.shape[:-1]
        flat = points.reshape(-1, 2)
        seg = self.segment_of(flat)
        idx = np.flatnonzero(seg >= 0)
        p, s = flat[idx], seg[idx]
        a, d, n = self.start[s], self.end[s] - self.start[s], self.normal[s]
        t = np.clip(np.einsum("ij,ij->i", p - a, d) / np.maximum(np.einsum("ij,ij->i", d, d),
                                                                  1e-12), 0.0, 1.0)
        c = a + t[:, None] * d
        off = p - c
        near = np.einsum("ij,ij->i", off, off) <= self.radius ** 2
        idx, n, c, off = idx[near], n[near], c[near], off[near]
        normal = np.zeros_like(flat)
        closest = np.zeros_like(flat)
        clearance = np.full(flat.shape[0], np.inf, dtype=flat.dtype)
        found = np.zeros(flat.shape[0], bool)
        normal[idx], closest[idx], found[idx] = n, c, True
        clearance[idx] = np.einsum("ij,ij->i", off, n)
        return (normal.reshape(shape + (2,)), closest.reshape(shape + (2,)),
                clearance.reshape(shape), found.reshape(shape))


_CACHE: dict[tuple, tuple] = {}  # key -> (road_map, grid)
_TREES: dict[int, tuple] = {}


def _dense_tree(grid: RoadEdgeGrid):
    """(cKDTree, segment index per point) of points every 0.1 m along the segments."""
    hit = _TREES.get(id(grid))
    if hit is not None and hit[0] is grid:
        return hit[1], hit[2]
    from scipy.spatial import cKDTree

    d = grid.end - grid.start
    length = np.hypot(d[:, 0], d[:, 1])
    per = segment_steps(length, 0.1)
    seg_id = np.repeat(np.arange(grid.num_segments), per + 1)
    frac = np.concatenate([np.linspace(0.0, 1.0, k + 1) for k in per])
    tree = cKDTree(grid.start[seg_id] + frac[:, None] * d[seg_id])
    if len(_TREES) > 8:
        _TREES.clear()
    _TREES[id(grid)] = (grid, tree, seg_id)
    return tree, seg_id


def road_edge_grid(road_map, cell: float = 1.0, radius: float = 5.0) -> RoadEdgeGrid:
    """The grid of a scenario's road edges (cached per map object, cell and radius)."""
    key = (id(road_map), float(cell), float(radius))
    hit = _CACHE.get(key)
    # the entry holds its road map: an id() of a freed map can be reused by another one
    if hit is not None and hit[0] is road_map:
        return hit[1]
    starts, ends = [], []
    for pl in road_map.road_edges:
        p = np.asarray(pl.points, float)[:, :2]
        if len(p) >= 2:
            starts.append(p[:-1]); ends.append(p[1:])
    if starts:
        start, end = np.concatenate(starts), np.concatenate(ends)
        keep = np.hypot(*(end - start).T) > 1e-6
        start, end = start[keep], end[keep]
    else:
        start = end = np.zeros((0, 2))
    d = end - start
    length = np.maximum(np.hypot(d[:, 0], d[:, 1]), 1e-12)
    normal = np.stack([-d[:, 1], d[:, 0]], -1) / length[:, None]
    if len(start) == 0:
        occ = OccupiedCells.from_keys(np.zeros(2), cell, (1, 1), np.zeros(0, np.int64))
        grid = RoadEdgeGrid(start, end, normal, np.zeros(2), cell, radius, occ,
                            np.zeros(0, np.int64))
    else:
        from scipy.spatial import cKDTree

        # points every cell/4 along each segment, labelled with their segment
        per = segment_steps(length, 0.25 * cell)
        seg_id = np.repeat(np.arange(len(start)), per + 1)
        frac = np.concatenate([np.linspace(0.0, 1.0, k + 1) for k in per])
        pts = start[seg_id] + frac[:, None] * d[seg_id]
        lo = pts.min(0) - radius - cell
        hi = pts.max(0) + radius + cell
        shape = tuple(int(v) for v in np.ceil((hi - lo) / cell).astype(np.int64))
        occ = OccupiedCells.near(pts, lo, cell, shape, radius + cell)
        dist, idx = cKDTree(pts).query(occ.centers(), distance_upper_bound=radius + cell)
        keep = np.isfinite(dist)  # a cell with no segment in reach is left out
        grid = RoadEdgeGrid(start, end, normal, lo, cell, radius, occ.subset(keep),
                            seg_id[idx[keep]].astype(np.int64))
    if len(_CACHE) > 8:
        _CACHE.clear()
    _CACHE[key] = (road_map, grid)
    return grid


def box_support(normal: np.ndarray, heading: np.ndarray, length: np.ndarray,
                width: np.ndarray) -> np.ndarray:
    """Half extent of a box along ``normal`` [..., 2]: (L/2)|n.e| + (W/2)|n.e_perp|."""
    c, s = np.cos(heading), np.sin(heading)
    along = normal[..., 0] * c + normal[..., 1] * s
    across = -normal[..., 0] * s + normal[..., 1] * c
    return 0.5 * length * np.abs(along) + 0.5 * width * np.abs(across)
