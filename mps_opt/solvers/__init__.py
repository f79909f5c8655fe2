"""Solver backends, chosen by name (see :mod:`mps_opt.solvers.registry`)."""

from mps_opt.solvers.registry import (
    BackendSpec,
    SolverConfig,
    all_backends,
    available_backends,
    backends_for,
    build_backend,
    check_supports,
    get_backend,
    problem_classes,
)

__all__ = ["BackendSpec", "SolverConfig", "all_backends", "available_backends",
           "backends_for", "build_backend", "check_supports", "get_backend",
           "problem_classes"]
