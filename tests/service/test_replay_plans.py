"""A bag recorded from the simulated world replays into the planner and gives the live plans.

The live run: ``sim.world.publisher.run_world`` publishes the sim actor and clouds over a real
zenoh session (isolated loopback pair); in the receiving session ``comms.record.record_bag``
writes an MCAP bag while ``comms.bag.PayloadCapture`` keeps the same payloads. The replay:
``comms.replay.replay_bag`` publishes the bag over a second session pair at 20x, captured
again. Both decoded streams (and the bag read directly) are planned by
``service.offline.plan_over_events`` (5 Hz on the header stamps, kinematic vehicle on the
plan) and every step and plan is compared.
"""

from __future__ import annotations

import hashlib
import json
import random
import threading
import time
from argparse import Namespace
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from rosbags.rosbag2 import StoragePlugin, Writer

from darhp.comms import codec
from darhp.comms.bag import (
    DecodedStream,
    InputEvent,
    PayloadCapture,
    decode_events,
    events_equal,
    header_stamp_ns,
    quantise_stamp_s,
    read_bag_events,
    value_event,
)
from darhp.comms.config import CommsConfig
from darhp.comms.errors import BagError
from darhp.comms.inputs import (
    ACTOR_CLOUD,
    INPUT_KINDS,
    MAP_CLOUD,
    POSE,
    InputStore,
    InputSubscriber,
)
from darhp.comms.record import RecordStats, record_bag
from darhp.comms.replay import replay_bag
from darhp.comms.session import open_session
from darhp.planner.config import PlannerConfig
from darhp.planner.geometry import Pose, StampedPose
from darhp.planner.outcomes import Note, Trigger
from darhp.service.offline import (
    KinematicFollower,
    OfflineRun,
    compare_plans,
    compare_runs,
    plan_over_events,
    start_state,
)
from darhp.sim.world.actor import ObservationModel
from darhp.sim.world.publisher import run_world
from darhp.sim.world.world import make_world

TIMEOUT_S = 15.0
MISSION_S = 6.5
# Tolerance for plan floats. The planner is deterministic, but ProxSuite 0.8's dense solve of a
# bitwise-identical QP returns one of two results ~4e-15 apart depending on the heap state
# (reproduced in isolation, also with OMP_NUM_THREADS=1; see service/offline.py), and warm
# starts carry that on. Every discrete decision (replan or not, reason, chosen viewpoints,
# QP status) is compared exactly.
PLAN_ATOL = 1e-9


def _wait_matching(session: Any, cfg: CommsConfig) -> None:
    """Until a subscriber matches each input key (probe publishers, undeclared after)."""
    probes = [session.declare_publisher(cfg.key(k)) for k in INPUT_KINDS]
    try:
        deadline = time.monotonic() + TIMEOUT_S
        while not all(p.matching_status.matching for p in probes):
            assert time.monotonic() < deadline, "no subscriber matched the input keys"
            time.sleep(0.02)
    finally:
        for p in probes:
            p.undeclare()


@pytest.fixture(scope="module")
def recorded(isolated_pair, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """Live world -> (bag, live capture); then bag -> replay over zenoh -> capture."""
    bag = tmp_path_factory.mktemp("replay_plans") / "flight"
    world = make_world(0, points=20_000, duration_s=MISSION_S + 1.0)
    observer = ObservationModel(noise_pos_m=0.05, rate_hz=10.0, seed=4)
    a_cfg, b_cfg = isolated_pair("rp")
    stats = RecordStats()
    stop = threading.Event()
    ready = threading.Event()
    with open_session(a_cfg) as sa, open_session(b_cfg) as sb, PayloadCapture(sb, b_cfg) as live:
        rec = threading.Thread(
            target=record_bag,
            args=(sb, b_cfg, bag),
            kwargs={"stop": stop, "on_ready": ready.set, "stats": stats},
        )
        rec.start()
        try:
            assert ready.wait(TIMEOUT_S)
            _wait_matching(sa, a_cfg)
            origin = time.time()
            ws = run_world(
                sa,
                a_cfg,
                world,
                observer,
                duration_s=MISSION_S,
                tick_hz=10.0,
                map_period_s=2.0,
                stamp_origin_s=origin,
            )

            def all_in(c: PayloadCapture) -> bool:
                return (
                    c.count(POSE) >= ws.poses
                    and stats.messages.get("/target/pose", 0) >= ws.poses
                    and stats.messages.get("/map/cloud", 0) >= ws.map_publications
                )

            live.wait_for(all_in, 5.0)  # DROP congestion may lose a pose: compared below anyway
        finally:
            stop.set()
            rec.join(TIMEOUT_S)
        live_items = live.items()

    c_cfg, d_cfg = isolated_pair("rp")
    store = InputStore(d_cfg)  # what the service reads, fed by the service's own subscriber
    with (
        open_session(c_cfg) as sc,
        open_session(d_cfg) as sd,
        PayloadCapture(sd, d_cfg) as again,
        InputSubscriber(sd, d_cfg, store, query_latest=False),
    ):
        rs = replay_bag(sc, c_cfg, bag, rate=20.0, wait_subscribers_s=TIMEOUT_S, progress=False)
        total = sum(rs.published.values())
        assert again.wait_for(lambda c: len(c.items()) >= total, TIMEOUT_S)
        n_poses = rs.published["rp/target/pose"]
        assert store.wait_until(
            lambda st: st.counters()["rp/target/pose"]["accepted"] >= n_poses, TIMEOUT_S
        )
        replay_items = again.items()
    return {
        "bag": bag,
        "world_stats": ws,
        "live": live_items,
        "replay": replay_items,
        "cfg": b_cfg,
        "replay_stats": rs,
        "world": world,
        "observer": observer,
        "origin": origin,
        "store": store,
    }


@pytest.fixture(scope="module")
def runs(recorded: dict[str, Any]) -> dict[str, Any]:
    cfg = recorded["cfg"]
    streams = {
        "live": decode_events(recorded["live"], cfg),
        "replay": decode_events(recorded["replay"], cfg),
        "bag": read_bag_events(recorded["bag"], cfg),
    }
    pcfg = PlannerConfig()
    plans = {
        name: plan_over_events(s.events, pcfg, comms_cfg=cfg, rate_hz=5.0)
        for name, s in streams.items()
        if name != "bag"
    }
    return {"streams": streams, "plans": plans}


def test_the_bag_holds_the_live_stream(recorded: dict[str, Any], runs: dict[str, Any]) -> None:
    streams: dict[str, DecodedStream] = runs["streams"]
    live = streams["live"]
    ws = recorded["world_stats"]
    # what the world sent arrived: every pose (loopback, small payloads), one map, one actor cloud
    assert live.count(POSE) == ws.poses >= int(MISSION_S * 10) - 1
    assert live.count(MAP_CLOUD) == 1 and live.count(ACTOR_CLOUD) == 1
    assert live.repeats == 2 * (
        ws.map_publications - 1
    )  # re-published clouds, same stamp and bytes
    assert live.rejected == {}
    assert events_equal(live.events, streams["bag"].events)
    assert events_equal(live.events, streams["replay"].events)
    # the raw arrival lists hold the same payloads (replay keeps the re-publications too)
    digest = sorted(hashlib.sha256(p).hexdigest() for _, p in recorded["live"])
    assert digest == sorted(hashlib.sha256(p).hexdigest() for _, p in recorded["replay"])


def test_the_services_store_gets_the_stream(recorded: dict[str, Any], runs: dict[str, Any]) -> None:
    """The replay into the service's InputSubscriber/InputStore holds what the offline
    planner's store held at the last step: the same pose history and clouds, bit for bit."""
    store: InputStore = recorded["store"]
    events = runs["streams"]["live"].events
    poses = [e.value for e in events if isinstance(e.value, StampedPose)]
    history = store.pose_history()
    max_age = recorded["cfg"].limits.pose_history_max_age_s
    expected = [p for p in poses if p.stamp_s >= poses[-1].stamp_s - max_age][-len(history) :]
    assert len(history) == len(expected) >= 40
    for a, b in zip(history, expected):
        assert a.stamp_s == b.stamp_s
        np.testing.assert_array_equal(a.pose.p_enu_m, b.pose.p_enu_m)
        np.testing.assert_array_equal(a.pose.q_wxyz, b.pose.q_wxyz)
    got_map, want_map = store.map_cloud(), next(e.value for e in events if e.kind == MAP_CLOUD)
    assert got_map is not None and isinstance(want_map, type(got_map[1]))
    np.testing.assert_array_equal(got_map[1].xyz, want_map.xyz)
    np.testing.assert_array_equal(got_map[1].rgb, want_map.rgb)
    counters = store.counters()
    # the map came twice (the late joiner's query and a re-publication): the second one was
    # recognised as unchanged, or superseded before decoding if it came within the first's
    m = counters["rp/map/cloud"]
    assert m["accepted"] == 1 and m["unchanged"] + m["superseded"] >= 1
    assert all(c["rejected_total"] == 0 for c in counters.values())


def test_replayed_bag_gives_the_live_plans(runs: dict[str, Any]) -> None:
    live: OfflineRun = runs["plans"]["live"]
    replay: OfflineRun = runs["plans"]["replay"]
    assert len(live.replans) > 2
    assert len(live.replans) == len(replay.replans)
    assert [s.index for s in live.replans] == [s.index for s in replay.replans]
    assert live.map_versions == replay.map_versions == 1
    first = live.replans[0].plan
    assert first is not None and first.report.lambda_detect > 0  # map and actor cloud in use
    assert all(s.error is None for s in live.steps)
    # every step: same time, decision, reason and error; every plan: same discrete choices,
    # floats within PLAN_ATOL (see the note at the top)
    assert compare_runs(live, replay, atol=PLAN_ATOL) == []
    for a, b in zip(live.replans, replay.replans):
        assert a.plan is not None and b.plan is not None
        assert a.plan.report.indices == b.plan.report.indices
        np.testing.assert_array_equal(a.plan.times_s, b.plan.times_s)
        np.testing.assert_array_equal(a.plan.report.actor_p_enu_m, b.plan.report.actor_p_enu_m)


def test_same_stream_in_any_arrival_order_gives_the_same_plans(
    recorded: dict[str, Any], runs: dict[str, Any]
) -> None:
    items = list(recorded["live"])
    random.Random(1).shuffle(items)
    shuffled = decode_events(items, recorded["cfg"])
    assert events_equal(shuffled.events, runs["streams"]["live"].events)
    again = plan_over_events(
        shuffled.events, PlannerConfig(), comms_cfg=recorded["cfg"], rate_hz=5.0
    )
    assert compare_runs(runs["plans"]["live"], again, atol=PLAN_ATOL) == []


def test_replay_plan_cli_writes_the_plans(
    recorded: dict[str, Any],
    runs: dict[str, Any],
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    from darhp.commands import replay_plan as plan_replay

    toml = tmp_path / "darhp.toml"
    toml.write_text('[comms]\nnamespace = "rp"\n[planner]\nhorizon_s = 4.0\n')
    out = tmp_path / "plans"
    args = Namespace(
        bag=recorded["bag"],
        out=out,
        rate_hz=5.0,
        config=toml,
        samples=11,
        force=False,
        start=0.0,
        duration=None,
        topic=[],
        namespace=None,
    )
    assert plan_replay.main(args) == 0
    lines = [json.loads(x) for x in (out / "plans.jsonl").read_text().splitlines()]
    live: OfflineRun = runs["plans"]["live"]
    assert len(lines) == len(live.steps)
    replans = [x for x in lines if x["replanned"]]
    assert [x["step"] for x in replans] == [s.index for s in live.replans]
    for x, s in zip(replans, live.replans):
        assert s.plan is not None
        assert x["reason"] == s.reason and x["indices"] == list(s.plan.report.indices)
        np.testing.assert_allclose(
            x["viewpoints_enu_m"], s.plan.viewpoints_enu_m, rtol=0, atol=PLAN_ATOL
        )
        assert (
            len(x["trajectory"]["t_s"]) == 11 and x["timings_ms"]["total"] > 0
        )  # perf_counter timer
        # the collision/occlusion status of each plan is in the replay output
        assert x["safety"] == s.plan.safety and x["safety"] in (
            "clear",
            "repaired",
            "hold",
            "unchecked",
        )
        assert x["line_of_sight"] == list(s.plan.report.line_of_sight) and x["hold"] is False
    summary = json.loads((out / "summary.json").read_text())
    assert summary["replans"] == len(live.replans)
    assert sum(summary["safety"].values()) == len(live.replans) and summary["hold_steps"] == 0
    assert summary["replan_ms"]["n"] == len(live.replans) and summary["replan_ms"]["median"] > 0
    # the first trigger of each replan, counted by its Trigger value (the first: no plan yet)
    assert (
        sum(summary["triggers"].values()) == len(live.replans)
        and summary["triggers"]["no_plan"] == 1
    )
    assert set(summary["triggers"]) <= {str(t) for t in Trigger}
    chosen = np.concatenate(
        [s.plan.report.chosen_scores for s in live.replans if s.plan is not None]
    )
    assert summary["chosen_scores"]["max"] == pytest.approx(float(chosen.max()), abs=1e-12)
    text = capsys.readouterr().out
    assert f"{len(live.replans)} replans" in text and "replan ms: median" in text
    assert set(summary["stage_ms_median"]) >= {"render_score", "qp", "total"}
    assert plan_replay.main(args) == 1  # refuses to overwrite without --force
    # a window: steps from 2 s after the first pose for 2 s (11 steps at 5 Hz, ends included)
    part = Namespace(**{**vars(args), "out": tmp_path / "part", "start": 2.0, "duration": 2.0})
    assert plan_replay.main(part) == 0
    window = [json.loads(x) for x in (tmp_path / "part" / "plans.jsonl").read_text().splitlines()]
    assert [x["step"] for x in window] == list(range(10, 21))
    assert window[0]["replanned"] and window[0]["triggers"][0] == "no_plan"
    bad = Namespace(**{**vars(args), "out": tmp_path / "bad", "rate_hz": 0.0})
    assert plan_replay.main(bad) == 2
    bad = Namespace(**{**vars(args), "out": tmp_path / "bad", "topic": ["pose=/x"]})
    assert plan_replay.main(bad) == 2


def test_the_sims_own_values_give_the_wire_plans(
    recorded: dict[str, Any], runs: dict[str, Any]
) -> None:
    """No CDR at all: the world's observations and clouds as values, stamps quantised to the
    nanosecond as the wire does, give the same events and exactly the same plans."""
    world, observer, origin = recorded["world"], recorded["observer"], recorded["origin"]
    events = [
        value_event(MAP_CLOUD, world.background, origin),
        value_event(ACTOR_CLOUD, world.actor_body, origin),
    ]
    events += [
        value_event(POSE, StampedPose(o.stamp_s + origin, o.pose))
        for _, o in observer.between(world.track, -1.0, MISSION_S)
    ]
    events.sort(key=InputEvent.sort_key)
    wire = runs["streams"]["live"].events
    assert [(e.kind, e.stamp_ns) for e in events] == [(e.kind, e.stamp_ns) for e in wire]
    for a, b in zip(events, wire):
        if isinstance(a.value, StampedPose):
            assert isinstance(b.value, StampedPose) and a.value.stamp_s == b.value.stamp_s
            np.testing.assert_array_equal(a.value.pose.p_enu_m, b.value.pose.p_enu_m)
            np.testing.assert_allclose(a.value.pose.q_wxyz, b.value.pose.q_wxyz, rtol=0, atol=1e-15)
        else:
            assert isinstance(b.value, type(a.value))
            np.testing.assert_array_equal(a.value.xyz, b.value.xyz)
            np.testing.assert_array_equal(a.value.rgb, b.value.rgb)
    mine = plan_over_events(events, PlannerConfig(), comms_cfg=recorded["cfg"], rate_hz=5.0)
    assert compare_runs(runs["plans"]["live"], mine, atol=PLAN_ATOL) == []


def test_simulated_px4_closed_loop_gives_the_same_plans(
    runs: dict[str, Any], recorded: dict[str, Any]
) -> None:
    from darhp.sim.eval.replan_replay import plan_with_sim_vehicle

    pcfg = PlannerConfig()
    cfg = recorded["cfg"]
    live, v_live = plan_with_sim_vehicle(runs["streams"]["live"].events, pcfg, comms_cfg=cfg)
    replay, v_replay = plan_with_sim_vehicle(runs["streams"]["replay"].events, pcfg, comms_cfg=cfg)
    assert len(live.replans) > 2 and all(s.error is None for s in live.steps)
    assert compare_runs(live, replay, atol=PLAN_ATOL) == []
    assert v_live.track_error_m == pytest.approx(v_replay.track_error_m, abs=PLAN_ATOL)
    # the simulated PX4 really flew: it moved with the actor and stayed near its plan
    path = np.array([s.vehicle.p_enu_m for s in live.steps])
    assert np.linalg.norm(path[-1] - path[0]) > 3.0
    assert float(np.median(v_live.track_error_m)) < 0.5


# ----------------------------------------------------------------------------- small units


def _pose(stamp_s: float, x: float) -> StampedPose:
    return StampedPose(stamp_s, Pose.from_xyz_yaw(np.array([x, 0.0, 0.0]), 0.0))


def test_header_stamp_is_the_rounded_nanosecond() -> None:
    t = 1_765_000_000.123456789
    payload = codec.encode_pose(_pose(t, 0.0))
    sec, nsec = codec.stamp_to_ros(t)
    assert header_stamp_ns(payload) == sec * 1_000_000_000 + nsec
    decoded = codec.decode_pose(payload)
    # what the wire gives is the quantised stamp; an in-process stream must use the same
    assert decoded.stamp_s == quantise_stamp_s(t)


def test_decode_events_orders_dedupes_and_counts_rejections() -> None:
    cfg = CommsConfig()
    p1, p2 = codec.encode_pose(_pose(10.0, 1.0)), codec.encode_pose(_pose(10.1, 2.0))
    cloud = codec.encode_cloud(make_world(0, points=50).background, 10.0, "map")
    bad_frame = codec.encode_pose(_pose(10.2, 3.0), frame_id="odom")
    items: list[tuple[str, bytes]] = [
        (POSE, p2),
        (POSE, p1),
        (MAP_CLOUD, cloud),
        (MAP_CLOUD, cloud),
        (POSE, p1[:20]),
        (POSE, bad_frame),
    ]
    s = decode_events(items, cfg)
    assert [(e.kind, e.stamp_ns) for e in s.events] == [
        (MAP_CLOUD, 10_000_000_000),
        (POSE, 10_000_000_000),
        (POSE, 10_100_000_000),
    ]
    assert s.repeats == 1
    assert s.rejected == {POSE: {"cdr": 1, "frame_id": 1}}
    assert isinstance(s.events[1], InputEvent) and s.events[1].stamp_s == 10.0


def test_bag_topics_under_a_namespace_and_foreign_topics(tmp_path: Path) -> None:
    ts = codec.typestore()
    bag = tmp_path / "ros2bag"
    with Writer(bag, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        c_pose = w.add_connection("/drone1/target/pose", codec.POSE_STAMPED, typestore=ts)
        c_other = w.add_connection("/drone1/target/pose_cov", codec.POSE_STAMPED, typestore=ts)
        c_str = w.add_connection("/status", codec.STRING, typestore=ts)
        for i in range(3):
            w.write(c_pose, i, codec.encode_pose(_pose(5.0 + 0.1 * i, float(i))))
            w.write(c_other, i, codec.encode_pose(_pose(9.0 + 0.1 * i, 9.0)))
        w.write(c_str, 5, codec.encode_status({"state": "x"}))
    s = read_bag_events(bag, CommsConfig())
    assert [e.kind for e in s.events] == [POSE] * 3
    assert [e.value.pose.p_enu_m[0] for e in s.events if isinstance(e.value, StampedPose)] == [
        0.0,
        1.0,
        2.0,
    ]
    two = tmp_path / "two_drones"
    with Writer(two, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        for ns, x in (("drone1", 1.0), ("drone2", 2.0)):
            c = w.add_connection(f"/{ns}/target/pose", codec.POSE_STAMPED, typestore=ts)
            w.write(c, 1, codec.encode_pose(_pose(5.0, x)))
    with pytest.raises(BagError, match="all look like target_pose"):
        read_bag_events(two, CommsConfig())

    def xs(stream: DecodedStream) -> list[float]:
        return [
            float(e.value.pose.p_enu_m[0])
            for e in stream.events
            if isinstance(e.value, StampedPose)
        ]

    assert xs(read_bag_events(two, CommsConfig(namespace="drone2"))) == [2.0]
    assert xs(read_bag_events(two, CommsConfig(), {POSE: "/drone1/target/pose"})) == [1.0]
    with pytest.raises(ValueError, match="unknown input kind"):
        read_bag_events(two, CommsConfig(), {"pose": "/drone1/target/pose"})
    sq = tmp_path / "sqlite"
    with Writer(sq, version=9, storage_plugin=StoragePlugin.SQLITE3) as w:
        c = w.add_connection("/target/pose", codec.POSE_STAMPED, typestore=ts)
        for i in range(2):
            w.write(c, i, codec.encode_pose(_pose(7.0 + i, float(i))))
    assert [e.stamp_ns for e in read_bag_events(sq, CommsConfig()).events] == [
        7_000_000_000,
        8_000_000_000,
    ]
    empty = tmp_path / "empty"
    with Writer(empty, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        w.write(w.add_connection("/status", codec.STRING, typestore=ts), 1, codec.encode_status({}))
    with pytest.raises(BagError, match="no planner input topic"):
        read_bag_events(empty, CommsConfig())
    with pytest.raises(BagError, match="cannot open bag"):
        read_bag_events(tmp_path / "missing", CommsConfig())


def test_out_of_order_and_conflicting_poses_go_through_the_stores_rules() -> None:
    """Two different poses with one stamp: the canonical order picks the same one whatever
    the arrival order; the other is rejected as the service's store would."""
    a = codec.encode_pose(_pose(1.0, 0.0))
    b1, b2 = (
        codec.encode_pose(_pose(1.1, 0.1)),
        codec.encode_pose(_pose(1.1, 0.5)),
    )  # both plausible (<= 5 m/s)
    c = codec.encode_pose(_pose(1.2, 0.2))
    pcfg = PlannerConfig()
    runs = [
        plan_over_events(decode_events(items, CommsConfig()).events, pcfg, rate_hz=10.0)
        for items in (
            [(POSE, a), (POSE, b1), (POSE, b2), (POSE, c)],
            [(POSE, c), (POSE, b2), (POSE, a), (POSE, b1)],
        )
    ]
    assert compare_runs(runs[0], runs[1]) == []
    assert [s.t_ns for s in runs[0].steps] == [1_000_000_000, 1_100_000_000, 1_200_000_000]
    assert runs[0].store_counters["target/pose"]["rejected"] == {"stamp_order": 1}
    first = runs[0].replans[0].plan
    assert first is not None and first.report.lambda_detect == 0.0
    assert Note.NO_MAP in first.report.notes


def test_a_map_the_planner_refuses_is_counted_and_planning_goes_on(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    from darhp.planner.errors import CloudError
    from darhp.planner.rhp import RecedingHorizonPlanner

    def refuse(self: RecedingHorizonPlanner, cloud: Any) -> None:
        raise CloudError("map too small to render")

    monkeypatch.setattr(RecedingHorizonPlanner, "set_map", refuse)
    cloud = codec.encode_cloud(make_world(0, points=50).background, 1.0, "map")
    items = [(MAP_CLOUD, cloud)] + [
        (POSE, codec.encode_pose(_pose(1.0 + 0.1 * i, 0.1 * i))) for i in range(3)
    ]
    run = plan_over_events(
        decode_events(items, CommsConfig()).events, PlannerConfig(), rate_hz=10.0
    )
    assert run.map_versions == 0 and len(run.input_errors) == 1
    assert "map too small" in run.input_errors[0]
    assert len(run.steps) == 3 and run.steps[0].replanned
    assert run.replans[0].plan is not None and run.replans[0].plan.report.lambda_detect == 0.0


def test_replay_plan_is_a_darhp_command(tmp_path: Path) -> None:
    from darhp import cli

    assert cli.main(["-q", "replay-plan", str(tmp_path / "missing")]) == 1  # BagError, logged


def test_kinematic_follower_is_on_the_plan(runs: dict[str, Any]) -> None:
    live: OfflineRun = runs["plans"]["live"]
    first = live.steps[0]
    pose0 = runs["streams"]["live"].events
    p0 = next(e.value for e in pose0 if isinstance(e.value, StampedPose))
    start = start_state(p0, PlannerConfig())
    np.testing.assert_array_equal(first.vehicle.p_enu_m, start.p_enu_m)
    vs = PlannerConfig().view_sphere
    centre = p0.pose.p_enu_m + np.array([0.0, 0.0, vs.target_height_m])
    assert np.linalg.norm(start.p_enu_m - centre) == pytest.approx(
        vs.r_d_m, abs=1e-9
    )  # on the sphere
    follower = KinematicFollower(start)
    plan = live.replans[0].plan
    assert plan is not None
    t = 0.5 * (plan.times_s[0] + plan.times_s[-1])
    st = follower.state_at(float(t), plan)
    sp = plan.sample(float(t))
    np.testing.assert_array_equal(st.p_enu_m, sp.p_enu_m)
    np.testing.assert_array_equal(st.v_enu_m_s, sp.v_enu_m_s)
    assert st.yaw_rad == sp.yaw_rad
    # after the first plan every replan starts from the plan's own state (vehicle on it)
    assert all(
        s.plan is not None and s.plan.report.initial_state_source == "plan"
        for s in live.replans[1:]
    )
    assert compare_plans(plan, plan) == []
