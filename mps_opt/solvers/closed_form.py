"""``closed_form``: the smoothing least squares solved as one fixed linear map.

With fixed weights the optimum of f_M + f_G + f_L + f_A is ``z = M d`` per axis (see
:mod:`mps_opt.factors.smooth`); M is factorized once per (F, weights) and cached, and
every trajectory goes through one batched float32 matrix product
``[B, 2F + 8] @ [2F + 8, 4F]`` that reads the anchors as stored and writes the states
[F, 4] as returned (see :func:`_interleaved_map`).

Positions are recentered on each trajectory's current position before the product, so
float32 keeps millimetre accuracy in world coordinates (the problem is translation
equivariant).
"""

from __future__ import annotations

import time
from functools import lru_cache
from typing import Literal

import numpy as np

from mps_opt.factors.smooth import _key
from mps_opt.kinematics import constant_velocity
from mps_opt.problems import ProblemClass, SmoothingProblem, SolveResult, SolveStatus
from mps_opt.solvers.registry import SolverConfig


class ClosedFormConfig(SolverConfig):
    name: str = "closed_form"
    dtype: Literal["float32", "float64"] = "float32"
    recenter: bool = True  # subtract each trajectory's current position first


@lru_cache(maxsize=64)
def _interleaved_map(key: tuple, dtype: str) -> np.ndarray:
    """The per-axis map M [2F, F+3] laid out for the data as callers store it.

    Input row of one trajectory (2F + 8 values): a_1x a_1y .. a_Fx a_Fy, g_x g_y, p0_x p0_y,
    v0_x v0_y, o_x o_y (o: the recentering origin, added back to every position).
    Output row (4F): x_t y_t vx_t vy_t for t = 1..F, i.e. the solution [F, 4] directly.
    Twice the multiply-adds of the per-axis product (the x / y blocks are zero across),
    but no transposition of inputs or outputs, which cost more than the saved FLOPs.
    """
    from mps_opt.factors.smooth import _axis_map

    F = key[0]
    M = _axis_map(key)
    out = np.zeros((2 * F + 8, 4 * F))
    t4 = np.arange(F) * 4
    for ax in range(2):
        for c in range(F + 3):
            out[2 * c + ax, t4 + ax] = M[:F, c]
            out[2 * c + ax, t4 + 2 + ax] = M[F:, c]
        out[2 * F + 6 + ax, t4 + ax] = 1.0  # + origin
    return np.ascontiguousarray(out, dtype=dtype)


def _subtract_points(points: np.ndarray, origin: np.ndarray, out: np.ndarray) -> None:
    """out [B, 2F] = points [B, F, 2] - origin [B, 2], cast to out's dtype.

    Viewed as complex numbers (x + iy) the inner loop runs over F instead of over the
    2 coordinates, which is several times faster than broadcasting a [B, 1, 2] origin."""
    cplx = {np.float32: np.complex64, np.float64: np.complex128}
    pt, ot = cplx.get(points.dtype.type), cplx.get(out.dtype.type)
    if pt is not None and ot is not None and points.strides[-1] == points.itemsize \
            and out.strides[-1] == out.itemsize:
        o = np.ascontiguousarray(origin, dtype=points.dtype).view(pt)  # [B, 1]
        np.subtract(points.view(pt)[..., 0], o, out=out.view(ot), casting="same_kind")
    else:
        np.subtract(points, origin[:, None, :], out=out.reshape(points.shape),
                    casting="same_kind")


def finite_rows(problem: SmoothingProblem) -> np.ndarray:
    """[B...] trajectories with finite anchors, goal and current state (one cheap sum
    per array: non-finite values propagate through the sum)."""
    ok = np.isfinite(problem.anchors.sum(axis=(-2, -1)))
    ok &= np.isfinite(problem.goals.sum(-1)) & np.isfinite(problem.current.sum(-1))
    if problem.valid is not None:
        ok &= problem.valid
    return ok


def fill_invalid(solution: np.ndarray, problem: SmoothingProblem, ok: np.ndarray) -> int:
    """Replace rows that could not be solved by ``initial`` or constant velocity from the
    current state (zeros where that is not finite). Returns how many were replaced."""
    bad = ~ok
    n = int(bad.sum())
    if n == 0:
        return 0
    if problem.initial is not None:
        repl = np.asarray(problem.initial)[bad]
    else:
        cur = np.asarray(problem.current)[bad]
        repl = constant_velocity(cur, problem.horizon, problem.weights.dt)
    solution[bad] = np.where(np.isfinite(repl), repl, 0.0)
    return n


def statuses_from(ok: np.ndarray, good: SolveStatus) -> tuple[SolveStatus, np.ndarray]:
    st = np.where(ok, good.value, SolveStatus.INVALID_INPUT.value).astype(object)
    status = good if ok.all() else (SolveStatus.INVALID_INPUT if not ok.any() else good)
    return status, st


def closed_form_solve(problem: SmoothingProblem, dtype: str = "float32",
                      recenter: bool = True) -> np.ndarray:
    """The optimum [B..., F, 4] (in ``dtype``); rows with non-finite input are NaN/garbage
    (the caller masks them)."""
    F = problem.horizon
    bshape = problem.batch_shape
    B = int(np.prod(bshape, dtype=np.int64))
    Mk = _interleaved_map(_key(F, problem.weights), dtype)
    anchors = np.asarray(problem.anchors).reshape(B, F, 2)
    cur = np.asarray(problem.current).reshape(B, 4)
    goals = np.asarray(problem.goals).reshape(B, 2)
    D = np.empty((B, 2 * F + 8), dtype)  # one copy of the data, in its natural layout
    if recenter:
        origin = cur[:, :2]
        _subtract_points(anchors, origin, D[:, :2 * F])
        D[:, 2 * F:2 * F + 2] = goals - origin
        D[:, 2 * F + 2:2 * F + 4] = 0.0
        D[:, 2 * F + 6:] = origin
    else:
        D[:, :2 * F] = anchors.reshape(B, 2 * F)
        D[:, 2 * F:2 * F + 2] = goals
        D[:, 2 * F + 2:2 * F + 4] = cur[:, :2]
        D[:, 2 * F + 6:] = 0.0
    D[:, 2 * F + 4:2 * F + 6] = cur[:, 2:]
    with np.errstate(invalid="ignore", over="ignore"):  # non-finite rows are masked later
        out = D @ Mk  # [B, 4F] = [B, F, (x, y, vx, vy)]
    return out.reshape(*bshape, F, 4)


class ClosedFormBackend:
    """Exact smoothing optimum by the cached linear map (numpy)."""

    Config = ClosedFormConfig
    problem_classes = frozenset({ProblemClass.LEAST_SQUARES})

    def __init__(self, config: ClosedFormConfig | None = None, **options):
        self.config = (config or ClosedFormConfig()).with_options(options)
        self.name = self.config.name

    def solve(self, problem: SmoothingProblem, **kw) -> SolveResult:
        """``kw``: fields of :class:`ClosedFormConfig` for this call."""
        cfg = self.config.with_options(kw)
        t0 = time.perf_counter()
        try:
            ok = finite_rows(problem)
            sol = closed_form_solve(problem, cfg.dtype, cfg.recenter)
            fill_invalid(sol, problem, ok)
        except (ValueError, FloatingPointError, np.linalg.LinAlgError) as e:
            # shapes we cannot interpret: a status, not an exception mid-rollout
            return SolveResult(np.asarray(problem.initial) if problem.initial is not None
                               else np.zeros((*problem.batch_shape, problem.horizon, 4)),
                               SolveStatus.INVALID_INPUT, 0, time.perf_counter() - t0,
                               self.name, extras={"error": str(e)})
        status, st = statuses_from(ok, SolveStatus.OPTIMAL)
        return SolveResult(sol, status, 1, time.perf_counter() - t0, self.name, statuses=st)
