"""The table of solver backends, by name.

A backend is a class in its own module (files wrapping a package end in ``_``, e.g.
``osqp_.py``, so they never shadow it) that imports its package only when instantiated.
A backend class has ``name``, ``problem_classes`` (the problem classes it solves: the
one place they are declared), a pydantic ``Config`` class attribute (a
:class:`SolverConfig`: ``extra="forbid"``, with a ``name`` field) and
``solve(problem, **options) -> SolveResult``, where ``options`` are fields of its
``Config`` for this call only, validated by :meth:`SolverConfig.with_options`; a
numerical failure is a status, never an exception.

The table is static (add a row to ``BACKENDS``) and holds what must be known without
importing anything: where the class lives, the packages it needs and the extra of
``pyproject.toml`` that installs them. A backend is *available* when its module exists
and every package in ``requires`` imports. Reading a backend's ``problem_classes``
imports its module but not its package, so :func:`available_backends` and
:func:`backends_for` stay cheap.
"""

from __future__ import annotations

import importlib
import importlib.util
from dataclasses import dataclass
from functools import lru_cache
from typing import Any

from mps_opt.errors import BackendUnavailable, ConfigError
from mps_opt.problems import ProblemClass


@dataclass(frozen=True)
class BackendSpec:
    """One row of the table.

    name: registry name (also the ``name:`` of its preset ``solvers/<name>.yaml``).
    module, attr: where the backend class lives.
    requires: python import names of the packages it needs beyond numpy.
    extra: the ``[project.optional-dependencies]`` extra of pyproject.toml that installs
      them; "" when they are dependencies of mps-opt itself.
    """

    name: str
    module: str
    attr: str
    requires: tuple[str, ...] = ()
    extra: str = ""

    def __post_init__(self):
        # problem classes live on the backend class; a row written for the older layout
        # (classes as the fourth field) must not pass silently as ``requires``
        if not isinstance(self.requires, tuple) or not all(isinstance(r, str)
                                                          for r in self.requires):
            raise TypeError(f"solver backend {self.name!r}: requires must be a tuple of "
                            f"import names, got {self.requires!r} (problem classes are "
                            f"declared on the backend class)")
        if not isinstance(self.extra, str):
            raise TypeError(f"solver backend {self.name!r}: extra must be a str")


BACKENDS: tuple[BackendSpec, ...] = (
    # core-smooth: smoothing least squares on numpy / torch.
    BackendSpec("closed_form", "mps_opt.solvers.closed_form", "ClosedFormBackend"),
    BackendSpec("gauss_newton", "mps_opt.solvers.gauss_newton", "GaussNewtonBackend"),
    BackendSpec("closed_form_torch", "mps_opt.solvers.torch_", "ClosedFormTorchBackend",
                requires=("torch",), extra="torch"),
    BackendSpec("gauss_newton_torch", "mps_opt.solvers.torch_", "GaussNewtonTorchBackend",
                requires=("torch",), extra="torch"),
    # core-opt: QP / NLP backends; their packages are dependencies of mps-opt itself.
    BackendSpec("cvxpy", "mps_opt.solvers.cvxpy_", "CvxpyBackend", requires=("cvxpy",)),
    BackendSpec("osqp", "mps_opt.solvers.osqp_", "OsqpBackend", requires=("osqp", "scipy")),
    BackendSpec("clarabel", "mps_opt.solvers.clarabel_", "ClarabelBackend",
                requires=("clarabel", "scipy")),
    BackendSpec("piqp", "mps_opt.solvers.piqp_", "PiqpBackend", requires=("piqp", "scipy")),
    BackendSpec("ipopt", "mps_opt.solvers.ipopt_", "IpoptBackend", requires=("casadi",)),
    # perf: batched interior point in numpy for many small banded QPs (constrained_qp)
    BackendSpec("batched_ipm", "mps_opt.solvers.batched_ipm", "BatchedIpmBackend",
                requires=("scipy",)),
    # perf: batched primal-dual active set for many small QPs sharing P (constrained_qp)
    BackendSpec("active_set", "mps_opt.solvers.active_set", "ActiveSetBackend",
                requires=("scipy",)),
    # tests: wraps another backend and fails a seeded fraction of its solves; its class
    # declares no problem classes (an instance solves what its inner backend solves), so
    # it is never listed as a capable backend
    BackendSpec("faulty", "mps_opt.solvers.faulty", "FaultyBackend"),
)


def _check_unique(specs: tuple[BackendSpec, ...]) -> dict[str, BackendSpec]:
    table: dict[str, BackendSpec] = {}
    for s in specs:
        if s.name in table:
            raise RuntimeError(f"duplicate solver backend name {s.name!r}")
        table[s.name] = s
    return table


_TABLE = _check_unique(BACKENDS)


@lru_cache(maxsize=None)
def _importable(name: str) -> bool:
    try:
        return importlib.util.find_spec(name) is not None
    except (ImportError, ValueError):
        return False


def _missing(spec: BackendSpec) -> list[str]:
    return [r for r in spec.requires if not _importable(r)]


def all_backends() -> list[str]:
    """Every backend name in the table, installed or not."""
    return list(_TABLE)


def available_backends() -> list[str]:
    """Backends whose module exists and whose required packages import."""
    return [n for n, s in _TABLE.items() if _importable(s.module) and not _missing(s)]


def backends_for(problem_class: ProblemClass | str) -> list[str]:
    """Available backends that solve ``problem_class`` (imports their modules, not their
    packages)."""
    pc = ProblemClass(problem_class)
    return [n for n in available_backends() if pc in problem_classes(n)]


def get_spec(name: str) -> BackendSpec:
    """The table row of ``name``; unknown -> BackendUnavailable listing the available ones."""
    spec = _TABLE.get(name)
    if spec is None:
        raise BackendUnavailable(
            f"unknown solver backend {name!r}; available: {', '.join(available_backends())}"
            f" (all known: {', '.join(all_backends())})")
    return spec


def install_hint(spec: BackendSpec, missing: list[str]) -> str:
    """The pip command that installs the ``missing`` packages of ``spec``."""
    if spec.extra:
        return f"pip install 'mps-opt[{spec.extra}]'"
    return (f"pip install {' '.join(missing)} (a dependency of mps-opt itself: "
            f"reinstalling mps-opt installs it)")


def _class_of(spec: BackendSpec) -> type:
    """The backend class (imports its module, whose package imports are deferred)."""
    if not _importable(spec.module):
        raise BackendUnavailable(
            f"solver backend {spec.name!r}: module {spec.module} is not installed; "
            f"available: {', '.join(available_backends())}")
    return getattr(importlib.import_module(spec.module), spec.attr)


def problem_classes(name: str) -> frozenset[ProblemClass]:
    """The problem classes backend ``name`` declares (its class's ``problem_classes``),
    whether or not its packages are installed."""
    cls = _class_of(get_spec(name))
    classes = getattr(cls, "problem_classes", None)
    if not isinstance(classes, frozenset):
        raise TypeError(f"solver backend {name!r}: {cls.__name__}.problem_classes must be "
                        f"a frozenset of ProblemClass, got {classes!r}")
    return classes


def backend_class(name: str) -> type:
    """The backend class of ``name`` (imports its module, not its package)."""
    spec = get_spec(name)
    missing = _missing(spec)
    if missing:
        raise BackendUnavailable(
            f"solver backend {name!r} needs the package(s) {', '.join(missing)}: "
            f"{install_hint(spec, missing)}; available: {', '.join(available_backends())}")
    return _class_of(spec)


def config_class(name: str) -> type:
    """The pydantic config model of backend ``name``."""
    return backend_class(name).Config


def _invalid_options(name: str, options: dict, error) -> ConfigError:
    """ConfigError of options that fail a backend's Config (pydantic ValidationError)."""
    err = error.errors()[0]
    key = ".".join(map(str, err["loc"]))
    more = f" (and {error.error_count() - 1} more)" if error.error_count() > 1 else ""
    return ConfigError(f"solver {name!r}: invalid option {key!r} "
                       f"(given {options.get(err['loc'][0], '<missing>')!r}): "
                       f"{err['msg']}{more}")


def get_backend(name: str, **options: Any):
    """Instantiate backend ``name`` with options (fields of its ``Config``)."""
    cls = backend_class(name)
    from pydantic import ValidationError

    try:
        config = cls.Config(name=name, **options)
    except ValidationError as e:
        raise _invalid_options(name, options, e) from None
    return cls(config)


def build_backend(config) -> Any:
    """Instantiate the backend named by a validated solver config (``config.name``)."""
    cls = backend_class(config.name)
    if not isinstance(config, cls.Config):
        config = cls.Config.model_validate(config.model_dump())
    return cls(config)


def check_supports(backend: Any, problem_class: ProblemClass | str) -> None:
    """Refuse a backend (object or name) that cannot solve ``problem_class``; the message
    lists the available backends that can. An object's own ``problem_classes`` count (a
    wrapper such as ``faulty`` solves what its inner backend solves)."""
    pc = ProblemClass(problem_class)
    if isinstance(backend, str):
        classes = problem_classes(backend)
        name = backend
    else:
        classes = frozenset(backend.problem_classes)
        name = backend.name
    if pc not in classes:
        raise BackendUnavailable(
            f"solver backend {name!r} cannot solve {pc.value} problems; "
            f"backends that can: {', '.join(backends_for(pc)) or 'none installed'}")


def _config_base():
    from pydantic import BaseModel, ConfigDict, ValidationError

    class SolverConfig(BaseModel):
        """Base of every backend's ``Config``: unknown keys are errors."""

        model_config = ConfigDict(extra="forbid", frozen=True)
        name: str

        def with_options(self, options: dict[str, Any]):
            """This config with ``options`` (fields of the same model) applied, validated
            as the config itself was: an unknown key or a wrong value is a ConfigError
            naming the backend and the key. Every backend passes its per-call and
            constructor options through here (``model_copy(update=...)`` would skip
            validation: a bad value would only surface as a failed solve)."""
            if not options:
                return self
            try:
                return type(self).model_validate({**self.model_dump(), **options})
            except ValidationError as e:
                raise _invalid_options(self.name, options, e) from None

    return SolverConfig


SolverConfig = _config_base()
