"""deploy/zenoh/acl.json5 over real zenoh sessions with mutual TLS: each input key is
accepted only from the certificate common name that publishes it; a certificate from the
same CA with another name publishes nothing, but still reads the outputs."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest

from darhp.comms import codec
from darhp.comms.config import CommsConfig, TlsConfig, ZenohConfig
from darhp.comms.inputs import InputStore, InputSubscriber
from darhp.comms.outputs import OutputPublisher
from darhp.comms.session import check_session_files, open_session
from darhp.planner.cloud import RgbCloud
from darhp.planner.geometry import Pose, StampedPose

ACL = Path(__file__).resolve().parents[2] / "deploy" / "zenoh" / "acl.json5"
TIMEOUT_S = 15.0
NS = "drone1"


@pytest.fixture(scope="module")
def certs(make_ca, issue_cert, tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("acl-tls")
    make_ca(d, "ca")
    for name in ("drone", "tracker", "mapper", "rogue"):
        issue_cert(d, "ca", name, f"darhp-{name}")
    return d


def _cfg(
    d: Path, name: str, *, listen: str = "", connect: str = "", acl: bool = False
) -> CommsConfig:
    tls = TlsConfig(
        root_ca_certificate=str(d / "ca.pem"),
        enable_mtls=True,
        **(
            {
                "listen_certificate": str(d / f"{name}.pem"),
                "listen_private_key": str(d / f"{name}.key"),
            }
            if listen
            else {
                "connect_certificate": str(d / f"{name}.pem"),
                "connect_private_key": str(d / f"{name}.key"),
            }
        ),
    )
    return CommsConfig(
        namespace=NS,
        zenoh=ZenohConfig(
            auto_discovery=False,
            gossip_scouting=False,
            connect_retry_period_ms=200,
            listen_endpoints=(listen,) if listen else (),
            connect_endpoints=(connect,) if connect else (),
            tls=tls,
            access_control_path=str(ACL) if acl else "",
        ),
    )


def _pose(t: float, x: float) -> bytes:
    return codec.encode_pose(StampedPose(t, Pose.from_xyz_yaw(np.array([x, 0.0, 1.0]))), "map")


def _cloud(seed: int, stamp: float) -> tuple[RgbCloud, bytes]:
    rng = np.random.default_rng(seed)
    c = RgbCloud(
        rng.uniform(-10, 10, (300, 3)).astype(np.float32),
        rng.integers(0, 256, (300, 3), dtype=np.uint8),
    )
    return c, codec.encode_cloud(c, stamp, "map")


def _wait(pred, timeout_s: float = TIMEOUT_S, action=None) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if action is not None:
            action()
        if pred():
            return True
        time.sleep(0.05)
    return bool(pred())


def test_the_shipped_acl_lets_each_input_in_only_from_its_publisher(free_port, certs: Path) -> None:
    ep = f"tls/localhost:{free_port()}"
    drone_cfg = _cfg(certs, "drone", listen=ep, acl=True)
    assert check_session_files(drone_cfg) == []
    store = InputStore(drone_cfg, stamp_clock=lambda: 1e9)
    now = 1000.0
    with (
        open_session(drone_cfg) as drone,
        open_session(_cfg(certs, "tracker", connect=ep)) as tracker,
        open_session(_cfg(certs, "mapper", connect=ep)) as mapper,
        open_session(_cfg(certs, "rogue", connect=ep)) as rogue,
        InputSubscriber(drone, drone_cfg, store, query_latest=False) as sub,
    ):
        assert _wait(lambda: len(drone.info.peers_zid()) == 3)
        # the outputs reach any authenticated peer: the rogue's link is up and subscribed
        statuses: list[bytes] = []
        rogue_sub = rogue.declare_subscriber(
            f"{NS}/status", lambda s: statuses.append(s.payload.to_bytes())
        )
        out = OutputPublisher(drone, drone_cfg)
        assert _wait(
            lambda: bool(statuses),
            action=lambda: out.publish_status({"state": "CHASING"}, force=True),
        )
        # the wrong publishers try first: poses from the mapper and the rogue, maps from the
        # tracker and the rogue (x = 50 marks them)
        for i in range(20):
            for s in (mapper, rogue):
                s.put(f"{NS}/target/pose", _pose(now + 0.01 * i, 50.0))
        _, bad_map = _cloud(9, now)
        tracker.put(f"{NS}/map/cloud", bad_map)
        rogue.put(f"{NS}/map/cloud", bad_map)
        rogue.put(f"{NS}/target/cloud", bad_map)
        # then the right ones
        stamps = iter(now + 1.0 + 0.05 * np.arange(1000))
        assert _wait(
            lambda: store.counters()[f"{NS}/target/pose"]["accepted"] >= 20,
            action=lambda: tracker.put(f"{NS}/target/pose", _pose(float(next(stamps)), 0.0)),
        )
        good_map, good_payload = _cloud(1, now)
        assert _wait(
            lambda: store.map_cloud() is not None,
            action=lambda: mapper.put(f"{NS}/map/cloud", good_payload),
        )
        assert sub.receiver.drain(TIMEOUT_S)
        c = store.counters()
        # nothing from the wrong publishers reached the store at all (zenoh dropped it on ingress)
        pose = c[f"{NS}/target/pose"]
        assert pose["received"] == pose["accepted"] and pose["rejected_total"] == 0
        assert all(p.pose.p_enu_m[0] == 0.0 for p in store.pose_history())
        assert c[f"{NS}/target/cloud"]["received"] == 0
        np.testing.assert_array_equal(store.map_cloud()[1].xyz, good_map.xyz)
        assert c[f"{NS}/map/cloud"]["rejected_total"] == 0
        rogue_sub.undeclare()
        out.close()
