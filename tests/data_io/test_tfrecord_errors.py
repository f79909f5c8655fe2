"""TFRecord framing: round trip and every kind of corruption -> InputError(file, record)."""

from __future__ import annotations

import struct

import numpy as np
import pytest

from io_paths import LOCAL_JSON, LOCAL_SUBMISSION, LOCAL_TFRECORD
from mps_opt.data.tfrecord import encode_record, iter_records, masked_crc32c, write_records
from mps_opt.data.womd import iter_scenario_protos, iter_tfrecord_scenarios
from mps_opt.errors import InputError


def _errors(path):
    with pytest.raises(InputError) as e:
        list(iter_tfrecord_scenarios(path))
    assert str(path) in str(e.value)
    return e.value


def test_round_trip_records(tmp_path):
    rng = np.random.default_rng(0)
    records = [b"", b"x", rng.bytes(1000), rng.bytes(70000)]
    p = tmp_path / "r.tfrecord"
    assert write_records(p, records) == 4
    assert list(iter_records(p)) == records
    assert p.stat().st_size == sum(len(r) + 16 for r in records)
    assert not list(tmp_path.glob(".*tmp*"))  # atomic write leaves no temp file


def test_masked_crc_known_value():
    # TFRecord header of an empty record: length 0 -> masked crc of 8 zero bytes.
    assert encode_record(b"")[:8] == b"\0" * 8
    assert struct.unpack("<I", encode_record(b"")[8:12])[0] == masked_crc32c(b"\0" * 8)


def test_real_file_reads(tmp_path):
    protos = list(iter_scenario_protos(LOCAL_TFRECORD))
    assert len(protos) == 1 and protos[0].scenario_id == "637f20cafde22ff8"


def _copy_with_second_record(tmp_path):
    """A two-record file: the real scenario twice, so record index 1 can be corrupted."""
    payload = next(iter_records(LOCAL_TFRECORD))
    p = tmp_path / "two.tfrecord"
    write_records(p, [payload, payload])
    return p, len(encode_record(payload))


def test_empty_file(tmp_path):
    p = tmp_path / "empty.tfrecord"
    p.write_bytes(b"")
    e = _errors(p)
    assert "empty" in e.problem


@pytest.mark.parametrize("cut", [5, 12 + 100, -2])
def test_truncated(tmp_path, cut):
    p, rec_len = _copy_with_second_record(tmp_path)
    data = p.read_bytes()
    # Truncate inside record 1: its header, its payload, its payload checksum.
    end = rec_len + cut if cut > 0 else len(data) + cut
    p.write_bytes(data[:end])
    e = _errors(p)
    assert e.record == 1 and "truncated" in e.problem


@pytest.mark.parametrize("offset, what", [(3, "length"), (10, "length"), (500, "payload"),
                                          (-1, "payload")])
def test_flipped_byte(tmp_path, offset, what):
    p, rec_len = _copy_with_second_record(tmp_path)
    data = bytearray(p.read_bytes())
    pos = rec_len + offset if offset >= 0 else len(data) + offset
    data[pos] ^= 0x40
    p.write_bytes(bytes(data))
    e = _errors(p)
    assert e.record == 1 and what in e.problem and "checksum" in e.problem


def test_not_a_tfrecord(tmp_path):
    e = _errors(LOCAL_JSON[0])
    assert e.record == 0 and "not a TFRecord" in e.problem
    p = tmp_path / "tiny.tfrecord"
    p.write_bytes(b"hello")
    assert _errors(p).record == 0


def test_records_that_are_not_scenarios(tmp_path):
    rng = np.random.default_rng(1)
    p = tmp_path / "random.tfrecord"
    payload = next(iter_records(LOCAL_TFRECORD))
    write_records(p, [payload, rng.bytes(4000)])
    e = _errors(p)
    assert e.record == 1 and "not a Scenario" in e.problem
    # A well-formed proto of another kind (the official submission) is not a Scenario.
    q = tmp_path / "submission.tfrecord"
    write_records(q, [LOCAL_SUBMISSION.read_bytes()])
    e = _errors(q)
    assert e.record == 0 and "not a Scenario" in e.problem


def test_scenario_rollouts_record_is_not_a_scenario(tmp_path):
    from waymo_open_dataset.protos import sim_agents_submission_pb2 as pb

    sub = pb.SimAgentsChallengeSubmission.FromString(LOCAL_SUBMISSION.read_bytes())
    q = tmp_path / "rollouts.tfrecord"
    write_records(q, [sub.scenario_rollouts[0].SerializeToString()])
    e = _errors(q)
    assert e.record == 0 and "not a Scenario" in e.problem


def test_missing_and_directory(tmp_path):
    assert "no such file" in _errors(tmp_path / "nope.tfrecord").problem
    assert "directory" in _errors(tmp_path).problem
