"""Comms configuration: the ``[comms]`` table of the darhp TOML file.

Load with ``planner.config.from_mapping(CommsConfig, toml["comms"])`` or
``load_comms_config(path)``. Every limit carries its unit in its name.

Example
-------
.. code-block:: toml

    [comms]
    namespace = "drone1"            # keys become drone1/target/pose, ...

    [comms.zenoh]
    mode = "peer"                   # or "client" (then set connect_endpoints to a router)
    connect_endpoints = ["tcp/192.168.1.10:7447"]

    [comms.limits]
    max_cloud_points = 2000000
    future_stamp_tolerance_s = 0.5
"""

from __future__ import annotations

import math

try:
    import tomllib
except ImportError:  # Python 3.10
    import tomli as tomllib  # type: ignore[no-redef]
from dataclasses import dataclass, field
from pathlib import Path

from ..util.config import ConfigError, from_mapping

WELL_KNOWN_ENDPOINT = "tcp/127.0.0.1:7447"


@dataclass(frozen=True, slots=True)
class KeyConfig:
    """Key expressions (before the namespace prefix). A ROS topic ``/a/b`` is the key ``a/b``
    through zenoh-bridge-ros2dds."""

    target_pose: str = "target/pose"
    target_cloud: str = "target/cloud"
    map_cloud: str = "map/cloud"
    map_origin: str = "map/origin"  # the map's geodetic origin (comms.map_origin), JSON in a String
    plan_path: str = "plan/path"
    plan_viewpoints: str = "plan/viewpoints"
    plan_setpoint: str = "plan/setpoint"
    status: str = "status"


@dataclass(frozen=True, slots=True)
class TlsConfig:
    """Certificate paths (PEM) for ``tls/...`` endpoints; empty strings are left unset.

    ``root_ca_certificate`` is the CA a connecting side trusts; ``listen_*`` is the
    listener's certificate chain and key; ``connect_*`` and ``enable_mtls`` give mutual TLS.
    """

    root_ca_certificate: str = ""
    listen_certificate: str = ""
    listen_private_key: str = ""
    connect_certificate: str = ""
    connect_private_key: str = ""
    enable_mtls: bool = False
    verify_name_on_connect: bool = True


@dataclass(frozen=True, slots=True)
class ZenohConfig:
    """How the session is built (see ``comms.session.build_zenoh_config``).

    With ``mode = "peer"`` and ``auto_discovery`` on (the defaults) the session listens on
    ``well_known_endpoint`` if it is free; otherwise it listens on ``fallback_listen_endpoints``
    (an ephemeral loopback port) and connects to ``well_known_endpoint``. Gossip scouting
    (multicast stays off) then introduces the darhp processes to one another over those
    loopback links. ``listen_endpoints`` / ``connect_endpoints`` add to that; with
    ``auto_discovery = false`` they are used exactly as given.
    """

    mode: str = "peer"
    auto_discovery: bool = True
    well_known_endpoint: str = WELL_KNOWN_ENDPOINT
    fallback_listen_endpoints: tuple[str, ...] = ("tcp/127.0.0.1:0",)
    listen_endpoints: tuple[str, ...] = ()
    connect_endpoints: tuple[str, ...] = ()
    multicast_scouting: bool = False
    gossip_scouting: bool = True
    connect_retry_period_ms: int = 1000
    tls: TlsConfig = field(default_factory=TlsConfig)
    access_control_path: str = ""  # JSON5 file holding zenoh's "access_control" object
    access_control_json5: str = ""  # the same object inline (wins over the path)
    # listening on a wildcard address (0.0.0.0, [::]) is refused unless this says it is meant
    listen_on_all_interfaces: bool = False


@dataclass(frozen=True, slots=True)
class LimitsConfig:
    """Validation limits applied to every input (see comms/README.md, "Validation")."""

    max_cloud_points: int = 2_000_000
    max_payload_bytes: int = 64 * 1024 * 1024
    quat_norm_tolerance: float = 1e-3
    future_stamp_tolerance_s: float = 1.0
    drop_nonfinite_points: bool = False  # False: a cloud with any NaN/inf point is rejected
    pose_history_length: int = 64
    pose_history_max_age_s: float = 5.0
    # A pose history reset (the source restarted with older stamps) needs this many
    # consecutive old poses, consistent among themselves (increasing stamps, plausible
    # speed), spread over at least history_reset_min_s of receive time, with no fresh pose
    # in between: a burst of stale poses is rejected, never a reset.
    out_of_order_reset_count: int = 20
    history_reset_min_s: float = 1.0
    # Plausibility: |coordinate| bound before the service knows its region, the region's
    # reach beyond the geofence / the map (set by the service) and the actor's top speed
    # between consecutive poses.
    max_position_abs_m: float = 100_000.0
    pose_reach_m: float = 100.0
    max_pose_speed_m_s: float = 20.0
    reject_log_interval_s: float = 5.0
    # Receive path: poses queue (oldest dropped beyond this), each cloud key keeps only its
    # latest undecoded payload and is decoded at most once per cloud_min_interval_s.
    pose_queue_length: int = 256
    cloud_min_interval_s: float = 1.0
    # A different cloud with an older stamp than the stored one replaces it after this many
    # receipts while the stored cloud is not re-published (the real source is back).
    cloud_reclaim_count: int = 3

    def __post_init__(self) -> None:
        for name in (
            "max_cloud_points",
            "max_payload_bytes",
            "out_of_order_reset_count",
            "pose_queue_length",
            "cloud_reclaim_count",
        ):
            v = getattr(self, name)
            if not (isinstance(v, int) and v >= 1):
                raise ConfigError(f"comms.limits.{name} must be an integer >= 1, got {v!r}")
        if self.pose_history_length < 2:
            raise ConfigError(
                f"comms.limits.pose_history_length must be >= 2, got {self.pose_history_length}"
            )
        for name in (
            "quat_norm_tolerance",
            "pose_history_max_age_s",
            "max_position_abs_m",
            "pose_reach_m",
            "max_pose_speed_m_s",
            "reject_log_interval_s",
        ):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ConfigError(f"comms.limits.{name} must be a positive number, got {v!r}")
        for name in ("history_reset_min_s", "cloud_min_interval_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ConfigError(f"comms.limits.{name} must be a number >= 0, got {v!r}")
        if not self.future_stamp_tolerance_s >= 0:  # inf disables the check
            raise ConfigError(
                "comms.limits.future_stamp_tolerance_s must be >= 0 (inf disables it), "
                f"got {self.future_stamp_tolerance_s!r}"
            )


@dataclass(frozen=True, slots=True)
class FramesConfig:
    """Expected ``header.frame_id`` values; an empty string accepts any frame."""

    map_frame_id: str = "map"
    actor_frame_id: str = "actor"


@dataclass(frozen=True, slots=True)
class OutputConfig:
    """Maximum output rates; extra publish calls within the period are dropped."""

    path_max_rate_hz: float = 2.0
    setpoint_max_rate_hz: float = 20.0
    status_max_rate_hz: float = 1.0
    path_samples: int = 41


@dataclass(frozen=True, slots=True)
class CommsConfig:
    """The ``[comms]`` tree."""

    namespace: str = ""
    keys: KeyConfig = field(default_factory=KeyConfig)
    zenoh: ZenohConfig = field(default_factory=ZenohConfig)
    limits: LimitsConfig = field(default_factory=LimitsConfig)
    frames: FramesConfig = field(default_factory=FramesConfig)
    outputs: OutputConfig = field(default_factory=OutputConfig)

    def __post_init__(self) -> None:
        ns = self.namespace.strip("/")
        if any(c in ns for c in "*$#?") or "//" in ns:
            raise ConfigError(f"comms.namespace {self.namespace!r} is not a plain key prefix")
        object.__setattr__(self, "namespace", ns)
        if self.zenoh.mode not in ("peer", "client", "router"):
            raise ConfigError(
                f"comms.zenoh.mode must be peer, client or router, got {self.zenoh.mode!r}"
            )

        z = self.zenoh
        named = [("well_known_endpoint", z.well_known_endpoint)]
        for name in ("fallback_listen_endpoints", "listen_endpoints", "connect_endpoints"):
            named += [(name, e) for e in getattr(z, name)]
        for name, endpoint in named:
            bad = endpoint_problem(endpoint)
            if bad:
                raise ConfigError(f"comms.zenoh.{name}: {endpoint!r} {bad}")
        listening = [e for n, e in named if n != "connect_endpoints"]
        wild = [e for e in listening if endpoint_host(e) in WILDCARD_HOSTS]
        if wild and not z.listen_on_all_interfaces:
            raise ConfigError(
                f"comms.zenoh listens on every interface ({wild}); use a specific address (e.g. "
                "tcp/127.0.0.1:7447 or the drone's LAN address) or set "
                "comms.zenoh.listen_on_all_interfaces = true if that is meant"
            )

    def key(self, name: str) -> str:
        """The full key expression of ``keys.<name>`` under the namespace prefix."""
        rel = str(getattr(self.keys, name)).strip("/")
        return f"{self.namespace}/{rel}" if self.namespace else rel


ENDPOINT_PROTOCOLS = ("tcp", "udp", "tls", "quic", "ws", "unixsock-stream", "serial")
WILDCARD_HOSTS = ("0.0.0.0", "[::]", "::", "")


def endpoint_host(endpoint: str) -> str | None:
    """The host of a ``proto/host:port`` zenoh endpoint (None for unix sockets/serial)."""
    proto, _, addr = endpoint.partition("/")
    if proto in ("unixsock-stream", "serial"):
        return None
    addr = addr.split("?", 1)[0].split("#", 1)[0]
    return addr.rpartition(":")[0]


def endpoint_problem(endpoint: str) -> str | None:
    """None if ``endpoint`` is a zenoh locator we can use, else what is wrong with it."""
    proto, sep, addr = endpoint.partition("/")
    if not sep or proto not in ENDPOINT_PROTOCOLS:
        return f"is not a zenoh endpoint proto/host:port (allowed protocols: {list(ENDPOINT_PROTOCOLS)})"
    if proto in ("unixsock-stream", "serial"):
        return None if addr else "has no path"
    addr = addr.split("?", 1)[0].split("#", 1)[0]
    host, colon, port = addr.rpartition(":")
    if not colon or not port.isdigit():
        return "has no numeric port (host:port)"
    if not 0 <= int(port) <= 65535:
        return f"has port {port} out of range (allowed: 0..65535; 0 = any free port)"
    if host.startswith("[") != host.endswith("]"):
        return "has a malformed IPv6 host (write [::1]:7447)"
    return None


def load_comms_config(path: str | Path | None) -> CommsConfig:
    """Read the ``[comms]`` table of a TOML file (defaults if ``path`` is None or it has none)."""
    if path is None:
        return CommsConfig()
    with open(path, "rb") as f:
        data = tomllib.load(f)
    return from_mapping(CommsConfig, data.get("comms", {}), where="comms")


def with_namespace(cfg: CommsConfig, namespace: str | None) -> CommsConfig:
    """``cfg`` with its namespace replaced (None keeps it)."""
    if namespace is None:
        return cfg
    import dataclasses

    return dataclasses.replace(cfg, namespace=namespace)
