"""``darhp bench service --json``: setpoint timing while the planner replans flat out.

Starts the simulated vehicle (``darhp sim vehicle``) and world (``darhp sim world``, a
200k-point map by default) as child processes -- the service never imports the simulator
-- and runs ``FlightService`` in this process with a planner forced to replan on every
step (``RecedingHorizonPlanner.replan``) and the planner thread unthrottled. Once the
vehicle chases with the map in use, it measures for ``--duration`` seconds:

- the wall-clock interval between consecutive setpoints sent to MAVSDK (p50/p99/max; the
  target is p99 <= 1.5 x the nominal period at 50 Hz);
- replans (count, rate, median/max duration);
- the service's own overhead around a replan (``service_overhead_ms``): reading the inputs
  (pose history, map and actor versions, vehicle state, clock), the planner's step outside
  its timed stages (input checks, triggers, building the Plan), publishing the plan (stats,
  the plan reference, the path callback), each and summed;
- time from start to the first offboard setpoint and to OFFBOARD, and the stop time
  (stop request -> hold acknowledged).

The machine's load average is reported with the numbers: timings on a shared box are noisy.
"""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import json
import logging
import os
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from ..service.config import DarhpConfig, MapFrameConfig, ServiceConfig, VehicleConfig
from ..service.run import FlightService
from ..service.sdnotify import SdNotifier

log = logging.getLogger(__name__)

# The default sim world's actor starts at (-24, -12) in the map; the vehicle boots 5 m behind it.
DEFAULT_START_MAP_ENU_M = (-29.0, -12.0, 0.0)


class ForcedReplanPlanner:
    """Wraps a RecedingHorizonPlanner so every step is a full replan (bench load)."""

    def __init__(self, inner: Any) -> None:
        self.inner = inner

    def __getattr__(self, name: str) -> Any:
        return getattr(self.inner, name)

    def step(self, history: Any, now_s: float, vehicle: Any) -> Any:
        return self.inner.replan(history, now_s, vehicle, "bench: forced replan")


def _free_port(kind: int) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _percentiles_ms(a: np.ndarray) -> dict[str, float]:
    if a.size == 0:
        return {}
    return {
        "n": int(a.size),
        "mean_ms": round(float(a.mean() * 1e3), 3),
        "p50_ms": round(float(np.percentile(a, 50) * 1e3), 3),
        "p99_ms": round(float(np.percentile(a, 99) * 1e3), 3),
        "max_ms": round(float(a.max() * 1e3), 3),
    }


def _overhead(rows: list[tuple[float, float, float]]) -> dict[str, Any]:
    """Median / p99 / max (ms) of the service's own work around each replan: reading the
    inputs, the planner's step outside its timed stages (input checks, triggers, building the
    Plan), publishing the plan, and their sum."""
    if not rows:
        return {}
    a = np.asarray(rows, dtype=np.float64)
    out: dict[str, Any] = {"n": len(rows)}
    for name, col in (
        ("inputs", a[:, 0]),
        ("plan_building", a[:, 1]),
        ("publish", a[:, 2]),
        ("total", a.sum(axis=1)),
    ):
        out[name] = {
            "median": round(float(np.median(col)), 3),
            "p99": round(float(np.percentile(col, 99)), 3),
            "max": round(float(col.max()), 3),
        }
    return out


def _table(result: dict[str, Any]) -> dict[str, Any]:
    """The headline table: the planner's replan beside the service's own overhead around it
    (each part and their sum) and the setpoint interval, ms."""
    rows: list[list[Any]] = []
    rp = result.get("replan_ms")
    if rp:
        rows.append(["replan (the planner's step)", rp["median"], rp["p99"], rp["max"]])
    over = result.get("service_overhead_ms", {})
    for key, name in (
        ("inputs", "service: copying the inputs"),
        ("plan_building", "service: the step outside its stages (checks, building the Plan)"),
        ("publish", "service: publishing the plan"),
        ("total", "service overhead around a replan (sum)"),
    ):
        if key in over:
            o = over[key]
            rows.append([name, o["median"], o["p99"], o["max"]])
    si = result.get("setpoint_interval", {})
    if si:
        rows.append(["setpoint interval", si["p50_ms"], si["p99_ms"], si["max_ms"]])
    return {"columns": ["ms", "median", "p99", "max"], "rows": rows}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--json", action="store_true", help="print one JSON object (default: a readable summary)"
    )
    parser.add_argument(
        "--duration", type=float, default=20.0, help="measurement window while chasing, s"
    )
    parser.add_argument("--points", type=int, default=200_000, help="map points (sim world)")
    parser.add_argument("--rate-hz", type=float, default=50.0, help="setpoint rate")
    parser.add_argument(
        "--planner",
        choices=("forced", "normal"),
        default="forced",
        help="forced: replan on every step, as fast as possible (the benchmark); "
        "normal: the planner's own triggers (baseline)",
    )
    parser.add_argument(
        "--timeout",
        type=float,
        default=180.0,
        help="give up if not chasing with the map by then, s",
    )


async def _bench(args: argparse.Namespace, tmp: Path) -> dict[str, Any]:
    from ..comms.config import CommsConfig, ZenohConfig
    from ..planner.rhp import RecedingHorizonPlanner

    endpoint = f"tcp/127.0.0.1:{_free_port(socket.SOCK_STREAM)}"
    vport = _free_port(socket.SOCK_DGRAM)
    world_toml = tmp / "world.toml"
    world_toml.write_text(
        '[comms.zenoh]\nmode = "peer"\nauto_discovery = false\n'
        f'listen_endpoints = ["{endpoint}"]\nmulticast_scouting = false\ngossip_scouting = false\n'
    )
    darhp = [sys.executable, "-m", "darhp", "-q"]
    logs = {name: (tmp / f"{name}.log").open("w") for name in ("vehicle", "world")}
    procs = [
        subprocess.Popen(
            [
                *darhp,
                "sim",
                "vehicle",
                "--bind-host",
                "127.0.0.1",
                "--bind-port",
                "0",
                "--target",
                f"127.0.0.1:{vport}",
            ],
            stdout=logs["vehicle"],
            stderr=subprocess.STDOUT,
        ),
        subprocess.Popen(
            [
                *darhp,
                "sim",
                "world",
                "--points",
                str(args.points),
                "--config",
                str(world_toml),
                "--duration",
                str(args.timeout + args.duration + 60),
                "--map-period",
                "0",
            ],
            stdout=logs["world"],
            stderr=subprocess.STDOUT,
        ),
    ]
    comms = CommsConfig(
        zenoh=ZenohConfig(
            mode="peer",
            auto_discovery=False,
            connect_endpoints=(endpoint,),
            multicast_scouting=False,
            gossip_scouting=False,
            connect_retry_period_ms=100,
        )
    )
    base = DarhpConfig()
    cfg = dataclasses.replace(
        base,
        comms=comms,
        vehicle=VehicleConfig(
            address=f"udpin://127.0.0.1:{vport}",
            frame=MapFrameConfig(
                offset_enu_m=(
                    -DEFAULT_START_MAP_ENU_M[0],
                    -DEFAULT_START_MAP_ENU_M[1],
                    -DEFAULT_START_MAP_ENU_M[2],
                )
            ),
        ),
        offboard=dataclasses.replace(base.offboard, setpoint_rate_hz=args.rate_hz),
        safety=dataclasses.replace(base.safety, geofence_radius_m=80.0),
        service=ServiceConfig(planner_rate_hz=1000.0 if args.planner == "forced" else 10.0),
    )
    planner: Any = RecedingHorizonPlanner(cfg.planner, timer=time.perf_counter)
    if args.planner == "forced":
        planner = ForcedReplanPlanner(planner)
    service = FlightService(cfg, planner=planner, notifier=SdNotifier({}))
    t_start = time.monotonic()
    task = asyncio.create_task(service.run())
    result: dict[str, Any] = {
        "title": "Service: setpoint timing and overhead while replanning",
        "command": f"darhp bench service --json --duration {args.duration:g} --points "
        f"{args.points} --rate-hz {args.rate_hz:g} --planner {args.planner}",
        "planner": args.planner,
        "points": args.points,
        "setpoint_rate_hz": args.rate_hz,
        "nominal_period_ms": 1e3 / args.rate_hz,
        "duration_s": args.duration,
    }
    try:
        deadline = t_start + args.timeout
        while not (
            service.sm.state.value == "chasing"
            and service.planner_thread is not None
            and service.planner_thread.stats.lambda_used
        ):
            if task.done() or time.monotonic() > deadline:
                raise RuntimeError(
                    f"not chasing with the map after {args.timeout:.0f} s "
                    f"(state {service.sm.state.value}; see {tmp})"
                )
            await asyncio.sleep(0.2)
        st, pt = service.streamer, service.planner_thread
        assert st is not None and pt is not None
        first, engaged = st.stats.first_sent_mono_s, service.offboard_since_s
        assert first is not None and engaged is not None
        result["time_to_first_setpoint_s"] = round(first - t_start, 3)
        result["time_to_offboard_s"] = round(engaged - t_start, 3)
        result["time_to_chasing_with_map_s"] = round(time.monotonic() - t_start, 3)
        st.stats.intervals_s.clear()
        replans0, n_ms0 = pt.stats.replans, len(pt.stats.replan_ms)
        pt.stats.overhead_ms.clear()
        overruns0 = st.stats.overruns
        load0 = os.getloadavg()
        t0 = time.monotonic()
        await asyncio.sleep(args.duration)  # the measurement window itself
        elapsed = time.monotonic() - t0
        intervals = np.fromiter(st.stats.intervals_s, dtype=np.float64)
        ms = np.fromiter(list(pt.stats.replan_ms)[n_ms0:], dtype=np.float64)
        result["setpoint_interval"] = _percentiles_ms(intervals)
        p99 = result["setpoint_interval"].get("p99_ms", float("inf"))
        result["p99_over_nominal"] = round(p99 / result["nominal_period_ms"], 3)
        result["p99_target_met"] = bool(p99 <= 1.5 * result["nominal_period_ms"])
        result["setpoint_overruns"] = st.stats.overruns - overruns0
        replans = pt.stats.replans - replans0
        result["replans"] = replans
        result["replan_hz"] = round(replans / elapsed, 3)
        if ms.size:
            result["replan_ms"] = {
                "median": round(float(np.median(ms)), 1),
                "p90": round(float(np.percentile(ms, 90)), 1),
                "p99": round(float(np.percentile(ms, 99)), 1),
                "max": round(float(ms.max()), 1),
            }
        result["service_overhead_ms"] = _overhead(list(pt.stats.overhead_ms))
        result["table"] = _table(result)
        result["planner_timings_ms_last"] = pt.stats.last_timings_ms
        result["planner_failures"] = pt.stats.failures
        result["loadavg_1m"] = [round(load0[0], 2), round(os.getloadavg()[0], 2)]
        t_stop = time.monotonic()
        service.request_stop("bench done")
        while service.sm.state.value not in ("stopped", "failed"):
            await asyncio.sleep(0.01)
        result["stop_to_hold_s"] = round(time.monotonic() - t_stop, 3)
        result["exit_code"] = await task
    finally:
        if not task.done():
            service.request_stop("bench aborted")
            try:
                async with asyncio.timeout(10.0):
                    await task
            except TimeoutError:
                task.cancel()
        for p in procs:
            p.terminate()
        for p in procs:
            try:
                p.wait(5.0)
            except subprocess.TimeoutExpired:
                p.kill()
        for f in logs.values():
            f.close()
    return result


def main(args: argparse.Namespace) -> int:
    if args.json:
        logging.getLogger().setLevel(logging.WARNING)
    with tempfile.TemporaryDirectory(prefix="darhp-bench-service-") as d:
        try:
            result = asyncio.run(_bench(args, Path(d)))
        except RuntimeError as e:
            log.error("%s", e)
            for name in ("vehicle", "world"):
                p = Path(d) / f"{name}.log"
                if p.exists():
                    sys.stderr.write(f"--- {name} log ---\n{p.read_text()[-2000:]}\n")
            return 1
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        si = result["setpoint_interval"]
        print(
            f"setpoints at {args.rate_hz:g} Hz while replanning flat out on {args.points} points:"
        )
        print(
            f"  interval p50 {si['p50_ms']:.2f} ms, p99 {si['p99_ms']:.2f} ms, max {si['max_ms']:.2f} ms "
            f"(p99 {result['p99_over_nominal']:.2f} x nominal; target <= 1.5: {'met' if result['p99_target_met'] else 'MISSED'})"
        )
        print(
            f"  replans {result['replans']} ({result['replan_hz']:.2f} Hz), median "
            f"{result.get('replan_ms', {}).get('median', float('nan'))} ms"
        )
        print(
            f"  start -> first setpoint {result['time_to_first_setpoint_s']:.2f} s, -> OFFBOARD "
            f"{result['time_to_offboard_s']:.2f} s; stop -> hold {result['stop_to_hold_s']:.3f} s"
        )
        print(f"  load average {result['loadavg_1m']}")
    return 0
