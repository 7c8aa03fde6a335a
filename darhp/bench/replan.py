"""``darhp bench replan --json``: time whole DA-RHP replans on the paper's workload.

Workload: a synthetic snowy yard (``sim.world.synthetic.snow_yard``: white ground with speckle,
white snow mounds, brick-red walls and a dark shed; ``--points`` coloured points, default 200,000,
1,000,000 and 5,000,000), a white-clothed actor of a few thousand points, 8 viewpoints x
N = 4 steps, H = 4 s. Each timed replan moves the actor along a loop through the yard at
1.3 m/s and puts the vehicle near its previous viewpoint (varied per replan), then forces a
replan.

The process pins itself to one core (``os.sched_setaffinity``) and sets
``NUMBA_NUM_THREADS`` / BLAS threads to 1 before numba and numpy load. The first
``--warmup`` replans (numba JIT compile, caches) are reported separately and excluded from
the statistics; before any timing, a small map is prepared and planned once so that numba
compiles or loads its cache (``jit_warmup_ms``). Map preparation (``prepare_map``'s two
parts: the renderer's LODs and the clearance field, wall and CPU time, and the field's
memory) is timed separately; ``stages_ms.clearance_checks`` is the cost of every clearance
query of a replan (candidates, DAG steps, the trajectory, line of sight),
``stages_ms.repair`` the re-solves of trajectories that needed a repair, ``safety_status``
how the plans stood. Each run carries the issue's targets for its size.

``--rounds K`` repeats the whole measurement K times, interleaved (round 1: every size's map
prepared and its replans timed, then round 2, ...), each round the same workload on a fresh
planner, so a machine whose speed drifts (a shared VM) slows all sizes alike and the goals
are judged on K x ``--replans`` samples: ``stages_ms`` and the map preparation are the
median over all replans (over the rounds for the preparation), ``rounds`` per run the
median of each round, their spread and the 1-minute load average at each round's end.
``--cpu`` picks the core (default: the last one the process may use).

``--scaling`` prints instead how each stage grows: the stage medians over map sizes x views
per sphere (8, 16, 32 azimuths) x steps N (4, 8), the map prepared once per size.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from typing import Any

from .util import cpu_ticks, pin_one_core, steal_percent

STAGES = (
    "render_score",
    "dag",
    "qp",
    "safety",
    "yaw",
    "predict",
    "total",
    "clearance_checks",
    "repair",
)
ACTOR_SPEED_M_S = 1.3
SIZES = (200_000, 1_000_000, 5_000_000)  # default --points
SCALING_VIEWS = (8, 16, 32)  # --scaling: views per sphere (azimuths on the ring)
SCALING_STEPS = (4, 8)  # --scaling: steps N over the same horizon
# the goals, one core: whole replan median (ms) and map preparation (ms) by map size
TARGET_TOTAL_MS = {200_000: 6.0, 1_000_000: 8.0, 5_000_000: 30.0}
TARGET_MAP_PREPARE_MS = {200_000: 300.0, 1_000_000: 1000.0}
# stage goals (median ms, every size)
TARGET_STAGE_MS = {"dag": 0.4, "qp": 0.5, "yaw": 0.1, "predict": 0.1}
TARGET_SAFETY_MS = 3.0  # the goal: the clearance checks of a replan <= 3 ms at 200k points


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--json", action="store_true", help="print JSON (the only output format)")
    parser.add_argument(
        "--points",
        type=int,
        action="append",
        default=None,
        help="background points (repeatable; default 200000, 1000000 and 5000000)",
    )
    parser.add_argument("--replans", type=int, default=50, help="timed replans per size (>= 1)")
    parser.add_argument("--warmup", type=int, default=3, help="untimed warm-up replans (JIT)")
    parser.add_argument("--actor-points", type=int, default=3000, help="actor cloud points")
    parser.add_argument(
        "--resolution",
        type=str,
        default=None,
        help="render resolution WxH (default: the planner config's)",
    )
    parser.add_argument("--seed", type=int, default=0, help="scene and workload seed")
    parser.add_argument(
        "--config",
        type=str,
        default=None,
        help="TOML file whose [planner] table overrides the defaults (e.g. another "
        "[planner.detectability] metric)",
    )
    parser.add_argument(
        "--rounds",
        type=int,
        default=1,
        help="repeat the measurement in K interleaved rounds (every size per round): "
        "medians over all K x --replans replans, with the spread of the round medians",
    )
    parser.add_argument("--no-pin", action="store_true", help="do not pin to one core")
    parser.add_argument(
        "--cpu", type=int, default=None, help="the core to pin to (default: the last allowed)"
    )
    parser.add_argument(
        "--timer",
        choices=("wall", "cpu"),
        default="wall",
        help="stage timer: wall (time.perf_counter, default) or cpu (this thread's "
        "CPU time, time.thread_time: not inflated when other jobs share the core)",
    )
    parser.add_argument(
        "--scaling",
        action="store_true",
        help="instead: the stage medians over points x views per sphere (8, 16, 32) x "
        "steps N (4, 8) as a JSON table (use a small --replans, e.g. 15)",
    )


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


def prepare(
    n_points: int, args: argparse.Namespace, config: Any, background: Any = None
) -> tuple[Any, dict[str, Any]]:
    """The bench map of ``n_points`` (``background``, generated here when None) prepared for
    ``config`` (a ``PreparedMap``) and how long each part took: the renderer's LODs and the
    clearance field, wall and CPU ms, and the field's size."""
    import time

    from ..planner.clearance import build_clearance_field
    from ..planner.render import prepare_background
    from ..planner.rhp import PreparedMap
    from ..sim.world.synthetic import snow_yard

    if background is None:
        background = snow_yard(n_points, args.seed)

    def timed(fn: Any) -> tuple[Any, float, float]:
        w, c = time.perf_counter(), time.thread_time()
        out = fn()
        return out, 1e3 * (time.perf_counter() - w), 1e3 * (time.thread_time() - c)

    lods, lod_wall, lod_cpu = timed(lambda: prepare_background(background, config.render))
    field, field_wall, field_cpu = (
        timed(lambda: build_clearance_field(background.xyz, voxel_m=config.clearance_voxel_m))
        if config.clearance_m > 0
        else (None, 0.0, 0.0)
    )
    info: dict[str, Any] = {
        "map_prepare_ms": round(lod_wall + field_wall, 3),
        "map_prepare_cpu_ms": round(lod_cpu + field_cpu, 3),
        "render_lods_ms": {
            "wall": round(lod_wall, 3),
            "cpu": round(lod_cpu, 3),
            "lod0_points": lods.level_size(0),
            "stored_points": int(len(lods.xyz)),
        },
        "clearance_field": None
        if field is None
        else {
            "build_ms": round(field_wall, 3),
            "build_cpu_ms": round(field_cpu, 3),
            "nbytes": int(field.nbytes),
            "mbytes": round(field.nbytes / 2**20, 2),
            "voxel_m": float(field.voxel_m),
            "shape": [int(x) for x in field.shape],
        },
    }
    return PreparedMap(lods, field), info


def _timed_replans(n_points: int, args: argparse.Namespace, config: Any, prepared: Any) -> Any:
    """One round: ``args.warmup + args.replans`` replans on ``prepared`` with ``config``, a
    fresh planner and the same workload every round; the raw samples (a ``_Round``)."""
    import time

    import numpy as np

    from ..planner.geometry import Pose, StampedPose, VehicleState
    from ..planner.rhp import RecedingHorizonPlanner
    from ..sim.world.synthetic import white_actor

    rng = np.random.default_rng(args.seed + n_points)
    actor = white_actor(args.actor_points, args.seed)
    timer = time.thread_time if args.timer == "cpu" else time.perf_counter
    planner = RecedingHorizonPlanner(config, timer=timer)
    planner.set_prepared_map(prepared)
    planner.set_actor_cloud(actor)
    out = _Round()
    out.calibration_ms = _calibration_ms()
    cpu = sorted(os.sched_getaffinity(0))[0] if hasattr(os, "sched_getaffinity") else 0
    ticks = cpu_ticks(cpu)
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
            veh = VehicleState(
                sp.p_enu_m + rng.normal(0, 0.1, 3), sp.v_enu_m_s, sp.a_enu_m_s2, sp.yaw_rad
            )
        else:
            bearing = float(rng.uniform(-np.pi, np.pi))
            off = np.array(
                [5.0 * np.cos(bearing), 5.0 * np.sin(bearing), 2.0 + rng.uniform(0, 1.5)]
            )
            veh = VehicleState(p + off, v + rng.normal(0, 0.3, 3), np.zeros(3), bearing + np.pi)
        t0 = time.perf_counter()
        c0 = time.thread_time()
        res = planner.replan(hist, now, veh, reason="bench")
        cpu_ms = 1e3 * (time.thread_time() - c0)
        wall_ms = 1e3 * (time.perf_counter() - t0)
        if k < args.warmup:
            out.warm.append(round(wall_ms, 3))
            continue
        if not res.replanned or res.plan is None:
            out.failures.append(res.error or res.reason)
            continue
        for s in STAGES:
            out.samples.setdefault(s, []).append(float(res.plan.report.timings_ms.get(s, 0.0)))
        out.wall.append(wall_ms)
        out.cpu.append(cpu_ms)
        out.views.append(int(sum(np.count_nonzero(~np.isnan(sc)) for sc in res.plan.report.scores)))
        src = res.plan.report.initial_state_source
        out.sources[src] = out.sources.get(src, 0) + 1
        st = str(res.plan.safety)
        out.safety[st] = out.safety.get(st, 0) + 1
    out.loadavg_1m = round(os.getloadavg()[0], 2)
    out.steal_pct = steal_percent(ticks, cpu_ticks(cpu))
    return out


def _calibration_ms() -> float:
    """CPU ms of a fixed piece of work (sorting the same 200,000 floats, best of 5): how fast
    the core is at the start of a round, so that rounds (and runs) can be compared when the
    machine's speed drifts."""
    import time

    import numpy as np

    a = np.random.default_rng(0).random(200_000)
    best = float("inf")
    for _ in range(5):
        c = time.thread_time()
        np.sort(a)
        best = min(best, time.thread_time() - c)
    return round(1e3 * best, 3)


class _Round:
    """The raw samples of one round of one size."""

    def __init__(self) -> None:
        self.warm: list[float] = []
        self.samples: dict[str, list[float]] = {}
        self.wall: list[float] = []
        self.cpu: list[float] = []
        self.failures: list[str] = []
        self.views: list[int] = []
        self.sources: dict[str, int] = {}
        self.safety: dict[str, int] = {}
        self.loadavg_1m = 0.0
        self.steal_pct: float | None = None
        self.calibration_ms = 0.0


def _median(values: list[float]) -> float:
    import numpy as np

    return round(float(np.median(values)), 3)


def _prep_median(infos: list[dict[str, Any]]) -> dict[str, Any]:
    """The first preparation's info with every time replaced by its median over ``infos``."""
    import copy

    out = copy.deepcopy(infos[0])
    for key in ("map_prepare_ms", "map_prepare_cpu_ms"):
        out[key] = _median([i[key] for i in infos])
    for key in ("wall", "cpu"):
        out["render_lods_ms"][key] = _median([i["render_lods_ms"][key] for i in infos])
    if out["clearance_field"] is not None:
        for key in ("build_ms", "build_cpu_ms"):
            out["clearance_field"][key] = _median([i["clearance_field"][key] for i in infos])
    return out


def summarise(
    n_points: int,
    args: argparse.Namespace,
    config: Any,
    rounds: list[Any],
    prep_infos: list[dict[str, Any]],
) -> dict[str, Any]:
    """One size's run from its rounds: statistics over every replan of every round, the
    preparation's median over rounds and, with more than one round, each round's medians,
    their spread and load."""
    import numpy as np

    def pooled(get: Any) -> list[Any]:
        return [x for r in rounds for x in get(r)]

    samples = {s: pooled(lambda r, s=s: r.samples.get(s, [])) for s in STAGES}
    wall, cpu, views = pooled(lambda r: r.wall), pooled(lambda r: r.cpu), pooled(lambda r: r.views)
    failures = pooled(lambda r: r.failures)

    def merged(get: Any) -> dict[str, int]:
        out: dict[str, int] = {}
        for r in rounds:
            for k, v in get(r).items():
                out[k] = out.get(k, 0) + v
        return out

    stages = {s: _stats(v) for s, v in samples.items() if v}
    run: dict[str, Any] = {
        "background_points": n_points,
        "actor_points": args.actor_points,
        **(_prep_median(prep_infos) if prep_infos else {}),
        "safety_status": merged(lambda r: r.safety),
        "warmup_replans_ms": rounds[0].warm,
        "timed_replans": len(samples["total"]),
        "failed_replans": len(failures),
        "failures": failures[:5],
        "initial_state_sources": merged(lambda r: r.sources),
        "stages_ms": stages,
        "replan_wall_ms": _stats(wall) if wall else None,
        "replan_cpu_ms": _stats(cpu) if cpu else None,
        "views_scored_mean": round(float(np.mean(views)), 2) if views else None,
        "views_per_sphere": config.view_sphere.size,
        "n_steps": config.n_steps,
        "targets": {
            "total_median_ms": TARGET_TOTAL_MS.get(n_points),
            "map_prepare_ms": TARGET_MAP_PREPARE_MS.get(n_points),
        },
    }
    goals = {f"{s}_median_ms": TARGET_STAGE_MS[s] for s in TARGET_STAGE_MS}
    if n_points in TARGET_TOTAL_MS:
        goals["total_median_ms"] = TARGET_TOTAL_MS[n_points]
    met = {
        k: stages[k.removesuffix("_median_ms")]["median"] <= v
        for k, v in goals.items()
        if k.removesuffix("_median_ms") in stages
    }
    if n_points in TARGET_TOTAL_MS and cpu:  # the whole call, bookkeeping included
        met["whole_call_cpu_median_ms"] = float(np.median(cpu)) <= TARGET_TOTAL_MS[n_points]
    if n_points in TARGET_MAP_PREPARE_MS and prep_infos:
        met["map_prepare_cpu_ms"] = run["map_prepare_cpu_ms"] <= TARGET_MAP_PREPARE_MS[n_points]
    run["goals_met"] = met
    if len(rounds) > 1:
        per_round = {s: [_median(r.samples[s]) for r in rounds if r.samples.get(s)] for s in STAGES}
        run["rounds"] = {
            "count": len(rounds),
            "replans_per_round": args.replans,
            "loadavg_1m": [r.loadavg_1m for r in rounds],
            "steal_pct": [r.steal_pct for r in rounds],
            "calibration_ms": [r.calibration_ms for r in rounds],
            "stage_medians_ms": {s: v for s, v in per_round.items() if v},
            "stage_spread_pct": {
                s: round(100.0 * (max(v) - min(v)) / max(stages[s]["median"], 1e-9), 1)
                for s, v in per_round.items()
                if v
            },
            "map_prepare_cpu_ms": [round(i["map_prepare_cpu_ms"], 1) for i in prep_infos],
            "map_prepare_ms": [round(i["map_prepare_ms"], 1) for i in prep_infos],
        }
    return run


def run_size(
    n_points: int,
    args: argparse.Namespace,
    config: Any,
    prepared: Any = None,
    prep_info: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Time one round of ``args.warmup + args.replans`` replans on the bench map of
    ``n_points`` (prepared here unless ``prepared`` is given) with ``config``."""
    if prepared is None:
        prepared, prep_info = prepare(n_points, args, config)
    rnd = _timed_replans(n_points, args, config, prepared)
    return summarise(n_points, args, config, [rnd], [prep_info] if prep_info else [])


def run_rounds(sizes: list[int], args: argparse.Namespace, config: Any) -> list[dict[str, Any]]:
    """``args.rounds`` interleaved rounds over ``sizes`` (each round prepares every size's map
    and times its replans), summarised per size."""
    from ..sim.world.synthetic import snow_yard

    backgrounds = {n: snow_yard(n, args.seed) for n in sizes}
    rounds: dict[int, list[Any]] = {n: [] for n in sizes}
    infos: dict[int, list[dict[str, Any]]] = {n: [] for n in sizes}
    for _ in range(args.rounds):
        for n in sizes:
            prepared, info = prepare(n, args, config, backgrounds[n])
            infos[n].append(info)
            rounds[n].append(_timed_replans(n, args, config, prepared))
            del prepared
    return [summarise(n, args, config, rounds[n], infos[n]) for n in sizes]


def scaling(args: argparse.Namespace, config: Any) -> list[dict[str, Any]]:
    """Every stage's median (and the whole replan's) over the grid of map sizes x views per
    sphere (azimuths on the one ring) x steps N (H fixed), the map prepared once per size."""
    import dataclasses

    rows = []
    for n in args.points or SIZES:
        prepared, info = prepare(n, args, config)
        for views in SCALING_VIEWS:
            for n_steps in SCALING_STEPS:
                cfg = dataclasses.replace(
                    config,
                    n_steps=n_steps,
                    view_sphere=dataclasses.replace(config.view_sphere, n_azimuth=views),
                )
                run = run_size(n, args, cfg, prepared, info)
                rows.append(
                    {
                        "points": n,
                        "views_per_sphere": views,
                        "n_steps": n_steps,
                        "views_scored_mean": run["views_scored_mean"],
                        "stages_median_ms": {s: v["median"] for s, v in run["stages_ms"].items()},
                        "replan_cpu_median_ms": run["replan_cpu_ms"]["median"]
                        if run["replan_cpu_ms"]
                        else None,
                        "replan_wall_median_ms": run["replan_wall_ms"]["median"]
                        if run["replan_wall_ms"]
                        else None,
                        "failed_replans": run["failed_replans"],
                        "map_prepare_ms": info["map_prepare_ms"],
                    }
                )
    return rows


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
    hist = [
        StampedPose(0.1 * k, Pose.from_xyz_yaw(np.array([0.1 * k, 0.0, 0.0]), 0.0))
        for k in range(5)
    ]
    planner.replan(
        hist, 0.4, VehicleState(np.array([5.0, 0, 3.0]), np.zeros(3), np.zeros(3), np.pi)
    )
    return round(1e3 * (time.perf_counter() - t0), 3)


def _command(args: argparse.Namespace) -> str:
    """The command line that reproduces this run."""
    parts = ["darhp bench replan --json"]
    if args.scaling:
        parts.append("--scaling")
    for n in args.points or []:
        parts.append(f"--points {n}")
    parts += [f"--replans {args.replans}", f"--warmup {args.warmup}", f"--timer {args.timer}"]
    for flag, value, default in (
        ("--rounds", getattr(args, "rounds", 1), 1),
        ("--cpu", getattr(args, "cpu", None), None),
        ("--resolution", args.resolution, None),
        ("--config", args.config, None),
        ("--actor-points", args.actor_points, 3000),
        ("--seed", args.seed, 0),
    ):
        if value != default:
            parts.append(f"{flag} {value}")
    if args.no_pin:
        parts.append("--no-pin")
    return " ".join(parts)


def _range(run: dict[str, Any], stage: str) -> str | None:
    """'lo-hi' of a stage's round medians, or None with one round."""
    v = run.get("rounds", {}).get("stage_medians_ms", {}).get(stage)
    return f"{min(v):.2f}-{max(v):.2f}" if v else None


def _load_range(run: dict[str, Any]) -> str | None:
    v = run.get("rounds", {}).get("loadavg_1m")
    return f"{min(v):.2f}-{max(v):.2f}" if v else None


def _calibration_range(run: dict[str, Any]) -> str | None:
    """The rounds' calibration times (a fixed sort, ms: larger is a slower core) min-max."""
    cal = run.get("rounds", {}).get("calibration_ms")
    return f"{min(cal):.2f}-{max(cal):.2f}" if cal else None


def _table(runs: list[dict[str, Any]]) -> dict[str, Any]:
    """The headline table: per map size the preparation (wall and this thread's CPU time:
    other jobs on the core inflate only the first), the stage medians and their total (first
    stage to last) against the targets, and the whole ``replan`` call's CPU time (the
    planner's bookkeeping around the stages included), ms."""
    cols = [
        "points",
        "map prepare (LODs + field), wall",
        "CPU",
        "target",
        "render+score",
        "dag",
        "qp",
        "safety",
        "yaw",
        "predict",
        "total median",
        "target",
        "whole call (CPU)",
        "total p95",
        "total: round medians min-max",
        "load 1m (rounds)",
        "calibration ms (rounds)",
        "views rendered",
    ]
    rows = []
    for r in runs:
        st = r["stages_ms"]
        med = {k: v["median"] for k, v in st.items()}
        rows.append(
            [
                r["background_points"],
                f"{r['map_prepare_ms']:.0f} ({r['render_lods_ms']['wall']:.0f} + "
                f"{(r['clearance_field'] or {}).get('build_ms', 0.0):.0f})",
                f"{r['map_prepare_cpu_ms']:.0f} ({r['render_lods_ms']['cpu']:.0f} + "
                f"{(r['clearance_field'] or {}).get('build_cpu_ms', 0.0):.0f})",
                r["targets"]["map_prepare_ms"],
                med.get("render_score"),
                med.get("dag"),
                med.get("qp"),
                med.get("safety"),
                med.get("yaw"),
                med.get("predict"),
                med.get("total"),
                r["targets"]["total_median_ms"],
                (r.get("replan_cpu_ms") or {}).get("median"),
                st["total"]["p95"] if "total" in st else None,
                _range(r, "total"),
                _load_range(r),
                _calibration_range(r),
                r["views_scored_mean"],
            ]
        )
    return {"columns": cols, "rows": rows}


def main(args: argparse.Namespace) -> int:
    if args.replans < 1 or args.warmup < 0 or args.rounds < 1:
        print("error: --replans and --rounds must be >= 1 and --warmup >= 0", file=sys.stderr)
        return 2
    try:
        affinity = None if args.no_pin else pin_one_core(single_thread_env=True, cpu=args.cpu)
    except ValueError as exc:
        print(f"error: --cpu: {exc}", file=sys.stderr)
        return 2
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
                config = from_mapping(
                    PlannerConfig, tomllib.load(fh).get("planner", {}), where="planner"
                )
        except (OSError, ValueError) as exc:
            print(f"error: --config {args.config}: {exc}", file=sys.stderr)
            return 2
    if args.resolution:
        try:
            w_px, h_px = (int(x) for x in args.resolution.lower().split("x"))
        except ValueError:
            print(
                f"error: --resolution {args.resolution!r}; expected WxH, e.g. 64x48",
                file=sys.stderr,
            )
            return 2
        config = dataclasses.replace(
            config, render=dataclasses.replace(config.render, width_px=w_px, height_px=h_px)
        )
    sizes = args.points or list(SIZES)
    jit_ms = _jit_warmup(config, args.seed)
    if args.scaling:
        rows = scaling(args, config)
        print(
            json.dumps(
                {
                    "benchmark": "replan_scaling",
                    "title": "Replan: how each stage grows with views, steps and points",
                    "command": _command(args),
                    "table": {
                        "columns": [
                            "points",
                            "views/sphere",
                            "N",
                            "views rendered",
                            "render+score",
                            "dag",
                            "qp",
                            "safety",
                            "yaw",
                            "predict",
                            "total",
                        ],
                        "rows": [
                            [
                                r["points"],
                                r["views_per_sphere"],
                                r["n_steps"],
                                r["views_scored_mean"],
                                *(
                                    r["stages_median_ms"].get(k)
                                    for k in (
                                        "render_score",
                                        "dag",
                                        "qp",
                                        "safety",
                                        "yaw",
                                        "predict",
                                        "total",
                                    )
                                ),
                            ]
                            for r in rows
                        ],
                    },
                    "one_core": affinity is not None and len(affinity) == 1,
                    "loadavg_1m_start": round(load_start[0], 2),
                    "loadavg_1m_end": round(os.getloadavg()[0], 2),
                    "stage_timer": "time.thread_time (CPU)"
                    if args.timer == "cpu"
                    else "time.perf_counter (wall)",
                    "replans_per_cell": args.replans,
                    "resolution": f"{config.render.width_px}x{config.render.height_px}",
                    "horizon_s": config.horizon_s,
                    "note": "views_per_sphere = azimuths on the one 25 deg ring; N steps over the same horizon; "
                    "stages_median_ms from the planner's timer; map prepared once per size",
                    "rows": rows,
                },
                indent=2,
            )
        )
        return 0
    runs = run_rounds(sizes, args, config)
    out = {
        "benchmark": "replan",
        "title": "Replan on one core (stage medians, ms; map preparation, ms)",
        "command": _command(args),
        "table": _table(runs),
        "one_core": affinity is not None and len(affinity) == 1,
        "cpu_affinity": affinity,
        "numba_num_threads": int(numba.config.NUMBA_NUM_THREADS),  # type: ignore[attr-defined]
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
        "target_total_median_ms": {str(k): v for k, v in TARGET_TOTAL_MS.items()},
        "target_map_prepare_ms": {str(k): v for k, v in TARGET_MAP_PREPARE_MS.items()},
        "target_stage_median_ms": TARGET_STAGE_MS,
        "target_clearance_checks_median_ms_at_200k": TARGET_SAFETY_MS,
        "rounds": args.rounds,
        "replans_per_round": args.replans,
        "clearance_m": config.clearance_m,
        "paper_ms": {
            "detectability": 220.0,
            "graph_search": 1.0,
            "qp": 3.0,
            "cpu": "i7-6700K @ 4 GHz, 200k points, 32 views",
        },
        "stage_timer": "time.thread_time (CPU)"
        if args.timer == "cpu"
        else "time.perf_counter (wall)",
        "note": "stages_ms from the planner's injected timer; replan_wall_ms / replan_cpu_ms "
        "around each whole replan (CPU time is what a quiet core would take); warm-up "
        "replans (numba JIT) excluded; map preparation timed separately; with rounds > 1 "
        "every statistic is over all rounds' replans (the preparation: the median over "
        "rounds) and runs[].rounds holds each round's medians, their spread (max - min, "
        "% of the pooled median), the 1-minute load average at each round's end, the pinned "
        "CPU's steal time and calibration_ms (CPU ms to sort the same 200,000 floats at the "
        "round's start: the core's speed in that round)",
    }
    print(json.dumps(out, indent=2))
    return 0
