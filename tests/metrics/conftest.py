import pytest

from metrics_helpers import scenario_by_id


@pytest.fixture(scope="session")
def s1():
    """The real scenario 637f20cafde22ff8 (50 sim agents) copied into tests/data."""
    return scenario_by_id("637f20cafde22ff8")
