"""``darhp bench comms [--json]``: decode+validate cost and one-way zenoh latency on loopback.

Measures, for a 200k-point PointCloud2 and a PoseStamped:
- encode and decode+validate time (``comms.codec``), and the full ``InputStore.offer_*``
  path (decode, validate, stamp checks, store);
- one-way latency publisher -> subscriber callback between two zenoh sessions in this
  process on a private loopback port (same clock on both ends), with and without the
  store's decode in the callback.
Timings are medians (and p90) over ``--repeats``; the machine load average is reported.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from ..comms import codec
from ..comms.config import CommsConfig, ZenohConfig
from ..comms.inputs import InputStore
from ..comms.session import open_session
from ..planner.cloud import RgbCloud
from ..planner.geometry import Pose, StampedPose


def _summary(samples_s: list[float], scale: float) -> dict[str, float]:
    a = np.asarray(samples_s) * scale
    return {
        "median": round(float(np.median(a)), 4),
        "p90": round(float(np.percentile(a, 90)), 4),
        "min": round(float(a.min()), 4),
        "n": int(a.size),
    }


def _time(fn: Callable[[], object], repeats: int) -> list[float]:
    out = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return out


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _latency(
    payloads: list[bytes], key: str, on_receive: Callable[[bytes], object] | None, port: int
) -> list[float]:
    """One-way latency of each payload (sent one at a time, waiting for its arrival)."""
    listen = CommsConfig(
        zenoh=ZenohConfig(
            auto_discovery=False, gossip_scouting=False, listen_endpoints=(f"tcp/127.0.0.1:{port}",)
        )
    )
    connect = CommsConfig(
        zenoh=ZenohConfig(
            auto_discovery=False,
            gossip_scouting=False,
            connect_endpoints=(f"tcp/127.0.0.1:{port}",),
        )
    )
    import zenoh

    arrived = threading.Event()
    t_recv = [0.0]

    def cb(sample: zenoh.Sample) -> None:
        data = sample.payload.to_bytes()
        if on_receive is not None:
            on_receive(data)
        t_recv[0] = time.perf_counter()
        arrived.set()

    out: list[float] = []
    with open_session(listen) as a, open_session(connect) as b:
        sub = b.declare_subscriber(key, cb)
        pub = a.declare_publisher(
            key,
            encoding=zenoh.Encoding.APPLICATION_CDR,
            congestion_control=zenoh.CongestionControl.BLOCK,
        )
        deadline = time.monotonic() + 10.0
        while not arrived.is_set() and time.monotonic() < deadline:  # wait for the route
            pub.put(payloads[0])
            arrived.wait(0.05)
        for i, payload in enumerate(payloads[1:]):  # payloads[0] opened the route
            arrived.clear()
            t_send = time.perf_counter()
            pub.put(payload)
            if not arrived.wait(10.0):
                raise RuntimeError(f"message {i} on {key} did not arrive within 10 s")
            out.append(t_recv[0] - t_send)
        sub.undeclare()
        pub.undeclare()
    return out


def run(points: int = 200_000, repeats: int = 30, seed: int = 0) -> dict[str, Any]:
    rng = np.random.default_rng(seed)
    cloud = RgbCloud(
        rng.uniform(-50, 50, (points, 3)).astype(np.float32),
        rng.integers(0, 256, (points, 3), dtype=np.uint8),
    )
    now = time.time()
    cloud_bytes = codec.encode_cloud(cloud, now - 1.0, "map")
    pose = StampedPose(now - 1.0, Pose.from_xyz_yaw(np.array([1.0, 2.0, 3.0]), 0.3))
    pose_bytes = codec.encode_pose(pose, "map")
    cfg = CommsConfig()
    store = InputStore(cfg)
    result: dict[str, Any] = {
        "cloud_points": points,
        "cloud_bytes": len(cloud_bytes),
        "pose_bytes": len(pose_bytes),
        "encode_cloud_ms": _summary(
            _time(lambda: codec.encode_cloud(cloud, now, "map"), repeats), 1e3
        ),
        "decode_validate_cloud_ms": _summary(
            _time(lambda: codec.decode_cloud(cloud_bytes, expected_frame="map"), repeats), 1e3
        ),
        "store_offer_cloud_ms": _summary(
            _time(lambda: store.offer_map_cloud(cloud_bytes), repeats), 1e3
        ),
        "encode_pose_us": _summary(
            _time(lambda: codec.encode_pose(pose, "map"), repeats * 30), 1e6
        ),
        "decode_validate_pose_us": _summary(
            _time(lambda: codec.decode_pose(pose_bytes), repeats * 30), 1e6
        ),
    }
    poses = [
        codec.encode_pose(StampedPose(now - 10 + 0.001 * i, pose.pose), "map")
        for i in range(repeats * 5)
    ]
    result["latency_pose_ms"] = _summary(_latency(poses, "bench/pose", None, _free_port()), 1e3)
    lat_store = InputStore(cfg)
    result["latency_pose_decoded_ms"] = _summary(
        _latency(poses, "bench/pose", lat_store.offer_pose, _free_port()), 1e3
    )
    clouds = [cloud_bytes] * (repeats + 1)
    result["latency_cloud_ms"] = _summary(_latency(clouds, "bench/cloud", None, _free_port()), 1e3)
    result["latency_cloud_decoded_ms"] = _summary(
        _latency(
            clouds,
            "bench/cloud",
            lambda b: codec.decode_cloud(b, expected_frame="map"),
            _free_port(),
        ),
        1e3,
    )
    result["loadavg_1min"] = round(os.getloadavg()[0], 2)
    result["cpus"] = os.cpu_count()
    result["note"] = "one-way latency between two zenoh sessions in one process over tcp loopback"
    return result


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--json", action="store_true", help="print only the JSON result")
    parser.add_argument("--points", type=int, default=200_000)
    parser.add_argument("--repeats", type=int, default=30)


def main(args: argparse.Namespace) -> int:
    result = run(points=args.points, repeats=args.repeats)
    if args.json:
        print(json.dumps(result))
    else:
        print(json.dumps(result, indent=2))
    return 0
