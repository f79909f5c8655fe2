"""The compiled joint f_C equals its numpy reference on real candidates."""

from __future__ import annotations

import numpy as np

from mps_opt.kinematics import heading_from_velocity
from mps_opt.factors.graph import prepare
from mps_opt.factors.scoring import collision_energy, collision_energy_reference
from mps_opt.build import load_formulation


def _smoothed_candidates(history, seed):
    """(two_step formulation, batch, states, headings) of 20 lane-graph candidates."""
    from mps_opt.proposals.registry import build_proposal

    proposals = build_proposal("lane_graph").propose(history, 80, 20, np.random.default_rng(seed))
    f = load_formulation("two_step")
    batch = prepare(history, proposals, 0.1)
    states = np.asarray(f.smooth(batch).solution)
    K, J, N, F = batch.shape
    h = heading_from_velocity(states[..., 2:], np.broadcast_to(batch.heading0[:, None], (K, J, N)),
                               0.5).astype(np.float32)
    return f, batch, states, h


def test_compiled_collision_energy_equals_reference(real_history):
    f, batch, states, h = _smoothed_candidates(real_history, 0)
    present = batch.present.copy()
    present[0, 3] = False  # an absent agent takes no part
    args = (states[..., :2], h, batch.length, batch.width, f.scorer.fields, present)
    ref = collision_energy_reference(*args)
    got = collision_energy(*args)
    assert ref.max() > 1.0 and (ref > 0).sum() > 100  # the scene has close pairs
    np.testing.assert_allclose(got, ref, rtol=1e-4, atol=1e-5)
    assert got[0, :, 3].max() == 0.0


def test_compiled_obstacle_energy_equals_reference(real_history, real_scenario):
    from mps_opt.factors.graph import edge_index
    from mps_opt.factors.scoring import obstacle_energy, obstacle_energy_reference

    f, batch, states, h = _smoothed_candidates(real_history, 2)
    index = edge_index(real_scenario, batch.origin, f.scorer.edges, 10.0)
    args = (states[..., :2], h, batch.length, batch.width, index, f.scorer.fields, batch.present)
    ref = obstacle_energy_reference(*args)
    got = obstacle_energy(*args)
    assert ref.max() > 1.0 and (ref > 0).sum() > 50
    np.testing.assert_allclose(got, ref, rtol=1e-4, atol=1e-4)


def test_a_kernel_whose_cache_cannot_be_read_is_compiled_afresh(monkeypatch):
    import pickle

    from mps_opt.factors import _kernels

    calls = []

    class Broken:
        py_func = staticmethod(lambda out: out.__setitem__(0, 7.0))

        def __call__(self, *args):
            calls.append(1)
            raise pickle.UnpicklingError("pickle data was truncated")

    broken = Broken()
    monkeypatch.setattr(_kernels.numba, "njit", lambda **kw: (lambda f: f))
    out = np.zeros(1)
    _kernels._launch(broken, (out,))
    assert calls == [1] and out[0] == 7.0
    _kernels._launch(broken, (out,))  # the fresh copy is kept: no second failing call
    assert calls == [1]
    _kernels._UNCACHED.pop(broken)
