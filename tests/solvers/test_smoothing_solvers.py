"""The native smoothing backends (those with a ``dtype`` option: numpy and torch) in
float32 and float64: agreement with an independent dense reference and with each other,
known optima to float64 precision, one-step Gauss-Newton, bad input as a status with a
finite fallback. What every least-squares backend must do is in
tests/solvers/test_conformance.py."""

from __future__ import annotations

import numpy as np
import pytest

from mps_opt.cli.bench_solvers import cv_like_anchors
from mps_opt.problems import SmoothingProblem, SmoothingWeights, SolveStatus
from mps_opt.errors import BackendUnavailable
from mps_opt.problems import ProblemClass
from mps_opt.solvers.registry import (all_backends, backend_class, get_backend,
                                      problem_classes)

from .common import dense_reference_nd as dense_reference, random_problem


def native_backends(prefix: str = "") -> list:
    """Registry backends that solve least squares and have a ``dtype`` option (names
    starting with ``prefix``); those not installed are skipped with the reason."""
    out = []
    for name in all_backends():
        if not name.startswith(prefix) or \
                ProblemClass.LEAST_SQUARES not in problem_classes(name):
            continue
        try:
            cls = backend_class(name)
        except BackendUnavailable as e:
            out.append(pytest.param(name, marks=pytest.mark.skip(reason=str(e))))
            continue
        if "dtype" in cls.Config.model_fields:
            out.append(name)
    return out


OURS = native_backends()


def rel_err(a, b):
    return float(np.abs(np.asarray(a, np.float64) - b).max() / (1.0 + np.abs(b).max()))


def test_closed_form_float64_equals_dense_reference():
    p = random_problem(weights=SmoothingWeights(0.7, 1.3, 1.1, 2.5, 0.1))
    ref = dense_reference(p)
    got = get_backend("closed_form", dtype="float64").solve(p)
    assert got.status == SolveStatus.OPTIMAL
    assert np.abs(got.solution - ref).max() < 1e-8


@pytest.mark.parametrize("name", OURS)
@pytest.mark.parametrize("dtype", ["float32", "float64"])
def test_backends_agree_with_closed_form_random(name, dtype):
    p = random_problem(shape=(4, 6), F=80, seed=1)
    ref = get_backend("closed_form", dtype="float64").solve(p).solution
    got = get_backend(name, dtype=dtype).solve(p)
    assert got.status.ok
    assert got.solution.shape == (4, 6, 80, 4)
    assert rel_err(got.solution, ref) < 1e-4


@pytest.mark.parametrize("name", OURS)
def test_backends_agree_on_real_scenario_anchors(name, real_history):
    rng = np.random.default_rng(3)
    cur = real_history.current_state[0]  # [N, 4] world frame (|x| ~ 8000 m)
    anchors, goals = cv_like_anchors(cur, real_history.current_heading[0], 5, 80, 0.1, rng)
    anchors = anchors + rng.normal(0, 0.5, anchors.shape)
    p = SmoothingProblem(anchors, goals, np.broadcast_to(cur, anchors.shape[:2] + (4,)))
    ref = dense_reference(SmoothingProblem(anchors[:1, :4], goals[:1, :4], p.current[:1, :4]))
    exact = get_backend("closed_form", dtype="float64").solve(p).solution
    assert np.abs(exact[:1, :4] - ref).max() < 1e-6
    got = get_backend(name).solve(p)  # float32 default
    assert got.status.ok
    assert rel_err(got.solution, exact) < 1e-4
    # recentering keeps float32 at millimetres in world coordinates
    assert np.abs(np.asarray(got.solution, np.float64) - exact).max() < 5e-3


@pytest.mark.parametrize("name", OURS)
def test_constant_velocity_line_is_returned_unchanged(name):
    rng = np.random.default_rng(4)
    B, F, dt = 7, 80, 0.1
    cur = np.concatenate([rng.uniform(-100, 100, (B, 2)), rng.normal(0, 8, (B, 2))], -1)
    t = dt * np.arange(1, F + 1)
    anchors = cur[:, None, :2] + cur[:, None, 2:] * t[:, None]
    p = SmoothingProblem(anchors, anchors[:, -1], cur)
    got = get_backend(name, dtype="float64").solve(p).solution
    tol = 1e-9 if name.startswith("closed_form") else 1e-7
    assert np.abs(got[..., :2] - anchors).max() < tol
    assert np.abs(got[..., 2:] - cur[:, None, 2:]).max() < tol


@pytest.mark.parametrize("name", native_backends("gauss_newton"))
def test_gauss_newton_reaches_linear_optimum_in_one_iteration(name):
    p = random_problem(shape=(5,), F=40, seed=5)
    ref = get_backend("closed_form", dtype="float64").solve(p).solution
    got = get_backend(name, dtype="float64", max_iterations=1).solve(p)
    assert got.iterations == 1
    assert np.abs(got.solution - ref).max() < 1e-8


def test_gauss_newton_batched_jacobian_path_matches_shared():
    """The per-item Jacobian branch of the loop (used by nonlinear factors) gives the same
    step as the shared one."""
    from mps_opt.factors.smooth import axis_system
    from mps_opt.solvers.gauss_newton import _smoothing_functions, gauss_newton, to_axis_rows

    p = random_problem(shape=(3,), F=15, seed=6)
    rows, z0, _ = to_axis_rows(p, np.float64)
    res_fn = _smoothing_functions(rows, 15, p.weights, np.concatenate)
    A, _ = axis_system(15, p.weights)
    shared = gauss_newton(res_fn, lambda z: A, z0.copy(), max_iterations=1)
    batched = gauss_newton(res_fn, lambda z: np.broadcast_to(A, (z.shape[0],) + A.shape),
                           z0.copy(), max_iterations=1)
    assert np.abs(shared.z - batched.z).max() < 1e-9


@pytest.mark.parametrize("name", OURS)
def test_non_finite_anchors_are_a_status_not_an_exception(name):
    p = random_problem(shape=(2, 3), F=10, seed=7)
    anchors = p.anchors.copy()
    anchors[0, 1, 4] = np.nan
    goals = p.goals.copy()
    goals[1, 2, 0] = np.inf
    bad = SmoothingProblem(anchors, goals, p.current)
    res = get_backend(name).solve(bad)
    assert np.isfinite(res.solution).all()
    assert res.statuses[0, 1] == SolveStatus.INVALID_INPUT.value
    assert res.statuses[1, 2] == SolveStatus.INVALID_INPUT.value
    assert res.statuses[0, 0] == SolveStatus.OPTIMAL.value
    ref = get_backend("closed_form", dtype="float64").solve(p).solution
    assert rel_err(res.solution[0, 0], ref[0, 0]) < 1e-4  # the others are unaffected


def test_closed_form_map_is_cached():
    from mps_opt.factors.smooth import axis_map

    w = SmoothingWeights()
    assert axis_map(80, w) is axis_map(80, SmoothingWeights())


@pytest.mark.parametrize("name", OURS)
def test_valid_mask_keeps_initial(name):
    p = random_problem(shape=(2, 3), F=10, seed=8)
    valid = np.ones((2, 3), bool)
    valid[1, 0] = False
    initial = np.full((2, 3, 10, 4), 7.0)
    q = SmoothingProblem(p.anchors, p.goals, p.current, p.weights, valid, initial)
    res = get_backend(name, dtype="float64").solve(q)
    np.testing.assert_allclose(res.solution[1, 0], 7.0)
    ref = get_backend("closed_form", dtype="float64").solve(p).solution
    assert np.abs(res.solution[0] - ref[0]).max() < 1e-6
