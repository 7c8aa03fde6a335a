"""Shared helpers for comms tests: free loopback ports and isolated session configs."""

from __future__ import annotations

import socket
import subprocess
from pathlib import Path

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


def _openssl(*args: str, cwd: Path) -> None:
    subprocess.run(["openssl", *args], cwd=cwd, check=True, capture_output=True)


def make_ca(d: Path, name: str) -> None:
    """A self-signed EC CA ``d/name.pem`` + ``d/name.key`` (valid 2 days)."""
    _openssl("req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes",
             "-keyout", f"{name}.key", "-out", f"{name}.pem", "-days", "2", "-subj", f"/CN={name}", cwd=d)


def issue_cert(d: Path, ca: str, name: str, cn: str) -> None:
    """``d/name.pem`` + ``d/name.key`` with common name ``cn``, signed by ``ca``, for a TLS
    server (SAN localhost, 127.0.0.1) and client alike."""
    _openssl("req", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes",
             "-keyout", f"{name}.key", "-out", f"{name}.csr", "-subj", f"/CN={cn}", cwd=d)
    (d / f"{name}.ext").write_text(
        "subjectAltName=DNS:localhost,IP:127.0.0.1\nbasicConstraints=CA:FALSE\n"
        "keyUsage=digitalSignature,keyEncipherment\nextendedKeyUsage=serverAuth,clientAuth\n")
    _openssl("x509", "-req", "-in", f"{name}.csr", "-CA", f"{ca}.pem", "-CAkey", f"{ca}.key",
             "-CAcreateserial", "-out", f"{name}.pem", "-days", "2", "-extfile", f"{name}.ext", cwd=d)
