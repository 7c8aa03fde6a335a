"""Inputs over zenoh: the latest-value store, its subscriber, and a publisher for them.

Data flow: zenoh thread -> ``InputSubscriber`` callback -> ``InputStore.offer_*`` (decode,
validate, store under a lock; never raises, never blocks on anything but the store's lock)
-> the service reads ``pose_history()``, ``map_cloud()``, ``actor_cloud()``.

Late joiners: ``InputPublisher`` answers queries on the cloud keys with the latest cloud it
published, and ``InputSubscriber`` queries those keys once on entry, so a service started
after the world still gets the map without waiting for the next periodic re-publication.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import zenoh

from ..planner.cloud import RgbCloud
from ..planner.errors import InputError
from ..planner.geometry import StampedPose
from . import codec
from .config import CommsConfig
from .errors import DecodeError, StampError
from .session import Closing, undeclare_all

log = logging.getLogger(__name__)

Clock = Callable[[], float]

POSE, ACTOR_CLOUD, MAP_CLOUD = "target_pose", "target_cloud", "map_cloud"
INPUT_KINDS = (POSE, ACTOR_CLOUD, MAP_CLOUD)


@dataclass
class _KeyStats:
    accepted: int = 0
    rejected: dict[str, int] = field(default_factory=dict)
    unchanged: int = 0
    last_received_s: float | None = None
    last_logged_s: dict[str, float] = field(default_factory=dict)
    suppressed: dict[str, int] = field(default_factory=dict)


class InputStore:
    """Lock-protected latest-value store for the planner's inputs.

    Parameters
    ----------
    cfg : CommsConfig
        Limits, expected frames, history length and the (namespaced) keys used in counters.
    clock : callable returning seconds, default ``time.monotonic``
        Receive times (``last_pose_received_s``) and rate-limited logging.
    stamp_clock : callable returning seconds, default ``time.time``
        The clock of the message stamps (ROS stamps are UNIX time); a stamp later than
        ``stamp_clock() + limits.future_stamp_tolerance_s`` is rejected. Use the sim clock in
        simulation; ``future_stamp_tolerance_s = inf`` disables the check.
    """

    def __init__(
        self,
        cfg: CommsConfig | None = None,
        *,
        clock: Clock = time.monotonic,
        stamp_clock: Clock = time.time,
    ) -> None:
        self._cfg = cfg or CommsConfig()
        self._clock = clock
        self._stamp_clock = stamp_clock
        self._lock = threading.Condition(threading.Lock())
        lim = self._cfg.limits
        self._history: deque[StampedPose] = deque(maxlen=lim.pose_history_length)
        self._old_in_a_row = 0
        self._clouds: dict[str, tuple[int, float, RgbCloud] | None] = {
            ACTOR_CLOUD: None,
            MAP_CLOUD: None,
        }
        self._version = 0
        self._stats = {k: _KeyStats() for k in INPUT_KINDS}
        self._keys = {k: self._cfg.key(k) for k in INPUT_KINDS}

    # ------------------------------------------------------------------ readers

    def pose_history(self) -> list[StampedPose]:
        """Accepted poses, oldest first, at most ``pose_history_length`` and within
        ``pose_history_max_age_s`` of the latest stamp."""
        with self._lock:
            if not self._history:
                return []
            newest = self._history[-1].stamp_s
            horizon = newest - self._cfg.limits.pose_history_max_age_s
            return [p for p in self._history if p.stamp_s >= horizon]

    def latest_pose(self) -> StampedPose | None:
        with self._lock:
            return self._history[-1] if self._history else None

    def map_cloud(self) -> tuple[int, RgbCloud] | None:
        """(version, cloud) of the latest accepted map P_b (ENU map frame), or None.
        The version increases with every accepted cloud (map or actor)."""
        return self._cloud(MAP_CLOUD)

    def actor_cloud(self) -> tuple[int, RgbCloud] | None:
        """(version, cloud) of the latest accepted actor cloud P_a (actor body frame)."""
        return self._cloud(ACTOR_CLOUD)

    def _cloud(self, kind: str) -> tuple[int, RgbCloud] | None:
        with self._lock:
            entry = self._clouds[kind]
            return None if entry is None else (entry[0], entry[2])

    @property
    def last_pose_received_s(self) -> float | None:
        """``clock()`` time at which the latest pose was accepted (None before any)."""
        with self._lock:
            return self._stats[POSE].last_received_s

    def last_received_s(self, kind: str) -> float | None:
        """``clock()`` time of the latest accepted message of ``kind`` (see INPUT_KINDS)."""
        with self._lock:
            return self._stats[kind].last_received_s

    def counters(self) -> dict[str, dict[str, Any]]:
        """Per key: accepted, rejected (per reason), rejected_total, unchanged (a cloud
        re-published with the same stamp) and last_received_s."""
        with self._lock:
            return {
                self._keys[k]: {
                    "accepted": s.accepted,
                    "rejected": dict(s.rejected),
                    "rejected_total": sum(s.rejected.values()),
                    "unchanged": s.unchanged,
                    "last_received_s": s.last_received_s,
                }
                for k, s in self._stats.items()
            }

    def wait_until(self, predicate: Callable[[InputStore], bool], timeout_s: float) -> bool:
        """Block until ``predicate(store)`` holds (re-checked on every accepted or rejected
        input) or ``timeout_s`` passes; returns the predicate's last value. For tests/tools."""
        deadline = time.monotonic() + timeout_s
        while True:
            if predicate(self):
                return True
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return False
            with self._lock:
                self._lock.wait(min(remaining, 0.1))

    # ------------------------------------------------------------------ writers

    def offer_pose(self, payload: bytes | memoryview) -> bool:
        """Decode, validate and store a PoseStamped payload. Never raises; False if rejected."""
        lim, frames = self._cfg.limits, self._cfg.frames
        try:
            pose = codec.decode_pose(
                payload,
                expected_frame=frames.map_frame_id or None,
                quat_norm_tolerance=lim.quat_norm_tolerance,
            )
        except DecodeError as exc:
            self._reject(POSE, exc)
            return False
        except InputError as exc:  # a planner type refused the values
            self._reject(POSE, DecodeError(str(exc)))
            return False
        return self.put_pose(pose)

    def put_pose(self, pose: StampedPose) -> bool:
        """Store an already-decoded pose after the stamp checks. Never raises."""
        lim = self._cfg.limits
        future = pose.stamp_s - self._stamp_clock()
        if future > lim.future_stamp_tolerance_s:
            self._reject(
                POSE, StampError(f"pose stamp is {future:.3f} s in the future", "stamp_future")
            )
            return False
        with self._lock:
            if self._history and pose.stamp_s <= self._history[-1].stamp_s:
                self._old_in_a_row += 1
                if self._old_in_a_row < lim.out_of_order_reset_count:
                    latest = self._history[-1].stamp_s
                    err = StampError(
                        f"pose stamp {pose.stamp_s:.6f} is not newer than the latest {latest:.6f}",
                        "stamp_order",
                    )
                    self._reject_locked(POSE, err)
                    return False
                log.warning(
                    "%s: %d consecutive poses older than the latest; assuming the source restarted and "
                    "clearing the pose history",
                    self._keys[POSE],
                    self._old_in_a_row,
                )
                self._history.clear()
            self._old_in_a_row = 0
            self._history.append(pose)
            self._accept_locked(POSE)
        return True

    def offer_actor_cloud(self, payload: bytes | memoryview) -> bool:
        """Decode, validate and store an actor-cloud PointCloud2 (actor body frame)."""
        return self._offer_cloud(ACTOR_CLOUD, payload, self._cfg.frames.actor_frame_id)

    def offer_map_cloud(self, payload: bytes | memoryview) -> bool:
        """Decode, validate and store a map PointCloud2 (map frame); replaces the map atomically."""
        return self._offer_cloud(MAP_CLOUD, payload, self._cfg.frames.map_frame_id)

    def offer(self, kind: str, payload: bytes | memoryview) -> bool:
        """Dispatch on ``kind`` (one of INPUT_KINDS)."""
        if kind == POSE:
            return self.offer_pose(payload)
        return self._offer_cloud(
            kind,
            payload,
            self._cfg.frames.actor_frame_id
            if kind == ACTOR_CLOUD
            else self._cfg.frames.map_frame_id,
        )

    def _offer_cloud(self, kind: str, payload: bytes | memoryview, frame: str) -> bool:
        lim = self._cfg.limits
        try:
            decoded = codec.decode_cloud(
                payload,
                expected_frame=frame or None,
                max_points=lim.max_cloud_points,
                max_payload_bytes=lim.max_payload_bytes,
                drop_nonfinite=lim.drop_nonfinite_points,
            )
        except DecodeError as exc:
            self._reject(kind, exc)
            return False
        except InputError as exc:  # a planner type refused the values
            self._reject(kind, DecodeError(str(exc)))
            return False
        return self.put_cloud(kind, decoded.cloud, decoded.stamp_s)

    def put_cloud(self, kind: str, cloud: RgbCloud, stamp_s: float) -> bool:
        """Store a decoded cloud of ``kind`` after the stamp checks. Never raises.

        A cloud with the same stamp as the stored one is a re-publication: counted as
        ``unchanged`` and not stored again (the version does not move)."""
        future = stamp_s - self._stamp_clock()
        if future > self._cfg.limits.future_stamp_tolerance_s:
            self._reject(
                kind, StampError(f"cloud stamp is {future:.3f} s in the future", "stamp_future")
            )
            return False
        with self._lock:
            entry = self._clouds[kind]
            if entry is not None and stamp_s <= entry[1]:
                if stamp_s == entry[1]:
                    self._stats[kind].unchanged += 1
                    self._stats[kind].last_received_s = self._clock()
                    return True
                err = StampError(
                    f"cloud stamp {stamp_s:.6f} is older than the stored {entry[1]:.6f}",
                    "stamp_order",
                )
                self._reject_locked(kind, err)
                return False
            self._version += 1
            self._clouds[kind] = (self._version, stamp_s, cloud)
            self._accept_locked(kind)
        return True

    def reset_stamps(self) -> None:
        """Forget the pose history and the cloud stamps (e.g. when a replay loops)."""
        with self._lock:
            self._history.clear()
            self._old_in_a_row = 0
            for kind, entry in self._clouds.items():
                if entry is not None:
                    self._clouds[kind] = (entry[0], float("-inf"), entry[2])

    # ------------------------------------------------------------------ bookkeeping

    def _accept_locked(self, kind: str) -> None:
        st = self._stats[kind]
        st.accepted += 1
        st.last_received_s = self._clock()
        self._lock.notify_all()

    def _reject(self, kind: str, exc: DecodeError) -> None:
        with self._lock:
            self._reject_locked(kind, exc)

    def _reject_locked(self, kind: str, exc: DecodeError) -> None:
        st = self._stats[kind]
        reason = exc.reason
        st.rejected[reason] = st.rejected.get(reason, 0) + 1
        now = self._clock()
        last = st.last_logged_s.get(reason)
        if last is None or now - last >= self._cfg.limits.reject_log_interval_s:
            extra = st.suppressed.pop(reason, 0)
            more = f" ({extra} more since the last report)" if extra else ""
            log.warning("rejected %s input [%s]: %s%s", self._keys[kind], reason, exc, more)
            st.last_logged_s[reason] = now
        else:
            st.suppressed[reason] = st.suppressed.get(reason, 0) + 1
        self._lock.notify_all()


class InputSubscriber(Closing):
    """Context manager subscribing the three input keys into an ``InputStore``.

    Callbacks run on zenoh's threads and only decode + store; any unexpected exception is
    logged there, never propagated. On entry it also queries the cloud keys once so a late
    joiner gets the latest map and actor cloud from a publisher's queryable.
    """

    def __init__(
        self,
        session: zenoh.Session,
        cfg: CommsConfig,
        store: InputStore,
        *,
        query_latest: bool = True,
    ) -> None:
        self._session = session
        self._cfg = cfg
        self._store = store
        self._query_latest = query_latest
        self._subs: list[Any] = []

    def __enter__(self) -> InputSubscriber:
        for kind in INPUT_KINDS:
            self._subs.append(
                self._session.declare_subscriber(self._cfg.key(kind), self._make_callback(kind))
            )
        if self._query_latest:
            for kind in (MAP_CLOUD, ACTOR_CLOUD):
                self._session.get(self._cfg.key(kind), self._make_reply_callback(kind), timeout=5.0)
        return self

    def close(self) -> None:
        undeclare_all(self._subs)
        self._subs.clear()

    def _make_callback(self, kind: str) -> Callable[[zenoh.Sample], None]:
        store = self._store

        def on_sample(sample: zenoh.Sample) -> None:
            try:
                if sample.kind == zenoh.SampleKind.PUT:
                    store.offer(kind, sample.payload.to_bytes())
            except Exception:  # never raise into zenoh's thread
                log.exception("unexpected error handling %s", kind)

        return on_sample

    def _make_reply_callback(self, kind: str) -> Callable[[zenoh.Reply], None]:
        store = self._store

        def on_reply(reply: zenoh.Reply) -> None:
            try:
                sample = reply.ok
                if sample is not None:
                    store.offer(kind, sample.payload.to_bytes())
            except Exception:  # never raise into zenoh's thread
                log.exception("unexpected error handling a %s reply", kind)

        return on_reply


class InputPublisher(Closing):
    """Publishes the planner inputs (used by ``darhp sim world``, replay tools and tests).

    Poses go out with congestion control DROP (the latest matters); clouds with BLOCK so a
    3 MB map is never silently dropped. The latest cloud of each key is kept and served to
    queries (late joiners). Use as a context manager or call ``close()``.
    """

    def __init__(
        self, session: zenoh.Session, cfg: CommsConfig, *, serve_latest: bool = True
    ) -> None:
        self._session = session
        self._cfg = cfg
        cdr = zenoh.Encoding.APPLICATION_CDR
        self._pose_pub = session.declare_publisher(
            cfg.key(POSE), encoding=cdr, congestion_control=zenoh.CongestionControl.DROP
        )
        self._cloud_pubs = {
            kind: session.declare_publisher(
                cfg.key(kind),
                encoding=cdr,
                congestion_control=zenoh.CongestionControl.BLOCK,
                reliability=zenoh.Reliability.RELIABLE,
            )
            for kind in (ACTOR_CLOUD, MAP_CLOUD)
        }
        self._latest: dict[str, bytes] = {}
        self._latest_lock = threading.Lock()
        self._queryables: list[Any] = []
        if serve_latest:
            for kind in (ACTOR_CLOUD, MAP_CLOUD):
                self._queryables.append(
                    session.declare_queryable(cfg.key(kind), self._make_query_callback(kind))
                )

    def publish_pose(self, pose: StampedPose) -> bytes:
        """Publish an actor pose (ENU map frame). Returns the CDR payload sent."""
        payload = codec.encode_pose(pose, self._cfg.frames.map_frame_id)
        self._pose_pub.put(payload)
        return payload

    def publish_actor_cloud(self, cloud: RgbCloud, stamp_s: float) -> bytes:
        """Publish the actor appearance cloud P_a (actor body frame)."""
        return self.publish_cloud_payload(
            ACTOR_CLOUD, codec.encode_cloud(cloud, stamp_s, self._cfg.frames.actor_frame_id)
        )

    def publish_map(self, cloud: RgbCloud, stamp_s: float) -> bytes:
        """Publish the background map P_b (ENU map frame)."""
        return self.publish_cloud_payload(
            MAP_CLOUD, codec.encode_cloud(cloud, stamp_s, self._cfg.frames.map_frame_id)
        )

    def publish_cloud_payload(self, kind: str, payload: bytes) -> bytes:
        """Publish already-encoded PointCloud2 bytes on ``kind``'s key and serve them to queries."""
        with self._latest_lock:
            self._latest[kind] = payload
        self._cloud_pubs[kind].put(payload)
        return payload

    def republish_clouds(self) -> None:
        """Publish the latest clouds again (for subscribers that cannot query)."""
        with self._latest_lock:
            latest = dict(self._latest)
        for kind, payload in latest.items():
            self._cloud_pubs[kind].put(payload)

    def _make_query_callback(self, kind: str) -> Callable[[zenoh.Query], None]:
        key = self._cfg.key(kind)

        def on_query(query: zenoh.Query) -> None:
            try:
                with self._latest_lock:
                    payload = self._latest.get(kind)
                if payload is not None:
                    query.reply(key, payload, encoding=zenoh.Encoding.APPLICATION_CDR)
            except Exception:  # never raise into zenoh's thread
                log.exception("unexpected error answering a query on %s", key)

        return on_query

    def close(self) -> None:
        undeclare_all([*self._queryables, self._pose_pub, *self._cloud_pubs.values()])
        self._queryables.clear()
