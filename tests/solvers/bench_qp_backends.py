"""Benchmark of QP solvers on the real QPs of one constrained_qp call (a script, not a test).

    PYTHONPATH=$PWD .venv/bin/python tests/solvers/bench_qp_backends.py [K] [J] [--proposal NAME] [solver ...]

One ``ConstrainedQP.refine`` on the bundled scene (lane_graph proposals unless
``--proposal`` names another model, e.g. idm, the run default; N=50, F=80,
K rollouts, J candidates; defaults K=1, J=60) with a recording backend captures every
QP batch that constrained_qp hands to its backend (with family screening: the
relaxed acceleration-only pass and the pass with every row). Each solver then solves the
same batches; the table gives its total seconds, the largest |x - x_clarabel| (m, m/s:
positions local to the current state), the largest objective gap
``(f(x) - f(x_clarabel)) / (1 + |f(x_clarabel)|)`` and the largest row violation.

Solvers: the registered backends clarabel, batched_ipm, active_set (its preset: the
items it does not verify go to clarabel), active_set_piqp (the same with ``fallback:
piqp``) and piqp, and, where importable, the PyPI solvers proxsuite (dense ProxQP,
``solve_in_parallel`` over a ``BatchQP``), piqp_loop (PIQP set up anew per item, as a
reference for the backend's updates) and daqp (dense dual active set), each called per
item with the shared P and the item's A values. Put those on PYTHONPATH for the
measurement only, e.g. ``pip install --target /tmp/qpbench proxsuite daqp``. The table
gives wall seconds and process CPU seconds (numpy's BLAS and clarabel use threads).
"""

from __future__ import annotations

import sys
import time

import numpy as np
import scipy.sparse as sp

from mps_opt.problems import QuadraticProgram
from mps_opt.solvers.registry import get_backend

THREADS = 2  # the PyPI solvers' parallel batch (clarabel's preset uses 2 as well)


def capture(K: int, J: int, proposal: str = "lane_graph") -> list[QuadraticProgram]:
    """The QP batches of one constrained_qp refine on the bundled scene."""
    from mps_opt.formulations.constrained_qp import ConstrainedQP, ConstrainedQPConfig
    from mps_opt.proposals.registry import build_proposal

    from formulations.bench_core_opt import scene

    _, hist, props = scene(K, J)
    if proposal != "lane_graph":
        props = build_proposal(proposal).propose(hist, 80, J, np.random.default_rng(0))
    form = ConstrainedQP(ConstrainedQPConfig(), get_backend("clarabel"),
                         get_backend("closed_form", dtype="float64"))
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


def piqp_loop(qp):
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
           "batched_ipm_2": backend("batched_ipm", threads=THREADS),
           "active_set": backend("active_set"),
           "active_set_piqp": backend("active_set", fallback="piqp"),
           "piqp": backend("piqp"),
           "proxsuite": proxsuite_batch, "piqp_loop": piqp_loop, "daqp": daqp_dense}


def objective(qp, X):
    P = _P(qp)
    return 0.5 * np.einsum("bi,bi->b", X @ P, X) + (qp.q * X).sum(1)


def violation(qp, X):
    out = np.zeros(len(X))
    for b, (q, l, u, A) in enumerate(_items(qp)):
        ax = A @ X[b]
        out[b] = max(0.0, float(np.max(ax - u)), float(np.max(l - ax)))
    return out


def main(K: int, J: int, names: list[str], proposal: str = "lane_graph") -> None:
    qps = capture(K, J, proposal)
    sizes = ", ".join(f"{qp.batch_shape[0]} x (n={qp.num_variables}, m={qp.num_constraints})"
                      for qp in qps)
    print(f"constrained_qp on the bundled scene, {proposal} proposals, K={K} J={J}: "
          f"QP batches {sizes}")
    ref = [SOLVERS["clarabel"](qp) for qp in qps]
    f_ref = [objective(qp, x) for qp, x in zip(qps, ref)]
    print(f"{'solver':16s} {'seconds':>9s} {'cpu s':>8s} {'max |x - x_clarabel|':>21s} "
          f"{'objective gap':>14s} {'max violation':>14s}")
    for name in names:
        try:
            t, c = time.perf_counter(), time.process_time()
            xs = [SOLVERS[name](qp) for qp in qps]
            dt, dc = time.perf_counter() - t, time.process_time() - c
        except ImportError as e:
            print(f"{name:16s} not importable: {e}")
            continue
        dev = max(float(np.abs(x - r).max()) for x, r in zip(xs, ref))
        gap = max(float(((objective(qp, x) - f) / (1 + np.abs(f))).max())
                  for qp, x, f in zip(qps, xs, f_ref))
        vio = max(float(violation(qp, x).max()) for qp, x in zip(qps, xs))
        print(f"{name:16s} {dt:9.2f} {dc:8.2f} {dev:21.2e} {gap:14.2e} {vio:14.2e}")


if __name__ == "__main__":
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # tests/: the scene helpers
    args = sys.argv[1:]
    proposal = "lane_graph"
    if "--proposal" in args:
        i = args.index("--proposal")
        proposal = args[i + 1]
        del args[i:i + 2]
    K = int(args[0]) if len(args) > 0 else 1
    J = int(args[1]) if len(args) > 1 else 60
    main(K, J, args[2:] or list(SOLVERS), proposal)
