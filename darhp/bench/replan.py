"""``darhp bench replan --json``: time whole DA-RHP replans on the paper's workload.

Workload: a synthetic snowy yard (``sim.world.synthetic.snow_yard``: white ground with speckle, white snow
mounds, brick-red walls and a dark shed; ``--points`` coloured points, default 200,000 and
1,000,000), a white-clothed actor of a few thousand points, 8 viewpoints x N = 4 steps,
H = 4 s. Each timed replan moves the actor along a loop through the yard at 1.3 m/s and
puts the vehicle near its previous viewpoint (varied per replan), then forces a replan.

The process pins itself to one core (``os.sched_setaffinity``) and sets
``NUMBA_NUM_THREADS`` / BLAS threads to 1 before numba and numpy load. The first
``--warmup`` replans (numba JIT compile, caches) are reported separately and excluded from
the statistics; before any timing, a small map is prepared and planned once so that numba
compiles or loads its cache (``jit_warmup_ms``). Map preparation (``set_map``) is timed
separately too, and so is building the map's clearance field alone (``clearance_field``:
build time and memory); ``stages_ms.clearance_checks`` is the cost of every clearance query
of a replan (candidates, DAG steps, the trajectory, line of sight), ``stages_ms.repair`` the
re-solves of trajectories that needed a repair, ``safety_status`` how the plans stood.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from typing import Any

from .util import pin_one_core

STAGES = ("render_score", "dag", "qp", "safety", "yaw", "predict", "total", "clearance_checks", "repair")
ACTOR_SPEED_M_S = 1.3
TARGET_TOTAL_MS = 20.0  # issue 2: a whole replan <= 20 ms median at 200k points on one core
TARGET_SAFETY_MS = 3.0  # issue 7: the clearance checks of a replan <= 3 ms at 200k points


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--json", action="store_true", help="print JSON (the only output format)")
    parser.add_argument("--points", type=int, action="append", default=None,
                        help="background points (repeatable; default 200000 and 1000000)")
    parser.add_argument("--replans", type=int, default=50, help="timed replans per size (>= 1)")
    parser.add_argument("--warmup", type=int, default=3, help="untimed warm-up replans (JIT)")
    parser.add_argument("--actor-points", type=int, default=3000, help="actor cloud points")
    parser.add_argument("--resolution", type=str, default=None,
                        help="render resolution WxH (default: the planner config's)")
    parser.add_argument("--seed", type=int, default=0, help="scene and workload seed")
    parser.add_argument("--config", type=str, default=None,
                        help="TOML file whose [planner] table overrides the defaults (e.g. another "
                             "[planner.detectability] metric)")
    parser.add_argument("--no-pin", action="store_true", help="do not pin to one core")
    parser.add_argument("--timer", choices=("wall", "cpu"), default="wall",
                        help="stage timer: wall (time.perf_counter, default) or cpu (this thread's "
                             "CPU time, time.thread_time: not inflated when other jobs share the core)")


def _actor_track(t_s: Any) -> tuple[Any, Any]:
    """Actor position (3,) and velocity (3,) on a 12 m-radius loop at 1.3 m/s."""
    import numpy as np

    w = ACTOR_SPEED_M_S / 12.0
    p = np.array([12.0 * np.cos(w * t_s), 12.0 * np.sin(w * t_s), 0.0])
    v = np.array([-12.0 * w * np.sin(w * t_s), 12.0 * w * np.cos(w * t_s), 0.0])
    return p, v


def _stats(values: list[float]) -> dict[str, float]:
    import numpy as np

    a = np.asarray(values, dtype=np.float64)
    return {
        "median": round(float(np.median(a)), 3),
        "p95": round(float(np.percentile(a, 95)), 3),
        "mean": round(float(a.mean()), 3),
        "max": round(float(a.max()), 3),
    }


def run_size(n_points: int, args: argparse.Namespace, config: Any) -> dict[str, Any]:
    import time

    import numpy as np

    from ..planner.geometry import Pose, StampedPose, VehicleState
    from ..planner.rhp import RecedingHorizonPlanner
    from ..sim.world.synthetic import snow_yard, white_actor

    rng = np.random.default_rng(args.seed + n_points)
    background = snow_yard(n_points, args.seed)
    actor = white_actor(args.actor_points, args.seed)
    timer = time.thread_time if args.timer == "cpu" else time.perf_counter
    planner = RecedingHorizonPlanner(config, timer=timer)
    planner.set_map(background)
    map_ms = planner.map_prepare_ms
    planner.set_actor_cloud(actor)
    field_info: dict[str, Any] | None = None
    if config.clearance_m > 0:
        from ..planner.clearance import build_clearance_field

        t_f = time.perf_counter()
        field = build_clearance_field(background.xyz, voxel_m=config.clearance_voxel_m)
        field_info = {"build_ms": round(1e3 * (time.perf_counter() - t_f), 3),
                      "nbytes": int(field.nbytes), "mbytes": round(field.nbytes / 2**20, 2),
                      "voxel_m": float(field.voxel_m), "shape": [int(x) for x in field.shape]}
    safety: dict[str, int] = {}

    warm: list[float] = []
    samples: dict[str, list[float]] = {s: [] for s in STAGES}
    wall_total: list[float] = []
    cpu_total: list[float] = []
    failures: list[str] = []
    views: list[int] = []
    sources: dict[str, int] = {}
    n_total = args.warmup + args.replans
    for k in range(n_total):
        now = 0.7 * k + float(rng.uniform(0.0, 0.2))
        hist = []
        for j in range(10):
            ts = now - 0.1 * (9 - j)
            p, _ = _actor_track(ts)
            hist.append(StampedPose(ts, Pose.from_xyz_yaw(p + rng.normal(0, 0.03, 3), 0.0)))
        p, v = _actor_track(now)
        plan = planner.plan
        if plan is not None and rng.random() < 0.5:
            sp = plan.sample(now)  # tracking the plan
            veh = VehicleState(sp.p_enu_m + rng.normal(0, 0.1, 3), sp.v_enu_m_s, sp.a_enu_m_s2, sp.yaw_rad)
        else:
            bearing = float(rng.uniform(-np.pi, np.pi))
            off = np.array([5.0 * np.cos(bearing), 5.0 * np.sin(bearing), 2.0 + rng.uniform(0, 1.5)])
            veh = VehicleState(p + off, v + rng.normal(0, 0.3, 3), np.zeros(3), bearing + np.pi)
        t0 = time.perf_counter()
        c0 = time.thread_time()
        res = planner.replan(hist, now, veh, reason="bench")
        cpu_ms = 1e3 * (time.thread_time() - c0)
        wall_ms = 1e3 * (time.perf_counter() - t0)
        if k < args.warmup:
            warm.append(round(wall_ms, 3))
            continue
        if not res.replanned or res.plan is None:
            failures.append(res.error or res.reason)
            continue
        for s in STAGES:
            samples[s].append(float(res.plan.timings_ms.get(s, 0.0)))
        wall_total.append(wall_ms)
        cpu_total.append(cpu_ms)
        views.append(int(sum(np.count_nonzero(~np.isnan(sc)) for sc in res.plan.scores)))
        src = res.plan.initial_state_source
        sources[src] = sources.get(src, 0) + 1
        st = str(res.plan.safety)
        safety[st] = safety.get(st, 0) + 1
    return {
        "background_points": n_points,
        "actor_points": args.actor_points,
        "map_prepare_ms": round(map_ms, 3),
        "clearance_field": field_info,
        "safety_status": safety,
        "warmup_replans_ms": warm,
        "timed_replans": len(samples["total"]),
        "failed_replans": len(failures),
        "failures": failures[:5],
        "initial_state_sources": sources,
        "stages_ms": {s: _stats(v) for s, v in samples.items() if v},
        "replan_wall_ms": _stats(wall_total) if wall_total else None,
        "replan_cpu_ms": _stats(cpu_total) if cpu_total else None,
        "views_scored_mean": round(float(np.mean(views)), 2) if views else None,
    }


def _jit_warmup(config: Any, seed: int) -> float:
    """Prepare a small map and replan once, so that numba compiles (or loads its cache)
    before anything is timed; returns the wall time in ms."""
    import time

    import numpy as np

    from ..planner.geometry import Pose, StampedPose, VehicleState
    from ..planner.rhp import RecedingHorizonPlanner
    from ..sim.world.synthetic import snow_yard, white_actor

    t0 = time.perf_counter()
    planner = RecedingHorizonPlanner(config)
    planner.set_map(snow_yard(5_000, seed))
    planner.set_actor_cloud(white_actor(300, seed))
    hist = [StampedPose(0.1 * k, Pose.from_xyz_yaw(np.array([0.1 * k, 0.0, 0.0]), 0.0)) for k in range(5)]
    planner.replan(hist, 0.4, VehicleState(np.array([5.0, 0, 3.0]), np.zeros(3), np.zeros(3), np.pi))
    return round(1e3 * (time.perf_counter() - t0), 3)


def main(args: argparse.Namespace) -> int:
    if args.replans < 1 or args.warmup < 0:
        print("error: --replans must be >= 1 and --warmup >= 0", file=sys.stderr)
        return 2
    affinity = None if args.no_pin else pin_one_core(single_thread_env=True)
    load_start = os.getloadavg()
    import dataclasses

    import numba

    from ..planner.config import PlannerConfig

    config = PlannerConfig()
    if args.config:
        import tomllib

        from ..planner.config import from_mapping

        try:
            with open(args.config, "rb") as fh:
                config = from_mapping(PlannerConfig, tomllib.load(fh).get("planner", {}), where="planner")
        except (OSError, ValueError) as exc:
            print(f"error: --config {args.config}: {exc}", file=sys.stderr)
            return 2
    if args.resolution:
        try:
            w_px, h_px = (int(x) for x in args.resolution.lower().split("x"))
        except ValueError:
            print(f"error: --resolution {args.resolution!r}; expected WxH, e.g. 64x48", file=sys.stderr)
            return 2
        config = dataclasses.replace(
            config, render=dataclasses.replace(config.render, width_px=w_px, height_px=h_px))
    sizes = args.points or [200_000, 1_000_000]
    jit_ms = _jit_warmup(config, args.seed)
    runs = [run_size(n, args, config) for n in sizes]
    out = {
        "benchmark": "replan",
        "one_core": affinity is not None and len(affinity) == 1,
        "cpu_affinity": affinity,
        "numba_num_threads": int(numba.config.NUMBA_NUM_THREADS),
        "loadavg_1m_start": round(load_start[0], 2),
        "loadavg_1m_end": round(os.getloadavg()[0], 2),
        "cpu_count": os.cpu_count(),
        "resolution": f"{config.render.width_px}x{config.render.height_px}",
        "hfov_deg": config.render.hfov_deg,
        "horizon_s": config.horizon_s,
        "n_steps": config.n_steps,
        "viewpoints_per_step": config.view_sphere.size,
        "lambda_detect": config.lambda_detect,
        "detectability": dataclasses.asdict(config.detectability),
        "r_max_m": config.r_max_m,
        "jit_warmup_ms": jit_ms,
        "runs": runs,
        "target_total_median_ms_at_200k": TARGET_TOTAL_MS,
        "target_clearance_checks_median_ms_at_200k": TARGET_SAFETY_MS,
        "clearance_m": config.clearance_m,
        "paper_ms": {"detectability": 220.0, "graph_search": 1.0, "qp": 3.0,
                     "cpu": "i7-6700K @ 4 GHz, 200k points, 32 views"},
        "stage_timer": "time.thread_time (CPU)" if args.timer == "cpu" else "time.perf_counter (wall)",
        "note": "stages_ms from the planner's injected timer; replan_wall_ms / replan_cpu_ms "
                "around each whole replan (CPU time is what a quiet core would take); warm-up "
                "replans (numba JIT) excluded; map preparation timed separately",
    }
    print(json.dumps(out, indent=2))
    return 0
