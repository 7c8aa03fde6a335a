"""Screen planner settings by the camera motion they cause, without footage or trackers.

Flies one lockstep mission (``darhp.sim.eval.mission.run_mission``) per JSON spec on stdin
(one per line: ``{"seed": 5, "lam": 4.0, "overrides": {"consistency_weight": 0.5},
"duration": 30}``, optionally ``"kind": "camouflage"``; ``overrides`` keys are ``PlannerConfig`` fields or ``section.field``) and
prints one JSON line per mission: path length, mean acceleration, the bearing turned round
the actor, and how fast the actor's centre moves across a 320 x 240, 120 degree image with
the camera fixed to the body and with a level (gimbal) camera, in pixels per 10 fps frame.
Seconds per mission instead of minutes: a first screen before ``darhp evaluate``.

    echo '{"seed": 5, "lam": 0.0, "overrides": {}, "duration": 30}' | python tools/motion_screen.py
"""

from __future__ import annotations

import dataclasses
import json
import math
import sys
from typing import Any

import numpy as np

from darhp.planner import PlannerConfig
from darhp.planner.geometry import quat_to_rot
from darhp.sim.eval.mission import (
    MissionConfig,
    camera_pitch_rad,
    camera_pose_from_body,
    run_mission,
    yaw_rotation,
)
from darhp.sim.world.world import make_world

WIDTH_PX, HFOV_DEG, FPS = 320, 120.0, 10.0


def image_motion(log: Any, poses: list[Any], centre_height_m: float) -> dict[str, float]:
    """Mean and 95th percentile of the actor centre's image displacement per frame (px)."""
    f = (WIDTH_PX / 2) / math.tan(math.radians(HFOV_DEG) / 2)
    step = max(1, int(round(1.0 / (FPS * float(np.median(np.diff(log.t_s)))))))
    idx = np.arange(0, len(log.t_s), step)
    uv = []
    for i in idx:
        c = log.actor_p_enu_m[i] + np.array([0.0, 0.0, centre_height_m])
        pc = poses[i].R_world_cam.T @ (c - poses[i].eye_enu_m)
        uv.append((f * pc[0] / pc[2], f * pc[1] / pc[2]))
    du = np.linalg.norm(np.diff(np.asarray(uv), axis=0), axis=1)
    return {"px_per_frame_mean": float(du.mean()), "px_per_frame_p95": float(np.percentile(du, 95))}


def configured(overrides: dict[str, Any]) -> PlannerConfig:
    pc = PlannerConfig()
    for path, value in overrides.items():
        if "." in path:
            section, key = path.split(".", 1)
            pc = dataclasses.replace(
                pc, **{section: dataclasses.replace(getattr(pc, section), **{key: value})}
            )
        else:
            pc = dataclasses.replace(pc, **{path: value})
    return pc


def screen(
    seed: int, lam: float, overrides: dict[str, Any], duration: float, kind: str = "mixed"
) -> dict[str, Any]:
    world = make_world(seed=seed, points=200_000, duration_s=duration, kind=kind)
    pc = configured(overrides)
    mcfg = MissionConfig(duration_s=duration)
    log = run_mission(world, pc, mcfg, lambda_detect=lam)
    pitch = camera_pitch_rad(pc, mcfg)
    body = [
        camera_pose_from_body(p, quat_to_rot(q), pitch) for p, q in zip(log.p_enu_m, log.q_wxyz)
    ]
    level = [
        camera_pose_from_body(p, yaw_rotation(y), pitch) for p, y in zip(log.p_enu_m, log.yaw_rad)
    ]
    d = log.p_enu_m - log.actor_p_enu_m
    bearing = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
    h = pc.view_sphere.target_height_m
    out: dict[str, Any] = {
        "seed": seed,
        "lambda": lam,
        "overrides": overrides,
        "travel_m": float(np.sum(np.linalg.norm(np.diff(log.p_enu_m, axis=0), axis=1))),
        "accel_mean_m_s2": float(np.linalg.norm(log.a_enu_m_s2, axis=1).mean()),
        "bearing_turned_deg": float(np.degrees(np.abs(np.diff(bearing)).sum())),
        "replans": len(log.replans),
    }
    out.update({"body_" + k: v for k, v in image_motion(log, body, h).items()})
    out.update({"level_" + k: v for k, v in image_motion(log, level, h).items()})
    return out


def main() -> int:
    for line in sys.stdin:
        if line.strip():
            spec = json.loads(line)
            print(
                json.dumps(
                    screen(
                        spec["seed"],
                        spec["lam"],
                        spec.get("overrides", {}),
                        spec["duration"],
                        spec.get("kind", "mixed"),
                    )
                ),
                flush=True,
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
