"""Honest statuses: unfinished and failed solves are counted in run.json where they
happened, the max-iterations policy is explicit and reported, and injected faults never
stop a rollout."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from mps_opt.rollouts import read_rollouts
from mps_opt.sim.config import resolve_run_config
from mps_opt.sim.runner import run_many

TESTS_DATA = Path(__file__).resolve().parents[1] / "data"

SCENE = TESTS_DATA / "gpudrive_tfrecord-00000-of-01000_222.json"
SIM = {"rollouts": 2, "candidates": 3, "horizon": 10, "steps": 30}


def _run(tmp_path, name, **kw):
    config = resolve_run_config(sim=SIM, **{k: v for k, v in kw.items() if k != "workers"})
    summary = run_many([SCENE], config, tmp_path / name, workers=kw.get("workers"))
    assert summary["done"] == 1 and not summary["failed"], summary["failed"]
    run = json.loads((tmp_path / name / "run.json").read_text())
    sid = next(iter(run["scenarios"]))
    rollouts = read_rollouts(tmp_path / name / f"{sid}.rollouts.binproto")
    assert rollouts.x.shape[0] == config.sim.rollouts  # every rollout completed
    assert np.isfinite(rollouts.x).all() and np.isfinite(rollouts.y).all()
    return run, rollouts


@pytest.mark.parametrize("mode, key", [("numerical_error", "numerical_error"),
                                       ("nan", "non_finite_solution")])
def test_injected_item_faults_are_counted_and_rollouts_complete(tmp_path, mode, key):
    run, _ = _run(tmp_path, mode, solver="faulty",
                  overrides={"solver.mode": mode, "solver.fraction": 0.3})
    counts = run["status_counts"]
    assert counts.get(key, 0) > 0, counts
    # a NaN solution is replaced (by the anchors' states) and counted as a fallback
    assert counts["non_finite_solution"] > 0 and run["fallbacks"] >= counts["non_finite_solution"]
    none, _ = _run(tmp_path, f"{mode}-none", solver="faulty",
                   overrides={"solver.mode": mode, "solver.fraction": 0.0})
    assert set(none["status_counts"]) == {"optimal"} and none["fallbacks"] == 0


def test_injected_exceptions_are_counted_and_rollouts_complete(tmp_path):
    run, _ = _run(tmp_path, "raise", solver="faulty",
                  overrides={"solver.mode": "raise", "solver.fraction": 0.5})
    assert run["status_counts"]["exception"] > 0 and run["fallbacks"] > 0


def test_injected_faults_are_the_same_with_two_workers(tmp_path):
    over = {"solver.mode": "numerical_error", "solver.fraction": 0.3, "sim.rollout_group": 1}
    one, r1 = _run(tmp_path, "one", solver="faulty", overrides=over)
    two, r2 = _run(tmp_path, "two", solver="faulty", overrides=over, workers=2)
    assert one["status_counts"] == two["status_counts"]
    assert np.array_equal(r1.x, r2.x) and np.array_equal(r1.y, r2.y)


def test_batched_ipm_unfinished_solves_are_counted_even_when_clarabel_finishes_them(tmp_path):
    pytest.importorskip("clarabel")
    run, _ = _run(tmp_path, "ipm", formulation="constrained_qp", solver="batched_ipm",
                  overrides={"solver.max_iter": 1})
    counts = run["status_counts"]
    assert counts.get("max_iterations->clarabel", 0) > 0, counts
    # a fallback is a trajectory left without its QP's answer (clarabel's own failures,
    # e.g. infeasible QPs), not a QP that clarabel re-solved
    failed = sum(v for k, v in counts.items()
                 if "->" not in k and k not in ("optimal", "optimal_inaccurate", "skipped"))
    assert run["fallbacks"] == failed < counts["max_iterations->clarabel"], (run["fallbacks"],
                                                                             counts)
    assert run["policies"]["solver.on_max_iterations"] == "fallback"
    use, _ = _run(tmp_path, "ipm-use", formulation="constrained_qp", solver="batched_ipm",
                  overrides={"solver.max_iter": 1, "solver.on_max_iterations": "use"})
    assert use["status_counts"].get("max_iterations", 0) > 0
    assert not any("->" in k for k in use["status_counts"])
    assert use["policies"]["solver.on_max_iterations"] == "use"


def test_nlp_max_iterations_policy_is_explicit_and_reported(tmp_path):
    pytest.importorskip("casadi")
    run, _ = _run(tmp_path, "nlp", formulation="nlp", overrides={"solver.max_iter": 1})
    assert run["status_counts"].get("max_iterations", 0) > 0
    assert run["policies"]["formulation.on_max_iterations"] == "use"
    fb, _ = _run(tmp_path, "nlp-fb", formulation="nlp",
                 overrides={"solver.max_iter": 1, "formulation.on_max_iterations": "fallback"})
    n = fb["status_counts"]["max_iterations"]
    assert n > 0 and fb["fallbacks"] >= n
    assert fb["policies"]["formulation.on_max_iterations"] == "fallback"


def test_factorized_counts_injected_faults_and_completes(tmp_path):
    run, _ = _run(tmp_path, "factorized-nan", formulation="factorized", solver="faulty",
                  overrides={"solver.mode": "nan", "solver.fraction": 0.3})
    counts = run["status_counts"]
    assert counts["non_finite_solution"] > 0 and run["fallbacks"] >= counts["non_finite_solution"]
