"""comms.map_origin: the map's geodetic origin over a real zenoh session."""

from __future__ import annotations

import threading

import pytest

from darhp.comms import codec
from darhp.comms.errors import DecodeError
from darhp.comms.map_origin import (
    MapOrigin,
    MapOriginPublisher,
    MapOriginSubscriber,
    decode_map_origin,
    encode_map_origin,
)
from darhp.comms.session import open_session


def test_round_trip_and_rejects() -> None:
    o = MapOrigin(47.397742, 8.545594, 488.0, 12.5)
    assert decode_map_origin(encode_map_origin(o)) == o
    for bad in (
        {"lat_deg": 95.0, "lon_deg": 0.0, "alt_amsl_m": 0.0},
        {"lat_deg": 1.0, "lon_deg": 2.0},
        {"lat_deg": 1.0, "lon_deg": 2.0, "alt_amsl_m": 3.0, "height": 4.0},
        {"lat_deg": "47", "lon_deg": 2.0, "alt_amsl_m": 3.0},
        {"lat_deg": None, "lon_deg": 2.0, "alt_amsl_m": 3.0},
    ):
        with pytest.raises(DecodeError):
            decode_map_origin(codec.encode_status(bad))
    with pytest.raises(ValueError, match="finite"):
        MapOrigin(float("nan"), 0.0, 0.0)


def test_a_late_subscriber_gets_the_origin_by_query_and_rejects_are_counted(
    isolated_pair,
) -> None:
    pub_cfg, sub_cfg = isolated_pair()
    origin = MapOrigin(47.39, 8.54, 490.0)
    with open_session(pub_cfg) as s1, MapOriginPublisher(s1, pub_cfg, origin) as pub:
        got = threading.Event()
        with (
            open_session(sub_cfg) as s2,
            MapOriginSubscriber(s2, sub_cfg, lambda o: got.set()) as sub,
        ):
            assert (
                got.wait(10.0) and sub.latest == origin
            )  # published before the subscriber existed
            got.clear()
            s1.put(pub_cfg.key("map_origin"), codec.encode_status({"lat_deg": 500}))
            moved = MapOrigin(47.40, 8.54, 490.0)
            pub.publish(moved)
            assert got.wait(10.0) and sub.latest == moved
            assert sub.rejected == 1
