"""``mps-opt inspect / render / evaluate`` through mps_opt.cli.main: outputs, exit codes,
and bad input -> exit 2 with one line on stderr, never a traceback."""

from __future__ import annotations

import importlib
import json

import numpy as np
import pytest

from io_paths import LOCAL_JSON, LOCAL_SUBMISSION, LOCAL_TFRECORD, SHARED_TFRECORDS, TESTS_DATA
from mps_opt.cli import main
from mps_opt.data.tfrecord import iter_records, write_records
from mps_opt.rollouts import rollouts_from_proto, write_rollouts

pb = pytest.importorskip("waymo_open_dataset.protos.sim_agents_submission_pb2")


def run(capsys, *argv):
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def assert_one_line_error(code, err, *fragments):
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert "Traceback" not in err
    for f in fragments:
        assert f in lines[0], lines[0]


@pytest.fixture(scope="module")
def official_rollouts():
    sub = pb.SimAgentsChallengeSubmission.FromString(LOCAL_SUBMISSION.read_bytes())
    return rollouts_from_proto(sub.scenario_rollouts[0])


@pytest.fixture
def corrupt_tfrecord(tmp_path):
    data = bytearray(LOCAL_TFRECORD.read_bytes())
    data[1000] ^= 0xFF
    p = tmp_path / "corrupt.tfrecord"
    p.write_bytes(bytes(data))
    return p


def test_inspect_json_counts(capsys):
    code, out, _ = run(capsys, "inspect", LOCAL_TFRECORD, "--json")
    assert code == 0
    s = json.loads(out)
    assert (s["scenario_id"], s["num_tracks"], s["num_sim_agents"]) == ("637f20cafde22ff8", 83, 50)
    assert s["num_steps"] == 91 and s["num_eval_agents"] >= 1
    assert set(s["map_features"]) == {"lane", "road_line", "road_edge", "stop_sign", "crosswalk",
                                      "speed_bump", "driveway"}
    assert s["map_features"]["road_edge"] > 0
    from waymo_open_dataset.protos import scenario_pb2

    proto = scenario_pb2.Scenario.FromString(next(iter_records(LOCAL_TFRECORD)))
    assert s["sdc_id"] == proto.tracks[proto.sdc_track_index].id


@pytest.mark.skipif(not SHARED_TFRECORDS, reason="../shared is not available")
def test_inspect_shared_tfrecords(capsys):
    expected = {"637f20cafde22ff8": (83, 50), "ee519cf571686d19": (257, 84)}
    code, out, _ = run(capsys, "inspect", *SHARED_TFRECORDS, "--json")
    assert code == 0
    got = {d["scenario_id"]: (d["num_tracks"], d["num_sim_agents"])
           for d in map(json.loads, out.splitlines())}
    assert got == expected


def test_inspect_directory_and_text(capsys):
    code, out, _ = run(capsys, "inspect", TESTS_DATA, "--json")
    assert code == 0
    ids = [json.loads(line)["scenario_id"] for line in out.splitlines()]
    assert sorted(ids) == sorted(["637f20cafde22ff8", "1c365f15b70ebdbf",
                                  "gpudrive_tfrecord-00031-of-01000_45"])
    code, out, _ = run(capsys, "inspect", LOCAL_JSON[1])
    assert code == 0 and "26 tracks, 15 sim agents" in out


def test_render_png(capsys, tmp_path):
    import imageio.v2 as imageio

    out = tmp_path / "s.png"
    code, _, _ = run(capsys, "render", LOCAL_TFRECORD, "--out", out)
    assert code == 0
    img = imageio.imread(out)
    assert img.ndim == 3 and min(img.shape[:2]) > 500
    assert (img[..., :3] < 200).mean() > 0.02  # something was drawn


def test_render_gif_of_a_rollout(capsys, tmp_path):
    import imageio.v2 as imageio

    out = tmp_path / "r.gif"
    code, _, err = run(capsys, "render", LOCAL_TFRECORD, "--rollouts", LOCAL_SUBMISSION,
                       "--out", out, "--rollout", 3)
    assert code == 0, err
    frames = imageio.mimread(out)
    assert len(frames) == 91
    assert not np.array_equal(frames[20], frames[80])  # it moves


def test_render_png_of_every_rollout(capsys, tmp_path, official_rollouts):
    import dataclasses

    import imageio.v2 as imageio

    out = tmp_path / "fan.png"
    code, _, err = run(capsys, "render", LOCAL_TFRECORD, "--rollouts", LOCAL_SUBMISSION,
                       "--out", out)
    assert code == 0, err
    fan = imageio.imread(out)[..., :3].astype(int)
    # the same rollouts with every rollout moved 30 m sideways but the first: if all
    # rollouts are drawn, the picture changes; if only the first were, it would not
    r = official_rollouts
    moved = dataclasses.replace(r, x=np.concatenate([r.x[:1], r.x[1:] + 30.0]))
    other = write_rollouts(tmp_path / "moved.binproto", moved)
    out2 = tmp_path / "fan2.png"
    assert run(capsys, "render", LOCAL_TFRECORD, "--rollouts", other, "--out", out2)[0] == 0
    fan2 = imageio.imread(out2)[..., :3].astype(int)
    assert fan.shape == fan2.shape and min(fan.shape[:2]) > 500
    assert (np.abs(fan - fan2).sum(-1) > 0).mean() > 0.001


def test_bad_inputs_exit_2_with_one_line(capsys, tmp_path, corrupt_tfrecord, official_rollouts):
    missing = tmp_path / "missing.tfrecord"
    assert_one_line_error(*run(capsys, "inspect", missing)[::2], "missing.tfrecord", "no such file")
    code, _, err = run(capsys, "inspect", corrupt_tfrecord)
    assert_one_line_error(code, err, "corrupt.tfrecord", "record 0", "checksum")
    code, _, err = run(capsys, "render", corrupt_tfrecord, "--out", tmp_path / "x.png")
    assert_one_line_error(code, err, "corrupt.tfrecord")
    code, _, err = run(capsys, "evaluate", corrupt_tfrecord, "--rollouts", LOCAL_SUBMISSION)
    assert_one_line_error(code, err, "corrupt.tfrecord")
    garbage = tmp_path / "g.json"
    garbage.write_text("{oops")
    assert_one_line_error(*run(capsys, "inspect", garbage)[::2], "g.json", "not valid JSON")
    # Rollouts of another scenario.
    code, _, err = run(capsys, "evaluate", LOCAL_JSON[0], "--rollouts", LOCAL_SUBMISSION)
    assert_one_line_error(code, err, "637f20cafde22ff8", "1c365f15b70ebdbf")
    # Wrong agent set.
    r = official_rollouts
    import dataclasses

    short = dataclasses.replace(r, object_id=r.object_id[1:], x=r.x[:, 1:], y=r.y[:, 1:],
                                z=r.z[:, 1:], heading=r.heading[:, 1:])
    bad = write_rollouts(tmp_path / "short.binproto", short)
    for cmd in (["evaluate", LOCAL_TFRECORD, "--rollouts", bad, "--metrics", "official"],
                ["render", LOCAL_TFRECORD, "--rollouts", bad, "--out", tmp_path / "a.gif"]):
        code, _, err = run(capsys, *cmd)
        assert_one_line_error(code, err, "wrong agent set", f"missing sim agents [{int(r.object_id[0])}]")
    # A rollouts file that is no proto at all, and an empty one.
    noise = tmp_path / "noise.binproto"
    noise.write_bytes(np.random.default_rng(0).bytes(3000))
    code, _, err = run(capsys, "evaluate", LOCAL_TFRECORD, "--rollouts", noise)
    assert_one_line_error(code, err, "noise.binproto")
    empty = tmp_path / "empty.binproto"
    empty.write_bytes(b"")
    assert_one_line_error(*run(capsys, "evaluate", LOCAL_TFRECORD, "--rollouts", empty)[::2], "empty")
    # A TFRecord whose record is not a Scenario.
    notscen = tmp_path / "rollouts.tfrecord"
    write_records(notscen, [LOCAL_SUBMISSION.read_bytes()])
    assert_one_line_error(*run(capsys, "inspect", notscen)[::2], "rollouts.tfrecord", "record 0",
                          "not a Scenario")
    # Wrong output kinds / rollout index.
    assert_one_line_error(*run(capsys, "render", LOCAL_TFRECORD, "--out", tmp_path / "x.jpg")[::2], ".png")
    assert_one_line_error(*run(capsys, "render", LOCAL_TFRECORD, "--rollouts", LOCAL_SUBMISSION,
                               "--out", tmp_path / "x.jpg")[::2], ".gif", ".png")
    assert_one_line_error(*run(capsys, "render", LOCAL_TFRECORD, "--rollouts", LOCAL_SUBMISSION,
                               "--out", tmp_path / "x.gif", "--rollout", 40)[::2], "--rollout 40")


def test_evaluate_fast(capsys):
    code, out, err = run(capsys, "evaluate", LOCAL_TFRECORD, "--rollouts", LOCAL_SUBMISSION,
                         "--json")
    try:
        importlib.import_module("mps_opt.metrics").compute_metrics  # noqa: B018
    except (ImportError, AttributeError):
        assert_one_line_error(code, err, "fast metrics are not available")
    else:
        assert code == 0, err
        values = json.loads(out)
        assert values["scenario_id"] == "637f20cafde22ff8" and "metametric" in values
