"""Fixtures of the comms tests (the shared ones are in tests/conftest.py)."""

from __future__ import annotations

import pytest

from darhp.comms.config import CommsConfig


@pytest.fixture
def pair_cfgs(isolated_pair) -> tuple[CommsConfig, CommsConfig]:
    return isolated_pair("t")
