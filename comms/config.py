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


@dataclass(frozen=True, slots=True)
class LimitsConfig:
    """Validation limits applied to every input."""

    max_cloud_points: int = 2_000_000
    max_payload_bytes: int = 64 * 1024 * 1024
    quat_norm_tolerance: float = 1e-3
    future_stamp_tolerance_s: float = 1.0
    drop_nonfinite_points: bool = False  # False: a cloud with any NaN/inf point is rejected
    pose_history_length: int = 64
    pose_history_max_age_s: float = 5.0
    out_of_order_reset_count: int = 20  # this many consecutive old poses = source restarted
    reject_log_interval_s: float = 5.0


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
        if self.limits.max_cloud_points <= 0 or self.limits.pose_history_length < 2:
            raise ConfigError(
                "comms.limits: max_cloud_points must be > 0, pose_history_length >= 2"
            )

    def key(self, name: str) -> str:
        """The full key expression of ``keys.<name>`` under the namespace prefix."""
        rel = str(getattr(self.keys, name)).strip("/")
        return f"{self.namespace}/{rel}" if self.namespace else rel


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
