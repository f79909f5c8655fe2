"""Fast metrics against the official code (installed pip 1.6.7; 1.6.4 for "2024" when its
side install exists) on freshly generated rollouts: log future plus random drift, noisy
constant velocity, and rollouts that run red lights. Slow (2-3 minutes per case on 2 cores); run with ``-m official``.

``MPS_OPT_OFFICIAL_CACHE=DIR`` keeps the official results as JSON in DIR and reuses them
(keyed by scenario, rollout kind, config and ``MPS_OPT_TEST_SEED``)."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest

from metrics_helpers import DATA
from mps_opt.errors import BackendUnavailable
from mps_opt.metrics import compute_metrics, synthetic

pytestmark = pytest.mark.official
SEED = int(os.environ.get("MPS_OPT_TEST_SEED", "7"))
KINDS = {
    "drift": lambda s: synthetic.log_drift_rollouts(s, seed=SEED),
    "cv": lambda s: synthetic.constant_velocity_rollouts(s, speed_noise=0.2, seed=SEED),
    "redlight": lambda s: synthetic.red_light_rollouts(s, seed=SEED),
}
CASES = [("drift", "2024_pip167"), ("drift", "2025"), ("cv", "2024_pip167"), ("cv", "2025"),
         ("redlight", "2025"),
         ("drift", "2024")]  # pip 1.6.4: only where its side install exists (else skipped)


@pytest.mark.parametrize("kind,config", CASES)
def test_fast_equals_installed_official(kind, config):
    oracle = pytest.importorskip("mps_opt.official")  # TensorFlow runs in the oracle's Python
    from mps_opt.data import load_scenario
    from mps_opt.data.womd import iter_scenario_protos

    path = DATA / "637f20cafde22ff8.tfrecord"
    scenario = load_scenario(path)
    rollouts = KINDS[kind](scenario)
    cache = os.environ.get("MPS_OPT_OFFICIAL_CACHE")
    hit = Path(cache) / f"{scenario.scenario_id}_{kind}_{config}_seed{SEED}.json" if cache else None
    if hit is not None and hit.is_file():
        want = json.loads(hit.read_text())
    else:
        # The official code gets the original proto, exactly what a grader would pass.
        try:
            want = oracle.evaluate_official(next(iter_scenario_protos(path)), rollouts, config)
        except BackendUnavailable as e:
            pytest.skip(str(e))
        if hit is not None:
            hit.parent.mkdir(parents=True, exist_ok=True)
            hit.write_text(json.dumps(want, indent=1))
    got = compute_metrics(scenario, rollouts, config)
    want = {k: v for k, v in want.items() if not k.startswith("_") and k != "scenario_id"}
    assert set(got) == set(want), set(got) ^ set(want)
    bad = {k: (got[k], want[k]) for k in want
           if not abs(got[k] - want[k]) <= (5e-4 if k == "metametric" else 1e-3)}
    assert not bad, bad
    if kind == "redlight":  # the case exists to exercise the traffic-light feature
        assert want["simulated_traffic_light_violation_rate"] > 0
    assert np.isfinite(list(got.values())).all()
