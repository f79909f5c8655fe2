"""The registry's answers about backends: the fallback of the QP backends on bad smoothing
input, unknown and missing backends (with a pip hint that names a real extra of
pyproject.toml), and problem-class checks. The known optima every backend must reach are
in test_conformance.py."""

from __future__ import annotations

import re
import tomllib

import numpy as np
import pytest

from mps_opt.errors import BackendUnavailable
from mps_opt.problems import ProblemClass, SmoothingProblem, SolveStatus
from mps_opt.solvers import registry
from mps_opt.solvers._qp import QPBackendBase

from .common import (REPO_ROOT, backend_params, make_backend, random_smoothing,
                       relative_deviation)

TOL = 1e-4


def _qp_lowered(params):
    """The params whose backend solves smoothing problems by lowering them to a QP (and
    those skipped as not installed, so the skip and its reason show)."""
    def lowered(name):
        try:
            return issubclass(registry.backend_class(name), QPBackendBase)
        except BackendUnavailable:
            return False
    return [p for p in params if p.marks or lowered(p.values[0])]


@pytest.mark.parametrize("name,opts", _qp_lowered(backend_params(ProblemClass.LEAST_SQUARES)))
def test_qp_backends_fall_back_to_the_anchors(name, opts):
    problem = random_smoothing(B=3, F=10, seed=2)
    anchors = problem.anchors.copy()
    anchors[1, 4, 0] = np.nan
    res = make_backend(name, opts).solve(SmoothingProblem(anchors, problem.goals,
                                                          problem.current))
    assert res.statuses[1] == SolveStatus.INVALID_INPUT
    assert res.status == SolveStatus.INVALID_INPUT
    assert res.extras["fallbacks"] == 1
    # the fallback is the unrefined anchors
    np.testing.assert_array_equal(res.solution[1, 5:, :2], anchors[1, 5:])
    ref = registry.get_backend("closed_form", dtype="float64").solve(problem).solution
    assert relative_deviation(res.solution[[0, 2]], ref[[0, 2]], problem.current[[0, 2]]) < TOL


def test_unknown_backend_lists_available():
    with pytest.raises(BackendUnavailable) as e:
        registry.get_backend("no_such_solver")
    for name in ("osqp", "clarabel", "closed_form"):
        assert name in str(e.value)


def _names(requirements: list[str]) -> set[str]:
    return {re.match(r"[A-Za-z0-9_.-]+", r).group(0).lower() for r in requirements}


def test_every_install_hint_names_what_pyproject_installs():
    project = tomllib.loads((REPO_ROOT / "pyproject.toml").read_text())["project"]
    core = _names(project["dependencies"])
    extras = project["optional-dependencies"]
    for spec in registry.BACKENDS:
        # the import names of these packages are their distribution names
        needed = set(spec.requires)
        if spec.extra:
            assert spec.extra in extras, f"{spec.name}: no extra {spec.extra!r} in pyproject"
            assert needed <= core | _names(extras[spec.extra]), spec
        else:
            assert needed <= core, f"{spec.name}: {needed - core} are no dependency of mps-opt"


@pytest.mark.parametrize("backend,package", [("osqp", "osqp"), ("closed_form_torch", "torch")])
def test_missing_package_names_a_true_hint_and_alternatives(monkeypatch, backend, package):
    real = registry._importable
    monkeypatch.setattr(registry, "_importable", lambda n: False if n == package else real(n))
    with pytest.raises(BackendUnavailable) as e:
        registry.get_backend(backend)
    msg = str(e.value)
    assert f"needs the package(s) {package}" in msg and "closed_form" in msg
    spec = registry.get_spec(backend)
    assert registry.install_hint(spec, [package]) in msg
    if spec.extra:  # torch is an extra of pyproject.toml ...
        assert f"pip install 'mps-opt[{spec.extra}]'" in msg
    else:  # ... osqp a dependency of mps-opt itself (there is no [osqp] extra)
        assert f"pip install {package} " in msg and "mps-opt[" not in msg
    assert backend not in registry.available_backends()
    # what it solves is still known (the class is importable without its package)
    assert ProblemClass.LEAST_SQUARES in registry.problem_classes(backend)


def test_qp_backend_refused_for_nlp_lists_those_that_can():
    with pytest.raises(BackendUnavailable) as e:
        registry.check_supports("osqp", ProblemClass.NLP)
    assert "ipopt" in str(e.value)
    registry.check_supports("ipopt", ProblemClass.NLP)


def test_a_row_in_the_old_layout_is_refused():
    # problem classes are declared on the class; a frozenset in the requires slot is an error
    with pytest.raises(TypeError, match="problem classes are declared on the backend class"):
        registry.BackendSpec("x", "mps_opt.solvers.osqp_", "OsqpBackend",
                             frozenset({ProblemClass.QP}))
