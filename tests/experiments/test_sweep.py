"""The smoke sweep end to end on the bundled real scenario: cells, tables, plots; a resumed
run recomputes nothing and gives the identical table; a fresh run gives the same metrics."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

from mps_opt.cli import main
from mps_opt.experiments import Cell, load_grid, run_sweep
from mps_opt.experiments.tables import read_csv

REPO = Path(__file__).resolve().parents[2]
SMOKE = REPO / "experiments" / "smoke.yaml"


def _mtimes(d: Path) -> dict[str, int]:
    return {str(p.relative_to(d)): p.stat().st_mtime_ns for p in sorted(d.rglob("*"))
            if p.is_file() and p.parent != d and p.parent.name != "plots"
            and p.name not in ("run.json", "config.yaml")}


@pytest.fixture(scope="module")
def sweep_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("smoke")
    assert main(["sweep", str(SMOKE), "--out", str(out)]) == 0
    return out


def test_smoke_sweep_writes_cells_tables_and_plots(sweep_dir):
    grid = load_grid(SMOKE)
    assert len(grid.cells) == 2
    for c in grid.cells:
        d = sweep_dir / c.name
        assert (d / "config.yaml").exists() and (d / "run.json").exists()
        cached = json.loads((d / "637f20cafde22ff8.metrics.2024.json").read_text())
        assert cached["config"] == "2024" and 0 < cached["metrics"]["metametric"] < 1
        assert (d / "637f20cafde22ff8.rollouts.binproto").exists()
    rows = read_csv(sweep_dir / "results.csv")
    assert [r["cell"] for r in rows] == [c.name for c in grid.cells]
    assert [r["formulation"] for r in rows] == ["no_refinement", "two_step"]
    for r in rows:
        assert r["num_scenarios"] == "1" and r["failed"] == "0"
        for m in ("metametric", "collision_indication_likelihood", "offroad_indication_likelihood",
                  "linear_speed_likelihood", "min_average_displacement_error",
                  "simulated_collision_rate", "simulated_offroad_rate"):
            assert r[f"{m}_mean"] != ""
        assert float(r["seconds_per_scenario_mean"]) > 0 and r["status_counts"]
    # The delta column is the paired difference against the no-refinement row.
    assert float(rows[1]["delta_metametric_mean"]) == pytest.approx(
        float(rows[1]["metametric_mean"]) - float(rows[0]["metametric_mean"]), abs=1e-12)
    # per_scenario.csv: one line per (cell, scenario) whose values are the cached metrics
    per = read_csv(sweep_dir / "per_scenario.csv")
    assert [(p["cell"], p["scenario_id"]) for p in per] == [
        (c.name, "637f20cafde22ff8") for c in grid.cells]
    for p, c in zip(per, grid.cells):
        cached = json.loads((sweep_dir / c.name / "637f20cafde22ff8.metrics.2024.json").read_text())
        assert float(p["metametric"]) == cached["metrics"]["metametric"]
        assert p["num_agents"] == "50" and float(p["seconds"]) > 0
    md = (sweep_dir / "results.md").read_text()
    assert "| two_step / closed_form | lane_graph | 1 |" in md and "Δ meta" in md
    for name in ("likelihoods.png", "realism_vs_time.png", "collision_vs_time.png"):
        png = sweep_dir / "plots" / name
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 5000


def test_resume_recomputes_nothing_and_reproduces_the_table(sweep_dir):
    csv_before = (sweep_dir / "results.csv").read_text()
    md_before = (sweep_dir / "results.md").read_text()
    mtimes = _mtimes(sweep_dir)
    results = run_sweep(load_grid(SMOKE), sweep_dir, plots=False)
    assert all(r.simulated == 0 and r.scored == 0 for r in results)
    assert _mtimes(sweep_dir) == mtimes
    assert (sweep_dir / "results.csv").read_text() == csv_before
    assert (sweep_dir / "results.md").read_text() == md_before


def test_fresh_rerun_gives_the_same_metrics(sweep_dir, tmp_path):
    run_sweep(load_grid(SMOKE), tmp_path, plots=False)
    a = read_csv(sweep_dir / "results.csv")
    b = read_csv(tmp_path / "results.csv")
    timing = ("seconds_per_scenario",)
    for ra, rb in zip(a, b):
        for k in ra:
            if not k.startswith(timing):
                assert ra[k] == rb[k], k


@pytest.mark.parametrize("key", ["rollouts_sha256", "metrics_code"])
def test_scoring_is_redone_when_rollouts_or_metrics_code_change(sweep_dir, tmp_path, key):
    import shutil

    out = tmp_path / "copy"
    shutil.copytree(sweep_dir, out)
    cell = load_grid(SMOKE).cells[1].name
    mpath = out / cell / "637f20cafde22ff8.metrics.2024.json"
    rec = json.loads(mpath.read_text())
    rec[key] = "stale"
    rec["metrics"]["metametric"] = 123.0
    mpath.write_text(json.dumps(rec))
    results = run_sweep(load_grid(SMOKE), out, plots=False, tables=False)
    assert [r.scored for r in results] == [0, 1]
    assert results[1].metrics["637f20cafde22ff8"]["metametric"] < 1


def test_cli_bad_grid_is_one_line_exit_2(tmp_path, capsys):
    bad = tmp_path / "bad.yaml"
    bad.write_text("cells: [{formulation: two_step, colour: red}]\n")
    assert main(["sweep", str(bad), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(bad) in err[0] and "cells.0.colour" in err[0]


def test_cli_scenarios_and_metrics_config_override(tmp_path, capsys):
    scene = REPO / "tests" / "data" / "gpudrive_tfrecord-00000-of-01000_222.json"
    out = tmp_path / "o"
    assert main(["sweep", str(SMOKE), "--out", str(out), "--scenarios", str(scene),
                 "--metrics-config", "2025", "--no-plots", "--json", "--cells",
                 load_grid(SMOKE).cells[0].name]) == 0
    report = json.loads(capsys.readouterr().out, parse_constant=lambda c: pytest.fail(c))
    assert len(report["rows"]) == 1 and report["rows"][0]["num_scenarios"] == 1
    assert "traffic_light_violation_likelihood" in report["rows"][0]["mean"]
    assert list((out / load_grid(SMOKE).cells[0].name).glob("*.metrics.2025.json"))
    assert not (out / "plots").exists()


def test_a_changed_cell_config_is_reported_on_resume(sweep_dir, tmp_path):
    import shutil

    from mps_opt.experiments.sweep import config_changes

    out = tmp_path / "copy"
    shutil.copytree(sweep_dir, out)
    grid = load_grid(SMOKE)
    cell = grid.cells[1]
    assert config_changes(out / cell.name, cell.resolve(grid.base)) == []
    changed = Cell(cell.name, cell.formulation, cell.solver, cell.proposal,
                   {"formulation.temperature": 0.5})
    assert config_changes(out / cell.name, changed.resolve(grid.base)) == [
        "formulation.temperature"]
