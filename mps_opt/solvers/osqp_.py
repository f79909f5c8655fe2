"""OSQP through its own API (OSQP 1.x): set up once per sparsity pattern, update vectors
(and matrix values) per item, warm start from the previous item or the given initial point.

Pinned settings (OSQP 1.x defaults cost speed and reproducibility): ``check_termination``
(checking every iteration costs a residual computation each time) and
``adaptive_rho_interval`` (the default 0 picks the interval from measured set-up time, so
two runs of the same problem can take different iterations). Polishing is switched off
for problems without constraints (there is no active set to polish, and OSQP prints a
message for each such solve). OSQP releases the GIL while solving, so ``threads`` > 1
splits the batch over a thread pool with one solver object per thread.

:meth:`OsqpBackend.session` keeps one solver object across calls for a sequence of
related QPs (the rounds of an SCP): a QP with the sparsity pattern of the previous one is
an ``update`` of the vectors and matrix values, warm started from the given initial x
and the previous duals, instead of a new set-up (no new symbolic factorization, and the
adapted rho and the duals carry over). A QP of a new pattern is set up with the rho the
previous one adapted to, and ``QuadraticProgram.initial_dual`` warm-starts its duals.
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


def _set_up(solver, P, q, A, l, u, settings: dict) -> None:
    """``solver.setup(P, q, A, l, u, **settings)`` of OSQP 1.1's interface (pinned in
    pyproject.toml), less two costs that a sequence of small set-ups pays each time
    (on the bundled scene's SCP QPs 0.6 ms and more of a 3 ms set-up):
    - its check that P has no entries below the diagonal, a COO round trip of P; P here
      is an upper triangle already (``upper_triangle``);
    - its ``update_rho`` after a set-up given a rho, which factorizes the KKT matrix a
      second time, with the rho the first factorization used already.
    The same solver object results: the data, settings and derivative cache of
    ``setup``. Bounds are clipped to OSQP's infinity as there."""
    inf = solver.constant("OSQP_INFTY")
    m, n = A.shape[0], P.shape[0]
    for M in (P, A):
        if not M.has_sorted_indices:
            M.sort_indices()
    l, u = np.maximum(l, -inf), np.minimum(u, inf)
    solver._derivative_cache.update({"P": P, "q": q, "A": A, "l": l, "u": u})
    solver.m, solver.n = m, n
    ext = solver.ext
    solver.settings = ext.OSQPSettings()
    ext.osqp_set_default_settings(solver.settings)
    solver.update_settings(**settings)  # before the solver exists: settings fields only
    # float64 matrices go in as they are (``astype`` copied each one, and OSQP copies
    # what it is given into its own workspace)
    f64 = lambda M: M if M.dtype == np.float64 else M.astype(np.float64)  # noqa: E731
    solver._solver = solver.raises_error(
        ext.OSQPSolver, ext.CSC(f64(P)), q.astype(np.float64), ext.CSC(f64(A)),
        l.astype(np.float64), u.astype(np.float64), m, n, solver.settings)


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
        self._pending_A = self._pending_P = None  # values of a retargeted QP (see retarget)
        self._P_from, self._P_upper = qp.P, self._P

    def same_pattern(self, qp: QuadraticProgram) -> bool:
        """Whether ``qp`` (unbatched, sparse P and A) has the sparsity pattern this solver
        was set up with: then it can be solved by an update of the values."""
        if qp.P.shape != self._P.shape or qp.A.shape != self._A.shape:
            return False
        if not (np.array_equal(qp.A.indptr, self._A.indptr)
                and np.array_equal(qp.A.indices, self._A.indices)):
            return False
        U = self._upper(qp.P)
        return np.array_equal(U.indptr, self._P.indptr) and np.array_equal(U.indices, self._P.indices)

    def _upper(self, P):
        # the SCP rounds of a component mostly repeat its Hessian: comparing the arrays
        # costs less than forming the upper triangle again
        F = self._P_from
        if not (P.shape == F.shape and P.nnz == F.nnz and np.array_equal(P.indptr, F.indptr)
                and np.array_equal(P.indices, F.indices) and np.array_equal(P.data, F.data)):
            self._P_from, self._P_upper = P, upper_triangle(P)
        return self._P_upper

    def retarget(self, qp: QuadraticProgram) -> None:
        """Make the next ``solve_item`` solve ``qp`` (same pattern, see same_pattern):
        its matrix values are sent with the next update where they differ from the
        current ones."""
        U = self._upper(qp.P)
        self._pending_P = None if np.array_equal(U.data, self._P.data) else U.data
        self._pending_A = None if np.array_equal(qp.A.data, self._A.data) else qp.A.data
        self._P = U if self._pending_P is not None else self._P
        self._A = qp.A if self._pending_A is not None else self._A

    duals = True  # takes y0, leaves last_dual (mps_opt.solvers._qp.ItemSolver)

    def rho(self) -> float | None:
        """The ADMM step size rho the solver object has now (adapted during its solves);
        None before the first solve."""
        return None if self._solver is None else float(self._solver._solver.get_settings().rho)

    def solve_item(self, q, l, u, A_values, P_values, x0, y0=None):
        if self._solver is None:
            P, A = self._P, self._A
            if P_values is not None:
                P = P.copy(); P.data = np.asarray(P_values, float)
            if A_values is not None:
                A = A.copy(); A.data = np.asarray(A_values, float)
            solver = self._osqp.OSQP(algebra=_algebra())
            _set_up(solver, P, q, A, l, u, self._settings)
            self._solver = solver
        else:
            kw = dict(q=q)
            if self._m:
                kw.update(l=l, u=u)
            if A_values is None:
                A_values = self._pending_A
            if P_values is None:
                P_values = self._pending_P
            if A_values is not None:
                kw["Ax"] = np.asarray(A_values, float)
            if P_values is not None:
                kw["Px"] = np.asarray(P_values, float)
            self._solver.update(**kw)
        self._pending_A = self._pending_P = None
        if x0 is not None or y0 is not None:
            # OSQP's warm_start sets only what it is given: without y0 the duals stay
            # those of the previous solve (zeros after a set-up)
            self._solver.warm_start(x=x0, y=y0)
        res = self._solver.solve(raise_error=False)
        self.last_dual = np.array(res.y, dtype=float)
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

    def session(self, **kw) -> "OsqpSession":
        """A solver for a sequence of related unbatched QPs (options as for ``solve``):
        see :class:`OsqpSession`."""
        return OsqpSession(self.config.with_options(kw))


class OsqpSession:
    """Solves a sequence of unbatched QPs with one OSQP object while their sparsity
    pattern stays the same (``update`` of q, l, u and the changed matrix values, warm
    started from ``qp.initial`` and the previous duals, or ``qp.initial_dual`` where
    given); a QP of another pattern gets a new set-up, with the rho that the previous
    solve adapted to and ``qp.initial_dual`` (the caller maps the previous duals onto
    the new rows: only it knows which rows are the same constraint). A failed solve
    drops the object (its iterates are no warm start). Not shared between threads.
    ``reused``: the solves that were updates. The multipliers of each solve are in the
    result's ``extras["dual"]``."""

    name = "osqp"

    def __init__(self, cfg: OsqpConfig):
        self.config = cfg
        self._item: _OsqpItemSolver | None = None
        self.reused = 0

    def solve(self, qp: QuadraticProgram) -> SolveResult:
        t0 = time.perf_counter()
        if qp.batch_shape:
            raise ValueError("OsqpSession solves unbatched QPs; got batch shape "
                             f"{qp.batch_shape}")
        item = self._item
        reuse = item is not None and item.same_pattern(qp)
        if reuse:
            item.retarget(qp)
        else:
            # a new pattern (rows came or went): start from the rho that the previous
            # QP's solve adapted to, where there was one, not from the configured one
            rho = None if item is None else item.rho()
            item = _OsqpItemSolver(qp, self.config if rho is None
                                   else self.config.with_options({"rho": rho}))
        res = solve_qp_batched(qp, lambda: item, 1, self.name)
        self._item = item if res.status.ok else None
        self.reused += int(reuse)
        return res.replace(seconds=time.perf_counter() - t0,
                           extras={**res.extras, "reused": reuse})
