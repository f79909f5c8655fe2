"""The collision diagnostics list exactly the overlaps the collision metric counts."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np

from mps_opt.metrics.collisions import collision_report, overlapping_pairs
from mps_opt.metrics.features import compute_features

DATA = Path(__file__).resolve().parents[1] / "data"
SCENE = DATA / "637f20cafde22ff8.tfrecord"
SUBMISSION = DATA / "test_submission_637f20cafde22ff8.binproto"


def _pair():
    from mps_opt.cli.evaluate import load_pair

    scenario, _, rollouts, _ = load_pair(SCENE, SUBMISSION)
    return scenario, rollouts


def test_events_agree_with_the_collision_feature():
    scenario, rollouts = _pair()
    feats = compute_features(scenario, rollouts)
    per_step = feats.collision_per_step  # [S, E, F], sample 0 = log
    _, (s, e, n, t) = overlapping_pairs(scenario, rollouts)
    ours = np.zeros(per_step.shape, bool)
    ours[s, e, t] = True
    np.testing.assert_array_equal(ours, per_step & feats.valid[None])
    assert ours[1:].any()  # constant velocity collides somewhere in this scene


def test_report_and_cli(tmp_path):
    scenario, rollouts = _pair()
    rep = collision_report(scenario, rollouts)
    assert len(rep["rollouts"]) == rollouts.num_rollouts
    pairs = [p for r in rep["rollouts"] for p in r["pairs"]]
    assert pairs and all(p["num_steps"] >= 1 and p["steps"][0][0] <= p["steps"][-1][1]
                         for p in pairs)
    rates = rep["collision_rate_per_agent"]
    feats = compute_features(scenario, rollouts)
    want = (feats.collision_per_step[1:] & feats.valid[None]).any(-1).mean(0)
    np.testing.assert_allclose(list(rates.values()), want, atol=1e-4)
    out = subprocess.run([sys.executable, "-m", "mps_opt", "evaluate", str(SCENE), "--rollouts",
                          str(SUBMISSION), "--collisions", "--json"],
                         capture_output=True, text=True, check=True)
    got = json.loads(out.stdout)
    assert got["collisions"]["collision_rate_per_agent"] == rates
    assert "metametric" in got
