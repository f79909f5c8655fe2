"""The smoothing QP of one trajectory with hard limits (the core of ``constrained_qp``).

The limits act on the *positions* (what the simulator outputs and the kinematic metrics
see): the velocity variables of the smoothing states are tied to the positions only
softly (f_L), so a bound on them alone would not bound the motion. Per trajectory
(variables as :mod:`mps_opt.lowering`, positions local to s^0, p^0 = 0 and
p^-1 = -v^0 dt), with S polygon sides and directions ``a_k = (cos 2 pi k/S, sin 2 pi k/S)``:

- speed: ``a_k . (p^t - p^(t-1)) <= h_t dt`` for t = 1..F. The polygon is inscribed in
  the circle of radius v_max (inradius ``v_max cos(pi/S)``), so the rows imply
  ``|p^t - p^(t-1)| / dt <= v_max``. An agent already faster than v_max gets
  ``h_t = max(v_max cos(pi/S), |v^0| - a_max dt cos(pi/S) t)``: it must slow down at
  the allowed rate, which keeps the rows feasible.
- acceleration: ``a_k . (p^t - 2 p^(t-1) + p^(t-2)) <= a_max dt^2 cos(pi/S)``, t = 1..F
  (so the finite-difference acceleration is at most a_max).
- keep off the road edge: ``n_t . p^t >= n_t . c_t + r`` with (n_t, c_t) the half-plane
  of the road-edge segment nearest to the *anchor* a^t (road side = port side of the
  edge polyline), ``r = min(margin + width / 2, max(clearance of s^0, 0))``: the box half
  width plus a margin, but never more clearance than the agent has now (a parked car at
  the curb is not pushed away, and step 1 stays feasible).

Rows that do not apply (no limit for the agent's type, no edge within the radius) keep
the shared pattern with a zero row (``0 >= -1``) or a far bound, so one solver set-up
serves the batch.
"""

from __future__ import annotations

import functools

import numba
import numpy as np
import scipy.sparse as sp

from mps_opt.lowering import (smoothing_qp_matrices, smoothing_q, smoothing_rhs,
                              state_index, trajectory_offset)
from mps_opt.problems import QuadraticProgram, SmoothingWeights

_FREE = 1.0e6  # bound of a row that does not apply (finite, so the pattern stays fixed)


@functools.lru_cache(maxsize=16)
def constraint_pattern(horizon: int, sides: int):
    """(A pattern [m, 4F] CSC, perm [nnz] COO entry of each CSC nonzero, const [E] the
    constant COO values (NaN for per-item road-row entries), road_entries [F, 2] COO
    indices of the (n_x, n_y) entries of each road row, directions [S, 2])."""
    F, S = horizon, sides
    ang = 2 * np.pi * np.arange(S) / S
    a = np.stack([np.cos(ang), np.sin(ang)], -1)
    rows, cols, vals = [], [], []
    t = np.repeat(np.arange(1, F + 1), S)
    k = np.tile(np.arange(S), F)
    r_speed = (t - 1) * S + k
    for comp in (0, 1):  # speed rows: p^t - p^(t-1)
        rows.append(r_speed); cols.append(state_index(t, comp)); vals.append(a[k, comp])
        m = t >= 2
        rows.append(r_speed[m]); cols.append(state_index(t[m] - 1, comp))
        vals.append(-a[k[m], comp])
    r_acc = F * S + r_speed
    for comp in (0, 1):  # acceleration rows: p^t - 2 p^(t-1) + p^(t-2)
        rows.append(r_acc); cols.append(state_index(t, comp)); vals.append(a[k, comp])
        m = t >= 2
        rows.append(r_acc[m]); cols.append(state_index(t[m] - 1, comp))
        vals.append(-2.0 * a[k[m], comp])
        m = t >= 3
        rows.append(r_acc[m]); cols.append(state_index(t[m] - 2, comp))
        vals.append(a[k[m], comp])
    e0 = sum(len(r) for r in rows)
    tf = np.arange(1, F + 1)
    r_road = 2 * F * S + tf - 1
    rows += [r_road, r_road]
    cols += [state_index(tf, 0), state_index(tf, 1)]
    vals += [np.full(F, np.nan), np.full(F, np.nan)]
    road_entries = np.stack([e0 + np.arange(F), e0 + F + np.arange(F)], -1)
    rows, cols, vals = map(np.concatenate, (rows, cols, vals))
    m_rows = 2 * F * S + F
    tracer = sp.csc_matrix((np.arange(1, len(rows) + 1, dtype=float), (rows, cols)),
                           shape=(m_rows, 4 * F))
    tracer.sort_indices()
    perm = tracer.data.astype(np.int64) - 1
    pattern = tracer.copy()
    pattern.data = np.where(np.isnan(vals[perm]), 0.0, vals[perm])
    return pattern, perm, vals, road_entries, a


FAMILIES = ("speed", "acceleration", "road_edge")  # row blocks of constraint_pattern, in order


def family_rows(horizon: int, sides: int, families) -> np.ndarray:
    """Row indices of the given families (names of ``FAMILIES``) in the pattern."""
    F, S = horizon, sides
    spans = {"speed": (0, F * S), "acceleration": (F * S, 2 * F * S),
             "road_edge": (2 * F * S, 2 * F * S + F)}
    rows = [np.arange(*spans[f]) for f in FAMILIES if f in families]
    return np.concatenate(rows) if rows else np.zeros(0, np.int64)


@functools.lru_cache(maxsize=32)
def _family_pattern(horizon: int, sides: int, families: tuple):
    """(A pattern [m', 4F] CSC of the rows of ``families``, rows [m'] their indices in the
    full pattern, road [F, 2] the CSC data positions of the (n_x, n_y) entries of each
    road row in it, -1 where the road family is left out)."""
    pattern, perm, _, road_entries, _ = constraint_pattern(horizon, sides)
    rows = family_rows(horizon, sides, families)
    # a tracer through the row selection: full CSC position + 1 of each kept entry
    tracer = pattern.copy()
    tracer.data = np.arange(1, pattern.nnz + 1, dtype=float)
    sub = tracer[rows].tocsc()
    sub.sort_indices()
    src = sub.data.astype(np.int64) - 1
    A = sub.copy()
    A.data = pattern.data[src]
    where_full = np.empty_like(perm)
    where_full[perm] = np.arange(len(perm))  # COO entry -> its full CSC position
    where_sub = np.full(pattern.nnz, -1, np.int64)
    where_sub[src] = np.arange(len(src))
    return A, rows, where_sub[where_full[road_entries]]


def constrained_smoothing_qp(anchors: np.ndarray, goals: np.ndarray, current: np.ndarray,
                             weights: SmoothingWeights, speed_max: np.ndarray,
                             accel_max: np.ndarray, road_normal: np.ndarray,
                             road_point: np.ndarray, road_on: np.ndarray,
                             road_clearance: np.ndarray, sides: int = 8,
                             initial: np.ndarray | None = None,
                             families=FAMILIES) -> QuadraticProgram:
    """The constrained smoothing QP of B trajectories, with the rows of ``families``
    (names of ``FAMILIES``; fewer families: a relaxation, see :func:`family_rows`).

    anchors [B, F, 2], goals [B, 2], current [B, 4] (world); speed_max, accel_max [B]
    (m/s, m/s^2; inf = no limit); road_normal, road_point [B, F, 2], road_on [B, F]
    (half-plane applies), road_clearance [B] (r of the module docstring, m);
    initial [B, F, 4] (world) warm start. Solution: [B, F, 4] world frame. Without the
    road-edge family every item has the same A (no per-item values).
    """
    B, F = anchors.shape[:2]
    dt = weights.dt
    P, J, w = smoothing_qp_matrices(F, weights)
    b = smoothing_rhs(anchors, goals, current, dt)
    q = smoothing_q(J, w, b)
    _, _, _, _, a = constraint_pattern(F, sides)
    families = tuple(f for f in FAMILIES if f in families)
    pattern, _, road_csc = _family_pattern(F, sides, families)
    S = sides
    cosf = np.cos(np.pi / S)
    A_values = None
    if "road_edge" in families:
        # the per-item values in A's CSC order at once: the constant entries, then the
        # road normals at their CSC places
        A_values = np.broadcast_to(pattern.data, (B, pattern.nnz)).copy()
        A_values[:, road_csc[:, 0]] = np.where(road_on, road_normal[..., 0], 0.0)
        A_values[:, road_csc[:, 1]] = np.where(road_on, road_normal[..., 1], 0.0)
    v0 = current[:, 2:]
    acc_step = np.where(np.isfinite(accel_max), accel_max, 0.0) * dt * cosf  # [B]
    lo, up = [], []  # the bounds of the families' row blocks, in FAMILIES order
    if "speed" in families:
        speed0 = np.hypot(v0[:, 0], v0[:, 1])
        tt = np.arange(1, F + 1)
        h = np.maximum((speed_max * cosf)[:, None],
                       np.where(np.isfinite(accel_max)[:, None],
                                speed0[:, None] - acc_step[:, None] * tt, -np.inf))  # [B, F]
        h = np.where(np.isfinite(speed_max)[:, None], h * dt, _FREE)
        lo.append(np.full((B, F * S), -np.inf))
        up.append(np.repeat(h, S, axis=1))  # [B, F*S], t-major
    if "acceleration" in families:
        u_acc = np.broadcast_to(np.where(np.isfinite(accel_max), acc_step * dt, _FREE)[:, None],
                                (B, F * S)).copy()
        # t = 1: p^1 - 2 p^0 + p^-1 = p^1 - v^0 dt (local frame)
        u_acc[:, :S] += np.where(np.isfinite(accel_max)[:, None], (v0 @ a.T) * dt, 0.0)
        lo.append(np.full((B, F * S), -np.inf))
        up.append(u_acc)
    if "road_edge" in families:
        rhs = ((road_point - current[:, None, :2]) * road_normal).sum(-1) \
            + road_clearance[:, None]
        lo.append(np.where(road_on, rhs, -1.0))
        up.append(np.full((B, F), np.inf))
    m = pattern.shape[0]

    def join(parts):  # one family (most calls): its block as it is, no copy
        if not parts:
            return np.zeros((B, 0))
        return parts[0] if len(parts) == 1 else np.concatenate(parts, 1)

    l, u = join(lo), join(up)
    x0 = None
    if initial is not None:
        x0 = np.array(initial, float)
        x0[..., :2] -= current[:, None, :2]
        x0 = x0.reshape(B, 4 * F)
    assert l.shape == (B, m)
    return QuadraticProgram(P=P, q=q, A=pattern, l=np.ascontiguousarray(l),
                            u=np.ascontiguousarray(u), A_values=A_values, initial=x0,
                            variable_shape=(F, 4), offset=trajectory_offset(current, F),
                            constant=np.einsum("...r,r->...", b * b, w))


def violations(states: np.ndarray, current: np.ndarray, speed_max: np.ndarray,
               accel_max: np.ndarray, road_normal: np.ndarray, road_point: np.ndarray,
               road_on: np.ndarray, road_clearance: np.ndarray, dt: float,
               sides: int = 8) -> dict[str, np.ndarray]:
    """[B] largest violation (>= 0) of each kind of row at states [B, F, 4] (world):
    finite-difference speed (m/s) and acceleration (m/s^2 * dt) against the polygons
    imposed, road in metres. One compiled pass per trajectory (the screening runs on
    every distinct trajectory of a call)."""
    from mps_opt.compiled import launch

    B, F = states.shape[:2]
    _, _, _, _, a = constraint_pattern(F, sides)
    out = np.zeros((B, 3))
    f64 = lambda x: np.ascontiguousarray(x, np.float64)  # noqa: E731
    launch(_violation_pass, (f64(states), f64(current), f64(speed_max), f64(accel_max),
                             f64(road_normal), f64(road_point),
                             np.ascontiguousarray(road_on, np.bool_), f64(road_clearance),
                             float(dt), f64(a), float(np.cos(np.pi / sides)), out))
    return {"speed": out[:, 0], "acceleration": out[:, 1], "road_edge": out[:, 2]}


@numba.njit(cache=True, parallel=True)
def _violation_pass(st, cur, vmax, amax, nrm, pt, on, clear, dt, a, cosf, out):
    """out [B, 3]: the speed, acceleration and road-edge violations of :func:`violations`
    (the rows of :func:`constrained_smoothing_qp` at the states, limits as there)."""
    B, F = st.shape[0], st.shape[1]
    S = a.shape[0]
    for b in numba.prange(B):
        v_ok = np.isfinite(vmax[b])
        a_ok = np.isfinite(amax[b])
        acc_step = amax[b] * dt * cosf if a_ok else 0.0
        speed0 = np.hypot(cur[b, 2], cur[b, 3])
        px, py = cur[b, 0], cur[b, 1]
        vx0, vy0 = cur[b, 2], cur[b, 3]
        sp = -np.inf
        ac = -np.inf
        rd = -np.inf
        for t in range(F):
            x, y = st[b, t, 0], st[b, t, 1]
            fx = (x - px) / dt
            fy = (y - py) / dt
            if v_ok:
                h = vmax[b] * cosf
                if a_ok:
                    h = max(h, speed0 - acc_step * (t + 1))
                best = -np.inf
                for k in range(S):
                    best = max(best, fx * a[k, 0] + fy * a[k, 1])
                sp = max(sp, best - h)
            if a_ok:
                dx, dy = fx - vx0, fy - vy0
                best = -np.inf
                for k in range(S):
                    best = max(best, dx * a[k, 0] + dy * a[k, 1])
                ac = max(ac, best - acc_step)
            if on[b, t]:
                gap = ((x - pt[b, t, 0]) * nrm[b, t, 0] + (y - pt[b, t, 1]) * nrm[b, t, 1]
                       - clear[b])
                rd = max(rd, -gap)
            px, py = x, y
            vx0, vy0 = fx, fy
        out[b, 0] = max(sp, 0.0)
        out[b, 1] = max(ac, 0.0)
        out[b, 2] = max(rd, 0.0)
