"""``darhp bench footage``: the evaluation's footage camera, per frame.

A chase camera 5 m behind and 2.5 m above the actor over the default walk, rendered by
``sim.eval.footage.FootageCamera`` two ways: ray cast (the scene's primitives) and splatted
(the same scene as a point cloud, as a scene file gives it). Prints one JSON object: CPU
(process) time and wall time per frame in ms for each, with the load average. The process
pins itself to one core with one numba/OpenMP/BLAS thread before those load (idle pool
threads spinning would otherwise count in the CPU time).
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace
from typing import Any

from .util import load_average, pin_one_core


def bench(frames: int = 200, points: int = 200_000, seed: int = 0) -> dict[str, Any]:
    """Time ``frames`` footage frames of the world of ``seed`` with ``points`` map points."""
    import numpy as np

    from ..planner.camera import CameraPose
    from ..sim.eval.footage import FootageCamera
    from ..sim.world.world import World, make_world

    world = make_world(seed, points=points)
    pts_world = World(
        replace(world.scene, primitives=(), points=world.background),
        world.background,
        world.actor_body,
        world.track,
    )
    cam = FootageCamera()
    poses = []
    for t in np.linspace(0.0, world.track.duration_s, frames, endpoint=False):
        p = world.track.pose_at(float(t))
        back = np.array([-np.cos(p.yaw_rad), -np.sin(p.yaw_rad), 0.0]) * 5.0 + [0.0, 0.0, 2.5]
        poses.append(
            (float(t), CameraPose.look_at(p.p_enu_m + back, p.p_enu_m + np.array([0.0, 0.0, 0.9])))
        )
    out: dict[str, Any] = {
        "command": f"darhp bench footage --frames {frames} --points {points} --seed {seed}",
        "load_average_before": load_average(),
        "frames": frames,
        "points": points,
        "width_px": cam.width_px,
        "height_px": cam.height_px,
    }
    for name, w in (("raycast", world), ("splat", pts_world)):
        cam.render(w, poses[0][1], poses[0][0])  # warm up (numba compile, caches)
        c0, w0 = time.process_time(), time.perf_counter()
        for t, cp in poses:
            cam.render(w, cp, t)
        out[f"{name}_cpu_ms_per_frame"] = round((time.process_time() - c0) / frames * 1e3, 3)
        out[f"{name}_wall_ms_per_frame"] = round((time.perf_counter() - w0) / frames * 1e3, 3)
    out["load_average_after"] = load_average()
    return out


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """``darhp bench footage``."""
    parser.add_argument("--frames", type=int, default=200, help="frames per rendering path")
    parser.add_argument("--points", type=int, default=200_000, help="map points of the world")
    parser.add_argument("--seed", type=int, default=0, help="scene seed")
    parser.add_argument("--no-pin", action="store_true", help="do not pin to one core")
    parser.add_argument("--json", action="store_true", help="(always JSON; accepted for symmetry)")


def main(args: argparse.Namespace) -> int:
    if args.frames < 1 or args.points < 1:
        print("darhp bench footage: --frames and --points must be >= 1")
        return 2
    affinity = None if args.no_pin else pin_one_core(single_thread_env=True)
    result = bench(args.frames, args.points, args.seed)
    result["cpus"] = affinity
    print(json.dumps(result, indent=1))
    return 0
