"""Fault injection for tests: a backend that wraps another and fails a fraction of solves.

``solver: {name: faulty, inner: closed_form, fraction: 0.3, mode: numerical_error}`` solves
with ``inner`` and then fails a ``fraction`` of the batch items (or of the calls, for
``mode: raise``), chosen by a generator seeded from ``seed`` and the problem's solution
bytes: the same problem fails the same way in any process, executor or worker count, so
runs stay bit-identical. Modes:

- ``numerical_error``: the items' solutions become NaN and their status NUMERICAL_ERROR;
- ``nan``: the items' solutions become NaN with their status unchanged (a backend that
  lies: the caller's finiteness checks must catch it);
- ``raise``: the whole call raises RuntimeError (the loop's exception path).

It exists so tests can show that every rollout completes and every failure is counted;
it is no part of a real run.
"""

from __future__ import annotations

import zlib
from typing import Any, Literal

import numpy as np
from pydantic import Field

from mps_opt.problems import SolveResult, SolveStatus
from mps_opt.solvers.registry import SolverConfig, get_backend


class FaultyConfig(SolverConfig):
    name: str = "faulty"
    inner: str = "closed_form"  # the backend that really solves
    inner_options: dict[str, Any] = Field(default_factory=dict)
    fraction: float = Field(0.25, ge=0.0, le=1.0)  # of the items (or calls, mode raise)
    mode: Literal["numerical_error", "nan", "raise"] = "numerical_error"
    seed: int = 0


class InjectedFault(RuntimeError):
    """The failure ``mode: raise`` injects."""


class FaultyBackend:
    """Solves with ``config.inner``, then fails some items (see the module docstring)."""

    name = "faulty"
    Config = FaultyConfig
    # the class declares none: an instance solves what its inner backend solves (set in
    # __init__), so the registry never lists faulty as capable of anything by itself
    problem_classes: frozenset = frozenset()

    def __init__(self, config: FaultyConfig | None = None, **options):
        self.config = (config or FaultyConfig()).with_options(options)
        if self.config.inner == "faulty":
            from mps_opt.errors import ConfigError

            raise ConfigError("solver 'faulty': inner must be another backend")
        self.inner = get_backend(self.config.inner, **self.config.inner_options)
        self.problem_classes = frozenset(self.inner.problem_classes)

    def __getattr__(self, item):  # anything else a formulation asks of its backend
        return getattr(self.__dict__["inner"], item)

    def solve(self, problem, **kw) -> SolveResult:
        """``kw``: per-call options of the inner backend (validated by it)."""
        res = self.inner.solve(problem, **kw)
        cfg = self.config
        x = np.array(res.solution, dtype=np.float64, copy=True)
        rng = np.random.default_rng([cfg.seed & 0xFFFFFFFF, zlib.crc32(x.tobytes())])
        if cfg.mode == "raise":
            if rng.random() < cfg.fraction:
                raise InjectedFault(f"injected fault (faulty backend over {cfg.inner})")
            return res
        statuses = res.statuses
        if statuses is None:
            statuses = np.full(x.shape[:1] if x.ndim else (), res.status, dtype=object)
        statuses = np.array(statuses, dtype=object, copy=True)
        batch = statuses.shape
        hit = rng.random(batch) < cfg.fraction
        if not hit.any():
            return res
        x[hit] = np.nan
        if cfg.mode == "numerical_error":
            statuses[hit] = SolveStatus.NUMERICAL_ERROR
        counts = {}
        for s in statuses.reshape(-1):
            v = SolveStatus(s).value
            counts[v] = counts.get(v, 0) + 1
        return res.replace(solution=x.astype(np.asarray(res.solution).dtype), statuses=statuses,
                           backend=f"faulty({res.backend})",
                           extras={**res.extras, "status_counts": counts,
                                   "injected_faults": int(hit.sum())})
