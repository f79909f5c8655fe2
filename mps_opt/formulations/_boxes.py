"""Box geometry for the joint formulations: separating-axis tests between agent boxes.

For two boxes (centers c_i, c_j, headings, lengths, widths) and a unit axis n, the gap
along n is ``|n . (c_i - c_j)| - h_i(n) - h_j(n)`` with ``h(n) = (L/2)|n.u| + (W/2)|n.v|``
the box's half extent along n (u the heading direction, v its left normal). By the
separating axis theorem the boxes are disjoint iff the gap is positive along one of the
four edge normals (u_i, v_i, u_j, v_j); the largest of these gaps, the *separation*, is
a lower bound of the distance between disjoint boxes and minus the penetration depth
along the best axis for overlapping ones.

A linear row ``n . (c_i - c_j) >= h_i(n) + h_j(n) + margin`` with n fixed (and headings
fixed) is then a separating-hyperplane constraint: satisfying it guarantees the boxes are
apart by at least the margin along n.
"""

from __future__ import annotations

import numpy as np


def dot2(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """[...] dot products of 2-vectors a, b [..., 2] (broadcast): what ``(a * b).sum(-1)``
    gives, bit for bit (a sum of two terms is one addition either way), without numpy's
    reduction over a length-2 axis, which costs several times the arithmetic."""
    return a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1]


def box_axes(heading: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(u, v) [..., 2]: heading direction and its left normal."""
    c, s = np.cos(heading), np.sin(heading)
    return np.stack([c, s], -1), np.stack([-s, c], -1)


def half_extent(n: np.ndarray, heading: np.ndarray, length, width, disc=None) -> np.ndarray:
    """[...] half extent of boxes along unit axes n [..., 2]; where ``disc`` is True the
    box is replaced by its circumscribed disc (extent = half diagonal along every axis,
    whatever the heading)."""
    c, s = np.cos(heading), np.sin(heading)  # u = (c, s), v = (-s, c): box_axes
    n0, n1 = n[..., 0], n[..., 1]
    ext = 0.5 * np.asarray(length) * np.abs(n0 * c + n1 * s) + \
        0.5 * np.asarray(width) * np.abs(n0 * -s + n1 * c)
    if disc is None:
        return ext
    return np.where(disc, 0.5 * np.hypot(length, width), ext)


def separation(ci, cj, hi, hj, li, wi, lj, wj, disc_i=None, disc_j=None):
    """(separation [...], axis [..., 2]) of box pairs; the axis points from j to i (so the
    row ``axis . (c_i - c_j) >= h_i + h_j + margin`` pushes them apart). Discs (see
    :func:`half_extent`) add the centre direction as a candidate axis; the gap along any
    axis is a valid lower bound of the separation, so the maximum is conservative."""
    d = np.asarray(ci) - np.asarray(cj)
    ui, vi = box_axes(hi)
    uj, vj = box_axes(hj)
    cand = [ui, vi, uj, vj]
    if disc_i is not None or disc_j is not None:
        nd = np.hypot(d[..., 0], d[..., 1])[..., None]
        cand.append(np.where(nd > 1e-9, d / np.maximum(nd, 1e-12), ui))
    axes = np.stack(cand, -2)  # [..., A, 2]
    proj = dot2(axes, d[..., None, :])  # [..., A]
    di = None if disc_i is None else np.asarray(disc_i)[..., None]
    dj = None if disc_j is None else np.asarray(disc_j)[..., None]
    ext = (half_extent(axes, np.asarray(hi)[..., None], np.asarray(li)[..., None],
                       np.asarray(wi)[..., None], di)
           + half_extent(axes, np.asarray(hj)[..., None], np.asarray(lj)[..., None],
                         np.asarray(wj)[..., None], dj))
    gaps = np.abs(proj) - ext
    best = gaps.argmax(-1)
    sep = np.take_along_axis(gaps, best[..., None], -1)[..., 0]
    axis = np.take_along_axis(axes, best[..., None, None], -2)[..., 0, :]
    sign = np.where(np.take_along_axis(proj, best[..., None], -1)[..., 0] >= 0, 1.0, -1.0)
    return sep, axis * sign[..., None]


def overlapping_pairs(xy, heading, length, width, present=None, margin: float = 0.0):
    """(i, j, t, separation) of unordered agent pairs whose boxes overlap (separation <
    -margin... i.e. < margin when margin is given as a clearance) at each step.

    xy [N, F, 2], heading [N, F], length, width [N], present [N] (None: all).
    """
    N, F = heading.shape
    iu, ju = np.triu_indices(N, 1)
    if present is not None:
        keep = np.asarray(present)[iu] & np.asarray(present)[ju]
        iu, ju = iu[keep], ju[keep]
    if len(iu) == 0:
        e = np.zeros(0, np.int64)
        return e, e, e, np.zeros(0)
    diag = 0.5 * np.hypot(length, width)
    d = xy[iu] - xy[ju]  # [P, F, 2]
    near = dot2(d, d) < ((diag[iu] + diag[ju] + margin) ** 2)[:, None]
    p, t = np.nonzero(near)
    i, j = iu[p], ju[p]
    sep, _ = separation(xy[i, t], xy[j, t], heading[i, t], heading[j, t], length[i],
                        width[i], length[j], width[j])
    hit = sep < margin
    return i[hit], j[hit], t[hit], sep[hit]


def count_overlaps(xy, heading, length, width, present=None) -> int:
    """Number of (unordered pair, step) whose boxes overlap (xy [N, F, 2])."""
    return int(len(overlapping_pairs(xy, heading, length, width, present)[0]))
