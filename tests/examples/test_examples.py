"""The examples in examples/ run as a user runs them (each in its own process)."""

from __future__ import annotations

import re
import subprocess
import sys
import threading
from pathlib import Path

import pytest

from darhp.comms import codec
from darhp.comms.session import open_session

EXAMPLES = Path(__file__).resolve().parents[2] / "examples"


def _run(name: str, *args: str, timeout_s: float = 240.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, str(EXAMPLES / name), *args],
        capture_output=True,
        text=True,
        timeout=timeout_s,
    )


def test_every_example_is_covered_here():
    assert sorted(p.name for p in EXAMPLES.glob("*.py")) == [
        "fly_sim_vehicle.py",
        "plan_offline.py",
        "watch_status.py",
    ]


def test_plan_offline_chases_the_actor():
    out = _run("plan_offline.py", "--seconds", "4", "--points", "20000")
    assert out.returncode == 0, out.stderr
    assert "replanned" in out.stdout
    m = re.search(r"final distance to the actor ([0-9.]+) m", out.stdout)
    assert m is not None, out.stdout
    assert 3.0 < float(m.group(1)) < 7.5  # near the r_d = 5 m view sphere


@pytest.mark.slow
def test_fly_sim_vehicle_flies_the_square_and_lands():
    out = _run("fly_sim_vehicle.py", "--side", "2")
    assert out.returncode == 0, out.stderr
    assert out.stdout.count("reached within") == 4 and "landed" in out.stdout


def test_watch_status_prints_what_the_service_publishes(isolated_pair, tmp_path: Path):
    listen, connect = isolated_pair("ex")
    cfg_file = tmp_path / "darhp.toml"
    endpoint = connect.zenoh.connect_endpoints[0]
    cfg_file.write_text(
        '[comms]\nnamespace = "ex"\n[comms.zenoh]\nauto_discovery = false\n'
        f'gossip_scouting = false\nconnect_endpoints = ["{endpoint}"]\n'
    )
    stop = threading.Event()
    with open_session(listen) as session:
        pub = session.declare_publisher(listen.key("status"))

        def publish() -> None:  # what FlightService publishes, 10 Hz until the example is done
            k = 0
            while not stop.wait(0.1):
                pub.put(codec.encode_status({"state": "chasing", "reason": f"step {k}"}))
                k += 1

        th = threading.Thread(target=publish, daemon=True)
        th.start()
        try:
            out = _run(
                "watch_status.py",
                "--config",
                str(cfg_file),
                "--count",
                "2",
                "--timeout",
                "20",
                timeout_s=60.0,
            )
        finally:
            stop.set()
            th.join()
            pub.undeclare()
    assert out.returncode == 0, out.stderr
    lines = [ln for ln in out.stdout.splitlines() if ln.startswith("[")]
    assert len(lines) == 2 and all("state=chasing" in ln for ln in lines), out.stdout


def test_watch_status_gives_up_without_a_service(isolated_pair, tmp_path: Path):
    _, connect = isolated_pair("ex")
    cfg_file = tmp_path / "darhp.toml"
    cfg_file.write_text(
        "[comms.zenoh]\nauto_discovery = false\ngossip_scouting = false\n"
        f'connect_endpoints = ["{connect.zenoh.connect_endpoints[0]}"]\n'
    )
    out = _run(
        "watch_status.py",
        "--config",
        str(cfg_file),
        "--count",
        "1",
        "--timeout",
        "1",
        timeout_s=60.0,
    )
    assert out.returncode == 1 and "no status within" in out.stderr
