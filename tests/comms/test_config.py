"""The [comms] TOML table loads into CommsConfig through planner.config.from_mapping."""

from __future__ import annotations

import math

import pytest
import tomllib

from darhp.comms.config import CommsConfig, load_comms_config, with_namespace
from darhp.util.config import ConfigError, from_mapping

TOML = """
[comms]
namespace = "drone1"

[comms.keys]
target_pose = "vicon/actor"

[comms.zenoh]
mode = "client"
connect_endpoints = ["tls/router.local:7447"]

[comms.zenoh.tls]
root_ca_certificate = "/etc/darhp/ca.pem"

[comms.limits]
max_cloud_points = 500000
future_stamp_tolerance_s = inf

[comms.frames]
map_frame_id = "world"
"""


def test_comms_table_loads_with_nested_tables_and_tuples(tmp_path):
    cfg = from_mapping(CommsConfig, tomllib.loads(TOML)["comms"], where="comms")
    assert cfg.key("target_pose") == "drone1/vicon/actor"
    assert cfg.key("map_cloud") == "drone1/map/cloud"
    assert cfg.zenoh.mode == "client"
    assert cfg.zenoh.connect_endpoints == ("tls/router.local:7447",)
    assert cfg.zenoh.tls.root_ca_certificate == "/etc/darhp/ca.pem"
    assert cfg.limits.max_cloud_points == 500000 and math.isinf(cfg.limits.future_stamp_tolerance_s)
    assert cfg.frames.map_frame_id == "world" and cfg.frames.actor_frame_id == "actor"
    path = tmp_path / "darhp.toml"
    path.write_text(TOML)
    assert load_comms_config(path) == cfg
    assert load_comms_config(None) == CommsConfig()
    assert with_namespace(cfg, "x").key("status") == "x/status"


def test_bad_comms_tables_are_refused():
    with pytest.raises(ConfigError, match="max_points"):
        from_mapping(CommsConfig, {"limits": {"max_points": 3}}, where="comms")
    with pytest.raises(ConfigError, match="mode"):
        from_mapping(CommsConfig, {"zenoh": {"mode": "server"}}, where="comms")
    with pytest.raises(ConfigError, match="namespace"):
        CommsConfig(namespace="a/*")
