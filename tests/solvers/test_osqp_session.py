"""OSQP sessions (one solver object updated across a sequence of QPs, as the SCP rounds
use them): an update of a QP with the previous pattern gives the answer of a fresh
set-up, another pattern or a failed solve gets a new set-up, and the SCP's solver
choice never bypasses a wrapper backend."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import scipy.sparse as sp

from mps_opt.problems import QuadraticProgram, SolveStatus
from mps_opt.solvers.registry import get_backend

pytest.importorskip("osqp")

OPTS = {"eps_abs": 1e-8, "eps_rel": 1e-8, "max_iter": 100000}


def _qp(seed=0, n=24, rows=6, radius=0.5, scale=1.0) -> QuadraticProgram:
    """A trust-region-like QP: tridiagonal P, ``rows`` general rows ``G x >= g`` (some
    active), then the box ``|x - c| <= radius`` of every variable."""
    rng = np.random.default_rng(seed)
    main = scale * (2.0 + rng.random(n))
    off = -0.5 * np.ones(n - 1)
    P = sp.diags([off, main, off], [-1, 0, 1], format="csc")
    G = sp.random(rows, n, density=0.3, random_state=seed, format="csc")
    G.data[:] = rng.normal(size=G.nnz)
    A = sp.vstack([G, sp.identity(n)], format="csc")
    A.sort_indices()
    c = rng.normal(size=n)
    g = G @ c - 0.05 * np.abs(rng.normal(size=rows))  # c feasible: every box keeps a point
    l = np.concatenate([g, c - radius])
    u = np.concatenate([np.full(rows, np.inf), c + radius])
    return QuadraticProgram(P=P, q=rng.normal(size=n), A=A, l=l, u=u, initial=c.copy())


def _shrunk(qp: QuadraticProgram, factor: float) -> QuadraticProgram:
    """The same QP with the box around ``initial`` shrunk (a rejected SCP step)."""
    n, rows = qp.num_variables, qp.num_constraints - qp.num_variables
    r = factor * (qp.u[rows:] - qp.initial)
    return dataclasses.replace(qp, l=np.concatenate([qp.l[:rows], qp.initial - r]),
                               u=np.concatenate([qp.u[:rows], qp.initial + r]))


def _fresh(qp):
    return get_backend("osqp").solve(qp, **OPTS)


def _close(a, b):
    np.testing.assert_allclose(np.asarray(a.solution), np.asarray(b.solution), atol=1e-5)


def test_shrunk_box_is_an_update_with_the_fresh_answer():
    session = get_backend("osqp").session(**OPTS)
    qp = _qp()
    first = session.solve(qp)
    assert first.status == SolveStatus.OPTIMAL and not first.extras["reused"]
    for factor in (0.5, 0.25):
        qp = _shrunk(qp, factor)
        res = session.solve(qp)
        assert res.extras["reused"] and res.status == SolveStatus.OPTIMAL
        _close(res, _fresh(qp))
    assert session.reused == 2


def test_new_values_of_the_same_pattern_are_an_update():
    session = get_backend("osqp").session(**OPTS)
    session.solve(_qp(seed=0))
    other = _qp(seed=0, scale=3.0)  # P values differ
    other = dataclasses.replace(other, q=-other.q, A=other.A.copy())
    other.A.data[:6] *= -1.5  # A values differ, pattern kept
    res = session.solve(other)
    assert res.extras["reused"]
    _close(res, _fresh(other))


def test_another_pattern_is_set_up_anew():
    session = get_backend("osqp").session(**OPTS)
    session.solve(_qp(seed=0, rows=6))
    qp = _qp(seed=0, rows=7)
    res = session.solve(qp)
    assert not res.extras["reused"]
    _close(res, _fresh(qp))


def test_a_failed_solve_is_no_warm_start():
    session = get_backend("osqp").session(**OPTS)
    qp = _qp()
    rows = qp.num_constraints - qp.num_variables
    # a general row that the box cannot meet: primal infeasible
    bad = dataclasses.replace(qp, l=np.concatenate([qp.l[:rows] + 1e3, qp.l[rows:]]))
    assert not session.solve(bad).status.ok
    res = session.solve(qp)
    assert not res.extras["reused"] and res.status == SolveStatus.OPTIMAL
    _close(res, _fresh(qp))


def test_sessions_refuse_batches():
    qp = _qp()
    batch = dataclasses.replace(qp, q=np.stack([qp.q, qp.q]))
    with pytest.raises(ValueError, match="unbatched"):
        get_backend("osqp").session().solve(batch)


def test_scp_solvers_do_not_bypass_a_wrapper_backend():
    from mps_opt.formulations._scp import _Solvers

    faulty = get_backend("faulty", inner="osqp", fraction=1.0)
    qp = _qp()
    solve, = _Solvers(faulty, {}).round([np.arange(2)])
    res = solve(qp)  # the injected fault, not osqp's answer
    assert res.backend == "faulty(osqp)" and not np.isfinite(res.solution).any()
    solve, = _Solvers(get_backend("osqp"), {}).round([np.arange(2)])
    res = solve(qp)
    assert res.status == SolveStatus.OPTIMAL and np.isfinite(res.solution).all()


def _kkt_residual(qp: QuadraticProgram, x, y) -> float:
    """inf-norm of P x + q + A'y (OSQP's sign convention for y): zero at an optimum."""
    return float(np.abs(qp.P @ x + qp.q + qp.A.T @ y).max())


def test_duals_are_reported_in_osqps_convention():
    qp = _qp()
    for res in (_fresh(qp), get_backend("osqp").session(**OPTS).solve(qp)):
        x, y = np.asarray(res.solution), res.extras["dual"]
        assert y.shape == (qp.num_constraints,)
        assert _kkt_residual(qp, x, y) < 1e-5
        rows = qp.num_constraints - qp.num_variables
        assert (y[:rows] <= 1e-9).all()  # G x >= g: only the lower bound can bind


def _first_and_fewer_rows(seed):
    """A QP and the same QP without its last general row: another pattern."""
    first = _qp(seed=seed, rows=7)
    rows = first.num_constraints - first.num_variables
    keep = np.r_[0:rows - 1, rows:first.num_constraints]
    A = first.A[keep]
    A.sort_indices()
    return first, dataclasses.replace(first, A=A, l=first.l[keep], u=first.u[keep]), keep


def test_a_new_pattern_starts_from_the_adapted_rho_and_the_given_duals():
    # after the first QP, a QP of another pattern (one row fewer) is a new set-up; it
    # starts from the rho the first solve adapted to, and from initial_dual (the first's
    # duals on the rows it kept, as the SCP maps them by row identity). Each lowers the
    # iterations here (OSQP is deterministic: these counts are reproducible), to the
    # same answer
    first, second, keep = _first_and_fewer_rows(seed=4)
    cold = get_backend("osqp").session(**OPTS).solve(second)
    rho_only = get_backend("osqp").session(**OPTS)
    rho_only.solve(first)
    rho_only = rho_only.solve(second)
    session = get_backend("osqp").session(**OPTS)
    y = session.solve(first).extras["dual"]
    warm = session.solve(dataclasses.replace(second, initial_dual=y[keep]))
    for res in (rho_only, warm):
        assert not res.extras["reused"] and res.status == SolveStatus.OPTIMAL
        _close(res, cold)
    assert warm.iterations < rho_only.iterations <= cold.iterations
    first, second, keep = _first_and_fewer_rows(seed=2)
    cold = get_backend("osqp").session(**OPTS).solve(second)
    session = get_backend("osqp").session(**OPTS)
    session.solve(first)
    assert session.solve(second).iterations < cold.iterations  # the rho alone


def test_initial_dual_must_have_one_value_per_row():
    qp = _qp()
    with pytest.raises(ValueError, match="initial_dual"):
        dataclasses.replace(qp, initial_dual=np.zeros(qp.num_constraints + 1))


def test_the_lean_set_up_is_osqps_set_up(monkeypatch):
    # _set_up skips two costs of the interface's setup (a check on P, a second
    # factorization for a given rho): the same sequence of solves, bit for bit, as with
    # the interface's own setup, for the configured rho and for an adapted one
    import mps_opt.solvers.osqp_ as O

    def run():
        out = []
        for rho in (0.1, 0.37):
            session = get_backend("osqp").session(**OPTS, rho=rho)
            first, second, keep = _first_and_fewer_rows(seed=4)
            for qp in (first, _shrunk(first, 0.5), second):
                res = session.solve(qp)
                out.append((np.asarray(res.solution), res.extras["dual"], res.iterations))
        return out

    lean = run()
    monkeypatch.setattr(O, "_set_up", lambda solver, P, q, A, l, u, settings:
                        solver.setup(P, q, A, l, u, **settings))
    public = run()
    for (x, y, it), (x2, y2, it2) in zip(lean, public):
        assert it == it2
        np.testing.assert_array_equal(x, x2)
        np.testing.assert_array_equal(y, y2)


def test_a_batch_on_threads_reports_every_items_duals():
    # chunks of a batch run on threads: each item's multipliers land in the one array
    qp = _qp()
    qs = np.stack([qp.q * (1 + 0.1 * k) for k in range(6)])
    batch = get_backend("osqp").solve(dataclasses.replace(qp, q=qs), **OPTS, threads=3)
    for k in range(6):
        one = _fresh(dataclasses.replace(qp, q=qs[k]))
        np.testing.assert_allclose(batch.extras["dual"][k], one.extras["dual"], atol=1e-5)


def test_osqp_set_up_copies_the_matrices_it_is_given():
    # _set_up hands float64 P and A to OSQP without a copy of its own: that is safe only
    # while OSQP copies them into its workspace, so a change to them after the set-up
    # must leave the solves as they were
    import osqp
    import scipy.sparse as sp

    from mps_opt.solvers.osqp_ import _algebra, _set_up

    def set_up():
        P = sp.csc_matrix(np.array([[4.0, 1.0], [0.0, 2.0]]))
        A = sp.csc_matrix(np.array([[1.0, 1.0], [1.0, 0.0], [0.0, 1.0]]))
        solver = osqp.OSQP(algebra=_algebra())
        _set_up(solver, P, np.ones(2), A, np.array([1.0, 0.0, 0.0]), np.array([1.0, 0.7, 0.7]),
                dict(verbose=False, eps_abs=1e-9, eps_rel=1e-9))
        np.testing.assert_allclose(solver.solve(raise_error=False).x, [0.3, 0.7], atol=1e-6)
        return solver, P, A

    changed, P, A = set_up()
    P.data[:] = 100.0
    A.data[:] = 7.0
    kept, _, _ = set_up()
    # the second solves (warm started from the first) of both solvers agree to the bit
    np.testing.assert_array_equal(changed.solve(raise_error=False).x,
                                  kept.solve(raise_error=False).x)
