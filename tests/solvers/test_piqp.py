"""piqp (PIQP's sparse interior point, set up once per bound pattern) reaches known optima,
agrees with clarabel on synthetic and real-scene QPs, turns infeasible, unbounded and
unfinished items into statuses (never exceptions), and serves as active_set's fallback."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp

from mps_opt.formulations._constrained import constrained_smoothing_qp
from mps_opt.formulations.constrained_qp import ConstrainedQPConfig, solve_constrained
from mps_opt.presets import load_preset
from mps_opt.problems import ProblemClass, QuadraticProgram, SolveStatus
from mps_opt.solvers import registry

from formulations.test_constrained_qp import _limits_problem, _reference

from .common import relative_deviation

pytest.importorskip("piqp")

TOL = 1e-4


def _piqp(**opts):
    return registry.get_backend("piqp", **opts)


def test_registered_with_a_preset():
    assert "piqp" in registry.backends_for(ProblemClass.QP)
    be = registry.build_backend(load_preset("solver", "piqp"))
    assert be.config.kkt_solver == "sparse_multistage"


def _known_optima(seed=0, B=12, n=8, m=10):
    """A batch of QPs sharing P and A's pattern whose optimum x* is known: the KKT
    conditions hold by construction (rows 0-1 equalities, 2-5 one-sided upper, 6-7
    two-sided, 8 one-sided lower, 9 free; a random half of the inequalities tight with
    a positive multiplier, the others slack by at least 0.5)."""
    rng = np.random.default_rng(seed)
    M = rng.normal(size=(n, n))
    P = M @ M.T + n * np.eye(n)
    A = sp.random(m, n, density=0.5, random_state=seed, format="csc")
    A = (A + sp.eye(m, n, format="csc")).tocsc()  # no empty row
    A.sort_indices()
    Av = rng.normal(size=(B, A.nnz))
    x = rng.normal(size=(B, n))
    l = np.full((B, m), -np.inf)
    u = np.full((B, m), np.inf)
    lam = np.zeros((B, m))  # multiplier of a x <= u (> 0) or a x >= l (< 0)
    for b in range(B):
        Ab = A.copy(); Ab.data = Av[b]
        ax = Ab @ x[b]
        tight = rng.random(m) < 0.5
        slack = 0.5 + rng.random(m)
        mult = 0.1 + rng.random(m)
        l[b, :2] = u[b, :2] = ax[:2]
        lam[b, :2] = rng.normal(size=2)
        for r in range(2, 8):  # upper side (two-sided rows get a slack lower side)
            u[b, r] = ax[r] if tight[r] else ax[r] + slack[r]
            lam[b, r] = mult[r] if tight[r] else 0.0
        l[b, 6:8] = ax[6:8] - 2.0
        l[b, 8] = ax[8] if tight[8] else ax[8] - slack[8]
        lam[b, 8] = -mult[8] if tight[8] else 0.0
    q = -(x @ P) - np.einsum("bm,bmn->bn", lam, np.stack(
        [(sp.csc_matrix((Av[b], A.indices, A.indptr), A.shape)).toarray() for b in range(B)]))
    qp = QuadraticProgram(P=sp.csc_matrix(P), q=q, A=A, l=l, u=u, A_values=Av)
    return qp, x


def test_known_optima_agree_with_clarabel():
    qp, x = _known_optima()
    res = _piqp().solve(qp)
    assert all(s == SolveStatus.OPTIMAL for s in res.statuses), res.statuses
    np.testing.assert_allclose(res.solution, x, atol=1e-6)
    ref = registry.get_backend("clarabel").solve(qp)
    np.testing.assert_allclose(res.solution, ref.solution, atol=1e-6)
    # per-item P values (the upper triangle scaled per item) and the other KKT solver
    Pu = sp.triu(qp.P, format="csc")
    scale = np.linspace(1.0, 2.0, qp.batch_shape[0])
    scaled = qp.replace(P_values=scale[:, None] * Pu.data[None])
    a = _piqp(kkt_solver="sparse_ldlt").solve(scaled).solution
    np.testing.assert_allclose(a, registry.get_backend("clarabel").solve(scaled).solution,
                               atol=1e-6)


def test_infeasible_unbounded_and_bad_items_are_statuses():
    # rows: x1 in [l0, u0] (l0 > u0 in item 0), x1 = e1 and x1 = e2 (inconsistent in
    # item 3), x2 >= -2 (linear in x2: q2 = 1 puts x2 at -2, q2 = -1 in item 4 is
    # unbounded below)
    A = sp.csc_matrix(np.array([[1.0, 0.0], [1.0, 0.0], [1.0, 0.0], [0.0, 1.0]]))
    inf = np.inf
    l = np.array([[1.0, -inf, -inf, -2.0], [-1.0, -inf, -inf, -2.0], [-inf, 0.5, 0.5, -2.0],
                  [-inf, 0.5, 0.7, -2.0], [-1.0, -inf, -inf, -2.0], [-1.0, -inf, -inf, -2.0]])
    u = np.array([[-1.0, inf, inf, inf], [1.0, inf, inf, inf], [inf, 0.5, 0.5, inf],
                  [inf, 0.5, 0.7, inf], [1.0, inf, inf, inf], [1.0, inf, inf, inf]])
    q = np.array([[0.0, 1.0], [2.0, 1.0], [0.0, 1.0], [0.0, 1.0], [0.0, -1.0], [np.nan, 1.0]])
    qp = QuadraticProgram(P=sp.csc_matrix(np.diag([1.0, 0.0])), q=q, A=A, l=l, u=u)
    res = _piqp().solve(qp)
    assert list(res.statuses) == [SolveStatus.INFEASIBLE, SolveStatus.OPTIMAL,
                                  SolveStatus.OPTIMAL, SolveStatus.INFEASIBLE,
                                  SolveStatus.INFEASIBLE, SolveStatus.INVALID_INPUT]
    np.testing.assert_allclose(res.solution[1:3], [[-1.0, -2.0], [0.5, -2.0]], atol=1e-7)
    assert res.status == SolveStatus.INFEASIBLE  # the worst of the items solved
    # one iteration cannot finish: a status, and the next call (same backend) still works
    short = _piqp(max_iter=1).solve(qp)
    assert short.statuses[1] == SolveStatus.MAX_ITERATIONS
    again = _piqp().solve(qp)
    assert list(again.statuses) == list(res.statuses)


def test_a_failing_item_does_not_stop_the_batch(monkeypatch):
    # the bindings failing in the middle of an item's update (here: building its matrices)
    # give that item NUMERICAL_ERROR; its half-updated solver is dropped and the next
    # item is set up afresh
    from mps_opt.solvers import piqp_

    qp, x = _known_optima(B=4)
    original = piqp_._Layout.matrices
    calls = []

    def flaky(self, a):
        calls.append(1)
        if len(calls) == 2:  # the first update (item 1; item 0 was the set-up)
            raise RuntimeError("bindings failed")
        return original(self, a)

    new_solver = piqp_._PiqpItemSolver._new_solver
    setups = []

    def counted(self):
        setups.append(1)
        return new_solver(self)

    monkeypatch.setattr(piqp_._Layout, "matrices", flaky)
    monkeypatch.setattr(piqp_._PiqpItemSolver, "_new_solver", counted)
    res = _piqp().solve(qp)
    assert list(res.statuses) == [SolveStatus.OPTIMAL, SolveStatus.NUMERICAL_ERROR,
                                  SolveStatus.OPTIMAL, SolveStatus.OPTIMAL]
    np.testing.assert_allclose(res.solution[[0, 2, 3]], x[[0, 2, 3]], atol=1e-6)
    assert len(setups) == 2  # item 0, and item 2 after the failure


def test_constrained_problem_agrees_with_clarabel():
    pr, lim = _limits_problem()
    qp = constrained_smoothing_qp(pr.anchors, pr.goals, pr.current, pr.weights, **lim)
    res = _piqp().solve(qp)
    assert res.status == SolveStatus.OPTIMAL
    assert relative_deviation(res.solution, _reference(pr, lim), pr.current) < TOL


def test_active_set_hands_unfinished_items_to_piqp():
    pr, lim = _limits_problem()
    qp = constrained_smoothing_qp(pr.anchors, pr.goals, pr.current, pr.weights, **lim)
    be = registry.get_backend("active_set", fallback="piqp", max_iter=2)
    alone = registry.get_backend("active_set", retry_failed=False, max_iter=2).solve(qp)
    unfinished = sum(s == SolveStatus.MAX_ITERATIONS for s in alone.statuses)
    assert unfinished > 0
    res = be.solve(qp)
    assert res.extras["resolved"] == {"max_iterations->piqp": unfinished}
    assert all(s == SolveStatus.OPTIMAL for s in res.statuses)
    assert relative_deviation(res.solution, _reference(pr, lim), pr.current) < TOL


@pytest.fixture(scope="module")
def real_case():
    from formulations.bench_core_opt import smoothed_scene

    hist, _, batch, smooth = smoothed_scene(1, 3, F=40)
    return hist, batch, smooth


def test_real_scene_constrained_qps_agree_with_clarabel(real_case):
    # lane_graph proposals on the real scene, with family screening (a relaxed pass,
    # then every row where a dropped family binds)
    hist, batch, smooth = real_case
    K, J, N, F = batch.shape
    cfg = ConstrainedQPConfig()
    a, ca, fa, _, na = solve_constrained(cfg, registry.get_backend("clarabel"), batch, hist,
                                         smooth)
    b, cb, fb, _, nb = solve_constrained(cfg, _piqp(), batch, hist, smooth)
    assert na == nb and na > 5  # limits bind on the real scene
    assert fa == fb == 0 and cb == ca
    cur = np.broadcast_to(batch.current[:, None], (K, J, N, 4))
    assert relative_deviation(b, a, cur) < TOL
