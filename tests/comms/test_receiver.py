"""The receive path over real zenoh sessions: poses never wait behind clouds, each cloud key
keeps only its latest payload, clouds are decoded at most once per interval."""

from __future__ import annotations

import dataclasses
import threading
import time

import numpy as np
import zenoh

from darhp.comms import codec
from darhp.comms.config import CommsConfig, LimitsConfig
from darhp.comms.inputs import InputStore, InputSubscriber
from darhp.comms.session import open_session
from darhp.planner.cloud import RgbCloud
from darhp.planner.geometry import Pose, StampedPose

TIMEOUT_S = 10.0


def _cfgs(isolated_pair, **limits) -> tuple[CommsConfig, CommsConfig]:
    a, b = isolated_pair("rx")
    lim = dataclasses.replace(LimitsConfig(), **limits)
    return a, dataclasses.replace(b, limits=lim)


def _cloud(n: int, seed: int) -> RgbCloud:
    rng = np.random.default_rng(seed)
    return RgbCloud(
        rng.uniform(-20, 20, (n, 3)).astype(np.float32),
        rng.integers(0, 256, (n, 3), dtype=np.uint8),
    )


def _pose(t: float) -> bytes:
    return codec.encode_pose(
        StampedPose(t, Pose.from_xyz_yaw(np.array([0.01 * t, 0.0, 0.0]))), "map"
    )


class _BlockingDecode:
    """Wraps codec.decode_cloud: every call blocks until released (and counts)."""

    def __init__(self, real) -> None:
        self.real = real
        self.started = threading.Event()
        self.release = threading.Event()
        self.calls = 0

    def __call__(self, *args, **kwargs):
        self.calls += 1
        self.started.set()
        assert self.release.wait(TIMEOUT_S), "decode never released"
        return self.real(*args, **kwargs)


def _wait(pred, timeout_s: float = TIMEOUT_S) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.01)
    return pred()


def test_poses_are_stored_while_a_cloud_is_being_decoded(isolated_pair, monkeypatch):
    # the decode is held until the poses are in (zenoh-python already runs each subscriber's
    # callback in its own thread; this guards our two workers against sharing one queue)
    a_cfg, b_cfg = _cfgs(isolated_pair, cloud_min_interval_s=0.0)
    blocker = _BlockingDecode(codec.decode_cloud)
    monkeypatch.setattr(codec, "decode_cloud", blocker)
    store = InputStore(b_cfg, stamp_clock=lambda: 1e6)
    with (
        open_session(a_cfg) as sa,
        open_session(b_cfg) as sb,
        InputSubscriber(sb, b_cfg, store, query_latest=False),
    ):
        pub = sa.declare_publisher("rx/target/pose")
        t = iter(np.arange(100.0, 200.0, 0.05))
        # the link is up once a pose gets through
        assert _wait(lambda: pub.put(_pose(float(next(t)))) or store.latest_pose() is not None)
        sa.put("rx/map/cloud", codec.encode_cloud(_cloud(5000, 1), 10.0, "map"))
        assert blocker.started.wait(TIMEOUT_S)
        before = store.counters()["rx/target/pose"]["accepted"]
        stamps = [float(next(t)) for _ in range(10)]
        for s in stamps:
            pub.put(_pose(s))
        try:
            assert store.wait_until(
                lambda st: abs(st.latest_pose().stamp_s - stamps[-1]) < 1e-6, TIMEOUT_S
            )
            # every one of the 10 stored while the decode is held (a pose the link-up loop
            # sent just before may still land after ``before`` was read: >=, and the stamps)
            assert store.counters()["rx/target/pose"]["accepted"] >= before + 10
            stored = {round(p.stamp_s, 6) for p in store.pose_history()}
            assert {round(x, 6) for x in stamps} <= stored
            assert store.map_cloud() is None  # the map decode is still held
        finally:
            blocker.release.set()
        assert store.wait_until(lambda st: st.map_cloud() is not None, TIMEOUT_S)


def test_each_cloud_key_keeps_only_its_latest_payload(isolated_pair, monkeypatch):
    # issue 12: every 2M-point cloud at 5 Hz was queued (zenoh's per-subscriber callback
    # thread) and decoded in turn; RSS grew to 1.35 GB
    a_cfg, b_cfg = _cfgs(isolated_pair, cloud_min_interval_s=0.0)
    blocker = _BlockingDecode(codec.decode_cloud)
    monkeypatch.setattr(codec, "decode_cloud", blocker)
    store = InputStore(b_cfg, stamp_clock=lambda: 1e6)
    clouds = [_cloud(2000, i) for i in range(6)]
    with (
        open_session(a_cfg) as sa,
        open_session(b_cfg) as sb,
        InputSubscriber(sb, b_cfg, store, query_latest=False) as sub,
    ):
        # BLOCK: a publisher that drops under congestion (zenoh's default for put) could
        # lose one of the burst before the receiver ever sees it; this counts the receiver
        pub = sa.declare_publisher("rx/map/cloud", congestion_control=zenoh.CongestionControl.BLOCK)
        t = iter(np.arange(100.0, 200.0, 0.05))
        assert _wait(
            lambda: (
                sa.put("rx/target/pose", _pose(float(next(t)))) or store.latest_pose() is not None
            )
        )
        pub.put(codec.encode_cloud(clouds[0], 1.0, "map"))
        assert blocker.started.wait(TIMEOUT_S)  # the first is being decoded (held)
        for i, c in enumerate(clouds[1:], start=2):
            pub.put(codec.encode_cloud(c, float(i), "map"))
        assert _wait(lambda: store.counters()["rx/map/cloud"]["received"] == 6)
        blocker.release.set()
        assert sub.receiver.drain(TIMEOUT_S)
    c = store.counters()["rx/map/cloud"]
    assert blocker.calls == 2  # the one in progress and the latest; four never decoded
    assert c["superseded"] == 4 and c["accepted"] == 2
    np.testing.assert_array_equal(store.map_cloud()[1].xyz, clouds[-1].xyz)


def test_clouds_are_decoded_at_most_once_per_interval(isolated_pair):
    a_cfg, b_cfg = _cfgs(isolated_pair, cloud_min_interval_s=0.5)
    store = InputStore(b_cfg, stamp_clock=lambda: 1e6)
    with (
        open_session(a_cfg) as sa,
        open_session(b_cfg) as sb,
        InputSubscriber(sb, b_cfg, store, query_latest=False) as sub,
    ):
        pub = sa.declare_publisher("rx/target/cloud")
        t = iter(np.arange(100.0, 200.0, 0.05))
        assert _wait(
            lambda: (
                sa.put("rx/target/pose", _pose(float(next(t)))) or store.latest_pose() is not None
            )
        )
        t0 = time.monotonic()
        i = 0
        while time.monotonic() - t0 < 1.2:  # ~60 different clouds in 1.2 s
            i += 1
            pub.put(codec.encode_cloud(_cloud(200, i), float(i), "actor"))
            time.sleep(0.02)
        assert _wait(lambda: store.counters()["rx/target/cloud"]["received"] == i)
        assert sub.receiver.drain(TIMEOUT_S)
    c = store.counters()["rx/target/cloud"]
    # decoded at t0, +0.5, +1.0 and once more for the last one waiting: 3-4, never 60
    assert 2 <= c["accepted"] <= 4, c
    assert c["accepted"] + c["superseded"] == i
    assert store.actor_cloud()[1].xyz.shape == (200, 3)


def test_an_oversized_payload_is_rejected_before_it_is_held(monkeypatch, isolated_pair):
    a_cfg, b_cfg = _cfgs(isolated_pair, cloud_min_interval_s=0.0, max_payload_bytes=100_000)
    calls = []
    real = codec.decode_cloud
    monkeypatch.setattr(codec, "decode_cloud", lambda *a, **k: calls.append(1) or real(*a, **k))
    store = InputStore(b_cfg, stamp_clock=lambda: 1e6)
    with (
        open_session(a_cfg) as sa,
        open_session(b_cfg) as sb,
        InputSubscriber(sb, b_cfg, store, query_latest=False) as sub,
    ):
        t = iter(np.arange(100.0, 200.0, 0.05))
        assert _wait(
            lambda: (
                sa.put("rx/target/pose", _pose(float(next(t)))) or store.latest_pose() is not None
            )
        )
        sa.put("rx/map/cloud", codec.encode_cloud(_cloud(10_000, 1), 1.0, "map"))  # 160 kB
        sa.put("rx/target/pose", b"\x00\x01\x00\x00" + bytes(70_000))
        assert _wait(
            lambda: (
                store.counters()["rx/map/cloud"]["rejected_total"] == 1
                and store.counters()["rx/target/pose"]["rejected_total"] == 1
            )
        )
        assert sub.receiver.drain(TIMEOUT_S)
    assert calls == []  # never decoded
    assert store.counters()["rx/map/cloud"]["rejected"] == {"cdr": 1}
    assert store.counters()["rx/target/pose"]["rejected"] == {"cdr": 1}
