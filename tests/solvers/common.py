"""Shared helpers of the solver (and formulation) tests: the registry-driven backend
params, random and real-scenario smoothing problems, and two independent dense
least-squares references (built from the residual definitions of MISSION.md, not from
the lowering or the maps under test)."""

from __future__ import annotations

from pathlib import Path
from typing import Callable

import numpy as np
import pytest

from mps_opt.problems import SmoothingProblem, SmoothingWeights

DATA = Path(__file__).resolve().parents[1] / "data"
REPO_ROOT = Path(__file__).resolve().parents[2]
REAL = DATA / "637f20cafde22ff8.tfrecord"

# Option sets a backend is tested under instead of its defaults alone: cvxpy once per
# conic/QP solver it can drive (one that is not installed is skipped at run time).
VARIANTS: dict[str, list[dict]] = {
    "cvxpy": [{"solver": "CLARABEL"}, {"solver": "OSQP"}, {"solver": "SCS"}],
}
# Backends that declare no problem classes because they wrap another backend, with the
# options that make them a pass-through over ``inner``: they are tested wrapping the first
# available backend of each problem class (what they add is tested on its own).
WRAPPERS: dict[str, Callable[[str], dict]] = {
    "faulty": lambda inner: {"inner": inner, "fraction": 0.0},
}


def _label(name: str, opts: dict) -> str:
    if "inner" in opts:
        return f"{name}-{opts['inner']}"
    return name + "".join(f"-{str(v).lower()}" for v in opts.values())


def _unavailable(name: str) -> str | None:
    """Why backend ``name`` cannot be built here (None when it can)."""
    from mps_opt.errors import BackendUnavailable
    from mps_opt.solvers import registry

    try:
        registry.backend_class(name)
    except BackendUnavailable as e:
        return str(e)
    return None


def backend_params(problem_class=None):
    """pytest params (name, options) of every backend in the registry that declares
    ``problem_class`` (every backend when None), each option set of ``VARIANTS``, and the
    wrappers of ``WRAPPERS`` over the first available backend of the class. Backends that
    are not installed are skipped with the registry's reason; a new backend is picked up
    without editing any list."""
    from mps_opt.errors import BackendUnavailable
    from mps_opt.problems import ProblemClass
    from mps_opt.solvers import registry

    pc = None if problem_class is None else ProblemClass(problem_class)
    out = []
    for name in registry.all_backends():
        try:
            classes = registry.problem_classes(name)
        except BackendUnavailable as e:  # its module is missing: classes unknown
            out.append(pytest.param(name, {}, id=name, marks=pytest.mark.skip(reason=str(e))))
            continue
        if name in WRAPPERS:
            inner = [n for n in (registry.available_backends() if pc is None
                                 else registry.backends_for(pc)) if n not in WRAPPERS]
            if inner:
                opts = WRAPPERS[name](inner[0])
                out.append(pytest.param(name, opts, id=_label(name, opts)))
            continue
        if pc is not None and pc not in classes:
            continue
        why = _unavailable(name)
        marks = [pytest.mark.skip(reason=why)] if why else []
        for opts in VARIANTS.get(name, [{}]):
            out.append(pytest.param(name, opts, id=_label(name, opts), marks=marks))
    return out


def make_backend(name: str, opts: dict):
    """The backend, or a skip with the reason when an option names something not
    installed here (e.g. a cvxpy solver)."""
    from mps_opt.errors import BackendUnavailable
    from mps_opt.solvers import registry

    try:
        return registry.get_backend(name, **opts)
    except BackendUnavailable as e:
        pytest.skip(str(e))


def random_smoothing(B: int, F: int, seed: int = 0) -> SmoothingProblem:
    rng = np.random.default_rng(seed)
    cur = rng.normal(size=(B, 4)) * [300.0, 300.0, 6.0, 6.0]
    steps = cur[:, None, 2:] * 0.1 + rng.normal(scale=0.4, size=(B, F, 2))
    anchors = cur[:, None, :2] + np.cumsum(steps, axis=1)
    goals = anchors[:, -1] + rng.normal(scale=1.0, size=(B, 2))
    return SmoothingProblem(anchors, goals, cur)


def real_smoothing(F: int = 40) -> SmoothingProblem:
    """Logged futures of the sim agents valid over the horizon as anchors."""
    from mps_opt.data.agents import sim_agent_indices
    from mps_opt.data.loading import load_scenario

    sc = load_scenario(REAL)
    idx = sim_agent_indices(sc)
    tr = sc.tracks
    now = sc.current_time_index
    ok = tr.valid[idx, now:now + F + 1].all(1)
    idx = idx[ok]
    xy = np.stack([tr.x[idx], tr.y[idx]], -1)
    cur = np.concatenate([xy[:, now], np.stack([tr.vx[idx, now], tr.vy[idx, now]], -1)], -1)
    anchors = xy[:, now + 1:now + 1 + F]
    return SmoothingProblem(anchors, anchors[:, -1].copy(), cur)


def dense_reference(problem: SmoothingProblem) -> np.ndarray:
    """[B, F, 4] optimum by np.linalg.lstsq on residuals written out step by step."""
    w: SmoothingWeights = problem.weights
    F = problem.horizon
    out = []
    for a, g, c in zip(problem.anchors, problem.goals, problem.current):
        def residuals(x, a=a, g=g, c=c):
            s = x.reshape(F, 4)
            r, sw = [], []
            for t in range(F - 1):
                r += list(s[t, :2] - a[t]); sw += [np.sqrt(w.motion)] * 2
            r += list(s[F - 1, :2] - g); sw += [np.sqrt(w.goal)] * 2
            prev = c
            for t in range(F):
                r += list(s[t, :2] - prev[:2] - prev[2:] * w.dt); sw += [np.sqrt(w.linear_motion)] * 2
                r += list(s[t, 2:] - prev[2:]); sw += [np.sqrt(w.velocity_change)] * 2
                prev = s[t]
            return np.array(r) * np.array(sw)

        # linear residuals: the Jacobian from unit steps is exact
        x0 = np.zeros(4 * F)
        x0[0::4], x0[1::4] = c[0], c[1]
        r0 = residuals(x0)
        Jm = np.stack([residuals(x0 + e) - r0 for e in np.eye(4 * F)], 1)
        dx = np.linalg.lstsq(Jm, -r0, rcond=None)[0]
        out.append((x0 + dx).reshape(F, 4))
    return np.array(out)


def relative_deviation(x: np.ndarray, ref: np.ndarray, current: np.ndarray) -> float:
    """max |x - ref| / max |ref - current position| (positions local to s^0, so world
    coordinates in the thousands do not make the test lax)."""
    loc = np.array(ref, dtype=float)
    loc[..., :2] -= current[..., None, :2]
    return float(np.abs(np.asarray(x) - ref).max() / np.abs(loc).max())


def dense_reference_nd(problem: SmoothingProblem) -> np.ndarray:
    """[B..., F, 4] optimum by scipy lstsq on the full (x, y, vx, vy) residual vector of
    each trajectory: one dense least squares per trajectory, assembled row by row from
    the factor definitions (independent of mps_opt.factors.smooth)."""
    from scipy.linalg import lstsq

    w = problem.weights
    F = problem.horizon
    A_ = np.asarray(problem.anchors, dtype=np.float64).reshape(-1, F, 2)
    G_ = np.asarray(problem.goals, dtype=np.float64).reshape(-1, 2)
    C_ = np.asarray(problem.current, dtype=np.float64).reshape(-1, 4)
    out = np.empty((len(A_), F, 4))
    n = 4 * F
    var = lambda t, c: 4 * t + c  # noqa: E731  state t (0-based step), component c
    for b in range(len(A_)):
        rows, rhs = [], []

        def add(coefs, value, weight):
            r = np.zeros(n)
            for idx, cf in coefs:
                r[idx] += cf
            rows.append(np.sqrt(weight) * r)
            rhs.append(np.sqrt(weight) * value)

        for t in range(F):
            for c in range(2):
                if t < F - 1:
                    add([(var(t, c), 1.0)], A_[b, t, c], w.motion)
                else:
                    add([(var(t, c), 1.0)], G_[b, c], w.goal)
                if t == 0:
                    add([(var(0, c), 1.0)], C_[b, c] + w.dt * C_[b, 2 + c], w.linear_motion)
                    add([(var(0, 2 + c), 1.0)], C_[b, 2 + c], w.velocity_change)
                else:
                    add([(var(t, c), 1.0), (var(t - 1, c), -1.0), (var(t - 1, 2 + c), -w.dt)],
                        0.0, w.linear_motion)
                    add([(var(t, 2 + c), 1.0), (var(t - 1, 2 + c), -1.0)], 0.0,
                        w.velocity_change)
        x = lstsq(np.array(rows), np.array(rhs))[0]
        out[b] = x.reshape(F, 4)
    return out.reshape(*problem.batch_shape, F, 4)


def random_problem(shape=(3, 5), F=20, seed=0, weights=SmoothingWeights()) -> SmoothingProblem:
    rng = np.random.default_rng(seed)
    cur = np.concatenate([rng.uniform(-50, 50, shape + (2,)), rng.normal(0, 5, shape + (2,))], -1)
    anchors = cur[..., None, :2] + rng.normal(0, 3, shape + (F, 2)).cumsum(-2)
    goals = anchors[..., -1, :] + rng.normal(0, 1, shape + (2,))
    return SmoothingProblem(anchors, goals, cur, weights)
