"""The map's geodetic origin on zenoh (``comms.keys.map_origin``, default ``map/origin``).

A map source that knows where its map is on the Earth publishes the latitude, longitude
and altitude (AMSL, PX4's datum) of the map's ENU origin, and the heading of the map's x
axis (counter-clockwise from east, degrees; 0 for a map whose axes are east and north).
The service aligns the map to PX4's local frame through PX4's home (``[vehicle.frame]
alignment = "geodetic"``). The message is a ``std_msgs/msg/String`` holding a JSON object::

    {"lat_deg": 47.3977, "lon_deg": 8.5456, "alt_amsl_m": 488.0, "yaw_deg": 0.0}

(JSON rather than ``sensor_msgs/NavSatFix``: NavSatFix's altitude is above the WGS-84
ellipsoid, PX4's home altitude is AMSL, and confusing the two is a 50 m error.) The
publisher also answers queries with the latest origin, so a service started later gets it
at once; the subscriber asks once on start.
"""

from __future__ import annotations

import logging
import math
import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import zenoh

from . import codec
from .config import CommsConfig
from .errors import DecodeError, MalformedCdr
from .session import Closing, undeclare_all

log = logging.getLogger(__name__)

__all__ = [
    "MapOrigin",
    "MapOriginPublisher",
    "MapOriginSubscriber",
    "decode_map_origin",
    "encode_map_origin",
]
KEY = "map_origin"


@dataclass(frozen=True, slots=True)
class MapOrigin:
    """Where the map's ENU origin is: WGS-84 latitude/longitude (degrees), altitude AMSL
    (metres), and the map x axis's heading (degrees counter-clockwise from east)."""

    lat_deg: float
    lon_deg: float
    alt_amsl_m: float
    yaw_deg: float = 0.0

    def __post_init__(self) -> None:
        for name in ("lat_deg", "lon_deg", "alt_amsl_m", "yaw_deg"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
                raise ValueError(f"map origin {name} must be a finite number, got {v!r}")
        if not -90.0 <= self.lat_deg <= 90.0:
            raise ValueError(f"map origin lat_deg {self.lat_deg} is outside -90..90")
        if not -180.0 <= self.lon_deg <= 180.0:
            raise ValueError(f"map origin lon_deg {self.lon_deg} is outside -180..180")
        if not -500.0 <= self.alt_amsl_m <= 10_000.0:
            raise ValueError(f"map origin alt_amsl_m {self.alt_amsl_m} is outside -500..10000 m")


def encode_map_origin(origin: MapOrigin) -> bytes:
    return codec.encode_status(
        {
            "lat_deg": origin.lat_deg,
            "lon_deg": origin.lon_deg,
            "alt_amsl_m": origin.alt_amsl_m,
            "yaw_deg": origin.yaw_deg,
        }
    )


def decode_map_origin(data: bytes | memoryview) -> MapOrigin:
    """Raises ``DecodeError`` (a ``ValueError``) for anything but a valid origin object."""
    obj = codec.decode_status(data)
    extra = set(obj) - {"lat_deg", "lon_deg", "alt_amsl_m", "yaw_deg"}
    if extra:
        raise MalformedCdr(f"map origin has unknown fields {sorted(extra)}")
    try:
        return MapOrigin(obj["lat_deg"], obj["lon_deg"], obj["alt_amsl_m"], obj.get("yaw_deg", 0.0))
    except KeyError as e:
        raise MalformedCdr(f"map origin lacks {e.args[0]!r}") from e
    except ValueError as e:
        raise MalformedCdr(str(e)) from e


class MapOriginPublisher(Closing):
    """Publishes the map origin and answers queries with it (``publish`` again to change it)."""

    def __init__(self, session: zenoh.Session, cfg: CommsConfig, origin: MapOrigin) -> None:
        self._key = cfg.key(KEY)
        self._payload = encode_map_origin(origin)
        self._pub = session.declare_publisher(
            self._key,
            encoding=zenoh.Encoding.APPLICATION_CDR,
            reliability=zenoh.Reliability.RELIABLE,
        )
        self._queryable = session.declare_queryable(self._key, self._on_query)
        self.publish(origin)

    def publish(self, origin: MapOrigin | None = None) -> None:
        if origin is not None:
            self._payload = encode_map_origin(origin)
        self._pub.put(self._payload)

    def _on_query(self, query: zenoh.Query) -> None:
        try:
            query.reply(self._key, self._payload, encoding=zenoh.Encoding.APPLICATION_CDR)
        except Exception:  # noqa: BLE001 - never raise into zenoh's thread
            log.exception("could not answer a query on %s", self._key)

    def close(self) -> None:
        undeclare_all([self._queryable, self._pub])


class MapOriginSubscriber(Closing):
    """Keeps the latest valid map origin (``latest``); counts and logs rejects (``rejected``).

    ``on_origin`` (optional) is called from zenoh's thread with each new valid origin.
    """

    def __init__(
        self,
        session: zenoh.Session,
        cfg: CommsConfig,
        on_origin: Callable[[MapOrigin], None] | None = None,
    ) -> None:
        self._session = session
        self._key = cfg.key(KEY)
        self._on_origin = on_origin
        self._lock = threading.Lock()
        self.latest: MapOrigin | None = None
        self.received = 0
        self.rejected = 0
        self._subs: list[Any] = []

    def __enter__(self) -> MapOriginSubscriber:
        self._subs.append(self._session.declare_subscriber(self._key, self._on_sample))
        self._session.get(self._key, self._on_reply, timeout=5.0)
        return self

    def _take(self, payload: Any) -> None:
        try:
            origin = decode_map_origin(payload.to_bytes())
        except DecodeError as e:
            with self._lock:
                self.rejected += 1
                n = self.rejected
            if n in (1, 10, 100) or n % 1000 == 0:
                log.warning("map origin on %s rejected (%d so far): %s", self._key, n, e)
            return
        with self._lock:
            self.received += 1
            new = origin != self.latest
            self.latest = origin
        if new and self._on_origin is not None:
            self._on_origin(origin)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        try:
            if sample.kind == zenoh.SampleKind.PUT:
                self._take(sample.payload)
        except Exception:  # noqa: BLE001 - never raise into zenoh's thread
            log.exception("unexpected error handling the map origin")

    def _on_reply(self, reply: zenoh.Reply) -> None:
        try:
            if reply.ok is not None:
                self._take(reply.ok.payload)
        except Exception:  # noqa: BLE001 - never raise into zenoh's thread
            log.exception("unexpected error handling a map origin reply")

    def close(self) -> None:
        undeclare_all(self._subs)
        self._subs.clear()
