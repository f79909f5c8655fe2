"""``constrained_qp``: the two_step smoothing as a sparse QP with hard limits the paper
cannot express, then the same scoring (f_O, f_C) and softmin selection as two_step.

Limits (see :mod:`mps_opt.formulations._constrained` for the exact rows): speed and
acceleration bounds per agent type (inscribed-polygon linearization of |v| <= v_max,
|dv/dt| <= a_max), and keep-off-road-edge half-planes linearized at the anchors (nearest
road-edge segment to each anchor, half-plane on the road side, box half width plus a
margin).

The QP of a trajectory whose unconstrained optimum (the closed form) already satisfies
every row *is* solved by that optimum (convex problem, no active constraint), so only the
trajectories that violate a row go to the QP backend (``screen: false`` sends every one,
for agreement tests). With ``screen_families`` (default) a trajectory's QP first gets only
the row families (speed / acceleration / road edge) that its unconstrained optimum
violates (mostly acceleration only: 640 of 1360 rows); where a dropped family binds at
that optimum the QP is solved again with that family added (exact, see
``_solve_screened``), starting from the relaxation's row multipliers (``warm_duals``:
the active set then starts at the relaxation's active set). A failed
QP keeps the unconstrained optimum (the two_step answer for that trajectory) and counts as
a fallback; its status is reported.

A trajectory's QP depends only on its agent, current state, anchors and goal, and joint
candidates repeat an agent's future often (the bundled scene: about a third of the
trajectories of a rollout are distinct), so each distinct QP is smoothed, screened and
solved once.
The default backend, ``active_set`` (a compiled dual active set, every answer verified
on the KKT conditions), pays only for the rows that bind; ``batched_ipm`` (a compiled
interior point), ``piqp`` and ``clarabel`` give the same optima.
"""

from __future__ import annotations

import dataclasses
import time
from collections import Counter

import numba
import numpy as np
from pydantic import Field

from mps_opt.data.types import ObjectType
from mps_opt.factors.graph import CandidateBatch, prepare
from mps_opt.formulations._constrained import (FAMILIES, constrained_smoothing_qp, family_rows,
                                               violations)
from mps_opt.map.road_edges import road_edge_grid
from mps_opt.formulations.base import FormulationConfig, Refinement, SolverSlot, _Strict
from mps_opt.formulations.selection import softmin_draw
from mps_opt.formulations.two_step import (empty_refinement, scorer_from, selected_world,
                                           unusable_candidates)
from mps_opt.problems import ProblemClass, SmoothingProblem, SolveStatus
from mps_opt.proposals.base import ProposalSet
from mps_opt.scene import STEP_SECONDS, SceneHistory


class TypeLimits(_Strict):
    """A limit per agent type; null = no limit for that type."""

    vehicle: float | None = None
    pedestrian: float | None = None
    cyclist: float | None = None
    other: float | None = None

    def per_agent(self, agent_type: np.ndarray) -> np.ndarray:
        """[N] limits (inf where none) for ObjectType values [N] (UNSET as other)."""
        table = {ObjectType.VEHICLE: self.vehicle, ObjectType.PEDESTRIAN: self.pedestrian,
                 ObjectType.CYCLIST: self.cyclist}
        out = np.full(len(agent_type), np.inf if self.other is None else self.other)
        for t, v in table.items():
            out[np.asarray(agent_type) == int(t)] = np.inf if v is None else v
        return out


class LimitsConfig(_Strict):
    """Speed (m/s) and acceleration (m/s^2) bounds per agent type."""

    enabled: bool = True
    speed: TypeLimits = TypeLimits(vehicle=35.0, pedestrian=5.0, cyclist=15.0)
    acceleration: TypeLimits = TypeLimits(vehicle=6.0, pedestrian=3.0, cyclist=4.0)
    polygon_sides: int = Field(8, ge=4)


class RoadEdgeConstraintConfig(_Strict):
    """Keep-off-road-edge half-planes at the anchors.

    margin: clearance (m) beyond the box half width. radius: only edges within this
    distance (m) of an anchor constrain it. agent_types: which types are kept on the road.
    grid_cell: cell (m) of the nearest-segment grid.
    """

    enabled: bool = True
    margin: float = Field(0.2, ge=0)
    radius: float = Field(5.0, gt=0)
    agent_types: list[str] = ["vehicle"]
    grid_cell: float = Field(1.0, gt=0)


class ConstrainedQPConfig(FormulationConfig):
    name: str = "constrained_qp"
    solver: str = "active_set"
    smoother: str = "closed_form"  # the unconstrained optimum (run in float64)
    limits: LimitsConfig = LimitsConfig()
    road_edge: RoadEdgeConstraintConfig = RoadEdgeConstraintConfig()
    screen: bool = True  # only trajectories whose unconstrained optimum violates a row
    # and (with screen) first only the row families it violates, re-solved with a dropped
    # family added where it binds (exact; see _solve_screened)
    screen_families: bool = True
    # a re-solve with an added family starts from the relaxation's row multipliers
    # (backends that report them and take a dual warm start; the same optima to the
    # backend's tolerance, see _solve_chunks)
    warm_duals: bool = True
    tolerance: float = Field(1e-6, ge=0)  # violation (m, m/s) counted as a violation


QP_CHUNK = 1024  # trajectories per backend call (see _solve_chunks)

_TYPE_NAMES = {"vehicle": ObjectType.VEHICLE, "pedestrian": ObjectType.PEDESTRIAN,
               "cyclist": ObjectType.CYCLIST, "other": ObjectType.OTHER}


def trajectory_limits(cfg: ConstrainedQPConfig, batch: CandidateBatch, history: SceneHistory,
                      scenario, rows: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """Constraint data of every candidate trajectory [K, J, N, ...] (frame coordinates),
    or with ``rows`` (indices into the flat [K * J * N] trajectories) of those only,
    [len(rows), ...].

    speed_max, accel_max [K, J, N]; road_normal, road_point [K, J, N, F, 2];
    road_on [K, J, N, F]; road_clearance [K, J, N].
    """
    K, J, N, F = batch.shape
    shape = (K, J, N) if rows is None else (len(rows),)
    rows = np.arange(K * J * N) if rows is None else np.asarray(rows)
    k, j, n = np.unravel_index(rows, (K, J, N))
    types = np.asarray(history.agent_type)
    if cfg.limits.enabled:
        vmax = cfg.limits.speed.per_agent(types)
        amax = cfg.limits.acceleration.per_agent(types)
    else:
        vmax = amax = np.full(N, np.inf)
    U = len(rows)
    out = {"speed_max": vmax[n], "accel_max": amax[n]}
    normal = np.zeros((U, F, 2))
    point = np.zeros((U, F, 2))
    on = np.zeros((U, F), bool)
    clearance = np.zeros(U)
    rc = cfg.road_edge
    kept = np.isin(types, [int(_TYPE_NAMES[t]) for t in rc.agent_types if t in _TYPE_NAMES])
    sel = np.flatnonzero(kept[n])
    if rc.enabled and len(sel) and len(scenario.road_map.road_edges):
        grid = road_edge_grid(scenario.road_map, rc.grid_cell, rc.radius)
        ks, ns = k[sel], n[sel]
        a = batch.anchors[ks, j[sel], ns].astype(np.float64) + batch.origin  # [S, F, 2]
        nrm, cp, _, found = grid.half_planes(a)
        # on the road now by the nearest edge at any distance (the grid only looks within
        # the radius; an agent off the road now is never pulled onto it), per (k, n)
        _, first, back = np.unique(ks * N + ns, return_index=True, return_inverse=True)
        p0 = batch.current[ks[first], ns[first], :2] + batch.origin  # [P, 2]
        _, _, clear0, _ = grid.exact_half_planes(p0)
        on_road_now = clear0 >= 0
        found0 = np.abs(clear0) <= rc.radius
        half = rc.margin + 0.5 * batch.width[ns[first]]
        want = np.where(found0, np.minimum(half, np.maximum(clear0, 0.0)), half)[back]
        ok = (on_road_now & batch.present[ks[first], ns[first]])[back][:, None]
        # a half-plane that excludes the agent's current position (the anchor's nearest
        # edge is another one than the agent's) would force a jump: left out
        pb = p0[back]  # (n . (p0 - c) per component: the same sum as over the last axis)
        start_ok = ((pb[:, None, 0] - cp[..., 0]) * nrm[..., 0]
                    + (pb[:, None, 1] - cp[..., 1]) * nrm[..., 1]) >= want[:, None]
        normal[sel] = nrm
        point[sel] = cp - batch.origin
        on[sel] = found & ok & start_ok
        clearance[sel] = want
    out.update(road_normal=normal, road_point=point, road_on=on, road_clearance=clearance)
    return {key: v.reshape(shape + v.shape[1:]) for key, v in out.items()}


def solve_constrained(cfg: ConstrainedQPConfig, backend, batch: CandidateBatch,
                      history: SceneHistory, smoothed):
    """(states [K, J, N, F, 4] frame, status Counter, fallbacks, iterations, qp count).

    ``smoothed``: the unconstrained optima, [K, J, N, F, 4], or a function of flat
    trajectory indices rows [U] (into [K * J * N]) returning theirs [U, F, 4]; it is then
    called for the distinct QPs only (see below).

    Status counts, fallbacks (trajectories left at the unconstrained optimum because their
    QP failed) and the qp count are per trajectory, except the backends' re-solves
    (``"<status>-><fallback>"`` counts: QPs a backend handed to its own fallback), which
    are per distinct QP. A trajectory's QP is a function of its agent, current state,
    anchors and goal only, and candidates repeat an agent's future often (one rollout of
    the bundled scene: about 1,000 distinct (agent, anchors) of 3,000; at the first
    replan the rollouts share their current state too), so each distinct one is
    screened and solved once and its answer shared."""
    K, J, N, F = batch.shape
    cur = np.broadcast_to(batch.current[:, None], (K, J, N, 4))
    flat = lambda a, tail: np.ascontiguousarray(np.broadcast_to(a, (K, J, N) + tail)  # noqa: E731
                                                ).reshape((-1,) + tail)
    anchors = np.asarray(batch.anchors, np.float64).reshape(-1, F, 2)
    goals = np.asarray(batch.goals, np.float64).reshape(-1, 2)
    c = flat(cur, (4,)).astype(np.float64)
    present = flat(np.broadcast_to(batch.present[:, None], (K, J, N)), ())
    agent = flat(np.arange(N, dtype=np.float64), ())
    rep, inverse = distinct_rows(agent[:, None], c, anchors.reshape(-1, 2 * F), goals)
    mult = np.bincount(inverse, minlength=len(rep))  # trajectories per distinct QP
    args = trajectory_limits(cfg, batch, history, history.scenario, rows=rep)
    if callable(smoothed):
        X0 = np.asarray(smoothed(rep), np.float64).reshape(len(rep), F, 4)
    else:
        X0 = np.asarray(smoothed).reshape(-1, F, 4)[rep].astype(np.float64)  # the distinct only
    c, present = c[rep], present[rep]
    v = None
    if cfg.screen:
        v = violations(X0, c, dt=batch.dt, sides=cfg.limits.polygon_sides, **args)
        need = present & ((v["speed"] > cfg.tolerance) | (v["acceleration"] > cfg.tolerance)
                          | (v["road_edge"] > cfg.tolerance))
    else:
        need = present.copy()
    counts = Counter({SolveStatus.OPTIMAL.value: int(mult[present & ~need].sum())})
    states = X0.copy()
    idx = np.flatnonzero(need)
    fallbacks = iterations = 0
    if len(idx):
        sub = {k: v[idx] for k, v in args.items()}

        def build(items, families=FAMILIES):
            """The QP of the trajectories idx[items] with the rows of ``families``."""
            return constrained_smoothing_qp(
                anchors[rep[idx[items]]], goals[rep[idx[items]]], c[idx[items]],
                batch_weights(cfg), sides=cfg.limits.polygon_sides, initial=X0[idx[items]],
                families=families, **{k: a[items] for k, a in sub.items()})

        sol, st, iterations, resolved = _solve_screened(cfg, backend, build, v, idx, c[idx],
                                                        sub, batch.dt, F)
        codes, kinds = _status_codes(st)
        good = np.array([k.ok for k in kinds], bool)[codes]
        good &= np.isfinite(sol).all((-1, -2))
        states[idx[good]] = sol[good]
        w = mult[idx]
        # a fallback is a trajectory left without its QP's answer; the solves a backend
        # handed to its own fallback (and that one finished) are statuses, not fallbacks
        fallbacks = int(w[~good].sum())
        per_kind = np.bincount(codes, weights=w, minlength=len(kinds))
        for kind, count in zip(kinds, per_kind):
            counts[kind.value] += int(count)
        counts.update(resolved)  # solves the backend handed to its own fallback
    return (expand_rows(states, inverse).reshape(K, J, N, F, 4), counts, fallbacks,
            iterations, int(mult[idx].sum()))


def expand_rows(rows: np.ndarray, inverse: np.ndarray) -> np.ndarray:
    """rows[inverse] ([B, ...] from the distinct rows [U, ...]) by a compiled pass on
    every core: the array is large (245 MB at K = 32 on the bundled scene) and mostly
    fresh memory, whose first touch costs more than the copy; split between threads it
    is touched in parallel. The same values as the fancy index."""
    from mps_opt.compiled import launch

    src = np.ascontiguousarray(rows).reshape(len(rows), -1)
    out = np.empty((len(inverse), src.shape[1]), src.dtype)
    if out.size:
        launch(_expand_pass, (src, np.ascontiguousarray(inverse, np.int64), out))
    return out.reshape((len(inverse),) + rows.shape[1:])


@numba.njit(cache=True, parallel=True)
def _expand_pass(src, inverse, out):
    R = src.shape[1]
    for b in numba.prange(len(inverse)):
        s = inverse[b]
        for r in range(R):
            out[b, r] = src[s, r]


def distinct_rows(*blocks: np.ndarray):
    """(rep [U] index of the first row of each distinct row of the keys, inverse [B] the
    distinct row of each row): the keys are the rows of the column blocks [B, D_i] side
    by side (as if joined; without the copy, 130 MB per call at K = 32 on the bundled
    scene); rows are equal when their bytes are.

    Rows are grouped by a 64-bit hash of their bytes; every row is then compared with
    its group's first row, and on a collision (never seen, but possible) the rows are
    sorted by their bytes instead."""
    blocks = [np.ascontiguousarray(b).reshape(len(b), -1) for b in blocks]
    B = len(blocks[0])
    if B and all(b.dtype.itemsize == 8 for b in blocks):
        words = [b.view(np.uint64) for b in blocks]
        h = _row_hash(words)
        _, rep, inverse = np.unique(h, return_index=True, return_inverse=True)
        inverse = inverse.reshape(-1)
        other = rep[inverse]
        if all(_rows_equal(w, other) for w in words):
            return rep, inverse
    keys = np.ascontiguousarray(np.concatenate(blocks, 1) if len(blocks) > 1 else blocks[0])
    view = keys.view(np.dtype((np.void, keys.dtype.itemsize * keys.shape[1]))).ravel()
    _, rep, inverse = np.unique(view, return_index=True, return_inverse=True)
    return rep, inverse.reshape(-1)


def _row_hash(words: list[np.ndarray]) -> np.ndarray:
    """[B] uint64 hash of each row of the blocks words [B, D_i] side by side (a
    multiply-xorshift mix per word, the blocks in order: the hash of the joined rows)."""
    out = np.full(len(words[0]), 0x9E3779B97F4A7C15, np.uint64)
    for w in words:
        _hash_pass(np.ascontiguousarray(w), out)
    return out


@numba.njit(cache=True, parallel=True)
def _hash_pass(words, out):
    """out [B] (the hash state of each row) mixed with the words [B, D] of its row."""
    B, D = words.shape
    for b in numba.prange(B):
        h = out[b]
        for d in range(D):
            h ^= words[b, d]
            h *= np.uint64(0xBF58476D1CE4E5B9)
            h ^= h >> np.uint64(31)
        out[b] = h


@numba.njit(cache=True)
def _rows_equal(words, other) -> bool:
    """Whether every row b of words [B, D] equals row other[b]."""
    B, D = words.shape
    for b in range(B):
        o = other[b]
        if o != b:
            for d in range(D):
                if words[b, d] != words[o, d]:
                    return False
    return True


def _solve_screened(cfg: ConstrainedQPConfig, backend, build, v, idx, current, sub, dt, F):
    """Solve the QPs of the trajectories ``idx`` -> (solution [B, F, 4], statuses [B],
    iterations, re-solves: the counts of the backends' ``extras["resolved"]``).
    ``build(items, families)``: the QP of the items (indices into idx) with the rows of
    those families.

    With ``screen_families`` each trajectory is first solved with only the row families
    (speed, acceleration, road edge) that its unconstrained optimum violates, one backend
    call per family set; a trajectory whose optimum then violates a dropped family (>
    tolerance) is solved again with that family added, and one whose relaxed QP failed
    (other than proven infeasible, which holds with more rows too) with every row, until
    none does (at most one round per family: each re-solve adds one). Exact: a
    relaxation's optimum that satisfies every row is the optimum (convex QP). On the
    bundled scene no optimum had a speed row (640 of 1360) active once the acceleration
    rows held, so the trajectories that need the road-edge rows are solved with 720 rows
    instead of 1360."""
    S = cfg.limits.polygon_sides
    B = len(idx)
    everything = np.arange(B)
    sol = np.zeros((B, F, 4))
    st = np.empty(B, dtype=object)
    resolved: Counter = Counter()
    if not (cfg.screen and cfg.screen_families) or v is None:
        iterations, _ = _solve_chunks(backend, build, everything, FAMILIES, sol, st, resolved)
        return sol, st, iterations, resolved
    bits = 1 << np.arange(len(FAMILIES))
    full = int(bits.sum())
    need = np.stack([v[f][idx] > cfg.tolerance for f in FAMILIES], 1)  # [B, 3]
    need[~need.any(1)] = True  # (never: idx holds the violating trajectories only)
    iterations = 0
    todo = everything
    # the multipliers of the items of todo in their last relaxation, warm [len(todo),
    # every row] (None: none yet), item b's in row where[b]. Every item of todo was solved
    # in the pass before, so they are that pass's answers, gathered for these items only.
    where = warm = None
    for _ in range(len(FAMILIES)):
        codes = need[todo] @ bits
        solved = []  # (items, their rows in the full pattern, multipliers or None)
        for code in np.unique(codes):  # one backend call per family set
            items = todo[codes == code]
            fams = [f for i, f in enumerate(FAMILIES) if code >> i & 1]
            rows = family_rows(F, S, fams)
            y0 = None if warm is None else warm[where[items][:, None], rows]
            its, d = _solve_chunks(backend, build, items, fams, sol, st, resolved, y0,
                                   want_duals=cfg.warm_duals and code != full)
            iterations = max(iterations, its)
            solved.append((items, rows, d))
        todo = todo[codes != full]  # solved with every row: done
        if not len(todo):
            break
        vv = violations(sol[todo], current[todo], dt=dt, sides=S,
                        **{k: a[todo] for k, a in sub.items()})
        add = np.stack([vv[f] > cfg.tolerance for f in FAMILIES], 1) & ~need[todo]
        # a relaxation that failed: every row; one proven infeasible needs no more (with
        # more rows the QP stays infeasible)
        codes, kinds = _status_codes(st[todo])
        failed = np.array([not k.ok and k != SolveStatus.INFEASIBLE for k in kinds], bool)[codes]
        add[failed] = True
        redo = add.any(1)
        need[todo[redo]] |= add[redo]
        todo = todo[redo]
        if cfg.warm_duals and len(todo):
            # a re-solve starts from its relaxation's multipliers: a dual active set then
            # begins at the relaxation's active set instead of finding it row by row
            # (in a captured batch of the bundled scene's 720-row QPs, 78 of the ~80 rows
            # active at the optimum were acceleration rows)
            where = np.full(B, -1, np.int64)
            where[todo] = np.arange(len(todo))
            warm = np.zeros((len(todo), len(family_rows(F, S, FAMILIES))))
            for items, rows, d in solved:
                at = where[items]
                sel = at >= 0
                if d is not None and sel.any():
                    warm[at[sel][:, None], rows] = d.rows(sel)
    return sol, st, iterations, resolved


def batch_weights(cfg: FormulationConfig):
    return cfg.weights.smoothing(STEP_SECONDS)


class ConstrainedQP:
    """Smoothing QP with limits (QP backend) -> score -> softmin."""

    Config = ConstrainedQPConfig
    name = "constrained_qp"
    problem_class = ProblemClass.QP
    # the smoother in float64: its optimum is the exact answer of every QP it screens out
    solvers = {"backend": SolverSlot("solver", ProblemClass.QP),
               "smoother": SolverSlot("smoother", ProblemClass.LEAST_SQUARES,
                                      {"dtype": "float64"})}

    def __init__(self, config: ConstrainedQPConfig, backend, smoother):
        """``backend``: a QP backend; ``smoother``: a least-squares backend (the
        unconstrained optimum that screens the QPs)."""
        self.config = config
        self.backend = backend
        self.smoother = smoother
        self.scorer = scorer_from(self.config)

    def refine(self, history: SceneHistory, proposals: ProposalSet,
               rng: np.random.Generator) -> Refinement:
        t0 = time.perf_counter()
        K, J, N, F = proposals.anchors.shape[:4]
        if N == 0 or J == 0:
            rng.random(K)
            return empty_refinement(K, J, N, F, SolveStatus.SKIPPED)
        batch = prepare(history, proposals, STEP_SECONDS)
        t1 = time.perf_counter()
        smoothing = [0.0]

        def smooth(rows):
            """The unconstrained optima of the flat trajectories rows (the distinct QPs
            only: a third of the trajectories on the bundled scene)."""
            t = time.perf_counter()
            k, _, n = np.unravel_index(rows, (K, J, N))
            res = self.smoother.solve(SmoothingProblem(
                anchors=np.asarray(batch.anchors).reshape(-1, F, 2)[rows],
                goals=np.asarray(batch.goals).reshape(-1, 2)[rows], current=batch.current[k, n],
                weights=batch_weights(self.config)))
            smoothing[0] += time.perf_counter() - t
            return res.solution

        t2 = time.perf_counter()
        states, counts, fallbacks, iters, nqp = solve_constrained(
            self.config, self.backend, batch, history, smooth)
        t3 = time.perf_counter()
        t2 += smoothing[0]  # the stage times: smoothing apart from the QPs
        totals, _ = self.scorer.energies(states, batch, history.scenario)
        E = sum(totals.values())
        E = np.where(unusable_candidates(batch) | ~np.isfinite(E), np.inf, E)
        t4 = time.perf_counter()
        chosen, _ = softmin_draw(E, self.config.temperature, rng)
        traj = selected_world(states, chosen, batch)
        t5 = time.perf_counter()
        return Refinement(traj, chosen, E, totals, dict(counts), batch.fallbacks + fallbacks,
                          {"prepare": t1 - t0, "smooth": t2 - t1, "qp": t3 - t2,
                           "score": t4 - t3, "select": t5 - t4},
                          iters, {"qp_trajectories": int(nqp)})


def _status_codes(statuses) -> tuple[np.ndarray, list[SolveStatus]]:
    """(codes [B] int64, kinds): statuses [B] (SolveStatus or their values) as indices
    into the distinct kinds, in order of first appearance (one enum lookup per kind,
    not per trajectory)."""
    index = {s: i for i, s in enumerate(dict.fromkeys(statuses))}
    codes = np.fromiter(map(index.__getitem__, statuses), np.int64, len(statuses))
    return codes, [SolveStatus(s) for s in index]


def _solve_chunks(backend, build, items, families, sol, st, resolved, initial_dual=None,
                  want_duals: bool = False) -> tuple[int, np.ndarray | None]:
    """Solve the QPs of ``items`` with the rows of ``families`` into sol [B, F, 4] and
    st [B] (in place; the backends' re-solves added to ``resolved``), QP_CHUNK
    trajectories per backend call; returns (the largest iteration count, the row
    multipliers [len(items), m] of the answers in OSQP's sign as a :class:`_ChunkRows` if
    ``want_duals`` and the backend reports them (its ``extras["dual"]``), else None).
    ``initial_dual`` [len(items), m]: the QPs' dual warm start (0: none). Chunks keep the
    batch's arrays (A's per-item values: ~32 KB per trajectory with the road-edge rows)
    small enough to be reused by the allocator instead of being mapped afresh per call:
    on the bundled scene at K = 32, peak memory 2.17 -> 1.70 GB. The optima do not
    depend on the chunks; the last bits can (1e-12 m on a real scene with chunks of 7),
    as a backend may treat the A entries equal in every item of its batch as constants."""
    iterations = 0
    duals = []
    for start in range(0, len(items), QP_CHUNK):
        part = items[start:start + QP_CHUNK]
        qp = build(part, families)
        if initial_dual is not None:
            y0 = initial_dual[start:start + QP_CHUNK]
            if y0.any():
                qp = dataclasses.replace(qp, initial_dual=y0)
        res = backend.solve(qp)
        resolved.update(res.extras.get("resolved", {}))
        sol[part] = np.asarray(res.solution)
        st[part] = list(np.asarray(res.statuses).reshape(-1))
        iterations = max(iterations, res.iterations)
        if want_duals:
            d = res.extras.get("dual")
            duals.append(None if d is None else np.asarray(d).reshape(len(part), -1))
    if not want_duals or not duals or any(d is None for d in duals):
        return iterations, None
    return iterations, _ChunkRows(duals)


class _ChunkRows:
    """The rows of consecutive chunks [n_c, m] as one [sum n_c, m] array, of which only
    a few rows are ever read (the multipliers of the items that are solved again): a
    selection gathers those from each chunk instead of joining every chunk first (at
    K = 32 on the bundled scene ~70 MB per call, for a few hundred rows)."""

    def __init__(self, chunks: list[np.ndarray]):
        self.chunks = chunks

    def rows(self, sel: np.ndarray) -> np.ndarray:
        """[sel.sum(), m] the rows where the boolean sel [sum n_c] is set."""
        out, start = [], 0
        for c in self.chunks:
            out.append(c[sel[start:start + len(c)]])
            start += len(c)
        return out[0] if len(out) == 1 else np.concatenate(out)
