"""The smoothing factors have one definition (mps_opt.factors.smooth.axis_operator); the
backends that keep their own fast form (the scorer's fused energies, the Gauss-Newton
residual buffer, the QP lowering, the CasADi NLP objective, torch) agree with it here."""

from __future__ import annotations

import numpy as np
import pytest

from mps_opt import lowering
from mps_opt.factors.smooth import (SMOOTH_FACTORS, axis_operator, axis_system, row_weights,
                                    smoothing_energies, smoothing_residuals)
from mps_opt.problems import SmoothingProblem, SmoothingWeights, TrajectoryNLP
from mps_opt.solvers.gauss_newton import _smoothing_functions, to_axis_rows

W = SmoothingWeights(0.7, 1.3, 1.1, 2.5, 0.2)


def _data(B=5, F=12, seed=0):
    rng = np.random.default_rng(seed)
    cur = np.concatenate([rng.uniform(-50, 50, (B, 2)), rng.normal(0, 5, (B, 2))], -1)
    anchors = cur[:, None, :2] + rng.normal(0, 2, (B, F, 2)).cumsum(1)
    goals = anchors[:, -1] + rng.normal(0, 1, (B, 2))
    states = np.concatenate([anchors, rng.normal(0, 5, (B, F, 2))], -1)
    states[..., :2] += rng.normal(0, 0.5, (B, F, 2))
    return states, anchors, goals, cur


def _operator_energy(states, anchors, goals, cur, w):
    """[B] sum_r w_r r_r^2 with r = A z - B d per axis, straight from the operator."""
    F = anchors.shape[-2]
    op = axis_operator(F, w.dt)
    z = np.concatenate([states[..., :2].swapaxes(-1, -2), states[..., 2:].swapaxes(-1, -2)], -1)
    d = np.concatenate([anchors.swapaxes(-1, -2), goals[..., None], cur[..., :2, None],
                        cur[..., 2:, None]], -1)
    r = z @ op.A.T - d @ op.B.T  # [B, 2, 3F]
    return (r * r * row_weights(F, w)).sum((-1, -2))


def test_operator_is_the_written_definition():
    """Each residual of the operator is the formula of the module docstring."""
    s, a, g, c = _data(F=6)
    r = smoothing_residuals(s, a, g, c, W)
    prev = np.concatenate([c[:, None], s[:, :-1]], 1)
    np.testing.assert_allclose(r["motion"], s[:, :-1, :2] - a[:, :-1], atol=1e-12)
    np.testing.assert_allclose(r["goal"], s[:, -1, :2] - g, atol=1e-12)
    np.testing.assert_allclose(r["linear_motion"],
                               s[..., :2] - prev[..., :2] - W.dt * prev[..., 2:], atol=1e-12)
    np.testing.assert_allclose(r["velocity_change"], s[..., 2:] - prev[..., 2:], atol=1e-12)
    assert [op.stop - op.start for op in axis_operator(6, W.dt).rows.values()] == [5, 1, 6, 6]


def test_fused_energies_match_the_operator():
    s, a, g, c = _data()
    e = smoothing_energies(s, a, g, c, W)
    assert set(e) == set(SMOOTH_FACTORS)
    np.testing.assert_allclose(sum(e.values()), _operator_energy(s, a, g, c, W), rtol=1e-12)
    r = smoothing_residuals(s, a, g, c, W)
    for k in SMOOTH_FACTORS:  # per factor, not only the sum
        v = r[k] * r[k]
        np.testing.assert_allclose(e[k], getattr(W, k) * v.reshape(len(v), -1).sum(-1),
                                   rtol=1e-12)
    e32 = smoothing_energies(*(x.astype(np.float32) for x in (s, a, g, c)), W)
    for k in SMOOTH_FACTORS:
        np.testing.assert_allclose(e32[k], e[k], rtol=1e-4)


def test_torch_energies_match_the_operator():
    torch = pytest.importorskip("torch")
    s, a, g, c = _data()
    e = smoothing_energies(*(torch.as_tensor(x) for x in (s, a, g, c)), W, cat=torch.cat)
    ref = smoothing_energies(s, a, g, c, W)
    for k in SMOOTH_FACTORS:
        np.testing.assert_allclose(e[k].numpy(), ref[k], rtol=1e-12)


def test_gauss_newton_residual_matches_the_operator():
    s, a, g, c = _data()
    p = SmoothingProblem(a, g, c, W)
    rows, _, origin = to_axis_rows(p, np.float64)
    F = p.horizon
    loc = s.copy()
    loc[..., :2] -= origin[:, None]
    z = np.concatenate([loc[..., :2].swapaxes(-1, -2), loc[..., 2:].swapaxes(-1, -2)],
                       -1).reshape(-1, 2 * F)
    A, B = axis_system(F, W)
    d = np.concatenate([rows[0], rows[1][:, None], rows[2][:, None], rows[3][:, None]], 1)
    expect = z @ A.T - d @ B.T
    np.testing.assert_allclose(_smoothing_functions(rows, F, W, np.concatenate)(z), expect,
                               atol=1e-10)
    torch = pytest.importorskip("torch")
    trows = tuple(torch.as_tensor(x) for x in rows)
    got = _smoothing_functions(trows, F, W, torch.cat)(torch.as_tensor(z)).numpy()
    np.testing.assert_allclose(got, expect, atol=1e-10)
    np.testing.assert_allclose((expect ** 2).reshape(len(s), -1).sum(-1),
                               _operator_energy(s, a, g, c, W), rtol=1e-10)


def test_qp_lowering_matches_the_operator():
    s, a, g, c = _data()
    e = _operator_energy(s, a, g, c, W)
    np.testing.assert_allclose(lowering.smoothing_energy(s, a, g, c, W), e, rtol=1e-10)
    qp = lowering.smoothing_to_qp(SmoothingProblem(a, g, c, W))
    x = (s - qp.offset).reshape(len(s), -1)
    quad = 0.5 * np.einsum("bi,bi->b", x, (qp.P @ x.T).T) + (qp.q * x).sum(-1) + qp.constant
    np.testing.assert_allclose(quad, e, rtol=1e-9)


def test_nlp_objective_matches_the_operator():
    pytest.importorskip("casadi")
    from mps_opt.factors.symbolic import nlp_energies

    s, a, g, c = _data(B=3, F=8)
    N, F = a.shape[:2]
    nlp = TrajectoryNLP(
        anchors=a, goals=g, current=c, valid=np.ones(N, bool), initial=s,
        heading=np.zeros((N, F)), length=np.full(N, 4.0), width=np.full(N, 2.0),
        edge_points=np.zeros((N, F, 0, 2)), edge_mask=np.zeros((N, F, 0), bool),
        pairs=np.zeros((0, 3), np.int64), weights=W)
    got = nlp_energies(nlp, s)["smooth"]
    assert got == pytest.approx(float(_operator_energy(s, a, g, c, W).sum()), rel=1e-10)
