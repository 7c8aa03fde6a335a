"""``darhp sim vehicle``: a PX4-compatible simulated quadrotor over MAVLink 2 / UDP.

Connect MAVSDK exactly as to PX4 SITL's offboard port (``udpin://0.0.0.0:14540``), or point
QGroundControl at the bind port. Runs until SIGINT/SIGTERM and logs mode changes.
"""

from __future__ import annotations

import argparse
import logging

from ..sim.vehicle.dynamics import WindParams
from ..sim.vehicle.errors import VehicleConfigError
from ..sim.vehicle.mavlink_server import MavlinkServer
from ..sim.vehicle.params import SPECS
from ..sim.vehicle.px4 import DEFAULT_HOME_LAT_LON_ALT, EstimatorParams, SimVehicle, VehicleConfig
from ..util.signals import stop_event_on_signals

log = logging.getLogger("darhp.sim.vehicle.main")


def _floats(text: str, n: int, what: str) -> tuple[float, ...]:
    try:
        values = tuple(float(x) for x in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"{what} must be {n} comma-separated numbers, got {text!r}"
        ) from None
    if len(values) != n:
        raise argparse.ArgumentTypeError(
            f"{what} must be {n} comma-separated numbers, got {text!r}"
        )
    return values


def _host_port(text: str) -> tuple[str, int]:
    host, sep, port = text.rpartition(":")
    if not sep or not port.isdigit():
        raise argparse.ArgumentTypeError(f"target must be HOST:PORT, got {text!r}")
    return host or "127.0.0.1", int(port)


def _param(text: str) -> tuple[str, float]:
    name, sep, value = text.partition("=")
    name = name.strip().upper()
    if not sep or name not in SPECS:
        raise argparse.ArgumentTypeError(
            f"--param must be NAME=VALUE with a known NAME ({', '.join(SPECS)}), got {text!r}"
        )
    try:
        return name, float(value)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"--param {name}: value {value!r} is not a number"
        ) from None


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--bind-host", default="0.0.0.0", help="UDP address to bind (default 0.0.0.0)"
    )
    parser.add_argument(
        "--bind-port", type=int, default=14580, help="UDP port to bind (PX4 SITL: 14580)"
    )
    parser.add_argument(
        "--target",
        type=_host_port,
        default=("127.0.0.1", 14540),
        help="HOST:PORT to send to until a client speaks (PX4 SITL: 127.0.0.1:14540)",
    )
    parser.add_argument(
        "--home",
        type=lambda s: _floats(s, 3, "--home"),
        default=DEFAULT_HOME_LAT_LON_ALT,
        metavar="LAT,LON,ALT",
        help="geodetic origin/home (deg, deg, m AMSL)",
    )
    parser.add_argument(
        "--speed-factor", type=float, default=1.0, help="sim seconds per wall second"
    )
    parser.add_argument(
        "--wind",
        type=lambda s: _floats(s, 3, "--wind"),
        default=(0.0, 0.0, 0.0),
        metavar="N,E,D",
        help="mean wind, NED m/s",
    )
    parser.add_argument("--gust-std", type=float, default=0.0, help="gust standard deviation (m/s)")
    parser.add_argument("--gust-tau", type=float, default=2.0, help="gust correlation time (s)")
    parser.add_argument(
        "--drift-std",
        type=float,
        default=0.0,
        help="position-estimate drift std (m), e.g. 0.3 like PX4 SITL at rest",
    )
    parser.add_argument(
        "--seed", type=int, default=0, help="seed of gusts, estimate drift and link drops"
    )
    parser.add_argument(
        "--gps-fix-delay", type=float, default=1.0, help="sim seconds until GPS fix and home"
    )
    parser.add_argument(
        "--param",
        type=_param,
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help="PX4 parameter override, e.g. COM_OBL_RC_ACT=4 (repeatable)",
    )
    parser.add_argument(
        "--control-port",
        type=int,
        default=None,
        help="localhost UDP port for text fault commands (see sim/README.md)",
    )
    parser.add_argument(
        "--statustext-to-all",
        action="store_true",
        help="send STATUSTEXT also to links without a GCS heartbeat",
    )


def main(args: argparse.Namespace) -> int:
    if not args.quiet:
        logging.getLogger("darhp.sim.vehicle").setLevel(logging.INFO)
    try:
        config = VehicleConfig(
            wind=WindParams(
                mean_ned_m_s=tuple(args.wind),
                gust_std_m_s=args.gust_std,
                gust_tau_s=args.gust_tau,
                seed=args.seed,
            ),
            estimator=EstimatorParams(drift_std_m=args.drift_std, seed=args.seed),
            gps_fix_delay_s=args.gps_fix_delay,
            params=dict(args.param),
        )
        vehicle = SimVehicle(config, tuple(args.home))
        server = MavlinkServer(
            vehicle,
            bind_host=args.bind_host,
            bind_port=args.bind_port,
            target=args.target,
            speed_factor=args.speed_factor,
            control_port=args.control_port,
            statustext_to_all=args.statustext_to_all,
            fault_seed=args.seed,
        )
    except (VehicleConfigError, KeyError) as exc:
        log.error("bad configuration: %s", exc)
        return 2
    except OSError as exc:
        log.error("cannot bind UDP %s:%s: %s", args.bind_host, args.bind_port, exc)
        return 1

    stop = stop_event_on_signals("stopping")
    server.start()
    log.info(
        "simulated PX4 quadrotor on udp %s:%d -> %s:%d (control port %s, speed x%.2f, home %s)",
        args.bind_host,
        server.bound_port,
        args.target[0],
        args.target[1],
        server.control_port,
        args.speed_factor,
        tuple(args.home),
    )
    while not stop.wait(1.0):
        pass
    server.stop()
    log.info("stopped: %s", server.status()["counters"])
    return 0
