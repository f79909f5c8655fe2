"""scp's compiled near-pair pass agrees with its numpy reference to the bit: on the
candidates of a real scene's refinement, and on random boxes (discs, absent agents,
coincident centres, NaN positions)."""

from __future__ import annotations

import dataclasses

import numpy as np
from hypothesis import given, settings, strategies as st

import mps_opt.formulations._scp as S
from mps_opt.build import build_formulation
from mps_opt.formulations.scp import SCPConfig

from .test_joint import _real_scene_inputs


def _assert_same(a, b):
    assert len(a) == len(b) == 7
    for u, v in zip(a, b):
        assert u.dtype == v.dtype and u.shape == v.shape
        np.testing.assert_array_equal(u, v)


def test_pairs_match_numpy_on_a_real_scene(monkeypatch):
    hist, props = _real_scene_inputs(rollouts=2, candidates=6)
    calls = []
    fast = S._pairs

    def spy(X, H, scene, reach):
        out = fast(X, H, scene, reach)
        calls.append((out, S._pairs_numpy(X, H, scene, reach), scene.disc is not None))
        return out

    monkeypatch.setattr(S, "_pairs", spy)
    build_formulation(SCPConfig(temperature=0.0, refine_top=3, candidate_workers=1)).refine(
        hist, props, np.random.default_rng(0))
    assert len(calls) >= 50
    assert any(d for *_, d in calls) and sum(len(a[0]) for a, *_ in calls) > 1000
    for a, b, _ in calls:
        _assert_same(a, b)


def _scene(N, F, rng, present, disc):
    z = np.zeros((N, 2))
    return S.CandidateScene(
        anchors=np.zeros((N, F, 2)), goals=z, current=np.zeros((N, 4)),
        heading0=np.zeros(N), present=present, length=rng.uniform(0.5, 6.0, N),
        width=rng.uniform(0.5, 2.5, N), road_kept=np.zeros(N, bool), road_need=np.zeros(N),
        grid=None, origin=np.zeros(2), min_speed=0.5, disc=disc)


@settings(max_examples=150, deadline=None)
@given(st.integers(1, 12), st.integers(1, 6), st.integers(0, 2 ** 31 - 1), st.booleans(),
       st.floats(0.0, 5.0), st.booleans(), st.booleans())
def test_pairs_match_numpy_on_random_boxes(N, F, seed, with_disc, reach, coincide, nan):
    rng = np.random.default_rng(seed)
    X = rng.uniform(-8.0, 8.0, (N, F, 4))
    if coincide and N > 1:
        X[1, :, :2] = X[0, :, :2]  # same centres: the disc axis falls back to u_i
    if nan:
        X[rng.integers(N), rng.integers(F), rng.integers(2)] = np.nan
    H = rng.uniform(-np.pi, np.pi, (N, F))
    present = rng.random(N) < 0.8
    disc = rng.random((N, F)) < 0.4 if with_disc else None
    scene = _scene(N, F, rng, present, disc)
    _assert_same(S._pairs(X, H, scene, reach), S._pairs_numpy(X, H, scene, reach))
    # a strided view of the states (as the rounds pass them) gives the same
    big = np.zeros((N, F, 6))
    big[..., :4] = X
    _assert_same(S._pairs(big[..., :4], H, scene, reach), S._pairs_numpy(X, H, scene, reach))
    # the scene's disc mask is read only where the scene has one
    if disc is None:
        _assert_same(S._pairs(X, H, dataclasses.replace(scene, disc=None), reach),
                     S._pairs_numpy(X, H, scene, reach))
