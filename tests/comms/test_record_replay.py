"""record -> bag (rosbags can open it) -> replay -> the identical stream, and the CLI paths."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from rosbags.rosbag2 import Reader, StoragePlugin, Writer

from darhp.commands.replay import parse_remaps
from darhp.comms import codec
from darhp.comms.bagcheck import verify_bag
from darhp.comms.config import CommsConfig, ZenohConfig
from darhp.comms.inputs import InputPublisher, InputStore, InputSubscriber
from darhp.comms.record import RecordStats, record_bag
from darhp.comms.replay import replay_bag, restamp
from darhp.comms.session import open_session
from darhp.planner.cloud import RgbCloud
from darhp.planner.geometry import Pose, StampedPose

TIMEOUT_S = 15.0


def _cloud(n: int, seed: int) -> RgbCloud:
    rng = np.random.default_rng(seed)
    return RgbCloud(
        rng.normal(size=(n, 3)).astype(np.float32), rng.integers(0, 256, (n, 3), dtype=np.uint8)
    )


def _read_bag(path: Path) -> list[tuple[str, str, bytes]]:
    with Reader(path) as r:
        return [(c.topic, c.msgtype, bytes(raw)) for c, _, raw in r.messages()]


def _record_stream(isolated_pair, wait_for, bag: Path, storage: str) -> list[tuple[str, bytes]]:
    """Publish a stream (probe poses, clouds, 30 poses) while record_bag runs; return what
    was sent as (topic, payload) in order."""
    a_cfg, b_cfg = isolated_pair("rec")
    sent: list[tuple[str, bytes]] = []
    stats = RecordStats()
    stop = threading.Event()
    t0 = time.time() - 100.0
    with (
        open_session(a_cfg) as sa,
        open_session(b_cfg) as sb,
        InputPublisher(sa, a_cfg, serve_latest=False) as pub,
    ):
        ready = threading.Event()
        th = threading.Thread(
            target=record_bag,
            args=(sb, b_cfg, bag),
            kwargs={"stop": stop, "storage": storage, "on_ready": ready.set, "stats": stats},
        )
        th.start()
        assert ready.wait(TIMEOUT_S)
        k = iter(range(1000))

        def probe() -> None:
            sent.append(
                (
                    "/target/pose",
                    pub.publish_pose(
                        StampedPose(t0 + 0.001 * next(k), Pose.from_xyz_yaw(np.zeros(3)))
                    ),
                )
            )

        assert wait_for(lambda: stats.messages.get("/target/pose", 0) >= 1, action=probe)
        sent.append(("/map/cloud", pub.publish_map(_cloud(5000, 1), t0 + 1.0)))
        sent.append(("/target/cloud", pub.publish_actor_cloud(_cloud(300, 2), t0 + 1.0)))
        for i in range(30):
            sp = StampedPose(
                t0 + 2.0 + 0.02 * i, Pose.from_xyz_yaw(np.array([0.1 * i, 0.0, 1.5]), 0.01 * i)
            )
            sent.append(("/target/pose", pub.publish_pose(sp)))
            threading.Event().wait(0.005)  # a stream, not a burst: keeps real inter-arrival gaps
        assert wait_for(lambda: sum(stats.messages.values()) >= len(sent))
        stop.set()
        th.join(TIMEOUT_S)
        assert not th.is_alive()
    return sent


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_record_then_replay_gives_the_identical_stream(isolated_pair, wait_for, tmp_path, storage):
    bag = tmp_path / "bag"
    sent = _record_stream(isolated_pair, wait_for, bag, storage)
    recorded = _read_bag(bag)  # rosbags opens it
    for topic in ("/target/pose", "/map/cloud", "/target/cloud"):
        rec = [p for t, _, p in recorded if t == topic]
        snt = [p for t, p in sent if t == topic]
        # per topic in order and byte-identical; only early probes may miss the recorder
        assert rec and rec == snt[len(snt) - len(rec) :], topic
    types = {t: ty for t, ty, _ in recorded}
    assert types == {
        "/target/pose": codec.POSE_STAMPED,
        "/map/cloud": codec.POINT_CLOUD2,
        "/target/cloud": codec.POINT_CLOUD2,
    }
    with Reader(bag) as r:
        assert r.message_count == len(recorded)
    # darhp record writes the MCAP checksums rosbags leaves at 0 (chunks, data section, summary)
    assert verify_bag(bag) >= (3 if storage == "mcap" else 1)

    c_cfg, d_cfg = isolated_pair("rp")
    got: list[tuple[str, bytes]] = []
    with open_session(c_cfg) as sc, open_session(d_cfg) as sd:
        sub = sd.declare_subscriber(
            "rp/**", lambda s: got.append((str(s.key_expr), s.payload.to_bytes()))
        )
        store = InputStore(d_cfg)
        with InputSubscriber(sd, d_cfg, store, query_latest=False):
            assert wait_for(
                lambda: any(k == "rp/probe" for k, _ in got),
                action=lambda: sc.put("rp/probe", b"x"),
            )
            got.clear()
            stats = replay_bag(sc, c_cfg, bag, rate=4.0, progress=False)
            got_streams = lambda: [(k, p) for k, p in got if k != "rp/probe"]  # noqa: E731
            assert wait_for(lambda: len(got_streams()) >= len(recorded))
        sub.undeclare()
    n_poses = sum(1 for t, _, _ in recorded if t == "/target/pose")
    assert stats.published == {"rp/target/pose": n_poses, "rp/map/cloud": 1, "rp/target/cloud": 1}
    for topic in ("/target/pose", "/map/cloud", "/target/cloud"):
        assert [p for k, p in got_streams() if k == "rp" + topic] == [
            p for t, _, p in recorded if t == topic
        ]
    # and the decoded stream is the one that was published
    poses = [codec.decode_pose(p) for t, _, p in recorded if t == "/target/pose"]
    hist = store.pose_history()
    assert [h.stamp_s for h in hist] == [p.stamp_s for p in poses][-len(hist) :]
    np.testing.assert_array_equal(store.map_cloud()[1].xyz, _cloud(5000, 1).xyz)


def test_replay_start_remap_rate0_and_loop_with_restamp(isolated_pair, wait_for, tmp_path):
    bag = tmp_path / "bag"
    ts = codec.typestore()
    with Writer(
        bag, version=9, storage_plugin=StoragePlugin.SQLITE3
    ) as w:  # as `ros2 bag record` would
        conn = w.add_connection("/vicon/actor", codec.POSE_STAMPED, typestore=ts)
        other = w.add_connection("/chatter", codec.STRING, typestore=ts)
        for i in range(10):
            sp = StampedPose(50.0 + i, Pose.from_xyz_yaw(np.array([i, 0.0, 0.0])))
            w.write(conn, int((50.0 + i) * 1e9), codec.encode_pose(sp, "map"))
            w.write(other, int((50.0 + i) * 1e9), codec.encode_status({"i": i}))
    a_cfg, b_cfg = isolated_pair()
    got: list[bytes] = []
    stop = threading.Event()
    with open_session(a_cfg) as sa, open_session(b_cfg) as sb:
        sub = sb.declare_subscriber("ns/target/pose", lambda s: got.append(s.payload.to_bytes()))
        assert wait_for(lambda: len(got) > 0, action=lambda: sa.put("ns/target/pose", b"probe"))
        got.clear()
        stats = replay_bag(
            sa,
            a_cfg,
            bag,
            rate=0.0,
            start_s=4.5,
            remaps=parse_remaps(["/vicon/actor:=ns/target/pose"]),
            topics=["/vicon/actor"],
            progress=False,
        )
        assert stats.published == {"ns/target/pose": 5}
        real = lambda: [p for p in got if p != b"probe"]  # noqa: E731
        assert wait_for(lambda: len(real()) >= 5)
        assert [codec.decode_pose(p).stamp_s for p in real()] == [55.0, 56.0, 57.0, 58.0, 59.0]
        got.clear()

        # --loop --restamp: stop after the second pass; stamps keep increasing across passes
        def stopper() -> None:
            assert wait_for(lambda: len(real()) >= 7)
            stop.set()

        th = threading.Thread(target=stopper)
        th.start()
        clock = iter(range(1, 10**6))
        replay_bag(
            sa,
            a_cfg,
            bag,
            rate=0.0,
            start_s=8.0,
            loop=True,
            do_restamp=True,
            stop=stop,
            remaps={"/vicon/actor": "ns/target/pose"},
            topics=["/vicon/actor"],
            progress=False,
            wall_ns=lambda: int(1000e9) + next(clock) * int(10e9),
        )
        th.join()
        sub.undeclare()
    stamps = [codec.decode_pose(p).stamp_s for p in real()]
    assert all(b > a for a, b in zip(stamps, stamps[1:])), stamps
    assert stamps[0] >= 1000.0


def test_restamp_shifts_only_the_header_stamp():
    sp = StampedPose(10.5, Pose.from_xyz_yaw(np.array([1.0, 2.0, 3.0])))
    out = codec.decode_pose(restamp(codec.encode_pose(sp, "map"), int(2.75e9)))
    assert out.stamp_s == 13.25
    np.testing.assert_array_equal(out.pose.p_enu_m, sp.pose.p_enu_m)
    with pytest.raises(ValueError, match="expected /topic:=key"):
        parse_remaps(["/a=b"])


def _toml(path: Path, port: int) -> Path:
    path.write_text(
        '[comms]\nnamespace = "cli"\n[comms.zenoh]\nauto_discovery = false\ngossip_scouting = false\n'
        f'connect_endpoints = ["tcp/127.0.0.1:{port}"]\n'
    )
    return path


def test_record_cli_closes_the_bag_on_sigint(free_port, wait_for, tmp_path):
    port = free_port()
    cfg_file = _toml(tmp_path / "darhp.toml", port)
    pub_cfg = CommsConfig(
        namespace="cli",
        zenoh=ZenohConfig(
            auto_discovery=False, gossip_scouting=False, listen_endpoints=(f"tcp/127.0.0.1:{port}",)
        ),
    )
    bag = tmp_path / "out"
    sent: set[bytes] = set()
    with open_session(pub_cfg) as s, InputPublisher(s, pub_cfg, serve_latest=False) as pub:
        proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "darhp.cli",
                "record",
                str(bag),
                "--config",
                str(cfg_file),
                "--duration",
                "60",
            ],
            stdout=subprocess.PIPE,
            text=True,
            env={**os.environ, "PYTHONUNBUFFERED": "1"},
        )
        try:
            assert proc.stdout is not None
            line = proc.stdout.readline()
            assert "recording into" in line
            assert wait_for(lambda: len(s.info.peers_zid()) > 0)
            t0 = time.time() - 10
            for i in range(40):
                sent.add(
                    pub.publish_pose(StampedPose(t0 + 0.01 * i, Pose.from_xyz_yaw(np.zeros(3))))
                )
                threading.Event().wait(0.01)
            proc.send_signal(signal.SIGINT)
            out, _ = proc.communicate(timeout=TIMEOUT_S)
        finally:
            if proc.poll() is None:
                proc.kill()
    assert proc.returncode == 0
    assert "wrote" in out
    recorded = _read_bag(bag)
    assert recorded, "the recorder saw none of the 40 poses"
    assert {t for t, _, _ in recorded} == {"/target/pose"}
    assert {p for _, _, p in recorded} <= sent


def test_replay_waits_for_its_receiver_and_loses_nothing(isolated_pair, wait_for, tmp_path):
    bag = tmp_path / "bag"
    ts = codec.typestore()
    with Writer(bag, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        cp = w.add_connection("/target/pose", codec.POSE_STAMPED, typestore=ts)
        cm = w.add_connection("/map/cloud", codec.POINT_CLOUD2, typestore=ts)
        w.write(cm, int(1e9), codec.encode_cloud(_cloud(100, 4), 1.0, "map"))
        for i in range(10):
            sp = StampedPose(1.0 + 0.01 * i, Pose.from_xyz_yaw(np.array([i, 0.0, 0.0])))
            w.write(cp, int((1.0 + 0.01 * i) * 1e9), codec.encode_pose(sp, "map"))
    a_cfg, b_cfg = isolated_pair()
    out = tmp_path / "copy"
    with open_session(a_cfg) as sa:
        result = {}
        th = threading.Thread(
            target=lambda: result.update(
                s=replay_bag(sa, a_cfg, bag, progress=False, wait_subscribers_s=TIMEOUT_S)
            )
        )
        th.start()  # the replay is up before its receiver exists
        with open_session(b_cfg) as sb:
            stats = RecordStats()
            stop = threading.Event()
            rec = threading.Thread(
                target=record_bag, args=(sb, b_cfg, out), kwargs={"stop": stop, "stats": stats}
            )
            rec.start()
            th.join(TIMEOUT_S)
            assert wait_for(lambda: sum(stats.messages.values()) >= 11)
            stop.set()
            rec.join(TIMEOUT_S)
    copy, orig = _read_bag(out), _read_bag(bag)
    for topic in ("/target/pose", "/map/cloud"):  # order across keys is not guaranteed
        assert [p for t, _, p in copy if t == topic] == [p for t, _, p in orig if t == topic]
    assert len(copy) == len(orig) == 11
