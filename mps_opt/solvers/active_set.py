"""A batched dual active-set QP solver (Goldfarb-Idnani), compiled, for many small QPs
that share P.

Made for the QPs of ``constrained_qp``: every trajectory of a call has the same Hessian
(the two_step smoothing, n = 4F variables), the same constraint pattern, constant values
in most rows (speed and acceleration polygons) and only a few active rows at the
optimum. An interior point pays for every row in every iteration; a dual active set
starts at the unconstrained optimum and only pays for the rows that bind.

Algorithm (per item; :mod:`mps_opt.solvers._active_set_kernel` has the steps): the
dual method of Goldfarb and Idnani on the one-sided rows ``g_i . x <= h_i`` (finite
upper bounds: g = a, h = u; finite lower bounds: g = -a, h = -l; an equality row is its
two sides) and the shared ``C = P^-1`` (dense, from P's banded Cholesky factor; the
entries of ``G_W C G_W'`` are read from it, and the primal point is a banded solve). It
adds the most violated row, takes partial steps that drop the rows whose multiplier
reaches zero, and keeps the KKT stationarity and the dual signs at every step; it ends
at the optimum or with a proof of infeasibility. The answer is then *verified* on the
KKT conditions of the original QP at x formed from the final multipliers:

    primal   max(G x - h) <= tol_feas (1 + ||finite |h| < 1e5||_inf),
    dual     lambda >= -tol_dual (1 + ||lambda||_inf),
    stationarity  ||P x + q + G' lambda||_inf <= tol_dual (1 + max(||q||, ||Px||, ||G' lambda||)_inf)

(complementarity holds by construction). The multipliers of verified items are reported
in ``extras["dual"]`` [B..., m] in OSQP's sign (``y > 0``: the upper side of a row is
active, ``y < 0`` its lower side, 0 elsewhere and for items not verified).

Dual warm start (``initial_dual``, the same sign): an item starts at the active set of
the rows with a nonzero ``y0`` (in row order, a side linearly dependent on the ones
before it left out) with the multipliers of the equality-constrained optimum on that set,
not y0's values, so the start is a point of the method whatever y0 was; where one of
those multipliers is negative (y0 is not the answer of a QP on a subset of these rows:
the set is not dual feasible) the item starts cold. The multipliers of a relaxation (the
same P, q and rows, fewer of them) are such a point, and the method then only adds what
the new rows change (constrained_qp's re-solves: ~1 step instead of ~20 on the test
scene). The optimum is the same; the path and so the last digits are not.

Verified items get OPTIMAL; items that need
more than ``max_iter`` steps get MAX_ITERATIONS, items whose set would exceed
``max_active`` rows or that fail the check NUMERICAL_ERROR, proven infeasible ones
INFEASIBLE. With ``retry_failed`` all of these are re-solved by the ``fallback``
backend (clarabel), whose status they then get, and each re-solve is counted in
``extras["resolved"]`` as ``"<status>-><fallback>"`` (as batched_ipm does).

Items run in a numba kernel, ``threads`` at a time, each on its own (a step costs
O(|W|^2 + n p + nnz(A)), p the band of P). Where every item has the same A (the
relaxed pass of ``constrained_qp``: acceleration rows only) and m <= ``shared_rows``,
the batch shares ``H = A C A'`` [m, m] (computed once and kept for the next call with
the same A and P): the entries of ``G_W C G_W'`` are H's, and A x after a step is
``A x0 - H_W lambda_W``, O(m |W|) in vector loops instead of a banded solve and a sparse
product, which on these sizes are bound by latency (the benchmark log,
experiments/results/benchmark_log.md, has the measured effect). x
itself is formed once, exactly, for the KKT check. ``extras["shared_h"]`` says whether a batch used it.

Not handled here (the whole call goes to the fallback, its backend reported as
``active_set-><fallback>``): per-item P values, a P that is not positive definite or a
band of P wider than ``max_bandwidth`` (in the given variable order).
"""

from __future__ import annotations

import time
from collections import Counter

import numpy as np

from mps_opt.problems import QuadraticProgram, SolveResult, SolveStatus
from mps_opt.solvers._qp import (FallbackQPBackend, batch_items, kernel_pattern, qp_result,
                                 start_items)
from mps_opt.solvers.registry import SolverConfig


class ActiveSetConfig(SolverConfig):
    name: str = "active_set"
    max_iter: int = 1000  # steps (a row added or dropped) per item
    max_active: int = 320  # rows in one active set
    dependence: float = 1e-10  # a row whose g C g' left after W is below this share of
    # its own is linearly dependent on W (it cannot be added: a dual step instead)
    tol_feas: float = 1e-9  # primal residual relative to (1 + the finite bounds)
    tol_dual: float = 1e-9  # dual sign and stationarity, relative (see the module docstring)
    shared_rows: int = 2000  # batches with one A of at most this many rows use H = A C A'
    max_bandwidth: int = 64  # of P (the unconstrained optimum by a banded solve)
    threads: int = 2  # items solved at once (numba threads)
    fallback: str = "clarabel"
    retry_failed: bool = True  # items without a verified optimum are re-solved by fallback


_INVERSES: dict = {}  # P^-1 by the bytes of P's band factor (every call of a run shares P)


def _inverse(Lb: np.ndarray, p: int, n: int) -> np.ndarray:
    """[n, n] C = P^-1 from the band factor Lb of P (banded solves of the unit vectors),
    kept for the next call with the same P."""
    key = (n, p, Lb.tobytes())
    C = _INVERSES.get(key)
    if C is None:
        from mps_opt.solvers._ipm_kernel import _band_solve

        C = np.eye(n)
        for i in range(n):
            _band_solve(Lb, p, n, C[i])
        C = np.ascontiguousarray(0.5 * (C + C.T))
        if len(_INVERSES) > 8:
            _INVERSES.clear()
        _INVERSES[key] = C
    return C


_SHARED: dict = {}  # H = A C A' by the bytes of A's pattern and values and of P's factor


def _shared_h(qp: QuadraticProgram, pat, C: np.ndarray, Lb: np.ndarray, cfg) -> np.ndarray:
    """[m, m] H = A C A' where every item has the same A (then the kernel reads M_W's
    entries and A x from it), kept for the next call with the same A and P; [0, 0] where
    m exceeds ``shared_rows``."""
    import scipy.sparse as sp

    m = qp.num_constraints
    if m > cfg.shared_rows:
        return np.zeros((0, 0))
    key = (pat.indptr.tobytes(), pat.cols.tobytes(), pat.const.tobytes(), Lb.tobytes())
    H = _SHARED.get(key)
    if H is None:
        A = sp.csr_matrix((pat.const, pat.cols, pat.indptr), shape=(m, qp.num_variables))
        AC = np.asarray(A @ C)
        H = np.ascontiguousarray(A @ AC.T)
        H = 0.5 * (H + H.T)
        if len(_SHARED) > 4:
            _SHARED.clear()
        _SHARED[key] = H
    return H


_STATUS = [SolveStatus.OPTIMAL, SolveStatus.MAX_ITERATIONS, SolveStatus.NUMERICAL_ERROR,
           SolveStatus.INFEASIBLE]


class ActiveSetBackend(FallbackQPBackend):
    """Batched dual active set on QPs with a shared P (see the module docstring)."""

    name = "active_set"
    Config = ActiveSetConfig

    def __init__(self, config: ActiveSetConfig | None = None, **options):
        self.config = (config or ActiveSetConfig()).with_options(options)

    def _unsupported(self, qp: QuadraticProgram, why: str, cfg, t0: float) -> SolveResult:
        return self._whole_to_fallback(qp, why, cfg, t0, extras={"unsupported": why})

    def solve_qp(self, qp: QuadraticProgram, **kw) -> SolveResult:
        cfg = self.config.with_options(kw) if kw else self.config
        t0 = time.perf_counter()
        if qp.P_values is not None:
            return self._unsupported(qp, "per-item P values", cfg, t0)
        n = qp.num_variables
        batch, B, item, q, l, u, Av, _, finite = batch_items(qp)
        pat, Av = kernel_pattern(qp, Av)
        if pat.p_bandwidth > cfg.max_bandwidth:
            return self._unsupported(qp, f"band of P {pat.p_bandwidth} > max_bandwidth", cfg, t0)
        x, statuses, iters, todo = start_items(qp, batch, B, finite, item)
        shared = False
        dual = None
        if len(todo):
            from mps_opt.compiled import kernel_threads
            from mps_opt.solvers._active_set_kernel import solve_batch
            from mps_opt.solvers._ipm_kernel import _band_cholesky

            Pb = pat.P_own_band
            Lb = Pb.copy()
            if not _band_cholesky(Lb, pat.p_bandwidth, n):
                return self._unsupported(qp, "P is not positive definite", cfg, t0)
            C = _inverse(Lb, pat.p_bandwidth, n)
            H = _shared_h(qp, pat, C, Lb, cfg) if Av is None else np.zeros((0, 0))
            shared = H.size > 0
            code = np.zeros(B, np.int64)
            its = np.zeros(B, np.int64)
            av = Av if Av is not None else np.zeros((B, 0))
            y0 = np.zeros((B, 0)) if qp.initial_dual is None else np.ascontiguousarray(
                item(np.asarray(qp.initial_dual, float), qp.num_constraints))
            dual = np.zeros((B, qp.num_constraints))
            # A's row pointers and column indices unsigned: numba then indexes with them
            # without the negative-index wraparound, which costs a shift, a mask and an add
            # per sparse read (the same answers, bit for bit)
            indptr, cols = pat.indptr.astype(np.uint64), pat.cols.astype(np.uint64)
            with kernel_threads(cfg.threads), np.errstate(all="ignore"):
                solve_batch(todo.astype(np.int64), q, l, u, av, y0, x, dual, C, H, Pb, Lb,
                            pat.p_bandwidth, indptr, cols, pat.const, pat.slot, cfg.tol_feas,
                            cfg.tol_dual, cfg.dependence, cfg.max_iter, cfg.max_active, code,
                            its)
            iters[todo] = its[todo]
            for b in todo:
                statuses[b] = _STATUS[code[b]]
        retry = np.array([b for b in todo if statuses[b] != SolveStatus.OPTIMAL], np.int64)
        resolved: Counter = Counter()
        if len(retry) and cfg.retry_failed and self._fallback_backend() is not None:
            # the items the active set did not verify go to the fallback backend
            resolved = self._resolve_items(qp, retry, batch, cfg, x, statuses, iters)
        extras = {} if dual is None else {"dual": dual.reshape(batch + (qp.num_constraints,))}
        return qp_result(qp, x, statuses, iters, todo, batch, t0, self.name,
                         resolved=dict(resolved), shared_h=shared, **extras)
