"""``darhp replay BAG``: publish a rosbag2 bag (MCAP or sqlite3) onto zenoh at its timing.

Topic ``/a/b`` goes to key ``a/b`` under the namespace (as zenoh-bridge-ros2dds would map
it), or wherever ``--remap /a/b:=some/key`` says (remapped keys are used as given). The raw
CDR bytes are published as recorded, with encoding application/cdr. ``--rate`` scales time
(2 = twice as fast, 0 = as fast as possible), ``--start`` skips seconds from the bag start,
``--loop`` repeats. ``--restamp`` shifts the header stamp of every message by the same offset
so that the first message carries "now" (needed with ``--loop`` or receivers that reject old
or out-of-order stamps); only the top-level header is rewritten (not Path poses).
"""

from __future__ import annotations

import logging
import struct
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import zenoh
from rosbags.rosbag2 import Reader
from rosbags.rosbag2.errors import ReaderError
from tqdm import tqdm

from .bagcheck import check_bag
from .config import CommsConfig
from .errors import BagError

log = logging.getLogger(__name__)

# Types whose first field is std_msgs/Header: sec/nanosec sit right after the 4-byte header.
HEADER_FIRST = {
    "geometry_msgs/msg/PoseStamped",
    "sensor_msgs/msg/PointCloud2",
    "nav_msgs/msg/Path",
    "nav_msgs/msg/Odometry",
    "geometry_msgs/msg/TwistStamped",
}


def key_for_topic(cfg: CommsConfig, topic: str, remaps: dict[str, str]) -> str:
    if topic in remaps:
        return remaps[topic]
    rel = topic.strip("/")
    return f"{cfg.namespace}/{rel}" if cfg.namespace else rel


def restamp(payload: bytes, offset_ns: int) -> bytes:
    """Shift the top-level header stamp of a header-first CDR message by ``offset_ns``."""
    if len(payload) < 12:
        return payload
    little = payload[1] == 1
    fmt = "<iI" if little else ">iI"
    sec, nsec = struct.unpack_from(fmt, payload, 4)
    total = sec * 1_000_000_000 + nsec + offset_ns
    new_sec, new_nsec = divmod(total, 1_000_000_000)
    if not -(2**31) <= new_sec < 2**31:
        return payload
    out = bytearray(payload)
    struct.pack_into(fmt, out, 4, new_sec, new_nsec)
    return bytes(out)


@dataclass
class ReplayStats:
    """What a replay published: messages per key and the loops it made."""

    published: dict[str, int] = field(default_factory=dict)
    loops: int = 0


def replay_bag(
    session: zenoh.Session,
    cfg: CommsConfig,
    bag: str | Path,
    *,
    rate: float = 1.0,
    start_s: float = 0.0,
    loop: bool = False,
    remaps: dict[str, str] | None = None,
    topics: Sequence[str] | None = None,
    do_restamp: bool = False,
    stop: threading.Event | None = None,
    progress: bool | None = None,
    wall_ns: Callable[[], int] = time.time_ns,
    wait_subscribers_s: float = 0.0,
) -> ReplayStats:
    """Publish the bag's messages at their recorded timing (scaled by ``rate``).

    ``wait_subscribers_s`` > 0 first waits (at most that long) until a subscriber matches
    each key (or the time is up), so a replay started together with its receiver loses nothing.

    Raises
    ------
    BagError
        The bag cannot be opened, or a checksum or sqlite's integrity check says it is damaged
        (``comms.bagcheck``): nothing is published then.
    """
    if rate < 0:
        raise ValueError(f"rate must be >= 0, got {rate}")
    remaps = remaps or {}
    stop = stop or threading.Event()
    stats = ReplayStats()
    if progress is None:
        progress = sys.stderr.isatty()
    check_bag(bag)
    try:
        reader = Reader(Path(bag))
        reader.open()
    except (ReaderError, OSError) as exc:
        raise BagError(f"cannot open bag {bag}: {exc}") from exc
    pubs: dict[str, Any] = {}
    try:
        conns = [c for c in reader.connections if topics is None or c.topic in topics]
        if not conns:
            raise BagError(f"bag {bag} has none of the topics {list(topics or [])}")
        for c in conns:
            key = key_for_topic(cfg, c.topic, remaps)
            if c.topic not in pubs:
                pubs[c.topic] = session.declare_publisher(
                    key,
                    encoding=zenoh.Encoding.APPLICATION_CDR,
                    congestion_control=zenoh.CongestionControl.BLOCK,
                )
                stats.published[key] = 0
                log.info("replaying %s (%s) on %s", c.topic, c.msgtype, key)
        keys = {c.topic: key_for_topic(cfg, c.topic, remaps) for c in conns}
        deadline = time.monotonic() + wait_subscribers_s
        while time.monotonic() < deadline and not all(
            p.matching_status.matching for p in pubs.values()
        ):
            if stop.wait(0.05):
                break
        types = {c.topic: c.msgtype for c in conns}
        t_begin = reader.start_time + int(start_s * 1e9)
        if start_s <= 0:  # from the metadata; reading a big bag twice is slow
            count = sum(int(c.msgcount) for c in conns)
        else:
            count = sum(1 for _ in reader.messages(connections=conns, start=t_begin))
        while not stop.is_set():
            bar = tqdm(
                total=count, unit="msg", disable=not progress, desc=f"replay {Path(bag).name}"
            )
            wall0 = wall_ns()
            offset_ns = wall0 - t_begin
            first_t: int | None = None
            for conn, t_ns, raw in reader.messages(connections=conns, start=t_begin):
                if first_t is None:
                    first_t = t_ns
                if rate > 0:
                    due_ns = wall0 + int((t_ns - first_t) / rate)
                    wait_s = (due_ns - wall_ns()) / 1e9
                    if wait_s > 0 and stop.wait(wait_s):
                        break
                if stop.is_set():
                    break
                payload = bytes(raw)
                if do_restamp and types[conn.topic] in HEADER_FIRST:
                    payload = restamp(payload, offset_ns)
                pubs[conn.topic].put(payload)
                stats.published[keys[conn.topic]] += 1
                bar.update(1)
            bar.close()
            stats.loops += 1
            if not loop:
                break
    finally:
        for p in pubs.values():
            p.undeclare()
        reader.close()
    return stats
