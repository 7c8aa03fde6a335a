"""The worker of ``darhp bench ab``: one checkout's planner on the replan bench's workload,
one replan per request.

Run as a script by the interpreter of the checkout under test (``python ab_worker.py``), so
``darhp`` resolves to *that* checkout; it therefore uses only interfaces every version of
the planner has had (``bench.replan.prepare`` and ``_actor_track``, the planner, the synthetic
actor). Protocol, one line each way: after start-up it prints ``{"ready": ..., "darhp": path}``;
then ``r`` starts a fresh planner (answer ``{}``), ``k`` runs the workload's replan k and answers
its stage timings (ms, this thread's CPU time) and the whole call's CPU time, ``{}`` when it
failed; end of input ends it.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time


def _workload(n_points: int, seed: int, n: int) -> list[tuple]:  # type: ignore[type-arg]
    """Inputs like the replan bench's: a noisy 10-observation history of its actor track and a
    vehicle on the plan (half the time) or 5 m from the actor at a random bearing."""
    import numpy as np

    from darhp.bench.replan import _actor_track
    from darhp.planner.geometry import Pose, StampedPose

    rng = np.random.default_rng(seed + n_points)
    calls = []
    for k in range(n):
        now = 0.7 * k + float(rng.uniform(0.0, 0.2))
        hist = []
        for j in range(10):
            ts = now - 0.1 * (9 - j)
            p, _ = _actor_track(ts)
            hist.append(StampedPose(ts, Pose.from_xyz_yaw(p + rng.normal(0, 0.03, 3), 0.0)))
        p, v = _actor_track(now)
        u = float(rng.random())
        bearing = float(rng.uniform(-np.pi, np.pi))
        off = np.array([5.0 * np.cos(bearing), 5.0 * np.sin(bearing), 2.0 + rng.uniform(0, 1.5)])
        calls.append(
            (hist, now, p, v, u, bearing, off, rng.normal(0, 0.1, 3), rng.normal(0, 0.3, 3))
        )
    return calls


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--points", type=int, required=True)
    ap.add_argument("--replans", type=int, required=True)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--cpu", type=int, default=None)
    a = ap.parse_args()
    if a.cpu is not None and hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {a.cpu})
    import numpy as np

    import darhp
    from darhp.bench import replan as br
    from darhp.planner.config import PlannerConfig
    from darhp.planner.geometry import VehicleState
    from darhp.planner.rhp import STAGES, RecedingHorizonPlanner
    from darhp.sim.world.synthetic import white_actor

    config = PlannerConfig()
    prepared, _ = br.prepare(a.points, argparse.Namespace(seed=a.seed, actor_points=3000), config)
    actor = white_actor(3000, a.seed)
    calls = _workload(a.points, a.seed, a.replans)

    def fresh() -> RecedingHorizonPlanner:
        pl = RecedingHorizonPlanner(config, timer=time.thread_time)
        pl.set_prepared_map(prepared)
        pl.set_actor_cloud(actor)
        return pl

    def replan(pl: RecedingHorizonPlanner, k: int) -> dict[str, float]:
        hist, now, p, v, u, bearing, off, n1, n2 = calls[k]
        plan = pl.plan
        if plan is not None and u < 0.5:  # tracking the plan, as the replan bench
            sp = plan.sample(now)
            veh = VehicleState(sp.p_enu_m + n1, sp.v_enu_m_s, sp.a_enu_m_s2, sp.yaw_rad)
        else:
            veh = VehicleState(p + off, v + n2, np.zeros(3), bearing + np.pi)
        c0 = time.thread_time()
        res = pl.replan(hist, now, veh, reason="bench")
        whole = 1e3 * (time.thread_time() - c0)
        if not res.replanned or res.plan is None:
            return {}
        out = {s: float(res.plan.report.timings_ms.get(s, 0.0)) for s in STAGES}
        out["total"] = float(res.plan.report.timings_ms.get("total", sum(out.values())))
        out["whole_call"] = whole
        return out

    pl = fresh()
    for k in range(min(3, len(calls))):  # numba loads its cache before anything is timed
        replan(pl, k)
    pl = fresh()
    print(json.dumps({"ready": True, "darhp": os.path.dirname(darhp.__file__)}), flush=True)
    for line in sys.stdin:
        cmd = line.strip()
        if cmd == "r":
            pl = fresh()
            print("{}", flush=True)
        elif cmd:
            print(json.dumps(replan(pl, int(cmd))), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
