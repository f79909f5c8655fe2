"""Point-mass kinematics shared by every layer: constant-velocity continuation, velocities
by finite differences, and the heading of a moving state.

States are ``[x, y, vx, vy]`` (m, m/s); step t = 1..F lies ``t * dt`` seconds after the
current state (t = 0). numpy only (the finite difference also takes torch tensors).
"""

from __future__ import annotations

import numpy as np


def constant_velocity_positions(xy: np.ndarray, velocity: np.ndarray, horizon: int,
                                dt: float) -> np.ndarray:
    """[..., F, 2] positions ``xy + velocity * t``, t = dt * (1..F), from xy and velocity
    [..., 2] (float32 when both are float32, else float64)."""
    xy, velocity = np.asarray(xy), np.asarray(velocity)
    dtype = np.result_type(xy.dtype, velocity.dtype, np.float32)
    t = np.arange(1, horizon + 1, dtype=dtype) * dt
    out = velocity[..., None, :] * t[:, None]  # one allocation of the result
    out += xy[..., None, :]
    return out


def constant_velocity(current: np.ndarray, horizon: int, dt: float) -> np.ndarray:
    """[..., F, 4] states rolled out from current [..., 4] at constant velocity."""
    current = np.asarray(current)
    xy = constant_velocity_positions(current[..., :2], current[..., 2:], horizon, dt)
    v = np.broadcast_to(current[..., None, 2:], xy.shape)
    return np.concatenate([xy, v], -1)


def finite_difference_velocity(positions, start, dt: float, out=None, cat=np.concatenate):
    """[..., F, 2] velocities ``(p_t - p_(t-1)) / dt`` of positions [..., F, 2] that follow
    the position ``start`` [..., 2] (p_0, broadcast over the batch), computed as the
    difference times ``1 / dt`` in the positions' dtype (start is cast to it first).

    numpy: written into ``out`` when given (e.g. a strided view of a solver's buffer).
    Other array libraries (torch): pass ``cat=torch.cat``."""
    if cat is not np.concatenate:
        prev = cat([start.to(positions.dtype).expand(positions[..., 0, :].shape)[..., None, :],
                    positions[..., :-1, :]], -2)
        return (positions - prev) * (1.0 / dt)
    p = np.asarray(positions)
    out = np.empty(p.shape, p.dtype) if out is None else out
    np.subtract(p[..., 1:, :], p[..., :-1, :], out=out[..., 1:, :])
    np.subtract(p[..., 0, :], np.asarray(start).astype(p.dtype, copy=False), out=out[..., 0, :])
    out *= p.dtype.type(1.0 / dt)
    return out


def finite_difference_states(positions: np.ndarray, start: np.ndarray, dt: float) -> np.ndarray:
    """[..., F, 4] positions [..., F, 2] as states, velocities by
    :func:`finite_difference_velocity` from ``start`` [..., 2]."""
    p = np.asarray(positions)
    return np.concatenate([p, finite_difference_velocity(p, start, dt)], -1)


def heading_from_velocity(velocity, heading0, min_speed: float = 0.5) -> np.ndarray:
    """[..., F] headings of states with velocity [..., F, 2]: the velocity direction,
    held from the previous step (from heading0 [...] before the first) when the speed is
    below ``min_speed`` (m/s). Wrapped to [-pi, pi]; dtype of velocity and heading0
    together (a float64 heading0 is not rounded to float32)."""
    v = np.asarray(velocity)
    F = v.shape[-2]
    raw = np.arctan2(v[..., 1], v[..., 0])
    fast = (v[..., 0] ** 2 + v[..., 1] ** 2) >= min_speed * min_speed
    idx = np.where(fast, np.arange(F), -1)
    idx = np.maximum.accumulate(idx, axis=-1)  # last fast step so far (forward fill)
    held = np.take_along_axis(raw, np.maximum(idx, 0), axis=-1)
    h0 = np.asarray(heading0)
    h0 = np.broadcast_to(h0[..., None], raw.shape)
    return np.where(idx >= 0, held, h0)
