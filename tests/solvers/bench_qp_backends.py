"""Benchmark of QP solvers on the real QPs of one constrained_qp call (a script, not a test).

    PYTHONPATH=$PWD .venv/bin/python tests/solvers/bench_qp_backends.py [K] [J] [solver ...]

One ``ConstrainedQP.refine`` on the bundled scene (lane_graph proposals, N=50, F=80,
K rollouts, J candidates; defaults K=1, J=60) with a recording backend captures every
QP batch that constrained_qp hands to its backend (with family screening: the
relaxed acceleration-only pass and the pass with every row). Each solver then solves the
same batches; the table gives its total seconds, the largest |x - x_clarabel| (m, m/s:
positions local to the current state), the largest objective gap
``(f(x) - f(x_clarabel)) / (1 + |f(x_clarabel)|)`` and the largest row violation.

Solvers: the registered backends clarabel, batched_ipm, active_set, and, where
importable, the PyPI solvers proxsuite (dense ProxQP, ``solve_in_parallel`` over a
``BatchQP``), piqp (sparse) and daqp (dense dual active set), each called per item with
the shared P and the item's A values. Put them on PYTHONPATH for the measurement only,
e.g. ``pip install --target /tmp/qpbench proxsuite piqp daqp``.
"""

from __future__ import annotations

import sys
import time

import numpy as np
import scipy.sparse as sp

from mps_opt.problems import QuadraticProgram
from mps_opt.solvers.registry import get_backend

THREADS = 2  # the PyPI solvers' parallel batch (clarabel's preset uses 2 as well)


def capture(K: int, J: int) -> list[QuadraticProgram]:
    """The QP batches of one constrained_qp refine on the bundled scene."""
    from mps_opt.formulations.constrained_qp import ConstrainedQP, ConstrainedQPConfig
    from mps_opt.presets import load_preset

    from formulations.bench_core_opt import scene

    _, hist, props = scene(K, J)
    form = ConstrainedQP(ConstrainedQPConfig(), load_preset("solver", "clarabel"))
    seen: list[QuadraticProgram] = []
    inner = form.backend

    class Recorder:
        name, problem_classes = "recorder", inner.problem_classes

        def solve(self, qp, **kw):
            seen.append(qp)
            return inner.solve(qp, **kw)

    form.backend = Recorder()
    form.refine(hist, props, np.random.default_rng(0))
    return seen


def _items(qp: QuadraticProgram):
    """Per item (q, l, u, A as CSC) of a flat batch."""
    A = qp.A
    for b in range(qp.batch_shape[0]):
        Ab = A.copy()
        if qp.A_values is not None:
            Ab.data = np.asarray(qp.A_values[b], float)
        yield qp.q[b], qp.l[b], qp.u[b], Ab


def _P(qp):
    Pu = sp.triu(qp.P, format="csc")
    return (Pu + sp.triu(Pu, 1).T).tocsc()


def backend(name: str, **opts):
    be = get_backend(name, **opts)

    def run(qp):
        return np.asarray(be.solve(qp).extras["x"]).reshape(qp.batch_shape[0], -1)
    return run


def proxsuite_batch(qp):
    import proxsuite

    d = proxsuite.proxqp.dense
    n, m = qp.num_variables, qp.num_constraints
    H = _P(qp).toarray()
    batch = d.BatchQP()
    for q, l, u, A in _items(qp):
        item = batch.init_qp_in_place(n, 0, m)
        item.settings.eps_abs = 1e-9
        item.settings.eps_rel = 0.0
        item.settings.max_iter = 10000
        item.init(H, q, None, None, A.toarray(), np.maximum(l, -1e20), np.minimum(u, 1e20))
    d.solve_in_parallel(qps=batch, num_threads=THREADS)
    return np.array([batch.get(i).results.x for i in range(batch.size())])


def piqp_sparse(qp):
    import piqp

    P = sp.triu(qp.P, format="csc")
    out = []
    for q, l, u, A in _items(qp):
        s = piqp.SparseSolver()
        s.settings.eps_abs = 1e-9
        s.settings.eps_rel = 1e-10
        s.setup(P, q, None, None, A, l, u)
        s.solve()
        out.append(np.array(s.result.x))
    return np.array(out)


def daqp_dense(qp):
    import daqp

    H = _P(qp).toarray()
    out = []
    for q, l, u, A in _items(qp):
        x, _, flag, _ = daqp.solve(H, q, A.toarray(), np.minimum(u, 1e30), np.maximum(l, -1e30),
                                   primal_tol=1e-9, dual_tol=1e-12, iter_limit=5000)
        out.append(np.asarray(x) if flag == 1 else np.full(len(q), np.nan))
    return np.array(out)


SOLVERS = {"clarabel": backend("clarabel"),
           "batched_ipm": backend("batched_ipm"),  # its preset: unfinished items re-solved
           "active_set": backend("active_set"),
           "proxsuite": proxsuite_batch, "piqp": piqp_sparse, "daqp": daqp_dense}


def objective(qp, X):
    P = _P(qp)
    return 0.5 * np.einsum("bi,bi->b", X @ P, X) + (qp.q * X).sum(1)


def violation(qp, X):
    out = np.zeros(len(X))
    for b, (q, l, u, A) in enumerate(_items(qp)):
        ax = A @ X[b]
        out[b] = max(0.0, float(np.max(ax - u)), float(np.max(l - ax)))
    return out


def main(K: int, J: int, names: list[str]) -> None:
    qps = capture(K, J)
    sizes = ", ".join(f"{qp.batch_shape[0]} x (n={qp.num_variables}, m={qp.num_constraints})"
                      for qp in qps)
    print(f"constrained_qp on the bundled scene, K={K} J={J}: QP batches {sizes}")
    ref = [SOLVERS["clarabel"](qp) for qp in qps]
    f_ref = [objective(qp, x) for qp, x in zip(qps, ref)]
    print(f"{'solver':14s} {'seconds':>9s} {'max |x - x_clarabel|':>21s} {'objective gap':>14s} "
          f"{'max violation':>14s}")
    for name in names:
        try:
            t = time.perf_counter()
            xs = [SOLVERS[name](qp) for qp in qps]
            dt = time.perf_counter() - t
        except ImportError as e:
            print(f"{name:14s} not importable: {e}")
            continue
        dev = max(float(np.abs(x - r).max()) for x, r in zip(xs, ref))
        gap = max(float(((objective(qp, x) - f) / (1 + np.abs(f))).max())
                  for qp, x, f in zip(qps, xs, f_ref))
        vio = max(float(violation(qp, x).max()) for qp, x in zip(qps, xs))
        print(f"{name:14s} {dt:9.2f} {dev:21.2e} {gap:14.2e} {vio:14.2e}")


if __name__ == "__main__":
    K = int(sys.argv[1]) if len(sys.argv) > 1 else 1
    J = int(sys.argv[2]) if len(sys.argv) > 2 else 60
    main(K, J, sys.argv[3:] or list(SOLVERS))
