"""Table math on hand-made numbers: mean, standard error, bootstrap interval, deltas."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from mps_opt.experiments.grid import Cell
from mps_opt.experiments.sweep import CellResult
from mps_opt.experiments.tables import build_table, markdown, read_csv, summarize, write_csv


def test_mean_and_standard_error_by_hand():
    st = summarize([1.0, 2.0, 3.0, 6.0])
    assert st.mean == 3.0 and st.n == 4
    # sample variance: ((-2)^2 + 1 + 0 + 9) / 3 = 14/3; SE = sqrt(14/3) / 2
    assert st.se == pytest.approx(math.sqrt(14 / 3) / 2, rel=1e-12)


def test_bootstrap_interval_is_seeded_and_brackets_the_mean():
    x = [0.1, 0.5, 0.2, 0.9, 0.4, 0.3]
    a, b = summarize(x), summarize(x)
    assert (a.lo, a.hi) == (b.lo, b.hi)
    assert min(x) <= a.lo < a.mean < a.hi <= max(x)
    # Independently: percentile bootstrap with the documented generator and seed.
    idx = np.random.default_rng(0).integers(0, len(x), size=(2000, len(x)))
    boot = np.asarray(x)[idx].mean(axis=1)
    assert a.lo == pytest.approx(np.percentile(boot, 2.5))
    assert a.hi == pytest.approx(np.percentile(boot, 97.5))
    # Another seed gives another (but close) interval.
    c = summarize(x, seed=1)
    assert (c.lo, c.hi) != (a.lo, a.hi) and abs(c.lo - a.lo) < 0.1


def test_constant_values_and_single_values_and_nan():
    st = summarize([0.7, 0.7, 0.7])
    assert (st.mean, st.se, st.lo, st.hi) == pytest.approx((0.7, 0.0, 0.7, 0.7))
    one = summarize([0.3])
    assert one.mean == 0.3 and math.isnan(one.se) and one.lo == one.hi == 0.3
    with_nan = summarize([1.0, float("nan"), 3.0])
    assert with_nan.n == 2 and with_nan.mean == 2.0
    assert summarize([]).n == 0 and math.isnan(summarize([]).mean)


def _result(name, formulation, proposal, metas, coll, secs):
    metrics = {f"s{i}": {"metametric": m, "collision_indication_likelihood": c,
                         "offroad_indication_likelihood": 0.9}
               for i, (m, c) in enumerate(zip(metas, coll))}
    stats = {f"s{i}": {"seconds": {"total": t}, "status_counts": {"optimal": 10},
                       "fallbacks": 1} for i, t in enumerate(secs)}
    return CellResult(Cell(name, formulation, None, proposal), formulation, "closed_form",
                      proposal, Path("."), metrics, stats, (), len(metas), len(metas))


def test_table_rows_deltas_against_the_same_proposal_baseline(tmp_path):
    results = [
        _result("base_lane", "no_refinement", "lane_graph", [0.5, 0.6, 0.7], [0.8, 0.8, 0.9], [1, 2, 3]),
        _result("base_cv", "no_refinement", "constant_velocity", [0.1, 0.1, 0.1], [0.5, 0.5, 0.5], [1, 1, 1]),
        _result("ts_lane", "two_step", "lane_graph", [0.6, 0.8, 0.7], [0.9, 0.9, 0.9], [2, 4, 6]),
        _result("ts_cv", "two_step", "constant_velocity", [0.2, 0.3, 0.4], [0.6, 0.6, 0.6], [1, 1, 1]),
    ]
    table = build_table(results)
    rows = {r.cell: r for r in table.rows}
    assert rows["base_lane"].baseline is None and not rows["base_lane"].delta
    assert rows["ts_lane"].baseline == "base_lane" and rows["ts_cv"].baseline == "base_cv"
    d = rows["ts_lane"].delta["metametric"]
    # paired differences 0.1, 0.2, 0.0: mean 0.1, SE = std([.1,.2,0], ddof=1)/sqrt(3) = 0.1/sqrt(3)
    assert d.mean == pytest.approx(0.1) and d.se == pytest.approx(0.1 / math.sqrt(3))
    assert rows["ts_cv"].delta["collision_indication_likelihood"].mean == pytest.approx(0.1)
    assert rows["ts_lane"].stats["seconds_per_scenario"].mean == pytest.approx(4.0)
    assert rows["ts_lane"].status_counts == {"optimal": 30} and rows["ts_lane"].fallbacks == 3
    assert table.metrics == ("metametric", "collision_indication_likelihood",
                             "offroad_indication_likelihood")

    write_csv(table, tmp_path / "r.csv")
    recs = {r["cell"]: r for r in read_csv(tmp_path / "r.csv")}
    assert float(recs["ts_cv"]["metametric_mean"]) == pytest.approx(0.3)
    assert float(recs["ts_lane"]["delta_metametric_mean"]) == pytest.approx(0.1)
    assert recs["base_lane"]["delta_metametric_mean"] == ""
    md = markdown(table, "t")
    assert "| two_step / closed_form | lane_graph | 3 | 0.7000 ± 0.0577 | +0.1000 ± 0.0577 |" in md
