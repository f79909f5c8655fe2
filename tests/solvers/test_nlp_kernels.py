"""The factor-graph NLP's kernel form (per-term gradient and Hessian assembled by
:func:`mps_opt.factors.symbolic.functions`) against CasADi's AD of the reference graph
(:func:`mps_opt.factors.symbolic.objective`), and the IPOPT backend's solver cache."""

from __future__ import annotations

import dataclasses

import casadi as ca
import numpy as np
import pytest

from mps_opt.build import build_formulation
from mps_opt.factors import symbolic
from mps_opt.factors.graph import prepare
from mps_opt.formulations.base import FieldConfig
from mps_opt.formulations.nlp import NLPConfig, candidate_nlp
from mps_opt.solvers.ipopt_ import IpoptBackend

from tests.formulations.scenes import line, make_scene, proposals_from

F = 30


def _nlp():
    # three cars close together near an edge: pairs and edge points at most steps
    edge = np.array([[-50.0, -2.5], [150.0, -2.5]])
    sc, hist = make_scene([[0.0, 0.0, 8.0, 0.0], [5.0, 1.5, 6.0, 0.5], [12.0, -1.0, 3.0, 0.0]],
                          road_edges=[edge])
    anchors = np.stack([line([0, 0], [8, 0], F), line([5, 1.5], [6, -0.5], F),
                        line([12, -1], [3, 0.2], F)])[None]
    cfg = NLPConfig(field=FieldConfig(cutoff=12.0), pair_buffer=50.0)
    form = build_formulation(cfg)
    batch = prepare(hist, proposals_from(anchors), 0.1)
    X0 = form.two_step.smooth(batch).solution[0, 0].astype(np.float64)
    return candidate_nlp(cfg, batch, sc, form.two_step.scorer, X0, 0, 0)


def test_kernels_match_the_reference_graph_value_gradient_hessian():
    nlp = _nlp()
    sym = symbolic.prepare(nlp)
    assert sym.pairs > 50 and sym.edge_states > 10  # both kinds of terms are exercised
    # a point away from the warm start, where the fields are large
    xt = sym.x0 + np.random.default_rng(1).normal(scale=0.5, size=sym.x0.shape)
    x, p, f = symbolic.objective(nlp)
    ref = ca.Function("ref", [x, p], [f, ca.gradient(f, x), ca.triu(ca.hessian(f, x)[0])])
    f_ref, g_ref, h_ref = (np.array(v.full()) for v in ref(xt, sym.data))
    x, p, f, grad_f, hess_lag = symbolic.functions(nlp)
    f_k = float(ca.Function("f", [x, p], [f])(xt, sym.data))
    fg, g = grad_f(xt, sym.data)
    h = hess_lag(xt, sym.data, 2.0, ca.DM(0, 1))  # lam_f scales the objective's Hessian
    assert f_k == pytest.approx(float(f_ref[0, 0]), rel=1e-13)
    assert float(fg) == pytest.approx(float(f_ref[0, 0]), rel=1e-13)
    np.testing.assert_allclose(np.array(g.full()), g_ref, rtol=0, atol=1e-10)
    assert h.sparsity().is_triu()
    np.testing.assert_allclose(np.array(h.full()), 2.0 * h_ref, rtol=0, atol=1e-9)
    assert np.abs(h_ref).max() > 1.0  # not a comparison of zeros


def test_kernel_and_reference_solves_agree():
    nlp = _nlp()
    a = IpoptBackend().solve(nlp)
    b = IpoptBackend(graph="mx").solve(nlp)
    assert a.status.ok and b.status.ok
    assert a.iterations > 1
    np.testing.assert_allclose(a.solution, b.solution, rtol=0, atol=1e-8)
    assert a.extras["objective"] == pytest.approx(b.extras["objective"], rel=1e-12)


def test_solver_is_built_once_per_structure_and_reused():
    nlp = _nlp()
    # same structure (agents, pairs, edge agent-steps), other data: shifted anchors
    other = dataclasses.replace(nlp, anchors=nlp.anchors + 0.3,
                                goals=nlp.goals + np.array([0.5, -0.2]))
    assert symbolic.prepare(other).key == symbolic.prepare(nlp).key
    be = IpoptBackend()
    first = be.solve(nlp)
    second = be.solve(other)
    assert first.extras["build_seconds"] > 0 and second.extras["build_seconds"] == 0.0
    assert len(be._nlp_cache) == 1
    fresh = IpoptBackend().solve(other)  # the reused solver answers as a fresh one
    np.testing.assert_array_equal(second.solution, fresh.solution)
    assert not np.allclose(second.solution, first.solution)
    # a different pair list is another structure: it gets its own solver
    fewer = dataclasses.replace(nlp, pairs=nlp.pairs[::2])
    assert be.solve(fewer).extras["build_seconds"] > 0
    assert len(be._nlp_cache) == 2


def test_kernels_fall_back_to_the_virtual_machine_when_compiling_fails():
    nlp = _nlp()
    sym = symbolic.prepare(nlp)
    xt = sym.x0 + 0.2
    flags = ("--no-such-compiler-flag",)  # the compiler refuses it
    fn = symbolic._kernels(nlp.smooth_max_temperature, nlp.edge_points.shape[2])["pair"][0]
    assert symbolic._compiled(fn, flags) is fn
    vm = symbolic.functions(nlp, jit=None)
    bad = symbolic.functions(nlp, jit=flags)
    for a, b in zip(vm[3](xt, sym.data), bad[3](xt, sym.data)):
        np.testing.assert_array_equal(np.array(a.full()), np.array(b.full()))


def test_a_solver_build_failure_is_a_status(monkeypatch):
    def refuse(*a, **k):
        raise RuntimeError("refused")

    monkeypatch.setattr(symbolic, "functions", refuse)
    res = IpoptBackend().solve(_nlp())
    assert res.status.value == "numerical_error" and "refused" in res.extras["error"]
    np.testing.assert_array_equal(res.solution, _nlp().initial)
