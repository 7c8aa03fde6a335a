"""``darhp bench inputs [--json]``: large actor clouds must not starve poses.

A publisher in its own process (own GIL, own zenoh session) sends a valid N-point actor
cloud (default 2M points, every one different so nothing is deduplicated) at
``--cloud-rate-hz`` (5) on ``target/cloud`` and actor poses at ``--pose-rate-hz`` (20) on
``target/pose`` for ``--duration`` s. This process runs what the service runs on the
receiving side: ``InputSubscriber`` into an ``InputStore`` (actor clouds reduced to the
planner's voxel) and a ``PlannerThread`` with the real planner taking each new actor cloud.
Reported:

- the age of the newest pose, sampled at 100 Hz: max and p99, and the number of
  ``target_lost`` flaps (the age crossing ``safety.target_lost_timeout_s``, 1.5 s);
- the process's resident memory: at start, the peak so far after each quarter of the run
  (flat = bounded), the peak (VmHWM) and at the end;
- clouds received, decoded (accepted), superseded, and the planner's steps;
- map preparation of a ``--map-points`` (2M) sim map with the default ``max_map_points``
  and without the bound, and how long a worker decoding, reducing or preparing such a
  cloud holds the GIL (the longest gap of a thread sleeping 1 ms at a time beside it);
  ``--skip-map`` leaves both out.

Numbers are wall time with other jobs sharing the cores (the load average is given).
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import socket
import struct
import threading
import time
from typing import Any

import numpy as np

from .util import load_average


def _rss_kb(field: str = "VmRSS") -> int:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(field + ":"):
                return int(line.split()[1])
    return -1


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _configs(port: int) -> tuple[Any, Any]:
    from ..comms.config import CommsConfig, ZenohConfig

    ep = f"tcp/127.0.0.1:{port}"
    listen = CommsConfig(
        zenoh=ZenohConfig(auto_discovery=False, gossip_scouting=False, listen_endpoints=(ep,))
    )
    connect = CommsConfig(
        zenoh=ZenohConfig(
            auto_discovery=False,
            gossip_scouting=False,
            connect_endpoints=(ep,),
            connect_retry_period_ms=100,
        )
    )
    return listen, connect


def _publish(
    port: int, points: int, cloud_hz: float, pose_hz: float, duration_s: float, start: Any
) -> None:
    """The publisher process: different N-point clouds and a walking actor's poses."""
    from ..comms import codec
    from ..comms.inputs import InputPublisher
    from ..comms.session import open_session
    from ..planner.cloud import RgbCloud
    from ..planner.geometry import Pose, StampedPose

    _, cfg = _configs(port)
    rng = np.random.default_rng(0)
    body = RgbCloud(
        (rng.normal(size=(points, 3)) * [0.25, 0.2, 0.45] + [0, 0, 0.9]).astype(np.float32),
        rng.integers(0, 256, (points, 3), dtype=np.uint8),
    )
    base = codec.encode_cloud(body, time.time(), "actor")
    with open_session(cfg) as s:
        pub = InputPublisher(s, cfg, serve_latest=False)
        start.wait()
        t0 = time.monotonic()

        def poses() -> (
            None
        ):  # its own thread: a 32 MB put (congestion control BLOCK) never delays a pose
            next_t = t0
            while time.monotonic() - t0 < duration_s:
                t = time.monotonic() - t0
                pub.publish_pose(
                    StampedPose(time.time(), Pose.from_xyz_yaw(np.array([1.2 * t, 0.0, 0.0])))
                )
                next_t += 1.0 / pose_hz
                time.sleep(max(0.0, next_t - time.monotonic()))

        th = threading.Thread(target=poses, daemon=True)
        th.start()
        next_cloud, i = t0, 0
        while time.monotonic() - t0 < duration_s:
            i += 1
            payload = bytearray(base)
            struct.pack_into("<iI", payload, 4, *codec.stamp_to_ros(time.time()))
            # one point moves a little: a new cloud every time (the data ends before is_dense)
            struct.pack_into("<f", payload, len(payload) - 1 - 16 * (1 + i % 1000), 1e-3 * i)
            pub.publish_cloud_payload("target_cloud", bytes(payload))
            next_cloud += 1.0 / cloud_hz
            time.sleep(max(0.0, next_cloud - time.monotonic()))
        th.join()
        pub.close()


def _gil_gaps(fn: Any) -> dict[str, float]:
    """Run ``fn`` in a thread; meanwhile this thread sleeps 1 ms at a time (as the setpoint
    loop waits for its deadlines): the longest gap is the longest the worker held the GIL
    (plus scheduling)."""
    gaps: list[float] = []
    done = threading.Event()

    def run() -> None:
        fn()
        done.set()

    th = threading.Thread(target=run, daemon=True)
    t0 = time.perf_counter()
    th.start()
    last = t0
    while not done.is_set():
        time.sleep(0.001)
        now = time.perf_counter()
        gaps.append(now - last)
        last = now
    g = np.array(gaps)
    return {
        "s": round(time.perf_counter() - t0, 2),
        "max_gap_ms": round(float(g.max()) * 1e3, 1),
        "p99_gap_ms": round(float(np.percentile(g, 99)) * 1e3, 1),
    }


def _off_thread_costs(points: int) -> dict[str, Any]:
    """What a 2M-point cloud costs the other threads while a worker handles it."""
    import sys

    from ..comms import codec
    from ..comms.config import CommsConfig
    from ..comms.inputs import InputStore
    from ..planner.config import PlannerConfig
    from ..planner.rhp import prepare_map
    from ..sim.world.world import make_world

    switch = sys.getswitchinterval()
    sys.setswitchinterval(0.001)  # as the service sets it (service.gil_switch_interval_s)
    try:
        cfg = PlannerConfig()
        cloud = make_world(0, points=points).background
        store = InputStore(
            CommsConfig(), stamp_clock=lambda: 1e12, actor_voxel_m=cfg.render.actor_voxel_m
        )
        as_map, as_actor = (
            codec.encode_cloud(cloud, 1.0, "map"),
            codec.encode_cloud(cloud, 1.0, "actor"),
        )
        return {
            "map_offer": _gil_gaps(lambda: store.offer("map_cloud", as_map)),
            "actor_offer_with_reduction": _gil_gaps(lambda: store.offer("target_cloud", as_actor)),
            "map_prepare": _gil_gaps(lambda: prepare_map(cloud, cfg)),
        }
    finally:
        sys.setswitchinterval(switch)


def _map_preparation(points: int) -> dict[str, Any]:
    import dataclasses

    from ..planner.config import PlannerConfig
    from ..planner.rhp import prepare_map
    from ..sim.world.world import make_world

    cloud = make_world(0, points=points).background
    cfg = PlannerConfig()
    prepare_map(make_world(0, points=5000).background, cfg)  # kernels compiled/loaded
    out: dict[str, Any] = {"map_points": len(cloud)}
    for name, budget in (("bounded", cfg.render.max_map_points), ("unbounded", 10**9)):
        c = dataclasses.replace(cfg, render=dataclasses.replace(cfg.render, max_map_points=budget))
        t0 = time.perf_counter()
        prepared = prepare_map(cloud, c)
        out[f"{name}_s"] = round(time.perf_counter() - t0, 2)
        out[f"{name}_level0_points"] = prepared.background.level_size(0)
        out[f"{name}_level0_voxel_m"] = round(float(prepared.background.level_voxel_m[0]), 4)
    out["max_map_points"] = cfg.render.max_map_points
    return out


def run(
    points: int = 2_000_000,
    cloud_hz: float = 5.0,
    pose_hz: float = 20.0,
    duration_s: float = 20.0,
    map_points: int = 2_000_000,
    skip_map: bool = False,
) -> dict[str, Any]:
    from ..comms.inputs import InputStore, InputSubscriber
    from ..comms.session import open_session
    from ..planner.config import PlannerConfig
    from ..planner.geometry import VehicleState
    from ..planner.rhp import RecedingHorizonPlanner
    from ..service.clock import InputClock
    from ..service.config import SafetyConfig, ServiceConfig
    from ..service.planner_thread import PlannerThread

    port = _free_port()
    cfg, _ = _configs(port)
    planner_cfg = PlannerConfig()
    lost_s = SafetyConfig().target_lost_timeout_s
    rss0 = _rss_kb()
    ctx = mp.get_context("spawn")
    start = ctx.Event()
    proc = ctx.Process(
        target=_publish, args=(port, points, cloud_hz, pose_hz, duration_s, start), daemon=True
    )
    proc.start()
    store = InputStore(cfg, actor_voxel_m=planner_cfg.render.actor_voxel_m)
    planner = RecedingHorizonPlanner(planner_cfg, timer=time.perf_counter)
    vs = VehicleState(np.array([-5.0, 0.0, 3.0]), np.zeros(3), np.zeros(3), 0.0)
    ages: list[float] = []
    with open_session(cfg) as session, InputSubscriber(session, cfg, store, query_latest=False):
        pt = PlannerThread(
            planner, store, lambda: vs, InputClock(), ServiceConfig(planner_thread_nice=0)
        )
        pt.start()
        start.set()
        deadline = time.monotonic() + duration_s + 30.0
        while store.last_pose_received_s is None and time.monotonic() < deadline:
            time.sleep(0.01)
        t_start = time.monotonic()
        t_end = t_start + duration_s - 1.0
        rss_max, rss_quarters, quarter = _rss_kb(), [], 1
        while time.monotonic() < t_end:
            last = store.last_pose_received_s
            ages.append(time.monotonic() - last if last is not None else float("inf"))
            rss_max = max(rss_max, _rss_kb())
            if time.monotonic() >= t_start + quarter * (duration_s - 1.0) / 4:
                rss_quarters.append(round(rss_max / 1024, 1))  # the peak so far: bounded means flat
                quarter += 1
            time.sleep(0.01)
        proc.join(duration_s + 30.0)
        pt.stop()
        counters = store.counters()
        steps = pt.stats.steps
    a = np.array(ages)
    over = a > lost_s
    flaps = int(np.count_nonzero(over[1:] & ~over[:-1]) + (1 if over.size and over[0] else 0))
    cloud = counters["target/cloud"]
    result: dict[str, Any] = {
        "points": points,
        "cloud_rate_hz": cloud_hz,
        "pose_rate_hz": pose_hz,
        "duration_s": duration_s,
        "pose_age_max_s": round(float(a.max()), 3) if a.size else None,
        "pose_age_p99_s": round(float(np.percentile(a, 99)), 3) if a.size else None,
        "target_lost_flaps": flaps,
        "target_lost_timeout_s": lost_s,
        "poses_accepted": counters["target/pose"]["accepted"],
        "clouds_received": cloud["received"],
        "clouds_decoded": cloud["accepted"],
        "clouds_superseded": cloud["superseded"],
        "clouds_unchanged": cloud["unchanged"],
        "stored_actor_points": None if (stored := store.actor_cloud()) is None else len(stored[1]),
        "planner_steps": steps,
        "rss_start_mb": round(rss0 / 1024, 1),
        "rss_max_mb": round(rss_max / 1024, 1),
        "rss_max_by_quarter_mb": rss_quarters,
        "rss_peak_hwm_mb": round(_rss_kb("VmHWM") / 1024, 1),
        "rss_end_mb": round(_rss_kb() / 1024, 1),
    }
    if not skip_map:
        result["map_preparation"] = _map_preparation(map_points)
        result["while_a_worker_handles_it"] = _off_thread_costs(map_points)
    result["loadavg"] = load_average()
    result["cpus"] = os.cpu_count()
    return result


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--json", action="store_true", help="print only the JSON result")
    parser.add_argument("--points", type=int, default=2_000_000, help="points per actor cloud")
    parser.add_argument("--cloud-rate-hz", type=float, default=5.0)
    parser.add_argument("--pose-rate-hz", type=float, default=20.0)
    parser.add_argument("--duration", type=float, default=20.0, help="seconds of publishing")
    parser.add_argument("--map-points", type=int, default=2_000_000)
    parser.add_argument(
        "--skip-map", action="store_true", help="leave out the map preparation timing"
    )


def main(args: argparse.Namespace) -> int:
    result = run(
        args.points,
        args.cloud_rate_hz,
        args.pose_rate_hz,
        args.duration,
        args.map_points,
        args.skip_map,
    )
    result = {
        "title": "Large actor clouds beside poses",
        "command": f"darhp bench inputs --json --points {args.points} --cloud-rate-hz {args.cloud_rate_hz:g} "
        f"--pose-rate-hz {args.pose_rate_hz:g} --duration {args.duration:g}"
        + (" --skip-map" if args.skip_map else f" --map-points {args.map_points}"),
        **result,
    }
    print(json.dumps(result) if args.json else json.dumps(result, indent=2))
    return 0
