"""Fast metrics equal the official values stored for the reference rollouts (every field to
1e-3, the meta-metric to 5e-4), for the three configs."""

from __future__ import annotations

import functools

import numpy as np
import pytest

from metrics_helpers import reference, reference_cases, scenario_by_id
from mps_opt.metrics import CONFIGS, compute_metrics

CASES = reference_cases()


@functools.lru_cache(maxsize=None)
def _fast(name: str, config: str) -> dict:
    path = dict(CASES)[name]
    ref, rollouts = reference(path)
    return compute_metrics(scenario_by_id(ref["scenario_id"]), rollouts, config)


def test_reference_cases_present():
    names = [n for n, _ in CASES]
    assert {"s1_log_noise", "s1_log_replay", "s1_official_cv"} <= set(names)


@pytest.mark.parametrize("config", CONFIGS)
@pytest.mark.parametrize("name", [n for n, _ in CASES])
def test_equals_official_reference(name, config):
    ref, _ = reference(dict(CASES)[name])
    want = {k: v for k, v in ref["configs"][config].items() if not k.startswith("_")}
    got = _fast(name, config)
    assert set(got) == set(want), set(got) ^ set(want)
    for key, value in want.items():
        tol = 5e-4 if key == "metametric" else 1e-3
        assert np.isfinite(got[key]), key
        assert abs(got[key] - value) <= tol, f"{key}: fast {got[key]:.6f} official {value:.6f}"


def test_compute_metrics_many_equals_single_calls(s1):
    from mps_opt.metrics import compute_metrics_many

    ref, rollouts = reference(dict(CASES)["s1_log_noise"])
    many = compute_metrics_many(s1, rollouts)
    assert set(many) == set(CONFIGS)
    for cfg in CONFIGS:
        assert many[cfg] == pytest.approx(_fast("s1_log_noise", cfg), abs=1e-12)
