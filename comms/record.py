"""``darhp record OUT``: record the zenoh input keys into a rosbag2 bag (MCAP storage).

The raw CDR payloads are written as received, on ROS topic names (``/target/pose``,
``/target/cloud``, ``/map/cloud``; with ``--outputs`` also ``/plan/path``, ``/plan/viewpoints``,
``/plan/setpoint``, ``/status``), stamped with the receive time (UNIX ns). The bag opens in
``ros2 bag``, Foxglove and rosbags. Stops after ``--duration`` seconds or on SIGINT/SIGTERM,
closing the bag cleanly.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import zenoh
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.rosbag2.errors import WriterError

from . import codec
from .bagcheck import add_mcap_checksums
from .config import CommsConfig
from .errors import BagError

log = logging.getLogger(__name__)

INPUT_TYPES = {
    "target_pose": codec.POSE_STAMPED,
    "target_cloud": codec.POINT_CLOUD2,
    "map_cloud": codec.POINT_CLOUD2,
}
OUTPUT_TYPES = {
    "plan_path": codec.PATH,
    "plan_viewpoints": codec.PATH,
    "plan_setpoint": codec.ODOMETRY,
    "status": codec.STRING,
}


def topic_of(cfg: CommsConfig, name: str) -> str:
    """ROS topic of ``keys.<name>``: the key without the namespace, with a leading slash
    (what zenoh-bridge-ros2dds maps back to the same key under its namespace)."""
    return "/" + str(getattr(cfg.keys, name)).strip("/")


@dataclass
class RecordStats:
    """What a recording wrote: messages per topic, payload bytes and its duration."""

    messages: dict[str, int] = field(default_factory=dict)
    bytes: int = 0
    duration_s: float = 0.0


def record_bag(
    session: zenoh.Session,
    cfg: CommsConfig,
    out: str | Path,
    *,
    duration_s: float | None = None,
    stop: threading.Event | None = None,
    include_outputs: bool = False,
    storage: str = "mcap",
    on_ready: Callable[[], None] | None = None,
    clock_ns: Callable[[], int] = time.time_ns,
    stats: RecordStats | None = None,
) -> RecordStats:
    """Subscribe to the keys and write every sample into a new bag at ``out``.

    Zenoh callbacks only enqueue (key, receive time, bytes); this thread writes. Returns when
    ``duration_s`` has passed or ``stop`` is set; the bag is closed in every case. Pass
    ``stats`` to watch the counts grow while recording.

    Raises
    ------
    BagError
        ``out`` exists or cannot be written.
    """
    types = dict(INPUT_TYPES)
    if include_outputs:
        types.update(OUTPUT_TYPES)
    plugin = {"mcap": StoragePlugin.MCAP, "sqlite3": StoragePlugin.SQLITE3}[storage]
    stop = stop or threading.Event()
    inbox: queue.Queue[tuple[str, int, bytes]] = queue.Queue()
    stats = stats if stats is not None else RecordStats()
    try:
        writer = Writer(Path(out), version=9, storage_plugin=plugin)
        writer.open()
    except (WriterError, OSError) as exc:
        raise BagError(f"cannot create bag {out}: {exc}") from exc
    subs: list[Any] = []
    try:
        ts = codec.typestore()
        conns = {}
        for name, typename in types.items():
            conns[name] = writer.add_connection(topic_of(cfg, name), typename, typestore=ts)
            stats.messages[topic_of(cfg, name)] = 0

        def make_cb(name: str) -> Callable[[zenoh.Sample], None]:
            def cb(sample: zenoh.Sample) -> None:
                try:
                    inbox.put_nowait((name, clock_ns(), sample.payload.to_bytes()))
                except Exception:  # never raise into zenoh's thread
                    log.exception("recording %s failed", name)

            return cb

        for name in types:
            subs.append(session.declare_subscriber(cfg.key(name), make_cb(name)))
        log.info("recording %s into %s", [cfg.key(n) for n in types], out)
        if on_ready is not None:
            on_ready()
        t0 = time.monotonic()
        deadline = None if duration_s is None else t0 + duration_s
        while not stop.is_set():
            timeout = 0.1 if deadline is None else min(0.1, deadline - time.monotonic())
            if timeout <= 0:
                break
            try:
                name, t_ns, payload = inbox.get(timeout=timeout)
            except queue.Empty:
                continue
            _write(writer, conns[name], t_ns, payload, stats, topic_of(cfg, name))
        for sub in subs:
            sub.undeclare()
        subs.clear()
        while True:  # what arrived before the undeclare
            try:
                name, t_ns, payload = inbox.get_nowait()
            except queue.Empty:
                break
            _write(writer, conns[name], t_ns, payload, stats, topic_of(cfg, name))
        stats.duration_s = time.monotonic() - t0
    finally:
        for sub in subs:
            sub.undeclare()
        writer.close()
        # rosbags writes every MCAP CRC as 0 (not computed): add them, so that damage on
        # disk is found on replay (comms.bagcheck.verify_bag)
        for f in sorted(Path(out).glob("*.mcap")):
            add_mcap_checksums(f)
    return stats


def _write(
    writer: Writer, conn: Any, t_ns: int, payload: bytes, stats: RecordStats, topic: str
) -> None:
    writer.write(conn, t_ns, payload)
    stats.messages[topic] += 1
    stats.bytes += len(payload)
