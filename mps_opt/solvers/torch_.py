"""``closed_form_torch`` and ``gauss_newton_torch``: the numpy backends on torch tensors.

torch is imported only when a backend is instantiated. Inputs may be numpy arrays (the
result is numpy) or torch tensors (the result stays a tensor on ``device``). The same
cached linear map (:mod:`mps_opt.factors.smooth`) and the same Gauss-Newton loop
(:func:`mps_opt.solvers.gauss_newton.gauss_newton`) are used, so CPU and GPU give the
numpy answer to float tolerance.
"""

from __future__ import annotations

import time
from typing import Literal

import numpy as np
from pydantic import Field

from mps_opt.factors.smooth import _axis_map, _axis_system, _key
from mps_opt.kinematics import finite_difference_velocity
from mps_opt.problems import ProblemClass, SmoothingProblem, SolveResult, SolveStatus
from mps_opt.solvers.closed_form import fill_invalid, statuses_from
from mps_opt.solvers.gauss_newton import LinAlg, _smoothing_functions, gauss_newton
from mps_opt.solvers.registry import SolverConfig


# torch intra-op threads (process-wide, set when a backend is built; 0 leaves torch's
# choice). 1 by default: on the shared 2-core machine 2 OpenMP threads made these small
# products 100x slower (0.18 s vs 1.4 ms for 250 trajectories, measured).
_THREADS_DOC = "torch.set_num_threads when built (0: leave as is)"


class ClosedFormTorchConfig(SolverConfig):
    name: str = "closed_form_torch"
    dtype: Literal["float32", "float64"] = "float32"
    device: str = "cpu"
    threads: int = Field(1, ge=0, description=_THREADS_DOC)


class GaussNewtonTorchConfig(SolverConfig):
    name: str = "gauss_newton_torch"
    dtype: Literal["float32", "float64"] = "float32"
    device: str = "cpu"
    threads: int = Field(1, ge=0, description=_THREADS_DOC)
    max_iterations: int = Field(10, ge=1)
    tol: float = Field(1e-4, gt=0)
    damping: float = Field(0.0, ge=0)


def _torch():
    import torch

    return torch


class _TorchBase:
    problem_classes = frozenset({ProblemClass.LEAST_SQUARES})

    def __init__(self, config):
        self.config = config
        self.name = config.name
        self.torch = _torch()
        if config.threads and self.torch.get_num_threads() != config.threads:
            self.torch.set_num_threads(config.threads)
        self.dtype = getattr(self.torch, config.dtype)
        self.device = self.torch.device(config.device)
        self._maps: dict = {}

    def _for_call(self, kw):
        """(backend, config) of one call with per-call options ``kw``: this backend, or a
        fresh one when the options change what is fixed at construction (dtype, device,
        threads: the tensors and cached maps are built for those)."""
        cfg = self.config.with_options(kw)
        fixed = ("dtype", "device", "threads")
        if any(getattr(cfg, k) != getattr(self.config, k) for k in fixed):
            return type(self)(cfg), cfg
        return self, cfg

    def _t(self, x):
        t = self.torch
        if isinstance(x, t.Tensor):
            return x.to(self.device, self.dtype)
        x = np.asarray(x)
        if not x.flags.writeable:  # torch refuses read-only memory: copy once
            x = np.array(x)
        return t.as_tensor(x, device=self.device).to(self.dtype)

    def _inputs(self, problem: SmoothingProblem):
        """Recentered per-axis rows on the device: a [B, 2, F], g, p0, v0 [B, 2], origin."""
        t = self.torch
        F = problem.horizon
        anchors = self._t(problem.anchors).reshape(-1, F, 2)
        cur = self._t(problem.current).reshape(-1, 4)
        goals = self._t(problem.goals).reshape(-1, 2)
        # recenter in float64 before the cast would be ideal; world coordinates in float32
        # lose ~1e-3 m, so subtract on the caller's precision first
        if not isinstance(problem.anchors, t.Tensor) and np.asarray(problem.anchors).dtype == np.float64:
            c64 = np.asarray(problem.current).reshape(-1, 4)[:, :2]
            anchors = self._t(np.asarray(problem.anchors).reshape(-1, F, 2) - c64[:, None])
            goals = self._t(np.asarray(problem.goals).reshape(-1, 2) - c64)
            origin = t.as_tensor(c64, device=self.device)
        else:
            origin = cur[:, :2].clone()
            anchors = anchors - origin[:, None]
            goals = goals - origin
        ok = t.isfinite(anchors.sum((-2, -1))) & t.isfinite(goals.sum(-1)) & t.isfinite(cur.sum(-1))
        if problem.valid is not None:
            v = problem.valid
            v = v.reshape(-1).bool().to(self.device) if isinstance(v, t.Tensor) else \
                t.as_tensor(np.asarray(v, bool).reshape(-1), device=self.device)
            ok &= v
        zero = t.zeros((), dtype=self.dtype, device=self.device)
        anchors = t.where(ok[:, None, None], anchors, zero)
        goals = t.where(ok[:, None], goals, zero)
        v0 = t.where(ok[:, None], cur[:, 2:], zero)
        return anchors, goals, v0, origin, ok

    def _output(self, z, origin, ok, problem: SmoothingProblem):
        """z [B, 2(axis), 2(kind), F] -> solution [B..., F, 4] in the caller's frame."""
        t = self.torch
        F = problem.horizon
        pos = z[:, :, 0].transpose(1, 2) + origin[:, None].to(z.dtype)
        vel = z[:, :, 1].transpose(1, 2)
        sol = t.cat([pos, vel], -1).reshape(*problem.batch_shape, F, 4)
        okn = ok.cpu().numpy().reshape(problem.batch_shape)
        if isinstance(problem.anchors, t.Tensor):
            return sol, okn
        sol = sol.cpu().numpy()
        fill_invalid(sol, problem, okn)
        return sol, okn


class ClosedFormTorchBackend(_TorchBase):
    """The cached linear map applied with one torch matmul."""

    Config = ClosedFormTorchConfig

    def __init__(self, config: ClosedFormTorchConfig | None = None, **options):
        super().__init__((config or ClosedFormTorchConfig()).with_options(options))

    def _map(self, key):
        if key not in self._maps:
            self._maps[key] = self.torch.as_tensor(
                np.ascontiguousarray(_axis_map(key).T), device=self.device).to(self.dtype)
        return self._maps[key]

    def solve(self, problem: SmoothingProblem, **kw) -> SolveResult:
        """``kw``: fields of :class:`ClosedFormTorchConfig` for this call."""
        if kw:
            backend, _ = self._for_call(kw)
            if backend is not self:
                return backend.solve(problem)
        t0 = time.perf_counter()
        t = self.torch
        F = problem.horizon
        with t.no_grad():
            a, g, v0, origin, ok = self._inputs(problem)
            B = a.shape[0]
            D = t.cat([a.transpose(1, 2), g[:, :, None], t.zeros_like(g)[:, :, None],
                       v0[:, :, None]], -1)  # [B, 2, F + 3]
            z = (D.reshape(2 * B, F + 3) @ self._map(_key(F, problem.weights)))
            sol, okn = self._output(z.reshape(B, 2, 2, F), origin, ok, problem)
        status, st = statuses_from(okn, SolveStatus.OPTIMAL)
        return SolveResult(sol, status, 1, time.perf_counter() - t0, self.name, statuses=st)


class GaussNewtonTorchBackend(_TorchBase):
    """The Gauss-Newton loop on torch tensors."""

    Config = GaussNewtonTorchConfig

    def __init__(self, config: GaussNewtonTorchConfig | None = None, **options):
        super().__init__((config or GaussNewtonTorchConfig()).with_options(options))
        t = self.torch
        self.linalg = LinAlg(inv=t.linalg.inv, solve=t.linalg.solve,
                             eye=lambda n, like: t.eye(n, dtype=like.dtype, device=like.device),
                             amax=lambda x: float(x.abs().max()) if x.numel() else 0.0)

    def solve(self, problem: SmoothingProblem, **kw) -> SolveResult:
        """``kw``: fields of :class:`GaussNewtonTorchConfig` for this call."""
        backend, c = self._for_call(kw)
        if backend is not self:
            return backend.solve(problem)
        t0 = time.perf_counter()
        t = self.torch
        F = problem.horizon
        key = _key(F, problem.weights)
        with t.no_grad():
            a, g, v0, origin, ok = self._inputs(problem)
            B = a.shape[0]
            p0 = t.zeros_like(g)
            if problem.initial is not None:
                ini = self._t(problem.initial).reshape(B, F, 4)
                zp = (ini[..., :2] - origin[:, None].to(self.dtype)).transpose(1, 2)
                zv = ini[..., 2:].transpose(1, 2)
                zp = t.where(ok[:, None, None], zp, 0)
                zv = t.where(ok[:, None, None], zv, 0)
            else:  # anchors, finite-difference velocities from the current position
                zp = a.transpose(1, 2)
                zv = finite_difference_velocity(a, p0, problem.weights.dt,
                                                cat=t.cat).transpose(1, 2)
            z0 = t.stack([zp, zv], 2).reshape(2 * B, 2 * F)
            rows = (a.transpose(1, 2).reshape(2 * B, F), g.reshape(2 * B), p0.reshape(2 * B),
                    v0.reshape(2 * B))
            residual = _smoothing_functions(rows, F, problem.weights, t.cat)
            J = t.as_tensor(np.array(_axis_system(key)[0]), device=self.device).to(self.dtype)
            res = gauss_newton(residual, lambda z: J, z0, self.linalg, c.max_iterations,
                               c.tol, c.damping)
            sol, okn = self._output(res.z.reshape(B, 2, 2, F), origin, ok, problem)
        good = SolveStatus.OPTIMAL if res.converged else SolveStatus.MAX_ITERATIONS
        status, st = statuses_from(okn, good)
        return SolveResult(sol, status, res.iterations, time.perf_counter() - t0, self.name,
                           statuses=st, extras={"converged": res.converged})
