"""Tests of sim.eval.metric (``darhp evaluate metric``): the rank correlations against a
brute-force computation, the clip design (view spheres, ranges, clear viewpoints), the
camera motion against analytic answers, and one tiny clip end to end (pure, picklable)."""

from __future__ import annotations

import dataclasses
import itertools
import json
import math
import pickle
import types

import numpy as np
import pytest

from darhp.sim.eval import metric as me
from darhp.sim.world.actor import ActorTrack
from darhp.sim.world.scene import Kind, generate_scene


def brute_ranks(x):
    """Average ranks (1-based) by counting: rank = #smaller + (#equal + 1) / 2."""
    return np.array([sum(v < xi for v in x) + (sum(v == xi for v in x) + 1) / 2 for xi in x], float)


def brute_spearman(x, y):
    rx, ry = brute_ranks(x), brute_ranks(y)
    mx, my = rx.mean(), ry.mean()
    num = sum((a - mx) * (b - my) for a, b in zip(rx, ry))
    den = math.sqrt(sum((a - mx) ** 2 for a in rx) * sum((b - my) ** 2 for b in ry))
    return num / den


def brute_kendall_tau_b(x, y):
    """tau-b = (concordant - discordant) / sqrt((n0 - ties_x)(n0 - ties_y)), over all pairs."""
    conc = disc = tx = ty = 0
    n0 = 0
    for i, j in itertools.combinations(range(len(x)), 2):
        n0 += 1
        dx, dy = np.sign(x[i] - x[j]), np.sign(y[i] - y[j])
        if dx == 0:
            tx += 1
        if dy == 0:
            ty += 1
        if dx * dy > 0:
            conc += 1
        elif dx * dy < 0:
            disc += 1
    return (conc - disc) / math.sqrt((n0 - tx) * (n0 - ty))


@pytest.mark.parametrize("seed", range(6))
def test_rank_correlations_equal_brute_force_with_ties(seed):
    rng = np.random.default_rng(seed)
    n = int(rng.integers(5, 40))
    x = rng.integers(0, 6, n).astype(float)  # many ties
    y = x * rng.uniform(-1, 1) + rng.integers(0, 4, n)
    rho, tau = me.rank_correlations(x, y)
    assert rho == pytest.approx(brute_spearman(x, y), abs=1e-12)
    assert tau == pytest.approx(brute_kendall_tau_b(x, y), abs=1e-12)


def test_rank_correlations_undefined_for_constant_or_tiny_samples():
    assert all(math.isnan(v) for v in me.rank_correlations(np.ones(5), np.arange(5.0)))
    assert all(math.isnan(v) for v in me.rank_correlations(np.arange(2.0), np.arange(2.0)))


def _fake_results(rng, n_groups=7, per=8):
    out = []
    for g in range(n_groups):
        for k in range(per):
            s = float(rng.uniform(0, 5))
            r = me.ClipResult(
                g * per + k,
                g,
                scores={"a": s, "b": float(rng.uniform())},
                planner_actor_px=10,
                planner_visible_fraction=1.0,
                footage_actor_px=50,
                visible_frames=5,
            )
            r.trackers = {
                "T1": {
                    "mean_iou": min(1.0, 0.2 * s + float(rng.normal(0, 0.3))),
                    "frac_iou_ge_0_4": 0.0,
                },
                "T2": {"mean_iou": float(rng.uniform()), "frac_iou_ge_0_4": 0.0},
            }
            out.append(r)
    # a group whose tracker is constant: undefined there, left out of the mean
    for r in out[:per]:
        r.trackers["T2"]["mean_iou"] = 0.0
    return out


def test_correlation_table_equals_brute_force_per_group_and_pooled():
    rng = np.random.default_rng(11)
    res = _fake_results(rng)
    table = me.correlation_table(res, ["a", "b"], ["T1", "T2"], n_boot=50)
    for v in ("a", "b"):
        for t in ("T1", "T2"):
            x = np.array([r.scores[v] for r in res])
            y = np.array([r.trackers[t]["mean_iou"] for r in res])
            g = np.array([r.group for r in res])
            rhos = [brute_spearman(x[g == k], y[g == k]) for k in range(7) if np.ptp(y[g == k]) > 0]
            taus = [
                brute_kendall_tau_b(x[g == k], y[g == k]) for k in range(7) if np.ptp(y[g == k]) > 0
            ]
            row = table[v]["trackers"][t]
            assert row["within_spearman"] == pytest.approx(np.mean(rhos), abs=1e-12)
            assert row["within_kendall"] == pytest.approx(np.mean(taus), abs=1e-12)
            assert row["groups_defined"] == len(rhos)
            assert row["pooled_spearman"] == pytest.approx(brute_spearman(x, y), abs=1e-12)
            assert row["pooled_kendall"] == pytest.approx(brute_kendall_tau_b(x, y), abs=1e-12)
            lo, hi = row["within_spearman_ci"]
            assert lo <= row["within_spearman"] <= hi
        mean = np.mean([table[v]["trackers"][t]["within_spearman"] for t in ("T1", "T2")])
        assert table[v]["mean_within_spearman"] == pytest.approx(mean, abs=1e-12)
    assert table["a"]["trackers"]["T1"]["within_spearman"] > 0.3  # built to correlate


def test_clip_specs_are_view_spheres_within_the_ranges_and_clear():
    specs = me.make_clip_specs([3, 4], 64, seed=2)
    assert len(specs) >= 64 and [s.clip_id for s in specs] == list(range(len(specs)))
    # left-out viewpoints are made up by more groups, whose clips come last
    groups_in_order = list(dict.fromkeys(s.group for s in specs))
    assert len(groups_in_order) > 64 // 8  # some spheres lost viewpoints: topped up
    assert groups_in_order[-1] == max(s.group for s in specs)
    assert specs == me.make_clip_specs([3, 4], 64, seed=2)  # deterministic
    by_group: dict[int, list[me.ClipSpec]] = {}
    for s in specs:
        by_group.setdefault(s.group, []).append(s)
        assert 10.0 <= math.degrees(s.elevation_rad) <= 60.0 and 3.0 <= s.distance_m <= 8.0
    for members in by_group.values():
        assert (
            len({(m.scene_seed, m.t0_s, m.elevation_rad, m.distance_m, m.motion) for m in members})
            == 1
        )
        steps = np.diff(sorted(m.azimuth_rad for m in members)) / (2 * np.pi / 8)
        assert np.allclose(steps, np.round(steps)) and np.all(np.round(steps) >= 1)
    assert {s.motion for s in specs} == set(me.MOTIONS)
    for seed in (3, 4):
        scene = generate_scene(seed, kind="mixed")
        track = ActorTrack(scene.route_enu_m, duration_s=me.scene_duration_s(), seed=seed)
        solids = [p for p in scene.primitives if p.kind != Kind.PLANE]
        for s in specs:
            if s.scene_seed != seed:
                continue
            for pose in me.clip_camera_poses(dataclasses.replace(s, jitter_m=0.0), track):
                assert not any(
                    bool(p.inside(pose.eye_enu_m[None], margin_m=0.2)[0]) for p in solids
                )


def test_camera_motion_follows_the_sphere_and_tilts_with_acceleration():
    from darhp.planner.viewsphere import ViewSphereParams

    assert me.TARGET_HEIGHT_M == ViewSphereParams().target_height_m  # where the planner looks
    scene = generate_scene(0, kind="mixed")
    track = ActorTrack(scene.route_enu_m, duration_s=60.0, seed=0)
    base = me.ClipSpec(
        0,
        0,
        0,
        "mixed",
        1000,
        20.0,
        0.3,
        math.radians(30),
        5.0,
        "hover",
        1.0,
        3.0,
        3.0,
        12,
        10.0,
        jitter_m=0.0,
    )
    times = me.clip_times(base)
    for motion in me.MOTIONS:
        spec = dataclasses.replace(base, motion=motion, camera_attitude="level")
        poses = me.clip_camera_poses(spec, track)
        az = me.clip_azimuths(spec, times - spec.t0_s)
        for pose, t, a in zip(poses, times, az):
            c = track.pose_at(float(t)).p_enu_m + np.array([0.0, 0.0, 0.9])
            off = pose.eye_enu_m - c
            assert np.linalg.norm(off) == pytest.approx(5.0, abs=1e-9)
            assert math.atan2(off[1], off[0]) == pytest.approx(
                math.remainder(a, 2 * math.pi), abs=1e-9
            )
            # looking at the centre: the optical axis (camera z) points at it
            assert pose.R_world_cam[:, 2] @ (-off / 5.0) == pytest.approx(1.0, abs=1e-9)
        # the arc flown round the actor: none, v T, or 1/2 a t_v^2 + v (T - t_v) (t_v = v / a = 1 s)
        T, r_h = 1.1, 5.0 * math.cos(math.radians(30))
        arc = {"hover": 0.0, "orbit": 3.0 * T, "swing": 0.5 * 3.0 * 1.0 + 3.0 * (T - 1.0)}[motion]
        assert az[-1] - az[0] == pytest.approx(arc / r_h, abs=1e-9)
    # body attitude: the camera's horizontal axis tilts with the lateral acceleration of a swing
    spec = dataclasses.replace(base, motion="swing")
    tilt = [abs(math.asin(p.R_world_cam[2, 0])) for p in me.clip_camera_poses(spec, track)]
    level = [
        abs(math.asin(p.R_world_cam[2, 0]))
        for p in me.clip_camera_poses(dataclasses.replace(spec, camera_attitude="level"), track)
    ]
    assert max(level) < 1e-9 and max(tilt) > math.radians(3)


def test_one_clip_end_to_end_is_pure_and_picklable():
    spec = me.make_clip_specs([5], 8, points=20_000, n_frames=3, seed=1)[0]
    vp = me.variant_params(["paper", "window3", "crop4_window3"])
    a = me.run_clip(spec, vp, ["CSRT", "ColorDetector"])
    b = pickle.loads(
        pickle.dumps(me.run_clip(pickle.loads(pickle.dumps(spec)), vp, ["CSRT", "ColorDetector"]))
    )
    assert a.scores == b.scores and a.trackers == b.trackers
    assert set(a.scores) == set(vp) and set(a.trackers) == {"CSRT", "ColorDetector"}
    assert a.footage_actor_px > 0 and a.visible_frames == 3
    assert all(0.0 <= v["mean_iou"] <= 1.0 for v in a.trackers.values())
    # the oracle: each uncropped variant's score on the first footage frame and its true mask
    assert a.footage_scores == b.footage_scores
    assert set(a.footage_scores) == {me.FOOTAGE_PREFIX + "paper", me.FOOTAGE_PREFIX + "window3"}
    assert me.score_of(a, "paper") == a.scores["paper"]
    assert me.score_of(a, me.FOOTAGE_PREFIX + "window3") == a.footage_scores["footage:window3"]


def test_footage_scores_equal_the_variance_ratio_of_the_frame_and_0_without_actor():
    from darhp.planner.detectability import variance_ratio

    rng = np.random.default_rng(4)
    rgb = rng.integers(0, 255, (48, 64, 3), dtype=np.uint8)
    mask = np.zeros((48, 64), bool)
    mask[20:30, 28:36] = True
    vp = me.variant_params(["paper", "collins", "crop4_paper"])
    frame = types.SimpleNamespace(rgb=rgb, actor_mask=mask)
    got = me.footage_scores(frame, vp)
    assert got == {
        "footage:paper": variance_ratio(rgb, mask, params=vp["paper"]),
        "footage:collins": variance_ratio(rgb, mask, params=vp["collins"]),
    }
    assert got["footage:paper"] != got["footage:collins"]  # weighted vs unweighted
    empty = types.SimpleNamespace(rgb=rgb, actor_mask=np.zeros_like(mask))
    assert me.footage_scores(empty, vp) == {"footage:paper": 0.0, "footage:collins": 0.0}


def test_rescore_adds_a_variant_and_keeps_the_footage_results():
    spec = me.make_clip_specs([5], 8, points=20_000, n_frames=3, seed=1)[0]
    a = me.run_clip(spec, me.variant_params(["paper"]), ["ColorDetector"])
    b = me.rescore_clip((spec, a), me.variant_params(["paper", "paper_px2"]))
    assert b.scores["paper"] == a.scores["paper"]  # the same render scored again
    assert a.planner_actor_px > 5
    assert b.scores["paper_px2"] == pytest.approx(
        a.scores["paper"] * (a.planner_actor_px / 5) ** 2, rel=1e-12
    )
    assert b.trackers == a.trackers and b.footage_scores == a.footage_scores
    assert "paper_px2" not in a.scores  # the recorded result is not mutated


def test_a_resumed_run_keeps_its_clips_and_equals_an_uninterrupted_one(tmp_path):
    kw = dict(
        seeds=(5, 6),
        clips=16,
        points=20_000,
        frames=3,
        trackers=("ColorDetector",),
        variants=("paper",),
        bootstrap=20,
        workers=1,
    )
    full = me.measure_metric(me.MetricSpec(out=tmp_path / "full", **kw))
    lines = (tmp_path / "full" / "clips.jsonl").read_text().splitlines()
    assert len(lines) == full["setup"]["clips"] >= 12
    # a run stopped after 5 clips, killed while writing the 6th
    part = tmp_path / "part"
    part.mkdir()
    (part / "clips.jsonl").write_text("\n".join(lines[:5]) + "\n" + lines[5][:40])
    kept_ids = {json.loads(ln)["clip_id"] for ln in lines[:5]}
    marker = {json.loads(ln)["clip_id"]: json.loads(ln)["wall_s"] for ln in lines[:5]}
    resumed = me.measure_metric(me.MetricSpec(out=part, resume=True, **kw))
    assert resumed["mean_iou"] == full["mean_iou"]
    got = [json.loads(ln) for ln in (part / "clips.jsonl").read_text().splitlines()]
    assert sorted(d["clip_id"] for d in got) == sorted(json.loads(ln)["clip_id"] for ln in lines)
    # the kept clips were not run again (their recorded timings are still there)
    assert {d["clip_id"]: d["wall_s"] for d in got if d["clip_id"] in kept_ids} == marker
    # clips recorded with other options are refused, not mixed in
    with pytest.raises(me.MetricError, match="other options"):
        me.measure_metric(me.MetricSpec(out=part, resume=True, **{**kw, "frames": 4}))


def test_bearing_from_behind_is_zero_behind_the_walking_actor():
    spec = me.make_clip_specs([5], 8, points=20_000, n_frames=3, seed=1)[0]
    track = me._track_of(spec.scene_seed, spec.scene_kind)
    yaw = float(track.yaws_at(np.array([spec.t0_s]))[0])
    for rel in (0.0, 0.5, -1.2, math.pi / 2, 3.0):
        s = dataclasses.replace(spec, azimuth_rad=yaw + math.pi + rel + 4 * math.pi)
        assert me.bearing_from_behind(s) == pytest.approx(rel, abs=1e-9)
    # behind: the camera is on the side the actor comes from
    behind = dataclasses.replace(spec, azimuth_rad=yaw + math.pi)
    eye_dir = np.array([math.cos(behind.azimuth_rad), math.sin(behind.azimuth_rad)])
    vel = track.velocity_at(spec.t0_s)[:2]
    assert eye_dir @ vel < 0


def test_view_choice_table_equals_a_brute_force_count():
    rng = np.random.default_rng(3)
    results, bearings = [], {}
    cid = 0
    for g in range(7):
        n = int(rng.integers(2, 8))
        offs = rng.uniform(-math.pi, math.pi, n)
        if g == 6:
            offs = np.full(n, 2.0)  # no view near behind: left out
        for k in range(n):
            r = me.ClipResult(cid, g, scores={"s": float(rng.integers(0, 4))})
            r.trackers = {
                t: {"mean_iou": float(rng.uniform()), "frac_iou_ge_0_4": 0.0} for t in "AB"
            }
            results.append(r)
            bearings[cid] = float(offs[k])
            cid += 1
    got = me.view_choice_table(results, bearings, ["s"], ["A", "B"], chase_within_rad=1.0)
    want_spheres = 0
    acc = {t: {"chase": [], "best": [], "mean": [], "worst": [], "pick": []} for t in "AB"}
    for g in range(7):
        m = [r for r in results if r.group == g]
        near = [abs(bearings[r.clip_id]) for r in m]
        if min(near) > 1.0:
            continue
        want_spheres += 1
        chase = m[near.index(min(near))]
        top = max(r.scores["s"] for r in m)
        pick = next(r for r in m if r.scores["s"] == top)
        for t in "AB":
            vals = [r.trackers[t]["mean_iou"] for r in m]
            acc[t]["chase"].append(chase.trackers[t]["mean_iou"])
            acc[t]["best"].append(max(vals))
            acc[t]["mean"].append(sum(vals) / len(vals))
            acc[t]["worst"].append(min(vals))
            acc[t]["pick"].append(pick.trackers[t]["mean_iou"])
    assert got["spheres"] == want_spheres >= 3
    for t in "AB":
        v = got["views"][t]
        for key in ("chase", "best", "mean", "worst"):
            assert v[key] == pytest.approx(np.mean(acc[t][key]), rel=1e-12)
        assert v["best_gain"] == pytest.approx(v["best"] - v["chase"], rel=1e-12)
        assert got["picked"]["s"][t]["picked"] == pytest.approx(np.mean(acc[t]["pick"]), rel=1e-12)
        assert got["picked"]["s"][t]["gain"] == pytest.approx(
            np.mean(acc[t]["pick"]) - np.mean(acc[t]["chase"]), rel=1e-12
        )
    assert "oracle" in me.view_choice_markdown(got, ["A", "B"])
