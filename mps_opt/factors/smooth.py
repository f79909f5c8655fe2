"""The smooth factors f_M, f_G, f_L, f_A: residuals, energies and the linear system.

For one trajectory with states s^t = [x, y, vx, vy], t = 1..F, anchors a^t, goal g and
the known current state s^0 (MISSION.md section 2):

- f_M  r = s_xy^t - a^t,                                  t = 1..F-1
- f_G  r = s_xy^F - g
- f_L  r = s_xy^t - (s_xy^(t-1) + s_v^(t-1) * dt),        t = 1..F
- f_A  r = s_v^t - s_v^(t-1),                             t = 1..F

energy = sum of weight * |r|^2. The residuals are linear in the states and the x and y
axes decouple, so per axis the problem is ``min |A z - B d|^2`` with variables
``z = [p_1..p_F, v_1..v_F]`` (2F) and data ``d = [a_1..a_F, g, p_0, v_0]`` (F + 3; the
column of a_F is zero), square-root weights folded into A and B.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from mps_opt.problems import SmoothingWeights

SMOOTH_FACTORS = ("motion", "goal", "linear_motion", "velocity_change")


def smoothing_residuals(states, anchors, goals, current, weights: SmoothingWeights,
                        cat=np.concatenate):
    """Unweighted residuals of the four smooth factors, batched over leading axes.

    states [..., F, 4], anchors [..., F, 2], goals [..., 2], current [..., 4] (numpy or
    torch; pass ``cat=torch.cat`` for torch). Returns motion [..., F-1, 2], goal [..., 2],
    linear_motion [..., F, 2], velocity_change [..., F, 2].
    """
    prev = cat([current[..., None, :], states[..., :-1, :]], -2)
    return {
        "motion": states[..., :-1, :2] - anchors[..., :-1, :],
        "goal": states[..., -1, :2] - goals,
        "linear_motion": states[..., :2] - (prev[..., :2] + prev[..., 2:] * weights.dt),
        "velocity_change": states[..., 2:] - prev[..., 2:],
    }


def smoothing_energies(states, anchors, goals, current, weights: SmoothingWeights,
                       cat=np.concatenate) -> dict:
    """weight * |r|^2 summed per trajectory: dict factor -> [...]."""
    if cat is not np.concatenate:  # torch and friends: the plain definition
        r = smoothing_residuals(states, anchors, goals, current, weights, cat)
        w = {"motion": weights.motion, "goal": weights.goal,
             "linear_motion": weights.linear_motion, "velocity_change": weights.velocity_change}
        return {k: w[k] * ((v * v).sum(-1) if k == "goal" else (v * v).sum((-1, -2)))
                for k, v in r.items()}
    # numpy: the same sums without materializing the shifted "previous state" array
    s = np.asarray(states)
    dt = s.dtype.type(weights.dt) if s.dtype.kind == "f" else weights.dt
    sq = lambda x: np.einsum("...ij,...ij->...", x, x)  # noqa: E731  sum of squares
    d_m = s[..., :-1, :2] - anchors[..., :-1, :]
    d_g = s[..., -1, :2] - goals
    d_l = s[..., 1:, :2] - s[..., :-1, :2]
    d_l -= dt * s[..., :-1, 2:]
    d_l0 = s[..., 0, :2] - current[..., :2] - dt * current[..., 2:]
    d_a = s[..., 1:, 2:] - s[..., :-1, 2:]
    d_a0 = s[..., 0, 2:] - current[..., 2:]
    return {
        "motion": weights.motion * sq(d_m),
        "goal": weights.goal * (d_g * d_g).sum(-1),
        "linear_motion": weights.linear_motion * (sq(d_l) + (d_l0 * d_l0).sum(-1)),
        "velocity_change": weights.velocity_change * (sq(d_a) + (d_a0 * d_a0).sum(-1)),
    }


def _key(F: int, w: SmoothingWeights) -> tuple:
    return (int(F), float(w.motion), float(w.goal), float(w.linear_motion),
            float(w.velocity_change), float(w.dt))


@lru_cache(maxsize=64)
def _axis_system(key: tuple) -> tuple[np.ndarray, np.ndarray]:
    F, wm, wg, wl, wa, dt = key
    A = np.zeros((3 * F, 2 * F))
    B = np.zeros((3 * F, F + 3))
    P, V = 0, F  # variable offsets
    IG, IP0, IV0 = F, F + 1, F + 2  # data columns
    r = 0
    sm, sg, sl, sa = np.sqrt([wm, wg, wl, wa])
    for t in range(F - 1):  # f_M
        A[r, P + t] = sm
        B[r, t] = sm
        r += 1
    A[r, P + F - 1] = sg  # f_G
    B[r, IG] = sg
    r += 1
    for t in range(F):  # f_L: p_t - p_{t-1} - dt v_{t-1}
        A[r, P + t] = sl
        if t == 0:
            B[r, IP0] = sl
            B[r, IV0] = sl * dt
        else:
            A[r, P + t - 1] = -sl
            A[r, V + t - 1] = -sl * dt
        r += 1
    for t in range(F):  # f_A: v_t - v_{t-1}
        A[r, V + t] = sa
        if t == 0:
            B[r, IV0] = sa
        else:
            A[r, V + t - 1] = -sa
        r += 1
    A.setflags(write=False)
    B.setflags(write=False)
    return A, B


def axis_system(F: int, weights: SmoothingWeights) -> tuple[np.ndarray, np.ndarray]:
    """(A [3F, 2F], B [3F, F+3]) of one axis, square-root weights folded in (read-only)."""
    return _axis_system(_key(F, weights))


@lru_cache(maxsize=64)
def _axis_map(key: tuple) -> np.ndarray:
    A, B = _axis_system(key)
    H = A.T @ A
    try:
        L = np.linalg.cholesky(H)
        M = np.linalg.solve(L.T, np.linalg.solve(L, A.T @ B))
    except np.linalg.LinAlgError:  # degenerate weights: minimum-norm solution
        M = np.linalg.pinv(A) @ B
    M.setflags(write=False)
    return M


def axis_map(F: int, weights: SmoothingWeights) -> np.ndarray:
    """The optimum as a fixed linear map of the data, per axis: z = M d, M [2F, F+3]
    (float64, cached per (F, weights))."""
    return _axis_map(_key(F, weights))


def constant_velocity(current: np.ndarray, F: int, dt: float) -> np.ndarray:
    """[..., F, 4] states rolled out from current [..., 4] at constant velocity."""
    t = (np.arange(1, F + 1, dtype=current.dtype) * dt)[:, None]
    xy = current[..., None, :2] + t * current[..., None, 2:]
    v = np.broadcast_to(current[..., None, 2:], xy.shape)
    return np.concatenate([xy, v], -1)
