"""Finite-difference kinematics of the official metric (central differences, NaN ends)."""

from __future__ import annotations

import numpy as np


def central_diff(values: np.ndarray) -> np.ndarray:
    """[..., T] -> [..., T]: (f[t+1] - f[t-1]) / 2, NaN at both ends."""
    out = np.full(values.shape, np.nan)
    out[..., 1:-1] = (values[..., 2:] - values[..., :-2]) / 2.0
    return out


def central_and(valid: np.ndarray) -> np.ndarray:
    """[..., T] bool -> valid[t-1] & valid[t+1], False at both ends."""
    out = np.zeros(valid.shape, dtype=bool)
    out[..., 1:-1] = valid[..., 2:] & valid[..., :-2]
    return out


def wrap_angle(angle: np.ndarray) -> np.ndarray:
    """Into [-pi, pi)."""
    return (angle + np.pi) % (2 * np.pi) - np.pi


def kinematic_features(x, y, z, heading, dt: float):
    """Linear speed (3-D norm, m/s), linear acceleration (m/s^2), angular speed (rad/s),
    angular acceleration (rad/s^2), each shaped like the [..., T] inputs.

    Heading differences are wrapped after doubling the 2-step difference (so the 1-step
    delta is the acute one), as the official code does.
    """
    d = np.stack([central_diff(x), central_diff(y), central_diff(z)])
    speed = np.sqrt((d * d).sum(axis=0)) / dt
    accel = central_diff(speed) / dt
    dh_step = wrap_angle(central_diff(heading) * 2.0) / 2.0
    d2h_step = wrap_angle(central_diff(dh_step) * 2.0) / 2.0
    return speed, accel, dh_step / dt, d2h_step / dt**2


def kinematic_validity(valid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Validity of speeds (central AND once) and accelerations (twice)."""
    speed_valid = central_and(valid)
    return speed_valid, central_and(speed_valid)
