"""Map features: signed distance to the road edge and red-light violations.

Both need "the nearest segment" of many polylines for many query points. The official code
compares every point with every (padded) segment; here the shared road-edge index's
:func:`~mps_opt.map.road_edges.nearest_segment` gives the same answer (a KD-tree proposes
the k nearest segments and a bound certifies that no other segment can be closer; ties go
to the lowest segment index, as with the official argmin).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mps_opt.map.road_edges import nearest_segment

EXTREMELY_LARGE_DISTANCE = 1e10
OFFROAD_DISTANCE_THRESHOLD = 0.0
Z_STRETCH = 3.0
CYCLIC_TOLERANCE_M2 = 1.0


def _cross(a, b):
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def _dot(a, b):
    return a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1]


def _safe_div(a, b):
    """a / b, 0 where b == 0 (TensorFlow's divide_no_nan)."""
    return np.divide(a, b, out=np.zeros(np.broadcast(a, b).shape), where=b != 0)


@dataclass(frozen=True)
class RoadEdges:
    """The valid road-edge segments in the official (polyline, segment) order, with the
    neighbours needed for the sign at segment ends.

    start, end: [M, 3]; prior_start/prior_end, next_start/next_end: [M, 3]; has_prior,
    has_next: [M] bool (neighbour used for the sign); convex_before, convex_after: [M]
    bool (the polyline turns left at the start / end vertex).
    """

    start: np.ndarray
    end: np.ndarray
    prior_start: np.ndarray
    prior_end: np.ndarray
    next_start: np.ndarray
    next_end: np.ndarray
    has_prior: np.ndarray
    has_next: np.ndarray
    convex_before: np.ndarray
    convex_after: np.ndarray

    @classmethod
    def from_polylines(cls, polylines: list[np.ndarray]) -> "RoadEdges":
        """polylines: [P_i, 3] arrays; those with fewer than 2 points are skipped.

        The official code pads all polylines to the longest; a cyclic polyline (first
        and last point within 1 m) wraps around only when it is the longest (unpadded)
        one, because the wrap reads the padded last segment otherwise. A non-cyclic end
        takes its own sign.
        """
        polys = [np.asarray(p, np.float64) for p in polylines if len(p) >= 2]
        if not polys:
            raise ValueError("no road edges")
        max_len = max(len(p) for p in polys)
        rows = []
        for p in polys:
            seg_s, seg_e = p[:-1], p[1:]
            m = len(seg_s)
            cyclic = ((p[0] - p[-1]) ** 2).sum() < CYCLIC_TOLERANCE_M2
            wraps = cyclic and len(p) == max_len
            idx = np.arange(m)
            prior = np.where(idx > 0, idx - 1, m - 1)
            nxt = np.where(idx < m - 1, idx + 1, 0)
            has_prior = (idx > 0) | wraps
            has_next = (idx < m - 1) | wraps
            d = (seg_e - seg_s)[:, :2]
            # convexity at the start vertex of segment i: turn from its prior to it. The
            # padded neighbours of the official code only matter where the flag is unused.
            convex_before = _cross(d[prior], d) > 0
            convex_after = _cross(d, d[nxt]) > 0
            rows.append((seg_s, seg_e, seg_s[prior], seg_e[prior], seg_s[nxt], seg_e[nxt],
                         has_prior, has_next, convex_before, convex_after))
        cols = [np.concatenate(c) for c in zip(*rows)]
        return cls(*cols)

    def signed_distance(self, points: np.ndarray, z_stretch: float = Z_STRETCH) -> np.ndarray:
        """Signed 2-D distance (m) of points [P, 3] to the edge: negative on the left of the
        polyline direction (on-road), positive on the right. The segment is chosen by the
        3-D distance with z scaled by ``z_stretch`` (so an overpass edge is not picked)."""
        pts = np.asarray(points, np.float64)
        a3, ab3 = self.start, self.end - self.start
        len2 = _dot(ab3, ab3)
        inv2 = np.divide(1.0, len2, out=np.zeros_like(len2), where=len2 != 0)
        zs2 = z_stretch * z_stretch

        def dist2(qi, c):  # squared stretched distance to the 2-D projection point
            q = pts[qi]
            apx = q[:, 0, None] - a3[c, 0]
            apy = q[:, 1, None] - a3[c, 1]
            apz = q[:, 2, None] - a3[c, 2]
            bx, by, bz = ab3[c, 0], ab3[c, 1], ab3[c, 2]
            t = np.clip((apx * bx + apy * by) * inv2[c], 0.0, 1.0)
            rx, ry, rz = apx - bx * t, apy - by * t, apz - bz * t
            return rx * rx + ry * ry + zs2 * rz * rz

        stretch = np.array([1.0, 1.0, z_stretch])
        half = 0.5 * np.linalg.norm(ab3 * stretch, axis=1)
        # Squared distances order like distances; the bound is on the distance, so the
        # certificate is applied to sqrt via a wrapper.
        i = nearest_segment(pts * stretch, (self.start + 0.5 * ab3) * stretch, half,
                            lambda qi, c: np.sqrt(dist2(qi, c)))
        a, b = self.start[i], self.end[i]
        ab, aq = (b - a)[:, :2], (pts - a)[:, :2]
        rel_t = _safe_div(_dot(aq, ab), _dot(ab, ab))
        n = np.sign(_cross(aq, ab))
        n_prior = np.sign(_cross((pts - self.prior_start[i])[:, :2],
                                 (self.prior_end[i] - self.prior_start[i])[:, :2]))
        n_next = np.sign(_cross((pts - self.next_start[i])[:, :2],
                                (self.next_end[i] - self.next_start[i])[:, :2]))
        before = np.where(self.convex_before[i], np.maximum(n, n_prior), np.minimum(n, n_prior))
        after = np.where(self.convex_after[i], np.maximum(n, n_next), np.minimum(n, n_next))
        sign = np.where((rel_t < 0) & self.has_prior[i], before,
                        np.where((rel_t > 1) & self.has_next[i], after, n))
        r = aq - ab * np.clip(rel_t, 0.0, 1.0)[:, None]
        return sign * np.sqrt((r * r).sum(-1))


def distance_to_road_edge(x, y, z, heading, length, width, height, valid,
                          edges: RoadEdges) -> np.ndarray:
    """Max over the 4 bottom corners of the sharp box of the signed road-edge distance.

    x, y, z, heading, valid: [S, E, T] (evaluated agents); length, width, height: [E].
    Returns [S, E, T]; -1e10 where invalid.
    """
    from mps_opt.metrics.interaction import box_corners_2d

    L, W, H = (np.broadcast_to(np.asarray(v)[None, :, None], x.shape)
               for v in (length, width, height))
    corners = box_corners_2d(x, y, L / 2.0, W / 2.0, heading)  # [S, E, T, 4, 2]
    cz = np.broadcast_to((z - H / 2.0)[..., None], corners.shape[:-1])
    pts = np.concatenate([corners, cz[..., None]], axis=-1).reshape(-1, 3)
    d = edges.signed_distance(pts).reshape(corners.shape[:-1]).max(axis=-1)
    return np.where(valid, d, -EXTREMELY_LARGE_DISTANCE)


# ---------------------------------------------------------------- traffic lights

STOP_STATES = (1, 4)  # LANE_STATE_ARROW_STOP, LANE_STATE_STOP
SURFACE_STREET = 2


@dataclass(frozen=True)
class LaneSegments:
    """Surface-street lanes as the official traffic-light code sees them: each lane padded
    with (0, 0) points to the longest, a segment counting when its start point is real, so
    a lane shorter than the longest gets one extra segment from its last point to the
    origin. start, end: [M, 2]; lane: [M] lane row; local: [M] segment index in the lane;
    lane_ids: [R]; rows: [R, max_len, 2] padded points; row_len: [R]."""

    start: np.ndarray
    end: np.ndarray
    lane: np.ndarray
    local: np.ndarray
    lane_ids: np.ndarray
    rows: np.ndarray
    row_len: np.ndarray

    @classmethod
    def from_lanes(cls, lanes) -> "LaneSegments | None":
        """lanes: objects with ``id``, ``points`` [P, 3] and ``lane_type``."""
        use = [ln for ln in lanes if ln.lane_type == SURFACE_STREET and len(ln.points) >= 2]
        if not use:
            return None
        max_len = max(len(ln.points) for ln in use)
        rows = np.zeros((len(use), max_len, 2))
        row_len = np.array([len(ln.points) for ln in use])
        for r, ln in enumerate(use):  # float32 as the official tensors
            rows[r, :len(ln.points)] = np.asarray(ln.points, np.float32)[:, :2]
        lane, local = np.nonzero(np.arange(max_len - 1)[None, :] < row_len[:, None])
        return cls(rows[lane, local], rows[lane, local + 1], lane, local,
                   np.array([ln.id for ln in use], np.int64), rows, row_len)


def _lane_distance(q, a, b):
    """The official lane-matching distance |(q - a) + t (b - a)|, t the clipped projection
    parameter (sic: a plus sign, reproduced as the official code computes it). Since t > 0
    only when (q - a).(b - a) > 0, it is never below |q - a|."""
    ab, aq = b - a, q - a
    t = np.clip(_safe_div(_dot(aq, ab), _dot(ab, ab)), 0.0, 1.0)
    r = aq + ab * t[..., None]
    return np.sqrt((r * r).sum(-1))


def match_lanes(points: np.ndarray, lanes: LaneSegments) -> np.ndarray:
    """Lane id [P] of each point [P, 2]: the lane of the segment nearest by the official
    lane-matching distance (:func:`_lane_distance`), over the padded segments."""
    # That distance is never below the distance to the segment start, so the starts serve
    # as references with a zero offset.
    k = nearest_segment(points, lanes.start, np.zeros(len(lanes.start)),
                        lambda qi, c: _lane_distance(points[qi][:, None], lanes.start[c],
                                                     lanes.end[c]))
    return lanes.lane_ids[lanes.lane[k]]


def red_light_violation(x, y, valid, lanes: LaneSegments | None, lights) -> np.ndarray:
    """Per step: the agent's lane (nearest lane segment) has a red signal (STOP or
    ARROW_STOP) and the agent crossed that signal's stop point since the previous step.

    x, y, valid: [S, E, T]; lights: TrafficLights with [T, L] arrays. Returns [S, E, T].
    """
    S, E, T = x.shape
    out = np.zeros((S, E, T), dtype=bool)
    if lanes is None or not lights.valid.any():
        return out
    # Dense [T, U] signal table over every lane that ever has a signal; a lane without a
    # state at a step has state 0 and stop point (0, 0), as in the official tensors.
    used = lights.lane_id[lights.valid]
    uniq = np.unique(used)
    U = len(uniq)
    state = np.zeros((T, U), np.int64)
    stop = np.zeros((T, U, 2))
    tt, kk = np.nonzero(lights.valid[:T])
    col = np.searchsorted(uniq, lights.lane_id[tt, kk])
    state[tt, col] = lights.state[tt, kk]
    stop[tt, col] = lights.stop_point[tt, kk, :2].astype(np.float32)
    is_stop = np.isin(state, STOP_STATES)
    # The signal's lane row (the first with that id) and its stop-point segment per step.
    match = lanes.lane_ids[None, :] == uniq[:, None]
    lane_ok = match.any(axis=1)
    row = match.argmax(axis=1)  # [U]
    rows = lanes.rows[row]  # [U, Lmax, 2]
    nseg = rows.shape[1] - 1
    seg_valid = np.arange(nseg)[None, :] < lanes.row_len[row][:, None]  # start real
    d = _lane_distance(stop[:, :, None], rows[None, :, :-1], rows[None, :, 1:])  # [T,U,nseg]
    d = np.where(seg_valid[None], d, EXTREMELY_LARGE_DISTANCE)
    j = d.argmin(axis=-1)  # [T, U]
    uu = np.arange(U)[None, :]
    sp_a, sp_b = rows[uu, j], rows[uu, j + 1]  # [T, U, 2]
    ab = sp_b - sp_a
    len2 = _dot(ab, ab)
    stop_t = _safe_div(_dot(stop - sp_a, ab), len2)  # [T, U]
    # The agent's lane per step.
    lane_id = match_lanes(np.stack([x, y], axis=-1).reshape(-1, 2), lanes).reshape(S, E, T)
    obj_t = _safe_div(_dot(np.stack([x, y], -1)[..., None, :] - sp_a, ab), len2)  # [S,E,T,U]
    behind = obj_t < stop_t
    ahead = obj_t > stop_t
    crossed = np.zeros_like(behind)
    crossed[:, :, 1:] = behind[:, :, :-1] & ahead[:, :, 1:]
    hit = ((lane_id[..., None] == uniq) & is_stop & lane_ok & crossed).any(axis=-1)
    return hit & valid
