"""The occupied cells of a square grid, with memory bounded by the number of map points.

A spatial index that tabulates "the nearby map points of each grid cell" only needs the
cells within a search radius of some point. A dense table over the bounding box of all
points grows with the map's *area*: one stray point 4000 km away asks for tens of
gigabytes or more. Here only the cells near a point are kept, as sorted integer keys; a
lookup is a binary search (``searchsorted``). Where the bounding box has few cells compared to the occupied ones
(every real map), a dense row map over the box replaces the search (same result, one
gather), its size still bounded by a multiple of the number of occupied cells.

Keys: ``ix * STRIDE + iy`` of the integer cell coordinates (``ix``, ``iy`` >= 0 from the
grid origin), in int64.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np

STRIDE = np.int64(1) << np.int64(31)  # > any cell coordinate of a map within +-1e7 m
DENSE_FACTOR = 32  # dense row map when the box has at most this many cells per occupied one
_DENSE_MIN = 1 << 16  # ... or at most this many cells in all (a small map)
_DILATE_MAX = 1 << 26  # cells of the largest box searched as a boolean grid (64 MB)
# m; a map segment longer than this (no real map has one: the longest road-edge segment
# of the bundled data is 53 m) is not resampled, only its end vertices index it, so that
# one corrupt vertex thousands of km away costs two points, not millions
MAX_RESAMPLED_SEGMENT = 1000.0


@numba.njit(cache=True, inline="always")
def dense_row(dense, ox, oy, inv_cell, Gx, Gy, x, y):
    """Inside compiled kernels, what :meth:`OccupiedCells.rows` does with its dense row
    map ``dense`` [Gx * Gy + 1]: the row of the cell of (x, y) (grid origin (ox, oy),
    inv_cell = 1 / cell, arithmetic in the dtype of the arguments), -1 where the cell is
    not occupied or outside the box (NaN coordinates are outside)."""
    gx = np.floor((x - ox) * inv_cell)
    gy = np.floor((y - oy) * inv_cell)
    if gx >= 0 and gx < Gx and gy >= 0 and gy < Gy:  # NaN fails every test
        return dense[int(gx) * int(Gy) + int(gy)]
    return -1


def segment_steps(length: np.ndarray, step: float) -> np.ndarray:
    """[S] number of steps (>= 1) to resample segments of ``length`` [S] (m) every ``step``
    (m) or finer; 1 (the end vertices only) beyond MAX_RESAMPLED_SEGMENT."""
    length = np.asarray(length, dtype=np.float64)
    n = np.maximum(np.ceil(length / step), 1)
    return np.where(length > MAX_RESAMPLED_SEGMENT, 1, n).astype(np.int64)


@dataclass(frozen=True)
class OccupiedCells:
    """Cells of the grid with corner ``origin`` [2] (m) and cell size ``cell`` (m).

    shape: (Gx, Gy) cells of the bounding box (only for bounds checks); keys: [U] sorted
    int64 keys of the occupied cells, row u of the owner's tables is cell keys[u];
    dense: [Gx * Gy + 1] int32 row of each cell of the box (-1: not occupied; the last
    entry, -1, stands for every cell outside the box), or None.
    """

    origin: np.ndarray
    cell: float
    shape: tuple[int, int]
    keys: np.ndarray
    dense: np.ndarray | None

    @classmethod
    def near(cls, points: np.ndarray, origin: np.ndarray, cell: float, shape: tuple[int, int],
             reach: float) -> "OccupiedCells":
        """A superset of the cells of the box whose center is within ``reach`` (m) of one
        of ``points`` [Q, 2]: every cell within ceil(reach / cell) + 1 cells of a point's
        cell, clipped to the box. Memory O(Q * (reach / cell)^2)."""
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        g = np.floor((pts - origin) / cell).astype(np.int64)
        base = np.unique(g[:, 0] * STRIDE + g[:, 1])
        bx, by = base // STRIDE, base % STRIDE
        d = int(np.ceil(reach / cell)) + 1
        Gx, Gy = int(shape[0]), int(shape[1])
        budget = max(_DENSE_MIN, DENSE_FACTOR * len(base) * (2 * d + 1) ** 2)
        if Gx * Gy <= min(_DILATE_MAX, budget):
            # a box of moderate size: the same cells as a square dilation of the point
            # cells on a boolean grid (two separable running maxima, O(box))
            from scipy.ndimage import maximum_filter1d

            # padded by d: a point cell just outside the box still reaches into it
            ok = (bx >= -d) & (bx < Gx + d) & (by >= -d) & (by < Gy + d)
            grid = np.zeros((Gx + 2 * d, Gy + 2 * d), np.uint8)
            grid[bx[ok] + d, by[ok] + d] = 1
            grid = maximum_filter1d(maximum_filter1d(grid, 2 * d + 1, axis=0, mode="constant"),
                                    2 * d + 1, axis=1, mode="constant")
            ix, iy = np.nonzero(grid[d:d + Gx, d:d + Gy])  # row-major: sorted keys
            return cls.from_keys(origin, cell, shape, ix.astype(np.int64) * STRIDE + iy)
        keys = np.zeros(0, np.int64)
        # one pass per x offset keeps the intermediate at (2d + 1) keys per point cell
        for dx in range(-d, d + 1):
            x = bx + dx
            xs = np.repeat(x, 2 * d + 1)
            ys = (by[:, None] + np.arange(-d, d + 1)).reshape(-1)
            ok = (xs >= 0) & (xs < shape[0]) & (ys >= 0) & (ys < shape[1])
            keys = np.union1d(keys, xs[ok] * STRIDE + ys[ok])
        return cls.from_keys(origin, cell, shape, keys)

    @classmethod
    def from_keys(cls, origin: np.ndarray, cell: float, shape: tuple[int, int],
                  keys: np.ndarray) -> "OccupiedCells":
        """From sorted unique ``keys`` [U] (a dense row map where the box is small)."""
        keys = np.asarray(keys, dtype=np.int64)
        Gx, Gy = int(shape[0]), int(shape[1])
        dense = None
        if Gx * Gy <= max(DENSE_FACTOR * len(keys), _DENSE_MIN):
            dense = np.full(Gx * Gy + 1, -1, np.int32)
            dense[(keys // STRIDE) * Gy + keys % STRIDE] = np.arange(len(keys), dtype=np.int32)
            dense.setflags(write=False)
        keys = keys.copy()
        keys.setflags(write=False)
        return cls(np.asarray(origin, dtype=np.float64), float(cell), (Gx, Gy), keys, dense)

    def subset(self, keep: np.ndarray) -> "OccupiedCells":
        """The cells ``keep`` [U] (bool) of these."""
        return OccupiedCells.from_keys(self.origin, self.cell, self.shape, self.keys[keep])

    def __len__(self) -> int:
        return len(self.keys)

    def centers(self) -> np.ndarray:
        """[U, 2] cell centers (m, float64)."""
        ix, iy = self.keys // STRIDE, self.keys % STRIDE
        return np.stack([self.origin[0] + (ix + 0.5) * self.cell,
                         self.origin[1] + (iy + 0.5) * self.cell], -1)

    def rows(self, g: np.ndarray) -> np.ndarray:
        """[M] row of the cells of floored cell coordinates g [M, 2] (float: ``floor((xy -
        origin) / cell)``), -1 where the cell is not occupied or outside the box (NaN
        coordinates are outside)."""
        Gx, Gy = self.shape
        if self.dense is not None:
            # the hot path of f_O: one cast, one unsigned bounds test per axis (a negative,
            # NaN or huge coordinate casts to a negative int, a huge unsigned one); cells
            # outside the box read the -1 kept after the box's cells
            it, ut = (np.int32, np.uint32) if Gx * Gy < 2 ** 31 else (np.int64, np.uint64)
            with np.errstate(invalid="ignore"):
                gi = np.ascontiguousarray(g.T).astype(it)
            u = gi.view(ut)
            inside = (u[0] < Gx) & (u[1] < Gy)
            flat = gi[0] * it(Gy) + gi[1]
            return np.take(self.dense, np.where(inside, flat, it(Gx * Gy)))
        if len(self.keys) == 0:
            return np.full(len(g), -1, np.int64)
        gx, gy = g[:, 0], g[:, 1]
        inside = (gx >= 0) & (gx < Gx) & (gy >= 0) & (gy < Gy)
        with np.errstate(invalid="ignore"):
            key = np.where(inside, gx.astype(np.int64) * STRIDE + gy.astype(np.int64), -1)
        pos = np.minimum(np.searchsorted(self.keys, key), len(self.keys) - 1)
        return np.where(inside & (self.keys[pos] == key), pos, -1)
