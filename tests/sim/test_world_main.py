"""``darhp sim world`` publishing loop: the clouds and every observation reach a subscriber."""

from __future__ import annotations

import threading

import numpy as np

from comms.inputs import InputStore, InputSubscriber
from comms.session import open_session
from sim.actor import ObservationModel
from sim.world import make_world
from sim.world_main import run_world
from tests.comms.conftest import isolated_pair
from tests.comms.test_session import TIMEOUT_S, wait_for


def test_world_publishes_clouds_and_every_observation_once():
    world = make_world(3, points=2000, duration_s=1.5)
    observer = ObservationModel(rate_hz=20.0, seed=3)
    a_cfg, b_cfg = isolated_pair("w")
    origin = 1_000_000.0  # stamps = origin + sim time
    store = InputStore(b_cfg, stamp_clock=lambda: origin + 100.0)
    with open_session(a_cfg) as sa, open_session(b_cfg) as sb, InputSubscriber(sb, b_cfg, store):
        got: list[float] = []
        sub = sb.declare_subscriber("w/target/pose", lambda s: got.append(1.0))
        assert wait_for(lambda: len(got) > 0, action=lambda: sa.put("w/target/pose", b"probe"))
        sub.undeclare()
        stop = threading.Event()
        stats = run_world(
            sa,
            a_cfg,
            world,
            observer,
            duration_s=1.5,
            tick_hz=20.0,
            map_period_s=0.5,
            stamp_origin_s=origin,
            stop=stop,
        )
        assert stats.poses == 31  # samples k / 20 for k = 0..30
        assert stats.map_publications >= 3
        assert store.wait_until(
            lambda s: s.counters()["w/target/pose"]["accepted"] == 31, TIMEOUT_S
        )
    hist = store.pose_history()
    stamps = np.array([p.stamp_s for p in hist]) - origin
    np.testing.assert_allclose(stamps, np.arange(31) / 20.0, atol=1e-6)
    for p in hist:  # noise-free observer: the true pose at the stamp
        truth = world.track.pose_at(p.stamp_s - origin)
        np.testing.assert_allclose(p.pose.p_enu_m, truth.p_enu_m, atol=1e-9)
    np.testing.assert_array_equal(store.map_cloud()[1].xyz, world.background.xyz)
    np.testing.assert_array_equal(store.actor_cloud()[1].rgb, world.actor_body.rgb)
    # re-published clouds carry the same stamp: counted as unchanged, not as new versions
    assert store.counters()["w/map/cloud"]["accepted"] == 1
    assert store.counters()["w/target/cloud"]["rejected_total"] == 0
