"""Helpers for the ``px4_sitl`` tests (not a test module): PX4's shell commands and a MAVLink
sniffer on PX4's GCS link (UDP 14550), which sees what PX4 does independently of MAVSDK.

``DARHP_PX4_ROOTFS`` is the PX4 SITL build's ``rootfs`` folder (for ``bin/px4-*`` shell
commands: parameters, ``uorb top``, ``mavlink stop/start``); ``DARHP_PX4_SCRIPTS`` the
folder with ``start.sh``/``stop.sh`` (to stop and start PX4 itself).
"""

from __future__ import annotations

import os
import re
import subprocess
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pymavlink import mavutil

ROOTFS = os.environ.get("DARHP_PX4_ROOTFS", "")
SCRIPTS = os.environ.get("DARHP_PX4_SCRIPTS", "")
PX4_MODES = {
    0x00060000: "OFFBOARD",
    0x00030000: "POSCTL",
    0x03040000: "AUTO.LOITER",
    0x02040000: "AUTO.TAKEOFF",
    0x06040000: "AUTO.LAND",
    0x00020000: "ALTCTL",
    0x05040000: "AUTO.RTL",
}


def shell(*args: str, timeout_s: float = 10.0) -> str:
    """Run ``bin/px4-<args[0]> args[1:]`` in the rootfs; its stdout."""
    if not ROOTFS:
        raise RuntimeError("set DARHP_PX4_ROOTFS")
    out = subprocess.run(
        [str(Path(ROOTFS).parent / "bin" / f"px4-{args[0]}"), *args[1:]],
        cwd=ROOTFS,
        capture_output=True,
        text=True,
        timeout=timeout_s,
    )
    return out.stdout + out.stderr


def offboard_rate_hz() -> float:
    """The rate PX4 receives offboard setpoints at (uORB offboard_control_mode), Hz."""
    text = re.sub(r"\x1b\[[0-9;]*[A-Za-z]", "", shell("uorb", "top", "-1", "offboard_control_mode"))
    for line in text.splitlines():
        parts = line.split()
        if parts and parts[0] == "offboard_control_mode" and len(parts) >= 4:
            return float(parts[3])
    return 0.0


def set_param(name: str, value: float) -> None:
    shell("param", "set", name, str(value))


@dataclass
class Sniffer:
    """Records PX4's heartbeat mode, local position and position target on the GCS link."""

    port: int = 14550
    modes: list[tuple[float, str, bool]] = field(default_factory=list)  # (monotonic, mode, armed)
    positions: list[tuple[float, tuple[float, float, float]]] = field(default_factory=list)
    targets: list[tuple[float, tuple[float, float, float]]] = field(default_factory=list)
    texts: list[tuple[float, str]] = field(default_factory=list)
    home: Any = None

    def __post_init__(self) -> None:
        self._stop = threading.Event()
        self._conn = mavutil.mavlink_connection(
            f"udpin:0.0.0.0:{self.port}", source_system=254, source_component=190
        )
        self._thread = threading.Thread(target=self._run, name="px4-sniffer", daemon=True)

    def __enter__(self) -> Sniffer:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self._conn.close()

    def _request(self) -> None:
        m = self._conn.mav
        for msg_id in (32, 85):  # LOCAL_POSITION_NED, POSITION_TARGET_LOCAL_NED at 20 Hz
            m.command_long_send(
                1, 1, mavutil.mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0, msg_id, 50_000, 0, 0, 0, 0, 0
            )
        m.command_long_send(1, 1, mavutil.mavlink.MAV_CMD_REQUEST_MESSAGE, 0, 242, 0, 0, 0, 0, 0, 0)

    def _run(self) -> None:
        next_hb = 0.0
        requested = 0.0
        while not self._stop.is_set():
            now = time.monotonic()
            if now >= next_hb and self._conn.target_system:
                self._conn.mav.heartbeat_send(
                    mavutil.mavlink.MAV_TYPE_GCS, mavutil.mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0
                )
                next_hb = now + 1.0
                if now - requested > 5.0:
                    self._request()
                    requested = now
            msg = self._conn.recv_match(blocking=True, timeout=0.2)
            if msg is None:
                continue
            t = time.monotonic()
            kind = msg.get_type()
            if kind == "HEARTBEAT" and msg.get_srcComponent() == 1:
                self.modes.append(
                    (
                        t,
                        PX4_MODES.get(msg.custom_mode, hex(msg.custom_mode)),
                        bool(msg.base_mode & 0x80),
                    )
                )
            elif kind == "LOCAL_POSITION_NED":
                self.positions.append((t, (msg.x, msg.y, msg.z)))
            elif kind == "POSITION_TARGET_LOCAL_NED":
                self.targets.append((t, (msg.x, msg.y, msg.z)))
            elif kind == "HOME_POSITION":
                self.home = msg
            elif kind == "STATUSTEXT":
                self.texts.append((t, msg.text))

    def mode(self) -> str | None:
        return self.modes[-1][1] if self.modes else None

    def first_mode_after(self, t0: float, exclude: str = "OFFBOARD") -> tuple[float, str] | None:
        for t, m, _ in list(self.modes):
            if t >= t0 and m != exclude:
                return t, m
        return None

    def wait(self, cond: Any, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if cond():
                return True
            time.sleep(0.05)
        return bool(cond())
