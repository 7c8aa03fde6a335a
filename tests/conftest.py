"""Suite-wide fixtures and checks.

Helpers that several test modules share are fixtures here (test modules never import each
other): ``free_port``, ``comms_config`` (a loopback zenoh peer that listens on or connects to
one endpoint) and ``isolated_pair`` (two such configs that talk only to each other),
``wait_for`` (poll a condition with a deadline), ``moving_rectangle`` (synthetic footage).
"""

from __future__ import annotations

import socket
import sys
import threading
import time
from collections.abc import Callable

import pytest

from darhp.comms.config import CommsConfig, ZenohConfig

# The source folders install as darhp.planner, darhp.comms, ...; importing one of them as a
# top-level package (possible from the repository root) makes a second copy of every class.
SOURCE_FOLDERS = ("planner", "comms", "service", "sim")
WAIT_TIMEOUT_S = 15.0


@pytest.fixture(autouse=True, scope="session")
def _only_darhp_imports():
    yield
    stray = sorted(m for m in sys.modules if m.split(".")[0] in SOURCE_FOLDERS)
    assert not stray, f"imported as top-level packages instead of darhp.*: {stray[:5]}"


def _free_port(kind: int = socket.SOCK_STREAM) -> int:
    """A port on 127.0.0.1 that was free a moment ago (TCP by default; never 7447)."""
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _comms_config(endpoint: str, *, listen: bool, namespace: str = "") -> CommsConfig:
    """A peer on loopback only, no discovery: one side listens on ``endpoint``, the other
    connects to it."""
    z = ZenohConfig(
        mode="peer",
        auto_discovery=False,
        listen_endpoints=(endpoint,) if listen else (),
        connect_endpoints=() if listen else (endpoint,),
        multicast_scouting=False,
        gossip_scouting=False,
        connect_retry_period_ms=100,
    )
    return CommsConfig(namespace=namespace, zenoh=z)


def _isolated_pair(namespace: str = "") -> tuple[CommsConfig, CommsConfig]:
    """(listen, connect): two comms configs that talk only to each other over a fresh
    loopback port (no scouting, no well-known endpoint)."""
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    return (
        _comms_config(endpoint, listen=True, namespace=namespace),
        _comms_config(endpoint, listen=False, namespace=namespace),
    )


def _wait_for(
    cond: Callable[[], object],
    timeout_s: float = WAIT_TIMEOUT_S,
    action: Callable[[], object] | None = None,
) -> bool:
    """Poll ``cond`` (running ``action`` before each poll, e.g. a re-publish) until true."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if action is not None:
            action()
        if cond():
            return True
        threading.Event().wait(0.05)
    return bool(cond())


@pytest.fixture(scope="session")
def free_port() -> Callable[..., int]:
    return _free_port


@pytest.fixture(scope="session")
def comms_config() -> Callable[..., CommsConfig]:
    """``comms_config(endpoint, listen=True|False, namespace="")``."""
    return _comms_config


@pytest.fixture(scope="session")
def isolated_pair() -> Callable[..., tuple[CommsConfig, CommsConfig]]:
    return _isolated_pair


@pytest.fixture(scope="session")
def wait_for() -> Callable[..., bool]:
    return _wait_for
