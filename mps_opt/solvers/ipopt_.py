"""IPOPT through CasADi, for QPs (and so the smoothing problem) and the MPS factor-graph
NLP (:class:`~mps_opt.problems.TrajectoryNLP`).

Every NLP is built once per shape with CasADi parameters for the data (q, A's values;
anchors, goals, current state, headings, road-edge points, ...) and cached; re-solves
only pass new parameter values and bounds. QPs are built in SX (scalar nodes: fastest
evaluation). The factor-graph NLP (``graph: kernels``, the default) hands IPOPT its
gradient and Hessian assembled from per-term SX kernels mapped over the pairs and edge
points (:func:`mps_opt.factors.symbolic.functions`): on the 50-agent scene (~7000 pairs, 15k
variables) that built in ~0.4 s CPU and evaluated the Hessian in ~13 ms with the kernels
compiled (``jit``; ~45 ms in CasADi's virtual machine), against ~1.1 s and ~80 ms for
CasADi's AD of the vector-MX graph (``graph: mx``; ``graph: sx``, the scalar expansion,
took ~20 s to build). The pair and edge index lists are part of the structure (they fix the Hessian's
sparsity), so a solver is reused only for a repeated structure. ``mumps_pivot_order`` 5
(METIS) is the default: it was 1.5-3x faster than the default ordering on these banded
problems (the pip CasADi ships MUMPS only, no HSL).

The NLP objective (``TrajectoryNLP``), per agent i of the candidate and step t:

- the smoothing factors f_M, f_G, f_L, f_A exactly as mps_opt.factors.smooth defines them;
- f_O: ``w_O * smax_p(phi_i^t(e_p))^2`` over the given road-edge points e_p, and
- f_C: ``w_C * smax_k(phi_i^t(c_jk^t))^2`` for each listed pair (i, j, t) over the 9
  box points c_jk of agent j,

where ``phi_i^t(x) = exp(-0.5 (u^2/s_l^2 + v^2/s_w^2))`` with (u, v) the offset of x from
agent i's position rotated into its (fixed) heading frame, ``s_l = length_scale *
length/2``, ``s_w = width_scale * width/2`` (mps_opt.factors.fields). The paper takes a
max over points; here it is the log-mean-exp smooth maximum
``smax(z) = tau * log(mean_k exp(z_k / tau))`` over the P points (see
:mod:`mps_opt.factors.symbolic`), a lower bound of the max within ``tau * log(P)``
(``max z - tau log P <= smax(z) <= max z``) that is 0 where every field value is 0. It
is not shifted: field values lie in [0, 1], so ``exp(z / tau)`` stays finite for any
``tau`` above 1/709. Headings are held at the warm start (heading from the velocity
direction is not smooth at low speed).
"""

from __future__ import annotations

import os
import time
import weakref
from typing import Literal

import numpy as np

from mps_opt.problems import (ProblemClass, QuadraticProgram, SolveResult, SolveStatus,
                              TrajectoryNLP)
from mps_opt.solvers._qp import QPBackendBase, solve_qp_batched
from mps_opt.solvers.registry import SolverConfig


class IpoptConfig(SolverConfig):
    name: str = "ipopt"
    tol: float = 1e-9
    max_iter: int = 200
    max_cpu_time: float = 30.0
    mumps_pivot_order: int = 5
    hessian_approximation: str = "exact"
    warm_start: bool = True
    threads: int = 1
    print_level: int = 0
    # factor-graph NLP: "kernels" (derivatives assembled per term: fast build and
    # Hessian), or "mx" / "sx" (CasADi's AD of the whole graph, vector or scalar nodes)
    graph: Literal["kernels", "mx", "sx"] = "kernels"
    # graph "kernels": compile the per-term kernels to C (system compiler, ~1.5 s once
    # per process; the same results as CasADi's virtual machine, which evaluates them
    # when compiling fails)
    jit: bool = True
    jit_flags: str = "-O1"


def _status(stats: dict) -> SolveStatus:
    rs = stats.get("return_status", "")
    if rs in ("Solve_Succeeded",):
        return SolveStatus.OPTIMAL
    if rs in ("Solved_To_Acceptable_Level", "Feasible_Point_Found"):
        return SolveStatus.OPTIMAL_INACCURATE
    if rs == "Maximum_Iterations_Exceeded":
        return SolveStatus.MAX_ITERATIONS
    if rs in ("Maximum_CpuTime_Exceeded", "Maximum_WallTime_Exceeded"):
        return SolveStatus.TIME_LIMIT
    if "Infeasible" in rs:
        return SolveStatus.INFEASIBLE
    return SolveStatus.NUMERICAL_ERROR


def _opts(cfg: IpoptConfig, warm: bool) -> dict:
    o = {"ipopt.tol": cfg.tol, "ipopt.max_iter": cfg.max_iter,
         "ipopt.max_cpu_time": cfg.max_cpu_time, "ipopt.print_level": cfg.print_level,
         "ipopt.sb": "yes", "print_time": False, "ipopt.mumps_pivot_order": cfg.mumps_pivot_order,
         "ipopt.hessian_approximation": cfg.hessian_approximation}
    if warm and cfg.warm_start:
        o.update({"ipopt.warm_start_init_point": "yes", "ipopt.mu_init": 1e-4,
                  "ipopt.warm_start_bound_push": 1e-9, "ipopt.warm_start_mult_bound_push": 1e-9})
    return o


class _IpoptQPItemSolver:
    """One CasADi nlpsol per QP pattern; q and A's values are parameters."""

    def __init__(self, qp: QuadraticProgram, cfg: IpoptConfig):
        import casadi as ca
        import scipy.sparse as sp

        self._ca = ca
        n, m = qp.num_variables, qp.num_constraints
        x = ca.SX.sym("x", n)
        q = ca.SX.sym("q", n)
        A = qp.A.tocsc()
        a = ca.SX.sym("a", A.nnz)
        full = sp.csc_matrix(qp.P)
        Pdm = ca.DM(ca.Sparsity(n, n, full.indptr.tolist(), full.indices.tolist()), full.data)
        f = 0.5 * ca.dot(x, ca.mtimes(Pdm, x)) + ca.dot(q, x)
        Asx = ca.SX(ca.Sparsity(m, n, A.indptr.tolist(), A.indices.tolist()), a) if m else None
        g = ca.mtimes(Asx, x) if m else ca.SX(0, 1)
        self._A_default = A.data.copy()
        self._solver = ca.nlpsol("qp", "ipopt", {"x": x, "p": ca.vertcat(q, a), "f": f, "g": g},
                                 _opts(cfg, warm=False))
        self._m = m

    def solve_item(self, q, l, u, A_values, P_values, x0):
        if P_values is not None:
            return None, SolveStatus.INVALID_INPUT, 0  # P is fixed per pattern here
        a = self._A_default if A_values is None else np.asarray(A_values, float)
        args = dict(p=np.concatenate([q, a]), lbg=l, ubg=u)
        if x0 is not None:
            args["x0"] = x0
        sol = self._solver(**args)
        stats = self._solver.stats()
        return (np.array(sol["x"]).ravel(), _status(stats), int(stats.get("iter_count", 0)))


_BACKENDS: "weakref.WeakSet[IpoptBackend]" = weakref.WeakSet()


def _keep_inherited_solvers() -> None:
    # a forked worker (mps_opt.workers) never destroys a solver its parent built: a
    # CasADi object's destructor removes the files of its compiled code, which the
    # parent's copy still names (it would warn that it cannot remove them at its exit)
    for backend in list(_BACKENDS):
        backend._inherited = list(backend._nlp_cache.values())


os.register_at_fork(after_in_child=_keep_inherited_solvers)


class IpoptBackend(QPBackendBase):
    name = "ipopt"
    Config = IpoptConfig
    problem_classes = frozenset({ProblemClass.LEAST_SQUARES, ProblemClass.QP, ProblemClass.NLP})

    def __init__(self, config: IpoptConfig | None = None, **options):
        import casadi  # noqa: F401

        self.config = (config or IpoptConfig()).with_options(options)
        self._nlp_cache: dict[tuple, object] = {}
        self._inherited: list = []
        _BACKENDS.add(self)

    def solve(self, problem, **kw) -> SolveResult:
        if isinstance(problem, TrajectoryNLP):
            return self.solve_nlp(problem, **kw)
        return super().solve(problem, **kw)

    def solve_qp(self, qp: QuadraticProgram, **kw) -> SolveResult:
        cfg = self.config.with_options(kw)
        t0 = time.perf_counter()
        res = solve_qp_batched(qp, lambda: _IpoptQPItemSolver(qp, cfg), cfg.threads, self.name)
        return res.replace(seconds=time.perf_counter() - t0)

    # ------------------------------------------------------------------ factor-graph NLP
    def solve_nlp(self, nlp: TrajectoryNLP, **kw) -> SolveResult:
        """Solve the factor-graph NLP (expressions from :mod:`mps_opt.factors.symbolic`);
        never raises on bad data (a status instead). The solver is cached on the NLP's
        structure key."""
        import casadi as ca

        from mps_opt.factors import symbolic

        cfg = self.config.with_options(kw)
        t0 = time.perf_counter()
        init = np.array(nlp.initial, float)
        try:
            sym = symbolic.prepare(nlp)
            if not (np.isfinite(sym.data).all() and np.isfinite(sym.x0).all()):
                return SolveResult(init, SolveStatus.INVALID_INPUT, 0,
                                   time.perf_counter() - t0, "ipopt")
        except (ValueError, IndexError) as e:
            return SolveResult(init, SolveStatus.INVALID_INPUT, 0, time.perf_counter() - t0,
                               "ipopt", extras={"error": str(e)})
        if len(sym.active) == 0:
            return SolveResult(init, SolveStatus.SKIPPED, 0, time.perf_counter() - t0, "ipopt")
        solver = self._nlp_cache.get(sym.key)
        built = solver is None
        if built:
            graph = getattr(cfg, "graph", "kernels")
            # lam_p (the multipliers of the parameters) is not used; computing it costs
            # an AD pass over the objective graph at every build
            opts = {**_opts(cfg, warm=False), "calc_lam_p": False}
            try:
                if graph == "kernels":
                    jit = tuple(cfg.jit_flags.split()) if getattr(cfg, "jit", False) else None
                    x, p, f, grad_f, hess_lag = symbolic.functions(nlp, jit=jit)
                    opts.update(grad_f=grad_f, hess_lag=hess_lag)
                else:
                    x, p, f = symbolic.objective(nlp, graph=graph)
                solver = ca.nlpsol("mps", "ipopt", {"x": x, "p": p, "f": f}, opts)
            except RuntimeError as e:  # CasADi refused the problem: a status, not a crash
                return SolveResult(init, SolveStatus.NUMERICAL_ERROR, 0,
                                   time.perf_counter() - t0, "ipopt", extras={"error": str(e)})
            if len(self._nlp_cache) > 32:
                self._nlp_cache.clear()
            self._nlp_cache[sym.key] = solver
        t1 = time.perf_counter()
        try:
            sol = solver(x0=sym.x0, p=sym.data)
            stats = solver.stats()
            status = _status(stats)
            x = np.array(sol["x"]).ravel()
            iters = int(stats.get("iter_count", 0))
            objective = float(sol["f"])
        except RuntimeError as e:  # CasADi raises on evaluation errors
            return SolveResult(init, SolveStatus.NUMERICAL_ERROR, 0, time.perf_counter() - t0,
                               "ipopt", extras={"error": str(e)})
        out = init
        if np.isfinite(x).all():
            out = symbolic.to_states(nlp, sym.active, x)
        elif status.ok:
            status = SolveStatus.NUMERICAL_ERROR
        return SolveResult(out, status, iters, time.perf_counter() - t0, "ipopt",
                           extras={"objective": objective,
                                   "build_seconds": t1 - t0 if built else 0.0,
                                   "variables": int(len(sym.x0)), "pairs": sym.pairs,
                                   "edge_states": sym.edge_states})
