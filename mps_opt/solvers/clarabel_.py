"""Clarabel (interior point) through its own API.

``l <= Ax <= u`` becomes Clarabel's ``A_c x + s = b, s in K``: rows with ``l == u`` go to
the zero cone, finite upper bounds to ``A x <= u`` and finite lower bounds to
``-A x <= -l`` (nonnegative cone). The solver is set up once per pattern (including
which bounds are finite) and updated in place per item; in-place updates need
``presolve_enable=False`` (presolve may drop rows, which changes the data layout).
Clarabel has no user warm start: each item starts from its own initial point.
"""

from __future__ import annotations

import time

import numpy as np
import scipy.sparse as sp

from mps_opt.problems import QuadraticProgram, SolveResult, SolveStatus
from mps_opt.solvers._qp import QPBackendBase, solve_qp_batched
from mps_opt.solvers.registry import SolverConfig


class ClarabelConfig(SolverConfig):
    name: str = "clarabel"
    tol_gap_abs: float = 1e-9
    tol_gap_rel: float = 1e-9
    tol_feas: float = 1e-9
    max_iter: int = 200
    time_limit: float = 0.0  # seconds per item; 0 = none
    threads: int = 2
    direct_solve_method: str = "qdldl"


def _status(st) -> SolveStatus:
    name = str(st)
    if name == "Solved":
        return SolveStatus.OPTIMAL
    if name == "AlmostSolved":
        return SolveStatus.OPTIMAL_INACCURATE
    if "Infeasible" in name:
        return SolveStatus.INFEASIBLE
    if name == "MaxIterations":
        return SolveStatus.MAX_ITERATIONS
    if name == "MaxTime":
        return SolveStatus.TIME_LIMIT
    return SolveStatus.NUMERICAL_ERROR


class _ClarabelItemSolver:
    """One Clarabel solver per bound pattern; items are in-place updates."""

    def __init__(self, qp: QuadraticProgram, cfg: ClarabelConfig):
        import clarabel

        self._clarabel = clarabel
        self._cfg = cfg
        self._P = sp.triu(qp.P, format="csc")
        self._P.sort_indices()
        self._A = qp.A
        self._cache: dict[bytes, tuple] = {}

    def _settings(self):
        s = self._clarabel.DefaultSettings()
        s.verbose = False
        s.presolve_enable = False
        s.tol_gap_abs, s.tol_gap_rel, s.tol_feas = (self._cfg.tol_gap_abs, self._cfg.tol_gap_rel,
                                                   self._cfg.tol_feas)
        s.max_iter = self._cfg.max_iter
        s.direct_solve_method = self._cfg.direct_solve_method
        if self._cfg.time_limit > 0:
            s.time_limit = self._cfg.time_limit
        return s

    def _layout(self, l, u):
        eq = np.isfinite(l) & np.isfinite(u) & (l == u)
        up = np.isfinite(u) & ~eq
        lo = np.isfinite(l) & ~eq
        key = eq.tobytes() + up.tobytes() + lo.tobytes()
        if key not in self._cache:
            # Trace where each stacked nonzero comes from: data = source index + 1, signed.
            tr = self._A.copy()
            tr.data = np.arange(1, tr.nnz + 1, dtype=float)
            stacked = sp.vstack([tr[eq], tr[up], -tr[lo]], format="csc")
            stacked.sort_indices()
            src = np.abs(stacked.data).astype(np.int64) - 1
            sign = np.sign(stacked.data)
            cones = []
            if eq.any():
                cones.append(self._clarabel.ZeroConeT(int(eq.sum())))
            if up.sum() + lo.sum():
                cones.append(self._clarabel.NonnegativeConeT(int(up.sum() + lo.sum())))
            self._cache[key] = (stacked, src, sign, cones, eq, up, lo, None)
        return key

    def solve_item(self, q, l, u, A_values, P_values, x0):
        key = self._layout(l, u)
        stacked, src, sign, cones, eq, up, lo, solver = self._cache[key]
        a = self._A.data if A_values is None else np.asarray(A_values, float)
        a_c = sign * a[src]
        b = np.concatenate([u[eq], u[up], -l[lo]])
        if solver is None:
            A_c = stacked.copy()
            A_c.data = a_c
            P = self._P
            if P_values is not None:
                P = P.copy(); P.data = np.asarray(P_values, float)
            solver = self._clarabel.DefaultSolver(P, q, A_c, b, cones, self._settings())
            self._cache[key] = (stacked, src, sign, cones, eq, up, lo, solver)
        else:
            kw = dict(q=q, b=b)
            if A_values is not None:
                kw["A"] = a_c
            if P_values is not None:
                kw["P"] = np.asarray(P_values, float)
            solver.update(**kw)
        res = solver.solve()
        return np.array(res.x, dtype=float), _status(res.status), int(res.iterations)


class ClarabelBackend(QPBackendBase):
    name = "clarabel"
    Config = ClarabelConfig

    def __init__(self, config: ClarabelConfig | None = None, **options):
        import clarabel  # noqa: F401

        self.config = (config or ClarabelConfig()).with_options(options)

    def solve_qp(self, qp: QuadraticProgram, **kw) -> SolveResult:
        cfg = self.config.with_options(kw)
        t0 = time.perf_counter()
        res = solve_qp_batched(qp, lambda: _ClarabelItemSolver(qp, cfg), cfg.threads, self.name)
        return res.replace(seconds=time.perf_counter() - t0)
