"""``gauss_newton``: batched Gauss-Newton over residual functions with Jacobians.

The loop (:func:`gauss_newton`) is written once, for numpy and torch arrays alike: it
takes ``residual(z) -> [B, m]`` and ``jacobian(z) -> [m, n]`` (shared by the batch, as
for the linear smoothing factors) or ``[B, m, n]`` (per item, nonlinear factors), and an
injected linear algebra (:class:`LinAlg`). A step solves the (optionally damped) normal
equations ``(J^T J + lambda I) dz = -J^T r``; it stops when the largest step is below
``tol`` (relative) or after ``max_iterations``.

The smoothing backend builds the residuals of f_M, f_G, f_L, f_A per axis (x and y
decouple) with square-root weights folded in, initializes at the anchors with finite-
difference velocities, and, the problem being linear, reaches the optimum in one step.
"""

from __future__ import annotations

import time
from functools import lru_cache
from dataclasses import dataclass
from typing import Any, Callable, Literal

import numpy as np
from pydantic import Field

from mps_opt.factors.smooth import _as_like, _axis_system, _key, axis_system
from mps_opt.kinematics import finite_difference_velocity
from mps_opt.problems import ProblemClass, SmoothingProblem, SolveResult, SolveStatus
from mps_opt.solvers.closed_form import fill_invalid, finite_rows, statuses_from
from mps_opt.solvers.registry import SolverConfig


class GaussNewtonConfig(SolverConfig):
    name: str = "gauss_newton"
    dtype: Literal["float32", "float64"] = "float32"
    max_iterations: int = Field(10, ge=1)
    tol: float = Field(1e-4, gt=0)  # relative to 1 + max |z| (m, recentered)
    damping: float = Field(0.0, ge=0)  # Levenberg-Marquardt lambda (0: plain Gauss-Newton)


@dataclass(frozen=True)
class LinAlg:
    """The array operations the loop needs, for one array library."""

    inv: Callable  # [n, n] -> [n, n]
    solve: Callable  # ([B, n, n], [B, n, 1]) -> [B, n, 1]
    eye: Callable  # (n, like) -> [n, n]
    amax: Callable  # array -> float (max of |x|)


NUMPY = LinAlg(inv=np.linalg.inv, solve=np.linalg.solve,
               eye=lambda n, like: np.eye(n, dtype=like.dtype),
               amax=lambda x: float(np.abs(x).max()) if x.size else 0.0)


@dataclass(frozen=True)
class GNResult:
    z: Any
    iterations: int
    converged: bool
    cost: Any = None  # reserved: 0.5 |r|^2 at z (not computed by default)


def gauss_newton(residual: Callable, jacobian: Callable, z0, linalg: LinAlg = NUMPY,
                 max_iterations: int = 10, tol: float = 1e-6, damping: float = 0.0,
                 shared_step=None) -> GNResult:
    """Minimize 0.5 |r(z)|^2 for a batch z [B, n] (numpy or torch).

    A shared Jacobian [m, n] means a shared normal matrix: it is inverted once
    (``shared_step`` may pass a cached ``J Hinv^T``) and applied to all items as one
    product ``dz = -r @ (J Hinv^T)``. A batched Jacobian [B, m, n] is solved per item.
    """
    z = z0
    converged = False
    it = 0
    K = shared_step
    for it in range(1, max_iterations + 1):
        r = residual(z)
        Jm = jacobian(z)
        if Jm.ndim == 2:
            if K is None:
                H = Jm.T @ Jm
                if damping:
                    H = H + damping * linalg.eye(H.shape[0], H)
                K = Jm @ linalg.inv(H).T
            dz = -(r @ K)  # -(J^T J)^-1 J^T r for every item, one product
        else:
            H = Jm.swapaxes(-1, -2) @ Jm
            if damping:
                H = H + damping * linalg.eye(H.shape[-1], H)
            g = Jm.swapaxes(-1, -2) @ r[..., None]
            dz = -linalg.solve(H, g)[..., 0]
        z = z + dz
        step = linalg.amax(dz)
        scale = 1.0 + linalg.amax(z)
        if step <= tol * scale:
            converged = True
            break
    return GNResult(z, it, converged, None)


def _smoothing_functions(problem_arrays, F: int, weights, cat):
    """Residual r(z) [2B, 3F] of the per-axis smoothing problem (square-root weights
    folded in): ``A z - B d`` of :func:`mps_opt.factors.smooth.axis_system`.

    problem_arrays: anchors [2B, F], goal [2B], p0 [2B], v0 [2B] (one row per axis of a
    trajectory); z [2B, 2F] = [p_1..p_F, v_1..v_F]. numpy takes a fused form written
    into one buffer (tests check it against the operator); other libraries the product.
    """
    a, g, p0, v0 = problem_arrays
    if cat is not np.concatenate:
        A, B = (_as_like(M, a) for M in axis_system(F, weights))
        d = cat([a, g[:, None], p0[:, None], v0[:, None]], 1)  # [2B, F + 3]
        rhs = d @ B.T  # data only: once per solve

        def residual(z):
            return z @ A.T - rhs

        return residual
    sm, sg, sl, sa = (float(np.sqrt(w)) for w in (weights.motion, weights.goal,
                                                  weights.linear_motion,
                                                  weights.velocity_change))
    buf = np.empty((a.shape[0], 3 * F), a.dtype)
    sm_, sg_, sl_, sa_ = (a.dtype.type(x) for x in (sm, sg, sl, sa))
    dt_ = a.dtype.type(weights.dt)

    def residual(z):
        p, v = z[:, :F], z[:, F:]
        rm, rg = buf[:, :F - 1], buf[:, F - 1]
        rl, ra = buf[:, F:2 * F], buf[:, 2 * F:]
        np.subtract(p[:, :-1], a[:, :-1], out=rm)
        rm *= sm_
        np.subtract(p[:, -1], g, out=rg)
        rg *= sg_
        # f_L: p_t - p_{t-1} - dt v_{t-1}
        np.subtract(p[:, 1:], p[:, :-1], out=rl[:, 1:])
        np.subtract(p[:, 0], p0, out=rl[:, 0])
        rl[:, 1:] -= dt_ * v[:, :-1]
        rl[:, 0] -= dt_ * v0
        rl *= sl_
        np.subtract(v[:, 1:], v[:, :-1], out=ra[:, 1:])
        np.subtract(v[:, 0], v0, out=ra[:, 0])
        ra *= sa_
        return buf

    return residual


def to_axis_rows(problem: SmoothingProblem, dtype, recenter: bool = True):
    """Problem arrays as per-axis rows [2B, ...] (recentered on the current position),
    the initial guess z0 [2B, 2F] and the origin [B, 2]."""
    F = problem.horizon
    dtype = np.dtype(dtype)
    B = int(np.prod(problem.batch_shape, dtype=np.int64))
    cur = np.asarray(problem.current).reshape(B, 4)
    origin = np.asarray(cur[:, :2], dtype=np.float64) if recenter else np.zeros((B, 2))
    anchors = np.asarray(problem.anchors).reshape(B, F, 2)
    a = np.empty((B, 2, F), dtype)
    np.subtract(anchors.transpose(0, 2, 1), origin[:, :, None], out=a, casting="same_kind")
    g = (np.asarray(problem.goals).reshape(B, 2) - origin).astype(dtype)
    p0 = (cur[:, :2] - origin).astype(dtype)
    v0 = np.ascontiguousarray(cur[:, 2:], dtype=dtype)
    z0 = np.empty((B, 2, 2, F), dtype)  # [b, axis, kind, t]
    if problem.initial is not None:
        ini = np.asarray(problem.initial).reshape(B, F, 4)
        np.subtract(ini[..., :2].transpose(0, 2, 1), origin[:, :, None], out=z0[:, :, 0],
                    casting="same_kind")
        z0[:, :, 1] = ini[..., 2:].transpose(0, 2, 1)
    else:  # anchors, velocities by finite differences from the current position
        z0[:, :, 0] = a
        finite_difference_velocity(a.swapaxes(1, 2), p0, problem.weights.dt,
                                   out=z0[:, :, 1].swapaxes(1, 2))
    rows = (a.reshape(2 * B, F), g.reshape(2 * B), p0.reshape(2 * B), v0.reshape(2 * B))
    return rows, z0.reshape(2 * B, 2 * F), origin


@lru_cache(maxsize=64)
def shared_step_matrix(key: tuple, damping: float, dtype: str) -> tuple[np.ndarray, np.ndarray]:
    """(J [3F, 2F], J Hinv^T [3F, 2F]) of the smoothing residuals, cached."""
    A, _ = _axis_system(key)
    H = A.T @ A + damping * np.eye(A.shape[1])
    K = A @ np.linalg.inv(H).T
    return A.astype(dtype), K.astype(dtype)


def from_axis_rows(z: np.ndarray, origin: np.ndarray, F: int, bshape) -> np.ndarray:
    B = origin.shape[0]
    z = z.reshape(B, 2, 2, F)  # [b, axis, kind, t]
    out = np.empty((B, F, 4), z.dtype)
    out[..., :2] = z[:, :, 0].transpose(0, 2, 1) + origin[:, None].astype(z.dtype)
    out[..., 2:] = z[:, :, 1].transpose(0, 2, 1)
    return out.reshape(*bshape, F, 4)


class GaussNewtonBackend:
    """Batched Gauss-Newton on the smoothing problem (numpy)."""

    Config = GaussNewtonConfig
    problem_classes = frozenset({ProblemClass.LEAST_SQUARES})

    def __init__(self, config: GaussNewtonConfig | None = None, **options):
        self.config = (config or GaussNewtonConfig()).with_options(options)
        self.name = self.config.name

    def solve(self, problem: SmoothingProblem, **kw) -> SolveResult:
        """``kw``: fields of :class:`GaussNewtonConfig` for this call."""
        t0 = time.perf_counter()
        c = self.config.with_options(kw)
        F = problem.horizon
        ok = finite_rows(problem)
        rows, z0, origin = to_axis_rows(problem, c.dtype)
        bad2 = np.repeat(~ok.reshape(-1), 2)
        if bad2.any():  # keep NaNs out of the batch-wide step size
            rows = tuple(np.where(bad2.reshape(-1, *([1] * (x.ndim - 1))), 0, x).astype(c.dtype)
                         for x in rows)
            z0 = np.where(bad2[:, None], 0, z0).astype(c.dtype)
        residual = _smoothing_functions(rows, F, problem.weights, np.concatenate)
        J, K = shared_step_matrix(_key(F, problem.weights), c.damping, c.dtype)
        res = gauss_newton(residual, lambda z: J, z0, NUMPY, c.max_iterations, c.tol,
                           c.damping, shared_step=K)
        sol = from_axis_rows(res.z, origin, F, problem.batch_shape)
        fill_invalid(sol, problem, ok)
        good = SolveStatus.OPTIMAL if res.converged else SolveStatus.MAX_ITERATIONS
        status, st = statuses_from(ok, good)
        return SolveResult(sol, status, res.iterations, time.perf_counter() - t0, self.name,
                           statuses=st, extras={"converged": res.converged})
