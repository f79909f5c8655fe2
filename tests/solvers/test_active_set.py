"""active_set (batched dual active set on QPs sharing P) agrees with clarabel to 1e-4
relative on the constrained smoothing problems and the real scene's QPs, reaches known
optima, and hands infeasible / unfinished / unsupported items to the fallback with the
re-solves counted."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import scipy.sparse as sp

from mps_opt.formulations._constrained import constrained_smoothing_qp, violations
from mps_opt.formulations.constrained_qp import ConstrainedQPConfig, solve_constrained
from mps_opt.presets import load_preset
from mps_opt.problems import ProblemClass, QuadraticProgram, SolveStatus
from mps_opt.solvers import registry

from formulations.test_constrained_qp import _limits_problem, _reference

from .common import relative_deviation

TOL = 1e-4


def _as(**opts):
    return registry.get_backend("active_set", **opts)


def test_registered_with_a_preset():
    assert "active_set" in registry.backends_for(ProblemClass.QP)
    be = registry.build_backend(load_preset("solver", "active_set"))
    assert be.config.fallback == "clarabel" and be.config.retry_failed


def test_smoothing_equals_closed_form():
    # a smoothing problem lowers to a QP without rows: the unconstrained optimum
    from .common import real_smoothing

    real = real_smoothing(F=30)
    res = _as().solve(real)
    cf = registry.get_backend("closed_form", dtype="float64").solve(real).solution
    assert res.status == SolveStatus.OPTIMAL
    assert relative_deviation(res.solution, cf, real.current) < 1e-8


def test_known_optima_and_bad_input():
    # min 0.5|x|^2 + q'x  s.t.  x1 + x2 <= 1, x2 >= 0.3
    qp = QuadraticProgram(P=sp.eye(2), q=np.array([[-1.0, -1.0], [-2.0, 0.0], [0.5, 0.5],
                                                   [np.nan, 0.0]]),
                          A=sp.csc_matrix(np.array([[1.0, 1.0], [0.0, 1.0]])),
                          l=np.array([-np.inf, 0.3]), u=np.array([1.0, np.inf]))
    res = _as(retry_failed=False).solve(qp)
    np.testing.assert_allclose(res.solution[:3], [[0.5, 0.5], [0.7, 0.3], [-0.5, 0.3]],
                               atol=1e-9)
    assert list(res.statuses) == [SolveStatus.OPTIMAL] * 3 + [SolveStatus.INVALID_INPUT]
    assert res.extras["resolved"] == {}


def test_equality_and_degenerate_rows():
    # x1 + x2 = 1 (equality, any sign), the same upper row x1 <= 0.25 twice and a row
    # dependent on both: at the optimum (0.25, 0.75) of q = (-3, 0) all four are tight
    A = sp.csc_matrix(np.array([[1.0, 1.0], [1.0, 0.0], [1.0, 0.0], [2.0, 1.0]]))
    qp = QuadraticProgram(P=sp.eye(2), q=np.array([[0.0, -1.0], [-3.0, 0.0], [1.0, 1.0]]),
                          A=A, l=np.array([1.0, -np.inf, -np.inf, -np.inf]),
                          u=np.array([1.0, 0.25, 0.25, 1.25]))
    res = _as(retry_failed=False).solve(qp)
    assert all(s == SolveStatus.OPTIMAL for s in res.statuses), res.statuses
    ref = registry.get_backend("clarabel").solve(qp).solution
    np.testing.assert_allclose(res.solution, ref, atol=1e-7)
    np.testing.assert_allclose(res.solution, [[0.0, 1.0], [0.25, 0.75], [0.25, 0.75]],
                               atol=1e-9)


def test_constrained_problem_agrees_with_clarabel_and_limits_hold():
    pr, lim = _limits_problem()
    qp = constrained_smoothing_qp(pr.anchors, pr.goals, pr.current, pr.weights, **lim)
    res = _as(retry_failed=False, max_iter=400).solve(qp)  # every item by the active set
    assert res.status == SolveStatus.OPTIMAL, res.extras
    assert relative_deviation(res.solution, _reference(pr, lim), pr.current) < TOL
    v = violations(res.solution, pr.current, dt=0.1, **lim)
    assert max(x.max() for x in v.values()) < 1e-6


def test_unfinished_items_go_to_the_fallback_and_are_counted():
    pr, lim = _limits_problem()
    qp = constrained_smoothing_qp(pr.anchors, pr.goals, pr.current, pr.weights, **lim)
    alone = _as(retry_failed=False, max_iter=2).solve(qp)
    unfinished = sum(s == SolveStatus.MAX_ITERATIONS for s in alone.statuses)
    assert unfinished > 0
    res = _as(max_iter=2).solve(qp)
    assert res.extras["resolved"] == {"max_iterations->clarabel": unfinished}
    assert all(s == SolveStatus.OPTIMAL for s in res.statuses)
    assert relative_deviation(res.solution, _reference(pr, lim), pr.current) < TOL


def test_infeasible_items_are_statuses():
    # item 0: x1 >= 1 and x1 <= -1; item 1: feasible (x1 in [-1, 1])
    qp = QuadraticProgram(P=sp.eye(2), q=np.zeros((2, 2)),
                          A=sp.csc_matrix(np.array([[1.0, 0.0], [1.0, 0.0]])),
                          l=np.array([[1.0, -np.inf], [-1.0, -np.inf]]),
                          u=np.array([[np.inf, -1.0], [np.inf, 1.0]]))
    alone = _as(retry_failed=False).solve(qp)
    assert not alone.statuses[0].ok and alone.statuses[1] == SolveStatus.OPTIMAL
    retried = _as().solve(qp)  # the fallback (clarabel) proves infeasibility
    assert retried.statuses[0] == SolveStatus.INFEASIBLE
    assert retried.statuses[1] == SolveStatus.OPTIMAL
    assert sum(retried.extras["resolved"].values()) == 1


def test_unsupported_problems_go_to_the_fallback_whole():
    # P only positive semidefinite: the dense inverse does not exist
    qp = QuadraticProgram(P=sp.csc_matrix(np.diag([1.0, 0.0])), q=np.array([0.0, 1.0]),
                          A=sp.csc_matrix(np.array([[0.0, 1.0]])), l=np.array([-2.0]),
                          u=np.array([np.inf]))
    res = _as().solve(qp)
    assert res.backend == "active_set->clarabel"
    np.testing.assert_allclose(res.solution, [0.0, -2.0], atol=1e-6)
    with pytest.raises(Exception, match="not positive definite"):
        _as(fallback="no_such_backend").solve(qp)


@pytest.fixture(scope="module")
def real_case():
    from formulations.bench_core_opt import smoothed_scene

    hist, _, batch, smooth = smoothed_scene(1, 3, F=40)
    return hist, batch, smooth


@pytest.mark.parametrize("families", [False, True])
def test_real_scene_constrained_qps_agree_with_clarabel(real_case, families):
    # lane_graph proposals on the real scene: the trajectories whose unconstrained
    # optimum breaks a limit, solved both ways (every row at once, and the family pass)
    hist, batch, smooth = real_case
    K, J, N, F = batch.shape
    cfg = ConstrainedQPConfig(screen_families=families)
    a, ca, fa, _, na = solve_constrained(cfg, registry.get_backend("clarabel"), batch, hist,
                                         smooth)
    b, cb, fb, _, nb = solve_constrained(cfg, _as(retry_failed=False, max_iter=400), batch,
                                         hist, smooth)
    assert na == nb and na > 5  # limits bind on the real scene
    assert fa == fb == 0 and cb == ca  # every QP verified optimal by the active set
    cur = np.broadcast_to(batch.current[:, None], (K, J, N, 4))
    assert relative_deviation(b, a, cur) < TOL


def test_family_rounds_add_only_the_families_that_bind(real_case):
    # each trajectory's QP first gets the row families its unconstrained optimum violates
    # (one backend call per family set); one whose relaxed optimum then violates a dropped
    # family is solved again with it added. On the real scene some need a second round
    # (acceleration + road edge), and the answers are those of every row at once.
    hist, batch, smooth = real_case
    K, J, N, F = batch.shape
    backend = _as(retry_failed=False)
    rows = []

    class Recording:
        def solve(self, qp):
            rows.append(qp.num_constraints)
            return backend.solve(qp)

    a, ca, fa, _, na = solve_constrained(ConstrainedQPConfig(), Recording(), batch, hist,
                                         smooth)
    b, cb, fb, _, nb = solve_constrained(ConstrainedQPConfig(screen_families=False), backend,
                                         batch, hist, smooth)
    S = 8
    acceleration, road = F * S, F
    assert acceleration in rows and acceleration + road in rows  # a second round
    assert na == nb and fa == fb == 0 and ca == cb
    cur = np.broadcast_to(batch.current[:, None], (K, J, N, 4))
    assert relative_deviation(a, b, cur) < TOL


def test_chunked_backend_calls_change_no_bit(real_case, monkeypatch):
    # at most QP_CHUNK trajectories go to one backend call (the batch's arrays stay
    # small). The optima are those of one call per family set; not bit for bit, since
    # the A entries equal in every item of a batch are treated as constants (a batch
    # whose items share A takes the H path), and which are equal depends on the batch
    import mps_opt.formulations.constrained_qp as cqp

    hist, batch, smooth = real_case
    backend = _as(retry_failed=False)
    sizes = []

    class Recording:
        def solve(self, qp):
            sizes.append(qp.batch_shape[0])
            return backend.solve(qp)

    whole = solve_constrained(ConstrainedQPConfig(), backend, batch, hist, smooth)
    monkeypatch.setattr(cqp, "QP_CHUNK", 7)
    for cfg in (ConstrainedQPConfig(), ConstrainedQPConfig(screen_families=False)):
        sizes.clear()
        parts = solve_constrained(cfg, Recording(), batch, hist, smooth)
        assert max(sizes) == 7 and len(sizes) > 3
        cur = np.broadcast_to(batch.current[:, None], parts[0].shape[:3] + (4,))
        assert relative_deviation(parts[0], whole[0], cur) < 1e-9
        np.testing.assert_allclose(parts[0], whole[0], rtol=0, atol=1e-9)
        assert parts[1] == whole[1] and parts[2] == whole[2] == 0 and parts[4] == whole[4] > 5


def test_a_relaxation_proven_infeasible_is_not_solved_again(real_case):
    # more rows keep an infeasible QP infeasible, so a trajectory whose relaxed QP is
    # proven infeasible keeps that status; one whose relaxed QP failed otherwise is solved
    # again with every row
    from mps_opt.problems import SolveResult

    hist, batch, smooth = real_case
    F = batch.shape[3]
    everything = 2 * F * 8 + F

    def run(status):
        rows = []

        class Failing:
            def solve(self, qp):
                rows.append(qp.num_constraints)
                B = qp.batch_shape[0]
                st = status if qp.num_constraints < everything else SolveStatus.INFEASIBLE
                return SolveResult(np.full((B, F, 4), np.nan), st, 0, 0.0, "failing",
                                   statuses=np.array([st] * B, dtype=object))

        _, counts, fallbacks, _, n = solve_constrained(ConstrainedQPConfig(), Failing(), batch,
                                                       hist, smooth)
        return rows, counts, fallbacks, n

    rows, counts, fallbacks, n = run(SolveStatus.INFEASIBLE)
    assert everything not in rows and counts["infeasible"] == fallbacks == n > 5
    rows, counts, fallbacks, n = run(SolveStatus.NUMERICAL_ERROR)
    assert rows.count(everything) == 1 and counts["infeasible"] == fallbacks == n


def test_shared_ax_sweeps_give_the_bits_of_one_row_at_a_time():
    # A x from H's rows is formed several rows per sweep; each element's subtractions
    # keep the order of one row at a time, so every set size gives the same bits
    from mps_opt.solvers._active_set_kernel import _shared_ax

    rng = np.random.default_rng(5)
    m = 37
    H = rng.normal(size=(m, m))
    H = 0.5 * (H + H.T)
    Ax0 = rng.normal(size=m)
    for k in range(14):
        wrow = rng.choice(m, size=max(k, 1), replace=False).astype(np.int64)
        wsign = rng.choice([-1.0, 1.0], size=len(wrow))
        lam = rng.exponential(size=len(wrow))
        want = Ax0.copy()
        for w in range(k):
            want -= (wsign[w] * lam[w]) * H[wrow[w]]
        got = np.empty(m)
        _shared_ax(Ax0, H, k, wrow, wsign, lam, got)
        np.testing.assert_array_equal(got, want)


def test_unsigned_sparse_indices_change_no_bit(real_case, monkeypatch):
    # the kernel gets A's row pointers and column indices as uint64 (numba then indexes
    # without the negative-index wraparound); with int64 ones it gives the same bits
    import mps_opt.solvers._active_set_kernel as kernel

    hist, batch, smooth = real_case
    cfg = ConstrainedQPConfig(screen_families=False)  # every row: per-item A values
    fast = solve_constrained(cfg, _as(retry_failed=False), batch, hist, smooth)
    launched = kernel.solve_batch
    dtypes = []

    names = kernel._solve_batch.py_func.__code__.co_varnames
    ip, ic = names.index("indptr"), names.index("cols")

    def signed(*args):
        args = list(args)
        dtypes.append((args[ip].dtype, args[ic].dtype))
        args[ip], args[ic] = args[ip].astype(np.int64), args[ic].astype(np.int64)
        launched(*args)

    monkeypatch.setattr(kernel, "solve_batch", signed)
    slow = solve_constrained(cfg, _as(retry_failed=False), batch, hist, smooth)
    assert dtypes and set(dtypes) == {(np.dtype(np.uint64), np.dtype(np.uint64))}
    np.testing.assert_array_equal(fast[0], slow[0])
    assert fast[1] == slow[1] and fast[4] == slow[4] > 5


def test_shared_a_batches_use_h_and_agree_with_the_sparse_steps(real_case):
    # the relaxed pass's QPs (acceleration rows only: one A for every item) go through
    # H = A C A'; the same QPs with H switched off (shared_rows=0) and by clarabel give
    # the same optima
    hist, batch, smooth = real_case
    K, J, N, F = batch.shape
    from mps_opt.formulations.constrained_qp import batch_weights, trajectory_limits

    cfg = ConstrainedQPConfig()
    args = trajectory_limits(cfg, batch, hist, hist.scenario)
    X0 = np.asarray(smooth, np.float64).reshape(-1, F, 4)
    cur = np.broadcast_to(batch.current[:, None], (K, J, N, 4)).reshape(-1, 4)
    flat = {k: v.reshape((-1,) + v.shape[3:]) for k, v in args.items()}
    v = violations(X0, cur, dt=batch.dt, **flat)
    idx = np.flatnonzero(v["acceleration"] > 1e-6)
    assert len(idx) > 5
    qp = constrained_smoothing_qp(
        np.asarray(batch.anchors, float).reshape(-1, F, 2)[idx],
        np.asarray(batch.goals, float).reshape(-1, 2)[idx], cur[idx].astype(float),
        batch_weights(cfg), families=("acceleration",),
        **{k: a[idx] for k, a in flat.items()})
    assert qp.A_values is None
    with_h = _as(retry_failed=False).solve(qp)
    without = _as(retry_failed=False, shared_rows=0).solve(qp)
    ref = registry.get_backend("clarabel").solve(qp)
    assert with_h.extras["shared_h"] and not without.extras["shared_h"]
    assert with_h.extras["status_counts"] == {"optimal": len(idx)}
    assert without.extras["status_counts"] == {"optimal": len(idx)}
    a, b, c = (np.asarray(r.solution) for r in (with_h, without, ref))
    assert np.abs(a - b).max() < 1e-8
    assert relative_deviation(a, c, cur[idx]) < TOL


def _screened_items(real_case):
    """(flat limits, current [B, 4], anchors, goals, idx): the trajectories of the real
    case whose unconstrained optimum breaks an acceleration limit."""
    hist, batch, smooth = real_case
    K, J, N, F = batch.shape
    from mps_opt.formulations.constrained_qp import trajectory_limits

    args = trajectory_limits(ConstrainedQPConfig(), batch, hist, hist.scenario)
    X0 = np.asarray(smooth, np.float64).reshape(-1, F, 4)
    cur = np.broadcast_to(batch.current[:, None], (K, J, N, 4)).reshape(-1, 4)
    flat = {k: v.reshape((-1,) + v.shape[3:]) for k, v in args.items()}
    v = violations(X0, cur, dt=batch.dt, **flat)
    idx = np.flatnonzero(v["acceleration"] > 1e-6)
    return flat, cur, np.asarray(batch.anchors, float).reshape(-1, F, 2), \
        np.asarray(batch.goals, float).reshape(-1, 2), idx


def _stationarity(qp, x, y):
    """[B] ||P x + q + A'y||_inf of each item (A with its per-item values)."""
    B = qp.batch_shape[0]
    out = np.empty(B)
    for b in range(B):
        A = qp.A.copy()
        if qp.A_values is not None:
            A.data = np.asarray(qp.A_values[b], float)
        out[b] = np.abs(qp.P @ x[b] + qp.q[b] + A.T @ y[b]).max()
    return out


def test_dual_warm_start_from_a_relaxation_reaches_the_same_optimum_in_fewer_steps(real_case):
    # the multipliers of the acceleration-only relaxation start the QP with the road-edge
    # rows added at the relaxation's active set (a valid point of the dual method: the
    # same P, q and rows); the optimum is the cold start's, found in fewer steps. The
    # reported multipliers (OSQP's sign) satisfy the KKT conditions.
    from mps_opt.formulations.constrained_qp import batch_weights

    flat, cur, anchors, goals, idx = _screened_items(real_case)
    assert len(idx) > 5

    def qp_of(families, **kw):
        return constrained_smoothing_qp(anchors[idx], goals[idx], cur[idx].astype(float),
                                        batch_weights(ConstrainedQPConfig()),
                                        families=families, **{k: a[idx] for k, a in flat.items()})

    relaxed = qp_of(("acceleration",))
    full = qp_of(("acceleration", "road_edge"))
    backend = _as(retry_failed=False)
    r = backend.solve(relaxed)
    y_rel = np.asarray(r.extras["dual"])
    assert r.extras["status_counts"] == {"optimal": len(idx)}
    x_rel = np.asarray(r.extras["x"])
    assert _stationarity(relaxed, x_rel, y_rel).max() < 1e-6
    assert (y_rel >= 0).all() and (y_rel > 0).any()  # upper sides only (l = -inf)
    Ax = np.stack([relaxed.A @ x for x in x_rel])
    assert np.abs(Ax - relaxed.u)[y_rel > 0].max() < 1e-8  # complementarity
    F = anchors.shape[1]
    y0 = np.concatenate([y_rel, np.zeros((len(idx), F))], 1)  # road rows: none yet
    cold = backend.solve(full)
    warm = backend.solve(dataclasses.replace(full, initial_dual=y0))
    for res in (cold, warm):
        assert res.extras["status_counts"] == {"optimal": len(idx)}
    assert np.abs(np.asarray(warm.solution) - np.asarray(cold.solution)).max() < 1e-6
    assert warm.extras["mean_iterations"] < 0.5 * cold.extras["mean_iterations"]
    yw = np.asarray(warm.extras["dual"])
    assert _stationarity(full, np.asarray(warm.extras["x"]), yw).max() < 1e-6
    assert (yw[:, -F:] <= 0).all()  # road rows: lower sides (u = inf)
    # the warm start of the same QP's own answer: no step at all
    again = backend.solve(dataclasses.replace(full, initial_dual=yw))
    assert again.extras["mean_iterations"] == 0
    assert np.abs(np.asarray(again.solution) - np.asarray(warm.solution)).max() < 1e-9


def test_any_dual_warm_start_gives_the_cold_optimum(real_case):
    # multipliers that are not a relaxation's answer (random rows and signs) either start
    # from the set's own equality-constrained multipliers, where those are >= 0, or cold:
    # the optimum is the same either way
    from mps_opt.formulations.constrained_qp import batch_weights

    flat, cur, anchors, goals, idx = _screened_items(real_case)
    qp = constrained_smoothing_qp(anchors[idx], goals[idx], cur[idx].astype(float),
                                  batch_weights(ConstrainedQPConfig()),
                                  families=("acceleration", "road_edge"),
                                  **{k: a[idx] for k, a in flat.items()})
    rng = np.random.default_rng(0)
    backend = _as(retry_failed=False)
    cold = backend.solve(qp)
    for share in (0.01, 0.2):
        y0 = rng.choice([-1.0, 1.0], size=(len(idx), qp.num_constraints)) \
            * (rng.random((len(idx), qp.num_constraints)) < share)
        res = backend.solve(dataclasses.replace(qp, initial_dual=y0))
        assert res.extras["status_counts"] == {"optimal": len(idx)}
        assert np.abs(np.asarray(res.solution) - np.asarray(cold.solution)).max() < 1e-6
    # items the active set does not finish go to the fallback with their own warm start
    # rows (the sub-problem cuts initial_dual with the other per-item arrays)
    res = _as(max_iter=3).solve(dataclasses.replace(qp, initial_dual=y0))
    assert sum(res.extras["resolved"].values()) > 0
    assert res.extras["status_counts"] == {"optimal": len(idx)}
    assert relative_deviation(res.solution, cold.solution, cur[idx]) < TOL  # clarabel's


def test_re_solves_start_from_the_relaxation_duals(real_case):
    # constrained_qp's re-solves (a family added where the relaxation broke it) take the
    # relaxation's multipliers as their initial_dual: fewer active-set steps, the same
    # optima and statuses as cold re-solves (warm_duals off)
    hist, batch, smooth = real_case
    backend = _as(retry_failed=False)

    def run(warm):
        calls = []

        class Recording:
            def solve(self, qp):
                res = backend.solve(qp)
                calls.append((qp.initial_dual is not None,
                              res.extras["mean_iterations"] * qp.batch_shape[0]))
                return res

        out = solve_constrained(ConstrainedQPConfig(warm_duals=warm), Recording(), batch,
                                hist, smooth)
        return out, calls

    (a, ca, fa, _, na), warm = run(True)
    (b, cb, fb, _, nb), cold = run(False)
    assert any(w for w, _ in warm) and not any(w for w, _ in cold)
    assert len(warm) == len(cold) and na == nb and ca == cb and fa == fb == 0
    re_warm = sum(s for w, s in warm if w)
    re_cold = sum(s for (w, _), (_, s) in zip(warm, cold) if w)
    assert re_warm < 0.5 * re_cold
    np.testing.assert_allclose(a, b, rtol=0, atol=1e-6)
