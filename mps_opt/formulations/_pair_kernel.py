"""Compiled search of scp's near agent pairs: the box separation of every present pair
and step within reach, in one pass (numba, serial: it runs inside scp's forked candidate
workers, where numba's parallel layer must not run).

It computes what the numpy path of :func:`mps_opt.formulations._scp._pairs_numpy` does
(the separating-axis test of :func:`mps_opt.formulations._boxes.separation`), operation
for operation in the same order, so the results are the same to the bit; a test checks
this on real candidates. The cosines and sines of the headings come from numpy (numba's
could differ from numpy's in the last bit). A merit and a linearization of a 50-agent
candidate each call it once: the numpy path made some 80 small array operations a call
(1.0-1.1 ms at 50 agents), this pass takes 0.15-0.23 ms.
"""

from __future__ import annotations

import math

import numba
import numpy as np


@numba.njit(cache=True, nogil=True)
def _extent(a0, a1, c, s, half_l, half_w):
    # half_extent of _boxes: (L/2) |n . u| + (W/2) |n . v|, u = (c, s), v = (-s, c)
    return half_l * abs(a0 * c + a1 * s) + half_w * abs(a0 * -s + a1 * c)


@numba.njit(cache=True, nogil=True)
def near_pairs(xy, cos_h, sin_h, length, width, diag, disc, use_disc, present, reach):
    """(i, j, t, sep, axis [P, 2], ext_i, ext_j) of the unordered present pairs (i < j)
    and steps t whose centres are within ``diag_i + diag_j + reach`` (m), in the order
    (i, j, t); sep: box separation, axis: its unit axis pointing from j to i, ext_i,
    ext_j: the boxes' half extents along it (discs where ``use_disc`` and ``disc[a, t]``).

    xy [N, F, 2] (m), cos_h, sin_h [N, F] of the box headings, length, width, diag [N]
    (m; diag the half diagonal), disc [N, F] bool (read only with use_disc), present [N].
    """
    N, F = xy.shape[0], xy.shape[1]
    lo = np.empty((N, 2))
    hi = np.empty((N, 2))
    for a in range(N):
        for ax in range(2):
            m = xy[a, 0, ax]
            M = m
            for t in range(1, F):
                v = xy[a, t, ax]
                if v != v:  # NaN: as numpy's min / max, which propagate it
                    m = v
                    M = v
                    break
                if v < m:
                    m = v
                if v > M:
                    M = v
            lo[a, ax] = m
            hi[a, ax] = M
    # pass 1: the pairs whose position boxes over the horizon, grown by the reach, meet
    # (the others are never near: most pairs of a scene), in the order (i, j), and the
    # count of their near steps
    ci_ = np.empty(N * (N - 1) // 2, np.int64)
    cj_ = np.empty(N * (N - 1) // 2, np.int64)
    npairs = 0
    count = 0
    for i in range(N):
        if not present[i]:
            continue
        for j in range(i + 1, N):
            if not present[j]:
                continue
            r = diag[i] + diag[j] + reach
            if not (lo[i, 0] - hi[j, 0] < r and lo[j, 0] - hi[i, 0] < r
                    and lo[i, 1] - hi[j, 1] < r and lo[j, 1] - hi[i, 1] < r):
                continue
            ci_[npairs], cj_[npairs] = i, j
            npairs += 1
            r2 = r * r
            for t in range(F):
                d0 = xy[i, t, 0] - xy[j, t, 0]
                d1 = xy[i, t, 1] - xy[j, t, 1]
                if d0 * d0 + d1 * d1 < r2:
                    count += 1
    oi = np.empty(count, np.int64)
    oj = np.empty(count, np.int64)
    ot = np.empty(count, np.int64)
    sep = np.empty(count)
    axis = np.empty((count, 2))
    ext_i = np.empty(count)
    ext_j = np.empty(count)
    ax0 = np.empty(5)
    ax1 = np.empty(5)
    n = 0
    # pass 2: the separation of each near step of those pairs
    for p in range(npairs):
        i, j = ci_[p], cj_[p]
        r = diag[i] + diag[j] + reach
        r2 = r * r
        hli, hwi = 0.5 * length[i], 0.5 * width[i]
        hlj, hwj = 0.5 * length[j], 0.5 * width[j]
        for t in range(F):
            d0 = xy[i, t, 0] - xy[j, t, 0]
            d1 = xy[i, t, 1] - xy[j, t, 1]
            if not d0 * d0 + d1 * d1 < r2:
                continue
            ci, si = cos_h[i, t], sin_h[i, t]
            cj, sj = cos_h[j, t], sin_h[j, t]
            # candidate axes: u_i, v_i, u_j, v_j, and with discs the centre direction
            ax0[0], ax1[0] = ci, si
            ax0[1], ax1[1] = -si, ci
            ax0[2], ax1[2] = cj, sj
            ax0[3], ax1[3] = -sj, cj
            A = 4
            if use_disc:
                nd = math.hypot(d0, d1)
                if nd > 1e-9:
                    q = max(nd, 1e-12)
                    ax0[4], ax1[4] = d0 / q, d1 / q
                else:
                    ax0[4], ax1[4] = ci, si
                A = 5
            disc_i = use_disc and disc[i, t]
            disc_j = use_disc and disc[j, t]
            best = -1
            bgap = 0.0
            bproj = 0.0
            bei = 0.0
            bej = 0.0
            for a in range(A):
                proj = ax0[a] * d0 + ax1[a] * d1
                ei = diag[i] if disc_i else _extent(ax0[a], ax1[a], ci, si, hli, hwi)
                ej = diag[j] if disc_j else _extent(ax0[a], ax1[a], cj, sj, hlj, hwj)
                gap = abs(proj) - (ei + ej)
                if best < 0 or gap > bgap:  # the first largest, as numpy's argmax
                    best, bgap, bproj, bei, bej = a, gap, proj, ei, ej
            sign = 1.0 if bproj >= 0 else -1.0
            oi[n], oj[n], ot[n] = i, j, t
            sep[n] = bgap
            axis[n, 0] = ax0[best] * sign
            axis[n, 1] = ax1[best] * sign
            ext_i[n], ext_j[n] = bei, bej
            n += 1
    return oi, oj, ot, sep, axis, ext_i, ext_j
