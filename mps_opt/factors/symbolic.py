"""The MPS factor graph of :class:`~mps_opt.problems.TrajectoryNLP` as CasADi expressions:
the symbolic form of the same factors that :mod:`mps_opt.factors.smooth`,
:mod:`mps_opt.factors.fields` and :mod:`mps_opt.factors.scoring` evaluate in numpy.
An NLP backend (``ipopt``) builds its solver from :func:`objective`.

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
edge points) are CasADi parameters; :func:`structure_key` identifies the structure
(agents, horizon, pair and edge index lists), so a backend that caches its solver on it
re-solves a repeated structure without rebuilding.
"""

from __future__ import annotations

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


def _data(nlp: TrajectoryNLP, act, slot, pairs, ei, et):
    """Parameter vector pieces (numpy), in the order the expression reads them."""
    F = nlp.anchors.shape[1]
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
    return [b.reshape(-1), ox.reshape(-1), oy.reshape(-1), d0.reshape(-1), pc.reshape(-1),
            ep.reshape(-1), ec.reshape(-1)]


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


def _expressions(nlp: TrajectoryNLP, act, slot, pairs, ei, et, smooth: bool,
                 graph: str = "mx"):
    """(x, p, terms dict of scalars) for the structure. ``graph`` "mx": vector-valued
    MX nodes (a few dozen nodes whatever the number of pairs: fast to build and
    differentiate); "sx": scalar SX (faster evaluation, but building and differentiating
    a graph with a node per pair point takes tens of seconds for a 50-agent scene)."""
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
    sizes = [na * R, Q * 9, Q * 9, Q * 2, Q * 4, E * P * 2, E * 4]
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
        i, j, t = pairs.T
        xi = x[(slot[i] * nv + 4 * t).tolist()]
        yi = x[(slot[i] * nv + 4 * t + 1).tolist()]
        xj = x[(slot[j] * nv + 4 * t).tolist()]
        yj = x[(slot[j] * nv + 4 * t + 1).tolist()]
        ox = ca.reshape(part[1], 9, Q).T
        oy = ca.reshape(part[2], 9, Q).T
        d0 = ca.reshape(part[3], 2, Q).T
        pc = ca.reshape(part[4], 4, Q).T
        cols = []
        for k in range(9):
            dx = xj + ox[:, k] + d0[:, 0] - xi
            dy = yj + oy[:, k] + d0[:, 1] - yi
            a = dx * pc[:, 0] + dy * pc[:, 1]
            bb = -dx * pc[:, 3] + dy * pc[:, 2]
            cols.append(ca.exp(-0.5 * (a ** 2 + bb ** 2)))
        v = _smax(cols, tau, smooth)
        terms["collision"] = nlp.collision_weight * ca.sum1(v ** 2)
    else:
        terms["collision"] = S(0)
    if E and P:
        xe = x[(slot[ei] * nv + 4 * et).tolist()]
        ye = x[(slot[ei] * nv + 4 * et + 1).tolist()]
        ep = ca.reshape(part[5], 2 * P, E).T
        ec = ca.reshape(part[6], 4, E).T
        cols = []
        for k in range(P):
            dx = ep[:, 2 * k] - xe
            dy = ep[:, 2 * k + 1] - ye
            a = dx * ec[:, 0] + dy * ec[:, 1]
            bb = -dx * ec[:, 3] + dy * ec[:, 2]
            cols.append(ca.exp(-0.5 * (a ** 2 + bb ** 2)))
        v = _smax(cols, tau, smooth)
        terms["obstacle"] = nlp.obstacle_weight * ca.sum1(v ** 2)
    else:
        terms["obstacle"] = S(0)
    return x, p, terms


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
