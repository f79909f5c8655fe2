"""batched_ipm (batched interior point on banded QPs) agrees with clarabel / closed_form to
1e-4 relative on the shared smoothing and constrained smoothing problems, failures are
statuses, and constrained_qp's family screening gives the same answers as solving every
row."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp

from mps_opt.formulations._constrained import (constrained_smoothing_qp, family_rows,
                                               violations)
from mps_opt.formulations.constrained_qp import ConstrainedQPConfig, solve_constrained
from mps_opt.problems import QuadraticProgram, SolveStatus
from mps_opt.solvers import registry
from mps_opt.solvers._ipm_kernel import _band_cholesky, _band_mult, _band_solve
from mps_opt.build import build_formulation

from .common import dense_reference, random_smoothing, real_smoothing, relative_deviation
from formulations.test_constrained_qp import _limits_problem, _reference

TOL = 1e-4


def _ipm(**opts):
    return registry.get_backend("batched_ipm", **opts)


def test_band_kernels_multiply_factor_and_solve_random_banded_spd():
    rng = np.random.default_rng(0)
    n, p = 30, 4
    for _ in range(3):
        dense = np.zeros((n, n))
        for k in range(p + 1):
            dense[np.arange(k, n), np.arange(n - k)] = rng.normal(size=n - k)
        dense = dense @ dense.T + np.eye(n)  # SPD, bandwidth 2p
        p2 = 2 * p
        ab = np.zeros((n, p2 + 1))
        for k in range(p2 + 1):
            ab[:n - k, k] = dense[np.arange(k, n), np.arange(n - k)]
        ab = ab.reshape(-1)
        b = rng.normal(size=n)
        out = np.empty(n)
        _band_mult(ab, p2, n, b, out)
        np.testing.assert_allclose(out, dense @ b, rtol=1e-12, atol=1e-12)
        assert _band_cholesky(ab, p2, n)
        x = b.copy()
        _band_solve(ab, p2, n, x)
        np.testing.assert_allclose(x, np.linalg.solve(dense, b), rtol=1e-8, atol=1e-10)
    bad = np.zeros(n * (p2 + 1))  # not positive definite: refused, not a NaN factor
    assert not _band_cholesky(bad, p2, n)


def test_smoothing_equals_closed_form_and_dense_reference():
    problem = random_smoothing(B=6, F=25, seed=1)
    res = _ipm().solve(problem)
    assert res.status == SolveStatus.OPTIMAL
    assert relative_deviation(res.solution, dense_reference(problem), problem.current) < TOL
    real = real_smoothing(F=30)
    res = _ipm().solve(real)
    cf = registry.get_backend("closed_form", dtype="float64").solve(real).solution
    assert res.status.ok and relative_deviation(res.solution, cf, real.current) < TOL


def test_constrained_problem_agrees_with_clarabel_and_limits_hold():
    pr, lim = _limits_problem()
    qp = constrained_smoothing_qp(pr.anchors, pr.goals, pr.current, pr.weights, **lim)
    res = _ipm(retry_failed=False).solve(qp)  # every item by the interior point itself
    assert res.status == SolveStatus.OPTIMAL, res.extras
    assert res.extras["bandwidth"] == 9
    ref = _reference(pr, lim)
    assert relative_deviation(res.solution, ref, pr.current) < TOL
    v = violations(res.solution, pr.current, dt=0.1, **lim)
    assert max(x.max() for x in v.values()) < 1e-5


def test_real_scene_constrained_qps_agree_with_clarabel():
    # lane_graph proposals on the real scene: the trajectories whose unconstrained
    # optimum breaks a limit (mostly acceleration), solved both ways
    from formulations.bench_core_opt import smoothed_scene

    hist, _, batch, smooth = smoothed_scene(1, 3, F=40)
    K, J, N, F = batch.shape
    cfg = ConstrainedQPConfig(screen_families=False)
    out = {}
    for name in ("clarabel", "batched_ipm"):
        opts = {"retry_failed": False} if name == "batched_ipm" else {}
        out[name] = solve_constrained(cfg, registry.get_backend(name, **opts), batch, hist,
                                      smooth)
    (a, ca, fa, _, na), (b, cb, fb, _, nb) = out["clarabel"], out["batched_ipm"]
    assert na == nb and na > 5  # limits bind on the real scene
    assert fa == fb == 0 and cb == ca
    cur = np.broadcast_to(batch.current[:, None], (K, J, N, 4))
    assert relative_deviation(b, a, cur) < TOL


def test_family_screening_gives_the_same_states():
    from formulations.bench_core_opt import smoothed_scene

    hist, _, batch, smooth = smoothed_scene(1, 3, F=40)
    K, J, N, F = batch.shape
    be = registry.get_backend("clarabel")
    full = solve_constrained(ConstrainedQPConfig(screen_families=False), be, batch, hist,
                             smooth)
    fam = solve_constrained(ConstrainedQPConfig(screen_families=True), be, batch, hist,
                            smooth)
    cur = np.broadcast_to(batch.current[:, None], (K, J, N, 4))
    assert fam[4] == full[4] and fam[2] == full[2] == 0
    assert relative_deviation(fam[0], full[0], cur) < TOL


def test_a_family_relaxation_is_the_full_qp_restricted_to_its_rows():
    pr, lim = _limits_problem()
    qp = constrained_smoothing_qp(pr.anchors, pr.goals, pr.current, pr.weights, **lim)
    for families in (["road_edge"], ["acceleration"], ["speed", "road_edge"]):
        rows = family_rows(25, 8, families)
        sub = constrained_smoothing_qp(pr.anchors, pr.goals, pr.current, pr.weights,
                                       families=families, **lim)
        # without the road rows every item has the same A (no per-item values)
        assert (sub.A_values is None) == ("road_edge" not in families)
        for b in (2, 4):
            A = qp.A.copy(); A.data = qp.A_values[b]
            S = sub.A.copy()
            if sub.A_values is not None:
                S.data = sub.A_values[b]
            np.testing.assert_array_equal(S.toarray(), A.toarray()[rows])
        np.testing.assert_array_equal(sub.l, qp.l[:, rows])
        np.testing.assert_array_equal(sub.u, qp.u[:, rows])
        np.testing.assert_array_equal(sub.q, qp.q)


def test_infeasible_items_are_statuses():
    qp = QuadraticProgram(P=sp.eye(2), q=np.zeros((2, 2)),
                          A=sp.csc_matrix(np.array([[1.0, 0.0], [1.0, 0.0]])),
                          l=np.array([1.0, -np.inf]), u=np.array([np.inf, -1.0]))
    alone = _ipm(retry_failed=False).solve(qp)
    assert all(not s.ok for s in alone.statuses)
    retried = _ipm().solve(qp)  # the fallback (clarabel) proves infeasibility
    assert all(s == SolveStatus.INFEASIBLE for s in retried.statuses)


def test_known_optimum_and_bad_input():
    qp = QuadraticProgram(P=sp.eye(2), q=np.array([[-1.0, -1.0], [-2.0, 0.0], [np.nan, 0.0]]),
                          A=sp.csc_matrix(np.array([[1.0, 1.0], [0.0, 1.0]])),
                          l=np.array([-np.inf, 0.3]), u=np.array([1.0, np.inf]))
    res = _ipm(retry_failed=False).solve(qp)
    np.testing.assert_allclose(res.solution[:2], [[0.5, 0.5], [0.7, 0.3]], atol=1e-7)
    assert list(res.statuses) == [SolveStatus.OPTIMAL, SolveStatus.OPTIMAL,
                                  SolveStatus.INVALID_INPUT]


def test_wide_band_goes_to_fallback():
    # a dense coupling row makes the band as wide as the problem
    n = 12
    A = sp.csc_matrix(np.ones((1, n)))
    qp = QuadraticProgram(P=sp.eye(n), q=-np.ones((3, n)), A=A, l=np.array([-np.inf]),
                          u=np.array([1.0]))
    res = _ipm(max_bandwidth=4).solve(qp)
    assert res.backend == "batched_ipm->clarabel"
    np.testing.assert_allclose(res.solution, np.full((3, n), 1.0 / n), atol=1e-6)


@pytest.mark.parametrize("name", ["batched_ipm"])
def test_formulation_preset_runs_with_backend(name):
    from formulations.test_constrained_qp import _road_scene

    sc, hist, props = _road_scene()
    ref = build_formulation(ConstrainedQPConfig(temperature=0.0, solver="clarabel", screen=False)
                        ).refine(hist, props, np.random.default_rng(0))
    out = build_formulation(ConstrainedQPConfig(temperature=0.0, solver=name, screen=False)
                        ).refine(hist, props, np.random.default_rng(0))
    cur = hist.current_state[0]
    assert relative_deviation(out.trajectory[0], ref.trajectory[0], cur) < TOL
    np.testing.assert_allclose(out.energies, ref.energies, rtol=1e-4)
