"""Shared plumbing of the QP backends (osqp, clarabel, cvxpy).

Each backend solves one item of a :class:`~mps_opt.problems.QuadraticProgram` at a time
through an object set up once per sparsity pattern; this module loops over the batch
(optionally over a thread pool: OSQP and Clarabel release the GIL while solving),
assembles the :class:`SolveResult` and lowers a :class:`SmoothingProblem` to a QP and
back. Failed items never raise: they get a status, and for smoothing problems the
unrefined anchors as the solution (velocities by finite differences). The compiled
batched backends (active_set, batched_ipm) share :class:`KernelPattern`: A in CSR order
with its per-item entries apart, and P as a band.
"""

from __future__ import annotations

import threading
import time
from collections import Counter
from concurrent.futures import ThreadPoolExecutor
from typing import Callable, NamedTuple, Protocol

import numpy as np
import scipy.sparse as sp

from mps_opt.lowering import smoothing_to_qp
from mps_opt.problems import (ProblemClass, QuadraticProgram, SmoothingProblem, SolveResult,
                              SolveStatus)

# The order in which item statuses decide the status of the whole call (worst first).
_SEVERITY = [SolveStatus.INVALID_INPUT, SolveStatus.NUMERICAL_ERROR, SolveStatus.INFEASIBLE,
             SolveStatus.TIME_LIMIT, SolveStatus.MAX_ITERATIONS,
             SolveStatus.OPTIMAL_INACCURATE, SolveStatus.OPTIMAL, SolveStatus.SKIPPED]


def overall_status(statuses) -> SolveStatus:
    present = set(statuses)
    if not present:
        return SolveStatus.SKIPPED
    for s in _SEVERITY:
        if s in present:
            return s
    return SolveStatus.NUMERICAL_ERROR


class ItemSolver(Protocol):
    """Solves items of one pattern. Created per thread (solver objects are stateful).

    One that sets ``duals = True`` also takes ``y0`` (the item's ``initial_dual``, or
    None) and leaves the multipliers of its last solve in ``last_dual`` [m]."""

    def solve_item(self, q, l, u, A_values, P_values, x0) -> tuple[np.ndarray | None, SolveStatus, int]: ...


def solve_qp_batched(qp: QuadraticProgram, make_solver: Callable[[], ItemSolver],
                     threads: int, backend: str) -> SolveResult:
    """Solve every valid item of ``qp``; [B..., n] x (or the reshaped variables)."""
    start = time.perf_counter()
    batch = qp.batch_shape
    B = int(np.prod(batch)) if batch else 1
    n = qp.num_variables
    valid = np.ones(B, bool) if qp.valid is None else np.broadcast_to(qp.valid, batch).reshape(-1).copy()
    finite = np.ones(B, bool)
    for name in ("q", "A_values", "P_values"):
        a = getattr(qp, name)
        if a is not None and np.ndim(a) > 1:
            finite &= np.isfinite(np.broadcast_to(a, batch + a.shape[-1:])).reshape(
                B, a.shape[-1]).all(1)
        elif a is not None:
            finite &= bool(np.isfinite(a).all())
    for name in ("l", "u"):  # bounds may be infinite, never NaN
        a = getattr(qp, name)
        nan = np.isnan(np.broadcast_to(a, batch + a.shape[-1:])).reshape(B, a.shape[-1]).any(1) \
            if a.ndim > 1 else np.full(B, bool(np.isnan(a).any()))
        finite &= ~nan
    x = np.zeros((B, n))
    if qp.initial is not None:
        x[:] = np.broadcast_to(qp.initial, batch + (n,)).reshape(B, n)
    statuses = np.empty(B, dtype=object)  # np.full would turn the str enum into text
    statuses[:] = [SolveStatus.SKIPPED] * B
    for b in np.flatnonzero(valid & ~finite):
        statuses[b] = SolveStatus.INVALID_INPUT
    iters = np.zeros(B, int)
    todo = np.flatnonzero(valid & finite)
    duals: list = []  # [B, m] multipliers, where the backend reports them (ItemSolver)
    lock = threading.Lock()  # chunks may run on threads: one array for all of them

    def run_chunk(idx: np.ndarray) -> None:
        if len(idx) == 0:
            return
        solver = make_solver()
        with_duals = getattr(solver, "duals", False)
        if with_duals:
            with lock:
                if not duals:
                    duals.append(np.zeros((B, qp.num_constraints)))
        prev = None
        for b in idx:
            x0 = qp.item("initial", b) if qp.initial is not None else prev
            kw = {"y0": qp.item("initial_dual", b)} if with_duals else {}
            try:
                xb, st, it = solver.solve_item(qp.item("q", b), qp.item("l", b), qp.item("u", b),
                                               qp.item("A_values", b), qp.item("P_values", b), x0,
                                               **kw)
            except Exception:  # noqa: BLE001 - a backend failure is a status, never a crash
                xb, st, it = None, SolveStatus.NUMERICAL_ERROR, 0
            if xb is not None and np.isfinite(xb).all():
                x[b] = xb
                prev = xb
                if with_duals:
                    duals[0][b] = solver.last_dual
            elif st.ok:
                st = SolveStatus.NUMERICAL_ERROR
            statuses[b] = st
            iters[b] = it

    threads = max(1, min(int(threads), len(todo)))
    if threads > 1:
        with ThreadPoolExecutor(threads) as pool:
            list(pool.map(run_chunk, np.array_split(todo, threads)))
    else:
        run_chunk(todo)  # returns at once where no item is to be solved

    extras = {"dual": duals[0].reshape(batch + (qp.num_constraints,))} if duals else {}
    return qp_result(qp, x, statuses, iters, todo, batch, start, backend, **extras)


def qp_result(qp, x: np.ndarray, statuses, iters: np.ndarray, todo: np.ndarray,
              batch: tuple, start: float, backend: str, **extras) -> SolveResult:
    """The SolveResult of a batch of QP items: x [B, n] solved variables, per-item
    statuses and iterations, ``todo`` the items that were solved. Maps the variables back
    to ``qp.variable_shape`` (+ ``qp.offset``) where the lowering set them."""
    B, n = x.shape
    statuses = np.array([SolveStatus(s) for s in statuses] + [None], dtype=object)[:-1]
    extras = {"status_counts": dict(Counter(s.value for s in statuses)),
              "mean_iterations": float(iters[todo].sum()) / len(todo) if len(todo) else 0.0,
              **extras}  # the mean (integer sums are exact), without numpy's mean
    solution = x.reshape(batch + (n,))
    if qp.variable_shape is not None:
        k = int(np.prod(qp.variable_shape))
        extras["x"] = solution
        solution = solution[..., :k].reshape(batch + tuple(qp.variable_shape))
        if qp.offset is not None:
            solution = solution + qp.offset
    return SolveResult(solution=solution, status=overall_status(statuses[todo]) if len(todo)
                       else overall_status(statuses), iterations=int(iters.max()) if B else 0,
                       seconds=time.perf_counter() - start, backend=backend,
                       statuses=statuses.reshape(batch), extras=extras)


def upper_triangle(P) -> sp.csc_matrix:
    """The upper triangle (diagonal included) of a CSC matrix with sorted indices, as CSC
    with sorted indices: what ``sp.triu(P, format="csc")`` gives (same entries in the same
    order, explicit zeros kept), by filtering P's arrays instead of a COO round trip."""
    n = P.shape[1]
    col = np.repeat(np.arange(n), np.diff(P.indptr))
    keep = P.indices <= col
    indptr = np.zeros(n + 1, P.indptr.dtype)
    np.cumsum(np.bincount(col[keep], minlength=n), out=indptr[1:])
    U = sp.csc_matrix((P.data[keep], P.indices[keep], indptr), shape=P.shape)
    U.has_sorted_indices = True
    return U


def anchor_states(anchors: np.ndarray, current: np.ndarray, dt: float) -> np.ndarray:
    """[B..., F, 4] states that follow the anchors, velocities by backward differences
    (the fallback of a failed smoothing solve)."""
    prev = np.concatenate([current[..., None, :2], anchors[..., :-1, :]], axis=-2)
    return np.concatenate([anchors, (anchors - prev) / dt], axis=-1)


def solve_smoothing_via_qp(problem: SmoothingProblem, solve_qp: Callable[[QuadraticProgram], SolveResult]) -> SolveResult:
    """Lower a smoothing problem, solve it as a QP, replace failed items by the anchors."""
    start = time.perf_counter()
    anchors = np.asarray(problem.anchors, float)
    current = np.asarray(problem.current, float)
    goals = np.asarray(problem.goals, float)
    batch = problem.batch_shape
    finite = (np.isfinite(anchors).all((-1, -2)) & np.isfinite(goals).all(-1)
              & np.isfinite(current).all(-1))
    valid = finite if problem.valid is None else finite & np.asarray(problem.valid, bool)
    safe = SmoothingProblem(anchors=np.where(finite[..., None, None], anchors, 0.0),
                            goals=np.where(finite[..., None], goals, 0.0),
                            current=np.where(finite[..., None], current, 0.0),
                            weights=problem.weights, valid=valid, initial=problem.initial)
    res = solve_qp(smoothing_to_qp(safe))
    statuses = np.array([SolveStatus(s) for s in np.asarray(res.statuses).reshape(-1)] + [None],
                        dtype=object)[:-1].reshape(batch)
    asked = ~finite & (True if problem.valid is None else np.asarray(problem.valid, bool))
    for b in zip(*np.nonzero(np.broadcast_to(asked, batch))):
        statuses[b] = SolveStatus.INVALID_INPUT
    bad = np.vectorize(lambda s: not s.ok, otypes=[bool])(statuses) if statuses.size else \
        np.zeros(batch, bool)
    fallback = anchor_states(anchors, current, problem.weights.dt)
    solution = np.where(bad[..., None, None], fallback, res.solution)
    if problem.initial is not None:  # items not asked for are returned as given
        skip = ~np.asarray(valid if problem.valid is None else problem.valid, bool)
        solution = np.where(skip[..., None, None], problem.initial, solution)
    extras = dict(res.extras)
    extras.pop("x", None)
    extras["fallbacks"] = int(bad.sum())
    extras["status_counts"] = dict(Counter(s.value for s in statuses.reshape(-1)))
    wanted = np.ones(batch, bool) if problem.valid is None else np.asarray(problem.valid, bool)
    todo = statuses[np.broadcast_to(wanted, batch)] if statuses.size else []
    return res.replace(solution=solution, statuses=statuses, extras=extras,
                       status=overall_status(list(todo)) if len(todo) else SolveStatus.SKIPPED,
                       seconds=time.perf_counter() - start)


class QPBackendBase:
    """Dispatch on the problem type; subclasses implement ``solve_qp``."""

    name = "qp"
    problem_classes = frozenset({ProblemClass.LEAST_SQUARES, ProblemClass.QP})

    def solve(self, problem, **kw) -> SolveResult:
        if isinstance(problem, SmoothingProblem):
            return solve_smoothing_via_qp(problem, lambda qp: self.solve_qp(qp, **kw))
        if isinstance(problem, QuadraticProgram):
            return self.solve_qp(problem, **kw)
        from mps_opt.errors import BackendUnavailable

        raise BackendUnavailable(f"backend {self.name!r} cannot solve a "
                                 f"{type(problem).__name__}; it solves least squares and QPs")

    def solve_qp(self, qp: QuadraticProgram, **kw) -> SolveResult:  # pragma: no cover
        raise NotImplementedError


def item_view(batch: tuple, B: int) -> Callable:
    """``item(a, k)``: a per-item or shared array of a batch of shape ``batch`` (B items)
    as a contiguous [B, k] array; None stays None."""
    def item(a, k):
        if a is None:
            return None
        return np.ascontiguousarray(np.broadcast_to(a, batch + a.shape[-1:]).reshape(B, k))

    return item


class BatchItems(NamedTuple):
    """The per-item arrays of a QP batch of B items (shape ``batch``), flattened to
    contiguous [B, k] once per call: q [B, n], l, u [B, m], Av [B, nnz(A)] and Pv
    [B, nnz(triu P)] (None when not given); finite [B] the items whose data are finite
    (NaN bounds count as not finite; infinite bounds are allowed); item the view of
    :func:`item_view` for further per-item arrays."""

    batch: tuple
    B: int
    item: Callable
    q: np.ndarray
    l: np.ndarray
    u: np.ndarray
    Av: np.ndarray | None
    Pv: np.ndarray | None
    finite: np.ndarray


def batch_items(qp: QuadraticProgram) -> BatchItems:
    """:class:`BatchItems` of ``qp``."""
    batch = qp.batch_shape
    B = int(np.prod(batch)) if batch else 1
    n, m = qp.num_variables, qp.num_constraints
    item = item_view(batch, B)
    q, l, u = item(qp.q, n), item(qp.l, m), item(qp.u, m)
    Av = None if qp.A_values is None else item(np.asarray(qp.A_values, float), qp.A.nnz)
    Pv = None if qp.P_values is None else item(np.asarray(qp.P_values, float),
                                               np.shape(qp.P_values)[-1])
    finite = np.isfinite(q).all(1) & ~np.isnan(l).any(1) & ~np.isnan(u).any(1)
    for a in (Av, Pv):
        if a is not None:
            finite &= np.isfinite(a).all(1)
    return BatchItems(batch, B, item, q, l, u, Av, Pv, finite)


def start_items(qp: QuadraticProgram, batch: tuple, B: int, finite: np.ndarray, item):
    """(x [B, n] the initial point or 0, statuses [B] SKIPPED / INVALID_INPUT, iters [B],
    todo: the valid items with finite data ``finite`` [B])."""
    n = qp.num_variables
    valid = np.ones(B, bool) if qp.valid is None else \
        np.broadcast_to(qp.valid, batch).reshape(-1).copy()
    x = np.zeros((B, n))
    if qp.initial is not None:
        x[:] = item(np.asarray(qp.initial, float), n)
    statuses = np.empty(B, dtype=object)
    statuses[:] = [SolveStatus.SKIPPED] * B
    for b in np.flatnonzero(valid & ~finite):
        statuses[b] = SolveStatus.INVALID_INPUT
    return x, statuses, np.zeros(B, int), np.flatnonzero(valid & finite)


def qp_items(qp: QuadraticProgram, rows: np.ndarray, batch) -> QuadraticProgram:
    """The sub-problem of the flat items ``rows`` (per-item arrays sliced, the rest
    shared; offsets dropped: the caller reads the raw x)."""
    import dataclasses

    B = int(np.prod(batch)) if batch else 1

    def cut(a):
        if a is None:
            return None
        a = np.asarray(a)
        if a.ndim <= 1:
            return a
        return np.broadcast_to(a, batch + a.shape[len(batch):]).reshape((B,) + a.shape[len(batch):])[rows]

    return dataclasses.replace(qp, q=np.broadcast_to(qp.q, batch + qp.q.shape[-1:]).reshape(B, -1)[rows],
                               l=np.broadcast_to(qp.l, batch + qp.l.shape[-1:]).reshape(B, -1)[rows],
                               u=np.broadcast_to(qp.u, batch + qp.u.shape[-1:]).reshape(B, -1)[rows],
                               A_values=cut(qp.A_values), P_values=cut(qp.P_values),
                               initial=cut(qp.initial), initial_dual=cut(qp.initial_dual),
                               valid=None, variable_shape=None,
                               offset=None, constant=None)


class FallbackQPBackend(QPBackendBase):
    """A batched QP backend that hands what it cannot do to another backend
    (``config.fallback``, e.g. clarabel): whole calls it does not support, and the items
    it did not finish or verify (counted as ``"<status>-><fallback>"``)."""

    _fallback = None  # the constructed fallback; False once known not to be installed

    def _fallback_backend(self):
        """The fallback backend, or None when it is not installed (then unsupported
        calls are refused and unfinished items keep their status)."""
        if self._fallback is None and self.config.fallback:
            from mps_opt.errors import BackendUnavailable
            from mps_opt.solvers.registry import get_backend

            try:
                self._fallback = get_backend(self.config.fallback)
            except BackendUnavailable:
                self._fallback = False
        return self._fallback or None

    def _whole_to_fallback(self, qp: QuadraticProgram, why: str, cfg, t0: float,
                           extras: dict | None = None) -> SolveResult:
        """The whole call solved by the fallback (BackendUnavailable naming ``why`` when
        it is not installed); reported as ``<name>-><fallback>``."""
        fb = self._fallback_backend()
        if fb is None:
            from mps_opt.errors import BackendUnavailable

            raise BackendUnavailable(f"{self.name}: {why} and the fallback {cfg.fallback!r} "
                                     f"is not installed")
        res = fb.solve_qp(qp)
        more = {"extras": {**res.extras, **extras}} if extras else {}
        return res.replace(backend=f"{self.name}->{res.backend}",
                           seconds=time.perf_counter() - t0, **more)

    def _resolve_items(self, qp: QuadraticProgram, retry: np.ndarray, batch, cfg,
                       x: np.ndarray, statuses: np.ndarray, iters: np.ndarray) -> Counter:
        """Re-solve the flat items ``retry`` of ``qp`` with the fallback, in place in x
        [B, n], statuses [B] and iters [B]; returns the ``"<status>-><fallback>"`` counts."""
        resolved = Counter(f"{SolveStatus(statuses[b]).value}->{cfg.fallback}" for b in retry)
        res = self._fallback_backend().solve_qp(qp_items(qp, retry, batch))
        x[retry] = np.asarray(res.solution).reshape(len(retry), x.shape[1])
        for b, s in zip(retry, np.asarray(res.statuses).reshape(-1)):
            statuses[b] = SolveStatus(s)
        iters[retry] = np.maximum(iters[retry], res.iterations)
        return resolved


class KernelPattern:
    """What the compiled QP kernels need of a QP's sparsity pattern: A in CSR order
    (``const`` values, and in ``slot`` for each entry the column of its per-item value
    or -1), P as a band (``P_band[j (p+1) + k] = P[j + k, j]``), and the bandwidth p of
    P + A'A in the given variable order."""

    def __init__(self, qp: QuadraticProgram, A_varies):
        """A_varies: [nnz] mask of the A entries (CSC order) whose value differs between
        items (or None)."""
        n = qp.num_variables
        self.n = n
        Pu = upper_triangle(qp.P)  # P is CSC with sorted indices (QuadraticProgram)
        A = qp.A.tocsc()
        A.sort_indices()
        p_i = np.asarray(Pu.indices, np.int64)
        p_j = np.repeat(np.arange(n), np.diff(Pu.indptr))
        bw = int((p_j - p_i).max()) if Pu.nnz else 0
        self.p_bandwidth = bw  # of P alone
        # CSC entry e -> its place in CSR order (a tracer through the conversion)
        tracer = sp.csc_matrix((np.arange(1, A.nnz + 1, dtype=float), A.indices, A.indptr),
                               shape=A.shape).tocsr()
        tracer.sort_indices()
        order = tracer.data.astype(np.int64) - 1  # CSR position -> CSC entry
        self.indptr = tracer.indptr.astype(np.int64)
        self.cols = tracer.indices.astype(np.int64)
        rows = np.repeat(np.arange(A.shape[0]), np.diff(self.indptr))
        if A.nnz:
            lo = np.full(A.shape[0], n)
            hi = np.full(A.shape[0], -1)
            np.minimum.at(lo, rows, self.cols)
            np.maximum.at(hi, rows, self.cols)
            has = hi >= 0
            if has.any():
                bw = max(bw, int((hi[has] - lo[has]).max()))
        self.bandwidth = p = bw
        vary = np.zeros(A.nnz, bool) if A_varies is None else np.asarray(A_varies, bool)
        slot_csc = np.full(A.nnz, -1, np.int64)
        slot_csc[vary] = np.arange(int(vary.sum()))
        self.slot = slot_csc[order]
        self.const = np.where(vary, 0.0, A.data)[order]
        self.p_pos = p_i * (p + 1) + (p_j - p_i)  # flat band index of each triu P entry
        self.P_band = np.bincount(self.p_pos, Pu.data, minlength=n * (p + 1))
        # the band of P at its own width (the active set's banded solves)
        own = p_i * (self.p_bandwidth + 1) + (p_j - p_i)
        self.P_own_band = np.bincount(own, Pu.data, minlength=n * (self.p_bandwidth + 1))

    def bands(self, Pv: np.ndarray | None) -> np.ndarray:
        """[1, n (p+1)] the shared band of P, or [B, n (p+1)] from per-item values [B, nnz]."""
        if Pv is None:
            return self.P_band[None]
        out = np.zeros((len(Pv), self.P_band.size))
        np.add.at(out, (slice(None), self.p_pos), Pv)
        return out


def kernel_pattern(qp: QuadraticProgram, Av: np.ndarray | None):
    """(:class:`KernelPattern` of ``qp``, the per-item values [B, nv] of the A entries
    that differ between items or None). Av: [B, nnz] per-item A values (CSC data order)
    or None; entries equal in every item join the constant part."""
    import dataclasses

    vary = None
    if Av is not None and len(Av):
        vary = (Av != Av[:1]).any(0)
        A = qp.A.copy()
        A.data = Av[0].copy()
        qp = dataclasses.replace(qp, A=A, A_values=None)
        Av = np.ascontiguousarray(Av[:, vary]) if vary.any() else None
    return KernelPattern(qp, vary), Av
