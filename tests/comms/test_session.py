"""Real zenoh sessions on loopback: config builder, discovery design, big clouds, late
joiners, malformed payloads over the wire, outputs, TLS and access control."""

from __future__ import annotations

import dataclasses
import json
import queue
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

from darhp.comms import codec
from darhp.comms.config import WELL_KNOWN_ENDPOINT, CommsConfig, TlsConfig, ZenohConfig
from darhp.comms.errors import SessionError
from darhp.comms.inputs import InputPublisher, InputStore, InputSubscriber
from darhp.comms.outputs import OutputPublisher
from darhp.comms.session import build_zenoh_config, open_session
from darhp.planner.cloud import RgbCloud
from darhp.planner.geometry import Pose, StampedPose

HERE = Path(__file__).parent
TIMEOUT_S = 15.0


def _cloud(n: int, seed: int = 0) -> RgbCloud:
    rng = np.random.default_rng(seed)
    return RgbCloud(
        rng.uniform(-80, 80, (n, 3)).astype(np.float32),
        rng.integers(0, 256, (n, 3), dtype=np.uint8),
    )


def _wall_store(cfg: CommsConfig) -> InputStore:
    return InputStore(cfg)


# ---------------------------------------------------------------- config builder


def test_default_config_is_loopback_peer_without_multicast():
    c = build_zenoh_config(CommsConfig())
    assert json.loads(c.get_json("mode")) == "peer"
    assert json.loads(c.get_json("scouting/multicast/enabled")) is False
    assert json.loads(c.get_json("listen/endpoints")) == [WELL_KNOWN_ENDPOINT]
    assert json.loads(c.get_json("connect/endpoints")) == []
    fallback = build_zenoh_config(CommsConfig(), own_well_known=False)
    assert json.loads(fallback.get_json("listen/endpoints")) == ["tcp/127.0.0.1:0"]
    assert json.loads(fallback.get_json("connect/endpoints")) == [WELL_KNOWN_ENDPOINT]
    for ep in json.loads(fallback.get_json("listen/endpoints")):
        assert "127.0.0.1" in ep


def test_client_mode_connects_to_the_router_and_listens_nowhere():
    cfg = CommsConfig(zenoh=ZenohConfig(mode="client", connect_endpoints=("tcp/10.0.0.2:7447",)))
    c = build_zenoh_config(cfg)
    assert json.loads(c.get_json("mode")) == "client"
    assert json.loads(c.get_json("listen/endpoints")) == []
    assert json.loads(c.get_json("connect/endpoints")) == ["tcp/10.0.0.2:7447"]


def test_tls_paths_are_checked_and_inserted(tmp_path):
    with pytest.raises(SessionError, match="root_ca_certificate"):
        build_zenoh_config(
            CommsConfig(
                zenoh=ZenohConfig(tls=TlsConfig(root_ca_certificate=str(tmp_path / "nope.pem")))
            )
        )
    ca = tmp_path / "ca.pem"
    ca.write_text("x")
    c = build_zenoh_config(
        CommsConfig(zenoh=ZenohConfig(tls=TlsConfig(root_ca_certificate=str(ca), enable_mtls=True)))
    )
    assert json.loads(c.get_json("transport/link/tls/root_ca_certificate")) == str(ca)
    assert json.loads(c.get_json("transport/link/tls/enable_mtls")) is True


def test_namespace_prefixes_every_key():
    cfg = CommsConfig(namespace="/drone1/")
    assert cfg.key("target_pose") == "drone1/target/pose"
    assert cfg.key("status") == "drone1/status"
    assert CommsConfig().key("map_cloud") == "map/cloud"


# ---------------------------------------------------------------- data over zenoh


def test_200k_point_cloud_and_poses_cross_a_real_session_intact(wait_for, pair_cfgs):
    a_cfg, b_cfg = pair_cfgs
    cloud = _cloud(200_000, seed=11)
    with open_session(a_cfg) as sa, open_session(b_cfg) as sb:
        store = _wall_store(b_cfg)
        with (
            InputSubscriber(sb, b_cfg, store, query_latest=False),
            InputPublisher(sa, a_cfg, serve_latest=False) as pub,
        ):
            stamp = time.time() - 10.0  # the poses below span 4 s; keep them in the past
            assert wait_for(
                lambda: store.map_cloud() is not None, action=lambda: pub.publish_map(cloud, stamp)
            )
            version, got = store.map_cloud()
            np.testing.assert_array_equal(got.xyz, cloud.xyz)
            np.testing.assert_array_equal(got.rgb, cloud.rgb)
            poses = [
                StampedPose(
                    stamp + 0.01 * i, Pose.from_xyz_yaw(np.array([0.05 * i, 0.1 * i, 1.0]), 0.1 * i)
                )
                for i in range(1, 400)
            ]
            it = iter(poses)
            assert wait_for(
                lambda: store.latest_pose() is not None, action=lambda: pub.publish_pose(next(it))
            )
            for p in it:
                pub.publish_pose(p)
            ok = wait_for(
                lambda: abs(store.latest_pose().stamp_s - poses[-1].stamp_s) < 1e-6
            )  # ns rounding
            assert ok, (store.latest_pose().stamp_s - stamp, store.counters())
            last = store.latest_pose()
            np.testing.assert_allclose(last.pose.p_enu_m, poses[-1].pose.p_enu_m)
            assert store.counters()["t/target/pose"]["rejected_total"] == 0


def test_late_subscriber_gets_the_latest_clouds_by_query(wait_for, pair_cfgs):
    a_cfg, b_cfg = pair_cfgs
    m, act = _cloud(1000, 1), _cloud(300, 2)
    with open_session(a_cfg) as sa, InputPublisher(sa, a_cfg) as pub:
        pub.publish_map(m, 10.0)
        pub.publish_actor_cloud(act, 10.0)
        with open_session(b_cfg) as sb:
            assert wait_for(lambda: len(sb.info.peers_zid()) > 0)
            store = _wall_store(b_cfg)
            with InputSubscriber(sb, b_cfg, store):  # published before we existed
                assert store.wait_until(
                    lambda s: s.map_cloud() is not None and s.actor_cloud() is not None, TIMEOUT_S
                )
            np.testing.assert_array_equal(store.map_cloud()[1].xyz, m.xyz)
            np.testing.assert_array_equal(store.actor_cloud()[1].rgb, act.rgb)


def test_malformed_payloads_over_zenoh_are_counted_without_crashing(wait_for, pair_cfgs):
    a_cfg, b_cfg = pair_cfgs
    ts = codec.typestore()
    good_cloud = codec.encode_cloud(_cloud(50), 5.0, "map")
    msg = ts.deserialize_cdr(good_cloud, codec.POINT_CLOUD2)
    msg.fields = msg.fields[:3]
    no_rgb = bytes(ts.serialize_cdr(msg, codec.POINT_CLOUD2))
    nan_pose = codec.encode_pose(StampedPose(5.0, Pose.from_xyz_yaw(np.zeros(3))), "map")
    # position.x sits at bytes 20..28 (4 header + 8 stamp + 8 "map" string, 8-aligned)
    nan_pose = nan_pose[:20] + np.array([np.nan], "<f8").tobytes() + nan_pose[28:]
    bad = {
        "t/target/pose": [
            b"",
            b"\x00\x01\x00\x00",
            good_cloud,
            nan_pose,
            codec.encode_pose(
                StampedPose(time.time() + 100, Pose.from_xyz_yaw(np.zeros(3))), "map"
            ),
        ],
        "t/map/cloud": [no_rgb, good_cloud[:-7], codec.encode_cloud(_cloud(5), 5.0, "odom")],
        "t/target/cloud": [codec.encode_status({"x": 1})],
    }
    expected = {
        "t/target/pose": {"cdr": 3, "nonfinite": 1, "stamp_future": 1},
        "t/map/cloud": {"cloud_fields": 1, "cdr": 1, "frame_id": 1},
        "t/target/cloud": {"cdr": 1},
    }
    with open_session(a_cfg) as sa, open_session(b_cfg) as sb:
        store = _wall_store(b_cfg)
        with InputSubscriber(sb, b_cfg, store, query_latest=False):
            probe_stamps = iter(np.arange(1.0, 2.0, 0.001))

            def probe() -> None:  # increasing stamps, so re-sent probes are all accepted
                sp = StampedPose(float(next(probe_stamps)), Pose.from_xyz_yaw(np.zeros(3)))
                sa.put("t/target/pose", codec.encode_pose(sp, "map"))

            assert wait_for(lambda: store.latest_pose() is not None, action=probe)

            def settled(s: InputStore, key: str, n: int) -> bool:
                c = s.counters()[key]
                return c["accepted"] + c["rejected_total"] + c["unchanged"] + c["superseded"] >= n

            for key, payloads in bad.items():
                base = store.counters()[key]["received"]
                for i, p in enumerate(payloads, start=1):  # one at a time: none superseded
                    sa.put(key, p)
                    assert store.wait_until(
                        lambda s, k=key, n=base + i: settled(s, k, n), TIMEOUT_S
                    )
            total = sum(sum(v.values()) for v in expected.values())
            assert store.wait_until(
                lambda s: sum(c["rejected_total"] for c in s.counters().values()) >= total,
                TIMEOUT_S,
            ), store.counters()
            counters = store.counters()
            for key, reasons in expected.items():
                assert counters[key]["rejected"] == reasons, key
            # the subscriber still works after all that
            good = codec.encode_pose(StampedPose(3.0, Pose.from_xyz_yaw(np.ones(3))), "map")
            sa.put("t/target/pose", good)
            assert store.wait_until(lambda s: s.latest_pose().stamp_s == 3.0, TIMEOUT_S)


def test_outputs_cross_zenoh_and_are_rate_limited(wait_for, pair_cfgs):
    a_cfg, b_cfg = pair_cfgs
    got: queue.Queue[tuple[str, bytes]] = queue.Queue()
    clock = [0.0]
    with open_session(a_cfg) as sa, open_session(b_cfg) as sb:
        sub = sb.declare_subscriber(
            "t/**", lambda s: got.put((str(s.key_expr), s.payload.to_bytes()))
        )
        out = OutputPublisher(sa, a_cfg, clock=lambda: clock[0])

        class Sp:
            p_enu_m = np.array([1.0, 2.0, 3.0])
            v_enu_m_s = np.zeros(3)
            yaw_rad = 0.5
            yaw_rate_rad_s = 0.0

        def send() -> None:
            clock[0] += 10.0
            out.publish_status({"state": "TRACKING"})

        assert wait_for(lambda: not got.empty(), action=send)
        clock[0] += 10.0
        assert out.publish_status({"state": "HOLD", "n": 3})
        assert not out.publish_status({"state": "dropped"})  # same instant: over 1 Hz
        assert out.publish_status(
            {"state": "HOLD", "n": 3}, force=True
        )  # transitions always go out
        t = np.linspace(0, 4, 5)
        assert out.publish_path(1.0, t, np.column_stack([t, t, t]), np.zeros(5), np.ones((4, 3)))
        assert not out.publish_path(1.0, t, np.column_stack([t, t, t]))
        assert out.publish_setpoint(Sp(), 1.5)
        seen: dict[str, bytes] = {}
        assert wait_for(
            lambda: (
                _drain(got, seen)
                and {"t/plan/path", "t/plan/viewpoints", "t/plan/setpoint"} <= set(seen)
            )
        )
        assert codec.decode_status(seen["t/status"]) == {"state": "HOLD", "n": 3}
        np.testing.assert_allclose(codec.decode_path(seen["t/plan/path"]).p_enu_m[:, 0], t)
        assert codec.decode_path(seen["t/plan/viewpoints"]).p_enu_m.shape == (4, 3)
        assert codec.decode_setpoint(seen["t/plan/setpoint"]).yaw_rad == pytest.approx(0.5)
        out.close()
        sub.undeclare()


def _drain(q: queue.Queue, into: dict[str, bytes]) -> bool:
    while not q.empty():
        k, v = q.get_nowait()
        into[k] = v
    return True


# ---------------------------------------------------------------- discovery design


def _port_free(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
        return True


class _Child:
    def __init__(self, name: str, endpoint: str) -> None:
        self.name = name
        self.proc = subprocess.Popen(
            [sys.executable, str(HERE / "zenoh_peer_child.py"), name, endpoint],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
            cwd=str(HERE.parent.parent),
        )
        self.lines: queue.Queue[dict] = queue.Queue()
        self.seen: set[str] = set()
        self.ready = threading.Event()
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            msg = json.loads(line)
            if "ready" in msg:
                self.ready.set()
            if "seen" in msg:
                self.seen.add(msg["seen"])

    def stop(self) -> None:
        if self.proc.poll() is None:
            assert self.proc.stdin is not None
            self.proc.stdin.close()
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()


def test_darhp_processes_find_each_other_in_any_order_and_outside_tools_reach_them(
    free_port, wait_for
):
    """Two peers started one after the other (the first owns the well-known endpoint), an
    outside client on that endpoint, then the owner exits and a new process takes over."""
    port = 7447 if _port_free(7447) else free_port()  # 7447 may be held by another test run
    endpoint = f"tcp/127.0.0.1:{port}"
    children: list[_Child] = []
    outside_seen: set[str] = set()
    try:
        a = _Child("a", endpoint)
        children.append(a)
        assert a.ready.wait(TIMEOUT_S)
        b = _Child("b", endpoint)
        children.append(b)
        assert b.ready.wait(TIMEOUT_S)
        assert wait_for(lambda: {"a", "b"} <= a.seen and {"a", "b"} <= b.seen)
        for mode in ("client", "peer"):  # a stock zenoh tool in either mode
            conf = zenoh.Config()
            conf.insert_json5("mode", json.dumps(mode))
            conf.insert_json5("scouting/multicast/enabled", "false")
            conf.insert_json5("listen/endpoints", "[]")
            conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
            outside_seen.clear()
            with zenoh.open(conf) as outside:
                sub = outside.declare_subscriber(
                    "disc/**", lambda s: outside_seen.add(str(s.key_expr))
                )
                assert wait_for(lambda: {"disc/a", "disc/b"} <= outside_seen), mode
                sub.undeclare()
        # a third darhp process meets both (gossip over the loopback links)
        c = _Child("c", endpoint)
        children.append(c)
        assert wait_for(lambda: {"a", "b", "c"} <= c.seen and "c" in b.seen)
        # the owner of the well-known endpoint exits; a newcomer takes it and b reconnects
        a.stop()
        assert wait_for(lambda: _port_free(port) or True)
        d = _Child("d", endpoint)
        children.append(d)
        assert wait_for(lambda: {"b", "c", "d"} <= d.seen and "d" in b.seen and "d" in c.seen)
    finally:
        for ch in children:
            ch.stop()


# ---------------------------------------------------------------- TLS and access control


@pytest.fixture(scope="module")
def tls_dir(make_ca, issue_cert, tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("tls")
    make_ca(d, "ca")
    make_ca(d, "otherca")
    issue_cert(d, "ca", "srv", "localhost")
    return d


def _tls_cfg(
    listen: tuple[str, ...] = (), connect: tuple[str, ...] = (), **tls: str
) -> CommsConfig:
    return CommsConfig(
        namespace="tls",
        zenoh=ZenohConfig(
            auto_discovery=False,
            gossip_scouting=False,
            listen_endpoints=listen,
            connect_endpoints=connect,
            connect_retry_period_ms=200,
            tls=TlsConfig(**tls),
        ),
    )


def test_tls_accepts_the_client_trusting_the_ca_and_refuses_the_others(
    free_port, wait_for, tls_dir
):
    ep = f"tls/localhost:{free_port()}"
    server_cfg = _tls_cfg(
        listen=(ep,),
        listen_certificate=str(tls_dir / "srv.pem"),
        listen_private_key=str(tls_dir / "srv.key"),
    )
    good_cfg = _tls_cfg(connect=(ep,), root_ca_certificate=str(tls_dir / "ca.pem"))
    other_cfg = _tls_cfg(connect=(ep,), root_ca_certificate=str(tls_dir / "otherca.pem"))
    no_ca_cfg = _tls_cfg(connect=(ep,))
    received: dict[str, int] = {"good": 0, "other": 0, "none": 0}
    with (
        open_session(server_cfg) as server,
        open_session(other_cfg) as other,
        open_session(no_ca_cfg) as none_,
    ):
        with open_session(good_cfg) as good:
            subs = [
                s.declare_subscriber(
                    "tls/**", lambda _s, n=n: received.__setitem__(n, received[n] + 1)
                )
                for n, s in (("good", good), ("other", other), ("none", none_))
            ]
            assert wait_for(
                lambda: received["good"] >= 5, action=lambda: server.put("tls/x", b"secret")
            )
            assert len(good.info.peers_zid()) == 1
            # the other two clients retried every 200 ms meanwhile and never got through
            assert other.info.peers_zid() == [] and none_.info.peers_zid() == []
            assert received["other"] == 0 and received["none"] == 0
            for s in subs:
                s.undeclare()


def test_access_control_denies_a_configured_key(free_port, isolated_pair, wait_for):
    port = free_port()
    acl = json.dumps(
        {
            "enabled": True,
            "default_permission": "allow",
            "rules": [
                {
                    "id": "no-status",
                    "messages": ["put"],
                    "flows": ["egress", "ingress"],
                    "permission": "deny",
                    "key_exprs": ["acl/status"],
                }
            ],
            "subjects": [{"id": "everyone"}],
            "policies": [{"rules": ["no-status"], "subjects": ["everyone"]}],
        }
    )
    a_cfg = CommsConfig(
        namespace="acl",
        zenoh=ZenohConfig(
            auto_discovery=False,
            gossip_scouting=False,
            listen_endpoints=(f"tcp/127.0.0.1:{port}",),
            access_control_json5=acl,
        ),
    )
    b_cfg = dataclasses.replace(
        isolated_pair("acl")[1],
        zenoh=ZenohConfig(
            auto_discovery=False,
            gossip_scouting=False,
            connect_endpoints=(f"tcp/127.0.0.1:{port}",),
        ),
    )
    got: list[str] = []
    with open_session(a_cfg) as sa, open_session(b_cfg) as sb:
        sub = sb.declare_subscriber("acl/**", lambda s: got.append(str(s.key_expr)))

        def send() -> None:
            sa.put("acl/status", b"denied")
            sa.put("acl/plan/path", b"allowed")

        assert wait_for(lambda: got.count("acl/plan/path") >= 5, action=send)
        assert "acl/status" not in got
        sub.undeclare()


def test_publish_plan_samples_the_trajectory_and_yaw(wait_for, pair_cfgs):
    a_cfg, b_cfg = pair_cfgs

    class Traj:  # p(t) = (t, 2t, 5) over [10, 14]
        t_start, t_end = 10.0, 14.0

        def position(self, t):
            t = np.asarray(t, dtype=float)
            return np.column_stack([t, 2 * t, np.full(t.shape, 5.0)])

    class Yaw:
        def yaw(self, t):
            return 0.1 * (np.asarray(t) - 10.0)

    class FakePlan:
        t0_s = 10.0
        trajectory, yaw = Traj(), Yaw()
        times_s = np.array([10.0, 11.0, 12.0, 13.0, 14.0])
        viewpoints_enu_m = np.arange(12.0).reshape(4, 3)

    got: dict[str, bytes] = {}
    with open_session(a_cfg) as sa, open_session(b_cfg) as sb:
        sub = sb.declare_subscriber(
            "t/plan/**", lambda s: got.__setitem__(str(s.key_expr), s.payload.to_bytes())
        )
        clock = [0.0]
        out = OutputPublisher(sa, a_cfg, clock=lambda: clock[0])

        def send() -> None:
            clock[0] += 1.0  # past the 2 Hz limit every time
            out.publish_plan(FakePlan(), n_samples=9)

        assert wait_for(lambda: {"t/plan/path", "t/plan/viewpoints"} <= set(got), action=send)
        sub.undeclare()
        out.close()
    path = codec.decode_path(got["t/plan/path"])
    t = np.linspace(10.0, 14.0, 9)
    np.testing.assert_allclose(path.times_s, t, atol=1e-9)
    np.testing.assert_allclose(path.p_enu_m, Traj().position(t))
    # yaw quaternion about z: q = (cos(psi/2), 0, 0, sin(psi/2))
    np.testing.assert_allclose(
        2 * np.arctan2(path.q_wxyz[:, 3], path.q_wxyz[:, 0]), 0.1 * (t - 10.0), atol=1e-12
    )
    vps = codec.decode_path(got["t/plan/viewpoints"])
    np.testing.assert_array_equal(vps.p_enu_m, FakePlan.viewpoints_enu_m)
    np.testing.assert_allclose(vps.times_s, [11.0, 12.0, 13.0, 14.0], atol=1e-9)
