"""InputStore: validation counters, stamp checks, history, cloud versions (no zenoh here)."""

from __future__ import annotations

import dataclasses
import logging

import numpy as np

from darhp.comms import codec
from darhp.comms.config import CommsConfig, LimitsConfig
from darhp.comms.inputs import InputStore
from darhp.planner.cloud import RgbCloud
from darhp.planner.geometry import Pose, StampedPose


class FakeClock:
    def __init__(self, t: float = 1000.0) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t


def _pose(t: float, x: float = 0.0) -> bytes:
    return codec.encode_pose(StampedPose(t, Pose.from_xyz_yaw(np.array([x, 0.0, 0.0]))), "map")


def _cloud(n: int = 10, seed: int = 0) -> RgbCloud:
    rng = np.random.default_rng(seed)
    return RgbCloud(
        rng.normal(size=(n, 3)).astype(np.float32), rng.integers(0, 256, (n, 3), dtype=np.uint8)
    )


def _store(**limits) -> tuple[InputStore, FakeClock, FakeClock]:
    cfg = CommsConfig(namespace="d1", limits=dataclasses.replace(LimitsConfig(), **limits))
    mono, wall = FakeClock(50.0), FakeClock(1000.0)
    return InputStore(cfg, clock=mono, stamp_clock=wall), mono, wall


def test_counters_use_namespaced_keys_and_reasons():
    store, _, _ = _store()
    assert store.offer_pose(_pose(999.0))
    assert not store.offer_pose(b"\x00\x01\x00\x00garbage")
    assert not store.offer_pose(
        codec.encode_pose(StampedPose(999.5, Pose.from_xyz_yaw(np.zeros(3))), "odom")
    )
    assert not store.offer_map_cloud(_pose(999.0))  # a pose on the map key: wrong type
    c = store.counters()
    assert c["d1/target/pose"]["accepted"] == 1
    assert c["d1/target/pose"]["rejected"] == {"cdr": 1, "frame_id": 1}
    assert c["d1/map/cloud"]["rejected"] == {"cdr": 1}
    assert c["d1/target/cloud"]["rejected_total"] == 0


def test_future_and_out_of_order_stamps_are_rejected():
    store, mono, wall = _store(future_stamp_tolerance_s=0.5)
    assert not store.offer_pose(_pose(1000.6))  # 0.6 s ahead of the stamp clock
    assert store.offer_pose(_pose(1000.4))
    assert not store.offer_pose(_pose(1000.4))  # duplicate
    assert not store.offer_pose(_pose(1000.1))  # older
    mono.t = 51.0
    assert store.offer_pose(_pose(1000.45))
    rej = store.counters()["d1/target/pose"]["rejected"]
    assert rej == {"stamp_future": 1, "stamp_order": 2}
    assert store.last_pose_received_s == 51.0
    assert [p.stamp_s for p in store.pose_history()] == [1000.4, 1000.45]


def test_restarted_source_resets_history_after_consecutive_old_poses():
    store, _, _ = _store(out_of_order_reset_count=3)
    assert store.offer_pose(_pose(900.0))
    assert not store.offer_pose(_pose(10.0))
    assert not store.offer_pose(_pose(11.0))
    assert store.offer_pose(_pose(12.0))  # third old pose in a row: source restarted
    assert [p.stamp_s for p in store.pose_history()] == [12.0]


def test_history_length_and_age():
    store, _, _ = _store(pose_history_length=5, pose_history_max_age_s=2.0)
    for i in range(10):
        assert store.offer_pose(_pose(990.0 + 0.5 * i, x=i))
    hist = store.pose_history()
    # length 5 keeps stamps 992.5..994.5; the age limit 2 s keeps those >= 992.5
    assert [p.stamp_s for p in hist] == [992.5, 993.0, 993.5, 994.0, 994.5]
    assert store.latest_pose().pose.p_enu_m[0] == 9.0
    store2, _, _ = _store(pose_history_length=50, pose_history_max_age_s=1.0)
    for i in range(10):
        store2.offer_pose(_pose(990.0 + 0.5 * i))
    assert [p.stamp_s for p in store2.pose_history()] == [993.5, 994.0, 994.5]


def test_map_versions_and_republication():
    store, _, _ = _store()
    assert store.map_cloud() is None
    a, b = _cloud(10, 1), _cloud(20, 2)
    assert store.offer_map_cloud(codec.encode_cloud(a, 5.0, "map"))
    v1, got = store.map_cloud()
    np.testing.assert_array_equal(got.xyz, a.xyz)
    assert store.offer_map_cloud(codec.encode_cloud(a, 5.0, "map"))  # same stamp: unchanged
    assert store.map_cloud()[0] == v1
    assert store.offer_actor_cloud(codec.encode_cloud(b, 6.0, "actor"))
    assert store.offer_map_cloud(codec.encode_cloud(b, 7.0, "map"))
    v2, got = store.map_cloud()
    assert v2 > v1 and len(got) == 20
    assert not store.offer_map_cloud(codec.encode_cloud(a, 6.5, "map"))  # older map
    assert not store.offer_actor_cloud(codec.encode_cloud(a, 8.0, "map"))  # wrong frame
    c = store.counters()
    assert c["d1/map/cloud"] | {"last_received_s": None} == {
        "accepted": 2,
        "rejected": {"stamp_order": 1},
        "rejected_total": 1,
        "unchanged": 1,
        "last_received_s": None,
    }
    assert c["d1/target/cloud"]["rejected"] == {"frame_id": 1}


def test_rejections_are_logged_rate_limited(caplog):
    store, mono, _ = _store(reject_log_interval_s=5.0)
    with caplog.at_level(logging.WARNING, logger="darhp.comms.inputs"):
        for _ in range(10):
            store.offer_pose(b"bad")
        mono.t += 6.0
        store.offer_pose(b"bad")
    msgs = [r.getMessage() for r in caplog.records]
    assert len(msgs) == 2
    assert "d1/target/pose" in msgs[0] and "[cdr]" in msgs[0]
    assert "9 more since the last report" in msgs[1]
    assert store.counters()["d1/target/pose"]["rejected"] == {"cdr": 11}


def test_offer_never_raises_on_random_bytes():
    store, _, _ = _store()
    rng = np.random.default_rng(7)
    good = codec.encode_cloud(_cloud(50), 1.0, "map")
    for i in range(300):
        blob = bytearray(good)
        idx = rng.integers(0, len(blob), size=int(rng.integers(1, 20)))
        blob[idx[0] :] = (
            blob[idx[0] :][: int(rng.integers(0, len(blob)))] if i % 3 == 0 else blob[idx[0] :]
        )
        for j in idx:
            if j < len(blob):
                blob[j] = int(rng.integers(0, 256))
        store.offer_map_cloud(bytes(blob))
        store.offer_pose(bytes(blob[:80]))
    c = store.counters()
    assert (
        c["d1/map/cloud"]["accepted"]
        + c["d1/map/cloud"]["rejected_total"]
        + c["d1/map/cloud"]["unchanged"]
        == 300
    )
