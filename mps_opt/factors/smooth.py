"""The smooth factors f_M, f_G, f_L, f_A: their one definition, energies and linear maps.

For one trajectory with states s^t = [x, y, vx, vy], t = 1..F, anchors a^t, goal g and
the known current state s^0 (README, "The model"):

- f_M  r = s_xy^t - a^t,                                  t = 1..F-1
- f_G  r = s_xy^F - g
- f_L  r = s_xy^t - (s_xy^(t-1) + s_v^(t-1) * dt),        t = 1..F
- f_A  r = s_v^t - s_v^(t-1),                             t = 1..F

energy = sum of weight * |r|^2. The residuals are linear in the states and the x and y
axes decouple, so per axis they are ``r = A z - B d`` with variables
``z = [p_1..p_F, v_1..v_F]`` (2F) and data ``d = [a_1..a_F, g, p_0, v_0]`` (F + 3; the
column of a_F is zero). :func:`axis_operator` is the one definition of A and B (and of
which row belongs to which factor); :func:`row_weights` gives each row its weight.
Everything else is derived from it: :func:`axis_system` (square-root weights folded in,
the Gauss-Newton Jacobian), :func:`axis_map` (the closed-form optimum), the QP lowering
(:mod:`mps_opt.lowering`, and through it the CasADi NLP) and :func:`smoothing_residuals`.
:func:`smoothing_energies` (the scorer's hot path, a compiled kernel) and the
Gauss-Newton residual keep their own fused forms; tests check them against the operator.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from mps_opt.problems import SmoothingWeights

SMOOTH_FACTORS = ("motion", "goal", "linear_motion", "velocity_change")


@dataclass(frozen=True)
class AxisOperator:
    """The smoothing residuals of one trajectory and one axis: ``r = A z - B d``
    (unweighted).

    A: [3F, 2F] over z = [p_1..p_F, v_1..v_F] (m, m/s); B: [3F, F + 3] over
    d = [a_1..a_F, g, p_0, v_0]. Rows in the order f_M (F-1), f_G (1), f_L (F), f_A (F);
    ``rows[factor]`` is the slice of a factor's rows. Read-only arrays.
    """

    A: np.ndarray
    B: np.ndarray
    rows: dict

    @property
    def horizon(self) -> int:
        return self.A.shape[1] // 2


def _factor_rows(F: int) -> dict:
    return {"motion": slice(0, F - 1), "goal": slice(F - 1, F),
            "linear_motion": slice(F, 2 * F), "velocity_change": slice(2 * F, 3 * F)}


@lru_cache(maxsize=64)
def _axis_operator(F: int, dt: float) -> AxisOperator:
    A = np.zeros((3 * F, 2 * F))
    B = np.zeros((3 * F, F + 3))
    P, V = 0, F  # variable offsets of p_1 and v_1
    IG, IP0, IV0 = F, F + 1, F + 2  # data columns of g, p_0, v_0
    rows = _factor_rows(F)
    t = np.arange(F - 1)
    m = rows["motion"].start + t  # f_M: p_t - a_t
    A[m, P + t] = 1.0
    B[m, t] = 1.0
    g = rows["goal"].start  # f_G: p_F - g
    A[g, P + F - 1] = 1.0
    B[g, IG] = 1.0
    t = np.arange(F)
    lin = rows["linear_motion"].start + t  # f_L: p_t - p_{t-1} - dt v_{t-1}
    A[lin, P + t] = 1.0
    A[lin[1:], P + t[:-1]] = -1.0
    A[lin[1:], V + t[:-1]] = -dt
    B[lin[0], IP0] = 1.0
    B[lin[0], IV0] = dt
    acc = rows["velocity_change"].start + t  # f_A: v_t - v_{t-1}
    A[acc, V + t] = 1.0
    A[acc[1:], V + t[:-1]] = -1.0
    B[acc[0], IV0] = 1.0
    A.setflags(write=False)
    B.setflags(write=False)
    return AxisOperator(A, B, rows)


def axis_operator(F: int, dt: float) -> AxisOperator:
    """The unweighted residual operator of horizon F and step dt (s), cached."""
    if int(F) < 1:
        raise ValueError(f"smoothing: the horizon must be at least 1 step, got {F}")
    return _axis_operator(int(F), float(dt))


def row_weights(F: int, weights: SmoothingWeights) -> np.ndarray:
    """[3F] the weight of each row of :func:`axis_operator` (float64)."""
    w = np.empty(3 * F)
    for name, rows in _factor_rows(F).items():
        w[rows] = getattr(weights, name)
    return w


def _as_like(M: np.ndarray, x):
    """M as an array of x's library, dtype (and device for torch)."""
    if isinstance(x, np.ndarray):
        return M.astype(x.dtype if x.dtype.kind == "f" else np.float64)
    return x.new_tensor(np.ascontiguousarray(M))  # torch and friends


def smoothing_residuals(states, anchors, goals, current, weights: SmoothingWeights,
                        cat=np.concatenate):
    """Unweighted residuals of the four smooth factors, batched over leading axes, as
    :func:`axis_operator` defines them.

    states [..., F, 4], anchors [..., F, 2], goals [..., 2], current [..., 4] (numpy or
    torch; pass ``cat=torch.cat`` for torch). Returns motion [..., F-1, 2], goal [..., 2],
    linear_motion [..., F, 2], velocity_change [..., F, 2]. A non-finite value spreads to
    every residual of its trajectory and axis (a product with the operator).
    """
    F = states.shape[-2]
    op = axis_operator(F, weights.dt)
    s = states.swapaxes(-1, -2)  # [..., 4, F]
    z = cat([s[..., :2, :], s[..., 2:, :]], -1)  # [..., 2 (axis), 2F]
    d = cat([anchors.swapaxes(-1, -2), goals[..., None], current[..., :2, None],
             current[..., 2:, None]], -1)  # [..., 2, F + 3]
    r = (z @ _as_like(op.A, z).T - d @ _as_like(op.B, z).T).swapaxes(-1, -2)  # [..., 3F, 2]
    out = {k: r[..., op.rows[k], :] for k in SMOOTH_FACTORS}
    out["goal"] = out["goal"][..., 0, :]
    return out


def smoothing_energies(states, anchors, goals, current, weights: SmoothingWeights,
                       cat=np.concatenate) -> dict:
    """weight * |r|^2 summed per trajectory: dict factor -> [...].

    numpy input takes a compiled kernel (one pass over the states, float64 sums: this is
    the scorer's hot path); tests check it against :func:`smoothing_residuals` and
    :func:`smoothing_energies_reference`. Returns float64 arrays for numpy input."""
    if cat is not np.concatenate:  # torch and friends: the plain definition
        r = smoothing_residuals(states, anchors, goals, current, weights, cat)
        return {k: getattr(weights, k) * ((v * v).sum(-1) if k == "goal"
                                          else (v * v).sum((-1, -2))) for k, v in r.items()}
    s = np.asarray(states)
    dtype = np.result_type(s, np.asarray(anchors), np.asarray(goals), np.asarray(current))
    if dtype.kind != "f":
        dtype = np.dtype(np.float64)
    lead = np.broadcast_shapes(s.shape[:-2], np.shape(anchors)[:-2], np.shape(goals)[:-1],
                               np.shape(current)[:-1])
    F = s.shape[-2]
    R = int(np.prod(lead, dtype=np.int64))
    if R == 0 or F == 0:
        return smoothing_energies_reference(states, anchors, goals, current, weights)
    from mps_opt.factors._kernels import smoothing

    def rows(a, tail):  # [R, *tail] contiguous in the common dtype (a copy only if needed)
        return np.ascontiguousarray(np.broadcast_to(np.asarray(a, dtype=dtype),
                                                    lead + tail)).reshape((R,) + tail)

    out = np.empty((4, R), np.float64)
    w = np.array([weights.motion, weights.goal, weights.linear_motion,
                  weights.velocity_change], np.float64)
    smoothing(rows(s, (F, 4)), rows(anchors, (F, 2)), rows(goals, (2,)), rows(current, (4,)),
              w, dtype.type(weights.dt), out)
    return {k: out[i].reshape(lead) for i, k in enumerate(SMOOTH_FACTORS)}


def smoothing_energies_reference(states, anchors, goals, current,
                                 weights: SmoothingWeights) -> dict:
    """:func:`smoothing_energies` in plain numpy (the scorer's form before the compiled
    kernel, kept as the tests' reference); float32 input sums in float32."""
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
    op = axis_operator(F, dt)
    sw = np.sqrt(row_weights(F, SmoothingWeights(wm, wg, wl, wa, dt)))[:, None]
    A, B = sw * op.A, sw * op.B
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
