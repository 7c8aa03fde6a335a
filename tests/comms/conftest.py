"""Fixtures of the comms tests (the shared ones are in tests/conftest.py).

``make_ca`` and ``issue_cert`` make throw-away TLS certificates with the openssl command.
"""

from __future__ import annotations

import subprocess
from pathlib import Path

import pytest

from darhp.comms.config import CommsConfig


@pytest.fixture
def pair_cfgs(isolated_pair) -> tuple[CommsConfig, CommsConfig]:
    return isolated_pair("t")


def _openssl(*args: str, cwd: Path) -> None:
    subprocess.run(["openssl", *args], cwd=cwd, check=True, capture_output=True)


def _make_ca(d: Path, name: str) -> None:
    """A self-signed EC CA ``d/name.pem`` + ``d/name.key`` (valid 2 days)."""
    _openssl(
        "req",
        "-x509",
        "-newkey",
        "ec",
        "-pkeyopt",
        "ec_paramgen_curve:prime256v1",
        "-nodes",
        "-keyout",
        f"{name}.key",
        "-out",
        f"{name}.pem",
        "-days",
        "2",
        "-subj",
        f"/CN={name}",
        cwd=d,
    )


def _issue_cert(d: Path, ca: str, name: str, cn: str) -> None:
    """``d/name.pem`` + ``d/name.key`` with common name ``cn``, signed by ``ca``, for a TLS
    server (SAN localhost, 127.0.0.1) and client alike."""
    _openssl(
        "req",
        "-newkey",
        "ec",
        "-pkeyopt",
        "ec_paramgen_curve:prime256v1",
        "-nodes",
        "-keyout",
        f"{name}.key",
        "-out",
        f"{name}.csr",
        "-subj",
        f"/CN={cn}",
        cwd=d,
    )
    (d / f"{name}.ext").write_text(
        "subjectAltName=DNS:localhost,IP:127.0.0.1\nbasicConstraints=CA:FALSE\n"
        "keyUsage=digitalSignature,keyEncipherment\nextendedKeyUsage=serverAuth,clientAuth\n"
    )
    _openssl(
        "x509",
        "-req",
        "-in",
        f"{name}.csr",
        "-CA",
        f"{ca}.pem",
        "-CAkey",
        f"{ca}.key",
        "-CAcreateserial",
        "-out",
        f"{name}.pem",
        "-days",
        "2",
        "-extfile",
        f"{name}.ext",
        cwd=d,
    )


@pytest.fixture(scope="session")
def make_ca():
    """``make_ca(dir, name)``: a self-signed CA ``dir/name.pem`` + ``.key``."""
    return _make_ca


@pytest.fixture(scope="session")
def issue_cert():
    """``issue_cert(dir, ca, name, cn)``: a certificate signed by ``ca`` with common name ``cn``."""
    return _issue_cert
