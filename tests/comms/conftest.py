"""Shared helpers for comms tests: free loopback ports and isolated session configs."""

from __future__ import annotations

import socket

import pytest

from darhp.comms.config import CommsConfig, ZenohConfig


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago (test-specific, never 7447)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def isolated_pair(namespace: str = "") -> tuple[CommsConfig, CommsConfig]:
    """Two configs that talk only to each other over a fresh loopback port."""
    port = free_port()
    listen = CommsConfig(
        namespace=namespace,
        zenoh=ZenohConfig(
            auto_discovery=False, gossip_scouting=False, listen_endpoints=(f"tcp/127.0.0.1:{port}",)
        ),
    )
    connect = CommsConfig(
        namespace=namespace,
        zenoh=ZenohConfig(
            auto_discovery=False,
            gossip_scouting=False,
            connect_endpoints=(f"tcp/127.0.0.1:{port}",),
        ),
    )
    return listen, connect


@pytest.fixture
def pair_cfgs() -> tuple[CommsConfig, CommsConfig]:
    return isolated_pair("t")
