"""The compiled joint f_C equals its numpy reference on real candidates."""

from __future__ import annotations

import numpy as np
import pytest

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


@pytest.mark.parametrize("run, options", [("launch", {"parallel": True}),
                                          ("run_serial", {"nogil": True})])
def test_a_kernel_whose_cache_cannot_be_read_is_compiled_afresh(monkeypatch, run, options):
    import pickle

    from mps_opt import compiled

    calls = []
    compiled_with = []

    class Broken:
        py_func = staticmethod(lambda out: out.__setitem__(0, 7.0))

        def __call__(self, *args):
            calls.append(1)
            raise pickle.UnpicklingError("pickle data was truncated")

    broken = Broken()

    def njit(**kw):
        compiled_with.append(kw)
        return lambda f: f

    monkeypatch.setattr(compiled.numba, "njit", njit)
    out = np.zeros(1)
    getattr(compiled, run)(broken, (out,))
    assert calls == [1] and out[0] == 7.0 and compiled_with == [options]
    getattr(compiled, run)(broken, (out,))  # the fresh copy is kept: no second failing call
    assert calls == [1]
    compiled._UNCACHED.pop(broken)


def test_scorer_equals_its_numpy_reference(real_history, real_scenario):
    """The compiled scorer (headings, f_O, f_C and the smooth factors in kernels) against
    the numpy forms it replaced, per agent and factor, on real smoothed candidates; with
    an absent agent and one slow agent (its heading is held from heading0)."""
    import dataclasses

    f, batch, states, _ = _smoothed_candidates(real_history, 1)
    present = batch.present.copy()
    present[0, 4] = False
    batch = dataclasses.replace(batch, present=present)
    _, e0 = f.scorer.energies_reference(states, batch, real_scenario)
    slow = int(np.argmax(e0["obstacle"][0].max(0) + e0["collision"][0].max(0)))
    assert slow != 4
    states = states.copy()
    states[0, :, slow, :, 2:] *= 0.01  # below min_speed: heading held
    got_t, got = f.scorer.energies(states, batch, real_scenario)
    ref_t, ref = f.scorer.energies_reference(states, batch, real_scenario)
    for k in ref:
        assert ref[k].max() > 0.1, k  # every factor is exercised
        np.testing.assert_allclose(got[k], ref[k], rtol=1e-4, atol=1e-4, err_msg=k)
        np.testing.assert_allclose(got_t[k], ref_t[k], rtol=1e-4, atol=1e-3, err_msg=k)
        assert got[k][0, :, 4].max() == 0.0, k
    assert ref["obstacle"][0, :, slow].max() > 0 or ref["collision"][0, :, slow].max() > 0


def test_field_energies_sparse_map_and_switches(real_history, real_scenario):
    """The cell lookup by binary search (maps too large for a dense row map) gives the
    dense map's f_O; no index / collision=False give zeros for that factor."""
    import dataclasses

    from mps_opt.factors.graph import edge_index
    from mps_opt.factors.scoring import field_energies

    f, batch, states, _ = _smoothed_candidates(real_history, 3)
    index = edge_index(real_scenario, batch.origin, f.scorer.edges, 10.0)
    sparse = dataclasses.replace(index, occupied=dataclasses.replace(index.occupied, dense=None))
    args = (states, batch.heading0, batch.length, batch.width)
    ob, col = field_energies(*args, index, f.scorer.fields, batch.present)
    ob_s, col_s = field_energies(*args, sparse, f.scorer.fields, batch.present)
    assert ob.max() > 1.0 and col.max() > 1.0
    np.testing.assert_array_equal(ob_s, ob)
    np.testing.assert_array_equal(col_s, col)
    ob_n, col_n = field_energies(*args, None, f.scorer.fields, batch.present, collision=False)
    assert not ob_n.any() and not col_n.any()
