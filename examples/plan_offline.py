"""Plan a chase offline over a generated scene, with nothing but the planner library.

The simulated world gives a map cloud, the actor's cloud and its walk; the planner replans
as the actor moves, and the "vehicle" here is exactly on its plan. Prints one line per
replan and the flown path's length.

    python examples/plan_offline.py --seconds 10 --points 50000
"""

from __future__ import annotations

import argparse

import numpy as np

from darhp.planner import PlannerConfig, RecedingHorizonPlanner, StampedPose, VehicleState
from darhp.sim.world.world import make_world


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=10.0, help="mission length [s]")
    ap.add_argument("--points", type=int, default=50_000, help="background points")
    ap.add_argument("--seed", type=int, default=0, help="scene seed")
    args = ap.parse_args()

    world = make_world(args.seed, points=args.points, duration_s=args.seconds + 2.0)
    planner = RecedingHorizonPlanner(PlannerConfig())
    planner.set_map(world.background)  # ENU map frame
    planner.set_actor_cloud(world.actor_body)  # actor body frame, feet at the origin

    # start 5 m behind the actor, 3 m up, at rest
    start = world.track.pose_at(0.0)
    back = -np.array([np.cos(start.yaw_rad), np.sin(start.yaw_rad), 0.0])
    vehicle = VehicleState(
        start.p_enu_m + 5.0 * back + [0.0, 0.0, 3.0], np.zeros(3), np.zeros(3), float(start.yaw_rad)
    )

    history: list[StampedPose] = []
    flown = [vehicle.p_enu_m.copy()]
    dt_s = 0.2  # a 5 Hz planner loop, observations at the same rate
    for k in range(int(args.seconds / dt_s) + 1):
        now_s = k * dt_s
        history.append(StampedPose(now_s, world.track.pose_at(now_s)))
        result = planner.step(history[-30:], now_s, vehicle)
        if result.plan is None:
            print(f"t={now_s:5.1f} s  no plan: {result.reason}")
            continue
        if result.replanned:
            print(
                f"t={now_s:5.1f} s  replanned ({result.reason}); "
                f"viewpoint scores {np.round(result.plan.report.chosen_scores, 2).tolist()}"
            )
        sp = result.plan.sample(now_s + dt_s)  # the vehicle is exactly on its plan
        vehicle = VehicleState(sp.p_enu_m, sp.v_enu_m_s, sp.a_enu_m_s2, sp.yaw_rad)
        flown.append(sp.p_enu_m.copy())
    path = np.asarray(flown)
    length_m = float(np.linalg.norm(np.diff(path, axis=0), axis=1).sum())
    actor = world.track.pose_at(args.seconds).p_enu_m
    print(
        f"flown {length_m:.1f} m; final distance to the actor "
        f"{float(np.linalg.norm(path[-1] - actor)):.2f} m"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
