"""Sequential convex programming for one joint candidate (all its agents together).

Merit (what is decreased, exactly):
    E_smooth(X) + penalty * (sum of pair violations + sum of road-edge violations)
with, per unordered agent pair and step, ``max(0, margin - sep)`` (``sep`` the SAT box
separation of :mod:`mps_opt.formulations._boxes`, headings from the velocity direction,
held when slow) and per agent-step near a road edge ``max(0, need - box clearance)``
(box clearance = signed distance of the box from the nearest edge segment, positive on
the road side; ``need = min(road_margin, clearance now)``, so an agent already over an
edge is not pushed further than it is now), capped at ``road_cap`` metres (deeper
off-road proposals are left alone: more likely a car park than a road-keeping error).
Pairs whose boxes already overlap at the current state (logged overlaps: nothing can
separate them at step 1) need only ``min(margin, separation now + separation_per_step
* t)`` at step t: never deeper than now, and apart gradually. Agent-steps slower than
``disc_speed`` are checked as their circumscribed discs (their heading, from the
velocity, swings with small velocity changes).

The Gaussian fields f_O and f_C are *not* in the merit: their gradient vanishes at exact
overlap, which stalls SCP; they are kept for scoring the refined candidates.

Iteration k: linearize at X^k with headings and SAT axes held: each pair within reach
(``margin + 2 * trust radius`` of touching) gets the separating-hyperplane row
``n . (c_i - c_j) + s >= h_i(n) + h_j(n) + margin``, each agent-step near an edge the
half-plane row ``n . c + s >= n . e + h(n) + need``, slacks ``s >= 0`` cost
``penalty * s``; positions stay within the trust box ``|p - p^k|_inf <= radius``. The QP
(smoothing Hessian of each involved agent, block diagonal) is solved by the configured
backend, per connected component; where the backend offers sessions (OSQP), a component
with the agents and sparsity pattern of the previous round's is solved by updating that
round's solver object (warm started), not by a new set-up; one whose rows changed is set
up anew, with the multipliers its rows last had (``_Solvers``) as the starting duals. A
component that violates none of its rows at X and whose agents' smoothing gradient is
within ``settled_gradient`` is not solved: X with zero slacks meets its QP's KKT conditions up to
that stationarity residual, so X is its answer within it (with 1e-3, 1,756 of the 3,191 components of a K = 4 run on the bundled
scene). The step is accepted when the true merit decreases by at least ``accept_ratio``
of the predicted decrease; the radius grows on good steps and shrinks on poor or
rejected ones. Stops when the predicted decrease is below tolerance (status OPTIMAL),
or, before the QPs are built, when a weak-duality bound on it (``decrease_bound``, with
the multipliers the rows last had) is: the QPs of a round's last iteration only confirm
the stop, and the bound certifies it without them (with ``stop_bound``; on the bundled
scene 111 of 146 such iterations at K = 8; such an iteration counts as one). The same
bound per component leaves out the components whose QPs can lower the model by least,
while their bounds sum to at most ``skip_bound`` times the stopping tolerance: they keep
their states (the components already converged; with 0.1, 61% fewer QPs on a real scene,
tests). It also stops at ``max_iterations`` iterations (MAX_ITERATIONS) or ``time_limit`` CPU seconds (TIME_LIMIT;
CPU, not wall, time: see ``limit_clock``). The result
is the last accepted iterate, so the merit never increases; a candidate whose QPs all
failed keeps the smoothed (two_step) states and reports the backend's status.
"""

from __future__ import annotations

import dataclasses
import functools
import time
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from pydantic import Field

from mps_opt.kinematics import heading_from_velocity
from mps_opt.formulations._boxes import dot2, half_extent, separation
from mps_opt.compiled import run_serial
from mps_opt.formulations._pair_kernel import near_pairs
from mps_opt.formulations.base import _Strict
from mps_opt.lowering import smoothing_energy, smoothing_qp_matrices, smoothing_q, smoothing_rhs
from mps_opt.problems import QuadraticProgram, SmoothingWeights, SolveStatus


class SCPSettings(_Strict):
    """The knobs of the SCP algorithm (the ``scp`` preset sets them; see the module
    docstring for their meaning). Distances in m, times in s."""

    collision_margin: float = Field(0.1, ge=0)  # m between boxes
    road_margin: float = Field(0.2, ge=0)  # m between a box and a road edge
    penalty: float = Field(100.0, gt=0)  # merit per metre of violation per step
    trust_radius: float = Field(2.0, gt=0)  # m, initial
    trust_min: float = Field(0.02, gt=0)
    trust_max: float = Field(3.0, gt=0)
    max_iterations: int = Field(15, ge=1)  # SCP iterations (linearizations) per candidate
    # CPU s per candidate (limit_clock): a guard; max_iterations ends the candidates
    time_limit: float = Field(60.0, gt=0)
    accept_ratio: float = Field(0.1, gt=0, lt=1)
    tolerance: float = Field(1e-2, gt=0)  # stop: predicted decrease < tol * (1 + merit)
    slack_quadratic: float = Field(1e-2, ge=0)  # slack cost's quadratic part (keeps the QP strictly convex)
    heading_rounds: int = Field(3, ge=1)  # SCP rounds with box headings refreshed
    separation_per_step: float = Field(0.05, ge=0)  # m/step for pairs overlapping now
    pair_reach: float = Field(1.0, ge=0)  # pairs within margin + pair_reach * radius get a row
    disc_speed: float = Field(2.0, ge=0)  # m/s: slower agent-steps are checked as discs
    road_cap: float = Field(3.0, gt=0)  # m: deeper off-road is not pulled back (a far
    # off-road proposal is more likely a car park than a road-keeping error)
    qp_threads: int = Field(1, ge=1)  # component QPs of an iteration solved concurrently
    # a component that violates none of its rows at X and whose agents' smoothing
    # gradient is at most this (inf-norm) is at its QP's optimum already: no QP (0: every
    # component is solved)
    settled_gradient: float = Field(1e-3, ge=0)
    # stop a round without its last QPs where a dual bound on their predicted decrease
    # (decrease_bound) is below the tolerance: the same stop, certified without solving
    stop_bound: bool = True
    # components whose QPs could lower the model by little (decrease_bound, each alone)
    # keep their states, smallest first, while those bounds sum to at most this fraction
    # of the stopping tolerance (0: every unsettled component is solved)
    skip_bound: float = Field(0.1, ge=0, lt=1)


@dataclass(frozen=True)
class CandidateScene:
    """One joint candidate in the scene frame. N agents, F steps.

    anchors [N, F, 2], goals [N, 2], current [N, 4], heading0 [N], present [N],
    length, width [N]; road_kept [N] agents kept on the road, road_need [N] (m);
    grid: RoadEdgeGrid (world frame) or None; origin [2] (world = frame + origin).
    """

    anchors: np.ndarray
    goals: np.ndarray
    current: np.ndarray
    heading0: np.ndarray
    present: np.ndarray
    length: np.ndarray
    width: np.ndarray
    road_kept: np.ndarray
    road_need: np.ndarray
    grid: object
    origin: np.ndarray
    min_speed: float  # m/s: below it a box heading is held (the formulation's field setting)
    overlapping: dict = dataclasses.field(default_factory=dict)  # (i, j) i < j -> sep now
    heading: np.ndarray | None = None  # [N, F] fixed box headings (None: from velocity)
    road: tuple | None = None  # held road half-planes (road_half_planes), set per round
    disc: np.ndarray | None = None  # [N, F] slow agent-steps checked as discs (per round)


@dataclass(frozen=True)
class SCPOutcome:
    states: np.ndarray  # [N, F, 4]
    status: SolveStatus
    iterations: int  # SCP iterations: linearizations solved by QPs, or certified (below)
    accepted: int
    merit_start: float
    merit: float
    violation_start: float
    violation: float
    seconds: float
    reused: int = 0  # QPs solved by updating the previous round's solver (no new set-up)
    certified: int = 0  # iterations that stopped by the decrease bound, without QPs
    skipped: int = 0  # component QPs left out by skip_bound


def _headings(X, scene, min_speed):
    """[N, F] box headings: held at those of the starting (smoothed) candidate when
    given (heading from the velocity direction jumps for slow agents and would make the
    merit discontinuous), else from X's velocities."""
    if scene.heading is not None:
        return scene.heading
    return heading_from_velocity(X[..., 2:], scene.heading0, min_speed)


def _pair_need(i, j, t, scene: CandidateScene, s: SCPSettings) -> np.ndarray:
    """[P] separation required of pair-steps: the margin, except for pairs whose boxes
    overlap already at the current state (``scene.overlapping``: pair -> separation now),
    which may separate at ``separation_per_step`` m per step from where they are (no
    collision-free answer exists for their first steps)."""
    need = np.full(len(i), s.collision_margin)
    if scene.overlapping and len(i):
        sep0 = np.array([scene.overlapping.get((a, b), np.inf) for a, b in
                         zip(i.tolist(), j.tolist())])
        need = np.minimum(need, sep0 + s.separation_per_step * (t + 1))
    return need


def _pairs(X, H, scene: CandidateScene, reach: float):
    """(i, j, t, sep, axis, ext_i, ext_j) of present pairs (i < j) and steps within
    ``reach`` of touching (centres within the half diagonals plus the reach), in the
    order (i, j, t): the box separation (m), its axis [P, 2] (from j to i) and the
    boxes' half extents along it (m). One compiled pass (:mod:`._pair_kernel`), the same
    to the bit as :func:`_pairs_numpy`."""
    D = scene.disc
    use_disc = D is not None
    return run_serial(near_pairs, (X[..., :2], np.cos(H), np.sin(H), scene.length,
                                   scene.width, 0.5 * np.hypot(scene.length, scene.width),
                                   D if use_disc else np.zeros((1, 1), bool), use_disc,
                                   scene.present, float(reach)))


def warm_pairs(scene: CandidateScene) -> None:
    """Load :func:`_pairs`'s compiled pass for the array types of ``scene`` (with and
    without discs) in this process: scp's candidate workers are forked per replan, and a
    worker that loaded it itself would pay numba's cache load (13-21 ms measured) every
    time."""
    N = len(scene.present)
    X = np.zeros((N, 1, 4))
    for disc in (None, np.zeros((N, 1), bool)):
        _pairs(X, np.zeros((N, 1)), dataclasses.replace(scene, disc=disc), 0.0)


def _pairs_numpy(X, H, scene: CandidateScene, reach: float):
    """:func:`_pairs` by numpy array operations: the reference of its compiled pass (a test
    checks that the two agree to the bit)."""
    N, F = H.shape
    iu, ju = np.triu_indices(N, 1)
    keep = scene.present[iu] & scene.present[ju]
    iu, ju = iu[keep], ju[keep]
    if len(iu) == 0:
        e = np.zeros(0, np.int64)
        return e, e, e, np.zeros(0), np.zeros((0, 2)), np.zeros(0), np.zeros(0)
    diag = 0.5 * np.hypot(scene.length, scene.width)
    # pairs whose position boxes over the horizon, grown by the reach, do not meet are
    # never near: most pairs of a scene, left out before the per-step test (which keeps
    # the same (pair, step) order on the rest)
    xy = X[..., :2]
    # [N, 2]: reduced along a contiguous last axis (numpy's reduction over the middle
    # axis of the strided [N, F, 2] view took 14x as long)
    per_axis = np.ascontiguousarray(xy.transpose(0, 2, 1))
    lo, hi = per_axis.min(2), per_axis.max(2)
    gap = np.maximum(lo[iu] - hi[ju], lo[ju] - hi[iu]).max(-1)
    cand = gap < diag[iu] + diag[ju] + reach
    iu, ju = iu[cand], ju[cand]
    d = xy[iu] - xy[ju]
    near = dot2(d, d) < ((diag[iu] + diag[ju] + reach) ** 2)[:, None]
    p, t = np.nonzero(near)
    i, j = iu[p], ju[p]
    D = scene.disc
    sep, axis = separation(X[i, t, :2], X[j, t, :2], H[i, t], H[j, t], scene.length[i],
                           scene.width[i], scene.length[j], scene.width[j],
                           None if D is None else D[i, t], None if D is None else D[j, t])
    ext_i = half_extent(axis, H[i, t], scene.length[i], scene.width[i],
                        None if D is None else D[i, t])
    ext_j = half_extent(axis, H[j, t], scene.length[j], scene.width[j],
                        None if D is None else D[j, t])
    return i, j, t, sep, axis, ext_i, ext_j


def _slow(X, s) -> np.ndarray:
    """[N, F] agent-steps slower than ``disc_speed``: their heading (from the velocity)
    swings with small changes of the velocity, so they are checked as discs."""
    return np.hypot(X[..., 2], X[..., 3]) < s.disc_speed


def road_half_planes(X, scene: CandidateScene):
    """(normal [N, F, 2], point [N, F, 2] (frame), on [N, F]): the half-plane of the road
    edge nearest to each kept agent-step of X (exact nearest segment; none beyond the
    grid's radius, where the side of the nearest edge says little: car parks, plazas).
    Held during a round: the signed distance to the *nearest* edge jumps where two edges
    are equally near with the point on different sides of them, so a merit on it would
    not be continuous; fixed half-planes are exactly linear."""
    N, F = X.shape[:2]
    normal = np.zeros((N, F, 2))
    point = np.zeros((N, F, 2))
    on = np.zeros((N, F), bool)
    if scene.grid is None or not scene.road_kept.any():
        return normal, point, on
    idx = np.flatnonzero(scene.road_kept & scene.present)
    n, c, clear, found = scene.grid.exact_half_planes(X[idx, :, :2] + scene.origin,
                                                      max_distance=scene.grid.radius)
    normal[idx], point[idx] = n, c - scene.origin
    on[idx] = found & (np.abs(clear) <= scene.grid.radius)
    return normal, point, on


def _road(X, H, scene: CandidateScene):
    """(i, t, normal, point (frame), box clearance) of the held road half-planes."""
    if scene.road is None:
        e = np.zeros(0, np.int64)
        return e, e, np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0)
    normal, point, on = scene.road
    i, t = np.nonzero(on)
    nn, cc = normal[i, t], point[i, t]
    box = dot2(X[i, t, :2] - cc, nn) - half_extent(
        nn, H[i, t], scene.length[i], scene.width[i], None if scene.disc is None
        else scene.disc[i, t])
    return i, t, nn, cc, box


def _smooth_energy(X, scene, weights):
    e = smoothing_energy(X, scene.anchors, scene.goals, scene.current, weights)
    return float(np.where(scene.present, e, 0.0).sum())


def merit(X, scene: CandidateScene, weights: SmoothingWeights, s: SCPSettings):
    """(merit, total violation (m)) of states X [N, F, 4]."""
    H = _headings(X, scene, scene.min_speed)
    i, j, t, sep = _pairs(X, H, scene, s.collision_margin)[:4]
    v_pair = np.maximum(_pair_need(i, j, t, scene, s) - sep, 0.0).sum()
    ri, _, _, _, box = _road(X, H, scene)
    v_road = np.clip(scene.road_need[ri] - box, 0.0, s.road_cap).sum()
    v = float(v_pair + v_road)
    return _smooth_energy(X, scene, weights) + s.penalty * v, v


def _rows(X, scene: CandidateScene, s: SCPSettings, radius: float):
    """Linearization data at X: pair rows (i, j, t, axis, h_i, h_j) and road rows
    (i, t, normal, point, extent), only those that can be violated within the trust
    region (the separation changes by at most 2 * radius, a box clearance by radius)."""
    H = _headings(X, scene, scene.min_speed)
    reach = s.collision_margin + s.pair_reach * radius
    pi, pj, pt, psep, paxis, hi_, hj_ = _pairs(X, H, scene, reach)
    need = _pair_need(pi, pj, pt, scene, s)
    keep = psep < need + s.pair_reach * radius
    pi, pj, pt, paxis, need = pi[keep], pj[keep], pt[keep], paxis[keep], need[keep]
    hi_, hj_ = hi_[keep], hj_[keep]
    ri, rt, rn, rc, rbox = _road(X, H, scene)
    # rows where the violation can appear within the trust region and is below the cap
    # (a capped hinge is not convex; the rows left out keep their violation at X as a
    # constant of the model, so the model equals the merit at X)
    viol = scene.road_need[ri] - rbox
    keep = (viol > -radius) & (viol < s.road_cap)
    excluded = float(np.clip(viol[~keep], 0.0, s.road_cap).sum())
    ri, rt, rn, rc = ri[keep], rt[keep], rn[keep], rc[keep]
    D = scene.disc
    rh = half_extent(rn, H[ri, rt], scene.length[ri], scene.width[ri],
                     None if D is None else D[ri, rt])
    return (pi, pj, pt, paxis, hi_ + hj_ + need), (ri, rt, rn, rc, rh), excluded


def _components(N: int, pairs, road) -> tuple[list[np.ndarray], np.ndarray]:
    """Agents coupled by pair rows, as connected components (each is an independent QP:
    the objective is separable per agent and a row couples only its pair): (agents of
    each component, label [N] = the component index of each agent, -1 uninvolved),
    components in the order of their least agent index."""
    pi, pj = pairs[0], pairs[1]
    involved = np.zeros(N, bool)
    involved[pi] = involved[pj] = involved[road[0]] = True
    if not involved.any():
        return [], np.full(N, -1)
    # label propagation: across each coupled pair both agents take the lesser label,
    # then each agent its label's label (pointer jumping), until nothing changes; labels
    # only fall and stay within a component, whose least agent keeps its own, so the
    # fixed point labels every agent with its component's least index (scipy's
    # connected_components cost more than this on graphs of tens of agents)
    label = np.arange(N)
    if len(pi):
        e = np.unique(pi * N + pj)
        a, b = e // N, e % N
        while True:
            m = np.minimum(label[a], label[b])
            nxt = label.copy()
            np.minimum.at(nxt, a, m)
            np.minimum.at(nxt, b, m)
            nxt = nxt[nxt]
            if np.array_equal(nxt, label):
                break
            label = nxt
    label = np.where(involved, label, -1)
    ids = np.unique(label[label >= 0])
    remap = np.full(N + 1, -1)  # remap[-1] = -1 for the uninvolved
    remap[ids] = np.arange(len(ids))
    label = remap[label]
    return [np.flatnonzero(label == c) for c in range(len(ids))], label


@functools.lru_cache(maxsize=256)
def _joint_hessian(F: int, weights: SmoothingWeights, na: int, ns: int, slack_weight: float):
    """The QP Hessian of na agents and ns slacks (block diagonal: the smoothing Hessian
    P1 [4F, 4F] of each agent, then ``slack_weight`` on each slack), cached by shape. Its
    CSC arrays are written directly (P1's repeated with shifted row indices): scipy's
    kron / block_diag cost more than many of the solves."""
    P1 = smoothing_qp_matrices(F, weights)[0]
    nv, k = P1.shape[0], P1.nnz
    shift = np.arange(na)[:, None]
    data = np.concatenate([np.tile(P1.data, na), np.full(ns, float(slack_weight))])
    indices = np.concatenate([(P1.indices[None] + nv * shift).reshape(-1),
                              na * nv + np.arange(ns)]).astype(np.int32)
    indptr = np.concatenate([(P1.indptr[:-1][None] + k * shift).reshape(-1),
                             na * k + np.arange(ns + 1)]).astype(np.int32)
    n = na * nv + ns
    P = sp.csc_matrix((data, indices, indptr), shape=(n, n))
    P.has_sorted_indices = True
    return P


def smoothing_linear_terms(scene: CandidateScene, weights: SmoothingWeights) -> np.ndarray:
    """[N, 4F] linear term q of each agent's smoothing energy (local positions): it
    depends on the candidate only, so it is computed once, not per QP."""
    F = scene.anchors.shape[1]
    _, J, w = smoothing_qp_matrices(F, weights)
    b = smoothing_rhs(scene.anchors, scene.goals, scene.current, weights.dt)
    return smoothing_q(J, w, b)


def _csc(rows: np.ndarray, cols: np.ndarray, vals: np.ndarray, shape) -> sp.csc_matrix:
    """The CSC matrix of distinct (row, col) entries, sorted within columns, explicit
    zeros kept: what ``sp.csc_matrix((vals, (rows, cols)))`` gives, without its COO
    round trip (which cost more than many of the QP solves). One argsort of the entries'
    column-major positions (distinct, so the order is that of ``np.lexsort((rows,
    cols))``) takes half the time of the lexsort."""
    order = np.argsort(cols.astype(np.int64) * shape[0] + rows)
    indptr = np.zeros(shape[1] + 1, np.int32)
    np.cumsum(np.bincount(cols, minlength=shape[1]), out=indptr[1:])
    A = sp.csc_matrix((vals[order], rows[order].astype(np.int32), indptr), shape=shape)
    A.has_sorted_indices = True
    return A


def _component_qp(X, scene: CandidateScene, weights: SmoothingWeights, s: SCPSettings,
                  radius: float, agents: np.ndarray, pm: np.ndarray, rm: np.ndarray,
                  pairs, road, slack_weight: float, q_smooth: np.ndarray,
                  initial_dual: np.ndarray | None = None):
    """The convexified QP of one component (agents [na]; pm, rm: its pair and road rows
    among ``pairs`` and ``road``); variables: their states (positions local to s^0,
    layout of mps_opt.lowering), then one slack per row. q_smooth [N, 4F]: see
    :func:`smoothing_linear_terms`; initial_dual [m]: the QP's ``initial_dual`` (rows as
    :func:`_row_keys` names them).

    Rows: pair rows, road rows (each with its slack), slack >= 0, then the trust box of
    every position (agent, step, axis)."""
    N, F = X.shape[:2]
    pi, pj, pt, paxis, pext = (a[pm] for a in pairs)
    ri, rt, rn, rc, rh = (a[rm] for a in road)
    na = len(agents)
    slot = np.full(N, -1)
    slot[agents] = np.arange(na)
    nv = 4 * F
    m, mr = len(pi), len(ri)
    ns = m + mr
    # a small quadratic on the slacks keeps ADMM well conditioned (the merit and the
    # model stay the exact L1 penalty)
    P = _joint_hessian(F, weights, na, ns, slack_weight)
    q = np.concatenate([q_smooth[agents].reshape(-1), np.full(ns, s.penalty)])
    p0 = scene.current[:, :2]
    ci = slot[pi] * nv + 4 * pt  # column of x_i(t); + 1 for y
    cj = slot[pj] * nv + 4 * pt
    cr = slot[ri] * nv + 4 * rt
    rp, rr = np.arange(m), m + np.arange(mr)
    slack = na * nv + np.arange(ns)
    npos = na * F * 2
    trust_cols = (np.arange(na * F) * 4)[:, None] + np.arange(2)  # [na F, 2] x, y columns
    rows = np.concatenate([rp, rp, rp, rp, rp, rr, rr, rr, np.arange(ns) + ns,
                           2 * ns + np.arange(npos)])
    cols = np.concatenate([ci, cj, ci + 1, cj + 1, slack[:m], cr, cr + 1, slack[m:], slack,
                           trust_cols.reshape(-1)])
    vals = np.concatenate([paxis[:, 0], -paxis[:, 0], paxis[:, 1], -paxis[:, 1], np.ones(m),
                           rn[:, 0], rn[:, 1], np.ones(mr), np.ones(ns), np.ones(npos)])
    A = _csc(rows, cols, vals, (2 * ns + npos, na * nv + ns))
    loc = X[agents].copy()
    loc[..., :2] -= p0[agents][:, None]
    pos = loc[..., :2].reshape(-1)
    l = np.concatenate([pext - dot2(paxis, p0[pi] - p0[pj]),  # pext: h_i + h_j + need
                        dot2(rn, rc - p0[ri]) + rh + scene.road_need[ri],
                        np.zeros(ns), pos - radius])
    u = np.concatenate([np.full(2 * ns, np.inf), pos + radius])
    x0 = np.concatenate([loc.reshape(-1), np.zeros(ns)])
    # (A x0)[:ns] sums the same entries in the same order as A[:ns] @ x0, without the
    # row slicing
    x0[na * nv:] = np.maximum(l[:ns] - (A @ x0)[:ns], 0.0)
    return QuadraticProgram(P=P, q=q, A=A, l=l, u=u, initial=x0, initial_dual=initial_dual)


def _key(N: int, F: int, kind, i, j, t, axis):
    """The integer naming a QP row (kind, i, j, t, axis); see :func:`_row_keys`."""
    return (((kind * N + i) * N + j) * F + t) * 2 + axis


def _constraint_keys(N: int, F: int, pairs, road) -> tuple[np.ndarray, np.ndarray]:
    """(pair row keys [P], road row keys [R]) of all of ``pairs`` and ``road``, as
    :func:`_row_keys` names them (kinds 0 and 1)."""
    return (_key(N, F, 0, pairs[0], pairs[1], pairs[2], 0).astype(np.int64),
            _key(N, F, 1, road[0], 0, road[1], 0).astype(np.int64))


def _row_keys(N: int, F: int, agents: np.ndarray, pairs, road, pm, rm) -> np.ndarray:
    """[m] an integer per row of :func:`_component_qp`'s QP that names what the row
    constrains, the same in every QP of the candidate: (kind, i, j, t, axis) with kind 0 a
    pair row (i, j, t), 1 a road row (i, t), 2 and 3 their slacks' bounds, 4 the trust
    box of agent i's position axis at t. A row of a later QP with the same key is the
    same constraint at a new linearization point."""
    pi, pj, pt = pairs[0][pm], pairs[1][pm], pairs[2][pm]
    ri, rt = road[0][rm], road[1][rm]
    z = np.zeros(len(ri), np.int64)
    steps = np.tile(np.repeat(np.arange(F), 2), len(agents))  # trust rows: agent, step, axis
    return np.concatenate([
        _key(N, F, 0, pi, pj, pt, 0), _key(N, F, 1, ri, z, rt, 0), _key(N, F, 2, pi, pj, pt, 0),
        _key(N, F, 3, ri, z, rt, 0),
        _key(N, F, 4, np.repeat(agents, 2 * F), 0, steps, np.tile([0, 1], len(agents) * F))]
    ).astype(np.int64)


def scp_candidate(X0: np.ndarray, scene: CandidateScene, weights: SmoothingWeights,
                  settings: SCPSettings, backend, qp_options: dict | None = None) -> SCPOutcome:
    """Refine one candidate's states X0 [N, F, 4] (frame) jointly; see module docstring.

    The boxes' headings are held during a round of SCP iterations (heading from the
    velocity direction jumps for slow agents and would make the merit discontinuous);
    after a round they are refreshed from the new velocities and, if that exposes new
    violations, another round runs (``heading_rounds`` at most), within one budget of
    ``max_iterations`` iterations and ``time_limit`` seconds. No further round runs when the
    refresh raises the merit by less than the stopping tolerance of a converged round.
    """
    t_start = time.perf_counter()
    s = settings
    clock = limit_clock(s.qp_threads)
    c_start = clock()
    X = np.array(X0, dtype=np.float64)
    fixed = scene.heading is not None
    iters = accepted = reused = certified = skipped = 0
    status = SolveStatus.OPTIMAL
    f0 = v0 = None
    f_last = None  # the merit the last round ended at (with that round's headings)
    X_r = None  # the states f_r, v_r were computed at (the merit with refreshed headings)
    solvers = _Solvers(backend, qp_options or {})
    for _round in range(1 if fixed else max(1, s.heading_rounds)):
        sc = scene if fixed else dataclasses.replace(
            scene, heading=heading_from_velocity(X[..., 2:], scene.heading0, scene.min_speed))
        sc = dataclasses.replace(sc, road=road_half_planes(X, sc), disc=_slow(X, s))
        f_r, v_r = merit(X, sc, weights, s)
        if f0 is None:
            f0, v0 = f_r, v_r
        if _round > 0 and v_r <= 1e-3:
            break  # the refreshed headings expose no violation
        if f_last is not None and status == SolveStatus.OPTIMAL and \
                f_r - f_last <= s.tolerance * (1.0 + abs(f_last)):
            # the last round stopped as converged (predicted decrease below tolerance) and
            # the refreshed headings raise the merit by less than that tolerance: another
            # round mostly solves one QP only to stop again
            break
        X_r = X
        X, status, it, acc, f, v, re, ce, sk = _rounds(X, sc, weights, s, solvers,
                                                       s.max_iterations - iters,
                                                       s.time_limit - (clock() - c_start),
                                                       (f_r, v_r))
        f_last = f
        iters += it
        accepted += acc
        reused += re
        certified += ce
        skipped += sk
        if acc == 0 or iters >= s.max_iterations or status == SolveStatus.TIME_LIMIT:
            break
    if not fixed and X is X_r:  # no step since the headings were last refreshed
        f, v = f_r, v_r
    elif not fixed:  # report the merit with the headings the result will be given
        sc = dataclasses.replace(
            scene, heading=heading_from_velocity(X[..., 2:], scene.heading0, scene.min_speed))
        sc = dataclasses.replace(sc, road=road_half_planes(X, sc), disc=_slow(X, s))
        f, v = merit(X, sc, weights, s)
    if accepted == 0 and not status.ok:
        X = np.array(X0, dtype=np.float64)  # the two_step result
    return SCPOutcome(X, status, iters, accepted, f0, f, v0, v, time.perf_counter() - t_start,
                      reused, certified, skipped)


def limit_clock(qp_threads: int):
    """The clock that ``time_limit`` is counted on: CPU seconds, not wall seconds.

    A wall-clock limit cuts more candidates the more the machine is loaded: the 84-agent
    scene's scp cell, rerun with two sweep workers and a test suite on two cores, ran 1.7x
    longer and stopped 191 of its 256 candidates by the limit instead of 7, so the
    metrics moved with the load. CPU time is what this candidate's own work used. With
    one QP thread the QPs run in the calling thread, whose CPU time is counted (other
    threads of a process, e.g. a pool scoring beside it, do not count); with a pool of
    ``qp_threads`` the whole process's CPU time is."""
    return time.thread_time if qp_threads <= 1 else time.process_time


class _Solvers:
    """The QP solvers of one candidate's rounds: where the backend offers sessions
    (``session(**options)``, e.g. OSQP: a solver object kept and updated while the QP's
    sparsity pattern stays), one session per component, keyed by its agents and kept
    for the candidate's whole refinement (a rejected step keeps the linearization point
    and only shrinks the trust box; between accepted steps most components keep their
    agents and rows; a component left out for some iterations comes back with its
    pattern); else ``backend.solve`` per QP. Looked up on the backend's class: a wrapper
    that forwards attributes to an inner backend (``faulty``) must not be bypassed.

    Also the last multipliers of every row the candidate's QPs have had (by
    :func:`_row_keys`; from backends that report them, ``extras["dual"]``): a QP gets
    those of its rows as ``initial_dual``. A component whose rows changed (a pair came
    within reach, components merged) needs a new set-up, and its duals would otherwise
    start at zero: on the bundled scene such QPs took 82-98 ADMM iterations on average
    against 12 for the updates, which keep theirs."""

    def __init__(self, backend, qp_options: dict):
        self.backend, self.qp_options = backend, qp_options
        self._session = getattr(type(backend), "session", None)
        self._by_agents: dict = {}
        self._keys = np.zeros(0, np.int64)  # sorted row keys with a known multiplier
        self._duals = np.zeros(0)

    def _find(self, keys: np.ndarray):
        """(position in the sorted known keys, whether it holds that key) of each key;
        the known keys must not be empty."""
        at = np.minimum(np.searchsorted(self._keys, keys), len(self._keys) - 1)
        return at, self._keys[at] == keys

    def initial_dual(self, keys: np.ndarray) -> np.ndarray | None:
        """[m] the last multipliers of rows ``keys`` (0 for rows not seen), None when
        none was seen."""
        if not len(self._keys) or not len(keys):
            return None
        at, hit = self._find(keys)
        return np.where(hit, self._duals[at], 0.0) if hit.any() else None

    def remember(self, keys: np.ndarray, dual) -> None:
        """Keep the multipliers ``dual`` [m] of rows ``keys`` (replacing older ones)."""
        if dual is None or not len(keys):
            return
        dual = np.asarray(dual, dtype=np.float64).reshape(-1)
        if len(self._keys):
            at, old = self._find(keys)
            self._duals[at[old]] = dual[old]
            keys, dual = keys[~old], dual[~old]
            if not len(keys):
                return
            keys, dual = np.concatenate([self._keys, keys]), np.concatenate([self._duals, dual])
        order = np.argsort(keys, kind="stable")
        self._keys, self._duals = keys[order], dual[order]

    def round(self, comps: list[np.ndarray]) -> list:
        """The solve function of each component of a round: the session of the last
        component with the same agents (kept while other rounds ran without it: a
        component left out by ``skip_bound`` or settled for a while keeps its pattern),
        else a new one."""
        if self._session is None:
            return [lambda qp: self.backend.solve(qp, **self.qp_options)] * len(comps)
        out = []
        for agents in comps:
            key = agents.tobytes()
            if key not in self._by_agents:
                self._by_agents[key] = self.backend.session(**self.qp_options)
            out.append(self._by_agents[key].solve)
        return out


def _smoothing_gradient(X, scene, q_smooth, weights) -> np.ndarray:
    """[N, 4F] gradient ``P1 z + q`` of each agent's smoothing energy at X (z: X with
    positions local to the current ones, the QP variables' layout)."""
    F = X.shape[1]
    P1 = smoothing_qp_matrices(F, weights)[0]
    z = X.copy()
    z[..., :2] -= scene.current[:, None, :2]
    return (P1 @ z.reshape(len(z), -1).T).T + q_smooth


def row_violations(X, scene: CandidateScene, pairs, road) -> tuple[np.ndarray, np.ndarray]:
    """(pair [P], road [R]): each row's linearized violation at X, ``l - a'X``: a pair
    row's ``h_i + h_j + need - axis . (c_i - c_j)``, a road row's need minus its box
    clearance (positive where violated; exact at X, the linearization point)."""
    pi, pj, pt, paxis, pext = pairs
    ri, rt, rn, rc, rh = road
    p = X[..., :2]
    return (pext - dot2(paxis, p[pi, pt] - p[pj, pt]),
            rh + scene.road_need[ri] - dot2(rn, p[ri, rt] - rc))


def _settled(viol, pairs, road, pl, rl, ncomp: int, grad, tol: float):
    """[C] components already at their QP's optimum: no row violated at X (``viol``, the
    rows' violations by :func:`row_violations`, none positive) and every agent's
    smoothing gradient ``grad`` [N, 4F] (:func:`_smoothing_gradient`) at X within ``tol``
    (inf-norm). Then X with zero slacks is feasible and meets the QP's KKT
    conditions (multipliers zero on its rows and the trust box, ``penalty`` on the slack
    bounds) up to a stationarity residual of ``tol``: the QP's optimum could lower its
    objective only by what that residual allows (on a real scene at 1e-3: by 5.6e-7 at
    most, tests)."""
    pi, pj, ri = pairs[0], pairs[1], road[0]
    vp, vr = viol
    violated = np.zeros(ncomp, bool)
    violated[pl[vp > 0]] = True
    violated[rl[vr > 0]] = True
    g = np.abs(grad).max(1)  # [N]
    worst = np.zeros(ncomp)
    np.maximum.at(worst, pl, g[pi])
    np.maximum.at(worst, pl, g[pj])
    np.maximum.at(worst, rl, g[ri])
    return ~violated & (worst <= tol)


@functools.lru_cache(maxsize=8)
def _smoothing_cholesky(F: int, weights: SmoothingWeights) -> np.ndarray:
    """The banded Cholesky factor (upper, LAPACK band storage) of the smoothing Hessian
    P1 [4F, 4F], once per horizon and weights. P1 is positive definite (smallest
    eigenvalue 0.021 at F = 80 with the paper's weights) with bandwidth 4. Solves with
    it are banded LAPACK, not a dense product with P1's inverse: OpenBLAS runs a dense
    product on a thread per core, and in the forked candidate workers (one per core)
    those threads made scp's K = 16 run 2x slower."""
    import scipy.linalg

    P1 = smoothing_qp_matrices(F, weights)[0].tocoo()
    bw = int(np.abs(P1.row - P1.col).max())
    band = np.zeros((bw + 1, P1.shape[0]))
    upper = P1.col >= P1.row
    band[bw + P1.row[upper] - P1.col[upper], P1.col[upper]] = P1.data[upper]
    return scipy.linalg.cholesky_banded(band)


def _smoothing_solve(r: np.ndarray, F: int, weights: SmoothingWeights) -> np.ndarray:
    """P1^-1 r for r [a, 4F] (each row one agent's vector)."""
    import scipy.linalg

    if not len(r):
        return r.copy()
    return scipy.linalg.cho_solve_banded((_smoothing_cholesky(F, weights), False), r.T,
                                         check_finite=False).T


def decrease_bound(X, scene: CandidateScene, pairs, road, viol, pl, rl, ncomp: int, grad,
                   y_pair, y_road, f: float, excluded: float, weights: SmoothingWeights,
                   s: SCPSettings) -> tuple[float, np.ndarray]:
    """(total, per component [C]): upper bounds on the predicted decrease that the QPs at
    X of the components still to solve (``ncomp`` of them: pair rows with ``pl >= 0``,
    road rows with ``rl >= 0``; the others keep their states) can give, together and each
    alone, whatever their (approximate) solutions.

    Weak duality of each component's L1 model (the exact penalty that the predicted
    decrease uses), relaxed to no trust box: for multipliers y in [0, penalty] of its
    rows, every x has
        E(x) + penalty * sum max(0, l - a'x) >= E(X) + y'v - 1/2 r'P^-1 r
    with v = l - a'X the rows' violations at X, r = grad E(X) - A'y and P the smoothing
    Hessian of each agent (E's is exactly quadratic). So a component's share of the
    predicted decrease is at most
        sum_rows (penalty max(0, v) - y v) + 1/2 sum_agents r'P^-1 r,
    and the whole predicted decrease at most the sum of those plus (f - model at X),
    zero up to rounding (the rows are exact at their linearization point). viol: the
    rows' violations v (:func:`row_violations`); grad [N, 4F]:
    :func:`_smoothing_gradient` at X; y_pair [P], y_road [R]: any multipliers in [0,
    penalty] (the bound is tightest at the QP's own, and the last QP's are close to them
    after a small step); f: the merit at X; excluded: the road violation left out of the
    rows (:func:`_rows`)."""
    pi, pj, pt, paxis, _ = pairs
    ri, rt, rn, _, _ = road
    vp, vr = viol
    at_x = _smooth_energy(X, scene, weights) + s.penalty * (
        np.maximum(vp, 0.0).sum() + np.maximum(vr, 0.0).sum() + excluded)
    sp_, sr = pl >= 0, rl >= 0
    yp, yr = np.where(sp_, y_pair, 0.0), np.where(sr, y_road, 0.0)
    per = np.zeros(ncomp)
    np.add.at(per, pl[sp_], (s.penalty * np.maximum(vp, 0.0) - yp * vp)[sp_])
    np.add.at(per, rl[sr], (s.penalty * np.maximum(vr, 0.0) - yr * vr)[sr])
    N, F = X.shape[:2]
    comp = np.full(N, -1)  # each agent's component (a component's rows cover its agents)
    comp[pi[sp_]], comp[pj[sp_]], comp[ri[sr]] = pl[sp_], pl[sp_], rl[sr]
    r = grad.reshape(N, F, 4).copy()
    np.add.at(r, (pi, pt, slice(0, 2)), -yp[:, None] * paxis)
    np.add.at(r, (pj, pt, slice(0, 2)), yp[:, None] * paxis)
    np.add.at(r, (ri, rt, slice(0, 2)), -yr[:, None] * rn)
    involved = comp >= 0
    r = r[involved].reshape(-1, 4 * F)
    np.add.at(per, comp[involved],
              0.5 * np.einsum("ai,ai->a", _smoothing_solve(r, F, weights), r))
    return float(f - at_x) + float(per.sum()), per


def predicted_decrease(f: float, new, slack_sum: float, excluded: float,
                       scene: CandidateScene, weights: SmoothingWeights,
                       s: SCPSettings) -> float:
    """f minus the convex model's value at the QPs' answer ``new`` [N, F, 4]: its
    smoothing energy plus the penalty on the linearized violations there (``slack_sum``,
    recomputed from the states) and on the road violation left out of the rows."""
    return f - (_smooth_energy(new, scene, weights) + s.penalty * (slack_sum + excluded))


def _kept(comps: list, pl: np.ndarray, rl: np.ndarray, keep: np.ndarray):
    """(the kept components, their pair and road row labels renumbered 0.., -1 for the
    rows of the others)."""
    ids = np.flatnonzero(keep)
    remap = np.full(len(keep) + 1, -1)  # remap[-1] = -1: rows of no component stay so
    remap[ids] = np.arange(len(ids))
    return [comps[c] for c in ids], remap[pl], remap[rl]


def _solve_all(solvers: list, qps, threads: int):
    """solvers[c](qps[c]) for every component (a thread pool of ``threads`` when > 1;
    each solver serves one component, so none is shared between threads)."""
    from mps_opt.formulations._joint import thread_map

    return thread_map(lambda fq: fq[0](fq[1]), list(zip(solvers, qps)), threads, "scp-qp")


def _rounds(X, scene, weights, s: SCPSettings, solvers: _Solvers, max_iterations: int,
            time_limit: float, start: tuple | None = None):
    """Trust-region SCP iterations with the scene's headings held. Returns (X, status,
    iterations, accepted steps, merit, violation, QPs solved by an updated solver,
    iterations stopped by :func:`decrease_bound`, components left out by ``skip_bound``);
    X is the object given when no step was accepted. time_limit: CPU seconds on
    ``limit_clock``; start: ``merit(X, scene, weights, s)`` where the caller has it."""
    clock = limit_clock(s.qp_threads)
    c_start = clock()
    F = X.shape[1]
    q_smooth = smoothing_linear_terms(scene, weights)
    f, v = merit(X, scene, weights, s) if start is None else start
    radius = s.trust_radius
    iters = accepted = failures = reused = certified = skipped = 0
    status = SolveStatus.OPTIMAL
    while True:
        if iters >= max_iterations:
            status = SolveStatus.MAX_ITERATIONS
            break
        if clock() - c_start > time_limit:
            status = SolveStatus.TIME_LIMIT
            break
        pairs, road, excluded = _rows(X, scene, s, radius)
        comps, label = _components(X.shape[0], pairs, road)
        if not comps:
            break  # nothing can be violated within reach: the smoothing optimum stands
        new = X.copy()
        slack_sum = 0.0
        failed = None
        pl, rl = label[pairs[0]], label[road[0]]
        bounds = s.stop_bound or s.skip_bound > 0
        if s.settled_gradient > 0 or bounds:  # what the settled test and the bound share
            viol = row_violations(X, scene, pairs, road)
            grad = _smoothing_gradient(X, scene, q_smooth, weights)
        if s.settled_gradient > 0:
            keep = ~_settled(viol, pairs, road, pl, rl, len(comps), grad, s.settled_gradient)
            comps, pl, rl = _kept(comps, pl, rl, keep)
            if not comps:
                status = SolveStatus.OPTIMAL
                break
        if bounds:
            kp, kr = _constraint_keys(len(X), F, pairs, road)
            y = solvers.initial_dual(np.concatenate([kp, kr]))
            y = np.zeros(len(kp) + len(kr)) if y is None else np.clip(-y, 0.0, s.penalty)
            total, per = decrease_bound(X, scene, pairs, road, viol, pl, rl, len(comps),
                                        grad, y[:len(kp)], y[len(kp):], f, excluded,
                                        weights, s)
            stop = s.tolerance * (1.0 + abs(f))
            # the QPs' predicted decrease cannot reach the stopping tolerance: stop as
            # they would (a round's last QPs only confirmed the stop; their answers were
            # not used), without solving them
            certify = s.stop_bound and total <= stop
            if not certify and s.skip_bound > 0:
                # components whose QPs can lower the model by little keep their states,
                # smallest bound first, while the bounds sum to skip_bound * the stop
                order = np.argsort(per, kind="stable")
                keep = np.ones(len(comps), bool)
                keep[order[np.cumsum(per[order]) <= s.skip_bound * stop]] = False
                skipped += int((~keep).sum())
                comps, pl, rl = _kept(comps, pl, rl, keep)
                certify = not comps  # every component left out: nothing to solve
            if certify:
                iters += 1
                certified += 1
                status = SolveStatus.OPTIMAL
                break
        rows_of = [(pl == c, rl == c) for c in range(len(comps))]  # each one's pair, road rows
        keys = [_row_keys(len(X), F, agents, pairs, road, pm, rm)
                for agents, (pm, rm) in zip(comps, rows_of)]
        qps = [_component_qp(X, scene, weights, s, radius, agents, pm, rm, pairs, road,
                             s.slack_quadratic, q_smooth, solvers.initial_dual(k))
               for agents, (pm, rm), k in zip(comps, rows_of, keys)]
        # the components are independent QPs: solved concurrently (the backends release
        # the GIL), read in order with the same stop-at-the-first-failure rule
        results = _solve_all(solvers.round(comps), qps, s.qp_threads)
        reused += sum(bool(r.extras.get("reused")) for r in results)
        for k, res in zip(keys, results):
            if res.status.ok:
                solvers.remember(k, res.extras.get("dual"))
        for agents, qp, res in zip(comps, qps, results):
            x = np.asarray(res.solution).reshape(-1)
            if not res.status.ok or not np.isfinite(x).all():
                failed = res.status if not res.status.ok else SolveStatus.NUMERICAL_ERROR
                break
            na = len(agents)
            loc = x[: na * 4 * F].reshape(na, F, 4).copy()
            loc[..., :2] += scene.current[agents, None, :2]
            new[agents] = loc
            # the exact L1 model at the (approximate) QP solution: linearized violations
            # recomputed from the states, not the solver's slacks
            ns = qp.num_variables - na * 4 * F
            xs = x.copy()
            xs[na * 4 * F:] = 0.0
            lhs = (qp.A @ xs)[:ns]  # the same sums as qp.A[:ns] @ xs, no row slicing
            slack_sum += float(np.maximum(qp.l[:ns] - lhs, 0.0).sum())
        iters += 1
        if failed is not None:
            failures += 1
            status = failed
            radius *= 0.5
            if failures >= 3 or radius < s.trust_min:
                break
            continue
        failures = 0
        active = np.concatenate(comps)
        predicted = predicted_decrease(f, new, slack_sum, excluded, scene, weights, s)
        if predicted <= s.tolerance * (1.0 + abs(f)):
            status = SolveStatus.OPTIMAL
            break
        f_new, v_new = merit(new, scene, weights, s)
        rho = (f - f_new) / predicted
        if rho >= s.accept_ratio:
            step = np.abs(new[active, :, :2] - X[active, :, :2]).max()
            X, f, v = new, f_new, v_new
            accepted += 1
            if rho > 0.75 and step > 0.9 * radius:
                radius = min(2.0 * radius, s.trust_max)
            elif rho < 0.25:
                radius *= 0.5
        else:
            radius *= 0.5
        if radius < s.trust_min:
            status = SolveStatus.OPTIMAL_INACCURATE
            break
    return X, status, iters, accepted, f, v, reused, certified, skipped
