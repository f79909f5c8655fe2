"""cvxpy with a choice of conic/QP solver (``solver``: OSQP, CLARABEL, SCS, ... whatever
``cvxpy.installed_solvers()`` lists).

The problem is built once per sparsity pattern with ``cp.Parameter``s for q, the bounds
and (sparse, with A's pattern) the constraint matrix, so it is DPP and re-solves of the
batch items skip re-canonicalization. ``l <= Ax <= u`` is split by which bounds are
finite (equalities where ``l == u``); infinite bounds are never passed to cvxpy.
Per-item values of P are not parameterized (P is the constant smoothing Hessian in every
formulation here); a batch that changes P rebuilds the problem per item.
"""

from __future__ import annotations

import time
import warnings
from typing import Any

import numpy as np
import scipy.sparse as sp

from mps_opt.errors import BackendUnavailable
from mps_opt.problems import QuadraticProgram, SolveResult, SolveStatus
from mps_opt.solvers._qp import QPBackendBase, solve_qp_batched
from mps_opt.solvers.registry import SolverConfig


class CvxpyConfig(SolverConfig):
    name: str = "cvxpy"
    solver: str = "CLARABEL"
    solver_options: dict[str, Any] = {}
    warm_start: bool = True
    threads: int = 1  # cvxpy's python side holds the GIL; more threads rarely pay


def _status(st: str) -> SolveStatus:
    import cvxpy as cp

    return {
        cp.OPTIMAL: SolveStatus.OPTIMAL,
        cp.OPTIMAL_INACCURATE: SolveStatus.OPTIMAL_INACCURATE,
        cp.INFEASIBLE: SolveStatus.INFEASIBLE,
        cp.INFEASIBLE_INACCURATE: SolveStatus.INFEASIBLE,
        cp.UNBOUNDED: SolveStatus.INFEASIBLE,
        cp.UNBOUNDED_INACCURATE: SolveStatus.INFEASIBLE,
        cp.USER_LIMIT: SolveStatus.MAX_ITERATIONS,
    }.get(st, SolveStatus.NUMERICAL_ERROR)


# Tight default tolerances per solver, so the answers agree with the closed form to 1e-4.
_DEFAULT_OPTIONS = {
    "OSQP": dict(eps_abs=1e-8, eps_rel=1e-8, max_iter=20000, polishing=True),
    "CLARABEL": dict(tol_gap_abs=1e-9, tol_gap_rel=1e-9, tol_feas=1e-9),
    "SCS": dict(eps_abs=1e-8, eps_rel=1e-8, max_iters=100000),
}


class _CvxpyItemSolver:
    def __init__(self, qp: QuadraticProgram, cfg: CvxpyConfig):
        import cvxpy as cp

        self._cp = cp
        self._cfg = cfg
        self._qp = qp
        self._cache: dict[bytes, tuple] = {}
        if qp.A_values is None or np.ndim(qp.A_values) == 1:
            self._varying = np.zeros(qp.A.nnz, bool)
        else:
            av = np.asarray(qp.A_values).reshape(-1, qp.A.nnz)
            self._varying = (av != av[:1]).any(0)
        self._options = {**_DEFAULT_OPTIONS.get(cfg.solver.upper(), {}), **cfg.solver_options}
        if cfg.solver.upper() == "OSQP" and qp.num_constraints == 0:
            self._options["polishing"] = False  # no active set to polish (OSQP prints a note)

    def _build(self, l, u, P):
        cp = self._cp
        qp = self._qp
        n = qp.num_variables
        eq = np.isfinite(l) & np.isfinite(u) & (l == u)
        up = np.isfinite(u) & ~eq
        lo = np.isfinite(l) & ~eq
        key = eq.tobytes() + up.tobytes() + lo.tobytes()
        if key in self._cache and P is None:
            return self._cache[key]
        x = cp.Variable(n)
        q = cp.Parameter(n)
        Pm = sp.csc_matrix(P if P is not None else qp.P)
        objective = 0.5 * cp.quad_form(x, cp.psd_wrap(Pm)) + q @ x
        # Only the entries of A that differ between items become parameters (few: the
        # road rows); a parameter per nonzero makes DPP compilation very slow.
        varying = self._varying
        base = qp.A.copy()
        if qp.A_values is not None:
            base.data = np.where(varying, 0.0, np.asarray(qp.A_values).reshape(-1, base.nnz)[0])
        tr = qp.A.copy()
        tr.data = np.where(varying, np.arange(1, tr.nnz + 1, dtype=float), 0.0)
        blocks, cons = [], []
        for sel, kind in ((eq, "eq"), (up, "up"), (lo, "lo")):
            if not sel.any():
                continue
            expr = sp.csr_matrix(base[sel]) @ x
            blk = tr[sel].tocoo()
            keep = blk.data > 0
            row, col = blk.row[keep], blk.col[keep]
            src = blk.data[keep].astype(np.int64) - 1
            Ap = None
            if len(src):
                Ap = cp.Parameter((int(sel.sum()), n), sparsity=(row, col))
                expr = expr + Ap @ x
            bp = cp.Parameter(int(sel.sum()))
            cons.append(expr == bp if kind == "eq" else expr <= bp if kind == "up" else expr >= bp)
            blocks.append((sel, kind, row, col, src, Ap, bp))
        if not cons and self._cfg.solver.upper() == "SCS":
            cons.append(x[0] <= 1e12)  # SCS refuses a problem without constraints (m = 0)
        prob = cp.Problem(cp.Minimize(objective), cons)
        entry = (prob, x, q, blocks)
        if P is None:
            self._cache[key] = entry
        return entry

    def solve_item(self, q, l, u, A_values, P_values, x0):
        cp = self._cp
        P = None
        if P_values is not None:
            P = sp.triu(self._qp.P, format="csc")
            P.data = np.asarray(P_values, float)
            P = P + sp.triu(P, 1).T
        prob, x, qpar, blocks = self._build(l, u, P)
        a = self._qp.A.data if A_values is None else np.asarray(A_values, float)
        qpar.value = q
        for sel, kind, row, col, src, Ap, bp in blocks:
            if Ap is not None:
                Ap.value_sparse = sp.coo_matrix((a[src], (row, col)), shape=Ap.shape)
            bp.value = u[sel] if kind in ("eq", "up") else l[sel]
        if x0 is not None:
            x.value = x0
        try:
            with warnings.catch_warnings():
                # cvxpy reads its own sparse parameters through .value and warns about it
                warnings.simplefilter("ignore", RuntimeWarning)
                prob.solve(solver=self._cfg.solver.upper(), warm_start=self._cfg.warm_start,
                           **self._options)
        except cp.error.SolverError:
            return None, SolveStatus.NUMERICAL_ERROR, 0
        st = _status(prob.status)
        iters = prob.solver_stats.num_iters if prob.solver_stats is not None else 0
        return (None if x.value is None else np.array(x.value, float)), st, int(iters or 0)


class CvxpyBackend(QPBackendBase):
    name = "cvxpy"
    Config = CvxpyConfig

    def __init__(self, config: CvxpyConfig | None = None, **options):
        import cvxpy as cp

        self.config = (config or CvxpyConfig()).with_options(options)
        installed = cp.installed_solvers()
        if self.config.solver.upper() not in installed:
            raise BackendUnavailable(f"cvxpy solver {self.config.solver!r} is not installed; "
                                     f"installed: {', '.join(installed)}")

    def solve_qp(self, qp: QuadraticProgram, **kw) -> SolveResult:
        cfg = self.config.with_options(kw)
        t0 = time.perf_counter()
        res = solve_qp_batched(qp, lambda: _CvxpyItemSolver(qp, cfg), cfg.threads, self.name)
        extras = dict(res.extras, solver=cfg.solver.upper())
        return res.replace(seconds=time.perf_counter() - t0, extras=extras)
