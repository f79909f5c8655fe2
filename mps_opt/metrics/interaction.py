"""Interaction features: distance to the nearest object (rounded boxes) and time to
collision with the object ahead, between evaluated agents and every simulated object.

Pairwise work is chunked over the leading sample axis so memory stays bounded for scenes of
hundreds of agents; the exact box distance is computed only for pairs whose bounding-circle
lower bound can beat the best inscribed-circle upper bound of that agent and step.
"""

from __future__ import annotations

import math

import numpy as np

EXTREMELY_LARGE_DISTANCE = 1e10
COLLISION_DISTANCE_THRESHOLD = 0.0
CORNER_ROUNDING_FACTOR = 0.7
MAX_HEADING_DIFF = math.radians(75.0)
MAX_HEADING_DIFF_FOR_SMALL_OVERLAP = math.radians(10.0)
SMALL_OVERLAP_THRESHOLD = 0.5  # m
MAXIMUM_TIME_TO_COLLISION = 5.0  # s
PAIR_BUDGET = 400_000  # pair-steps per block (about a dozen float64 temporaries each)


def blocks(S: int, T: int, pairs_per_step: int, budget: int = PAIR_BUDGET):
    """(s0, s1, t0, t1) blocks of the [S, ..., T] grid holding at most ``budget`` pair-steps
    (at least one sample-step)."""
    per_sample = max(1, pairs_per_step) * T
    if per_sample <= budget:
        ns = max(1, budget // per_sample)
        for s0 in range(0, S, ns):
            yield s0, min(S, s0 + ns), 0, T
    else:
        nt = max(1, budget // max(1, pairs_per_step))
        for s0 in range(S):
            for t0 in range(0, T, nt):
                yield s0, s0 + 1, t0, min(T, t0 + nt)


def box_corners_2d(cx, cy, half_length, half_width, heading) -> np.ndarray:
    """Corners [..., 4, 2] counter-clockwise from front-left: (+l,+w), (-l,+w), (-l,-w),
    (+l,-w) in the box frame. All inputs broadcast together."""
    c, s = np.cos(heading), np.sin(heading)
    sl = np.array([1.0, -1.0, -1.0, 1.0])
    sw = np.array([1.0, 1.0, -1.0, -1.0])
    lx = np.asarray(half_length)[..., None] * sl
    wy = np.asarray(half_width)[..., None] * sw
    x = np.asarray(cx)[..., None] + c[..., None] * lx - s[..., None] * wy
    y = np.asarray(cy)[..., None] + s[..., None] * lx + c[..., None] * wy
    return np.stack([x, y], axis=-1)


def _point_segment_distance(p, a, b):
    """|p - nearest point of segment ab|, broadcasting [..., 2]."""
    ab = b - a
    ap = p - a
    den = np.broadcast_to((ab * ab).sum(-1), ap.shape[:-1])
    num = (ap * ab).sum(-1)
    t = np.clip(np.divide(num, den, out=np.zeros(num.shape), where=den > 0), 0.0, 1.0)
    d = ap - ab * t[..., None]
    return np.sqrt((d * d).sum(-1))


def rect_signed_distance(ca: np.ndarray, cb: np.ndarray) -> np.ndarray:
    """Signed distance between convex quadrilaterals (rectangles) given by CCW corners
    ca, cb [M, 4, 2]: the gap when apart, minus the penetration depth (the smallest
    overlap over the edge normals of both) when they intersect. [M]."""
    ea = np.roll(ca, -1, axis=1) - ca
    eb = np.roll(cb, -1, axis=1) - cb
    # Separating-axis overlaps along the edge normals of both rectangles.
    axes = np.concatenate([ea[:, :2], eb[:, :2]], axis=1)  # [M, 4, 2]
    axes = np.stack([-axes[..., 1], axes[..., 0]], axis=-1)
    axes /= np.linalg.norm(axes, axis=-1, keepdims=True)
    pa = np.einsum("mkd,mvd->mkv", axes, ca)
    pb = np.einsum("mkd,mvd->mkv", axes, cb)
    overlap = np.minimum(pa.max(-1) - pb.min(-1), pb.max(-1) - pa.min(-1))  # [M, 4]
    inside = (overlap >= 0).all(axis=1)
    # Gap: the nearest pair of points of disjoint convex polygons has a vertex in it.
    ca_next = np.roll(ca, -1, axis=1)
    cb_next = np.roll(cb, -1, axis=1)
    d1 = _point_segment_distance(ca[:, :, None], cb[:, None], cb_next[:, None])  # [M,4,4]
    d2 = _point_segment_distance(cb[:, :, None], ca[:, None], ca_next[:, None])
    gap = np.minimum(d1.min(axis=(1, 2)), d2.min(axis=(1, 2)))
    return np.where(inside, -overlap.min(axis=1), gap)


def distance_to_nearest_object(x, y, heading, length, width, valid, eval_index,
                               cap: float | None = None) -> np.ndarray:
    """Signed distance (m) from each evaluated object to the nearest other valid object,
    boxes with rounded corners (core box shrunk by 0.7*min(l, w)/2 then inflated back).

    x, y, heading, valid: [S, N, T]; length, width: [N]; eval_index: [E] indices into N.
    Returns [S, E, T]; 1e10 where the agent or all others are invalid. With ``cap``, a
    value above ``cap`` may be replaced by any other value above ``cap`` (the histogram
    clips there anyway), which lets far pairs be skipped.
    """
    S, N, T = x.shape
    E = len(eval_index)
    shrink = np.minimum(length, width) * CORNER_ROUNDING_FACTOR / 2.0
    hl, hw = length / 2.0 - shrink, width / 2.0 - shrink
    outer = np.hypot(hl, hw) + shrink  # circumradius of the rounded box
    inner = np.minimum(hl, hw) + shrink  # inradius
    out = np.full((S, E, T), EXTREMELY_LARGE_DISTANCE)
    eye = eval_index[:, None] == np.arange(N)[None, :]  # [E, N]
    for s0, s1, t0, t1 in blocks(S, T, E * N):
        blk = (slice(s0, s1), slice(None), slice(t0, t1))
        xb, yb, hb, vb = x[blk], y[blk], heading[blk], valid[blk]
        ex, ey = xb[:, eval_index], yb[:, eval_index]  # [s, E, t]
        dc = np.hypot(xb[:, None] - ex[:, :, None], yb[:, None] - ey[:, :, None])
        ok = vb[:, None] & vb[:, eval_index][:, :, None] & ~eye[None, :, :, None]
        lower = np.where(ok, dc - outer[eval_index][:, None, None] - outer[None, :, None],
                         np.inf)  # [s, E, N, T]
        upper = np.where(ok, dc - inner[eval_index][:, None, None] - inner[None, :, None],
                         np.inf)
        bound = upper.min(axis=2, keepdims=True)
        if cap is not None:
            bound = np.minimum(bound, cap)
        cand = np.nonzero(ok & (lower <= bound + 1e-9))
        si, ei, ni, ti = cand
        gi = eval_index[ei]
        ca = box_corners_2d(xb[si, gi, ti], yb[si, gi, ti], hl[gi], hw[gi], hb[si, gi, ti])
        cb = box_corners_2d(xb[si, ni, ti], yb[si, ni, ti], hl[ni], hw[ni], hb[si, ni, ti])
        d = rect_signed_distance(ca, cb) - shrink[gi] - shrink[ni]
        best = np.full((s1 - s0, E, t1 - t0), np.inf)
        np.minimum.at(best, (si, ei, ti), d)
        out[s0:s1, :, t0:t1] = np.where(np.isfinite(best), best, EXTREMELY_LARGE_DISTANCE)
    return out


def time_to_collision(x, y, heading, speed, length, width, valid, eval_index) -> np.ndarray:
    """Time (s) until each evaluated object reaches the nearest valid object ahead of it at
    constant speeds, capped at 5 s (also when nothing is ahead or it is not closing in).

    "Ahead": the other box's nearest corner is beyond the ego's front (longitudinal gap
    > 0), it overlaps the ego's straight trail laterally, and the unwrapped absolute
    heading difference is at most 75 degrees (10 degrees when the lateral overlap is under
    0.5 m). x, y, heading, speed, valid: [S, N, T]; length, width: [N]. Returns [S, E, T].
    The ego's own validity is not checked (the scorer masks it).
    """
    S, N, T = x.shape
    E = len(eval_index)
    out = np.full((S, E, T), MAXIMUM_TIME_TO_COLLISION)
    cos_h, sin_h = np.cos(heading), np.sin(heading)
    for s0, s1, t0, t1 in blocks(S, T, E * N):
        blk = (slice(s0, s1), slice(None), slice(t0, t1))
        xb, yb, hb, vb, sb = x[blk], y[blk], heading[blk], valid[blk], speed[blk]
        cb, snb = cos_h[blk], sin_h[blk]
        eh = hb[:, eval_index][:, :, None]  # [s, E, 1, t]
        c, s = cb[:, eval_index][:, :, None], snb[:, eval_index][:, :, None]
        yaw_diff = np.abs(hb[:, None] - eh)  # [s, E, N, t], not wrapped
        # |cos|, |sin| of the difference from the angle-difference identities (no trig on
        # the pairs).
        ac = np.abs(c * cb[:, None] + s * snb[:, None])
        as_ = np.abs(snb[:, None] * c - cb[:, None] * s)
        ol, ow = (length / 2.0)[None, None, :, None], (width / 2.0)[None, None, :, None]
        long_off = ol * ac + ow * as_
        lat_off = ol * as_ + ow * ac
        dx = xb[:, None] - xb[:, eval_index][:, :, None]
        dy = yb[:, None] - yb[:, eval_index][:, :, None]
        rel_long = c * dx + s * dy
        rel_lat = -s * dx + c * dy
        long_dist = rel_long - (length[eval_index] / 2.0)[None, :, None, None] - long_off
        lat_overlap = np.abs(rel_lat) - (width[eval_index] / 2.0)[None, :, None, None] - lat_off
        follow = ((long_dist > 0.0) & (yaw_diff <= MAX_HEADING_DIFF) & (lat_overlap < 0.0)
                  & ((lat_overlap < -SMALL_OVERLAP_THRESHOLD)
                     | (yaw_diff <= MAX_HEADING_DIFF_FOR_SMALL_OVERLAP))
                  & vb[:, None])
        masked = np.where(follow, long_dist, np.inf)
        j = masked.argmin(axis=2)  # [s, E, T]
        dist = np.take_along_axis(masked, j[:, :, None], axis=2)[:, :, 0]
        ahead_speed = np.take_along_axis(
            np.broadcast_to(sb[:, None], masked.shape), j[:, :, None], axis=2)[:, :, 0]
        rel_speed = sb[:, eval_index] - ahead_speed
        with np.errstate(divide="ignore", invalid="ignore"):
            ttc = np.where(np.isfinite(dist) & (rel_speed > 0.0),
                           np.minimum(dist / rel_speed, MAXIMUM_TIME_TO_COLLISION),
                           MAXIMUM_TIME_TO_COLLISION)
        out[s0:s1, :, t0:t1] = ttc
    return out
