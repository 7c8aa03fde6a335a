"""Inputs over zenoh: the latest-value store, its receive path, and a publisher for them.

Data flow: zenoh thread -> ``InputSubscriber`` callback, which only hands the payload to an
``InputReceiver`` -> two worker threads (one for poses, one for clouds) -> ``InputStore.offer_*``
(decode, validate, store under a lock; never raises) -> the service reads
``pose_history()``, ``map_cloud()``, ``actor_cloud()``.

Poses never wait behind clouds: they have their own queue and thread, and zenoh's thread is
never held by a decode. Each cloud key keeps only its latest undecoded payload (an older one
still waiting is *superseded*) and is decoded at most once per
``limits.cloud_min_interval_s``, so memory and CPU stay bounded whatever a publisher sends. A
cloud re-published unchanged (same bytes after the stamp) is recognised by its digest before
decoding. Actor clouds are reduced to the planner's actor voxel before storage (the planner
would reduce them identically, ``planner.render.prepare_actor``).

Late joiners: ``InputPublisher`` answers queries on the cloud keys with the latest cloud it
published, and ``InputSubscriber`` queries those keys once on entry, so a service started
after the world still gets the map without waiting for the next periodic re-publication.
"""

from __future__ import annotations

import hashlib
import logging
import math
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np
import zenoh

from ..planner.cloud import RgbCloud
from ..planner.errors import InputError
from ..planner.geometry import StampedPose
from ..util.ratelog import RateLimitedLog
from . import codec
from .config import CommsConfig
from .errors import DecodeError, StampError
from .session import Closing, undeclare_all

log = logging.getLogger(__name__)

Clock = Callable[[], float]

POSE, ACTOR_CLOUD, MAP_CLOUD = "target_pose", "target_cloud", "map_cloud"
INPUT_KINDS = (POSE, ACTOR_CLOUD, MAP_CLOUD)
CLOUD_KINDS = (ACTOR_CLOUD, MAP_CLOUD)
# A PointCloud2's stamp sits at bytes 4..12 (after the 4-byte encapsulation header): the
# digest of what follows identifies the cloud's content (frame, layout, points).
_STAMP_END = 12


def content_digest(payload: bytes | memoryview) -> bytes:
    """Digest of a header-first CDR payload without its stamp (what makes two clouds the same)."""
    return hashlib.blake2b(memoryview(payload)[_STAMP_END:], digest_size=16).digest()


def _array_digest(cloud: RgbCloud) -> bytes:
    h = hashlib.blake2b(digest_size=16)
    h.update(cloud.xyz.tobytes())
    h.update(cloud.rgb.tobytes())
    return h.digest()


class StoredCloud(NamedTuple):
    """A stored cloud: ``version`` (increases with every accepted cloud), header stamp,
    the cloud, its content digest, the points received (before any reduction), and how it
    came in (``"first"``, ``"newer"``: a newer stamp, ``"reclaimed"``: an older cloud that
    kept arriving while the stored one was not re-published)."""

    version: int
    stamp_s: float
    cloud: RgbCloud
    digest: bytes
    received_points: int
    taken: str


@dataclass
class _KeyStats:
    received: int = 0  # every payload handed over (offered, superseded or dropped)
    accepted: int = 0
    rejected: dict[str, int] = field(default_factory=dict)
    unchanged: int = 0
    superseded: int = 0  # a cloud replaced by a newer payload before it was decoded
    dropped: int = 0  # a pose dropped because the pose queue was full
    resets: int = 0  # pose history resets (a restarted source) / cloud reclaims
    last_received_s: float | None = None


@dataclass
class _PoseRun:
    """Consecutive poses that did not fit the history but fit each other."""

    poses: list[StampedPose] = field(default_factory=list)
    first_received_s: float = 0.0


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
    actor_voxel_m : float
        Actor clouds are voxel-downsampled to this before storage (0 keeps them); give the
        planner's ``render.actor_voxel_m``, the reduction it would apply itself.

    Pose plausibility: every coordinate within ``limits.max_position_abs_m``; once regions
    are known (``set_pose_regions`` from the service's geofence, plus the stored map's
    bounding box) inside one of them grown by ``limits.pose_reach_m``; and no faster than
    ``limits.max_pose_speed_m_s`` from the newest accepted pose.
    """

    def __init__(
        self,
        cfg: CommsConfig | None = None,
        *,
        clock: Clock = time.monotonic,
        stamp_clock: Clock = time.time,
        actor_voxel_m: float = 0.0,
    ) -> None:
        self._cfg = cfg or CommsConfig()
        self._clock = clock
        self._stamp_clock = stamp_clock
        self._actor_voxel_m = float(actor_voxel_m)
        self._lock = threading.Condition(threading.Lock())
        lim = self._cfg.limits
        self._history: deque[StampedPose] = deque(maxlen=lim.pose_history_length)
        self._run = _PoseRun()
        self._clouds: dict[str, StoredCloud | None] = {k: None for k in CLOUD_KINDS}
        self._reclaim: dict[str, dict[bytes, int]] = {k: {} for k in CLOUD_KINDS}
        self._regions: list[tuple[np.ndarray, np.ndarray]] = []
        self._map_region: tuple[np.ndarray, np.ndarray] | None = None
        self._version = 0
        self._stats = {k: _KeyStats() for k in INPUT_KINDS}
        self._keys = {k: self._cfg.key(k) for k in INPUT_KINDS}
        self._rlog = RateLimitedLog(log, lim.reject_log_interval_s, clock=clock)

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
        e = self.cloud_entry(MAP_CLOUD)
        return None if e is None else (e.version, e.cloud)

    def actor_cloud(self) -> tuple[int, RgbCloud] | None:
        """(version, cloud) of the latest accepted actor cloud P_a (actor body frame)."""
        e = self.cloud_entry(ACTOR_CLOUD)
        return None if e is None else (e.version, e.cloud)

    def cloud_entry(self, kind: str) -> StoredCloud | None:
        """The stored cloud of ``kind`` (``MAP_CLOUD`` or ``ACTOR_CLOUD``) with its stamp,
        digest and how it was taken, or None."""
        with self._lock:
            return self._clouds[kind]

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
        """Per key: received (every payload handed over), accepted, rejected (per reason),
        rejected_total, unchanged (a cloud re-published with the same content), superseded
        (a cloud replaced by a newer one before decoding), dropped (pose queue full),
        resets (pose history resets, cloud reclaims) and last_received_s. Every received
        payload ends in exactly one of accepted, rejected, unchanged, superseded, dropped."""
        with self._lock:
            return {
                self._keys[k]: {
                    "received": s.received,
                    "accepted": s.accepted,
                    "rejected": dict(s.rejected),
                    "rejected_total": sum(s.rejected.values()),
                    "unchanged": s.unchanged,
                    "superseded": s.superseded,
                    "dropped": s.dropped,
                    "resets": s.resets,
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

    # ------------------------------------------------------------------ plausibility

    def set_pose_regions(self, boxes: Sequence[tuple[np.ndarray, np.ndarray]]) -> None:
        """Where the actor can plausibly be: axis-aligned ENU boxes (lo (3,), hi (3,)), e.g.
        the geofence's; each is grown by ``limits.pose_reach_m``. The stored map's bounding
        box is added by the store itself. Replaces earlier boxes."""
        reach = self._cfg.limits.pose_reach_m
        grown = []
        for lo, hi in boxes:
            lo_a = np.asarray(lo, dtype=np.float64).reshape(3) - reach
            hi_a = np.asarray(hi, dtype=np.float64).reshape(3) + reach
            if not (
                np.all(np.isfinite(lo_a)) and np.all(np.isfinite(hi_a)) and np.all(lo_a <= hi_a)
            ):
                raise ValueError(f"pose region ({lo}, {hi}) is not a finite box")
            grown.append((lo_a, hi_a))
        with self._lock:
            self._regions = grown

    def _implausible_locked(self, pose: StampedPose) -> StampError | None:
        lim = self._cfg.limits
        p = np.asarray(pose.pose.p_enu_m, dtype=np.float64)
        if float(np.max(np.abs(p))) > lim.max_position_abs_m:
            return StampError(
                f"pose position {np.round(p, 3).tolist()} is beyond max_position_abs_m "
                f"{lim.max_position_abs_m:g} m",
                "implausible_position",
            )
        boxes = list(self._regions)
        if self._map_region is not None:
            boxes.append(self._map_region)
        if boxes and not any(bool(np.all(p >= lo) and np.all(p <= hi)) for lo, hi in boxes):
            return StampError(
                f"pose position {np.round(p, 3).tolist()} is more than pose_reach_m "
                f"{lim.pose_reach_m:g} m outside the geofence and the map",
                "implausible_position",
            )
        return None

    def _too_fast(self, a: StampedPose, b: StampedPose) -> float | None:
        """The speed from ``a`` to the later ``b`` if it exceeds the limit, else None."""
        dt = b.stamp_s - a.stamp_s
        d = float(np.linalg.norm(np.asarray(b.pose.p_enu_m) - np.asarray(a.pose.p_enu_m)))
        if dt <= 0:
            return math.inf if d > 0 else None
        v = d / dt
        return v if v > self._cfg.limits.max_pose_speed_m_s else None

    # ------------------------------------------------------------------ writers

    def offer_pose(self, payload: bytes | memoryview) -> bool:
        """Decode, validate and store a PoseStamped payload. Never raises; False if rejected."""
        self._note_received(POSE)
        return self._offer_pose(payload)

    def _offer_pose(self, payload: bytes | memoryview) -> bool:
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
        return self._put_pose(pose)

    def put_pose(self, pose: StampedPose) -> bool:
        """Store an already-decoded pose after the stamp and plausibility checks. Never raises."""
        self._note_received(POSE)
        return self._put_pose(pose)

    def _put_pose(self, pose: StampedPose) -> bool:
        lim = self._cfg.limits
        future = pose.stamp_s - self._stamp_clock()
        if future > lim.future_stamp_tolerance_s:
            self._reject(
                POSE, StampError(f"pose stamp is {future:.3f} s in the future", "stamp_future")
            )
            return False
        with self._lock:
            bad = self._implausible_locked(pose)
            if bad is not None:
                self._reject_locked(POSE, bad)
                return False
            if self._history:
                latest = self._history[-1]
                err: StampError | None = None
                if pose.stamp_s <= latest.stamp_s:
                    err = StampError(
                        f"pose stamp {pose.stamp_s:.6f} is not newer than the latest "
                        f"{latest.stamp_s:.6f}",
                        "stamp_order",
                    )
                else:
                    v = self._too_fast(latest, pose)
                    if v is not None:
                        err = StampError(
                            f"pose moved at {v:.1f} m/s from the latest one (max_pose_speed_m_s "
                            f"{lim.max_pose_speed_m_s:g})",
                            "implausible_speed",
                        )
                if err is not None:
                    self._reject_locked(POSE, err)
                    if self._extend_run_locked(pose, err.reason):
                        return True
                    return False
            self._run = _PoseRun()
            self._history.append(pose)
            self._accept_locked(POSE)
        return True

    def _extend_run_locked(self, pose: StampedPose, reason: str) -> bool:
        """Track poses that do not fit the history but fit each other (a restarted or
        relocated source). True if this pose completed such a run: the history was reset
        to the run (the pose is then counted as accepted, the earlier ones stay rejected)."""
        lim = self._cfg.limits
        run, now = self._run, self._clock()
        if run.poses and (
            pose.stamp_s <= run.poses[-1].stamp_s or self._too_fast(run.poses[-1], pose) is not None
        ):
            run = self._run = _PoseRun()
        if not run.poses:
            run.first_received_s = now
        run.poses.append(pose)
        if len(run.poses) > lim.out_of_order_reset_count:
            del run.poses[0]
        if (
            len(run.poses) < lim.out_of_order_reset_count
            or now - run.first_received_s < lim.history_reset_min_s
        ):
            return False
        st = self._stats[POSE]
        # undo this pose's rejection (counted under ``reason``): it completes the reset
        st.rejected[reason] -= 1
        if st.rejected[reason] == 0:
            del st.rejected[reason]
        st.resets += 1
        self._rlog.warning(
            f"{POSE}:reset",
            "%s: %d consistent poses over %.1f s did not fit the history (older stamps or a "
            "jump); assuming the source restarted and resetting the pose history",
            self._keys[POSE],
            len(run.poses),
            now - run.first_received_s,
        )
        self._history.clear()
        self._history.extend(run.poses)
        self._run = _PoseRun()
        self._accept_locked(POSE)
        return True

    def offer_actor_cloud(self, payload: bytes | memoryview) -> bool:
        """Decode, validate and store an actor-cloud PointCloud2 (actor body frame)."""
        return self.offer(ACTOR_CLOUD, payload)

    def offer_map_cloud(self, payload: bytes | memoryview) -> bool:
        """Decode, validate and store a map PointCloud2 (map frame); replaces the map atomically."""
        return self.offer(MAP_CLOUD, payload)

    def offer(self, kind: str, payload: bytes | memoryview) -> bool:
        """Dispatch on ``kind`` (one of INPUT_KINDS)."""
        if kind == POSE:
            return self.offer_pose(payload)
        self._note_received(kind)
        return self.offer_received(kind, payload)

    def offer_received(self, kind: str, payload: bytes | memoryview) -> bool:
        """``offer`` for a payload already counted as received (``note_received``)."""
        frame = (
            self._cfg.frames.actor_frame_id
            if kind == ACTOR_CLOUD
            else self._cfg.frames.map_frame_id
        )
        try:
            return (
                self._offer_pose(payload)
                if kind == POSE
                else self._offer_cloud(kind, payload, frame)
            )
        except Exception as exc:  # every received payload ends counted, even on a bug
            self._reject(
                kind, DecodeError(f"internal error: {type(exc).__name__}: {exc}", "internal")
            )
            raise

    def _offer_cloud(self, kind: str, payload: bytes | memoryview, frame: str) -> bool:
        lim = self._cfg.limits
        digest = content_digest(payload) if len(payload) > _STAMP_END else b""
        with self._lock:
            entry = self._clouds[kind]
            if entry is not None and digest == entry.digest:
                self._unchanged_locked(kind)
                return True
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
        return self._put_cloud(kind, decoded.cloud, decoded.stamp_s, digest)

    def put_cloud(
        self, kind: str, cloud: RgbCloud, stamp_s: float, digest: bytes | None = None
    ) -> bool:
        """Store a decoded cloud of ``kind`` after the stamp checks. Never raises.

        Which cloud is kept (the rule for maps and actor clouds alike):

        - the same content (digest) as the stored cloud is a re-publication: counted as
          ``unchanged``, the version does not move;
        - a different cloud with a newer stamp replaces the stored one (``taken = "newer"``);
        - a different cloud with an older or equal stamp is rejected (``stamp_order``), but
          once the same cloud has arrived ``limits.cloud_reclaim_count`` times while the
          stored one was not re-published, it replaces it (``"reclaimed"``): a source that
          keeps re-publishing its map gets it back after someone else's newer cloud.
        """
        self._note_received(kind)
        return self._put_cloud(kind, cloud, stamp_s, digest)

    def _put_cloud(self, kind: str, cloud: RgbCloud, stamp_s: float, digest: bytes | None) -> bool:
        lim = self._cfg.limits
        future = stamp_s - self._stamp_clock()
        if future > lim.future_stamp_tolerance_s:
            self._reject(
                kind, StampError(f"cloud stamp is {future:.3f} s in the future", "stamp_future")
            )
            return False
        if digest is None or not digest:
            digest = _array_digest(cloud)
        with self._lock:
            entry = self._clouds[kind]
            taken = "first"
            if entry is not None:
                if digest == entry.digest:
                    self._unchanged_locked(kind)
                    return True
                taken = "newer"
                if stamp_s <= entry.stamp_s:
                    seen = self._reclaim[kind]
                    seen[digest] = seen.get(digest, 0) + 1
                    if len(seen) > 8:  # bounded: forget the oldest candidate
                        del seen[next(iter(seen))]
                    if seen[digest] < lim.cloud_reclaim_count:
                        err = StampError(
                            f"cloud stamp {stamp_s:.6f} is older than the stored {entry.stamp_s:.6f} "
                            f"(receipt {seen[digest]} of {lim.cloud_reclaim_count} to take it back)",
                            "stamp_order",
                        )
                        self._reject_locked(kind, err)
                        return False
                    taken = "reclaimed"
                    self._stats[kind].resets += 1
        # reduce and measure outside the lock (seconds for millions of points)
        received_points = len(cloud)
        if kind == ACTOR_CLOUD and self._actor_voxel_m > 0:
            from ..planner.render import voxel_downsample

            try:
                cloud = voxel_downsample(cloud, self._actor_voxel_m)
            except InputError as exc:
                self._reject(
                    kind, DecodeError(f"actor cloud cannot be reduced: {exc}", "cloud_size")
                )
                return False
        region = None
        if kind == MAP_CLOUD:
            lo, hi = (
                cloud.xyz.min(axis=0).astype(np.float64),
                cloud.xyz.max(axis=0).astype(np.float64),
            )
            reach = lim.pose_reach_m
            region = (lo - reach, hi + reach)
        with self._lock:
            self._version += 1
            self._clouds[kind] = StoredCloud(
                self._version, stamp_s, cloud, digest, received_points, taken
            )
            self._reclaim[kind].clear()
            if region is not None:
                self._map_region = region
            self._accept_locked(kind)
        if taken == "reclaimed":
            self._rlog.warning(
                f"{kind}:reclaimed",
                "%s: a cloud older than the stored one (stamp %.3f) arrived %d times while the "
                "stored one was not re-published: taking it back",
                self._keys[kind],
                stamp_s,
                lim.cloud_reclaim_count,
            )
        return True

    def reset_stamps(self) -> None:
        """Forget the pose history and the cloud stamps (e.g. when a replay loops)."""
        with self._lock:
            self._history.clear()
            self._run = _PoseRun()
            for kind, entry in self._clouds.items():
                if entry is not None:
                    self._clouds[kind] = entry._replace(stamp_s=float("-inf"))

    # ------------------------------------------------------------------ bookkeeping

    def _note_received(self, kind: str) -> None:
        with self._lock:
            self._stats[kind].received += 1

    def note_received(self, kind: str) -> None:
        """Count a payload handed over to a receive path (it ends offered or dropped)."""
        self._note_received(kind)

    def reject_received(self, kind: str, exc: DecodeError) -> None:
        """Count a received payload the receive path rejected before offering it."""
        self._reject(kind, exc)

    def note_dropped(self, kind: str, *, superseded: bool) -> None:
        """Count a received payload the receive path dropped before offering it (a cloud
        superseded by a newer one, or a pose beyond the queue)."""
        with self._lock:
            st = self._stats[kind]
            if superseded:
                st.superseded += 1
            else:
                st.dropped += 1
            self._lock.notify_all()
        if not superseded:
            self._rlog.warning(
                f"{kind}:dropped",
                "%s: receive queue full, dropping the oldest input",
                self._keys[kind],
            )

    def _unchanged_locked(self, kind: str) -> None:
        st = self._stats[kind]
        st.unchanged += 1
        st.last_received_s = self._clock()
        self._reclaim[kind].clear()  # the stored cloud's source is alive
        self._lock.notify_all()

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
        self._rlog.warning(
            f"{kind}:{reason}", "rejected %s input [%s]: %s", self._keys[kind], reason, exc
        )
        self._lock.notify_all()


class InputReceiver:
    """The receive path between zenoh's threads and an ``InputStore``.

    ``submit(kind, payload)`` is all a zenoh callback does: poses go to a bounded FIFO
    (``limits.pose_queue_length``; beyond it the oldest is dropped and counted), each cloud
    key to a one-payload slot (a payload still waiting is superseded and counted). Two
    daemon threads decode and store: one for poses, one for clouds, so a cloud being decoded
    never delays a pose. Each cloud key is decoded at most once per
    ``limits.cloud_min_interval_s``. Payloads may be ``bytes`` or ``zenoh.ZBytes`` (copied
    to bytes in the worker, not in zenoh's thread).
    """

    def __init__(self, store: InputStore, cfg: CommsConfig) -> None:
        self._store = store
        lim = cfg.limits
        self._interval_s = lim.cloud_min_interval_s
        self._max_poses = lim.pose_queue_length
        self._max_bytes = {
            POSE: codec.MAX_POSE_BYTES,
            ACTOR_CLOUD: lim.max_payload_bytes,
            MAP_CLOUD: lim.max_payload_bytes,
        }
        self._cond = threading.Condition(threading.Lock())
        self._poses: deque[Any] = deque()
        self._clouds: dict[str, Any] = {}
        self._next_s: dict[str, float] = {k: 0.0 for k in CLOUD_KINDS}
        self._busy = 0
        self._closed = False
        self._rlog = RateLimitedLog(log, lim.reject_log_interval_s)
        self._threads = [
            threading.Thread(target=self._pose_loop, name="inputs-pose", daemon=True),
            threading.Thread(target=self._cloud_loop, name="inputs-cloud", daemon=True),
        ]

    def start(self) -> InputReceiver:
        for t in self._threads:
            t.start()
        return self

    def close(self, timeout_s: float = 2.0) -> None:
        with self._cond:
            self._closed = True
            self._cond.notify_all()
        for t in self._threads:
            if t.is_alive() and t is not threading.current_thread():
                t.join(timeout_s)

    def submit(self, kind: str, payload: Any) -> None:
        """Hand a payload over (from any thread; never blocks on a decode). A payload over
        the size limit is rejected here, before it is held or copied."""
        self._store.note_received(kind)
        n = len(payload)
        if n > self._max_bytes[kind]:
            self._store.reject_received(
                kind,
                DecodeError(
                    f"payload of {n} bytes exceeds the limit of {self._max_bytes[kind]} bytes",
                    "cdr",
                ),
            )
            return
        dropped = False
        with self._cond:
            if kind == POSE:
                if len(self._poses) >= self._max_poses:
                    self._poses.popleft()
                    dropped = True
                self._poses.append(payload)
            else:
                dropped = self._clouds.get(kind) is not None
                self._clouds[kind] = payload
            self._cond.notify_all()
        if dropped:
            self._store.note_dropped(kind, superseded=kind != POSE)

    def idle(self) -> bool:
        """Nothing waiting and nothing being decoded (rate-limited clouds count as waiting)."""
        with self._cond:
            return not self._poses and not self._clouds and self._busy == 0

    def drain(self, timeout_s: float) -> bool:
        """Wait until ``idle()``; False on timeout. For tests and tools."""
        deadline = time.monotonic() + timeout_s
        while not self.idle():
            if time.monotonic() >= deadline:
                return False
            time.sleep(0.005)
        return True

    def _offer(self, kind: str, held: list[Any]) -> None:
        """Offer the one payload in ``held``; the list is emptied first, so that for a large
        cloud only the bytes copy stays alive while it is decoded (not zenoh's buffer too)."""
        try:
            payload = held.pop()
            data = payload.to_bytes() if isinstance(payload, zenoh.ZBytes) else payload
            del payload
            self._store.offer_received(kind, data)
        except Exception:  # noqa: BLE001 - logged (rate-limited); the worker must survive any payload
            self._rlog.exception(f"{kind}:unexpected", "unexpected error handling %s", kind)
        finally:
            with self._cond:
                self._busy -= 1
                self._cond.notify_all()

    def _pose_loop(self) -> None:
        while True:
            with self._cond:
                while not self._poses and not self._closed:
                    self._cond.wait()
                if self._closed:
                    return
                held = [self._poses.popleft()]
                self._busy += 1
            self._offer(POSE, held)

    def _cloud_loop(self) -> None:
        while True:
            with self._cond:
                while True:
                    if self._closed:
                        return
                    now = time.monotonic()
                    ready = [k for k in self._clouds if self._next_s[k] <= now]
                    if ready:
                        kind = min(ready, key=lambda k: self._next_s[k])
                        held = [self._clouds.pop(kind)]
                        self._busy += 1
                        self._next_s[kind] = now + self._interval_s
                        break
                    wait = min((self._next_s[k] - now for k in self._clouds), default=None)
                    self._cond.wait(wait)
            self._offer(kind, held)


class InputSubscriber(Closing):
    """Context manager subscribing the three input keys into an ``InputStore``.

    Callbacks run on zenoh's threads and only hand the payload to an ``InputReceiver``
    (``receiver``); its threads decode and store. On entry it also queries the cloud keys
    once so a late joiner gets the latest map and actor cloud from a publisher's queryable.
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
        self.receiver = InputReceiver(store, cfg)
        self._rlog = RateLimitedLog(log, cfg.limits.reject_log_interval_s)

    def __enter__(self) -> InputSubscriber:
        self.receiver.start()
        for kind in INPUT_KINDS:
            self._subs.append(
                self._session.declare_subscriber(self._cfg.key(kind), self._make_callback(kind))
            )
        if self._query_latest:
            for kind in CLOUD_KINDS:
                self._session.get(self._cfg.key(kind), self._make_reply_callback(kind), timeout=5.0)
        return self

    def close(self) -> None:
        undeclare_all(self._subs)
        self._subs.clear()
        self.receiver.close()

    def _make_callback(self, kind: str) -> Callable[[zenoh.Sample], None]:
        receiver = self.receiver

        def on_sample(sample: zenoh.Sample) -> None:
            try:
                if sample.kind == zenoh.SampleKind.PUT:
                    receiver.submit(kind, sample.payload)
            except Exception:  # noqa: BLE001 - logged (rate-limited); never raise into zenoh's thread
                self._rlog.exception(f"{kind}:callback", "unexpected error handling %s", kind)

        return on_sample

    def _make_reply_callback(self, kind: str) -> Callable[[zenoh.Reply], None]:
        receiver = self.receiver

        def on_reply(reply: zenoh.Reply) -> None:
            try:
                sample = reply.ok
                if sample is not None:
                    receiver.submit(kind, sample.payload)
            except Exception:  # noqa: BLE001 - logged (rate-limited); never raise into zenoh's thread
                self._rlog.exception(f"{kind}:reply", "unexpected error handling a %s reply", kind)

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
