"""The table of solver backends, by name.

A backend is a class in its own module (files wrapping a package end in ``_``, e.g.
``osqp_.py``, so they never shadow it) that imports its package only when instantiated.
A backend object has ``name``, ``problem_classes``, a pydantic ``Config`` class
attribute (``extra="forbid"``, with a ``name`` field) and
``solve(problem, **kw) -> SolveResult``; a numerical failure is a status, never an
exception.

The table is static (add a row to ``BACKENDS``); a backend is *available* when its
module exists and every package in ``requires`` imports.
"""

from __future__ import annotations

import importlib
import importlib.util
from dataclasses import dataclass
from functools import lru_cache
from typing import Any

from mps_opt.errors import BackendUnavailable, ConfigError
from mps_opt.problems import ProblemClass

_LS = ProblemClass.LEAST_SQUARES
_QP = ProblemClass.QP
_NLP = ProblemClass.NLP


@dataclass(frozen=True)
class BackendSpec:
    """One row of the table.

    name: registry name (also the ``name:`` of its preset ``solvers/<name>.yaml``).
    module, attr: where the backend class lives.
    problem_classes: the problem classes it solves.
    requires: python import names it needs. extra: the pip extra that installs them.
    """

    name: str
    module: str
    attr: str
    problem_classes: frozenset[ProblemClass]
    requires: tuple[str, ...] = ()
    extra: str = ""


BACKENDS: tuple[BackendSpec, ...] = (
    # core-smooth: smoothing least squares on numpy / torch.
    BackendSpec("closed_form", "mps_opt.solvers.closed_form", "ClosedFormBackend",
                frozenset({_LS})),
    BackendSpec("gauss_newton", "mps_opt.solvers.gauss_newton", "GaussNewtonBackend",
                frozenset({_LS})),
    BackendSpec("closed_form_torch", "mps_opt.solvers.torch_", "ClosedFormTorchBackend",
                frozenset({_LS}), requires=("torch",), extra="torch"),
    BackendSpec("gauss_newton_torch", "mps_opt.solvers.torch_", "GaussNewtonTorchBackend",
                frozenset({_LS}), requires=("torch",), extra="torch"),
    # core-opt: QP / NLP backends (rows to be adjusted by their owner).
    BackendSpec("cvxpy", "mps_opt.solvers.cvxpy_", "CvxpyBackend",
                frozenset({_LS, _QP}), requires=("cvxpy",), extra="cvxpy"),
    BackendSpec("osqp", "mps_opt.solvers.osqp_", "OsqpBackend",
                frozenset({_LS, _QP}), requires=("osqp", "scipy"), extra="osqp"),
    BackendSpec("clarabel", "mps_opt.solvers.clarabel_", "ClarabelBackend",
                frozenset({_LS, _QP}), requires=("clarabel", "scipy"), extra="clarabel"),
    BackendSpec("ipopt", "mps_opt.solvers.ipopt_", "IpoptBackend",
                frozenset({_LS, _QP, _NLP}), requires=("casadi",), extra="casadi"),
    # perf: batched interior point in numpy for many small banded QPs (constrained_qp)
    BackendSpec("batched_ipm", "mps_opt.solvers.batched_ipm", "BatchedIpmBackend",
                frozenset({_LS, _QP}), requires=("scipy",)),
    # perf: batched primal-dual active set for many small QPs sharing P (constrained_qp)
    BackendSpec("active_set", "mps_opt.solvers.active_set", "ActiveSetBackend",
                frozenset({_LS, _QP}), requires=("scipy",)),
    # tests: wraps another backend and fails a seeded fraction of its solves; it solves
    # what its inner backend solves (no classes here: never listed as a capable backend)
    BackendSpec("faulty", "mps_opt.solvers.faulty", "FaultyBackend", frozenset()),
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
    """Available backends that solve ``problem_class``."""
    pc = ProblemClass(problem_class)
    return [n for n in available_backends() if pc in _TABLE[n].problem_classes]


def get_spec(name: str) -> BackendSpec:
    """The table row of ``name``; unknown -> BackendUnavailable listing the available ones."""
    spec = _TABLE.get(name)
    if spec is None:
        raise BackendUnavailable(
            f"unknown solver backend {name!r}; available: {', '.join(available_backends())}"
            f" (all known: {', '.join(all_backends())})")
    return spec


def backend_class(name: str) -> type:
    """The backend class of ``name`` (imports its module, not its package)."""
    spec = get_spec(name)
    missing = _missing(spec)
    if missing:
        raise BackendUnavailable(
            f"solver backend {name!r} needs the package(s) {', '.join(missing)}: "
            f"pip install mps-opt[{spec.extra}]; available: {', '.join(available_backends())}")
    if not _importable(spec.module):
        raise BackendUnavailable(
            f"solver backend {name!r}: module {spec.module} is not installed; "
            f"available: {', '.join(available_backends())}")
    return getattr(importlib.import_module(spec.module), spec.attr)


def config_class(name: str) -> type:
    """The pydantic config model of backend ``name``."""
    return backend_class(name).Config


def get_backend(name: str, **options: Any):
    """Instantiate backend ``name`` with options (fields of its ``Config``)."""
    cls = backend_class(name)
    from pydantic import ValidationError

    try:
        config = cls.Config(name=name, **options)
    except ValidationError as e:
        raise ConfigError(f"solver {name!r}: invalid options {options}: {e.errors()[0]['msg']} "
                          f"(at {'.'.join(map(str, e.errors()[0]['loc']))})") from None
    return cls(config)


def build_backend(config) -> Any:
    """Instantiate the backend named by a validated solver config (``config.name``)."""
    cls = backend_class(config.name)
    if not isinstance(config, cls.Config):
        config = cls.Config.model_validate(config.model_dump())
    return cls(config)


def check_supports(backend: Any, problem_class: ProblemClass | str) -> None:
    """Refuse a backend (object or name) that cannot solve ``problem_class``; the message
    lists the available backends that can."""
    pc = ProblemClass(problem_class)
    if isinstance(backend, str):
        classes = get_spec(backend).problem_classes
        name = backend
    else:
        classes = frozenset(backend.problem_classes)
        name = backend.name
    if pc not in classes:
        raise BackendUnavailable(
            f"solver backend {name!r} cannot solve {pc.value} problems; "
            f"backends that can: {', '.join(backends_for(pc)) or 'none installed'}")


def _config_base():
    from pydantic import BaseModel, ConfigDict

    class SolverConfig(BaseModel):
        """Base of every backend's ``Config``: unknown keys are errors."""

        model_config = ConfigDict(extra="forbid", frozen=True)
        name: str

    return SolverConfig


SolverConfig = _config_base()
