"""``darhp sim world``: the command line of ``darhp.sim.world.publisher`` (arguments -> its functions)."""

from __future__ import annotations

import argparse
import logging
import time
from pathlib import Path

from ..comms.config import load_comms_config, with_namespace
from ..comms.errors import SessionError
from ..comms.map_origin import MapOrigin
from ..comms.session import open_session
from ..sim.world.publisher import PX4_SITL_HOME, default_origin, run_world
from ..util.signals import stop_event_on_signals

log = logging.getLogger(__name__)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--seed", type=int, default=0, help="scene, walk and noise seed")
    parser.add_argument("--points", type=int, default=200_000, help="background points")
    parser.add_argument(
        "--scene", type=Path, default=None, help="PLY/NPZ scene instead of the default"
    )
    parser.add_argument("--rate-hz", type=float, default=10.0, help="observation rate")
    parser.add_argument("--duration", type=float, default=60.0, help="walk duration, s")
    parser.add_argument(
        "--noise-m", type=float, default=0.0, help="observation noise (std per axis), m"
    )
    parser.add_argument(
        "--dropout", type=float, default=0.0, help="probability an observation is lost"
    )
    parser.add_argument(
        "--map-period", type=float, default=5.0, help="re-publish the clouds every N s (0: never)"
    )
    parser.add_argument("--stamp-origin", choices=("unix", "zero"), default="unix")
    parser.add_argument(
        "--origin",
        type=_lat_lon_alt,
        default=None,
        metavar="LAT,LON,ALT",
        help="the map origin's latitude, longitude (deg), altitude (m AMSL) on map/origin "
        "(default: the drone at --vehicle-home boots 5 m behind the actor)",
    )
    parser.add_argument(
        "--vehicle-home",
        type=_lat_lon_alt,
        default=PX4_SITL_HOME,
        metavar="LAT,LON,ALT",
        help="the vehicle's home for the default --origin (PX4 SITL's by default)",
    )
    parser.add_argument("--namespace", default=None, help="key prefix (overrides the config)")
    parser.add_argument("--config", type=Path, default=None, help="darhp TOML ([comms] table)")


def _lat_lon_alt(text: str) -> tuple[float, float, float]:
    try:
        lat, lon, alt = (float(x) for x in text.split(","))
        MapOrigin(lat, lon, alt)
    except ValueError as e:
        raise argparse.ArgumentTypeError(
            f"expected LAT,LON,ALT (degrees, degrees, metres AMSL): {e}"
        ) from e
    return lat, lon, alt


def main(args: argparse.Namespace) -> int:
    from ..sim.world.actor import ObservationModel
    from ..sim.world.world import load_world, make_world

    cfg = with_namespace(load_comms_config(args.config), args.namespace)
    if args.scene is not None:
        world = load_world(args.scene, duration_s=args.duration, seed=args.seed)
    else:
        world = make_world(args.seed, points=args.points, duration_s=args.duration)
    observer = ObservationModel(
        noise_pos_m=args.noise_m, rate_hz=args.rate_hz, dropout_prob=args.dropout, seed=args.seed
    )
    stop = stop_event_on_signals("stopping the world")
    origin = time.time() if args.stamp_origin == "unix" else 0.0
    map_origin = (
        MapOrigin(*args.origin)
        if args.origin is not None
        else default_origin(world, args.vehicle_home)
    )
    try:
        with open_session(cfg) as session:
            stats = run_world(
                session,
                cfg,
                world,
                observer,
                duration_s=float(world.track.duration_s),
                tick_hz=max(args.rate_hz, 1.0),
                map_period_s=args.map_period,
                stamp_origin_s=origin,
                stop=stop,
                origin=map_origin,
                on_start=lambda: print(
                    f"world: {len(world.background)} map points, {len(world.actor_body)} actor points, "
                    f"{world.track.duration_s:.0f} s walk on {cfg.key('target_pose')}\n"
                    f"map origin on {cfg.key('map_origin')}: {map_origin.lat_deg:.7f}, "
                    f"{map_origin.lon_deg:.7f}, {map_origin.alt_amsl_m:.2f} m AMSL",
                    flush=True,
                ),
            )
    except SessionError as exc:
        log.error("%s", exc)
        return 1
    print(
        f"published {stats.poses} poses and the clouds {stats.map_publications} times in {stats.duration_s:.1f} s"
    )
    return 0
