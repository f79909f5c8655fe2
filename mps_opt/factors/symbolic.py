"""The MPS factor graph of :class:`~mps_opt.problems.TrajectoryNLP` as CasADi expressions:
the symbolic form of the same factors that :mod:`mps_opt.factors.smooth`,
:mod:`mps_opt.factors.fields` and :mod:`mps_opt.factors.scoring` evaluate in numpy.
An NLP backend (``ipopt``) builds its solver from :func:`functions`.

Objective (exactly what :func:`nlp_energies` evaluates), with the fields of
:mod:`mps_opt.factors.fields` (``G = exp(-m^2 / 2)``, no cut-off: the NLP must be
smooth; beyond the scorer's cut-off of 3 sigma the field is below 0.011 anyway):

- smoothing: ``sum w_r (J x - b)_r^2`` of every variable agent (mps_opt.lowering);
- f_O: ``w_O * sum_{i,t} smax_p(G_i^t(e_p))^2`` over the listed edge points;
- f_C: ``w_C * sum_{(i,j,t)} smax_k(G_i^t(q_jk))^2`` over the 9 box points of j;

where the paper's max is the *log-mean-exp* smooth maximum
``smax(z) = tau * log(mean_k exp(z_k / tau))``, which lies in
``[max z - tau log P, max z]`` (P points) and is 0 when every field value is 0, so far
pairs cost nothing. Headings of fields and boxes are data (held at the warm start).

The data (smoothing right-hand sides, box-point offsets, field rotations and sigmas,
edge points) are CasADi parameters; the structure (agents, horizon, pair and edge index
lists) is :class:`SymbolicNLP`'s ``key``, so a backend that caches its solver on it
re-solves a repeated structure without rebuilding.

Two forms of the same objective: :func:`objective` is one graph that CasADi
differentiates itself (the reference); :func:`functions` adds the gradient and the
Hessian assembled from per-term kernels, which is what the IPOPT backend solves with
(tests compare the two).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from mps_opt.factors.fields import BOX_COEFFS
from mps_opt.lowering import smoothing_jacobian, smoothing_rhs
from mps_opt.problems import TrajectoryNLP


def _structure(nlp: TrajectoryNLP):
    act = np.flatnonzero(np.asarray(nlp.valid, bool))
    N, F = nlp.anchors.shape[:2]
    slot = np.full(N, -1)
    slot[act] = np.arange(len(act))
    pairs = np.asarray(nlp.pairs, np.int64).reshape(-1, 3)
    if len(pairs) and ((slot[pairs[:, 0]] < 0) | (slot[pairs[:, 1]] < 0)).any():
        raise ValueError("TrajectoryNLP: a pair involves an agent that is not a variable")
    em = np.asarray(nlp.edge_mask, bool)
    ei, et = np.nonzero(em.any(-1) & (slot >= 0)[:, None])
    return act, slot, pairs, ei, et


def _sigmas(nlp):
    sl = np.maximum(nlp.length_scale * 0.5 * np.asarray(nlp.length, float), 0.05)
    sw = np.maximum(nlp.width_scale * 0.5 * np.asarray(nlp.width, float), 0.05)
    return sl, sw


PAIR_DATA = 24  # per pair: ox[9], oy[9], d0[2], pc[4]


def _data(nlp: TrajectoryNLP, act, slot, pairs, ei, et):
    """Parameter vector pieces (numpy), in the order the expressions read them:
    [b (na x R), pair data (Q x 24: ox[9], oy[9], d0[2], pc[4]), edge data
    (E x (2P + 4): points[P, 2], ec[4])], each row contiguous (one kernel call's data)."""
    b = smoothing_rhs(nlp.anchors[act], nlp.goals[act], nlp.current[act], nlp.weights.dt)
    sl, sw = _sigmas(nlp)
    H = np.asarray(nlp.heading, float)
    i, j, t = pairs.T if len(pairs) else (np.zeros(0, int),) * 3
    hj = H[j, t]
    cj, sj = np.cos(hj), np.sin(hj)
    al = BOX_COEFFS[:, 0][None] * (0.5 * nlp.length[j])[:, None]
    be = BOX_COEFFS[:, 1][None] * (0.5 * nlp.width[j])[:, None]
    ox = al * cj[:, None] - be * sj[:, None]  # [Q, 9]
    oy = al * sj[:, None] + be * cj[:, None]
    # the other agent's offset from its own current position is added in the expression;
    # constant part of c_j - c_i: p0_j - p0_i
    d0 = nlp.current[j, :2] - nlp.current[i, :2]
    hi = H[i, t]
    pc = np.stack([np.cos(hi) / sl[i], np.sin(hi) / sl[i], np.cos(hi) / sw[i],
                   np.sin(hi) / sw[i]], -1)  # [Q, 4]
    # edge points relative to the agent's current position
    P = nlp.edge_points.shape[2] if nlp.edge_points.ndim == 4 else 0
    ep = (np.asarray(nlp.edge_points, float)[ei, et] - nlp.current[ei, None, :2]) \
        if len(ei) else np.zeros((0, P, 2))
    mask = np.asarray(nlp.edge_mask, bool)[ei, et] if len(ei) else np.zeros((0, P), bool)
    ep = np.where(mask[..., None], ep, 1.0e4)  # far sentinel: field 0
    he = H[ei, et]
    ec = np.stack([np.cos(he) / sl[ei], np.sin(he) / sl[ei], np.cos(he) / sw[ei],
                   np.sin(he) / sw[ei]], -1)
    return [b.reshape(-1), np.concatenate([ox, oy, d0, pc], 1).reshape(-1),
            np.concatenate([ep.reshape(len(ei), 2 * P), ec], 1).reshape(-1)]


def _smax(cols, tau, smooth):
    import casadi as ca

    if not smooth:
        out = cols[0]
        for c in cols[1:]:
            out = ca.fmax(out, c)
        return out
    s = 0
    for c in cols:
        s = s + ca.exp(c / tau)
    return tau * ca.log(s / len(cols))


def _pair_fields(dx, dy, d):
    """Field values of agent i at the 9 box points of j: ``dx, dy`` the position of j
    minus that of i (local frames), ``d`` one pair's 24 data values (any CasADi type:
    a column of the MX data block or a kernel's SX symbol)."""
    import casadi as ca

    cols = []
    for k in range(9):
        ux = dx + d[k] + d[18]
        uy = dy + d[9 + k] + d[19]
        a = ux * d[20] + uy * d[21]
        bb = -ux * d[23] + uy * d[22]
        cols.append(ca.exp(-0.5 * (a ** 2 + bb ** 2)))
    return cols


def _edge_fields(xe, ye, d, P):
    """Field values of an agent at (xe, ye) at its P edge points (``d``: 2P + 4 data)."""
    import casadi as ca

    cols = []
    for k in range(P):
        dx = d[2 * k] - xe
        dy = d[2 * k + 1] - ye
        a = dx * d[2 * P] + dy * d[2 * P + 1]
        bb = -dx * d[2 * P + 3] + dy * d[2 * P + 2]
        cols.append(ca.exp(-0.5 * (a ** 2 + bb ** 2)))
    return cols


def _expressions(nlp: TrajectoryNLP, act, slot, pairs, ei, et, smooth: bool,
                 graph: str = "mx"):
    """(x, p, terms dict of scalars) for the structure, as one CasADi graph that CasADi
    differentiates itself: the reference form of the objective (:func:`functions` is
    the same objective with derivatives assembled per term). ``graph`` "mx":
    vector-valued MX nodes (a few dozen nodes whatever the number of pairs); "sx":
    scalar SX (a node per pair point: tens of seconds to build at 50 agents)."""
    import casadi as ca

    S = ca.MX if graph == "mx" else ca.SX

    F = nlp.anchors.shape[1]
    na = len(act)
    nv = 4 * F
    J, w = smoothing_jacobian(F, nlp.weights)
    R = J.shape[0]
    Q = len(pairs)
    P = nlp.edge_points.shape[2] if nlp.edge_points.ndim == 4 else 0
    E = len(ei)
    sizes = [na * R, Q * PAIR_DATA, E * (2 * P + 4)]
    x = S.sym("x", na * nv)
    p = S.sym("p", int(sum(sizes)))
    off = np.concatenate([[0], np.cumsum(sizes)])
    part = [p[int(off[k]):int(off[k + 1])] for k in range(len(sizes))]
    Jc = J.tocsc()
    Jdm = ca.DM(ca.Sparsity(R, nv, Jc.indptr.tolist(), Jc.indices.tolist()), Jc.data)
    X = ca.reshape(x, nv, na)
    B = ca.reshape(part[0], R, na) if na else S(R, 0)
    res = ca.mtimes(Jdm, X) - B
    wdm = ca.DM(w)
    terms = {"smooth": ca.sum2(ca.sum1(ca.repmat(wdm, 1, na) * res ** 2)) if na else S(0)}
    tau = nlp.smooth_max_temperature
    if Q:
        gi, gj = _pair_gathers(slot, pairs, nv)
        dx = x[gj[0].tolist()] - x[gi[0].tolist()]
        dy = x[gj[1].tolist()] - x[gi[1].tolist()]
        D = ca.reshape(part[1], PAIR_DATA, Q).T
        v = _smax(_pair_fields(dx, dy, [D[:, k] for k in range(PAIR_DATA)]), tau, smooth)
        terms["collision"] = nlp.collision_weight * ca.sum1(v ** 2)
    else:
        terms["collision"] = S(0)
    if E and P:
        ge = _edge_gathers(slot, ei, et, nv)
        De = ca.reshape(part[2], 2 * P + 4, E).T
        v = _smax(_edge_fields(x[ge[0].tolist()], x[ge[1].tolist()],
                               [De[:, k] for k in range(2 * P + 4)], P), tau, smooth)
        terms["obstacle"] = nlp.obstacle_weight * ca.sum1(v ** 2)
    else:
        terms["obstacle"] = S(0)
    return x, p, terms


def _pair_gathers(slot, pairs, nv):
    """([2, Q], [2, Q]): flat variable indices of (x, y) of agent i and of agent j of
    each pair."""
    i, j, t = pairs.T
    return (np.stack([slot[i] * nv + 4 * t, slot[i] * nv + 4 * t + 1]),
            np.stack([slot[j] * nv + 4 * t, slot[j] * nv + 4 * t + 1]))


def _edge_gathers(slot, ei, et, nv):
    """[2, E]: flat variable indices of (x, y) of each edge agent-step."""
    return np.stack([slot[ei] * nv + 4 * et, slot[ei] * nv + 4 * et + 1])


def _compiled(fn, flags: tuple):
    """``fn`` compiled to C through CasADi's JIT with the system C compiler (``flags``,
    e.g. ("-O1",)), or ``fn`` itself when compiling fails (no compiler): the same
    arithmetic either way, only the evaluation speed differs."""
    import os
    import tempfile

    import casadi as ca

    # the compiler's temporary files go to the temp directory, not the caller's working
    # directory (a read-only or shared one must not matter)
    where = os.path.join(tempfile.gettempdir(), "")
    try:
        return ca.Function(fn.name(), fn.sx_in(), fn.call(fn.sx_in()),
                           {"jit": True, "compiler": "shell", "jit_cleanup": True,
                            "jit_options": {"flags": list(flags), "verbose": False,
                                            "directory": where}})
    except (RuntimeError, OSError):
        return fn


@functools.lru_cache(maxsize=16)
def _kernels(tau: float, P: int, smooth: bool = True, jit: tuple | None = None):
    """Per-term SX functions, mapped over the terms by :func:`functions`:
    pair (delta [2] = position of j minus i, data [24]) and edge (position [2],
    data [2P + 4]), each as value ``v^2``, (value, gradient [2]) and the upper triangle
    of the Hessian [3] (h_xx, h_xy, h_yy). A pair term depends on the two positions
    only through their difference, so its 4x4 Hessian is [[h, -h], [-h, h]]: the
    kernel differentiates in 2 variables, the assembly spreads the signs."""
    import casadi as ca

    out = {}
    for name, nd in (("pair", PAIR_DATA), ("edge", 2 * P + 4)):
        z = ca.SX.sym("z", 2)
        d = ca.SX.sym("d", nd)
        cols = _pair_fields(z[0], z[1], d) if name == "pair" else _edge_fields(z[0], z[1], d, P)
        v2 = _smax(cols, tau, smooth) ** 2
        h = ca.hessian(v2, z)[0]
        hu = (h[0, 0], h[0, 1], h[1, 1])
        fns = (ca.Function(f"{name}_f", [z, d], [v2]),
               ca.Function(f"{name}_g", [z, d], [v2, ca.gradient(v2, z)]),
               ca.Function(f"{name}_h", [z, d], [ca.vertcat(*hu)]))
        out[name] = tuple(_compiled(fn, jit) for fn in fns) if jit is not None else fns
    return out


def _dm(A):
    """A scipy sparse matrix as a CasADi DM of the same sparsity."""
    import casadi as ca

    A = A.tocsc()
    A.sort_indices()
    return ca.DM(ca.Sparsity(A.shape[0], A.shape[1], A.indptr.tolist(), A.indices.tolist()),
                 A.data)


def functions(nlp: TrajectoryNLP, jit: tuple | None = None):
    """(x, p, f, grad_f, hess_lag) for ``nlpsol``: the objective of :func:`objective`
    with its gradient and the upper triangle of its Hessian assembled from per-term
    kernels (:func:`_kernels`) instead of CasADi's AD of the whole graph (that built
    in ~1 s and evaluated the Hessian in ~80 ms on the 50-agent scene, its colouring
    sweeping the whole graph per colour).

    The smoothing Hessian is the constant ``2 J'WJ`` per agent; each pair adds
    ``w_C [[h, -h], [-h, h]]`` on (x, y) of agents i and j at step t, each edge
    agent-step ``w_O h``; sparse constant matrices scatter the per-term values into the
    gradient and the Hessian's nonzeros. ``jit``: C compiler flags to compile the
    kernels with (once per process and (tau, P)), None to evaluate them in CasADi's
    virtual machine."""
    import casadi as ca
    import scipy.sparse as sps

    act, slot, pairs, ei, et = _structure(nlp)
    F = nlp.anchors.shape[1]
    na, nv = len(act), 4 * F
    n = na * nv
    J, w = smoothing_jacobian(F, nlp.weights)
    R = J.shape[0]
    Q, E = len(pairs), len(ei)
    P = nlp.edge_points.shape[2] if nlp.edge_points.ndim == 4 else 0
    if not P:
        E = 0
    cw, ow = float(nlp.collision_weight), float(nlp.obstacle_weight)
    sizes = [na * R, Q * PAIR_DATA, len(ei) * (2 * P + 4)]
    x = ca.MX.sym("x", n)
    p = ca.MX.sym("p", int(sum(sizes)))
    off = np.concatenate([[0], np.cumsum(sizes)]).astype(int)
    Jdm = _dm(J)
    W = ca.repmat(ca.DM(w), 1, na)
    res = ca.mtimes(Jdm, ca.reshape(x, nv, na)) - ca.reshape(p[off[0]:off[1]], R, na)
    f = ca.sum2(ca.sum1(W * res ** 2))
    fg = f
    g = ca.reshape(ca.mtimes(2 * Jdm.T, W * res), n, 1)
    # Hessian pattern (upper triangle): the smoothing blocks plus every term's entries
    H0 = sps.kron(sps.eye(na), 2 * (J.T @ sps.diags(w) @ J)).tocoo()
    up = H0.row <= H0.col
    rows, cols, vals = [H0.row[up]], [H0.col[up]], [H0.data[up]]
    lam_f = ca.MX.sym("lam_f")
    hparts = []
    k = _kernels(float(nlp.smooth_max_temperature), int(P), True, jit)
    if Q:
        gi, gj = _pair_gathers(slot, pairs, nv)
        delta = ca.reshape(x[gj.T.reshape(-1).tolist()] - x[gi.T.reshape(-1).tolist()], 2, Q)
        D = ca.reshape(p[off[1]:off[2]], PAIR_DATA, Q)
        kf, kg, kh = (fn.map(Q) for fn in k["pair"])
        f = f + cw * ca.sum2(kf(delta, D))
        v2, gd = kg(delta, D)
        fg = fg + cw * ca.sum2(v2)
        # d/dx_j = +g, d/dx_i = -g
        G = sps.csc_matrix((np.concatenate([np.ones(2 * Q), -np.ones(2 * Q)]),
                            (np.concatenate([gj.T.reshape(-1), gi.T.reshape(-1)]),
                             np.tile(np.arange(2 * Q), 2))), shape=(n, 2 * Q))
        g = g + ca.mtimes(_dm(G), cw * ca.reshape(gd, 2 * Q, 1))
        # the 10 upper entries of [[h, -h], [-h, h]] from h = (h_xx, h_xy, h_yy)
        a, b = (gi[0], gi[1]), (gj[0], gj[1])
        ent = [(a[0], a[0], 0, 1), (a[0], a[1], 1, 1), (a[1], a[1], 2, 1),
               (b[0], b[0], 0, 1), (b[0], b[1], 1, 1), (b[1], b[1], 2, 1),
               (a[0], b[0], 0, -1), (a[0], b[1], 1, -1), (a[1], b[0], 1, -1),
               (a[1], b[1], 2, -1)]
        hparts.append((kh(delta, D), Q, ent))
    if E:
        ge = _edge_gathers(slot, ei, et, nv)
        z = ca.reshape(x[ge.T.reshape(-1).tolist()], 2, E)
        De = ca.reshape(p[off[2]:off[3]], 2 * P + 4, E)
        kf, kg, kh = (fn.map(E) for fn in k["edge"])
        f = f + ow * ca.sum2(kf(z, De))
        v2, gz = kg(z, De)
        fg = fg + ow * ca.sum2(v2)
        G = sps.csc_matrix((np.ones(2 * E), (ge.T.reshape(-1), np.arange(2 * E))),
                           shape=(n, 2 * E))
        g = g + ca.mtimes(_dm(G), ow * ca.reshape(gz, 2 * E, 1))
        ent = [(ge[0], ge[0], 0, 1), (ge[0], ge[1], 1, 1), (ge[1], ge[1], 2, 1)]
        hparts.append((kh(z, De), E, ent))
    # columns of the term Hessians: [3, count] reshaped to 3 * count (term-major)
    srcs = []
    base = 0
    for (_, count, ent), wt in zip(hparts, ([cw] if Q else []) + ([ow] if E else [])):
        for r, c, comp, sign in ent:
            rows.append(np.minimum(r, c))
            cols.append(np.maximum(r, c))
            vals.append(np.zeros(count))
            srcs.append((base + 3 * np.arange(count) + comp, np.full(count, sign * wt)))
        base += 3 * count
    rows, cols = np.concatenate(rows).astype(np.int64), np.concatenate(cols).astype(np.int64)
    pat = sps.csc_matrix((np.ones(len(rows)), (rows, cols)), shape=(n, n))
    pat.sort_indices()
    pat.data = np.arange(pat.nnz, dtype=float)  # each entry's nonzero position
    pos = np.asarray(pat[rows, cols]).ravel().astype(np.int64)
    n0 = len(vals[0])
    hnz = ca.DM(np.bincount(pos[:n0], weights=vals[0], minlength=pat.nnz))
    if srcs:
        src = np.concatenate([s for s, _ in srcs])
        sgn = np.concatenate([s for _, s in srcs])
        M = sps.csc_matrix((sgn, (pos[n0:], src)), shape=(pat.nnz, base))
        hv = ca.vertcat(*[ca.reshape(h, 3 * count, 1) for h, count, _ in hparts])
        hnz = hnz + ca.mtimes(_dm(M), hv)
    sp = ca.Sparsity(n, n, pat.indptr.tolist(), pat.indices.tolist())
    grad_f = ca.Function("grad_f", [x, p], [fg, g], ["x", "p"], ["f", "grad_f_x"])
    hess = ca.Function("hess_lag", [x, p, lam_f, ca.MX.sym("lam_g", 0)],
                       [ca.MX(sp, lam_f * hnz)], ["x", "p", "lam_f", "lam_g"],
                       ["triu_hess_gamma_x_x"])
    return x, p, f, grad_f, hess


def _key(nlp, act, pairs, ei, et):
    P = nlp.edge_points.shape[2] if nlp.edge_points.ndim == 4 else 0
    return (nlp.anchors.shape[1], act.tobytes(), pairs.tobytes(), ei.tobytes(), et.tobytes(),
            P, nlp.weights, nlp.obstacle_weight, nlp.collision_weight,
            nlp.smooth_max_temperature)


def _local(nlp, act):
    x0 = np.array(nlp.initial, float)[act]
    x0[..., :2] -= nlp.current[act, None, :2]
    return x0.reshape(-1)


def nlp_energies(nlp: TrajectoryNLP, states: np.ndarray, smooth: bool = True) -> dict:
    """{"smooth", "obstacle", "collision"} energies of the NLP objective at states
    [N, F, 4] (``smooth=False``: the exact max instead of the smooth maximum)."""
    import casadi as ca

    act, slot, pairs, ei, et = _structure(nlp)
    x, p, terms = _expressions(nlp, act, slot, pairs, ei, et, smooth)
    f = ca.Function("e", [x, p], list(terms.values()))
    pv = np.concatenate(_data(nlp, act, slot, pairs, ei, et))
    xs = np.array(states, float)[act]
    xs[..., :2] -= nlp.current[act, None, :2]
    out = f(xs.reshape(-1), pv)
    out = out if isinstance(out, (list, tuple)) else [out]
    return {k: float(v) for k, v in zip(terms, out)}




@dataclass(frozen=True)
class SymbolicNLP:
    """What a backend needs to solve a TrajectoryNLP: variables ``x`` (the active agents'
    states, positions local to each current position), parameters ``p`` with their
    values ``data``, the objective terms, the start ``x0``, the active agents ``active``
    and ``key`` (equal keys: the same expressions up to parameter values)."""

    active: np.ndarray
    data: np.ndarray
    x0: np.ndarray
    key: tuple
    pairs: int
    edge_states: int


def prepare(nlp: TrajectoryNLP) -> SymbolicNLP:
    """Index structure and parameter values of ``nlp`` (ValueError / IndexError on
    inconsistent arrays)."""
    act, slot, pairs, ei, et = _structure(nlp)
    data = np.concatenate(_data(nlp, act, slot, pairs, ei, et))
    return SymbolicNLP(act, data, _local(nlp, act), _key(nlp, act, pairs, ei, et),
                       int(len(pairs)), int(len(ei)))


def objective(nlp: TrajectoryNLP, graph: str = "mx"):
    """(x, p, f): CasADi variables, parameters and the total objective (smooth max)."""
    act, slot, pairs, ei, et = _structure(nlp)
    x, p, terms = _expressions(nlp, act, slot, pairs, ei, et, smooth=True, graph=graph)
    return x, p, terms["smooth"] + terms["obstacle"] + terms["collision"]


def to_states(nlp: TrajectoryNLP, active: np.ndarray, x: np.ndarray) -> np.ndarray:
    """[N, F, 4] states: the solution ``x`` for the active agents, ``initial`` for the
    others (positions back in the problem's frame)."""
    out = np.array(nlp.initial, float)
    loc = np.asarray(x, float).reshape(len(active), nlp.anchors.shape[1], 4).copy()
    loc[..., :2] += nlp.current[active, None, :2]
    out[active] = loc
    return out
