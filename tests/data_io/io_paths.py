"""Fixture locations for the data I/O tests: tests/data (always there) and ../shared
(real data; tests that need it skip when it is absent). A named module, not conftest:
``from conftest import`` picks whichever conftest.py was imported first when several
test folders run in one pytest command."""

from __future__ import annotations

import os
from pathlib import Path

TESTS_DATA = Path(__file__).resolve().parents[1] / "data"
REPO = Path(__file__).resolve().parents[2]


def shared_dir() -> Path:
    env = os.environ.get("MPS_OPT_SHARED")
    return Path(env) if env else REPO / ".." / "shared"


SHARED = shared_dir()
SHARED_JSON = sorted((SHARED / "data" / "womd" / "json").glob("*.json"))
SHARED_TFRECORDS = sorted((SHARED / "data" / "womd" / "tfrecord").glob("*.tfrecord"))
LOCAL_JSON = sorted(TESTS_DATA.glob("*.json"))
LOCAL_TFRECORD = TESTS_DATA / "637f20cafde22ff8.tfrecord"
LOCAL_SUBMISSION = TESTS_DATA / "test_submission_637f20cafde22ff8.binproto"

# Every JSON scenario available: the two copies in tests/data plus the shared ones.
ALL_JSON = LOCAL_JSON + SHARED_JSON
ALL_TFRECORDS = [LOCAL_TFRECORD] + [p for p in SHARED_TFRECORDS if p.name != LOCAL_TFRECORD.name]


def ids(paths):
    return [f"{p.parent.parent.name}/{p.name}" for p in paths]


# One file per scenario (the shared set when there, else the local copies).
UNIQUE_JSON = SHARED_JSON or LOCAL_JSON
