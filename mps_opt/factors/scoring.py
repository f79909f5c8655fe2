"""Energies of f_O (road edges) and f_C (pairwise collision), batched over (K, J, N, F).

Definitions (fields and box points as in :mod:`mps_opt.factors.fields`):

- f_O, per agent i and step t: ``v = max_{q in nearby road-edge points} G_i(q)``;
  energy ``w_O * v^2`` summed over agents and steps.
- f_C, per ordered pair (i, m), i != m, and step t: ``v = max over the 9 box points q of
  agent m of G_i(q)``; energy ``w_C * v^2`` summed over ordered pairs (both directions)
  and steps. Agents not present (``present`` False) take no part.

Since G = exp(-m^2/2), ``v^2 = exp(-min m^2)`` when ``min m^2 < cutoff^2``, else 0: only
the smallest Mahalanobis radius is needed. For the 9 box points ``c + a e1 + b e2``
(a, b in {-1, 0, 1}; c the center of m, e1, e2 its half-extent vectors, all whitened
in i's frame) the minimum over a has the closed form ``min(0, |e1|^2 - 2 |c.e1 + b e1.e2|)``
added to ``|c|^2 + b^2 |e2|^2 + 2 b c.e2``, so three candidates in b remain.

f_C runs in a compiled kernel (numba, parallel over rollouts); the plain numpy form of
the same computation is kept as ``collision_energy_reference``.
:func:`field_energies` is the joint scorer's path: headings, f_O and f_C from the states
in two compiled passes (no per-step temporaries); it equals the headings of
:func:`~mps_opt.kinematics.heading_from_velocity` followed by :func:`obstacle_energy` and
:func:`collision_energy` to float32 rounding.

Pruning is exact: a pair whose centers are farther apart than ``reach_i + half-diagonal_m``
has every box point of m beyond agent i's cutoff, so it is skipped before any field is
evaluated; first per (rollout, agent, step) with the bounding box of the J candidates,
then per candidate. Work is done in cache-sized chunks.
"""

from __future__ import annotations

import numpy as np

from mps_opt.factors.fields import FieldParams
from mps_opt.map.road_edges import RoadEdgeIndex

_CHUNK = 1 << 14  # states per obstacle chunk
_PAIR_CHUNK = 1 << 15  # (pair, candidate) rows per collision chunk


def obstacle_energy(xy: np.ndarray, heading: np.ndarray, length, width,
                    index: RoadEdgeIndex, params: FieldParams,
                    present: np.ndarray | None = None, cos_sin=None) -> np.ndarray:
    """[K, J, N] sum over steps of max-field^2 of road-edge points (unweighted).

    xy [K, J, N, F, 2] (m, the frame of ``index``), heading [K, J, N, F] (rad),
    length, width [N] (m), present [K, N] (None: all); cos_sin: optional precomputed
    (cos, sin) of heading. The cell lookups in numpy, the fields in a compiled kernel
    (numba); equal to :func:`obstacle_energy_reference` to float32 rounding.
    """
    K, J, N, F = heading.shape
    if len(index.points) == 0 or K * J * N * F == 0 or len(index.table_xy) == 0:
        return np.zeros((K, J, N))
    from mps_opt.factors._kernels import obstacle_fields

    sl, sw = params.sigmas(length, width)
    C, S = cos_sin if cos_sin is not None else (np.cos(heading), np.sin(heading))
    xyf = np.asarray(xy).reshape(-1, 2)
    Cf = np.ascontiguousarray(C, dtype=np.float32).reshape(-1)
    Sf = np.ascontiguousarray(S, dtype=np.float32).reshape(-1)
    agent = np.stack([1.0 / sl, 1.0 / sw, params.reach(length, width)], 1).astype(np.float32)
    lower = (index.table_d0 - np.float32(index.cell * 0.70711)).astype(np.float32)
    out = np.zeros(K * J * N * F, np.float32)
    M = xyf.shape[0]
    step = _CHUNK * 16
    for start in range(0, M, step):
        p = np.ascontiguousarray(xyf[start:start + step], dtype=np.float32)
        cells = np.ascontiguousarray(index.cells(p), dtype=np.int64)
        obstacle_fields(p, Cf[start:start + step], Sf[start:start + step], cells,
                        index.table_xy, lower, agent, start, N, F,
                        np.float32(params.cutoff ** 2), out[start:start + step])
    e = out.reshape(K, J, N, F).sum(-1, dtype=np.float64)
    if present is not None:
        e = e * present[:, None, :]
    return e


def field_energies(states: np.ndarray, heading0: np.ndarray, length, width,
                   index: RoadEdgeIndex | None, params: FieldParams,
                   present: np.ndarray | None = None, collision: bool = True
                   ) -> tuple[np.ndarray, np.ndarray]:
    """(f_O [K, J, N], f_C [K, J, N]) unweighted, from the states themselves.

    states [K, J, N, F, 4] (m, m/s; the frame of ``index``), heading0 [K, N] (rad, the
    heading before the first step), length, width [N] (m), present [K, N] (None: all).
    Headings are the velocity direction, held below ``params.min_speed``. index None or
    without points: f_O is 0; collision False: f_C is 0. One compiled pass gives the
    headings, f_O and the [K, N, F, J] layout of f_C; a second gives f_C.
    """
    from mps_opt.factors._kernels import collision_pass, state_pass

    st = np.ascontiguousarray(states)
    if st.dtype.kind != "f":
        st = st.astype(np.float64)
    K, J, N, F = st.shape[:4]
    ob = np.zeros((K, J, N), np.float64)
    col = np.zeros((K, J, N), np.float64)
    if K * J * N * F == 0:
        return ob, col
    length = np.asarray(length, dtype=np.float64)
    width = np.asarray(width, dtype=np.float64)
    sl, sw = params.sigmas(length, width)
    h0 = np.ascontiguousarray(np.broadcast_to(heading0, (K, N)), dtype=np.float64)
    ms2 = st.dtype.type(params.min_speed * params.min_speed)
    lay = [np.empty((K, N, F, J), np.float32) for _ in range(4)]
    use_ob = index is not None and len(index.points) > 0 and len(index.table_xy) > 0
    if use_ob:
        table_xy, dense = index.table_xy, index.occupied.dense
        lower = (index.table_d0 - np.float32(index.cell * 0.70711)).astype(np.float32)
        agent = np.stack([1.0 / sl, 1.0 / sw, params.reach(length, width)], 1
                         ).astype(np.float32)
        g0 = index.grid_origin.astype(np.float32)
        grid = np.array([g0[0], g0[1], np.float32(1.0 / index.cell), *index.occupied.shape],
                        np.float64)
        if dense is None:  # a sparse map: the cells by binary search, in numpy
            cells = np.ascontiguousarray(index.cells(st[..., :2].reshape(-1, 2)), np.int64)
            dense = np.full(1, -1, np.int32)
        else:
            cells = np.zeros(0, np.int64)
    else:
        table_xy = np.zeros((0, 1, 2), np.float32)
        lower = np.zeros(0, np.float32)
        agent = np.zeros((N, 3), np.float32)
        grid = np.zeros(5, np.float64)
        cells, dense = np.zeros(0, np.int64), np.full(1, -1, np.int32)
    c2 = np.float32(params.cutoff ** 2)
    state_pass(st, h0, ms2, cells, dense, grid, table_xy, lower, agent, c2, ob, *lay)
    pres = np.ones((K, N), bool) if present is None else np.asarray(present, bool)
    if use_ob:
        ob *= pres[:, None, :]
    if collision and N >= 2:
        collision_pass(*lay, *_collision_agents(length, width, params),
                       np.ascontiguousarray(pres), c2, col)
    return ob, col


def _collision_agents(length: np.ndarray, width: np.ndarray, params: FieldParams):
    """(agent [N, 4]: 1/sigma_l, 1/sigma_w, half length, half width; thr2 [N, N]: squared
    centre distance beyond which a pair has no f_C energy), float32, for the f_C pass."""
    sl, sw = params.sigmas(length, width)
    agent = np.stack([1.0 / sl, 1.0 / sw, 0.5 * length, 0.5 * width], 1).astype(np.float32)
    return agent, (pair_thresholds(length, width, params) ** 2).astype(np.float32)


def obstacle_energy_reference(xy: np.ndarray, heading: np.ndarray, length, width,
                              index: RoadEdgeIndex, params: FieldParams,
                              present: np.ndarray | None = None, cos_sin=None) -> np.ndarray:
    """The definition of :func:`obstacle_energy` in plain numpy (the scorer's
    implementation before the compiled kernel, kept as the tests' reference)."""
    K, J, N, F = heading.shape
    sl, sw = params.sigmas(length, width)
    c2 = np.float32(params.cutoff ** 2)
    if len(index.points) == 0 or K * J * N * F == 0:
        return np.zeros((K, J, N))
    C, S = cos_sin if cos_sin is not None else (np.cos(heading), np.sin(heading))
    xyf = xy.reshape(-1, 2)
    Cf, Sf = C.reshape(-1), S.reshape(-1)
    isl = np.repeat((1.0 / sl).astype(np.float32), F)  # per (agent, step)
    isw = np.repeat((1.0 / sw).astype(np.float32), F)
    reach = np.repeat(params.reach(length, width).astype(np.float32), F)
    NF = N * F
    out = np.zeros(K * J * N * F, np.float32)
    M = xyf.shape[0]
    for start in range(0, M, _CHUNK):
        p = xyf[start:start + _CHUNK].astype(np.float32, copy=False)
        cells = index.cells(p)
        r = np.arange(start, start + len(p)) % NF
        # states whose cell has no point within the agent's reach contribute 0: skip them
        live = np.nonzero(index.lower_bound_distance(cells) < reach[r])[0]
        if len(live) == 0:
            continue
        p, r, g = p[live], r[live], start + live
        pts = index.table_xy[np.maximum(cells[live], 0)]  # [m, k, 2]
        c, sn = Cf[g], Sf[g]
        il, iw = isl[r], isw[r]
        # whitened coordinates: a = (q - p) . u / sigma_l, b = (q - p) . v / sigma_w
        cu, su = c * il, sn * il
        cv, sv = c * iw, sn * iw
        oa = p[:, 0] * cu + p[:, 1] * su
        ob = p[:, 1] * cv - p[:, 0] * sv
        qx, qy = pts[..., 0], pts[..., 1]
        a = qx * cu[:, None]
        a += qy * su[:, None]
        a -= oa[:, None]
        b = qy * cv[:, None]
        b -= qx * sv[:, None]
        b -= ob[:, None]
        np.multiply(a, a, out=a)
        np.multiply(b, b, out=b)
        a += b
        m2 = a.min(1)
        out[g] = np.where(m2 < c2, np.exp(-m2), np.float32(0.0))
    e = out.reshape(K, J, N, F).sum(-1, dtype=np.float64)
    if present is not None:
        e = e * present[:, None, :]
    return e


def box_min_m2(dx, dy, ci, si, cm, sm, isl_i, isw_i, hl_m, hw_m):
    """[T] smallest m^2 over the 9 box points of agent m in the field of agent i.

    dx, dy: center_m - center_i; (ci, si), (cm, sm): cos / sin of the headings;
    isl_i, isw_i: inverse sigmas of i; hl_m, hw_m: half length / width of m. All [T].
    """
    cx = (dx * ci + dy * si) * isl_i
    cy = (dy * ci - dx * si) * isw_i
    cd = cm * ci + sm * si  # cos(h_m - h_i)
    sd = sm * ci - cm * si  # sin(h_m - h_i)
    e1x, e1y = hl_m * cd * isl_i, hl_m * sd * isw_i
    e2x, e2y = -hw_m * sd * isl_i, hw_m * cd * isw_i
    cc = cx * cx + cy * cy
    E1 = e1x * e1x + e1y * e1y
    E2 = e2x * e2x + e2y * e2y
    p = cx * e1x + cy * e1y
    q = cx * e2x + cy * e2y
    r = e1x * e2x + e1y * e2y
    zero = np.zeros((), cc.dtype)
    best = cc + np.minimum(zero, E1 - 2 * np.abs(p))  # b = 0
    base = cc + E2
    best = np.minimum(best, base + 2 * q + np.minimum(zero, E1 - 2 * np.abs(p + r)))  # b = 1
    best = np.minimum(best, base - 2 * q + np.minimum(zero, E1 - 2 * np.abs(p - r)))  # b = -1
    return best


def pair_thresholds(length, width, params: FieldParams) -> np.ndarray:
    """[N, N] centre distance (m) beyond which a pair has no f_C energy in either
    direction: the larger of ``reach_i + half-diagonal_m`` and its mirror (an unordered
    pair matters if either direction can reach the other's box)."""
    length = np.asarray(length, dtype=np.float64)
    width = np.asarray(width, dtype=np.float64)
    reach = params.reach(length, width)
    half_diag = 0.5 * np.hypot(length, width)
    return np.maximum(reach[:, None] + half_diag[None, :], reach[None, :] + half_diag[:, None])


def _near_rows(xy, length, width, params: FieldParams, present):
    """Stage 1 of f_C: the (k, pair, t) rows where the bounding boxes of the J candidates
    of the pair's agents come within reach. (kk, ii, mm, tt, thr [N, N]) or None."""
    K, J, N, F, _ = xy.shape
    thr = pair_thresholds(length, width, params)
    lo = xy.min(1)  # [K, N, F, 2]
    hi = xy.max(1)
    iu, ju = np.triu_indices(N, 1)
    pres = np.ones((K, N), bool) if present is None else np.asarray(present, bool)
    pair_ok = pres[:, iu] & pres[:, ju]  # [K, P]
    thr_p = (thr[iu, ju] ** 2).astype(lo.dtype)[None, :, None]
    near = np.zeros((K, len(iu), F), bool)
    for k in range(K):  # per rollout: temporaries stay small
        gap = np.maximum(lo[k, ju] - hi[k, iu], lo[k, iu] - hi[k, ju])
        np.maximum(gap, 0, out=gap)
        near[k] = np.einsum("ptc,ptc->pt", gap, gap) < thr_p[0]
    near &= pair_ok[:, :, None]
    kk, pp, tt = np.nonzero(near)  # sorted by rollout
    if len(kk) == 0:
        return None
    return kk, iu[pp], ju[pp], tt, thr


def collision_energy(xy: np.ndarray, heading: np.ndarray, length, width,
                     params: FieldParams, present: np.ndarray | None = None,
                     cos_sin=None) -> np.ndarray:
    """[K, J, N] per agent i: sum over steps and other agents m of max-field^2 of m's
    box points in i's field (unweighted). Shapes as :func:`obstacle_energy`.

    The pruning of :func:`collision_energy_reference` and the fields in the compiled
    f_C pass of :func:`field_energies` (numba, parallel over rollouts), from given
    headings; equal to the reference to float32 rounding."""
    K, J, N, F = heading.shape
    out = np.zeros((K, J, N), np.float64)
    if N < 2 or K * J * F == 0:
        return out
    from mps_opt.factors._kernels import collision_pass

    xy = np.asarray(xy)
    C, S = cos_sin if cos_sin is not None else (np.cos(heading), np.sin(heading))
    lay = lambda a: np.ascontiguousarray(np.moveaxis(a, 1, -1), dtype=np.float32)  # noqa: E731
    length = np.asarray(length, dtype=np.float64)
    width = np.asarray(width, dtype=np.float64)
    pres = np.ones((K, N), bool) if present is None else np.ascontiguousarray(present, bool)
    collision_pass(lay(xy[..., 0]), lay(xy[..., 1]), lay(C), lay(S),
                   *_collision_agents(length, width, params), pres,
                   np.float32(params.cutoff ** 2), out)
    return out


def collision_energy_reference(xy: np.ndarray, heading: np.ndarray, length, width,
                               params: FieldParams, present: np.ndarray | None = None,
                               cos_sin=None) -> np.ndarray:
    """The definition of :func:`collision_energy` in plain numpy (chunked arrays; the
    scorer's implementation before the compiled kernel, kept as the tests' reference)."""
    K, J, N, F = heading.shape
    out = np.zeros(K * J * N, np.float64)
    if N < 2 or K * J * F == 0:
        return out.reshape(K, J, N)
    length = np.asarray(length, dtype=np.float64)
    width = np.asarray(width, dtype=np.float64)
    sl, sw = params.sigmas(length, width)
    c2 = np.float32(params.cutoff ** 2)
    rows = _near_rows(np.asarray(xy), length, width, params, present)
    if rows is None:
        return out.reshape(K, J, N)
    kk, ii, mm, tt, thr = rows
    # positions as complex64 (x + iy): one gather fetches both coordinates
    z = np.ascontiguousarray(xy, dtype=np.float32).view(np.complex64).reshape(-1)
    hf = np.ascontiguousarray(heading, dtype=np.float32).reshape(-1)
    joff = (np.arange(J) * (N * F))[None, :]
    base_i = (kk * (J * N) + ii) * F + tt  # flat index of (k, j=0, i, t)
    base_m = (kk * (J * N) + mm) * F + tt
    thr2 = (thr[ii, mm] ** 2).astype(np.float32)
    isl, isw = (1.0 / sl).astype(np.float32), (1.0 / sw).astype(np.float32)
    hl, hw = (0.5 * length).astype(np.float32), (0.5 * width).astype(np.float32)
    step = max(1, _PAIR_CHUNK // J)
    idx_parts, w_parts = [], []
    for s0 in range(0, len(kk), step):
        s = slice(s0, s0 + step)
        gi = base_i[s, None] + joff  # [T, J]
        gm = base_m[s, None] + joff
        d = z[gm] - z[gi]
        keep = (d.real * d.real + d.imag * d.imag) < thr2[s, None]
        sel = np.flatnonzero(keep)
        if len(sel) == 0:
            continue
        t_ = sel // J
        fi, fm = gi.ravel()[sel], gm.ravel()[sel]
        d = d.ravel()[sel]
        dx, dy = d.real, d.imag
        hA, hB = hf[fi], hf[fm]
        ci, si, cm, sm = np.cos(hA), np.sin(hA), np.cos(hB), np.sin(hB)
        i_, m_ = ii[s][t_], mm[s][t_]
        m2_im = box_min_m2(dx, dy, ci, si, cm, sm, isl[i_], isw[i_], hl[m_], hw[m_])
        m2_mi = box_min_m2(-dx, -dy, cm, sm, ci, si, isl[m_], isw[m_], hl[i_], hw[i_])
        # output index (k, j, agent) from the flat state index: (k * J + j) * N + n
        idx_parts += [fi // F, fm // F]  # flat (k, j, n) of the state index
        w_parts += [np.where(m2_im < c2, np.exp(-m2_im), 0.0),
                    np.where(m2_mi < c2, np.exp(-m2_mi), 0.0)]
    if idx_parts:
        out += np.bincount(np.concatenate(idx_parts), weights=np.concatenate(w_parts),
                           minlength=K * J * N)
    return out.reshape(K, J, N)
