"""Config loading: defaults, a full file, unknown keys and bad values."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from darhp.service.config import ConfigError, DarhpConfig, load_config

REPO = Path(__file__).resolve().parents[2]


def _write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "darhp.toml"
    p.write_text(text)
    return p


def test_defaults_fly_the_paper_setup() -> None:
    cfg = load_config(None)
    assert isinstance(cfg, DarhpConfig)
    assert cfg.planner.lambda_detect == 4.0  # metres, with the range cost (issue 11)
    assert cfg.planner.horizon_s == 4.0 and cfg.planner.n_steps == 4
    assert cfg.planner.view_sphere.r_d_m == 5.0
    assert cfg.offboard.setpoint_rate_hz == 50.0
    assert cfg.vehicle.address == "udpin://0.0.0.0:14540"
    assert cfg.safety.stop_action == "hold"


def test_values_and_nested_tables(tmp_path: Path) -> None:
    cfg = load_config(_write(tmp_path, """
[vehicle]
address = "udpin://0.0.0.0:14600"
takeoff_altitude_m = 4
[vehicle.frame]
offset_enu_m = [1.0, -2.0, 0.5]
yaw_deg = 90
[safety]
geofence_radius_m = 25.0
stop_action = "land"
[planner]
lambda_detect = 0.0
[comms]
namespace = "drone7"
"""))
    assert cfg.vehicle.address.endswith(":14600")
    assert cfg.vehicle.takeoff_altitude_m == 4.0
    assert cfg.safety.stop_action == "land"
    assert cfg.planner.lambda_detect == 0.0
    assert cfg.comms.key("status") == "drone7/status"
    frame = cfg.vehicle.frame.map_frame()
    assert frame.yaw_rad == pytest.approx(math.pi / 2)
    np.testing.assert_allclose(frame.offset_enu_m, [1.0, -2.0, 0.5])


def test_unknown_key_is_an_error_naming_it(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"unknown key\(s\) \['max_sped_m_s'\] in \[safety\]"):
        load_config(_write(tmp_path, "[safety]\nmax_sped_m_s = 3.0\n"))
    with pytest.raises(ConfigError, match="unknown key"):
        load_config(_write(tmp_path, "[nonsense]\nx = 1\n"))


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ('[safety]\nstop_action = "crash"\n', "stop_action must be one of"),
        ("[safety]\nmin_altitude_m = 30.0\n", "must exceed"),
        ("[safety]\ngeofence_margin_m = 9.5\nmin_altitude_m = 1.0\nmax_altitude_m = 10.0\n", "leave room"),
        ("[offboard]\nsetpoint_rate_hz = 0\n", "setpoint_rate_hz must be a positive"),
        ('[offboard]\nsetpoint_rate_hz = "fast"\n', "must be a number"),
        ('[vehicle]\naddress = "14540"\n', "not a MAVSDK URL"),
        ("[vehicle.frame]\noffset_enu_m = [1.0, 2.0]\n", "needs 3 numbers"),
        ("[safety\n", "not valid TOML"),
    ],
)
def test_bad_values(tmp_path: Path, text: str, match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        load_config(_write(tmp_path, text))


def test_the_example_config_loads_and_documents_every_key() -> None:
    example = REPO / "deploy" / "darhp.toml"
    cfg = load_config(example)
    # The example promises "a missing key takes the default shown here": its values are the defaults.
    assert cfg == DarhpConfig()
    text = example.read_text()
    import dataclasses

    def keys(obj, prefix=""):
        for f in dataclasses.fields(obj):
            v = getattr(obj, f.name)
            if dataclasses.is_dataclass(v):
                yield from keys(v, f"{prefix}{f.name}.")
            else:
                yield f"{prefix}{f.name}", f.name

    missing = [full for full, name in keys(DarhpConfig()) if
               not full.startswith(("planner.", "comms.")) and f"{name} =" not in text and f"# {name} =" not in text]
    assert not missing, f"deploy/darhp.toml does not document {missing}"


@pytest.mark.parametrize("name", ["peer-loopback.toml", "client-router.toml", "client-tls.toml"])
def test_zenoh_examples_load(name: str) -> None:
    cfg = load_config(REPO / "deploy" / "zenoh" / name)
    assert cfg.comms.zenoh.multicast_scouting is False


def test_systemd_unit_has_the_required_settings() -> None:
    text = (REPO / "deploy" / "darhp.service").read_text()
    settings = {}
    for line in text.splitlines():
        if "=" in line and not line.lstrip().startswith("#"):
            k, v = line.split("=", 1)
            settings.setdefault(k.strip(), v.strip())
    assert settings["Type"] == "notify"
    assert settings["Restart"] == "on-failure"
    assert float(settings["WatchdogSec"]) > 0
    assert settings["User"] == "darhp"
    assert settings["NoNewPrivileges"] == "yes"
    assert settings["ProtectSystem"] == "strict"
    assert "darhp run" in settings["ExecStart"]


def test_run_reports_a_bad_comms_setup_with_exit_1(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    import argparse

    from darhp.service.run import main

    cfg = _write(tmp_path, """
[comms.zenoh]
mode = "client"
connect_endpoints = ["tls/127.0.0.1:1"]
[comms.zenoh.tls]
root_ca_certificate = "/nonexistent/ca.pem"
""")
    args = argparse.Namespace(config=str(cfg), vehicle=None, duration=None, stop_action=None, check_config=False)
    assert main(args) == 1
    assert "no such file" in caplog.text


def test_run_reports_a_bad_config_with_exit_2(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    import argparse

    from darhp.service.run import main

    args = argparse.Namespace(config=str(_write(tmp_path, "[safety]\nbogus_m = 1\n")), vehicle=None,
                              duration=None, stop_action=None, check_config=False)
    assert main(args) == 2
    assert "bogus_m" in caplog.text
