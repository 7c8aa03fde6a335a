"""Suite-wide checks."""

from __future__ import annotations

import sys

import pytest

# The source folders install as darhp.planner, darhp.comms, ...; importing one of them as a
# top-level package (possible from the repository root) makes a second copy of every class.
SOURCE_FOLDERS = ("planner", "comms", "service", "sim")


@pytest.fixture(autouse=True, scope="session")
def _only_darhp_imports():
    yield
    stray = sorted(m for m in sys.modules if m.split(".")[0] in SOURCE_FOLDERS)
    assert not stray, f"imported as top-level packages instead of darhp.*: {stray[:5]}"
