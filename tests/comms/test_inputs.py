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


def test_restarted_source_resets_history_after_a_consistent_run_over_time():
    store, mono, _ = _store(out_of_order_reset_count=3, history_reset_min_s=1.0)
    assert store.offer_pose(_pose(900.0))
    assert not store.offer_pose(_pose(10.0))
    mono.t += 0.5
    assert not store.offer_pose(_pose(10.5))
    mono.t += 0.5
    assert store.offer_pose(_pose(11.0))  # third consistent old pose, 1 s after the first
    assert [p.stamp_s for p in store.pose_history()] == [10.0, 10.5, 11.0]
    c = store.counters()["d1/target/pose"]
    assert c["resets"] == 1 and c["rejected"] == {"stamp_order": 2} and c["accepted"] == 2


def test_a_restarted_source_resets_the_history_and_counts_stay_exact():
    store, mono, _ = _store(out_of_order_reset_count=3, history_reset_min_s=1.0)
    assert store.offer_pose(_pose(990.0))
    assert not store.offer_pose(_pose(980.0))  # stamp_order
    assert not store.offer_pose(_pose(991.0, x=500.0))  # implausible_speed (counted after it)
    for i, t in enumerate(
        (985.0, 985.5, 986.0)
    ):  # a restarted source: older, consistent, over 1.2 s
        assert store.offer_pose(_pose(t)) == (i == 2)
        mono.t += 0.6
    c = store.counters()["d1/target/pose"]
    # the pose completing the reset is accepted, not rejected: under its own reason
    assert c["rejected"] == {"stamp_order": 3, "implausible_speed": 1} and c["resets"] == 1
    assert c["received"] == c["accepted"] + c["rejected_total"] == 6
    assert [p.stamp_s for p in store.pose_history()] == [985.0, 985.5, 986.0]


def test_a_burst_of_stale_poses_never_wipes_the_history():
    # issue 12: 20 poses with old stamps cleared the history
    store, mono, _ = _store()  # defaults: 20 poses over >= 1 s
    for i in range(10):
        assert store.offer_pose(_pose(990.0 + 0.1 * i, x=0.1 * i))
    for i in range(200):  # a replayed burst: consistent, but within 0.2 s
        mono.t += 0.001
        assert not store.offer_pose(_pose(500.0 + 0.1 * i, x=0.1 * i))
    assert len(store.pose_history()) == 10
    # a slow stale stream interleaved with the live source: every fresh pose breaks the run
    for i in range(40):
        mono.t += 0.1
        store.offer_pose(_pose(600.0 + 0.1 * i, x=0.1 * i))
        if i % 5 == 0:
            assert store.offer_pose(_pose(991.0 + 0.01 * i, x=1.0))
    assert store.latest_pose().stamp_s > 991.0
    assert store.counters()["d1/target/pose"]["resets"] == 0


def test_implausible_positions_and_speeds_are_rejected():
    store, mono, _ = _store(max_pose_speed_m_s=10.0, pose_reach_m=50.0)
    assert not store.offer_pose(_pose(990.0, x=1e30))  # finite, but absurd
    assert store.offer_pose(_pose(990.0, x=0.0))
    assert not store.offer_pose(_pose(990.1, x=5.0))  # 50 m/s
    assert store.offer_pose(_pose(990.2, x=1.5))  # 7.5 m/s from the latest accepted
    store.set_pose_regions([(np.array([-60.0, -60.0, 0.0]), np.array([60.0, 60.0, 20.0]))])
    assert not store.offer_pose(_pose(1000.0, x=200.0))  # 90 m beyond the grown box
    assert store.offer_pose(_pose(1000.0, x=90.0))  # inside the box grown by 50 m, 9 m/s
    rej = store.counters()["d1/target/pose"]["rejected"]
    assert rej == {"implausible_position": 2, "implausible_speed": 1}
    assert store.latest_pose().pose.p_enu_m[0] == 90.0


def test_the_map_box_counts_as_a_plausible_region():
    store, _, _ = _store(pose_reach_m=10.0)
    store.set_pose_regions([(np.zeros(3), np.ones(3))])
    far = RgbCloud(
        np.array([[500.0, 0, 0], [520.0, 10, 5]], np.float32), np.zeros((2, 3), np.uint8)
    )
    assert not store.offer_pose(_pose(990.0, x=515.0))
    assert store.offer_map_cloud(codec.encode_cloud(far, 5.0, "map"))
    assert store.offer_pose(_pose(990.5, x=515.0))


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
        "received": 4,
        "superseded": 0,
        "dropped": 0,
        "resets": 0,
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
    assert "9 more like this" in msgs[1]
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


def test_a_map_replacement_does_not_stick_when_the_real_source_keeps_publishing():
    # issue 12: one valid cloud with a newer stamp replaced the map for good
    store, _, _ = _store(cloud_reclaim_count=3)
    real, bogus = _cloud(30, 1), _cloud(30, 2)
    real_payload = codec.encode_cloud(real, 100.0, "map")
    assert store.offer_map_cloud(real_payload)
    assert store.cloud_entry("map_cloud").taken == "first"
    assert store.offer_map_cloud(codec.encode_cloud(bogus, 200.0, "map"))
    assert store.cloud_entry("map_cloud").taken == "newer"
    assert not store.offer_map_cloud(real_payload)  # the real source re-publishes
    assert not store.offer_map_cloud(real_payload)
    assert store.offer_map_cloud(real_payload)  # third receipt: taken back
    e = store.cloud_entry("map_cloud")
    assert e.taken == "reclaimed" and e.stamp_s == 100.0
    np.testing.assert_array_equal(e.cloud.xyz, real.xyz)
    c = store.counters()["d1/map/cloud"]
    assert c["resets"] == 1 and c["rejected"] == {"stamp_order": 2}


def test_a_stored_cloud_that_is_re_published_keeps_its_place():
    store, _, _ = _store(cloud_reclaim_count=2)
    real, other = _cloud(30, 1), _cloud(30, 2)
    assert store.offer_map_cloud(codec.encode_cloud(real, 100.0, "map"))
    old = codec.encode_cloud(other, 50.0, "map")
    for _ in range(5):  # an older cloud keeps coming, but so does the stored one
        assert not store.offer_map_cloud(old)
        assert store.offer_map_cloud(codec.encode_cloud(real, 100.0, "map"))
    np.testing.assert_array_equal(store.map_cloud()[1].xyz, real.xyz)


def test_an_unchanged_cloud_is_recognised_before_decoding(monkeypatch):
    store, _, _ = _store()
    a = _cloud(1000, 3)
    assert store.offer_map_cloud(codec.encode_cloud(a, 5.0, "map"))
    calls = []
    real_decode = codec.decode_cloud
    monkeypatch.setattr(
        codec, "decode_cloud", lambda *a, **k: calls.append(1) or real_decode(*a, **k)
    )
    version = store.map_cloud()[0]
    assert store.offer_map_cloud(codec.encode_cloud(a, 9.0, "map"))  # same content, new stamp
    assert calls == [] and store.map_cloud()[0] == version
    assert store.counters()["d1/map/cloud"]["unchanged"] == 1


def test_actor_clouds_are_reduced_as_the_planner_would_reduce_them():
    from darhp.planner.render import RenderParams, prepare_actor

    params = RenderParams()
    cfg = CommsConfig()
    store = InputStore(cfg, stamp_clock=lambda: 1e9, actor_voxel_m=params.actor_voxel_m)
    rng = np.random.default_rng(4)
    body = RgbCloud(
        (rng.normal(size=(50_000, 3)) * [0.2, 0.2, 0.5]).astype(np.float32),
        rng.integers(0, 256, (50_000, 3), dtype=np.uint8),
    )
    assert store.offer_actor_cloud(codec.encode_cloud(body, 1.0, "actor"))
    e = store.cloud_entry("target_cloud")
    assert e.received_points == 50_000 and len(e.cloud) < 20_000
    # what the planner renders from the stored cloud is exactly what it renders from the raw one
    for got, want in zip(prepare_actor(e.cloud, params), prepare_actor(body, params)):
        np.testing.assert_array_equal(got, want)


def test_every_received_payload_is_counted_once():
    store, mono, _ = _store()
    rng = np.random.default_rng(5)
    good = codec.encode_cloud(_cloud(20), 1.0, "map")
    n = 0
    for i in range(200):
        blob = bytearray(good if i % 2 else _pose(990.0 + i * 0.01))
        for j in rng.integers(0, len(blob), size=3):
            blob[j] = int(rng.integers(0, 256))
        kind = ("target_pose", "map_cloud", "target_cloud")[i % 3]
        store.offer(kind, bytes(blob))
        n += 1
    total = 0
    for c in store.counters().values():
        assert (
            c["received"]
            == c["accepted"] + c["rejected_total"] + c["unchanged"] + c["superseded"] + c["dropped"]
        )
        total += c["received"]
    assert total == n
