"""The official-metric oracle: backend errors, input checks, and (slow, marked official)
reproduction of ../shared/reference values to 1e-5."""

from __future__ import annotations

import dataclasses
import importlib.util
import json
import os
import sys
from pathlib import Path

import pytest

from mps_opt.data.womd import iter_scenario_protos
from mps_opt.errors import BackendUnavailable, RolloutsError
from mps_opt.official import evaluate_official

pb = pytest.importorskip("waymo_open_dataset.protos.sim_agents_submission_pb2")

TESTS_DATA = Path(__file__).resolve().parents[1] / "data"
SHARED = Path(os.environ.get("MPS_OPT_SHARED", Path(__file__).resolve().parents[2] / ".." / "shared"))
LOCAL_TFRECORD = TESTS_DATA / "637f20cafde22ff8.tfrecord"
TOL = 1e-5


def _reference(directory: Path, name: str):
    ref = json.loads((directory / f"{name}.json").read_text())
    rollouts = pb.ScenarioRollouts.FromString(
        (directory / f"{name}.rollouts.binproto").read_bytes())
    return ref, rollouts


def _assert_matches(got: dict, expected: dict):
    keys = {k for k in expected if not k.startswith("_")}
    assert {k for k in got if not k.startswith("_")} == keys
    assert got["_package"] == expected["_package"]
    for k in sorted(keys):
        assert abs(got[k] - expected[k]) <= TOL, (k, got[k], expected[k])


@pytest.fixture(scope="module")
def s1():
    return next(iter_scenario_protos(LOCAL_TFRECORD))


def test_unknown_config(s1):
    ref, rollouts = _reference(TESTS_DATA / "reference", "s1_official_cv")
    with pytest.raises(BackendUnavailable, match="unknown official config"):
        evaluate_official(s1, rollouts, "2023")


def test_missing_164_install_says_how_to_install(s1, monkeypatch, tmp_path):
    _, rollouts = _reference(TESTS_DATA / "reference", "s1_official_cv")
    monkeypatch.setenv("MPS_OPT_WOD_164", str(tmp_path / "nowhere"))
    with pytest.raises(BackendUnavailable, match=r"pip install --no-deps --target .*nowhere "
                                                  r"waymo-open-dataset-tf-2-12-0==1\.6\.4"):
        evaluate_official(s1, rollouts, "2024")


def test_missing_oracle_environment(s1, monkeypatch, tmp_path):
    _, rollouts = _reference(TESTS_DATA / "reference", "s1_official_cv")
    monkeypatch.setenv("MPS_OPT_ORACLE_PYTHON", str(tmp_path / "nowhere" / "python"))
    with pytest.raises(BackendUnavailable, match=r"TensorFlow in the oracle environment .*"
                                                  r"nowhere.*setup\.sh"):
        evaluate_official(s1, rollouts, "2025")


def test_oracle_without_tensorflow_says_so(s1, monkeypatch, tmp_path):
    # A Python that cannot import tensorflow: the worker exits 3 at once, and the error
    # names that Python and how to make the oracle environment.
    fake = tmp_path / "python"
    fake.write_text(f"#!/bin/sh\nexec {sys.executable} -I -S \"$@\"\n")
    fake.chmod(0o755)
    _, rollouts = _reference(TESTS_DATA / "reference", "s1_official_cv")
    monkeypatch.setenv("MPS_OPT_ORACLE_PYTHON", str(fake))
    with pytest.raises(BackendUnavailable, match=r"tensorflow is not installed .*setup\.sh"):
        evaluate_official(s1, rollouts, "2025")


def test_core_runs_numpy2_and_the_oracle_its_own_python():
    import numpy as np

    from mps_opt.official import oracle_python

    python = oracle_python()
    if python is None or Path(python) == Path(sys.executable):
        pytest.skip("no separate oracle environment here (TensorFlow runs in this Python)")
    assert int(np.__version__.split(".")[0]) >= 2, np.__version__
    assert "tensorflow" not in sys.modules  # nothing here imported it


def test_bad_rollouts_fail_fast(s1):
    from mps_opt.rollouts import rollouts_from_proto

    _, rollouts = _reference(TESTS_DATA / "reference", "s1_official_cv")
    r = rollouts_from_proto(rollouts)
    short = dataclasses.replace(r, object_id=r.object_id[1:], x=r.x[:, 1:], y=r.y[:, 1:],
                                z=r.z[:, 1:], heading=r.heading[:, 1:])
    with pytest.raises(RolloutsError, match="missing sim agents"):
        evaluate_official(s1, short, "2025")


@pytest.mark.official
def test_s1_official_cv_2024_leaderboard_metric(s1):
    ref, rollouts = _reference(TESTS_DATA / "reference", "s1_official_cv")
    got = evaluate_official(s1, rollouts, "2024")
    _assert_matches(got, ref["configs"]["2024"])


@pytest.mark.official
def test_s1_official_cv_2025_via_cli(capsys):
    from mps_opt.cli import main

    ref, _ = _reference(TESTS_DATA / "reference", "s1_official_cv")
    code = main(["evaluate", str(LOCAL_TFRECORD), "--rollouts",
                 str(TESTS_DATA / "reference" / "s1_official_cv.rollouts.binproto"),
                 "--metrics", "official", "--config", "2025", "--json"])
    out, err = capsys.readouterr()
    assert code == 0, err
    got = json.loads(out)
    assert got.pop("scenario_id") == "637f20cafde22ff8"
    assert (got.pop("metrics"), got.pop("config")) == ("official", "2025")
    _assert_matches(got, ref["configs"]["2025"])


@pytest.mark.official
def test_s2_cv_2024_pip167():
    if not (SHARED / "reference" / "s2_cv.json").exists():
        pytest.skip("../shared/reference is not available")
    ref, rollouts = _reference(SHARED / "reference", "s2_cv")
    scenario = next(iter_scenario_protos(SHARED / "data" / "womd" / "tfrecord"
                                         / "ee519cf571686d19.tfrecord"))
    got = evaluate_official(scenario, rollouts, "2024_pip167")
    _assert_matches(got, ref["configs"]["2024_pip167"])
