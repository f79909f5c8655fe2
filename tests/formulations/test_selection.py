"""Softmin selection: determinism per seed, temperature limits, non-finite energies."""

from __future__ import annotations

import numpy as np

from mps_opt.formulations.selection import softmin_draw, softmin_probabilities, uniform_draw


def test_same_seed_same_draws_different_seed_differs():
    E = np.random.default_rng(0).uniform(0, 3, (64, 20))
    a, _ = softmin_draw(E, 1.0, np.random.default_rng(7))
    b, _ = softmin_draw(E, 1.0, np.random.default_rng(7))
    c, _ = softmin_draw(E, 1.0, np.random.default_rng(8))
    assert (a == b).all() and (a != c).any()


def test_probabilities_are_softmin():
    E = np.array([[0.0, 1.0, 2.0]])
    p = softmin_probabilities(E, 2.0)
    w = np.exp(-E[0] / 2.0)
    np.testing.assert_allclose(p[0], w / w.sum())


def test_zero_temperature_is_argmin_and_large_is_uniform():
    E = np.array([[3.0, 1.0, 2.0], [0.0, 5.0, 0.0]])
    c, p = softmin_draw(E, 0.0, np.random.default_rng(0))
    assert list(c) == [1, 0]
    p = softmin_probabilities(E, 1e9)
    np.testing.assert_allclose(p, 1 / 3, rtol=1e-6)


def test_non_finite_energies_are_never_drawn():
    E = np.array([[np.inf, 1.0, np.nan, 50.0]] * 500)
    c, p = softmin_draw(E, 1.0, np.random.default_rng(1))
    assert set(c.tolist()) <= {1, 3}
    assert p[0, 0] == 0 and p[0, 2] == 0


def test_all_non_finite_row_is_uniform():
    E = np.full((2000, 4), np.inf)
    c, p = softmin_draw(E, 1.0, np.random.default_rng(2))
    np.testing.assert_allclose(p, 0.25)
    counts = np.bincount(c, minlength=4)
    assert counts.min() > 400


def test_draw_frequencies_follow_probabilities():
    E = np.tile(np.array([[0.0, 0.5, 3.0]]), (20000, 1))
    c, p = softmin_draw(E, 1.0, np.random.default_rng(3))
    freq = np.bincount(c, minlength=3) / len(c)
    np.testing.assert_allclose(freq, p[0], atol=0.015)


def test_uniform_draw_per_seed():
    a = uniform_draw(32, 60, np.random.default_rng(4))
    b = uniform_draw(32, 60, np.random.default_rng(4))
    assert (a == b).all() and a.min() >= 0 and a.max() < 60
