"""Many-scenario runs: outputs, resume after a kill, failures, executors, determinism."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from mps_opt.rollouts import read_rollouts, validate_rollouts
from mps_opt.sim.config import resolve_run_config
from mps_opt.sim.runner import run_many

from tests.conftest import DATA

SCENES = [DATA / "637f20cafde22ff8.tfrecord", DATA / "gpudrive_tfrecord-00000-of-01000_222.json"]


def _config(**sim):
    return resolve_run_config(formulation="two_step", proposal="constant_velocity",
                              sim={"rollouts": 2, "candidates": 3, "horizon": 20, **sim})


def _arrays(out, sid):
    r = read_rollouts(out / f"{sid}.rollouts.binproto")
    return np.stack([r.x, r.y, r.z, r.heading])


def test_outputs_and_resume_after_a_kill(tmp_path):
    from mps_opt.data import load_scenario

    out = tmp_path / "run"
    summary = run_many(SCENES, _config(), out)
    assert summary["done"] == 2 and not summary["failed"]
    ids = sorted(summary["scenarios"])
    for sid, path in zip(ids, sorted(SCENES, key=lambda p: load_scenario(p).scenario_id)):
        validate_rollouts(read_rollouts(out / f"{sid}.rollouts.binproto"), load_scenario(path),
                          num_rollouts=2)
    assert (out / "config.yaml").exists()
    run = json.loads((out / "run.json").read_text())
    assert set(run["scenarios"]) == set(ids) and run["seed"] == 0
    assert all(st["seconds"]["total"] > 0 for st in run["scenarios"].values())
    before = {sid: _arrays(out, sid) for sid in ids}

    # A killed run: one output half-written (truncated), a stray temp file beside it.
    victim = out / f"{ids[0]}.rollouts.binproto"
    data = victim.read_bytes()
    victim.write_bytes(data[: len(data) // 3])
    (out / f".{ids[0]}.rollouts.binproto.tmp999").write_bytes(b"partial")
    summary = run_many(SCENES, _config(), out)
    assert summary["done"] == 1 and summary["skipped"] == 1
    for sid in ids:
        assert np.array_equal(_arrays(out, sid), before[sid])


def test_a_failing_scenario_is_reported_and_the_others_finish(tmp_path):
    bad = tmp_path / "broken.tfrecord"
    bad.write_bytes(SCENES[0].read_bytes()[:5000])
    summary = run_many([bad, SCENES[1]], _config(), tmp_path / "run")
    assert summary["done"] == 1
    assert len(summary["failed"]) == 1 and "broken.tfrecord" in summary["failed"][0]["error"]


def test_local_processes_and_rollout_groups_give_identical_results(tmp_path):
    one = run_many(SCENES, _config(rollouts=4, rollout_group=2), tmp_path / "a", workers=1)
    two = run_many(SCENES, _config(rollouts=4, rollout_group=2), tmp_path / "b", workers=2)
    assert one["done"] == two["done"] == 2
    for sid in one["scenarios"]:
        assert np.array_equal(_arrays(tmp_path / "a", sid), _arrays(tmp_path / "b", sid))
    assert not (tmp_path / "b" / ".parts").exists() or not any((tmp_path / "b" / ".parts").iterdir())


@pytest.mark.slow
def test_ray_local_cluster_on_two_scenarios_matches_local(tmp_path):
    pytest.importorskip("ray")
    local = run_many(SCENES, _config(), tmp_path / "local")
    ray_run = run_many(SCENES, _config(), tmp_path / "ray", executor="ray", workers=2)
    assert ray_run["done"] == 2 and not ray_run["failed"]
    for sid in local["scenarios"]:
        assert np.array_equal(_arrays(tmp_path / "local", sid), _arrays(tmp_path / "ray", sid))
