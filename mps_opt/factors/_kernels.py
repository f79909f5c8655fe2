"""The compiled inner loops of the scorer (numba): the pairwise tables of
:func:`mps_opt.factors.pairwise.pair_tables`; the joint scorer's passes over the states
(:func:`~mps_opt.factors.scoring.field_energies`: headings, f_O and the f_C layout, then
f_C, which :func:`~mps_opt.factors.scoring.collision_energy` also uses);
:func:`~mps_opt.factors.scoring.obstacle_energy` from given headings; and the smooth
energies of :func:`~mps_opt.factors.smooth.smoothing_energies`.

``_box_min_m2`` is the scalar form of :func:`mps_opt.factors.scoring.box_min_m2` (the
smallest squared Mahalanobis radius of the 9 box points of agent m in agent i's field);
tests check the tables against the joint scorer, which uses the array form.
"""

from __future__ import annotations

import numba
import numpy as np

from mps_opt.compiled import launch as _launch
from mps_opt.spatial import dense_row


@numba.njit(cache=True, inline="always")
def _box_min_m2(dx, dy, ci, si, cm, sm, isl_i, isw_i, hl_m, hw_m):
    cx = (dx * ci + dy * si) * isl_i
    cy = (dy * ci - dx * si) * isw_i
    cd = cm * ci + sm * si
    sd = sm * ci - cm * si
    e1x = hl_m * cd * isl_i
    e1y = hl_m * sd * isw_i
    e2x = -hw_m * sd * isl_i
    e2y = hw_m * cd * isw_i
    cc = cx * cx + cy * cy
    E1 = e1x * e1x + e1y * e1y
    E2 = e2x * e2x + e2y * e2y
    p = cx * e1x + cy * e1y
    q = cx * e2x + cy * e2y
    r = e1x * e2x + e1y * e2y
    best = cc + min(0.0, E1 - 2.0 * abs(p))
    base = cc + E2
    best = min(best, base + 2.0 * q + min(0.0, E1 - 2.0 * abs(p + r)))
    best = min(best, base - 2.0 * q + min(0.0, E1 - 2.0 * abs(p - r)))
    return best


@numba.njit(cache=True, inline="always")
def _cell_min_m2(table_xy, u, x, y, c, s, il, iw):
    """The smallest m^2 of the points table_xy[u] in the field of a state at (x, y) with
    heading cos / sin (c, s) and inverse sigmas il, iw (float32 arithmetic)."""
    best = np.inf
    for r in range(table_xy.shape[1]):
        dx = table_xy[u, r, 0] - x
        dy = table_xy[u, r, 1] - y
        a = (dx * c + dy * s) * il
        b = (dy * c - dx * s) * iw
        m2 = a * a + b * b
        if m2 < best:
            best = m2
    return best


@numba.njit(cache=True, parallel=True)
def _fill_tables(px, py, cs, sn, valid, agent, ek, ei, em, ptr, steps, thr2, c2, table):
    """table[e, a, b] += v_im^2 + v_mi^2 over the near steps of edge e.

    px, py, cs, sn: [K, N, F, M] positions and cos / sin of headings (padding slots: NaN
    positions); valid [K, N, M]; agent [N, 4]: 1/sigma_l, 1/sigma_w, half length, half
    width; ek, ei, em [E]: rollout and agents of each edge; ptr [E + 1], steps: the edge's
    near steps (CSR); thr2 [E]: squared centre distance beyond which a pair has no energy;
    c2: cutoff^2. Each edge is summed by one thread in (step, a, b) order.
    """
    E = ek.shape[0]
    M = table.shape[1]
    cut = np.sqrt(c2)
    for e in numba.prange(E):
        k, i, m = ek[e], ei[e], em[e]
        isl_i, isw_i, hl_i, hw_i = agent[i, 0], agent[i, 1], agent[i, 2], agent[i, 3]
        isl_m, isw_m, hl_m, hw_m = agent[m, 0], agent[m, 1], agent[m, 2], agent[m, 3]
        lim = thr2[e]
        # exact skip per direction: the other's box lies within its half diagonal of its
        # centre, so no box point is inside the cutoff if the whitened centre is farther
        # than cutoff + that radius (whitened)
        r_m = np.sqrt(hl_m * hl_m + hw_m * hw_m) * max(isl_i, isw_i)
        r_i = np.sqrt(hl_i * hl_i + hw_i * hw_i) * max(isl_m, isw_m)
        cut_im = (cut + r_m) * (cut + r_m)
        cut_mi = (cut + r_i) * (cut + r_i)
        acc = table[e]
        near_a = np.empty(M * M, np.int64)
        near_b = np.empty(M * M, np.int64)
        for s in range(ptr[e], ptr[e + 1]):
            t = steps[s]
            xi, yi, ci, si = px[k, i, t], py[k, i, t], cs[k, i, t], sn[k, i, t]
            xm, ym, cm, sm = px[k, m, t], py[k, m, t], cs[k, m, t], sn[k, m, t]
            # pass 1 (branch-free, vectorizes): the candidate pairs with close centres;
            # NaN padding compares False
            n = 0
            for a in range(M):
                xa = xi[a]
                ya = yi[a]
                for b in range(M):
                    dx = xm[b] - xa
                    dy = ym[b] - ya
                    near_a[n] = a
                    near_b[n] = b
                    n += dx * dx + dy * dy < lim
            # pass 2: the fields of those pairs, both directions
            for q in range(n):
                a = near_a[q]
                b = near_b[q]
                dx = xm[b] - xi[a]
                dy = ym[b] - yi[a]
                w = 0.0
                ux = (dx * ci[a] + dy * si[a]) * isl_i
                uy = (dy * ci[a] - dx * si[a]) * isw_i
                if ux * ux + uy * uy < cut_im:
                    m2 = _box_min_m2(dx, dy, ci[a], si[a], cm[b], sm[b], isl_i, isw_i,
                                     hl_m, hw_m)
                    if m2 < c2:
                        w += np.exp(-m2)
                ux = (dx * cm[b] + dy * sm[b]) * isl_m
                uy = (dy * cm[b] - dx * sm[b]) * isw_m
                if ux * ux + uy * uy < cut_mi:
                    m2 = _box_min_m2(-dx, -dy, cm[b], sm[b], ci[a], si[a], isl_m, isw_m,
                                     hl_i, hw_i)
                    if m2 < c2:
                        w += np.exp(-m2)
                acc[a, b] += np.float32(w)


@numba.njit(cache=True, parallel=True)
def _obstacle_fields(p, c, s, cells, table_xy, lower, agent, start, N, F, c2, out):
    """out[q] = exp(-min m^2) over the nearby road-edge points of state q (0 beyond the
    cutoff), for states q = start + 0.. of a flat [K, J, N, F] array.

    p [Q, 2], c, s [Q]: positions and cos / sin of headings; cells [Q]: table row of each
    state's cell (-1: no point); table_xy [U, k, 2]; lower [U]: a lower bound on the
    distance from any point of a cell to its points; agent [N, 3]: 1/sigma_l, 1/sigma_w,
    reach (m).
    """
    Q = p.shape[0]
    for q in numba.prange(Q):
        u = cells[q]
        if u < 0:
            continue
        n = ((start + q) // F) % N
        if lower[u] >= agent[n, 2]:  # no point of the cell within the field's reach
            continue
        best = _cell_min_m2(table_xy, u, p[q, 0], p[q, 1], c[q], s[q], agent[n, 0],
                            agent[n, 1])
        if best < c2:
            out[q] = np.exp(-best)


def fill_tables(*args):
    """:func:`_fill_tables`, one launch at a time."""
    _launch(_fill_tables, args)


def obstacle_fields(*args):
    """:func:`_obstacle_fields`, one launch at a time."""
    _launch(_obstacle_fields, args)


# --- the joint scorer's one pass over the states (headings, f_O, the f_C layout) ----------


@numba.njit(cache=True, parallel=True)
def _state_pass(st, h0, ms2, cells, dense, grid, table_xy, lower, agent, c2, ob, px, py, cs,
                sn):
    """Headings, f_O and the f_C layout of the states, one thread per (k, j, n) row.

    st [K, J, N, F, 4] states (m, m/s; frame of the road-edge index); h0 [K, N] (rad)
    heading before the first step; ms2: min_speed^2 in st's dtype (slower states hold
    the heading, as :func:`mps_opt.kinematics.heading_from_velocity`).
    f_O (skipped when table_xy has no rows): cells [K * J * N * F] table row of each
    state's cell, or empty: looked up here in dense [Gx * Gy + 1] with grid (origin x,
    origin y, 1 / cell, Gx, Gy) as :meth:`OccupiedCells.rows` does; table_xy [U, k, 2],
    lower [U], agent [N, 3], c2 as :func:`_obstacle_fields`. ob [K, J, N] float64 (out):
    the sum over steps of exp(-min m^2).
    px, py, cs, sn [K, N, F, J] float32 (out): positions and cos / sin of the headings in
    the layout of :func:`_collision_pass`.
    """
    K, J, N, F = st.shape[0], st.shape[1], st.shape[2], st.shape[3]
    use_ob = table_xy.shape[0] > 0
    lookup = cells.shape[0] == 0
    ox, oy, inv_cell = np.float32(grid[0]), np.float32(grid[1]), np.float32(grid[2])
    Gx, Gy = grid[3], grid[4]
    for r in numba.prange(K * N * J):  # j fastest: neighbouring rows share layout lines
        k = r // (N * J)
        n = (r // J) % N
        j = r % J
        h = np.float32(h0[k, n])
        c = np.cos(h)
        s = np.sin(h)
        acc = 0.0
        for t in range(F):
            vx = st[k, j, n, t, 2]
            vy = st[k, j, n, t, 3]
            if vx * vx + vy * vy >= ms2:
                # cos / sin of the velocity direction without the angle: v / |v| (float64,
                # then rounded: within float32 rounding of cos(atan2(vy, vx)))
                wx = np.float64(vx)
                wy = np.float64(vy)
                iv = 1.0 / np.sqrt(wx * wx + wy * wy)
                c = np.float32(wx * iv)
                s = np.float32(wy * iv)
            x = np.float32(st[k, j, n, t, 0])
            y = np.float32(st[k, j, n, t, 1])
            px[k, n, t, j] = x
            py[k, n, t, j] = y
            cs[k, n, t, j] = c
            sn[k, n, t, j] = s
            if not use_ob:
                continue
            if lookup:
                u = dense_row(dense, ox, oy, inv_cell, Gx, Gy, x, y)
            else:
                u = cells[((k * J + j) * N + n) * F + t]
            if u < 0 or lower[u] >= agent[n, 2]:  # no point within the field's reach
                continue
            best = _cell_min_m2(table_xy, u, x, y, c, s, agent[n, 0], agent[n, 1])
            if best < c2:
                acc += np.float64(np.float32(np.exp(-best)))
        ob[k, j, n] = acc


@numba.njit(cache=True, parallel=True)
def _collision_pass(px, py, cs, sn, agent, thr2, pres, c2, out):
    """The joint scorer's f_C with its pruning, parallel over rollouts: out[k, j, i] +=
    v_im^2 and out[k, j, m] += v_mi^2 for every near (k, pair, t) and every joint sample
    j (both agents take sample j).

    px, py, cs, sn [K, N, F, J] float32 (:func:`_state_pass`); agent [N, 4] as
    :func:`_fill_tables`; thr2 [N, N] float32 squared centre distance beyond which a pair
    has no energy; pres [K, N] bool; out [K, J, N] float64 (+=). Per rollout, the pairs
    (i < m) whose bounding boxes over the J samples come within reach at step t (a box
    with a NaN is skipped) are evaluated sample by sample, in the same (pair, step) order
    as the rows of ``scoring._near_rows``; a thread owns out[k].
    """
    K, N, F, J = px.shape
    cut = np.sqrt(c2)
    for k in numba.prange(K):
        lox = np.empty((N, F), np.float32)
        hix = np.empty((N, F), np.float32)
        loy = np.empty((N, F), np.float32)
        hiy = np.empty((N, F), np.float32)
        ok = np.empty((N, F), np.bool_)
        for n in range(N):
            for t in range(F):
                a0, a1, b0, b1 = px[k, n, t, 0], px[k, n, t, 0], py[k, n, t, 0], py[k, n, t, 0]
                good = True
                for j in range(J):
                    x = px[k, n, t, j]
                    y = py[k, n, t, j]
                    if x != x or y != y:
                        good = False
                    a0 = min(a0, x)
                    a1 = max(a1, x)
                    b0 = min(b0, y)
                    b1 = max(b1, y)
                lox[n, t], hix[n, t], loy[n, t], hiy[n, t], ok[n, t] = a0, a1, b0, b1, good
        for i in range(N):
            if not pres[k, i]:
                continue
            isl_i, isw_i, hl_i, hw_i = agent[i, 0], agent[i, 1], agent[i, 2], agent[i, 3]
            for m in range(i + 1, N):
                if not pres[k, m]:
                    continue
                isl_m, isw_m, hl_m, hw_m = agent[m, 0], agent[m, 1], agent[m, 2], agent[m, 3]
                r_m = np.sqrt(hl_m * hl_m + hw_m * hw_m) * max(isl_i, isw_i)
                r_i = np.sqrt(hl_i * hl_i + hw_i * hw_i) * max(isl_m, isw_m)
                cut_im = (cut + r_m) * (cut + r_m)
                cut_mi = (cut + r_i) * (cut + r_i)
                lim = thr2[i, m]
                for t in range(F):
                    if not (ok[i, t] and ok[m, t]):
                        continue
                    gx = max(max(lox[m, t] - hix[i, t], lox[i, t] - hix[m, t]), np.float32(0))
                    gy = max(max(loy[m, t] - hiy[i, t], loy[i, t] - hiy[m, t]), np.float32(0))
                    if not (gx * gx + gy * gy < lim):
                        continue
                    xi, yi, ci, si = px[k, i, t], py[k, i, t], cs[k, i, t], sn[k, i, t]
                    xm, ym, cm, sm = px[k, m, t], py[k, m, t], cs[k, m, t], sn[k, m, t]
                    for j in range(J):
                        dx = xm[j] - xi[j]
                        dy = ym[j] - yi[j]
                        if not (dx * dx + dy * dy < lim):
                            continue
                        ux = (dx * ci[j] + dy * si[j]) * isl_i
                        uy = (dy * ci[j] - dx * si[j]) * isw_i
                        if ux * ux + uy * uy < cut_im:
                            m2 = _box_min_m2(dx, dy, ci[j], si[j], cm[j], sm[j], isl_i, isw_i,
                                             hl_m, hw_m)
                            if m2 < c2:
                                out[k, j, i] += np.exp(-m2)
                        ux = (dx * cm[j] + dy * sm[j]) * isl_m
                        uy = (dy * cm[j] - dx * sm[j]) * isw_m
                        if ux * ux + uy * uy < cut_mi:
                            m2 = _box_min_m2(-dx, -dy, cm[j], sm[j], ci[j], si[j], isl_m,
                                             isw_m, hl_i, hw_i)
                            if m2 < c2:
                                out[k, j, m] += np.exp(-m2)


@numba.njit(cache=True, parallel=True)
def _smoothing(st, anc, goal, cur, w, dt, out):
    """The four smooth energies per trajectory: out[f, r] for rows r of st [R, F, 4],
    anc [R, F, 2], goal [R, 2], cur [R, 4] and the step dt (s), all of one dtype;
    w = (motion, goal, linear_motion, velocity_change) float64; out [4, R] float64.
    Differences in the input dtype (as the numpy form), squares summed in float64."""
    R, F = st.shape[0], st.shape[1]
    for r in numba.prange(R):
        em = 0.0
        el = 0.0
        ea = 0.0
        x0 = st[r, 0, 0]
        y0 = st[r, 0, 1]
        u0 = st[r, 0, 2]
        v0 = st[r, 0, 3]
        lx = x0 - cur[r, 0] - dt * cur[r, 2]
        ly = y0 - cur[r, 1] - dt * cur[r, 3]
        el += np.float64(lx) * lx + np.float64(ly) * ly
        ax = u0 - cur[r, 2]
        ay = v0 - cur[r, 3]
        ea += np.float64(ax) * ax + np.float64(ay) * ay
        for t in range(1, F):
            mx = x0 - anc[r, t - 1, 0]
            my = y0 - anc[r, t - 1, 1]
            em += np.float64(mx) * mx + np.float64(my) * my
            x1 = st[r, t, 0]
            y1 = st[r, t, 1]
            u1 = st[r, t, 2]
            v1 = st[r, t, 3]
            lx = x1 - x0 - dt * u0
            ly = y1 - y0 - dt * v0
            el += np.float64(lx) * lx + np.float64(ly) * ly
            ax = u1 - u0
            ay = v1 - v0
            ea += np.float64(ax) * ax + np.float64(ay) * ay
            x0, y0, u0, v0 = x1, y1, u1, v1
        gx = x0 - goal[r, 0]
        gy = y0 - goal[r, 1]
        out[0, r] = w[0] * em
        out[1, r] = w[1] * (np.float64(gx) * gx + np.float64(gy) * gy)
        out[2, r] = w[2] * el
        out[3, r] = w[3] * ea


def state_pass(*args):
    """:func:`_state_pass`, one launch at a time."""
    _launch(_state_pass, args)


def collision_pass(*args):
    """:func:`_collision_pass`, one launch at a time."""
    _launch(_collision_pass, args)


def smoothing(*args):
    """:func:`_smoothing`, one launch at a time."""
    _launch(_smoothing, args)
