"""A batched primal-dual interior-point QP solver for many small banded QPs, compiled.

Why not ADMM: on the constrained smoothing QP (``constrained_qp``: 320 variables, 1360
speed / acceleration / road rows) OSQP needs 800-2100 ADMM iterations per item (eps
1e-4..1e-7, measured), an interior point method 10-20. Each interior-point iteration
factors ``P + A' W A`` (W diagonal, per item); with variables ordered in time that
matrix is *banded* (bandwidth p = 9 there), so the factorization is a banded Cholesky
of n p^2 / 2 flops per item. The iterations run in a numba kernel
(:mod:`mps_opt.solvers._ipm_kernel`), one item per task, ``threads`` tasks at a time:
an item costs its own iterations only.

Algorithm (per item, Mehrotra predictor-corrector): ``l <= Ax <= u`` becomes the
one-sided rows ``u - Ax = s_u >= 0`` and ``Ax - l = s_l >= 0`` with duals z_u, z_l (a
side whose bound is infinite in an item is left out there). Newton steps on the
perturbed KKT conditions via the reduced system ``(P + A'(W_u + W_l)A) dx = rhs``, one
common step length for primal and dual (0.99 of the distance to the boundary),
centering ``sigma = (mu_aff / mu)^3``. An item stops when

    ||r_primal||_inf <= tol_feas (1 + ||finite bounds < 1e5||_inf),
    ||r_dual||_inf <= tol_feas (1 + max(||q||, ||Px||, ||A'z||)_inf),
    complementarity s'z <= tol_gap_abs + tol_gap_rel |objective|

(status OPTIMAL; the gap tolerance is tight because the smoothing objective is flat: a
1e-8 relative gap still moves positions by ~1e-4 relative), or at ``max_iter``
(MAX_ITERATIONS); a non-finite or non-positive pivot gives NUMERICAL_ERROR. There is no
infeasibility certificate: with ``retry_failed`` every item that did not end OPTIMAL is
re-solved by the ``fallback`` backend (clarabel), whose status it then gets. Items that
reached ``max_iter`` follow ``on_max_iterations``: ``fallback`` (re-solved like the
others) or ``use`` (the last iterate is returned with status MAX_ITERATIONS; the
caller's policy applies). Every re-solve is counted in the result's
``extras["resolved"]`` as ``"<status>-><fallback>"`` (e.g.
``"max_iterations->clarabel"``), so a run reports the interior point's unfinished
solves even when the fallback then solved them.

Patterns with a band wider than ``max_bandwidth`` (in the given variable order) are
handed to the ``fallback`` backend whole.
"""

from __future__ import annotations

import time
from collections import Counter
from typing import Literal

import numpy as np

from mps_opt.problems import QuadraticProgram, SolveResult, SolveStatus
from mps_opt.solvers._qp import (FallbackQPBackend, batch_items, kernel_pattern, qp_result,
                                 start_items)
from mps_opt.solvers.registry import SolverConfig


class BatchedIpmConfig(SolverConfig):
    name: str = "batched_ipm"
    tol_feas: float = 1e-8  # primal / dual residual relative to the data (and P x, A'z)
    tol_gap_abs: float = 1e-10
    tol_gap_rel: float = 1e-11
    max_iter: int = 60
    threads: int = 2  # items solved at once (numba threads)
    max_bandwidth: int = 48
    fallback: str = "clarabel"  # backend for patterns with a wider band
    retry_failed: bool = True  # items that end without OPTIMAL are re-solved by fallback
    # items at max_iter: re-solved by the fallback, or their last iterate returned as is
    on_max_iterations: Literal["fallback", "use"] = "fallback"
    min_batch: int = 0  # smaller batches go to the fallback whole (per-pass overhead)
    regularization: float = 1e-12  # added to the diagonal (relative to P's largest entry)
    refinement: int = 0  # iterative-refinement rounds of each Newton solve


_STATUS = [SolveStatus.OPTIMAL, SolveStatus.MAX_ITERATIONS, SolveStatus.NUMERICAL_ERROR]


class BatchedIpmBackend(FallbackQPBackend):
    """Batched interior point on banded QPs (see the module docstring)."""

    name = "batched_ipm"
    Config = BatchedIpmConfig

    def __init__(self, config: BatchedIpmConfig | None = None, **options):
        self.config = (config or BatchedIpmConfig()).with_options(options)

    def solve_qp(self, qp: QuadraticProgram, **kw) -> SolveResult:
        cfg = self.config.with_options(kw)
        t0 = time.perf_counter()
        n = qp.num_variables
        batch, B, item, q, l, u, Av, Pv, finite = batch_items(qp)
        pat, Av = kernel_pattern(qp, Av)
        if pat.bandwidth > cfg.max_bandwidth or (0 < B < cfg.min_batch and cfg.fallback):
            return self._whole_to_fallback(
                qp, f"bandwidth {pat.bandwidth} > max_bandwidth {cfg.max_bandwidth}", cfg, t0)
        x, statuses, iters, todo = start_items(qp, batch, B, finite, item)
        resolve_max = cfg.on_max_iterations == "fallback"
        if len(todo):
            from mps_opt.compiled import kernel_threads
            from mps_opt.solvers._ipm_kernel import solve_batch

            code = np.zeros(B, np.int64)
            its = np.zeros(B, np.int64)
            av = Av if Av is not None else np.zeros((B, 0))
            with kernel_threads(cfg.threads), np.errstate(all="ignore"):
                solve_batch(todo.astype(np.int64), q, l, u, av, x, pat.bands(Pv),
                            pat.bandwidth, pat.indptr, pat.cols, pat.const, pat.slot,
                            cfg.tol_feas, cfg.tol_gap_abs, cfg.tol_gap_rel, cfg.max_iter,
                            cfg.regularization, cfg.refinement, code, its)
            iters[todo] = its[todo]
            for b in todo:
                statuses[b] = _STATUS[code[b]]
        bad = ~np.isfinite(x).all(1)
        x[bad] = 0.0 if qp.initial is None else item(qp.initial, n)[bad]
        retry = [b for b in todo if statuses[b] != SolveStatus.OPTIMAL and
                 (resolve_max or statuses[b] != SolveStatus.MAX_ITERATIONS)]
        resolved: Counter = Counter()
        if retry and cfg.retry_failed and self._fallback_backend() is not None:
            # the few items the interior point did not finish go to the fallback backend
            resolved = self._resolve_items(qp, np.array(retry), batch, cfg, x, statuses,
                                           iters)
        return qp_result(qp, x, statuses, iters, todo, batch, t0, self.name,
                         bandwidth=pat.bandwidth, resolved=dict(resolved))
