"""PIQP (proximal interior point) through its own sparse API.

``l <= Ax <= u`` becomes PIQP's ``A_e x = b`` for the rows with ``l == u`` and
``h_l <= G x <= h_u`` for the others (an infinite side is passed as infinite: PIQP drops
it); rows with neither side finite are left out. The solver is set up once per bound
pattern (which rows are equalities, which are free) and per thread, and every further
item of that pattern is an in-place ``update`` of q, the bounds and the values of A (and
of P where they vary): the symbolic factorization of the KKT matrix is kept.

PIQP has no user warm start (an interior point starts from its own point), so ``initial``
only fills the items that are not solved. PIQP 0.7 holds the GIL while solving (two
threads took twice the wall time of one for twice the solves), so items are solved in
turn, without a thread pool.

Measured on the QPs of constrained_qp (n = 320, 640 or 1360 rows, banded; see
tests/solvers/bench_qp_backends.py): the sparse interface, because the dense one was
about 25x slower; ``kkt_solver: sparse_multistage`` (it exploits the stage-wise band of a
trajectory) with the preconditioner reused on update took about a third fewer
instructions per item than ``sparse_ldlt`` with a new scaling per item (valgrind
cachegrind, same iterations); looser tolerances (1e-7) saved one iteration in thirteen.
A failed item (PIQP_NUMERICS, an exception in the bindings, non-finite x) gets a status,
never an exception; after an exception its solver is set up afresh for the next item.
"""

from __future__ import annotations

import time
from typing import Literal

import numpy as np
import scipy.sparse as sp

from mps_opt.problems import QuadraticProgram, SolveResult, SolveStatus
from mps_opt.solvers._qp import QPBackendBase, batch_items, qp_result, start_items
from mps_opt.solvers.registry import SolverConfig


class PiqpConfig(SolverConfig):
    name: str = "piqp"
    eps_abs: float = 1e-9  # primal / dual residuals (absolute)
    eps_rel: float = 1e-10  # and relative
    eps_duality_gap_abs: float = 1e-9
    eps_duality_gap_rel: float = 1e-10
    max_iter: int = 250
    # sparse_ldlt: the full KKT system; the *_cond variants condense the (in)equality
    # rows into P; sparse_multistage exploits a banded (stage-wise) structure
    kkt_solver: Literal["sparse_ldlt", "sparse_ldlt_eq_cond", "sparse_ldlt_ineq_cond",
                        "sparse_ldlt_cond", "sparse_multistage"] = "sparse_multistage"
    preconditioner_iter: int = 10  # Ruiz equilibration passes at set-up (and update)
    # the items of a call are alike: the scaling of the first one serves the others
    preconditioner_reuse_on_update: bool = True


_STATUS = {"PIQP_SOLVED": SolveStatus.OPTIMAL,
           "PIQP_MAX_ITER_REACHED": SolveStatus.MAX_ITERATIONS,
           "PIQP_PRIMAL_INFEASIBLE": SolveStatus.INFEASIBLE,
           "PIQP_DUAL_INFEASIBLE": SolveStatus.INFEASIBLE}


def _status(st) -> SolveStatus:
    """PIQP's status (PIQP_NUMERICS, PIQP_UNSOLVED, PIQP_INVALID_SETTINGS: numerical
    error) as a SolveStatus."""
    return _STATUS.get(getattr(st, "name", str(st).rsplit(".", 1)[-1]),
                       SolveStatus.NUMERICAL_ERROR)


class _Layout:
    """The rows of one bound pattern: equality rows (``l == u``) and the other rows with a
    finite side, as PIQP matrices whose data is gathered from A's data (``src``)."""

    def __init__(self, A: sp.csc_matrix, eq: np.ndarray, ineq: np.ndarray):
        # Trace where each selected nonzero comes from: data = source index + 1.
        tr = A.copy()
        tr.data = np.arange(1, tr.nnz + 1, dtype=float)
        self.eq, self.ineq = eq, ineq
        self.E, self.src_e = self._select(tr, eq)
        self.G, self.src_g = self._select(tr, ineq)
        self.solver = None

    @staticmethod
    def _select(tr: sp.csc_matrix, rows: np.ndarray):
        if not rows.any():
            return None, None
        M = sp.csc_matrix(tr[rows])
        M.sort_indices()
        src = M.data.astype(np.int64) - 1
        return M, src

    def matrices(self, a: np.ndarray):
        """(E, G) holding the values ``a`` (A's data order), None where the layout has no
        such rows. The same two objects every call, filled in place: PIQP copies what it
        is given, and a new scipy matrix per item cost more than the copy."""
        for M, src in ((self.E, self.src_e), (self.G, self.src_g)):
            if M is not None:
                np.take(a, src, out=M.data)
        return self.E, self.G


class _PiqpItemSolver:
    """One PIQP solver per bound pattern; items are in-place updates."""

    def __init__(self, qp: QuadraticProgram, cfg: PiqpConfig):
        import piqp

        self._piqp = piqp
        self._cfg = cfg
        self._P = sp.triu(qp.P, format="csc")
        self._P.sort_indices()
        self._A = qp.A
        self._layouts: dict[bytes, _Layout] = {}

    def _new_solver(self):
        s = self._piqp.SparseSolver()
        st, cfg = s.settings, self._cfg
        st.verbose = False
        st.eps_abs, st.eps_rel = cfg.eps_abs, cfg.eps_rel
        st.eps_duality_gap_abs, st.eps_duality_gap_rel = (cfg.eps_duality_gap_abs,
                                                          cfg.eps_duality_gap_rel)
        st.max_iter = cfg.max_iter
        st.preconditioner_iter = cfg.preconditioner_iter
        st.preconditioner_reuse_on_update = cfg.preconditioner_reuse_on_update
        st.kkt_solver = getattr(self._piqp.KKTSolver, cfg.kkt_solver)
        return s

    def _layout(self, l: np.ndarray, u: np.ndarray) -> _Layout:
        fl, fu = np.isfinite(l), np.isfinite(u)
        eq = fl & fu & (l == u)
        ineq = (fl | fu) & ~eq
        key = eq.tobytes() + ineq.tobytes()
        lay = self._layouts.get(key)
        if lay is None:
            lay = self._layouts[key] = _Layout(self._A, eq, ineq)
        return lay

    def solve_item(self, q, l, u, A_values, P_values):
        """(x [n], status, iterations) of one item: q [n], l, u [m], A_values [nnz(A)]
        or None (A's own), P_values [nnz(triu P)] or None."""
        lay = self._layout(l, u)
        b = u[lay.eq] if lay.E is not None else None
        hl, hu = (l[lay.ineq], u[lay.ineq]) if lay.G is not None else (None, None)
        P = None
        if P_values is not None:
            P = self._P.copy()  # its own, writeable data (the bindings refuse read-only)
            P.data[:] = P_values
        s, lay.solver = lay.solver, None  # kept only once the item went through
        if s is None:
            a = self._A.data if A_values is None else np.asarray(A_values, float)
            E, G = lay.matrices(a)
            s = self._new_solver()
            s.setup(self._P if P is None else P, q, E, b, G, hl, hu)
        else:
            kw = {"c": q, "b": b, "h_l": hl, "h_u": hu, "P": P}
            if A_values is not None:
                kw["A"], kw["G"] = lay.matrices(np.asarray(A_values, float))
            s.update(**{k: v for k, v in kw.items() if v is not None})
        status = s.solve()
        lay.solver = s
        return np.array(s.result.x, dtype=float), _status(status), int(s.result.info.iter)


class PiqpBackend(QPBackendBase):
    name = "piqp"
    Config = PiqpConfig

    def __init__(self, config: PiqpConfig | None = None, **options):
        import piqp  # noqa: F401 - fail early (BackendUnavailable via the registry)

        self.config = (config or PiqpConfig()).with_options(options)

    def solve_qp(self, qp: QuadraticProgram, **kw) -> SolveResult:
        cfg = self.config.with_options(kw) if kw else self.config
        t0 = time.perf_counter()
        # the per-item arrays flattened to [B, k] once (one broadcast per call, not per item)
        batch, B, item, q, l, u, Av, Pv, finite = batch_items(qp)
        x, statuses, iters, todo = start_items(qp, batch, B, finite, item)
        solver = _PiqpItemSolver(qp, cfg) if len(todo) else None
        for b in todo:
            try:
                xb, st, it = solver.solve_item(q[b], l[b], u[b], None if Av is None else Av[b],
                                               None if Pv is None else Pv[b])
            except Exception:  # noqa: BLE001 - a backend failure is a status, never a crash
                xb, st, it = None, SolveStatus.NUMERICAL_ERROR, 0
            if xb is not None and np.isfinite(xb).all():
                x[b] = xb
            elif st.ok:
                st = SolveStatus.NUMERICAL_ERROR
            statuses[b], iters[b] = st, it
        return qp_result(qp, x, statuses, iters, todo, batch, t0, self.name)
