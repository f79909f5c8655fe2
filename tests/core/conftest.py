"""Fixtures of the core-smooth tests: smoothing problems and an independent dense
least-squares reference built from the residual definitions of MISSION.md."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from mps_opt.problems import SmoothingProblem, SmoothingWeights

DATA = Path(__file__).resolve().parents[1] / "data"
REAL = DATA / "637f20cafde22ff8.tfrecord"


def dense_reference(problem: SmoothingProblem) -> np.ndarray:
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


@pytest.fixture(scope="session")
def real_scenario():
    from mps_opt.data.loading import load_scenario

    return load_scenario(REAL)


@pytest.fixture(scope="session")
def real_history(real_scenario):
    from mps_opt.data.agents import sim_agent_indices
    from mps_opt.scene import initial_history

    return initial_history(real_scenario, sim_agent_indices(real_scenario), 2)
