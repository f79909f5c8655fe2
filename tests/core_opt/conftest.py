"""Shared problems of the core-opt tests: random and real-scenario smoothing problems,
and an independent dense least-squares reference (built from the residual definitions
of MISSION.md, not from the lowering under test)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from mps_opt.problems import SmoothingProblem, SmoothingWeights

DATA = Path(__file__).resolve().parents[1] / "data"
REAL = DATA / "637f20cafde22ff8.tfrecord"

# Each QP/NLP backend with its options, as tested (cvxpy once per installed solver).
QP_BACKENDS = [("osqp", {}), ("clarabel", {}), ("ipopt", {}),
               ("cvxpy", {"solver": "CLARABEL"}), ("cvxpy", {"solver": "OSQP"}),
               ("cvxpy", {"solver": "SCS"})]


def backend_params():
    from mps_opt.solvers.registry import available_backends

    out = []
    avail = set(available_backends())
    for name, opts in QP_BACKENDS:
        marks = []
        if name not in avail:
            marks.append(pytest.mark.skip(reason=f"{name} not installed"))
        elif name == "cvxpy":
            import cvxpy as cp

            if opts["solver"] not in cp.installed_solvers():
                marks.append(pytest.mark.skip(reason=f"cvxpy {opts['solver']} not installed"))
        label = name + ("-" + opts["solver"].lower() if "solver" in opts else "")
        out.append(pytest.param(name, opts, id=label, marks=marks))
    return out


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
