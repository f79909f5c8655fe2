"""OSQP through its own API (OSQP 1.x): set up once per sparsity pattern, update vectors
(and matrix values) per item, warm start from the previous item or the given initial point.

Pinned settings (OSQP 1.x defaults cost speed and reproducibility): ``check_termination``
(checking every iteration costs a residual computation each time) and
``adaptive_rho_interval`` (the default 0 picks the interval from measured set-up time, so
two runs of the same problem can take different iterations). Polishing is switched off
for problems without constraints (there is no active set to polish, and OSQP prints a
message for each such solve). OSQP releases the GIL while solving, so ``threads`` > 1
splits the batch over a thread pool with one solver object per thread.
"""

from __future__ import annotations

import time
import numpy as np

from mps_opt.problems import QuadraticProgram, SolveResult, SolveStatus
from mps_opt.solvers._qp import QPBackendBase, solve_qp_batched, upper_triangle
from mps_opt.solvers.registry import SolverConfig


class OsqpConfig(SolverConfig):
    name: str = "osqp"
    eps_abs: float = 1e-7
    eps_rel: float = 1e-7
    max_iter: int = 10000
    polishing: bool = False  # OSQP prints a line per solve without an active set
    warm_starting: bool = True
    check_termination: int = 10
    adaptive_rho_interval: int = 25
    rho: float = 0.1
    sigma: float = 1e-6
    scaling: int = 10
    time_limit: float = 0.0  # seconds per item; 0 = none
    threads: int = 1


def _status(val) -> SolveStatus:
    import osqp

    S = osqp.SolverStatus
    return {
        S.OSQP_SOLVED: SolveStatus.OPTIMAL,
        S.OSQP_SOLVED_INACCURATE: SolveStatus.OPTIMAL_INACCURATE,
        S.OSQP_PRIMAL_INFEASIBLE: SolveStatus.INFEASIBLE,
        S.OSQP_PRIMAL_INFEASIBLE_INACCURATE: SolveStatus.INFEASIBLE,
        S.OSQP_DUAL_INFEASIBLE: SolveStatus.INFEASIBLE,
        S.OSQP_DUAL_INFEASIBLE_INACCURATE: SolveStatus.INFEASIBLE,
        S.OSQP_MAX_ITER_REACHED: SolveStatus.MAX_ITERATIONS,
        S.OSQP_TIME_LIMIT_REACHED: SolveStatus.TIME_LIMIT,
    }.get(S(val), SolveStatus.NUMERICAL_ERROR)


_ALGEBRA: list = []  # OSQP's default algebra, looked up once per process


def _algebra() -> str:
    """OSQP's default linear-algebra backend. ``osqp.OSQP()`` without one looks it up by
    trying to import the optional CUDA and MKL modules, a failed import (a file system
    search) per solver object, which cost more than small solves."""
    if not _ALGEBRA:
        from osqp.interface import default_algebra

        _ALGEBRA.append(default_algebra())
    return _ALGEBRA[0]


class _OsqpItemSolver:
    def __init__(self, qp: QuadraticProgram, cfg: OsqpConfig):
        import osqp

        self._P = upper_triangle(qp.P)
        self._A = qp.A.copy()
        self._settings = dict(
            verbose=False, eps_abs=cfg.eps_abs, eps_rel=cfg.eps_rel, max_iter=cfg.max_iter,
            polishing=cfg.polishing and qp.num_constraints > 0, warm_starting=cfg.warm_starting,
            check_termination=cfg.check_termination,
            adaptive_rho_interval=cfg.adaptive_rho_interval, rho=cfg.rho, sigma=cfg.sigma,
            scaling=cfg.scaling)
        if cfg.time_limit > 0:
            self._settings["time_limit"] = cfg.time_limit
        self._osqp = osqp
        self._solver = None
        self._m = qp.num_constraints

    def solve_item(self, q, l, u, A_values, P_values, x0):
        if self._solver is None:
            P, A = self._P, self._A
            if P_values is not None:
                P = P.copy(); P.data = np.asarray(P_values, float)
            if A_values is not None:
                A = A.copy(); A.data = np.asarray(A_values, float)
            solver = self._osqp.OSQP(algebra=_algebra())
            solver.setup(P, q, A, l, u, **self._settings)
            self._solver = solver
        else:
            kw = dict(q=q)
            if self._m:
                kw.update(l=l, u=u)
            if A_values is not None:
                kw["Ax"] = np.asarray(A_values, float)
            if P_values is not None:
                kw["Px"] = np.asarray(P_values, float)
            self._solver.update(**kw)
        if x0 is not None:
            self._solver.warm_start(x=x0)
        res = self._solver.solve(raise_error=False)
        return np.array(res.x, dtype=float), _status(res.info.status_val), int(res.info.iter)


class OsqpBackend(QPBackendBase):
    name = "osqp"
    Config = OsqpConfig

    def __init__(self, config: OsqpConfig | None = None, **options):
        import osqp  # noqa: F401 - fail early (BackendUnavailable via the registry)

        self.config = (config or OsqpConfig()).with_options(options)

    def solve_qp(self, qp: QuadraticProgram, **kw) -> SolveResult:
        cfg = self.config.with_options(kw)
        t0 = time.perf_counter()
        res = solve_qp_batched(qp, lambda: _OsqpItemSolver(qp, cfg), cfg.threads, self.name)
        return res.replace(seconds=time.perf_counter() - t0)
