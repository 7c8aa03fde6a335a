"""``darhp sim world`` publishing loop: the clouds and every observation reach a subscriber."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from darhp.comms.inputs import InputStore, InputSubscriber
from darhp.comms.session import open_session
from darhp.sim.world.actor import ObservationModel
from darhp.sim.world.publisher import run_world
from darhp.sim.world.world import make_world

TIMEOUT_S = 15.0


def test_world_publishes_clouds_and_every_observation_once(isolated_pair, wait_for):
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


def test_sim_world_cli_stops_cleanly_on_sigint(free_port, tmp_path):
    import os
    import signal
    import subprocess
    import sys

    from darhp.comms.config import CommsConfig, ZenohConfig

    port = free_port()
    cfg_file = tmp_path / "darhp.toml"
    cfg_file.write_text(
        '[comms]\nnamespace = "cliw"\n[comms.zenoh]\nauto_discovery = false\ngossip_scouting = false\n'
        f'listen_endpoints = ["tcp/127.0.0.1:{port}"]\n'
    )
    sub_cfg = CommsConfig(
        namespace="cliw",
        zenoh=ZenohConfig(
            auto_discovery=False,
            gossip_scouting=False,
            connect_endpoints=(f"tcp/127.0.0.1:{port}",),
        ),
    )
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "darhp.cli",
            "sim",
            "world",
            "--points",
            "2000",
            "--duration",
            "120",
            "--rate-hz",
            "20",
            "--config",
            str(cfg_file),
        ],
        stdout=subprocess.PIPE,
        text=True,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )
    try:
        assert proc.stdout is not None
        assert "world: 2000 map points" in proc.stdout.readline()
        store = InputStore(sub_cfg)
        with open_session(sub_cfg) as s, InputSubscriber(s, sub_cfg, store):
            # the map comes by query at once; poses keep coming at 20 Hz
            assert store.wait_until(
                lambda st: (
                    st.map_cloud() is not None
                    and st.counters()["cliw/target/pose"]["accepted"] >= 5
                ),
                TIMEOUT_S,
            )
        proc.send_signal(signal.SIGINT)
        out, _ = proc.communicate(timeout=TIMEOUT_S)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0
    assert "published" in out
    assert len(store.map_cloud()[1]) == 2000


def test_the_default_origin_boots_px4_sitl_five_metres_behind_the_actor():
    from darhp.planner.frames import geodetic_to_ned_m, ned_to_enu
    from darhp.sim.world.publisher import PX4_SITL_HOME, START_BEHIND_M, default_origin

    world = make_world(0, points=2000, duration_s=10.0)
    o = default_origin(world)
    # where PX4's home (local 0) lands in the map: minus the map origin's local ENU position
    boot = -ned_to_enu(geodetic_to_ned_m(*PX4_SITL_HOME, o.lat_deg, o.lon_deg, o.alt_amsl_m))
    actor = world.track.pose_at(0.0)
    d = actor.p_enu_m[:2] - boot[:2]
    assert np.linalg.norm(d) == pytest.approx(START_BEHIND_M, abs=1e-6) and boot[
        2
    ] == pytest.approx(0.0, abs=1e-6)
    walk = actor.rotation[:2, 0]
    assert float(np.dot(d, walk)) == pytest.approx(
        START_BEHIND_M * np.linalg.norm(walk), abs=1e-6
    )  # behind it
