"""Offline planning over a recorded (or live-captured) input stream.

The planner is a pure function of (pose history, map, actor cloud, vehicle state, now). Here
both a live zenoh stream and a recorded bag become the same thing, an ordered list of
``InputEvent`` (header stamp in integer nanoseconds, input kind, decoded value), and
``plan_over_events`` steps a ``RecedingHorizonPlanner`` over it in *stamp time*:

- step times are ``t_k = t_first_pose + k * period`` in integer nanoseconds (``1 / rate_hz``),
  up to the last pose stamp; ``now_s`` is ``codec.stamp_from_ros(sec, nanosec)`` of ``t_k``,
  i.e. computed exactly as the decoder computes the stamps;
- before step k, every event with ``stamp_ns <= t_k`` is fed, in canonical order (stamp,
  kind, payload digest; arrival order never matters), through an ``InputStore`` with the
  service's own checks (``put_pose`` / ``put_cloud``: out-of-order and repeated stamps,
  history length and age). The future-stamp check is off (receipt times of a replay are not
  those of the flight);
- a new map or actor-cloud version is handed to the planner at once (``set_map`` in this
  thread): an input counts from its stamp. The live service prepares maps in a worker, so
  its first plans after a new map may still use the old one: that is the one place where
  the service's timing, not the data, decides;
- the vehicle is a ``VehicleModel``: ``KinematicFollower`` is on the current plan exactly
  (its state at t is ``plan.sample(t)``), starting behind the actor's first pose on the view
  sphere; ``sim.replan_replay`` has one driven by the simulated PX4 (lockstep dynamics).

Two streams with equal events therefore give the same plans (no randomness, no clock reads
in the planner; the timer only fills ``timings_ms``); ``plan_fingerprint`` / ``compare_plans``
/ ``compare_runs`` check that. Bit-identical except for one thing outside our code:
ProxSuite 0.8's dense solve of one and the same QP (bitwise equal H, g, A, b, C, l, u, x0)
returns one of two results differing by ~4e-15 depending on the process's heap state (seen
in isolation: 300 solves of a captured smoothing QP gave 2 distinct x; with
OMP_NUM_THREADS=1 too; the SSE build of ProxSuite gave 1, its AVX2 and AVX-512 builds 2 each,
so most likely the alignment of its buffers), and the warm start carries that into later
plans. Compare floats
with a tolerance (1e-9 is ample) and discrete choices exactly.

Stamps are integer nanoseconds on the wire (ROS Time); a stream made in-process from float
stamps must be quantised the same way (``quantise_stamp_s``, ``value_event``) to give the
same plans.
"""

from __future__ import annotations

import hashlib
import logging
import math
import struct
import threading
import time
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import zenoh
from rosbags.rosbag2 import Reader
from rosbags.rosbag2.errors import ReaderError

from ..planner.cloud import RgbCloud
from ..planner.config import PlannerConfig
from ..planner.errors import InputError, PlannerError
from ..planner.geometry import StampedPose, VehicleState
from ..planner.rhp import Plan, RecedingHorizonPlanner
from . import codec
from .config import CommsConfig
from .errors import BagError, DecodeError
from .inputs import ACTOR_CLOUD, INPUT_KINDS, MAP_CLOUD, POSE, InputStore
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
    """topic -> input kind for a bag's (topic, msgtype) pairs.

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


# ----------------------------------------------------------------------------- vehicle


class VehicleModel(Protocol):
    """The drone in an offline run: its state at ``now_s`` given the plan it flies."""

    def state_at(self, now_s: float, plan: Plan | None) -> VehicleState: ...


def start_state(first: StampedPose, planner_cfg: PlannerConfig) -> VehicleState:
    """At rest on the view sphere behind the actor's first pose (lowest ring, facing it).

    Position: actor feet + target_height_m up, then r_d back along the actor's heading at
    the lowest ring's elevation (z at least ``min_altitude_m``)."""
    vs = planner_cfg.view_sphere
    elev = math.radians(min(vs.elevations_deg)) if vs.elevations_deg else 0.0
    heading = float(first.pose.yaw_rad)
    back = -np.array([math.cos(heading), math.sin(heading), 0.0])
    p = np.asarray(first.pose.p_enu_m, dtype=np.float64) + vs.r_d_m * math.cos(elev) * back
    p[2] += vs.target_height_m + vs.r_d_m * math.sin(elev)
    p[2] = max(float(p[2]), float(vs.min_altitude_m))
    return VehicleState(p, np.zeros(3), np.zeros(3), heading)


class KinematicFollower:
    """A vehicle exactly on its plan: the state at t is ``plan.sample(t)``; ``start`` before
    the first plan."""

    def __init__(self, start: VehicleState) -> None:
        self.start = start

    def state_at(self, now_s: float, plan: Plan | None) -> VehicleState:
        if plan is None:
            return self.start
        sp = plan.sample(now_s)
        return VehicleState(sp.p_enu_m, sp.v_enu_m_s, sp.a_enu_m_s2, sp.yaw_rad)


# ----------------------------------------------------------------------------- planning


@dataclass(frozen=True, slots=True)
class StepRecord:
    """One planner step of an offline run.

    Attributes
    ----------
    index : step number k.
    t_ns : step time, integer ns on the stamps' clock; ``now_s`` the float passed to ``step``.
    replanned, reason, error : from ``StepResult``.
    plan : the new plan when ``replanned``, else None.
    vehicle : the vehicle state given to the planner.
    step_ms : the step's duration on the injected timer (0 with the default timer).
    hold : the planner had no safe plan at all (``StepResult.hold``).
    infeasible : ``"constraint: detail"`` of ``StepResult.infeasible``, else None.
    """

    index: int
    t_ns: int
    now_s: float
    replanned: bool
    reason: str
    error: str | None
    plan: Plan | None
    vehicle: VehicleState
    step_ms: float
    hold: bool = False
    infeasible: str | None = None


@dataclass
class OfflineRun:
    """Result of ``plan_over_events``.

    Attributes
    ----------
    steps : every step (including the ones that did not replan).
    waiting : step times skipped before any pose was accepted.
    store_counters : the InputStore's per-key counters at the end.
    planner_counters : the planner's counters at the end.
    map_versions, actor_versions : how many maps / actor clouds were handed to the planner.
    map_prepare_ms : per map, the preparation time on the timer.
    input_errors : clouds the planner refused (the previous one stays in use, as in the
        service).
    """

    steps: list[StepRecord] = field(default_factory=list)
    waiting: int = 0
    store_counters: dict[str, dict[str, Any]] = field(default_factory=dict)
    planner_counters: dict[str, int] = field(default_factory=dict)
    map_versions: int = 0
    actor_versions: int = 0
    map_prepare_ms: list[float] = field(default_factory=list)
    input_errors: list[str] = field(default_factory=list)

    @property
    def replans(self) -> list[StepRecord]:
        return [s for s in self.steps if s.replanned]


def _zero_timer() -> float:
    return 0.0


def plan_over_events(
    events: Sequence[InputEvent],
    planner_cfg: PlannerConfig,
    *,
    comms_cfg: CommsConfig | None = None,
    rate_hz: float = 5.0,
    vehicle: VehicleModel | None = None,
    timer: Callable[[], float] | None = None,
    start_ns: int | None = None,
    end_ns: int | None = None,
    on_step: Callable[[StepRecord], None] | None = None,
) -> OfflineRun:
    """Step a fresh ``RecedingHorizonPlanner`` over ``events`` in stamp time (module docstring).

    Parameters
    ----------
    events : InputEvent in canonical order (``DecodedStream.events``); re-sorted if not.
    planner_cfg : the planner's settings.
    comms_cfg : the store's limits (history length and age); default CommsConfig().
    rate_hz : step rate on the stamps' clock, Hz.
    vehicle : default ``KinematicFollower(start_state(first pose))``.
    timer : seconds for timings (e.g. ``time.perf_counter``); default all zeros, so that two
        runs' records compare equal field by field.
    start_ns : first step time to run the planner at (default the first pose stamp); earlier
        inputs still go into the store (history, map), the step grid stays on the first pose.
    end_ns : last step time (default the last pose stamp).
    on_step : called with each StepRecord as it is made (e.g. to write JSON lines).
    """
    if not rate_hz > 0 or not math.isfinite(rate_hz):
        raise ValueError(f"rate_hz must be a positive number, got {rate_hz}")
    evs = sorted(events, key=InputEvent.sort_key)
    poses = [e for e in evs if e.kind == POSE]
    run = OfflineRun()
    if not poses:
        return run
    tm = timer if timer is not None else _zero_timer
    cfg = comms_cfg or CommsConfig()
    period_ns = int(round(NS_PER_S / rate_hz))
    t_first = poses[0].stamp_ns
    t_last = poses[-1].stamp_ns if end_ns is None else int(end_ns)
    now_box = [0.0]
    store = InputStore(cfg, clock=lambda: now_box[0], stamp_clock=lambda: math.inf)
    planner = RecedingHorizonPlanner(planner_cfg, timer=timer)
    first_pose = poses[0].value
    assert isinstance(first_pose, StampedPose)
    model = (
        vehicle if vehicle is not None else KinematicFollower(start_state(first_pose, planner_cfg))
    )
    map_version: int | None = None
    actor_version: int | None = None
    i = 0
    k = 0
    while True:
        t_ns = t_first + k * period_ns
        if t_ns > t_last:
            break
        now_s = codec.stamp_from_ros(*divmod(t_ns, NS_PER_S))
        now_box[0] = now_s
        while i < len(evs) and evs[i].stamp_ns <= t_ns:
            ev = evs[i]
            if isinstance(ev.value, StampedPose):
                store.put_pose(ev.value)
            else:
                store.put_cloud(ev.kind, ev.value, ev.stamp_s)
            i += 1
        m = store.map_cloud()
        if m is not None and m[0] != map_version:
            map_version = m[0]
            try:
                planner.set_map(m[1])
            except (PlannerError, ValueError) as exc:  # as the service: keep the previous map
                log.warning("map at %.3f s refused by the planner: %s", now_s, exc)
                run.input_errors.append(f"map at t_ns {t_ns}: {exc}")
            else:
                run.map_prepare_ms.append(planner.map_prepare_ms)
                run.map_versions += 1
        a = store.actor_cloud()
        if a is not None and a[0] != actor_version:
            actor_version = a[0]
            try:
                planner.set_actor_cloud(a[1])
            except (PlannerError, ValueError) as exc:
                log.warning("actor cloud at %.3f s refused by the planner: %s", now_s, exc)
                run.input_errors.append(f"actor cloud at t_ns {t_ns}: {exc}")
            else:
                run.actor_versions += 1
        if start_ns is not None and t_ns < start_ns:
            k += 1
            continue
        history = store.pose_history()
        if not history:
            run.waiting += 1
            k += 1
            continue
        state = model.state_at(now_s, planner.plan)
        t0 = tm()
        res = planner.step(history, now_s, state)
        rec = StepRecord(
            k,
            t_ns,
            now_s,
            res.replanned,
            res.reason,
            res.error,
            res.plan if res.replanned else None,
            state,
            1e3 * (tm() - t0),
            bool(res.hold),
            None if res.infeasible is None else f"{res.infeasible.constraint}: {res.infeasible.detail}",
        )
        run.steps.append(rec)
        if on_step is not None:
            on_step(rec)
        k += 1
    run.store_counters = store.counters()
    run.planner_counters = dict(planner.counters)
    return run


# ----------------------------------------------------------------------------- comparison


def plan_fingerprint(plan: Plan, n_samples: int = 81) -> dict[str, Any]:
    """Everything a plan decides, as arrays and scalars (timings left out): knot times,
    viewpoints, predicted actor centres, all candidates and scores, chosen indices, lambda,
    r_max, DAG cost, root, initial-state source, QP status, reason, and the trajectory
    (position, velocity, acceleration) and yaw (angle, rate) at ``n_samples`` times."""
    ts = np.linspace(float(plan.times_s[0]), float(plan.times_s[-1]), n_samples)
    return {
        "t0_s": plan.t0_s,
        "times_s": np.asarray(plan.times_s),
        "viewpoints_enu_m": np.asarray(plan.viewpoints_enu_m),
        "actor_p_enu_m": np.asarray(plan.actor_p_enu_m),
        "candidates_enu_m": np.concatenate(
            [np.asarray(c).reshape(-1, 3) for c in plan.candidates_enu_m]
        ),
        "scores": np.concatenate([np.asarray(s).reshape(-1) for s in plan.scores]),
        "indices": tuple(int(i) for i in plan.indices),
        "lambda_detect": plan.lambda_detect,
        "r_max_m": plan.r_max_m,
        "dag_cost": plan.dag_cost,
        "root_enu_m": np.asarray(plan.root_enu_m),
        "initial_state_source": plan.initial_state_source,
        "qp_status": plan.qp_status,
        "reason": plan.reason,
        "position": np.asarray(plan.trajectory.position(ts)),
        "velocity": np.asarray(plan.trajectory.velocity(ts)),
        "acceleration": np.asarray(plan.trajectory.acceleration(ts)),
        "yaw_rad": np.asarray(plan.yaw.yaw(ts)),
        "yaw_rate_rad_s": np.asarray(plan.yaw.yaw_rate(ts)),
    }


def compare_plans(a: Plan, b: Plan, *, atol: float = 0.0) -> list[str]:
    """Differences between two plans' fingerprints (empty: identical; ``atol = 0`` means
    bit-identical arrays)."""
    fa, fb = plan_fingerprint(a), plan_fingerprint(b)
    out: list[str] = []
    for name, va in fa.items():
        vb = fb[name]
        if isinstance(va, np.ndarray):
            vb_arr = np.asarray(vb)
            if va.shape != vb_arr.shape:
                out.append(f"{name}: shape {va.shape} != {vb_arr.shape}")
                continue
            same_nan = bool(np.array_equal(np.isnan(va), np.isnan(vb_arr)))
            diff = (
                float(np.nanmax(np.abs(va - vb_arr)))
                if va.size and not np.all(np.isnan(va))
                else 0.0
            )
            if not same_nan:
                out.append(f"{name}: NaN in different places")
            elif atol == 0.0 and not np.array_equal(va, vb_arr, equal_nan=True):
                out.append(f"{name}: max |diff| {diff:.3g}")
            elif atol > 0.0 and diff > atol:
                out.append(f"{name}: max |diff| {diff:.3g} > {atol:g}")
        elif isinstance(va, float) and atol > 0.0:
            if abs(va - float(vb)) > atol:
                out.append(f"{name}: {va!r} != {vb!r}")
        elif va != vb:
            out.append(f"{name}: {va!r} != {vb!r}")
    return out


def compare_runs(a: OfflineRun, b: OfflineRun, *, atol: float = 0.0) -> list[str]:
    """Differences between two offline runs: step times, replan decisions, reasons, errors,
    vehicle states and every plan (see ``compare_plans``). Empty: identical."""
    out: list[str] = []
    if len(a.steps) != len(b.steps):
        out.append(f"{len(a.steps)} steps != {len(b.steps)} steps")
    for sa, sb in zip(a.steps, b.steps):
        where = f"step {sa.index} (t {sa.now_s:.3f})"
        if (sa.index, sa.t_ns, sa.replanned, sa.reason, sa.error) != (
            sb.index,
            sb.t_ns,
            sb.replanned,
            sb.reason,
            sb.error,
        ):
            out.append(
                f"{where}: {(sa.t_ns, sa.replanned, sa.reason, sa.error)} != "
                f"{(sb.t_ns, sb.replanned, sb.reason, sb.error)}"
            )
            continue
        va, vb = sa.vehicle, sb.vehicle
        dv = max(
            float(np.max(np.abs(va.p_enu_m - vb.p_enu_m))),
            float(np.max(np.abs(va.v_enu_m_s - vb.v_enu_m_s))),
            float(np.max(np.abs(va.a_enu_m_s2 - vb.a_enu_m_s2))),
            abs(va.yaw_rad - vb.yaw_rad),
        )
        if dv > atol or not math.isfinite(dv):
            out.append(f"{where}: vehicle states differ by {dv:.3g}")
        if sa.plan is not None and sb.plan is not None:
            out.extend(f"{where}: {d}" for d in compare_plans(sa.plan, sb.plan, atol=atol))
    return out


# ----------------------------------------------------------------------------- output


def _floats(a: Any) -> Any:
    arr = np.asarray(a, dtype=np.float64)
    return (
        [None if not math.isfinite(x) else float(x) for x in arr.reshape(-1)]
        if arr.ndim <= 1
        else [_floats(row) for row in arr]
    )


def _finite(x: float) -> float | None:
    v = float(x)
    return v if math.isfinite(v) else None


def step_to_json(rec: StepRecord, n_samples: int = 21) -> dict[str, Any]:
    """A JSON-ready dict of a step: t, reason, error, and for a replan the viewpoints, knot
    times, chosen and all scores, lambda, timings and ``n_samples`` trajectory samples."""
    out: dict[str, Any] = {
        "t": rec.now_s,
        "t_ns": rec.t_ns,
        "step": rec.index,
        "replanned": rec.replanned,
        "reason": rec.reason,
        "error": rec.error,
        "step_ms": rec.step_ms,
        "hold": rec.hold,
        "infeasible": rec.infeasible,
        "vehicle_p_enu_m": _floats(rec.vehicle.p_enu_m),
    }
    plan = rec.plan
    if plan is not None:
        ts = np.linspace(float(plan.times_s[0]), float(plan.times_s[-1]), n_samples)
        out.update(
            {
                "times_s": _floats(plan.times_s),
                "viewpoints_enu_m": _floats(plan.viewpoints_enu_m),
                "actor_p_enu_m": _floats(plan.actor_p_enu_m),
                "chosen_scores": _floats(plan.chosen_scores),
                "scores": [_floats(s) for s in plan.scores],
                "indices": [int(i) for i in plan.indices],
                "lambda": _finite(plan.lambda_detect),
                "r_max_m": _finite(plan.r_max_m),
                "dag_cost": _finite(plan.dag_cost),
                "qp_status": plan.qp_status,
                "initial_state_source": plan.initial_state_source,
                "safety": plan.safety,
                "min_clearance_m": _finite(plan.min_clearance_m),
                "repair_iterations": int(plan.repair_iterations),
                "line_of_sight": [bool(x) for x in plan.line_of_sight],
                "visible_fractions": [_floats(v) for v in plan.visible_fractions],
                "timings_ms": {str(k): _finite(v) for k, v in plan.timings_ms.items()},
                "trajectory": {
                    "t_s": _floats(ts),
                    "p_enu_m": _floats(plan.trajectory.position(ts)),
                    "yaw_rad": _floats(plan.yaw.yaw(ts)),
                },
            }
        )
    return out
