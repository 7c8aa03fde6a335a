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
    cfg = load_config(
        _write(
            tmp_path,
            """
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
""",
        )
    )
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
        (
            "[safety]\ngeofence_margin_m = 9.5\nmin_altitude_m = 1.0\nmax_altitude_m = 10.0\n",
            "leave room",
        ),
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

    missing = [
        full
        for full, name in keys(DarhpConfig())
        if not full.startswith(("planner.", "comms."))
        and f"{name} =" not in text
        and f"# {name} =" not in text
    ]
    assert not missing, f"deploy/darhp.toml does not document {missing}"
    # the input limits (what every input is checked against) are listed with their defaults
    from darhp.comms.config import LimitsConfig

    lines = {ln.lstrip("# ").split("=")[0].strip(): ln for ln in text.splitlines() if "=" in ln}
    for f in dataclasses.fields(LimitsConfig):
        assert f.name in lines, f"deploy/darhp.toml does not list comms.limits.{f.name}"
        value = lines[f.name].split("=", 1)[1].split("#")[0].strip()
        want = getattr(LimitsConfig(), f.name)
        assert value == (str(want).lower() if isinstance(want, bool) else repr(want)), (
            f.name,
            value,
            want,
        )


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


def test_run_refuses_a_missing_tls_file_before_starting(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    # issue 12: it used to fail inside run (exit 1), and systemd restarted it in a loop
    import argparse

    from darhp.commands.run import main

    cfg = _write(
        tmp_path,
        """
[comms.zenoh]
mode = "client"
connect_endpoints = ["tls/127.0.0.1:1"]
[comms.zenoh.tls]
root_ca_certificate = "/nonexistent/ca.pem"
""",
    )
    args = argparse.Namespace(
        config=str(cfg), vehicle=None, duration=None, stop_action=None, check_config=False
    )
    assert main(args) == 2
    assert "comms.zenoh.tls.root_ca_certificate: no such file" in caplog.text


_PEM = "-----BEGIN CERTIFICATE-----\nMIIB\n-----END CERTIFICATE-----\n"


@pytest.mark.parametrize(
    ("text", "key", "allowed"),
    [
        (
            '[comms.zenoh]\nmode = "client"\nconnect_endpoints = ["tls/127.0.0.1:7447"]\n',
            "comms.zenoh.connect_endpoints",
            "root_ca_certificate",
        ),
        (
            '[comms.zenoh]\nlisten_endpoints = ["tls/127.0.0.1:7448"]\n',
            "comms.zenoh.listen_endpoints",
            "listen_certificate and listen_private_key",
        ),
        (
            '[comms.zenoh.tls]\nlisten_certificate = "NOTPEM"\n',
            "comms.zenoh.tls.listen_certificate",
            "not a PEM file",
        ),
        (
            '[comms.zenoh]\naccess_control_path = "/nonexistent/acl.json5"\n',
            "comms.zenoh.access_control_path",
            "JSON5 file",
        ),
        (
            '[comms.zenoh]\naccess_control_json5 = "{ enabled: true, rules: [ }"\n',
            "comms.zenoh.access_control_json5",
            "not a valid zenoh access_control",
        ),
        (
            '[offboard]\nlink_resume_modes = ["HOLD", "WARP"]\n',
            "offboard.link_resume_modes",
            "'POSCTL'",
        ),
        ("[offboard]\nsetpoint_rate_hz = 1.0\n", "offboard.setpoint_rate_hz", "more than 2"),
        (
            '[comms.zenoh]\nlisten_endpoints = ["tcp/127.0.0.1:99999"]\n',
            "comms.zenoh.listen_endpoints",
            "0..65535",
        ),
        (
            '[comms.zenoh]\nconnect_endpoints = ["tcp/router"]\n',
            "comms.zenoh.connect_endpoints",
            "host:port",
        ),
        (
            '[comms.zenoh]\nwell_known_endpoint = "carrier-pigeon/x:1"\n',
            "comms.zenoh.well_known_endpoint",
            "allowed protocols",
        ),
        ('[vehicle]\naddress = "udpin://0.0.0.0:99999"\n', "vehicle.address", "1..65535"),
        ('[vehicle]\naddress = "http://px4:80"\n', "vehicle.address", "udpin, udpout"),
        (
            "[planner.render]\nwidth_px = 100000\nheight_px = 100000\n",
            "planner.render",
            "each side <= 1024",
        ),
        ("[safety]\ngeofence_radius_m = 1e9\n", "safety.geofence_radius_m", "beyond 10000"),
        ("[safety]\nmax_speed_m_s = 500.0\n", "safety.max_speed_m_s", "beyond 20"),
        ("[safety]\nmax_accel_m_s2 = 100.0\n", "safety.max_accel_m_s2", "beyond 15"),
        ("[planner.smoothing]\nv_max_m_s = 300.0\n", "planner.smoothing.v_max_m_s", "beyond 20"),
        (
            '[comms.zenoh]\nlisten_endpoints = ["tcp/0.0.0.0:7448"]\n',
            "comms.zenoh",
            "listen_on_all_interfaces = true",
        ),
        (
            '[comms.zenoh]\nlisten_endpoints = ["tcp/[::]:7448"]\n',
            "comms.zenoh",
            "listen_on_all_interfaces = true",
        ),
    ],
)
def test_check_config_rejects_what_would_break_or_endanger_a_flight(
    tmp_path: Path, caplog: pytest.LogCaptureFixture, text: str, key: str, allowed: str
) -> None:
    import argparse

    from darhp.commands.run import main

    text = text.replace("NOTPEM", str(tmp_path / "bad.pem"))
    (tmp_path / "bad.pem").write_text("not a certificate\n")
    args = argparse.Namespace(
        config=str(_write(tmp_path, text)),
        vehicle=None,
        duration=None,
        stop_action=None,
        check_config=True,
    )
    assert main(args) == 2
    # every message names the key and what is allowed
    assert key in caplog.text and allowed in caplog.text, caplog.text


def test_check_config_accepts_explicit_choices(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    import argparse

    from darhp.commands.run import main

    for name in ("ca.pem", "srv.pem", "srv.key"):
        (tmp_path / name).write_text(_PEM)
    text = f"""
[comms.zenoh]
listen_endpoints = ["tls/0.0.0.0:7448"]
listen_on_all_interfaces = true
[comms.zenoh.tls]
root_ca_certificate = "{tmp_path / "ca.pem"}"
listen_certificate = "{tmp_path / "srv.pem"}"
listen_private_key = "{tmp_path / "srv.key"}"
enable_mtls = true
[offboard]
link_resume_modes = ["HOLD"]
[vehicle]
address = "serial:///dev/ttyACM0:921600"
"""
    args = argparse.Namespace(
        config=str(_write(tmp_path, text)),
        vehicle=None,
        duration=None,
        stop_action=None,
        check_config=True,
    )
    assert main(args) == 0
    assert "config OK" in capsys.readouterr().out


def test_flight_mode_names_are_mavsdks() -> None:
    from mavsdk.asyncio.plugins.telemetry import FlightMode

    from darhp.service.config import FLIGHT_MODE_NAMES

    assert FLIGHT_MODE_NAMES == tuple(m.name for m in FlightMode)


def test_run_reports_a_bad_config_with_exit_2(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    import argparse

    from darhp.commands.run import main

    args = argparse.Namespace(
        config=str(_write(tmp_path, "[safety]\nbogus_m = 1\n")),
        vehicle=None,
        duration=None,
        stop_action=None,
        check_config=False,
    )
    assert main(args) == 2
    assert "bogus_m" in caplog.text


def test_the_planner_limits_are_capped_by_what_the_service_streams(tmp_path):
    # the defaults agree: the planner plans within the setpoint clamps
    cfg = load_config(None)
    assert cfg.planner.smoothing.v_max_m_s <= cfg.safety.max_speed_m_s
    assert cfg.planner.smoothing.a_max_m_s2 <= cfg.safety.max_accel_m_s2
    assert cfg.planner.catch_up_speed_m_s <= cfg.safety.max_speed_m_s
    f = tmp_path / "slow.toml"
    f.write_text("[safety]\nmax_speed_m_s = 2.0\nmax_accel_m_s2 = 1.5\n")
    slow = load_config(f)  # a cautious flight: the plans slow down too
    assert slow.planner.smoothing.v_max_m_s == 2.0 and slow.planner.smoothing.a_max_m_s2 == 1.5
    assert slow.planner.catch_up_speed_m_s == 2.0
    f.write_text("[planner.smoothing]\nv_max_m_s = 6.0\n[safety]\nmax_speed_m_s = 6.5\n")
    fast = load_config(f)  # below the safety limit: kept as set
    assert fast.planner.smoothing.v_max_m_s == 6.0 and fast.planner.catch_up_speed_m_s == 4.0
