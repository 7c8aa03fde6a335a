"""Fuzzing the running service's input path over real zenoh.

A closed-loop flight (the service, MAVSDK over UDP to the simulated PX4, the actor over a
real zenoh session) chases; a second zenoh session then publishes seeded malformed
messages on the three input keys, each invalid by construction: truncated, trailing bytes,
bad encapsulation, random bytes, the wrong type, NaN/inf, non-unit quaternions, the wrong
frame, stamps from the future or the past, out-of-range nanoseconds, positions absurdly far
or jumping at impossible speeds, clouds with no points, too many points, mistyped fields
or a point_step too small for them. Asserted: the stream keeps going in OFFBOARD and the
state stays CHASING; every one of them is counted (rejected, or superseded before decoding
for clouds); none reaches the store; the planner never plans for one (every plan made
during the run predicts the real actor, no map or actor cloud replaced).

How many: ``DARHP_FUZZ_MESSAGES`` (default 3000, a few seconds, what CI runs); the full
run is ``DARHP_FUZZ_MESSAGES=100000 python -m pytest -q -s tests/service/test_fuzz_inputs.py``
(the fuzzer sends at most ``DARHP_FUZZ_RATE_HZ``, default 2000 messages per second; on a
loaded 2-core machine it manages about 600, so about 3 minutes).
``DARHP_FUZZ_SEED`` picks the corpus (default 12).
"""

from __future__ import annotations

import dataclasses
import os
import struct
import threading
import time
from collections import Counter
from collections.abc import Callable

import numpy as np
import pytest
import zenoh

from darhp.comms import codec
from darhp.comms.config import LimitsConfig
from darhp.comms.session import open_session
from darhp.planner.cloud import RgbCloud
from darhp.planner.geometry import Pose, StampedPose
from darhp.planner.outcomes import Trigger

pytestmark = pytest.mark.slow

N_MESSAGES = int(os.environ.get("DARHP_FUZZ_MESSAGES", "3000"))
RATE_HZ = float(os.environ.get("DARHP_FUZZ_RATE_HZ", "2000"))
SEED = int(os.environ.get("DARHP_FUZZ_SEED", "12"))
KEYS = ("target_pose", "map_cloud", "target_cloud")


class Corpus:
    """Seeded malformed messages; ``next()`` -> (kind, payload, class name)."""

    def __init__(
        self, seed: int, actor_p: Callable[[], np.ndarray], latest_stamp: Callable[[], float]
    ) -> None:
        self.rng = np.random.default_rng(seed)
        self.actor_p = actor_p
        self.latest_stamp = latest_stamp
        ts = codec.typestore()
        rng = np.random.default_rng(seed + 1)
        cloud = RgbCloud(
            rng.uniform(-3, 3, (200, 3)).astype(np.float32),
            rng.integers(0, 256, (200, 3), dtype=np.uint8),
        )
        self.cloud = {
            k: codec.encode_cloud(cloud, time.time(), f)
            for k, f in (("map_cloud", "map"), ("target_cloud", "actor"))
        }
        self.cloud_variants: dict[str, dict[str, bytes]] = {}
        for kind, good in self.cloud.items():
            v: dict[str, bytes] = {}
            for name, change in (
                ("empty", lambda m: setattr(m, "width", 0)),
                (
                    "too_many_points",
                    lambda m: (setattr(m, "width", 3_000_000), setattr(m, "row_step", 48_000_000)),
                ),
                ("mistyped_field", lambda m: setattr(m.fields[0], "datatype", codec.INT8)),
                ("point_step_too_small", lambda m: setattr(m, "point_step", 8)),
                ("no_rgb", lambda m: setattr(m, "fields", m.fields[:3])),
                ("wrong_frame", lambda m: setattr(m.header, "frame_id", "odom")),
            ):
                msg = ts.deserialize_cdr(good, codec.POINT_CLOUD2)
                change(msg)
                v[name] = bytes(ts.serialize_cdr(msg, codec.POINT_CLOUD2))
            nan = bytearray(good)
            data_at = (
                len(good) - 200 * 16
            )  # the points are the payload's tail (is_dense after them: 1 byte + pad)
            data_at -= 1
            struct.pack_into("<f", nan, data_at + 16 * 7, float("nan"))
            v["nan_point"] = bytes(nan)
            self.cloud_variants[kind] = v
        self.classes = [
            ("target_pose", c)
            for c in (
                "truncated",
                "trailing",
                "encapsulation",
                "random",
                "wrong_type",
                "nan",
                "inf",
                "quaternion",
                "zero_quaternion",
                "wrong_frame",
                "future",
                "past",
                "nanosec",
                "absurd_far",
                "outside_region",
                "jump",
            )
        ] * 3 + [
            (k, c)
            for k in ("map_cloud", "target_cloud")
            for c in (
                "truncated",
                "trailing",
                "encapsulation",
                "random",
                "wrong_type",
                "future",
                "nanosec",
                *self.cloud_variants["map_cloud"],
            )
        ]

    def _pose(
        self, p: np.ndarray, stamp: float, q: np.ndarray | None = None, frame: str = "map"
    ) -> bytes:
        """A PoseStamped with raw position and orientation (x, y, z, w) values written in."""
        out = bytearray(
            codec.encode_pose(StampedPose(stamp, Pose.from_xyz_yaw(np.zeros(3))), frame)
        )
        struct.pack_into(
            "<3d", out, len(out) - 56, *(float(v) for v in p)
        )  # position, then orientation
        if q is not None:
            struct.pack_into("<4d", out, len(out) - 32, *q)
        return bytes(out)

    @staticmethod
    def _stamp(payload: bytes, sec: int, nsec: int) -> bytes:
        out = bytearray(payload)
        struct.pack_into("<iI", out, 4, sec, nsec)
        return bytes(out)

    def next(self) -> tuple[str, bytes, str]:
        r = self.rng
        kind, cls = self.classes[int(r.integers(len(self.classes)))]
        now = time.time()
        here = self.actor_p()
        good = (
            self._pose(here, now - 0.5)
            if kind == "target_pose"
            else self._stamp(self.cloud[kind], int(now) - 1, 0)
        )
        if cls == "truncated":
            return kind, good[: int(r.integers(0, len(good) - 1))], cls
        if cls == "trailing":
            return (
                kind,
                good + r.integers(0, 256, int(r.integers(1, 8)), dtype=np.uint8).tobytes(),
                cls,
            )
        if cls == "encapsulation":
            return kind, good[:1] + bytes([int(r.integers(2, 256))]) + good[2:], cls
        if cls == "random":
            return kind, r.integers(0, 256, int(r.integers(0, 400)), dtype=np.uint8).tobytes(), cls
        if cls == "wrong_type":
            return (
                kind,
                (self.cloud["map_cloud"] if kind == "target_pose" else self._pose(here, now)),
                cls,
            )
        if cls == "future":
            return kind, self._stamp(good, int(now) + int(r.integers(100, 10**6)), 0), cls
        if cls == "nanosec":
            return kind, self._stamp(good, int(now) - 1, int(r.integers(10**9, 2**32))), cls
        if kind != "target_pose":
            return kind, self._stamp(self.cloud_variants[kind][cls], int(now) - 1, 0), cls
        if cls in ("nan", "inf"):
            p = here.copy()
            p[int(r.integers(3))] = float(cls)
            return kind, self._pose(p, now - 0.5), cls
        if cls == "quaternion":
            return kind, self._pose(here, now - 0.5, q=np.array([0.0, 0.0, 0.0, 2.0])), cls
        if cls == "zero_quaternion":
            return kind, self._pose(here, now - 0.5, q=np.zeros(4)), cls
        if cls == "wrong_frame":
            return kind, self._pose(here, now - 0.5, frame="odom"), cls
        if cls == "past":  # random old stamps: never a consistent restarted stream
            return kind, self._pose(here, now - float(r.uniform(60, 10**6))), cls
        if cls == "absurd_far":
            return (
                kind,
                self._pose(
                    here
                    + np.array([float(r.choice([-1, 1])) * 10.0 ** float(r.uniform(6, 300)), 0, 0]),
                    now - 0.5,
                ),
                cls,
            )
        if cls == "outside_region":
            return (
                kind,
                self._pose(here + np.array([float(r.uniform(500, 5000)), 0, 0]), now - 0.5),
                cls,
            )
        # jump: 40-80 m away, stamped just after the latest accepted pose (hundreds of m/s),
        # on either side at random (never consistent with each other)
        side = 1.0 if r.random() < 0.5 else -1.0
        stamp = self.latest_stamp() + float(r.uniform(0.005, 0.05))
        return (
            kind,
            self._pose(here + np.array([0.0, side * float(r.uniform(40, 80)), 0.0]), stamp),
            cls,
        )


def test_malformed_inputs_never_move_the_flying_service(
    closed_loop, comms_config, straight_track
) -> None:
    track = straight_track(np.array([6.0, 0.0, 0.0]), 0.0, 600.0, 600.0)  # walks ~460 s at 1.3 m/s
    # every malformed cloud is decoded (no rate limit), so the decoder itself is fuzzed
    limits = LimitsConfig(cloud_min_interval_s=0.0)
    with closed_loop(track, comms={"limits": limits}, safety={"geofence_radius_m": 700.0}) as (
        veh,
        world,
        svc,
    ):
        assert svc.wait_state("chasing", 60.0), f"never chased: {svc.visited()}"
        service = svc.service
        store, pt = service.store, service.planner_thread
        assert veh.wait(lambda: pt.stats.replans > 0, 120.0)
        world.start_walk()
        # plans made from a steady walk (the constant-velocity fit needs its 1 s window)
        assert veh.wait(lambda: pt.plan is not None and pt.plan.t0_s > world.t0_wall + 1.5, 20.0)
        assert svc.wait_state("chasing", 10.0)
        keys = {k: svc.cfg.comms.key(k) for k in KEYS}
        before = store.counters()
        versions = (pt.stats.map_version, pt.stats.actor_cloud_version)
        corpus = Corpus(SEED, lambda: world.actor_p_enu_m(), lambda: store.latest_pose().stamp_s)
        sent: Counter[str] = Counter()
        classes: Counter[str] = Counter()
        done = threading.Event()

        def fuzz() -> None:
            # a client of the world's peer (a peer forwards for its clients, not between peers)
            cfg = comms_config(world_endpoint(world), listen=False)
            cfg = dataclasses.replace(cfg, zenoh=dataclasses.replace(cfg.zenoh, mode="client"))
            with open_session(cfg) as s:
                pubs = {
                    k: s.declare_publisher(
                        keys[k],
                        congestion_control=zenoh.CongestionControl.BLOCK,
                        reliability=zenoh.Reliability.RELIABLE,
                    )
                    for k in KEYS
                }
                assert _wait(lambda: len(s.info.peers_zid()) >= 1, 10.0)
                period, next_t = 1.0 / RATE_HZ, time.monotonic()
                for _ in range(N_MESSAGES):
                    kind, payload, cls = corpus.next()
                    pubs[kind].put(payload)
                    sent[kind] += 1
                    classes[f"{kind}:{cls}"] += 1
                    next_t += period
                    if next_t > time.monotonic():
                        time.sleep(next_t - time.monotonic())
                for p in pubs.values():
                    p.undeclare()
            done.set()

        fuzzer = threading.Thread(target=fuzz, name="fuzzer", daemon=True)
        sp0, t0 = veh.setpoints_received(), time.monotonic()
        plans, states, modes = {}, Counter(), Counter()
        fuzzer.start()
        while not done.is_set() and time.monotonic() - t0 < 60.0 + N_MESSAGES / min(RATE_HZ, 250.0):
            states[svc.state] += 1
            modes[veh.mode_name()] += 1
            plan = pt.plan
            if plan is not None:
                plans[id(plan)] = plan
            time.sleep(0.05)
        fuzz_s = time.monotonic() - t0
        print(
            f"fuzz: {sum(sent.values())} messages in {fuzz_s:.1f} s over {len(classes)} classes: {dict(sent)}"
        )
        assert done.is_set(), (
            f"the fuzzer did not finish: {sum(sent.values())} of {N_MESSAGES} sent"
        )
        assert sum(sent.values()) == N_MESSAGES and len(classes) >= 30

        # every message is counted: rejected, or (a cloud) superseded by a newer one before decoding
        def counted() -> bool:
            c = store.counters()
            return all(
                _delta(c, before, keys[k], "rejected_total", "superseded", "dropped") >= sent[k]
                for k in KEYS
            )

        assert store.wait_until(lambda s: counted(), 30.0), (sent, store.counters())
        after = store.counters()
        for k in ("map_cloud", "target_cloud"):
            assert _delta(after, before, keys[k], "rejected_total", "superseded") == sent[k], k
            assert _delta(after, before, keys[k], "accepted", "unchanged") == 0, k
        pose = keys["target_pose"]
        if (
            _delta(after, before, pose, "dropped") == 0
        ):  # nothing overflowed: exactly the fuzz was rejected
            assert _delta(after, before, pose, "rejected_total") == sent["target_pose"]
        for c in after.values():
            assert (
                c["received"]
                == c["accepted"]
                + c["rejected_total"]
                + c["unchanged"]
                + c["superseded"]
                + c["dropped"]
            )

        # the stream kept going in OFFBOARD, the state stayed CHASING
        rate = (veh.setpoints_received() - sp0) / fuzz_s
        assert rate > 0.7 * svc.cfg.offboard.setpoint_rate_hz, rate
        assert set(states) == {"chasing"} and set(modes) == {"OFFBOARD"}, (states, modes)

        # no bogus input reached the planner: same clouds, and every plan predicts the real actor
        assert (pt.stats.map_version, pt.stats.actor_cloud_version) == versions
        assert all(
            np.linalg.norm(
                p.pose.p_enu_m - world.track.pose_at(world._track_time(p.stamp_s)).p_enu_m
            )
            < 0.01
            for p in store.pose_history()
        )
        assert plans
        for (
            plan
        ) in plans.values():  # its first predicted centre, 1 s ahead, is where the actor went
            truth = world.track.pose_at(world._track_time(float(plan.times_s[1]))).p_enu_m
            assert np.linalg.norm(plan.report.actor_p_enu_m[0, :2] - truth[:2]) < 2.0, (
                plan.report.reason
            )
            triggers = plan.report.triggers
            assert Trigger.NEW_MAP not in triggers and Trigger.NEW_ACTOR_CLOUD not in triggers
        assert service.status()["state"] == "chasing"


def world_endpoint(world) -> str:
    return world.cfg.zenoh.listen_endpoints[0]


def _delta(after: dict, before: dict, key: str, *fields: str) -> int:
    return sum(int(after[key][f]) - int(before[key][f]) for f in fields)


def _wait(pred: Callable[[], bool], timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.02)
    return pred()
