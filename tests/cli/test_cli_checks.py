"""Bad config and bad input through ``mps-opt simulate`` / ``sweep``: exit 2 with one line,
once, before any scenario runs; resume keyed by the config; Ctrl-C."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from mps_opt.cli import main

from corrupt_scenes import REAL, SMALL, TESTS_DATA, proto_of, real, shard, write_records

JSON = TESTS_DATA / "gpudrive_tfrecord-00000-of-01000_222.json"
REPO = Path(__file__).resolve().parents[2]


def run(capsys, *argv):
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def one_line(code, err, *fragments, expect=2):
    assert code == expect, err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert "Traceback" not in err
    for f in fragments:
        assert f in lines[0], lines[0]


@pytest.mark.parametrize("args, fragment", [
    (["--proposal", "nope"], "unknown proposal model 'nope'"),
    (["--set", "proposal.options.nope=1"], "option 'nope'"),
    (["--formulation", "constrained_qp", "--solver", "closed_form"], "cannot solve qp"),
    (["--horizon", "5", "--replan-every", "10"], "horizon (5) must be at least replan_every"),
    (["--set", "sim.rollouts=true"], "'sim.rollouts': Input should be a valid integer"),
    (["--set", "sim.seed=1.5"], "'sim.seed'"),
])
def test_config_errors_are_one_line_once_before_any_scenario(capsys, tmp_path, args, fragment):
    out = tmp_path / "run"
    code, _, err = run(capsys, "simulate", REAL, JSON, *SMALL, *args, "--out", out)
    one_line(code, err, fragment)
    assert not list(out.glob("*.rollouts.binproto")) if out.exists() else True


@pytest.mark.parametrize("workers", ["0", "-3", "two"])
def test_workers_must_be_a_positive_integer(capsys, tmp_path, workers):
    code, _, err = run(capsys, "simulate", REAL, "--workers", workers, "--out", tmp_path / "r")
    assert code == 2
    assert "argument --workers: expected an integer >= 1" in err.strip().splitlines()[-1]
    assert not (tmp_path / "r").exists()


def test_resume_is_keyed_by_the_config(capsys, tmp_path):
    out = tmp_path / "run"
    assert run(capsys, "simulate", REAL, *SMALL, "--out", out, "--json")[0] == 0
    rollouts = out / "637f20cafde22ff8.rollouts.binproto"
    first = rollouts.read_bytes()
    code, text, _ = run(capsys, "simulate", REAL, *SMALL, "--out", out, "--json")
    assert code == 0 and json.loads(text)["skipped"] == 1
    # another seed and formulation into the same directory: refused, outputs untouched
    code, _, err = run(capsys, "simulate", REAL, *SMALL, "--seed", "7", "--formulation",
                       "no_refinement", "--out", out)
    one_line(code, err, str(out), "another config", "differs at", "--no-resume", "--out")
    assert rollouts.read_bytes() == first
    # submission metadata changes no rollout: still resumes
    code, text, _ = run(capsys, "simulate", REAL, *SMALL, "--out", out, "--json",
                        "--set", "submission.account_name=a@b.c")
    assert code == 0 and json.loads(text)["skipped"] == 1
    code, text, _ = run(capsys, "simulate", REAL, *SMALL, "--seed", "7", "--formulation",
                        "no_refinement", "--out", out, "--no-resume", "--json")
    assert code == 0 and json.loads(text)["done"] == 1
    assert rollouts.read_bytes() != first
    stats = json.loads((out / "637f20cafde22ff8.stats.json").read_text())
    run_json = json.loads((out / "run.json").read_text())
    assert stats["config_fingerprint"] == run_json["config_fingerprint"]


def test_a_corrupt_stats_file_means_recompute(capsys, tmp_path):
    out = tmp_path / "run"
    assert run(capsys, "simulate", REAL, *SMALL, "--out", out)[0] == 0
    stats = out / "637f20cafde22ff8.stats.json"
    good = json.loads(stats.read_text())
    for bad in ("", "{\"seconds\": ", "\xff\xfe not json"):
        stats.write_bytes(bad.encode("latin-1"))
        code, text, err = run(capsys, "simulate", REAL, *SMALL, "--out", out, "--json")
        assert code == 0, err
        assert json.loads(text)["done"] == 1
        again = json.loads(stats.read_text())
        assert again["config_fingerprint"] == good["config_fingerprint"]


def test_a_sweep_cell_of_another_config_is_refused_before_any_cell_runs(capsys, tmp_path):
    grid = tmp_path / "grid.yaml"
    grid.write_text(f"""name: tiny
scenarios: [{REAL}]
base:
  sim: {{rollouts: 1, candidates: 3, horizon: 10, steps: 10, seed: 0}}
grid:
  - formulation: [no_refinement]
    proposal: [constant_velocity]
""")
    out = tmp_path / "sweep"
    assert run(capsys, "sweep", grid, "--out", out, "--no-plots")[0] == 0
    cell = next(p for p in out.iterdir() if p.is_dir())
    before = (cell / "637f20cafde22ff8.rollouts.binproto").read_bytes()
    grid.write_text(grid.read_text().replace("steps: 10", "steps: 20"))
    code, _, err = run(capsys, "sweep", grid, "--out", out, "--no-plots")
    one_line(code, err, cell.name, "sim.steps", "--no-resume")
    assert (cell / "637f20cafde22ff8.rollouts.binproto").read_bytes() == before
    assert run(capsys, "sweep", grid, "--out", out, "--no-plots", "--no-resume")[0] == 0
    assert (cell / "637f20cafde22ff8.rollouts.binproto").read_bytes() != before


def test_one_scenario_id_in_two_files_is_refused_naming_both(capsys, tmp_path):
    a, b = tmp_path / "a.tfrecord", tmp_path / "b.tfrecord"
    a.write_bytes(REAL.read_bytes())
    b.write_bytes(REAL.read_bytes())
    out = tmp_path / "run"
    code, _, err = run(capsys, "simulate", tmp_path, *SMALL, "--out", out)
    one_line(code, err, str(a), str(b), "637f20cafde22ff8")
    assert not out.exists()


def test_out_naming_a_file_and_binary_config_files_are_one_line(capsys, tmp_path):
    f = tmp_path / "file"
    f.write_text("x")
    code, _, err = run(capsys, "simulate", REAL, *SMALL, "--out", f)
    one_line(code, err, str(f), "not a directory")
    code, _, err = run(capsys, "sweep", REPO / "experiments" / "smoke.yaml", "--out", f)
    one_line(code, err, str(f), "File exists")
    binary = tmp_path / "binary.yaml"
    binary.write_bytes(bytes(range(256)) * 8)
    for argv in (["simulate", REAL, "--config", binary, "--out", tmp_path / "r"],
                 ["simulate", REAL, "--formulation", binary, "--out", tmp_path / "r"],
                 ["sweep", binary, "--out", tmp_path / "s"]):
        code, _, err = run(capsys, *argv)
        one_line(code, err, str(binary), "not a text file")


def test_a_corrupt_record_exits_2_and_the_others_finish(capsys, tmp_path):
    bad = tmp_path / "broken.tfrecord"
    bad.write_bytes(REAL.read_bytes()[:5000])
    out = tmp_path / "run"
    code, _, err = run(capsys, "simulate", bad, JSON, *SMALL, "--out", out)
    one_line(code, err, "broken.tfrecord", "record 0")
    assert len(list(out.glob("*.rollouts.binproto"))) == 1


def _with_track_value(scenario_proto, track: int, field: str, step: int, value: float):
    setattr(scenario_proto.tracks[track].states[step], field, value)
    return scenario_proto


@pytest.mark.parametrize("field", ["center_x", "velocity_y", "heading", "length"])
def test_nan_at_the_sdc_current_state_is_one_line_naming_object_and_field(capsys, tmp_path,
                                                                          field):
    sc = real()
    proto = _with_track_value(proto_of(sc), sc.sdc_index, field, sc.current_time_index,
                              float("nan"))
    path = write_records(tmp_path / "nan.tfrecord", [proto.SerializeToString()])
    for cmd in (["inspect", path], ["simulate", path, *SMALL, "--out", tmp_path / "r"]):
        code, _, err = run(capsys, *cmd)
        one_line(code, err, str(path), f"object {sc.sdc_id}",
                 f"at valid step {sc.current_time_index}")
    assert not list((tmp_path / "r").glob("*.binproto"))


def test_nan_in_a_json_scene_is_an_error_not_a_silent_drop(capsys, tmp_path):
    data = json.loads(JSON.read_text())
    sdc = data["metadata"]["sdc_track_index"]
    data["objects"][sdc]["position"][10]["x"] = float("nan")
    path = tmp_path / "nan.json"
    path.write_text(json.dumps(data))  # json writes NaN, and reads it back
    code, _, err = run(capsys, "inspect", path)
    one_line(code, err, str(path), "x = nan at valid step 10")
    data["roads"][0]["geometry"][0]["y"] = float("inf")
    data["objects"][sdc]["position"][10]["x"] = 1.0
    path.write_text(json.dumps(data))
    code, _, err = run(capsys, "inspect", path)
    one_line(code, err, str(path), "feature", "inf at vertex 0")


def test_load_scenario_seeks_to_its_record(tmp_path):
    """The last record of a 23-record shard loads as fast as the first (no decoding of
    the records before it)."""
    from mps_opt.data import load_scenario

    path = shard(tmp_path / "shard.tfrecord", 23)
    assert load_scenario(path, 22).scenario_id == "s022"
    assert load_scenario(path, 0).scenario_id == "s000"

    def best(i):
        times = []
        for _ in range(3):
            t = time.perf_counter()
            load_scenario(path, i)
            times.append(time.perf_counter() - t)
        return min(times)

    first, last = best(0), best(22)
    assert last < 3 * first, (first, last)
    from mps_opt.errors import InputError

    with pytest.raises(InputError, match="has no scenario at record 23"):
        load_scenario(path, 23)
    # a truncated last record: the ones before it still load, it names itself
    data = path.read_bytes()
    cut = tmp_path / "cut.tfrecord"
    cut.write_bytes(data[: len(data) - 100])
    assert load_scenario(cut, 21).scenario_id == "s021"
    with pytest.raises(InputError, match=r"record 22\): truncated"):
        load_scenario(cut, 22)


def _default_sigint():
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def test_ctrl_c_with_two_workers_exits_130_with_one_line_and_keeps_outputs(tmp_path):
    path = shard(tmp_path / "shard.tfrecord", 40)
    out = tmp_path / "run"
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    # scenes of a few seconds each: with SMALL's sub-second scenes a loaded machine could
    # finish them all before the signal lands (it did, twice, on the first run in a fresh clone)
    slower = ["--rollouts", "1", "--candidates", "30", "--horizon", "60", "--set",
              "sim.steps=60", "--proposal", "constant_velocity"]
    proc = subprocess.Popen([sys.executable, "-m", "mps_opt", "simulate", str(path), *slower,
                             "--workers", "2", "--out", str(out)], cwd=REPO, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True,  # its own group, as a terminal's job
                            # and Ctrl-C's default action, as a terminal gives it: under a
                            # background shell job (``cmd &``) SIGINT is ignored, the child
                            # would inherit that (Python then never raises
                            # KeyboardInterrupt) and the run would just finish
                            preexec_fn=_default_sigint)
    deadline = time.time() + 300
    while time.time() < deadline and not list(out.glob("*.stats.json")):
        time.sleep(0.1)
    os.killpg(proc.pid, signal.SIGINT)  # Ctrl-C reaches the whole group
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    assert err.strip().splitlines() == ["mps-opt simulate: interrupted"]
    done = sorted(out.glob("*.rollouts.binproto"))
    assert 1 <= len(done) < 40
    from mps_opt.rollouts import read_rollouts

    for p in done:
        assert read_rollouts(p).x.shape[0] == 1


def test_a_json_and_a_tfrecord_with_one_scenario_id_are_refused(capsys, tmp_path):
    data = json.loads(JSON.read_text())
    data["scenario_id"] = "637f20cafde22ff8"  # the bundled TFRecord's id
    twin = tmp_path / "twin.json"
    twin.write_text(json.dumps(data))
    code, _, err = run(capsys, "simulate", REAL, twin, *SMALL, "--out", tmp_path / "run")
    one_line(code, err, str(twin), str(REAL), "637f20cafde22ff8")
    assert not (tmp_path / "run").exists()


def test_usage_errors_are_one_line(capsys):
    from mps_opt.cli import main

    for argv in (["simulate", "--workers", "0", "--out", "x"], ["bench", "simulate", "--rollouts", "x"],
                 ["evaluate"]):
        assert main(argv) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and "error:" in err and "usage" not in err, err
