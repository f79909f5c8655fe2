import json
from pathlib import Path

from mps_opt.cli import main

REAL = Path(__file__).resolve().parents[1] / "data" / "637f20cafde22ff8.tfrecord"
KEYS = {"proposal", "scenario_id", "min_ade", "min_fde", "offroad_fraction", "seconds"}


def test_bench_proposals_json(capsys):
    rc = main(["bench", "proposals", "--json", "--samples", "20",
               "--proposals", "constant_velocity,lane_graph", str(REAL)])
    assert rc == 0
    rows = [json.loads(line) for line in capsys.readouterr().out.splitlines() if line.strip()]
    assert [r["proposal"] for r in rows] == ["constant_velocity", "lane_graph"]
    for r in rows:
        assert KEYS <= set(r) and r["scenario_id"] == "637f20cafde22ff8"
        assert r["min_ade"] > 0 and 0 <= r["offroad_fraction"] <= 1 and r["seconds"] > 0
        assert r["min_fde"] >= r["min_ade"] * 0.5


def test_bench_proposals_table_and_errors(capsys, tmp_path):
    assert main(["bench", "proposals", "--samples", "5", "--proposals", "constant_velocity",
                 str(REAL)]) == 0
    out = capsys.readouterr().out
    assert "minADE" in out and "637f20cafde22ff8" in out
    assert main(["bench", "proposals", "--proposals", "nope", str(REAL)]) == 2
    assert "unknown proposal model 'nope'" in capsys.readouterr().err
    assert main(["bench", "proposals", str(tmp_path / "missing.tfrecord")]) == 2
