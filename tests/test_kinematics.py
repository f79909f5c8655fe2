"""The one definition of constant velocity, finite-difference velocities and headings."""

from __future__ import annotations

import numpy as np
import pytest

from mps_opt.kinematics import (constant_velocity, finite_difference_states,
                                finite_difference_velocity, heading_from_velocity)


def test_constant_velocity_and_finite_differences_invert_each_other():
    rng = np.random.default_rng(0)
    cur = rng.normal(0, 5, (3, 4, 4))
    s = constant_velocity(cur, 7, 0.1)
    assert s.shape == (3, 4, 7, 4)
    np.testing.assert_allclose(s[..., 2, :2], cur[..., :2] + 0.3 * cur[..., 2:], atol=1e-12)
    fd = finite_difference_states(s[..., :2], cur[..., :2], 0.1)
    np.testing.assert_allclose(fd, s, atol=1e-9)


def test_finite_difference_into_a_strided_buffer_and_on_torch():
    rng = np.random.default_rng(1)
    p = rng.normal(0, 3, (5, 6, 2)).astype(np.float32)
    start = rng.normal(0, 3, (5, 2))  # float64: cast to the positions' dtype first
    ref = finite_difference_velocity(p, start, 0.2)
    assert ref.dtype == np.float32
    np.testing.assert_allclose(ref[:, 0], (p[:, 0] - start.astype(np.float32)) / 0.2, rtol=1e-5)
    buf = np.zeros((5, 2, 6), np.float32)  # a solver's [B, axis, t] layout
    finite_difference_velocity(p, start, 0.2, out=buf.swapaxes(1, 2))
    np.testing.assert_array_equal(buf.swapaxes(1, 2), ref)
    torch = pytest.importorskip("torch")
    got = finite_difference_velocity(torch.as_tensor(p), torch.as_tensor(start), 0.2,
                                     cat=torch.cat)
    np.testing.assert_allclose(got.numpy(), ref, rtol=1e-6, atol=1e-5)


def test_heading_keeps_a_float64_start_heading():
    v = np.array([[0.0, 0.1], [3.0, 3.0]], np.float32)  # slow, then fast
    h = heading_from_velocity(v, np.float64(0.123456789), 0.5)
    assert h[0] == 0.123456789  # held, not rounded to float32
    assert h[1] == pytest.approx(np.pi / 4)
