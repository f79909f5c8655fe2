"""Every QP/NLP backend on the unconstrained smoothing problem equals closed_form (and an
independent dense least-squares solve) to 1e-4 relative; bad input is a status."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp

from mps_opt.errors import BackendUnavailable
from mps_opt.problems import ProblemClass, QuadraticProgram, SmoothingProblem, SolveStatus
from mps_opt.solvers import registry

from .conftest import backend_params, dense_reference, random_smoothing, real_smoothing, \
    relative_deviation

TOL = 1e-4


def _closed_form(problem):
    return registry.get_backend("closed_form", dtype="float64").solve(problem).solution


@pytest.mark.parametrize("name,opts", backend_params())
def test_random_anchors_equal_closed_form(name, opts):
    problem = random_smoothing(B=6, F=25, seed=1)
    res = registry.get_backend(name, **opts).solve(problem)
    assert res.status.ok, res.extras
    ref = dense_reference(problem)
    assert relative_deviation(res.solution, ref, problem.current) < TOL
    assert relative_deviation(res.solution, _closed_form(problem), problem.current) < TOL
    assert res.solution.shape == (6, 25, 4) and res.seconds > 0


@pytest.mark.parametrize("name,opts", backend_params())
def test_real_scenario_anchors_equal_closed_form(name, opts):
    problem = real_smoothing(F=30)
    problem = SmoothingProblem(problem.anchors[:8], problem.goals[:8], problem.current[:8])
    res = registry.get_backend(name, **opts).solve(problem)
    assert res.status.ok
    assert relative_deviation(res.solution, _closed_form(problem), problem.current) < TOL


def test_dense_reference_matches_closed_form():
    # the two references agree with each other (so either failing points at the backend)
    problem = random_smoothing(B=3, F=15, seed=4)
    assert relative_deviation(_closed_form(problem), dense_reference(problem),
                              problem.current) < 1e-9


@pytest.mark.parametrize("name,opts", backend_params())
def test_constant_velocity_anchors_returned_unchanged(name, opts):
    F, dt = 20, 0.1
    cur = np.array([[10.0, -5.0, 3.0, 1.0], [0.0, 0.0, -2.0, 0.5]])
    t = np.arange(1, F + 1)[None, :, None] * dt
    anchors = cur[:, None, :2] + t * cur[:, None, 2:]
    problem = SmoothingProblem(anchors, anchors[:, -1].copy(), cur)
    res = registry.get_backend(name, **opts).solve(problem)
    assert np.abs(res.solution[..., :2] - anchors).max() < 1e-5
    assert np.abs(res.solution[..., 2:] - cur[:, None, 2:]).max() < 1e-5


@pytest.mark.parametrize("name,opts", backend_params())
def test_non_finite_anchors_give_status_and_fallback(name, opts):
    problem = random_smoothing(B=3, F=10, seed=2)
    anchors = problem.anchors.copy()
    anchors[1, 4, 0] = np.nan
    bad = SmoothingProblem(anchors, problem.goals, problem.current)
    res = registry.get_backend(name, **opts).solve(bad)
    assert res.statuses[1] == SolveStatus.INVALID_INPUT
    assert res.statuses[0].ok and res.statuses[2].ok
    assert res.status == SolveStatus.INVALID_INPUT
    assert res.extras["fallbacks"] == 1
    # the fallback is the unrefined anchors
    np.testing.assert_array_equal(res.solution[1, 5:, :2], anchors[1, 5:])
    ref = _closed_form(problem)
    assert relative_deviation(res.solution[[0, 2]], ref[[0, 2]], problem.current[[0, 2]]) < TOL


@pytest.mark.parametrize("name,opts", backend_params())
def test_zero_trajectories(name, opts):
    problem = SmoothingProblem(np.zeros((0, 10, 2)), np.zeros((0, 2)), np.zeros((0, 4)))
    res = registry.get_backend(name, **opts).solve(problem)
    assert res.solution.shape == (0, 10, 4)
    assert res.status == SolveStatus.SKIPPED


@pytest.mark.parametrize("name,opts", backend_params())
def test_infeasible_qp_is_a_status(name, opts):
    # x0 >= 1 and x0 <= -1 cannot both hold
    qp = QuadraticProgram(P=sp.eye(2), q=np.zeros((2, 2)),
                          A=sp.csc_matrix(np.array([[1.0, 0.0], [1.0, 0.0]])),
                          l=np.array([1.0, -np.inf]), u=np.array([np.inf, -1.0]))
    res = registry.get_backend(name, **opts).solve(qp)
    assert not res.status.ok
    assert all(not s.ok for s in res.statuses)


@pytest.mark.parametrize("name,opts", backend_params())
def test_constrained_qp_known_optimum(name, opts):
    # min 0.5|x|^2 + q.x s.t. x0 + x1 <= 1, x1 >= 0.3, batched over two q (KKT by hand)
    qp = QuadraticProgram(P=sp.eye(2), q=np.array([[-1.0, -1.0], [-2.0, 0.0]]),
                          A=sp.csc_matrix(np.array([[1.0, 1.0], [0.0, 1.0]])),
                          l=np.array([-np.inf, 0.3]), u=np.array([1.0, np.inf]))
    res = registry.get_backend(name, **opts).solve(qp)
    assert res.status.ok
    np.testing.assert_allclose(res.solution, [[0.5, 0.5], [0.7, 0.3]], atol=1e-5)


def test_unknown_backend_lists_available():
    with pytest.raises(BackendUnavailable) as e:
        registry.get_backend("no_such_solver")
    for name in ("osqp", "clarabel", "closed_form"):
        assert name in str(e.value)


def test_missing_package_names_extra_and_alternatives(monkeypatch):
    real = registry._importable
    monkeypatch.setattr(registry, "_importable", lambda n: False if n == "osqp" else real(n))
    with pytest.raises(BackendUnavailable) as e:
        registry.get_backend("osqp")
    msg = str(e.value)
    assert "pip install mps-opt[osqp]" in msg and "clarabel" in msg
    assert "osqp" not in registry.available_backends()


def test_qp_backend_refused_for_nlp_lists_those_that_can():
    with pytest.raises(BackendUnavailable) as e:
        registry.check_supports("osqp", ProblemClass.NLP)
    assert "ipopt" in str(e.value)
    registry.check_supports("ipopt", ProblemClass.NLP)
