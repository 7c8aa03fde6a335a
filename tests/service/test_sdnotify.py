"""sd_notify datagrams received by a real AF_UNIX datagram socket standing in for systemd."""

from __future__ import annotations

import os
import socket
import uuid
from pathlib import Path

import pytest

from darhp.service.sdnotify import SdNotifier


def _recv(sock: socket.socket) -> str:
    sock.settimeout(2.0)
    return sock.recv(4096).decode()


def test_path_socket(tmp_path: Path) -> None:
    path = tmp_path / "notify.sock"
    with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as sysd:
        sysd.bind(str(path))
        n = SdNotifier({"NOTIFY_SOCKET": str(path)})
        assert n.enabled
        assert n.ready("connecting")
        assert _recv(sysd) == "READY=1\nSTATUS=connecting"
        assert n.watchdog()
        assert _recv(sysd) == "WATCHDOG=1"
        assert n.status("chasing\nthe actor")
        assert _recv(sysd) == "STATUS=chasing the actor"
        assert n.stopping()
        assert _recv(sysd) == "STOPPING=1"
        assert n.sent == 4
        n.close()


def test_abstract_socket() -> None:
    name = f"darhp-test-{uuid.uuid4().hex}"
    with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as sysd:
        sysd.bind(b"\0" + name.encode())
        n = SdNotifier({"NOTIFY_SOCKET": "@" + name})
        assert n.notify(READY=1)
        assert _recv(sysd) == "READY=1"
        n.close()


def test_disabled_without_socket() -> None:
    n = SdNotifier({})
    assert not n.enabled
    assert not n.ready()
    assert n.watchdog_interval_s is None


def test_missing_socket_counts_errors(tmp_path: Path) -> None:
    n = SdNotifier({"NOTIFY_SOCKET": str(tmp_path / "absent.sock")})
    assert not n.watchdog()
    assert n.errors == 1


@pytest.mark.parametrize(
    ("env", "expected"),
    [
        ({"WATCHDOG_USEC": "2000000"}, 2.0),
        ({"WATCHDOG_USEC": "2000000", "WATCHDOG_PID": str(os.getpid())}, 2.0),
        ({"WATCHDOG_USEC": "2000000", "WATCHDOG_PID": "1"}, None),  # meant for another process
        ({"WATCHDOG_USEC": "abc"}, None),
        ({}, None),
    ],
)
def test_watchdog_interval(env: dict[str, str], expected: float | None) -> None:
    assert SdNotifier(env).watchdog_interval_s == expected


def test_a_receiver_that_does_not_read_never_blocks_the_sender(tmp_path: Path) -> None:
    path = tmp_path / "full.sock"
    with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as sysd:
        sysd.bind(str(path))
        n = SdNotifier({"NOTIFY_SOCKET": str(path)})
        results = [n.watchdog() for _ in range(500)]  # the kernel queue holds far fewer
        assert results[0] and not all(results)
        assert n.errors == results.count(False)
        n.close()
