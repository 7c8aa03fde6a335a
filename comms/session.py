"""The one place that turns a ``CommsConfig`` into a zenoh config and opens sessions.

Defaults (safe on a companion computer)
---------------------------------------
- peer mode, multicast scouting off, nothing listens beyond loopback;
- the first darhp process listens on the well-known endpoint ``tcp/127.0.0.1:7447`` (where
  outside tools such as zenoh-bridge-ros2dds connect); a process that finds it taken listens
  on an ephemeral loopback port instead and connects to 7447 (zenoh retries that connection
  forever, so when the owner exits and a new process takes 7447 the others reconnect);
- gossip scouting (not multicast) runs over those loopback links so that three or more darhp
  processes also meet each other directly: in peer-to-peer mode a peer does not forward
  between two other peers, only for its clients.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Iterable
from pathlib import Path
from types import TracebackType
from typing import Any, TypeVar

import zenoh

from .config import CommsConfig
from .errors import SessionError

log = logging.getLogger(__name__)

_C = TypeVar("_C", bound="Closing")


def _j(value: object) -> str:
    return json.dumps(value)


def build_zenoh_config(cfg: CommsConfig, *, own_well_known: bool = True) -> zenoh.Config:
    """Build the zenoh config of a darhp session.

    Parameters
    ----------
    cfg : CommsConfig
    own_well_known : bool
        Peer mode with ``auto_discovery`` only: listen on the well-known endpoint (True) or
        on the fallback endpoints and connect to the well-known one (False).
        ``open_session`` tries True first and falls back to False when the port is taken.

    Returns
    -------
    zenoh.Config
    """
    z = cfg.zenoh
    listen: list[str] = []
    connect: list[str] = list(z.connect_endpoints)
    if z.mode == "peer":
        listen = list(z.listen_endpoints)
        if z.auto_discovery:
            if own_well_known:
                listen.insert(0, z.well_known_endpoint)
            else:
                listen = list(z.fallback_listen_endpoints) + listen
                connect.insert(0, z.well_known_endpoint)
    elif z.mode == "client":
        if not connect:
            connect = [z.well_known_endpoint]
    else:  # router
        listen = list(z.listen_endpoints) or [z.well_known_endpoint]

    c = zenoh.Config()
    try:
        c.insert_json5("mode", _j(z.mode))
        c.insert_json5("scouting/multicast/enabled", _j(z.multicast_scouting))
        c.insert_json5("scouting/gossip/enabled", _j(z.gossip_scouting))
        c.insert_json5("listen/endpoints", _j(listen))
        c.insert_json5("connect/endpoints", _j(_dedupe(connect)))
        period = max(int(z.connect_retry_period_ms), 50)
        c.insert_json5(
            "connect/retry",
            _j({"period_init_ms": period, "period_max_ms": period, "period_increase_factor": 1.0}),
        )
        if z.mode == "peer":
            # A failed connect must not stop a peer: the well-known owner may come later.
            c.insert_json5("connect/exit_on_failure", "false")
        tls = z.tls
        for name in (
            "root_ca_certificate",
            "listen_certificate",
            "listen_private_key",
            "connect_certificate",
            "connect_private_key",
        ):
            path = getattr(tls, name)
            if path:
                if not Path(path).is_file():
                    raise SessionError(f"comms.zenoh.tls.{name}: no such file {path!r}")
                c.insert_json5(f"transport/link/tls/{name}", _j(str(path)))
        if tls.enable_mtls:
            c.insert_json5("transport/link/tls/enable_mtls", "true")
        if not tls.verify_name_on_connect:
            c.insert_json5("transport/link/tls/verify_name_on_connect", "false")
        acl = _access_control_text(cfg)
        if acl:
            c.insert_json5("access_control", acl)
    except zenoh.ZError as exc:
        raise SessionError(f"invalid zenoh configuration: {exc}") from exc
    return c


def check_session_files(cfg: CommsConfig) -> list[str]:
    """What would stop ``open_session`` for want of a file, without opening anything: every
    TLS path set must be a readable PEM file, a ``tls/`` endpoint needs its certificates,
    mutual TLS needs both sides' certificates, and the access-control file must exist and
    parse (zenoh's JSON5). Returns one message per problem, each naming its key."""
    z, tls = cfg.zenoh, cfg.zenoh.tls
    problems: list[str] = []
    for name in (
        "root_ca_certificate",
        "listen_certificate",
        "listen_private_key",
        "connect_certificate",
        "connect_private_key",
    ):
        path = getattr(tls, name)
        if not path:
            continue
        p = Path(path)
        try:
            head = p.read_bytes()[:4096] if p.is_file() else None
        except OSError as exc:
            problems.append(f"comms.zenoh.tls.{name}: cannot read {path!r} ({exc.strerror})")
            continue
        if head is None:
            problems.append(
                f"comms.zenoh.tls.{name}: no such file {path!r} (a PEM file is required)"
            )
        elif b"-----BEGIN" not in head:
            problems.append(
                f"comms.zenoh.tls.{name}: {path!r} is not a PEM file (no -----BEGIN line)"
            )
    tls_listen = [e for e in z.listen_endpoints if e.startswith("tls/")]
    tls_connect = [e for e in z.connect_endpoints if e.startswith("tls/")]
    if tls_listen and not (tls.listen_certificate and tls.listen_private_key):
        problems.append(
            f"comms.zenoh.listen_endpoints {tls_listen} are TLS: set comms.zenoh.tls."
            "listen_certificate and listen_private_key"
        )
    if tls_connect and not tls.root_ca_certificate:
        problems.append(
            f"comms.zenoh.connect_endpoints {tls_connect} are TLS: set comms.zenoh.tls."
            "root_ca_certificate (the CA that signed the listener)"
        )
    if tls.enable_mtls:
        if tls_connect and not (tls.connect_certificate and tls.connect_private_key):
            problems.append(
                "comms.zenoh.tls.enable_mtls with TLS connect endpoints needs "
                "connect_certificate and connect_private_key"
            )
        if tls_listen and not tls.root_ca_certificate:
            problems.append(
                "comms.zenoh.tls.enable_mtls on a TLS listener needs root_ca_certificate "
                "(the CA its clients' certificates must chain to)"
            )
    try:
        acl = _access_control_text(cfg)
    except SessionError as exc:
        problems.append(str(exc))
        acl = ""
    if acl:
        try:
            zenoh.Config().insert_json5("access_control", acl)
        except zenoh.ZError as exc:
            where = "access_control_json5" if z.access_control_json5 else "access_control_path"
            problems.append(f"comms.zenoh.{where}: not a valid zenoh access_control object: {exc}")
    return problems


def _dedupe(items: list[str]) -> list[str]:
    return list(dict.fromkeys(items))


def _access_control_text(cfg: CommsConfig) -> str:
    z = cfg.zenoh
    if z.access_control_json5:
        return z.access_control_json5
    if z.access_control_path:
        try:
            return Path(z.access_control_path).read_text()
        except OSError as exc:
            raise SessionError(
                f"comms.zenoh.access_control_path: cannot read {z.access_control_path!r} "
                f"({exc.strerror}); a JSON5 file with zenoh's access_control object is "
                "required"
            ) from exc
    return ""


def open_session(cfg: CommsConfig) -> zenoh.Session:
    """Open a zenoh session for ``cfg`` (see the module docstring for the discovery design).

    Raises
    ------
    SessionError
        zenoh refused the config or could not open (e.g. a listen endpoint is taken).
    """
    z = cfg.zenoh
    if z.mode == "peer" and z.auto_discovery:
        try:
            session = zenoh.open(build_zenoh_config(cfg, own_well_known=True))
            log.info("zenoh peer listening on the well-known endpoint %s", z.well_known_endpoint)
            return session
        except zenoh.ZError as exc:
            log.info(
                "well-known endpoint %s is taken (%s); listening on %s and connecting to it",
                z.well_known_endpoint,
                str(exc).split(" at ", 1)[0],
                list(z.fallback_listen_endpoints),
            )
        try:
            return zenoh.open(build_zenoh_config(cfg, own_well_known=False))
        except zenoh.ZError as exc:
            raise SessionError(f"cannot open zenoh session: {exc}") from exc
    try:
        return zenoh.open(build_zenoh_config(cfg))
    except zenoh.ZError as exc:
        raise SessionError(f"cannot open zenoh session: {exc}") from exc


def undeclare_all(entities: Iterable[Any]) -> None:
    """Undeclare zenoh subscribers/publishers/queryables, tolerating a closed session."""
    for ent in entities:
        try:
            ent.undeclare()
        except zenoh.ZError as err:  # the session may already be closed
            log.debug("undeclare failed: %s", err)


class Closing:
    """Context-manager protocol for the zenoh wrappers: ``with X(...) as x`` calls
    ``x.close()`` on the way out. Subclasses define ``close`` (and may extend ``__enter__``)."""

    def close(self) -> None:
        raise NotImplementedError

    def __enter__(self: _C) -> _C:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()
