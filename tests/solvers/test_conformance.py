"""Every backend in the registry against known optima of the problem classes it declares:
least squares (the smoothing problem: an independent dense solve and closed_form), QPs
(optimum by hand, infeasibility as a status), NLPs (without pairs and edges the factor-
graph NLP is the smoothing problem). The lists come from the registry, so a new backend
gets these tests by declaring its ``problem_classes``; one that is not installed is
skipped with the reason. Per-call options are validated by every backend."""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest
import scipy.sparse as sp

from mps_opt.errors import ConfigError
from mps_opt.problems import (ProblemClass, QuadraticProgram, SmoothingProblem, SolveStatus,
                              TrajectoryNLP)
from mps_opt.solvers import registry

from .common import (REPO_ROOT, WRAPPERS, backend_params, dense_reference, make_backend,
                       random_smoothing, real_smoothing, relative_deviation)

TOL = 1e-4
LS = ProblemClass.LEAST_SQUARES


def _exact(problem: SmoothingProblem) -> np.ndarray:
    return registry.get_backend("closed_form", dtype="float64").solve(problem).solution


def _ok(statuses) -> bool:
    return all(SolveStatus(s).ok for s in np.asarray(statuses).reshape(-1))


# ------------------------------------------------------------------------- the registry

def test_every_backend_declares_what_it_solves_or_is_a_known_wrapper():
    for name in registry.all_backends():
        classes = registry.problem_classes(name)
        assert classes <= set(ProblemClass), (name, classes)
        if not classes:
            # a backend that solves nothing by itself must be a wrapper the conformance
            # params know how to make transparent, or it would escape these tests
            assert name in WRAPPERS, f"{name} declares no problem classes"
    for pc in ProblemClass:
        assert set(registry.backends_for(pc)) <= set(registry.available_backends())
        for n in registry.backends_for(pc):
            assert pc in registry.problem_classes(n)
            registry.check_supports(n, pc)


def test_wrapper_solves_what_its_inner_backend_solves():
    for name, options in WRAPPERS.items():
        for inner in ("closed_form", "ipopt"):
            if inner not in registry.available_backends():
                continue
            be = registry.get_backend(name, **options(inner))
            assert be.problem_classes == registry.problem_classes(inner)
            registry.check_supports(be, next(iter(registry.problem_classes(inner))))


def test_listing_backends_imports_no_solver_package():
    code = ("import sys\n"
            "from mps_opt.solvers import registry\n"
            "from mps_opt.problems import ProblemClass\n"
            "registry.available_backends()\n"
            "[registry.backends_for(pc) for pc in ProblemClass]\n"
            "registry.check_supports('osqp', 'qp')\n"
            "print(sorted(m for m in ('torch', 'casadi', 'cvxpy', 'osqp', 'clarabel')"
            " if m in sys.modules))\n")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(
        [str(REPO_ROOT)] + [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p])}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         cwd=REPO_ROOT, env=env, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]"


# ------------------------------------------------------------------------ least squares

@pytest.mark.parametrize("name,opts", backend_params(LS))
def test_random_anchors_equal_dense_reference(name, opts):
    problem = random_smoothing(B=6, F=25, seed=1)
    res = make_backend(name, opts).solve(problem)
    assert res.status.ok and _ok(res.statuses), res.extras
    assert res.solution.shape == (6, 25, 4)
    assert relative_deviation(res.solution, dense_reference(problem), problem.current) < TOL


@pytest.mark.parametrize("name,opts", backend_params(LS))
def test_batch_shape_is_kept(name, opts):
    p = random_smoothing(B=6, F=12, seed=5)
    problem = SmoothingProblem(p.anchors.reshape(2, 3, 12, 2), p.goals.reshape(2, 3, 2),
                               p.current.reshape(2, 3, 4))
    res = make_backend(name, opts).solve(problem)
    assert res.solution.shape == (2, 3, 12, 4)
    assert np.asarray(res.statuses).shape == (2, 3) and _ok(res.statuses)
    ref = _exact(p).reshape(2, 3, 12, 4)
    assert relative_deviation(res.solution, ref, problem.current) < TOL


@pytest.mark.parametrize("name,opts", backend_params(LS))
def test_real_scenario_anchors_equal_closed_form(name, opts):
    # world coordinates in the thousands of metres: float32 backends must recenter (their
    # answers are then float32 numbers near 8000 m, resolution ~0.5 mm)
    problem = real_smoothing(F=30)
    extent = np.abs(problem.anchors - problem.current[:, None, :2]).max((1, 2))
    moving = np.flatnonzero(extent > 1.0)[:8]  # agents that drive tens of metres
    assert len(moving) == 8
    problem = SmoothingProblem(problem.anchors[moving], problem.goals[moving],
                               problem.current[moving])
    res = make_backend(name, opts).solve(problem)
    assert res.status.ok and _ok(res.statuses)
    exact = _exact(problem)
    assert relative_deviation(res.solution, exact, problem.current) < TOL
    assert np.abs(np.asarray(res.solution, np.float64)[..., :2] - exact[..., :2]).max() < 5e-3


def test_dense_reference_matches_closed_form():
    # the two references agree with each other (so either failing points at the backend)
    problem = random_smoothing(B=3, F=15, seed=4)
    assert relative_deviation(_exact(problem), dense_reference(problem),
                              problem.current) < 1e-9


@pytest.mark.parametrize("name,opts", backend_params(LS))
def test_constant_velocity_anchors_returned_unchanged(name, opts):
    # anchors on the constant-velocity line of s^0 with the goal at its end: every
    # residual is zero there, so that line is the optimum
    F, dt = 20, 0.1
    cur = np.array([[10.0, -5.0, 3.0, 1.0], [0.0, 0.0, -2.0, 0.5]])
    t = np.arange(1, F + 1)[None, :, None] * dt
    anchors = cur[:, None, :2] + t * cur[:, None, 2:]
    problem = SmoothingProblem(anchors, anchors[:, -1].copy(), cur)
    res = make_backend(name, opts).solve(problem)
    assert np.abs(res.solution[..., :2] - anchors).max() < 1e-4
    assert np.abs(res.solution[..., 2:] - cur[:, None, 2:]).max() < 1e-4


@pytest.mark.parametrize("name,opts", backend_params(LS))
def test_non_finite_input_is_an_item_status(name, opts):
    problem = random_smoothing(B=3, F=10, seed=2)
    anchors = problem.anchors.copy()
    anchors[1, 4, 0] = np.nan
    bad = SmoothingProblem(anchors, problem.goals, problem.current)
    res = make_backend(name, opts).solve(bad)
    st = np.asarray(res.statuses)
    assert SolveStatus(st[1]) == SolveStatus.INVALID_INPUT
    assert SolveStatus(st[0]).ok and SolveStatus(st[2]).ok
    # the other items are solved as if alone (what the bad item gets back is the
    # backend's own fallback: constant velocity, or the unrefined anchors with their NaN)
    assert np.isfinite(res.solution[[0, 2]]).all()
    ref = _exact(problem)
    assert relative_deviation(res.solution[[0, 2]], ref[[0, 2]], problem.current[[0, 2]]) < TOL


@pytest.mark.parametrize("name,opts", backend_params(LS))
def test_zero_trajectories(name, opts):
    problem = SmoothingProblem(np.zeros((0, 10, 2)), np.zeros((0, 2)), np.zeros((0, 4)))
    res = make_backend(name, opts).solve(problem)
    assert res.solution.shape == (0, 10, 4)


@pytest.mark.parametrize("name,opts", backend_params(LS))
def test_items_not_asked_for_keep_initial(name, opts):
    p = random_smoothing(B=4, F=10, seed=8)
    valid = np.array([True, False, True, True])
    initial = np.full((4, 10, 4), 7.0)
    res = make_backend(name, opts).solve(
        SmoothingProblem(p.anchors, p.goals, p.current, p.weights, valid, initial))
    np.testing.assert_allclose(res.solution[1], 7.0)
    keep = valid.nonzero()[0]
    assert relative_deviation(res.solution[keep], _exact(p)[keep], p.current[keep]) < TOL


# ---------------------------------------------------------------------------------- QPs

QP = ProblemClass.QP


@pytest.mark.parametrize("name,opts", backend_params(QP))
def test_constrained_qp_known_optimum(name, opts):
    # min 0.5|x|^2 + q.x s.t. x0 + x1 <= 1, x1 >= 0.3, batched over two q (KKT by hand)
    qp = QuadraticProgram(P=sp.eye(2), q=np.array([[-1.0, -1.0], [-2.0, 0.0]]),
                          A=sp.csc_matrix(np.array([[1.0, 1.0], [0.0, 1.0]])),
                          l=np.array([-np.inf, 0.3]), u=np.array([1.0, np.inf]))
    res = make_backend(name, opts).solve(qp)
    assert res.status.ok and _ok(res.statuses)
    np.testing.assert_allclose(res.solution, [[0.5, 0.5], [0.7, 0.3]], atol=1e-5)


@pytest.mark.parametrize("name,opts", backend_params(QP))
def test_equality_constrained_qp_known_optimum(name, opts):
    # min 0.5 x'Px + q.x s.t. x0 - x1 = 1 with P = diag(2, 1), q = 0: x = (1/3, -2/3)
    qp = QuadraticProgram(P=sp.diags([2.0, 1.0]).tocsc(), q=np.zeros(2),
                          A=sp.csc_matrix(np.array([[1.0, -1.0]])),
                          l=np.array([1.0]), u=np.array([1.0]))
    res = make_backend(name, opts).solve(qp)
    assert res.status.ok
    np.testing.assert_allclose(res.solution, [1 / 3, -2 / 3], atol=1e-5)


@pytest.mark.parametrize("name,opts", backend_params(QP))
def test_infeasible_qp_is_a_status(name, opts):
    # x0 >= 1 and x0 <= -1 cannot both hold
    qp = QuadraticProgram(P=sp.eye(2), q=np.zeros((2, 2)),
                          A=sp.csc_matrix(np.array([[1.0, 0.0], [1.0, 0.0]])),
                          l=np.array([1.0, -np.inf]), u=np.array([np.inf, -1.0]))
    res = make_backend(name, opts).solve(qp)
    assert not res.status.ok
    assert all(not SolveStatus(s).ok for s in res.statuses)


# ---------------------------------------------------------------------------------- NLPs

NLP = ProblemClass.NLP


@pytest.mark.parametrize("name,opts", backend_params(NLP))
def test_nlp_without_pairs_or_edges_is_the_smoothing_optimum(name, opts):
    p = random_smoothing(B=3, F=12, seed=9)
    N, F = 3, 12
    local = SmoothingProblem(p.anchors - p.current[:, None, :2], p.goals - p.current[:, :2],
                             np.concatenate([np.zeros((N, 2)), p.current[:, 2:]], -1))
    initial = np.concatenate([local.anchors, np.zeros((N, F, 2))], -1)
    nlp = TrajectoryNLP(anchors=local.anchors, goals=local.goals, current=local.current,
                        valid=np.ones(N, bool), initial=initial, heading=np.zeros((N, F)),
                        length=np.full(N, 4.5), width=np.full(N, 2.0),
                        edge_points=np.zeros((N, F, 1, 2)), edge_mask=np.zeros((N, F, 1), bool),
                        pairs=np.zeros((0, 3), np.int64))
    res = make_backend(name, opts).solve(nlp)
    assert res.status.ok, res.status
    x = np.asarray(res.solution).reshape(N, F, 4)
    assert relative_deviation(x, dense_reference(local), local.current) < TOL


# --------------------------------------------------------------------- per-call options

def _problem_for(backend) -> object:
    """A small problem of a class the backend object solves."""
    if LS in backend.problem_classes:
        return random_smoothing(B=2, F=8, seed=3)
    return QuadraticProgram(P=sp.eye(2), q=np.array([-1.0, -1.0]),
                            A=sp.csc_matrix(np.eye(2)), l=np.full(2, -np.inf), u=np.ones(2))


def _typed_field(config) -> str:
    """A field of the config whose type rejects the string "lots" (bool, number, literal)."""
    for key, field in type(config).model_fields.items():
        if key != "name" and field.annotation not in (str, dict) and \
                "dict" not in str(field.annotation) and "Any" not in str(field.annotation):
            return key
    raise AssertionError(f"{type(config).__name__} has no typed field")


@pytest.mark.parametrize("name,opts", backend_params())
def test_per_call_options_are_validated(name, opts):
    backend = make_backend(name, opts)
    problem = _problem_for(backend)
    target = getattr(backend, "inner", backend)  # a wrapper passes options to its inner
    key = _typed_field(target.config)
    with pytest.raises(ConfigError, match="no_such_option"):
        backend.solve(problem, no_such_option=1)
    with pytest.raises(ConfigError, match=key) as e:
        backend.solve(problem, **{key: "lots"})
    assert target.config.name in str(e.value)
    # the option with its configured value is accepted and solves as before
    again = backend.solve(problem, **{key: getattr(target.config, key)})
    assert again.status.ok
    np.testing.assert_allclose(again.solution, backend.solve(problem).solution, atol=1e-7)


@pytest.mark.parametrize("name,opts", backend_params())
def test_constructor_options_are_validated(name, opts):
    cls = registry.backend_class(name)
    make_backend(name, opts)  # skips where an option names something not installed
    key = _typed_field(cls.Config(**opts))
    with pytest.raises(ConfigError, match=key):
        registry.get_backend(name, **{**opts, key: "lots"})
    with pytest.raises(ConfigError, match=key):
        cls(None, **{key: "lots"})


def test_per_call_option_takes_effect():
    p = random_smoothing(B=2, F=8, seed=3)
    gn = registry.get_backend("gauss_newton", dtype="float64")
    assert gn.solve(p, max_iterations=1).iterations == 1
    assert gn.solve(p, dtype="float32").solution.dtype == np.float32
    assert gn.solve(p).solution.dtype == np.float64  # the call changed nothing lasting
