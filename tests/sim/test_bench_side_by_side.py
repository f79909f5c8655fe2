"""bench simulate times several formulations on the same scene, ratios to the first."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

SCENE = Path(__file__).resolve().parents[1] / "data" / "gpudrive_tfrecord-00000-of-01000_222.json"


def test_bench_simulate_side_by_side():
    out = subprocess.run([sys.executable, "-m", "mps_opt", "bench", "simulate", str(SCENE),
                          "--formulation", "two_step+lane_graph,factorized", "--rollouts", "1",
                          "--candidates", "8", "--json"],
                         capture_output=True, text=True, check=True)
    rows = [json.loads(line) for line in out.stdout.splitlines() if line.strip()]
    assert [(r["formulation"], r["proposal"]) for r in rows] == [("two_step", "lane_graph"), ("factorized", "idm")]
    assert rows[0]["ratio"] == 1.0
    assert abs(rows[1]["ratio"] - rows[1]["seconds"] / rows[0]["seconds"]) < 0.01
    assert len({r["scenario_id"] for r in rows}) == 1 and rows[0]["agents"] > 1


def test_bench_simulate_entries_pick_their_solver():
    out = subprocess.run([sys.executable, "-m", "mps_opt", "bench", "simulate", str(SCENE),
                          "--formulation", "constrained_qp@clarabel,constrained_qp+idm@active_set",
                          "--rollouts", "1", "--candidates", "4", "--json"],
                         capture_output=True, text=True, check=True)
    rows = [json.loads(line) for line in out.stdout.splitlines() if line.strip()]
    assert [(r["formulation"], r["proposal"], r["solver"]) for r in rows] == [
        ("constrained_qp", "idm", "clarabel"), ("constrained_qp", "idm", "active_set")]


def test_bench_simulate_warns_where_a_replan_failed(tmp_path):
    # a run whose formulation raised at some replans is not a full run's time (it kept
    # the anchors there, and looks fast): the row counts its errors and a warning names
    # the entry (the runs still complete)
    solver = tmp_path / "raising.yaml"
    solver.write_text("name: faulty\ninner: closed_form\nfraction: 1.0\nmode: raise\n")
    out = subprocess.run([sys.executable, "-m", "mps_opt", "bench", "simulate", str(SCENE),
                          "--formulation", f"two_step+lane_graph,two_step+lane_graph@{solver}",
                          "--rollouts", "1", "--candidates", "4", "--json"],
                         capture_output=True, text=True, check=True)
    rows = [json.loads(line) for line in out.stdout.splitlines() if line.strip()]
    assert rows[0]["errors"] == 0 and rows[1]["errors"] > 0
    assert "warning: two_step+lane_graph@faulty on " in out.stderr
    assert "replan(s) failed" in out.stderr and "InjectedFault" in out.stderr
    assert "warning: two_step+lane_graph@closed_form" not in out.stderr
