"""Child process of ``test_cold_start``: one short chase with a map from whatever numba
cache ``NUMBA_CACHE_DIR`` points at; prints one JSON record of what happened, with times
on this process's monotonic clock. The suite does not collect it (no test_ prefix):
``test_cold_start`` runs it in a fresh process, with the service tests' fixtures::

    NUMBA_CACHE_DIR=$(mktemp -d) python -m pytest -q -s tests/service/cold_start_flight.py
"""

from __future__ import annotations

import json
import time

import numpy as np

START_MAP_ENU_M = np.array(
    [-29.0, -12.0, 0.0]
)  # the vehicle boots 5 m behind the actor (sim world 0)
CHASE_S = 8.0


def test_flight_record(closed_loop) -> None:
    from darhp.service.config import MapFrameConfig
    from darhp.sim.world.world import make_world

    world_data = make_world(0, points=30_000, duration_s=60.0)
    frame = {"frame": MapFrameConfig(offset_enu_m=tuple(float(x) for x in -START_MAP_ENU_M))}
    rec: dict = {"python_started_mono_s": time.monotonic()}
    with closed_loop(world_data.track, map_cloud=world_data.background, vehicle=frame) as (
        veh,
        world,
        svc,
    ):
        chased = svc.wait_state("chasing", 300.0)
        rec["chased"] = chased
        if chased:
            world.start_walk()
            time.sleep(CHASE_S)
        service = svc.service
        assert service is not None
        rec["transitions"] = [[tr.dst.value, tr.stamp_s] for tr in service.sm.history]
        rec["warmup"] = None if service.warmup is None else service.warmup.as_dict()
        rec["kernel_events"] = [
            [e.start_mono_s, e.duration_s, e.thread] for e in service.kernels.events
        ]
        rec["events_while_armed"] = service.kernel_events_armed
        st = service.streamer.stats if service.streamer is not None else None
        rec["setpoints_sent"] = None if st is None else st.sent
        rec["first_setpoint_mono_s"] = None if st is None else st.first_sent_mono_s
        rec["intervals_s"] = [] if st is None else list(st.intervals_s)
        pt = service.planner_thread.stats.summary() if service.planner_thread is not None else {}
        rec["replans"] = pt.get("replans")
        rec["lambda"] = pt.get("lambda")
        rec["exit_code"] = svc.stop()
    print("COLD-START-RECORD " + json.dumps(rec))
