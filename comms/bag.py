"""Recorded and captured planner inputs as ordered, decoded events.

A rosbag2 bag (MCAP or sqlite3) or a live zenoh capture becomes one thing: a list of
``InputEvent`` (header stamp in integer nanoseconds, input kind, decoded value, payload
digest) in canonical order (stamp, kind, digest; arrival order never matters), decoded and
validated exactly as the service decodes them. ``darhp.service.offline`` steps the planner
over such a list; ``replay`` publishes a bag's payloads back onto zenoh.
"""

from __future__ import annotations

import hashlib
import logging
import struct
import threading
import time
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import zenoh
from rosbags.rosbag2 import Reader
from rosbags.rosbag2.errors import ReaderError

from ..planner.cloud import RgbCloud
from ..planner.errors import InputError
from ..planner.geometry import StampedPose
from . import codec
from .bagcheck import check_bag
from .config import CommsConfig
from .errors import BagError, DecodeError
from .inputs import ACTOR_CLOUD, INPUT_KINDS, MAP_CLOUD, POSE
from .session import Closing, undeclare_all

log = logging.getLogger(__name__)

NS_PER_S = 1_000_000_000
KIND_RANK = {MAP_CLOUD: 0, ACTOR_CLOUD: 1, POSE: 2}  # clouds first at equal stamps
KIND_TYPES = {
    POSE: codec.POSE_STAMPED,
    ACTOR_CLOUD: codec.POINT_CLOUD2,
    MAP_CLOUD: codec.POINT_CLOUD2,
}


# ----------------------------------------------------------------------------- events


@dataclass(frozen=True, slots=True)
class InputEvent:
    """One decoded planner input.

    Attributes
    ----------
    stamp_ns : header stamp, integer nanoseconds (ROS Time sec * 1e9 + nanosec).
    kind : ``comms.inputs.POSE``, ``ACTOR_CLOUD`` or ``MAP_CLOUD``.
    value : StampedPose (map frame ENU) or RgbCloud (actor body frame / map frame ENU).
    digest : SHA-256 of the CDR payload (hex); equal payloads have equal digests.
    """

    stamp_ns: int
    kind: str
    value: StampedPose | RgbCloud
    digest: str

    @property
    def stamp_s(self) -> float:
        return codec.stamp_from_ros(*divmod(self.stamp_ns, NS_PER_S))

    def sort_key(self) -> tuple[int, int, str]:
        return (self.stamp_ns, KIND_RANK[self.kind], self.digest)


@dataclass
class DecodedStream:
    """Events in canonical order plus what was left out.

    Attributes
    ----------
    events : sorted by ``InputEvent.sort_key``; exact repeats (same kind, stamp and payload,
        e.g. a cloud re-published every few seconds) appear once.
    rejected : kind -> reason -> count of payloads that failed decoding/validation.
    repeats : payloads dropped as exact repeats.

    Every distinct cloud is held decoded (a bag whose map changes every few seconds holds all
    of those maps: about 15 bytes per point each).
    """

    events: list[InputEvent]
    rejected: dict[str, dict[str, int]] = field(default_factory=dict)
    repeats: int = 0

    def count(self, kind: str) -> int:
        return sum(1 for e in self.events if e.kind == kind)


def header_stamp_ns(payload: bytes | memoryview) -> int:
    """Integer-nanosecond ``header.stamp`` of a header-first CDR message (PoseStamped,
    PointCloud2): int32 sec and uint32 nanosec right after the 4-byte encapsulation."""
    b = bytes(payload[:12])
    if len(b) < 12:
        raise DecodeError(f"payload of {len(b)} bytes has no header stamp")
    sec, nsec = struct.unpack_from("<iI" if b[1] == 1 else ">iI", b, 4)
    return int(sec) * NS_PER_S + int(nsec)


def quantise_stamp_s(stamp_s: float) -> float:
    """A float stamp as it comes out of CDR (rounded to the nanosecond, then decoded)."""
    return codec.stamp_from_ros(*codec.stamp_to_ros(stamp_s))


def value_event(
    kind: str, value: StampedPose | RgbCloud, stamp_s: float | None = None
) -> InputEvent:
    """An event made in-process, without CDR (e.g. straight from the simulator).

    The stamp (``value.stamp_s`` for a pose, ``stamp_s`` for a cloud) is quantised to the
    nanosecond as the wire does, so the same data planned from the wire and from here gives
    the same plans. The digest hashes the stamp and the value's arrays (not a CDR payload:
    ``events_equal`` against a decoded stream compares those hashes, use the values)."""
    h = hashlib.sha256(kind.encode())
    if isinstance(value, StampedPose):
        sec, nsec = codec.stamp_to_ros(value.stamp_s)
        value = StampedPose(codec.stamp_from_ros(sec, nsec), value.pose)
        h.update(np.asarray(value.pose.p_enu_m, dtype=np.float64).tobytes())
        h.update(np.asarray(value.pose.q_wxyz, dtype=np.float64).tobytes())
    else:
        if stamp_s is None:
            raise ValueError("a cloud event needs stamp_s")
        sec, nsec = codec.stamp_to_ros(stamp_s)
        h.update(value.xyz.tobytes())
        h.update(value.rgb.tobytes())
    stamp_ns = sec * NS_PER_S + nsec
    h.update(str(stamp_ns).encode())
    return InputEvent(stamp_ns, kind, value, h.hexdigest())


def decode_payload(
    kind: str, payload: bytes | memoryview, cfg: CommsConfig, digest: str | None = None
) -> InputEvent:
    """Decode and validate one payload as ``InputStore.offer`` does (same limits, frames).
    ``digest``: the payload's SHA-256 hex if already computed.

    Raises
    ------
    DecodeError
        The payload fails decoding or validation (``reason`` says which check).
    """
    lim, frames = cfg.limits, cfg.frames
    data = bytes(payload)
    try:
        value: StampedPose | RgbCloud
        if kind == POSE:
            value = codec.decode_pose(
                data,
                expected_frame=frames.map_frame_id or None,
                quat_norm_tolerance=lim.quat_norm_tolerance,
            )
        elif kind in (ACTOR_CLOUD, MAP_CLOUD):
            frame = frames.actor_frame_id if kind == ACTOR_CLOUD else frames.map_frame_id
            value = codec.decode_cloud(
                data,
                expected_frame=frame or None,
                max_points=lim.max_cloud_points,
                max_payload_bytes=lim.max_payload_bytes,
                drop_nonfinite=lim.drop_nonfinite_points,
            ).cloud
        else:
            raise ValueError(f"unknown input kind {kind!r}; expected one of {INPUT_KINDS}")
    except InputError as exc:  # a planner type refused the values
        raise DecodeError(str(exc)) from exc
    digest = digest if digest is not None else hashlib.sha256(data).hexdigest()
    return InputEvent(header_stamp_ns(data), kind, value, digest)


def decode_events(
    items: Iterable[tuple[str, bytes | memoryview]], cfg: CommsConfig
) -> DecodedStream:
    """(kind, CDR payload) pairs in any order -> a ``DecodedStream`` (never raises on bad data:
    rejected payloads are counted per kind and reason)."""
    stream = DecodedStream([])
    seen: set[tuple[str, str]] = set()  # (kind, payload digest); the stamp is in the payload
    for kind, payload in items:
        data = bytes(payload)
        ident = (kind, hashlib.sha256(data).hexdigest())
        if ident in seen:  # a re-publication: not decoded again
            stream.repeats += 1
            continue
        try:
            ev = decode_payload(kind, data, cfg, ident[1])
        except DecodeError as exc:
            per = stream.rejected.setdefault(kind, {})
            per[exc.reason] = per.get(exc.reason, 0) + 1
            continue
        seen.add(ident)
        stream.events.append(ev)
    stream.events.sort(key=InputEvent.sort_key)
    return stream


def events_equal(a: Sequence[InputEvent], b: Sequence[InputEvent]) -> bool:
    """Same kinds, stamps and payloads, in the same order."""
    return [(e.kind, e.stamp_ns, e.digest) for e in a] == [
        (e.kind, e.stamp_ns, e.digest) for e in b
    ]


def _match_kind(topic: str, msgtype: str, cfg: CommsConfig) -> str | None:
    rel = topic.strip("/")
    for kind in INPUT_KINDS:
        key = str(getattr(cfg.keys, kind)).strip("/")
        if (rel == key or rel.endswith("/" + key)) and msgtype == KIND_TYPES[kind]:
            return kind
    return None


def select_input_topics(
    connections: Iterable[tuple[str, str]],
    cfg: CommsConfig,
    topics: Mapping[str, str] | None = None,
) -> dict[str, str]:
    """Topic -> input kind for a bag's (topic, msgtype) pairs.

    ``topics`` (kind -> topic) fixes a kind's topic. Otherwise a topic is an input when it is
    the input's key (``/target/pose``) or ends with it (``/drone1/target/pose``) and its type
    matches. When several topics match one kind, ``/<cfg.namespace>/<key>`` (or ``/<key>``
    without a namespace) wins; if that does not decide, ``BagError`` names them.
    """
    fixed = dict(topics or {})
    for kind in fixed:
        if kind not in INPUT_KINDS:
            raise ValueError(f"unknown input kind {kind!r}; expected one of {INPUT_KINDS}")
    candidates: dict[str, set[str]] = {k: set() for k in INPUT_KINDS}
    for topic, msgtype in connections:
        hit = next((k for k, t in fixed.items() if t == topic), None)
        if hit is None:
            hit = _match_kind(topic, msgtype, cfg)
            if hit in fixed:
                hit = None  # that kind's topic is fixed
        if hit is not None:
            candidates[hit].add(topic)
    out: dict[str, str] = {}
    for kind, found in candidates.items():
        if len(found) > 1:
            key = str(getattr(cfg.keys, kind)).strip("/")
            preferred = "/" + (f"{cfg.namespace}/{key}" if cfg.namespace else key)
            if preferred not in found:
                raise BagError(
                    f"topics {sorted(found)} all look like {kind}; choose one (--topic {kind}=TOPIC "
                    "or the [comms] namespace)"
                )
            found = {preferred}
        for topic in found:
            out[topic] = kind
    return out


def read_bag_payloads(
    bag: str | Path, cfg: CommsConfig, topics: Mapping[str, str] | None = None
) -> Iterator[tuple[str, bytes]]:
    """(kind, CDR payload) of every input message in a rosbag2 bag (MCAP or sqlite3), in the
    bag's order; topics chosen by ``select_input_topics``.

    Raises
    ------
    BagError
        The bag cannot be opened, has no input topic, or two topics claim one input.
    """
    check_bag(bag)
    try:
        reader = Reader(Path(bag))
        reader.open()
    except (ReaderError, OSError) as exc:
        raise BagError(f"cannot open bag {bag}: {exc}") from exc
    try:
        kinds = select_input_topics(((c.topic, c.msgtype) for c in reader.connections), cfg, topics)
        for c in reader.connections:
            if c.topic not in kinds:
                log.info("bag topic %s (%s) is not a planner input; skipped", c.topic, c.msgtype)
        conns = [c for c in reader.connections if c.topic in kinds]
        if not conns:
            raise BagError(
                f"bag {bag} has no planner input topic (found {[c.topic for c in reader.connections]})"
            )
        for conn, _t_ns, raw in reader.messages(connections=conns):
            yield kinds[conn.topic], bytes(raw)
    finally:
        reader.close()


def read_bag_events(
    bag: str | Path, cfg: CommsConfig, topics: Mapping[str, str] | None = None
) -> DecodedStream:
    """``decode_events(read_bag_payloads(...))``."""
    return decode_events(read_bag_payloads(bag, cfg, topics), cfg)


class PayloadCapture(Closing):
    """Context manager: raw subscribers on the three input keys keeping every payload.

    ``items()`` returns (kind, payload) in arrival order; ``count(kind)`` how many arrived.
    Callbacks only append under a lock (never raise into zenoh's threads).
    """

    def __init__(self, session: zenoh.Session, cfg: CommsConfig) -> None:
        self._session = session
        self._cfg = cfg
        self._lock = threading.Condition(threading.Lock())
        self._items: list[tuple[str, bytes]] = []
        self._subs: list[Any] = []

    def __enter__(self) -> PayloadCapture:
        for kind in INPUT_KINDS:
            self._subs.append(
                self._session.declare_subscriber(self._cfg.key(kind), self._callback(kind))
            )
        return self

    def close(self) -> None:
        undeclare_all(self._subs)
        self._subs.clear()

    def _callback(self, kind: str) -> Callable[[zenoh.Sample], None]:
        def cb(sample: zenoh.Sample) -> None:
            try:
                if sample.kind == zenoh.SampleKind.PUT:
                    data = sample.payload.to_bytes()
                    with self._lock:
                        self._items.append((kind, data))
                        self._lock.notify_all()
            except Exception:  # never raise into zenoh's thread
                log.exception("capturing %s failed", kind)

        return cb

    def items(self) -> list[tuple[str, bytes]]:
        with self._lock:
            return list(self._items)

    def count(self, kind: str) -> int:
        with self._lock:
            return sum(1 for k, _ in self._items if k == kind)

    def wait_for(self, predicate: Callable[[PayloadCapture], bool], timeout_s: float) -> bool:
        """Block until ``predicate(self)`` holds or ``timeout_s`` passes."""
        deadline = time.monotonic() + timeout_s
        while not predicate(self):
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return False
            with self._lock:
                self._lock.wait(min(remaining, 0.1))
        return True
