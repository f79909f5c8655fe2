"""Bounded memory for a 250-agent scene, aggregation, and the bench command."""

from __future__ import annotations

import json
import tracemalloc

import numpy as np
import pytest

from metrics_helpers import LOCAL_REF, tiny_scenario
from mps_opt.cli import main
from mps_opt.metrics import aggregate_metrics, compute_metrics, synthetic


def _crowd(s1, n=250, num_eval=9, seed=0):
    """n agents driving straight at random headings over the map of s1."""
    rng = np.random.default_rng(seed)
    T = 91
    cur = s1.tracks.valid[:, 10]
    x0 = s1.tracks.x[cur, 10].mean() + rng.uniform(-80, 80, n)
    y0 = s1.tracks.y[cur, 10].mean() + rng.uniform(-80, 80, n)
    h0 = rng.uniform(-np.pi, np.pi, n)
    v = rng.uniform(0, 15, n)
    t = np.arange(T) * 0.1
    return tiny_scenario(x0[:, None] + v[:, None] * np.cos(h0)[:, None] * t,
                         y0[:, None] + v[:, None] * np.sin(h0)[:, None] * t,
                         heading=np.repeat(h0[:, None], T, 1),
                         tracks_to_predict=range(1, num_eval),
                         edges=[e.points for e in s1.road_map.road_edges],
                         lanes=s1.road_map.lanes, lights=s1.traffic_lights)


def test_memory_stays_bounded_for_250_agents(s1):
    sc = _crowd(s1)
    r = synthetic.log_drift_rollouts(sc, seed=1)
    tracemalloc.start()
    try:
        m = compute_metrics(sc, r, "2025")
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    # the input rollouts alone are 32 x 250 x 80 x 4 float64 = 20 MB; pairwise arrays
    # unchunked would be 33 x 9 x 250 x 80 x 8 B = 48 MB each, dozens of them.
    assert peak < 300e6, f"peak {peak / 1e6:.0f} MB"
    assert 0 < m["metametric"] < 1


def test_aggregate_is_the_plain_mean_with_buckets(s1):
    a = compute_metrics(s1, synthetic.log_drift_rollouts(s1, num_rollouts=4, seed=1))
    b = compute_metrics(s1, synthetic.constant_velocity_rollouts(s1, num_rollouts=4))
    agg = aggregate_metrics([{**a, "config": "2025"}, {**b, "config": "2025"}])
    for k in a:
        assert agg[k] == pytest.approx((a[k] + b[k]) / 2)
    assert agg["num_scenarios"] == 2
    # kinematic bucket: equal weights -> the plain mean of the four kinematic likelihoods
    kin = ["linear_speed", "linear_acceleration", "angular_speed", "angular_acceleration"]
    assert agg["kinematic_metrics"] == pytest.approx(
        np.mean([agg[f"{k}_likelihood"] for k in kin]))
    assert agg["realism_meta_metric"] == agg["metametric"]


def test_bench_metrics_json_from_reference(capsys):
    ref = LOCAL_REF / "s1_official_cv.json"
    rc = main(["bench", "metrics", "--json", "--repeat", "1", "--config", "2025",
               "--official-seconds-from", str(ref)])
    assert rc == 0
    rows = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert len(rows) == 1
    row = rows[0]
    for k in ("scenario_id", "config", "official_seconds", "fast_seconds", "ratio",
              "max_abs_diff"):
        assert k in row
    want = json.loads(ref.read_text())["configs"]["2025"]["_seconds"]
    assert row["scenario_id"] == "637f20cafde22ff8" and row["official_seconds"] == want
    assert row["ratio"] == pytest.approx(want / row["fast_seconds"])
    assert row["max_abs_diff"] < 1e-3


def test_bench_metrics_table_without_official(capsys):
    rc = main(["bench", "metrics", "--no-official", "--repeat", "1", "--config", "2024"])
    assert rc == 0
    out = capsys.readouterr().out
    assert "637f20cafde22ff8" in out and "fast s" in out
