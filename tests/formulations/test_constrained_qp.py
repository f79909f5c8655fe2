"""constrained_qp: every QP/NLP backend gives the same constrained optimum, the limits
hold, and the formulation keeps a car on the road where two_step lets it cross."""

from __future__ import annotations

import numpy as np
import pytest

from mps_opt.factors.graph import prepare
from mps_opt.formulations._constrained import constrained_smoothing_qp, violations
from mps_opt.formulations.constrained_qp import (ConstrainedQPConfig,
                                                 trajectory_limits)
from mps_opt.formulations.two_step import TwoStepConfig
from mps_opt.lowering import smoothing_energy, smoothing_solution_dense
from mps_opt.problems import ProblemClass
from mps_opt.solvers import registry
from mps_opt.build import build_formulation

from solvers.common import (backend_params, make_backend, random_smoothing, real_smoothing,
                       relative_deviation)
from .scenes import line, make_scene, proposals_from

TOL = 1e-4
VIOLATION = 1e-5
# per-backend (relative deviation, largest violation): SCS (first-order, conic) reports
# "optimal_inaccurate" here at its default iteration cap and misses by centimetres
LOOSE = {"scs": (5e-2, 0.1)}


def _limits_problem(seed=3, B=6, F=25):
    pr = random_smoothing(B, F, seed=seed)
    vmax = np.array([5.0, np.inf, 4.0, 8.0, 3.0, 6.0])[:B]
    amax = np.array([3.0, 4.0, np.inf, 4.0, 3.0, 5.0])[:B]
    normal = np.zeros((B, F, 2)); normal[..., 1] = 1.0
    # a line 15 m below the start: room to stop at these limits, so the QP is feasible
    point = np.zeros((B, F, 2)); point[..., 1] = pr.current[:, None, 1] - 15.0
    on = np.zeros((B, F), bool); on[2:5, 8:] = True
    clear = np.full(B, 0.2)
    lim = dict(speed_max=vmax, accel_max=amax, road_normal=normal, road_point=point,
               road_on=on, road_clearance=clear)
    return pr, lim


def _reference(pr, lim):
    qp = constrained_smoothing_qp(pr.anchors, pr.goals, pr.current, pr.weights, **lim)
    return registry.get_backend("clarabel").solve(qp).solution


@pytest.mark.parametrize("name,opts", backend_params(ProblemClass.QP))
def test_backends_agree_and_limits_hold(name, opts):
    pr, lim = _limits_problem()
    unconstrained = smoothing_solution_dense(pr)
    v0 = violations(unconstrained, pr.current, dt=0.1, **lim)
    assert max(v.max() for v in v0.values()) > 0.5  # the limits do bind
    qp = constrained_smoothing_qp(pr.anchors, pr.goals, pr.current, pr.weights, **lim)
    res = make_backend(name, opts).solve(qp)
    assert res.status.ok
    tol, viol = LOOSE.get(str(opts.get("solver", "")).lower(), (TOL, VIOLATION))
    v = violations(res.solution, pr.current, dt=0.1, **lim)
    assert max(x.max() for x in v.values()) < viol
    assert relative_deviation(res.solution, _reference(pr, lim), pr.current) < tol
    # the constrained energy is at least the unconstrained one (it is a restriction)
    e = smoothing_energy(res.solution, pr.anchors, pr.goals, pr.current, pr.weights)
    e0 = smoothing_energy(unconstrained, pr.anchors, pr.goals, pr.current, pr.weights)
    assert (e >= e0 - 1e-6 - (viol if viol > VIOLATION else 0.0) * e0).all()


def test_speed_rows_imply_the_circle_bound():
    pr, lim = _limits_problem()
    res = registry.get_backend("clarabel").solve(
        constrained_smoothing_qp(pr.anchors, pr.goals, pr.current, pr.weights, **lim))
    p = np.concatenate([pr.current[:, None, :2], res.solution[..., :2]], 1)
    fd = np.diff(p, axis=1) / 0.1  # finite-difference velocities
    speed = np.hypot(fd[..., 0], fd[..., 1])
    speed0 = np.hypot(pr.current[:, 2], pr.current[:, 3])
    for b in range(len(speed)):
        if np.isfinite(lim["speed_max"][b]) and speed0[b] <= lim["speed_max"][b]:
            assert speed[b].max() <= lim["speed_max"][b] + 1e-6
        dv = np.diff(np.concatenate([pr.current[b, None, 2:], fd[b]]), axis=0)
        if np.isfinite(lim["accel_max"][b]):
            assert (np.hypot(*dv.T) / 0.1).max() <= lim["accel_max"][b] + 1e-4


def test_unlimited_rows_reproduce_closed_form():
    pr = real_smoothing(F=30)
    B, F = len(pr.current), 30
    inf = np.full(B, np.inf)
    qp = constrained_smoothing_qp(pr.anchors, pr.goals, pr.current, pr.weights, inf, inf,
                                  np.zeros((B, F, 2)), np.zeros((B, F, 2)),
                                  np.zeros((B, F), bool), np.zeros(B))
    res = registry.get_backend("osqp").solve(qp)
    cf = registry.get_backend("closed_form", dtype="float64").solve(pr).solution
    assert relative_deviation(res.solution, cf, pr.current) < TOL


def _road_scene(F=30):
    # road edge along y = -2 (road on its left, y > -2); the car drifts across it
    edge = np.array([[-50.0, -2.0], [150.0, -2.0]])
    sc, hist = make_scene([[0.0, 0.0, 10.0, 0.0]], road_edges=[edge])
    drift = np.stack([line([0, 0], [10.0, -2.0 - 0.5 * j], F) for j in range(3)])[:, None]
    return sc, hist, proposals_from(drift)


def test_formulation_keeps_car_on_road_unlike_two_step():
    sc, hist, props = _road_scene()
    rng = np.random.default_rng(0)
    two = build_formulation(TwoStepConfig()).refine(hist, props, np.random.default_rng(0))
    cq = build_formulation(ConstrainedQPConfig(temperature=0.0)).refine(hist, props, rng)
    # two_step follows the anchors across the edge; constrained_qp keeps the box inside
    assert two.trajectory[0, 0, :, 1].min() < -3.0
    y = cq.trajectory[0, 0, :, 1]
    assert y.min() >= -2.0 + 1.0 + 0.2 - 1e-4  # edge + half width + margin
    assert cq.fallbacks == 0 and cq.status_counts.get("optimal", 0) >= 1
    assert np.isfinite(cq.energies).all()
    # steps whose box (half width 1 m, heading ~ +x) crosses the edge
    assert (two.trajectory[0, 0, :, 1] - 1.0 < -2.0).sum() > 5
    assert (y - 1.0 < -2.0).sum() == 0


def test_formulation_backends_agree_on_road_scene():
    sc, hist, props = _road_scene()
    out = {}
    for name, opts in (("osqp", {}), ("clarabel", {}), ("ipopt", {}), ("cvxpy", {})):
        cfg = ConstrainedQPConfig(temperature=0.0, solver=name, screen=False)
        scfg = registry.config_class(name)(name=name, **opts)
        out[name] = build_formulation(cfg, scfg).refine(hist, props, np.random.default_rng(0))
    ref = out["clarabel"].trajectory
    cur = hist.current_state[0]
    for name, r in out.items():
        assert relative_deviation(r.trajectory[0], ref[0], cur) < TOL, name
        np.testing.assert_allclose(r.energies, out["clarabel"].energies, rtol=1e-4)


def test_real_scene_limits_hold():
    from mps_opt.data.agents import sim_agent_indices
    from mps_opt.data.loading import load_scenario
    from mps_opt.proposals.constant_velocity import ConstantVelocityProposal
    from mps_opt.scene import initial_history

    from solvers.common import REAL

    sc = load_scenario(REAL)
    hist = initial_history(sc, sim_agent_indices(sc), 1)
    rng = np.random.default_rng(1)
    props = ConstantVelocityProposal(speed_noise=2.0, heading_noise=0.15).propose(hist, 40, 4, rng)
    cfg = ConstrainedQPConfig(temperature=0.0)
    form = build_formulation(cfg)
    ref = form.refine(hist, props, np.random.default_rng(2))
    assert ref.fallbacks == 0
    assert ref.info["qp_trajectories"] > 0  # some limits bind on the real scene
    # every trajectory of the chosen candidate satisfies its rows
    batch = prepare(hist, props, 0.1)
    lim = trajectory_limits(cfg, batch, hist, sc)
    j = ref.chosen[0]
    world = ref.trajectory[0].copy()
    world[..., :2] -= batch.origin
    v = violations(world, batch.current[0], lim["speed_max"][0, j], lim["accel_max"][0, j],
                   lim["road_normal"][0, j], lim["road_point"][0, j], lim["road_on"][0, j],
                   lim["road_clearance"][0, j], 0.1)
    assert max(x.max() for x in v.values()) < 1e-4


def test_each_distinct_trajectory_qp_is_solved_once():
    # candidate 1 repeats candidate 0 for every agent: its QPs are the same problems, so
    # the backend sees each once and both candidates get the same states; the counts stay
    # per trajectory
    import dataclasses

    from formulations.bench_core_opt import smoothed_scene
    from mps_opt.formulations.constrained_qp import solve_constrained

    hist, _, batch, smooth = smoothed_scene(1, 3, F=40)
    K, J, N, F = batch.shape
    anchors = np.array(batch.anchors)
    goals = np.array(batch.goals)
    anchors[:, 1], goals[:, 1], smooth = anchors[:, 0], goals[:, 0], smooth.copy()
    smooth[:, 1] = smooth[:, 0]
    batch = dataclasses.replace(batch, anchors=anchors, goals=goals)
    inner = registry.get_backend("clarabel")
    seen = []

    class Recorder:
        name, problem_classes = "recorder", inner.problem_classes

        def solve(self, qp, **kw):
            seen.append(qp.batch_shape[0])
            return inner.solve(qp, **kw)

    cfg = ConstrainedQPConfig(screen_families=False)
    states, counts, fallbacks, _, nqp = solve_constrained(cfg, Recorder(), batch, hist, smooth)
    np.testing.assert_array_equal(states[:, 1], states[:, 0])
    assert fallbacks == 0 and sum(counts.values()) == int(batch.present.sum()) * J
    lim = trajectory_limits(cfg, batch, hist, hist.scenario)
    per_candidate, distinct = [], set()
    for j in range(J):
        v = violations(smooth[0, j].astype(np.float64), batch.current[0].astype(np.float64),
                       dt=batch.dt, **{k: a[0, j] for k, a in lim.items()})
        need = (v["speed"] > cfg.tolerance) | (v["acceleration"] > cfg.tolerance) \
            | (v["road_edge"] > cfg.tolerance)
        need &= batch.present[0]
        per_candidate.append(int(need.sum()))
        distinct.update((n, anchors[0, j, n].tobytes(), goals[0, j, n].tobytes())
                        for n in np.flatnonzero(need))
    assert nqp == sum(per_candidate) and per_candidate[0] > 0  # trajectories, duplicates too
    assert sum(seen) == len(distinct) <= nqp - per_candidate[1]  # none solved twice


def test_limits_of_some_rows_equal_those_of_the_whole_batch():
    from formulations.bench_core_opt import smoothed_scene

    hist, _, batch, _ = smoothed_scene(2, 5, F=40)
    cfg = ConstrainedQPConfig()
    full = trajectory_limits(cfg, batch, hist, hist.scenario)
    K, J, N, F = batch.shape
    rows = np.random.default_rng(0).choice(K * J * N, 200, replace=False)
    sub = trajectory_limits(cfg, batch, hist, hist.scenario, rows=rows)
    assert full["road_on"].any()  # road half-planes apply on the real scene
    for key, v in full.items():
        np.testing.assert_array_equal(sub[key], v.reshape((K * J * N,) + v.shape[3:])[rows])


def _violations_numpy(states, current, speed_max, accel_max, road_normal, road_point,
                      road_on, road_clearance, dt, sides=8):
    """The array form of the rows' violations (what the compiled pass replaced)."""
    from mps_opt.formulations._constrained import constraint_pattern

    F = states.shape[1]
    a = constraint_pattern(F, sides)[4]
    cosf = np.cos(np.pi / sides)
    speed0 = np.hypot(current[:, 2], current[:, 3])
    acc_step = np.where(np.isfinite(accel_max), accel_max, 0.0) * dt * cosf
    h = np.maximum((speed_max * cosf)[:, None],
                   np.where(np.isfinite(accel_max)[:, None],
                            speed0[:, None] - acc_step[:, None] * np.arange(1, F + 1), -np.inf))
    p = states[..., :2]
    fd = (p - np.concatenate([current[:, None, :2], p[:, :-1]], 1)) / dt
    sp_v = np.where(np.isfinite(speed_max)[:, None], (fd @ a.T).max(-1) - h, -np.inf).max(1)
    fprev = np.concatenate([current[:, None, 2:], fd[:, :-1]], 1)
    ac_v = np.where(np.isfinite(accel_max)[:, None],
                    ((fd - fprev) @ a.T).max(-1) - acc_step[:, None], -np.inf).max(1)
    gap = ((p - road_point) * road_normal).sum(-1) - road_clearance[:, None]
    rd_v = np.where(road_on, -gap, -np.inf).max(1)
    return {"speed": np.maximum(sp_v, 0), "acceleration": np.maximum(ac_v, 0),
            "road_edge": np.maximum(rd_v, 0)}


def test_compiled_violations_equal_the_array_form():
    pr, lim = _limits_problem()
    X = smoothing_solution_dense(pr)  # unconstrained: breaks the limits
    X = X + np.random.default_rng(1).normal(scale=0.2, size=X.shape)
    X[2:5, :, 1] -= 16.0  # across the road line 15 m below the start (rows on from step 8)
    got = violations(X, pr.current, dt=0.1, **lim)
    want = _violations_numpy(X, pr.current, dt=0.1, **lim)
    for key in want:
        np.testing.assert_allclose(got[key], want[key], rtol=1e-12, atol=1e-12)
        assert (want[key] > 0).any()  # every kind is violated somewhere here


def test_distinct_rows_groups_equal_rows_even_when_hashes_collide(monkeypatch):
    from mps_opt.formulations import constrained_qp

    rng = np.random.default_rng(0)
    base = rng.normal(size=(7, 5))
    keys = base[rng.integers(0, 7, 40)]
    for collide in (False, True):
        if collide:  # every row gets the same hash: the byte sort must take over
            monkeypatch.setattr(constrained_qp, "_row_hash",
                                lambda w: np.zeros(len(w[0]), np.uint64))
        rep, inverse = constrained_qp.distinct_rows(keys)
        np.testing.assert_array_equal(keys[rep[inverse]], keys)
        assert len(rep) == len(np.unique(keys, axis=0))
        assert all(rep[inverse[i]] <= i for i in range(len(keys)))  # the first of each group
        # the keys as column blocks: the same groups, in the same order
        blocks = constrained_qp.distinct_rows(keys[:, :1], keys[:, 1:4], keys[:, 4:])
        np.testing.assert_array_equal(blocks[0], rep)
        np.testing.assert_array_equal(blocks[1], inverse)


def test_row_hash_of_column_blocks_is_the_hash_of_the_joined_rows():
    from mps_opt.formulations.constrained_qp import _row_hash

    words = np.random.default_rng(3).integers(0, 2**63, size=(50, 9), dtype=np.int64).view(np.uint64)
    whole = _row_hash([words])
    np.testing.assert_array_equal(_row_hash([words[:, :2], words[:, 2:3], words[:, 3:]]), whole)
    assert len(np.unique(whole)) == 50


def test_expand_rows_is_the_fancy_index():
    from mps_opt.formulations.constrained_qp import expand_rows

    rng = np.random.default_rng(0)
    rows = rng.normal(size=(37, 5, 4))
    inverse = rng.integers(0, 37, 500)
    np.testing.assert_array_equal(expand_rows(rows, inverse), rows[inverse])
    assert expand_rows(rows, inverse[:0]).shape == (0, 5, 4)


def test_optima_of_the_distinct_rows_only_give_the_same_answers():
    # refine smooths only the distinct QPs' trajectories (a function of the rows); the
    # answers equal those from the optima of every trajectory
    from formulations.bench_core_opt import smoothed_scene
    from mps_opt.formulations.constrained_qp import solve_constrained

    hist, _, batch, smooth = smoothed_scene(1, 4, F=40)
    F = batch.shape[3]
    asked = []

    def rows_only(rows):
        asked.append(len(rows))
        return smooth.reshape(-1, F, 4)[rows]

    cfg = ConstrainedQPConfig()
    backend = registry.get_backend("active_set")
    a = solve_constrained(cfg, backend, batch, hist, smooth)
    b = solve_constrained(cfg, backend, batch, hist, rows_only)
    np.testing.assert_array_equal(a[0], b[0])
    assert a[1:] == b[1:]
    assert len(asked) == 1 and asked[0] < int(np.prod(batch.shape[:3]))  # repeats left out
