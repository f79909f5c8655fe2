"""``mps-opt bench solvers`` on a tiny size: the JSON rows and their keys."""

from __future__ import annotations

import json

from mps_opt.cli import main

KEYS = {"backend", "agents", "candidates", "horizon", "seconds", "iterations",
        "max_deviation", "ratio_to_closed_form"}


def test_bench_solvers_json(capsys):
    rc = main(["bench", "solvers", "--json", "--agents", "3", "--candidates", "4",
               "--horizon", "12", "--repeat", "1", "--backends", "closed_form", "gauss_newton"])
    assert rc == 0
    rows = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert [r["backend"] for r in rows] == ["closed_form", "gauss_newton", "lower_bound"]
    for r in rows:
        assert KEYS <= set(r)
        assert (r["agents"], r["candidates"], r["horizon"]) == (3, 4, 12)
    assert rows[0]["ratio_to_closed_form"] == 1.0
    assert rows[1]["max_deviation"] < 1e-3  # float32 vs the float64 closed form
    assert rows[2]["seconds"] > 0 and rows[2]["flops"] == 2 * 24 * 14 * 24


def test_bench_two_step_json(capsys):
    rc = main(["bench", "solvers", "--json", "--two-step", "2", "--candidates", "3",
               "--horizon", "10", "--repeat", "1"])
    assert rc == 0
    (row,) = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert row["formulation"] == "two_step" and row["rollouts"] == 2
    assert {"smooth", "score", "select"} <= set(row["stages"])


def test_unknown_backend_is_one_line_exit_2(capsys):
    rc = main(["bench", "solvers", "--agents", "2", "--candidates", "2", "--horizon", "5",
               "--backends", "nope"])
    assert rc == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "nope" in err[0] and "closed_form" in err[0]
