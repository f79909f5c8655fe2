"""Fixtures of the data I/O tests (paths in io_paths.py)."""

from __future__ import annotations

from pathlib import Path

import pytest

from io_paths import SHARED


@pytest.fixture
def shared() -> Path:
    if not SHARED.is_dir():
        pytest.skip("../shared is not available")
    return SHARED
