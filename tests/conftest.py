"""Shared fixtures: the real scenario copied into tests/data, and ../shared when present."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

TESTS = Path(__file__).resolve().parent
DATA = TESTS / "data"
REPO = TESTS.parent


def shared_dir() -> Path | None:
    env = os.environ.get("MPS_OPT_SHARED")
    for cand in ([Path(env)] if env else []) + [REPO.parent / "shared", REPO / ".." / "shared"]:
        if (cand / "data" / "womd").is_dir():
            return cand.resolve()
    return None


SHARED = shared_dir()


@pytest.fixture(scope="session")
def real_scenario():
    from mps_opt.data import load_scenario

    return load_scenario(DATA / "637f20cafde22ff8.tfrecord")


@pytest.fixture(scope="session")
def real_history(real_scenario):
    """The SceneHistory of the real scenario's sim agents, two rollouts."""
    from mps_opt.data.agents import sim_agent_indices
    from mps_opt.scene import initial_history

    return initial_history(real_scenario, sim_agent_indices(real_scenario), 2)


@pytest.fixture(scope="session")
def shared():
    if SHARED is None:
        pytest.skip("../shared (real WOMD data and references) is not available")
    return SHARED
