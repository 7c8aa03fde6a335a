"""``darhp run``: the offboard flight service (connect, take off, chase, failsafes, stop).

``FlightService`` wires the parts together in one asyncio TaskGroup:

- ``VehicleLink.run_telemetry``: MAVSDK telemetry generators -> ``VehicleTelemetry``;
- ``SetpointStreamer.run``: the 50 Hz setpoint stream (deadline scheduled);
- ``_status_loop``: status on the zenoh status key and sd_notify STATUS;
- ``_watchdog_loop``: sd_notify WATCHDOG=1 only while the stream and the planner thread are alive;
- ``_fly``: the flight supervisor (state machine, failsafes, shutdown).

The planner runs in ``PlannerThread`` beside the loop. SIGTERM/SIGINT request a stop
(hold or land, ``safety.stop_action``); SIGUSR1 asks the service to take control again
after a pilot override.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import gc
import inspect
import logging
import math
import signal
import sys
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from ..planner.geometry import VehicleState
from .aio import wait_event
from .clock import InputClock
from .config import DarhpConfig
from .errors import AlignmentError, ServiceError, VehicleError, VehicleTimeout, WarmupError
from .failsafe import ChaseSituation, chase_mode, clear_hold_point, hold_point
from .geofence import Geofence
from .planner_api import ServicePlanner
from .planner_thread import PlannerThread
from .px4_params import FLOAT_PARAMS, INT_PARAMS, ParamFinding, check_failsafe_params
from .sdnotify import SdNotifier
from .setpoints import HoldCommand, PlanCommand, SetpointStreamer
from .state_machine import (
    AIRBORNE_STATES,
    OFFBOARD_STATES,
    FlightState,
    FlightStateMachine,
    Transition,
)
from .vehicle_link import FlightMode, VehicleLink
from .warmup import KernelEvent, KernelMonitor, WarmupReport, warm_up

log = logging.getLogger(__name__)
S = FlightState

EXIT_OK = 0
EXIT_ERROR = 1
EXIT_VEHICLE = 3
TAKEOFF_MODE_GRACE_S = 1.5  # after the takeoff command the heartbeat may still show the old mode
CATCH_UP_SPEED_OF_MAX = (
    0.8  # the planner's catch-up flies at most this fraction of safety.max_speed_m_s
)
SUMMARY_LOG_INTERVAL_S = 10.0  # one INFO line with stream and planner numbers


class _Stop(Exception):
    """Raised inside the supervisor when a stop was requested while waiting."""


class FlightService:
    """The flight service; ``await FlightService(cfg).run()`` flies until stopped.

    Parameters
    ----------
    cfg : DarhpConfig
    planner : a RecedingHorizonPlanner (built from ``cfg.planner`` when None); tests
        inject wrappers to trigger faults.
    notifier : SdNotifier (from the environment when None).
    session : an open zenoh session to use (opened from ``cfg.comms`` and closed here when None).
    """

    def __init__(
        self,
        cfg: DarhpConfig,
        *,
        planner: ServicePlanner | None = None,
        notifier: SdNotifier | None = None,
        session: Any = None,
    ) -> None:
        self.cfg = cfg
        self.frame = cfg.vehicle.frame.map_frame()
        self.notifier = notifier if notifier is not None else SdNotifier()
        self.sm = FlightStateMachine()
        self.sm.add_listener(self._on_transition)
        self.stop_requested = asyncio.Event()
        self.resume_requested = asyncio.Event()
        self.clock = InputClock()
        self._planner = planner
        self._session = session
        self._own_session = session is None
        self.link: VehicleLink | None = None
        self.streamer: SetpointStreamer | None = None
        self.planner_thread: PlannerThread | None = None
        self.store: Any = None
        self.publisher: Any = None
        self.fence: Geofence | None = None  # the configured fence (what must never be left)
        self.command_fence: Geofence | None = (
            None  # shrunk by safety.geofence_margin_m: setpoints are clipped to it
        )
        self.home_enu_m: np.ndarray | None = None
        self._fence_home: Any = None  # the HOME_POSITION the fence is centred on
        # [vehicle.frame] alignment: "offset" is known now; "geodetic" once PX4's home is
        self.aligned = cfg.vehicle.frame.alignment == "offset"
        self.alignment: dict[str, Any] = {
            "mode": cfg.vehicle.frame.alignment,
            "aligned": self.aligned,
        }
        self.map_origin_sub: Any = None
        self._map_box: tuple[int, np.ndarray, np.ndarray] | None = None  # (map version, lo, hi)
        self.fence_updates = 0
        self.px4_params: dict[str, float] = {}
        self.param_findings: list[ParamFinding] = []
        self.reason = "starting"
        self.offboard_since_s: float | None = None  # monotonic, when OFFBOARD was confirmed
        self.status_errors = 0
        self.started_mono_s = time.monotonic()
        self.first_setpoint_s: float | None = None
        self._status_now = asyncio.Event()
        self._no_map_logged = False
        self.stop_reason = "stop requested"
        self._status_force_ok = False
        self._transition_pending = False
        # numba: every kernel is warmed before arming; compiles or cache loads while armed
        # are counted (they would hold the GIL and pause the setpoint stream)
        self.kernels = KernelMonitor()
        self.kernels.on_event = self._on_kernel_event
        self.warmup: WarmupReport | None = None
        self._warmup_task: asyncio.Task[WarmupReport] | None = None
        self.armed_since_mono_s: float | None = (
            None  # from our arm command (or an airborne start) to the stop
        )
        self.kernel_events_armed = 0
        self._catch_up_capped_logged = False
        self.kernel_lock_s_armed = 0.0

    # ------------------------------------------------------------------ requests
    def request_stop(self, why: str = "stop requested") -> None:
        if not self.stop_requested.is_set():
            log.info("%s: stopping (%s)", why, self.cfg.safety.stop_action)
            self.stop_reason = why
            self.stop_requested.set()

    def request_resume(self) -> None:
        log.info("resume requested")
        self.resume_requested.set()

    # ------------------------------------------------------------------ run
    async def run(self) -> int:
        """Fly until stopped; returns the process exit code."""
        from ..comms.inputs import InputStore, InputSubscriber
        from ..comms.outputs import OutputPublisher
        from ..comms.session import open_session

        cfg = self.cfg
        # The planner thread's pure-Python parts hold the GIL; a short switch interval lets
        # the setpoint loop (and MAVSDK's callback threads) in sooner. Process-wide.
        sys.setswitchinterval(cfg.service.gil_switch_interval_s)
        # Everything alive now (modules, numba dispatchers, config) lives as long as the
        # process: move it out of the collector's reach, so that a full collection (which
        # holds the GIL for tens of milliseconds with everything loaded) only scans what the flight
        # allocates.
        gc.collect()
        gc.freeze()
        self.kernels.install()
        if self._session is None:
            self._session = await asyncio.to_thread(open_session, cfg.comms)
        try:
            # actor clouds are reduced on receipt to the voxel the planner renders them at
            self.store = InputStore(cfg.comms, actor_voxel_m=cfg.planner.render.actor_voxel_m)
            self.publisher = OutputPublisher(self._session, cfg.comms)
            self._status_force_ok = (
                "force" in inspect.signature(self.publisher.publish_status).parameters
            )
            with contextlib.ExitStack() as inputs:
                inputs.enter_context(InputSubscriber(self._session, cfg.comms, self.store))
                fc = cfg.vehicle.frame
                if fc.alignment == "geodetic" and not fc.map_origin_lat_lon_alt:
                    from ..comms.map_origin import MapOriginSubscriber

                    self.map_origin_sub = inputs.enter_context(
                        MapOriginSubscriber(self._session, cfg.comms)
                    )
                return await self._run_with_inputs()
        finally:
            self.kernels.uninstall()
            # the flight is over: what was frozen at start-up may be collected again (else the
            # planner's ProxSuite solvers outlive the interpreter and nanobind reports leaks)
            gc.unfreeze()
            if self._own_session:
                with contextlib.suppress(Exception):
                    self._session.close()
            for h in logging.getLogger().handlers:
                h.flush()

    async def _run_with_inputs(self) -> int:
        cfg = self.cfg
        planner = self._planner
        if planner is None:
            from ..planner.rhp import RecedingHorizonPlanner

            planner = RecedingHorizonPlanner(self._planner_config(), timer=time.perf_counter)
        self.planner_thread = PlannerThread(
            planner,
            self.store,
            self._vehicle_state_enu,
            self.clock,
            cfg.service,
            receipt_to_mono=self._receipt_to_mono,
            on_plan=self._publish_plan,
        )
        self.planner_thread.start()
        if cfg.service.warm_up:
            # in a worker while the vehicle connects: the kernels compile (or load from the
            # numba cache) before anything is armed; _fly waits for it before arming
            self._warmup_task = asyncio.create_task(
                asyncio.to_thread(warm_up, self._planner_config()), name="warmup"
            )
        code = EXIT_ERROR
        try:
            async with VehicleLink(cfg.vehicle) as link:
                self.link = link
                self.streamer = SetpointStreamer(
                    link,
                    self.frame,
                    cfg.offboard,
                    cfg.safety,
                    self.clock.now,
                    on_sent=self._publish_setpoint,
                )
                self.notifier.ready(f"darhp {self.sm.state.value}")
                try:
                    code = await self._run_tasks(link)
                except Exception as eg:  # TaskGroup failures arrive as an ExceptionGroup
                    for e in getattr(eg, "exceptions", (eg,)):
                        log.error("service failed: %s: %s", type(e).__name__, e, exc_info=e)
                    await self._emergency_stop(link)
                    code = EXIT_ERROR
        finally:
            self.notifier.stopping(f"darhp {self.sm.state.value}")
            self.planner_thread.stop()
            await self._publish_final_status()
        return code

    async def _run_tasks(self, link: VehicleLink) -> int:
        assert self.streamer is not None
        async with asyncio.TaskGroup() as tg:
            background = [
                tg.create_task(self.streamer.run(), name="setpoints"),
                tg.create_task(self._status_loop(), name="status"),
                tg.create_task(self._watchdog_loop(), name="watchdog"),
            ]
            code = await self._fly(link, tg, background)
            for t in background:
                t.cancel()
        return code

    # ------------------------------------------------------------------ state helpers
    def _on_transition(self, tr: Transition) -> None:
        if tr.dst is S.ARMING or (
            tr.dst is S.ENTERING_OFFBOARD and self.armed_since_mono_s is None
        ):
            self.armed_since_mono_s = tr.stamp_s
        elif tr.dst in (S.STOPPED, S.FAILED):
            self.armed_since_mono_s = None
        self.reason = tr.reason
        self._transition_pending = True
        self._status_now.set()

    def _planner_config(self) -> Any:
        """``cfg.planner`` with the catch-up no faster than the setpoints may move: a catch-up
        plan at 4 m/s slewed down to a 2 m/s ``safety.max_speed_m_s`` made the vehicle
        overshoot to 2.9 m/s chasing the slewed setpoint (sim, actor outside the fence)."""
        p, s = self.cfg.planner, self.cfg.safety
        cap = CATCH_UP_SPEED_OF_MAX * s.max_speed_m_s
        if p.catch_up_speed_m_s <= cap:
            return p
        if not self._catch_up_capped_logged:
            self._catch_up_capped_logged = True
            log.info(
                "planner.catch_up_speed_m_s %.1f capped at %.1f m/s (%.0f %% of safety.max_speed_m_s)",
                p.catch_up_speed_m_s,
                cap,
                100 * CATCH_UP_SPEED_OF_MAX,
            )
        return dataclasses.replace(p, catch_up_speed_m_s=cap)

    def _on_kernel_event(self, e: KernelEvent) -> None:
        """Numba took its compiler lock (a compile or a cache load; any thread)."""
        if self.armed_since_mono_s is None or e.start_mono_s < self.armed_since_mono_s:
            return
        self.kernel_events_armed += 1
        self.kernel_lock_s_armed += e.duration_s
        n = self.kernel_events_armed
        if n in (1, 10, 100) or n % 1000 == 0:
            log.error(
                "numba compiled or loaded a kernel while armed (%d so far, %.0f ms this time, in %s): "
                "a kernel the warm-up did not cover",
                n,
                1e3 * e.duration_s,
                e.thread,
            )

    async def _await_warmup(self) -> None:
        """Wait for the planner warm-up (never arm or take control before it is done)."""
        task = self._warmup_task
        if task is None:
            return
        if not task.done():
            log.info(
                "waiting for the planner warm-up (numba kernels compile on the first start after an "
                "install: run `darhp warmup` beforehand)"
            )
        await self._wait_for("warming up the planner", task.done, None)
        try:
            self.warmup = task.result()
        except Exception as e:  # a planner bug on the synthetic scene: do not fly it
            raise WarmupError(f"planner warm-up failed: {type(e).__name__}: {e}") from e
        log.info("planner warm-up: %s", self.warmup.summary())

    def _go(self, dst: FlightState, reason: str) -> None:
        self.sm.transition(dst, reason)

    def _receipt_to_mono(self, received_s: float) -> float:
        # comms stamps receipt with time.monotonic() (InputStore.last_pose_received_s)
        return received_s

    def _vehicle_state_enu(self) -> VehicleState | None:
        link = self.link
        if link is None or not self.aligned:  # no plan in a map frame that is not known yet
            return None
        k = link.telemetry.kinematics
        if k is None:
            return None
        yaw_ned = link.telemetry.yaw_ned_rad
        yaw = self.frame.yaw_from_ned(yaw_ned) if yaw_ned is not None else 0.0
        return VehicleState(
            self.frame.point_from_ned(k.p_ned_m),
            self.frame.vector_from_ned(k.v_ned_m_s),
            np.zeros(3),
            yaw,
        )

    def _vehicle_p_enu(self) -> np.ndarray:
        vs = self._vehicle_state_enu()
        if vs is None:
            raise VehicleError("no vehicle position yet")
        return vs.p_enu_m

    def _actor_p_enu(self) -> np.ndarray | None:
        pt = self.planner_thread
        return None if pt is None else pt.last_actor_p_enu_m

    def _last_observation_s(self) -> float | None:
        pt = self.planner_thread
        return None if pt is None else pt.last_observation_mono_s

    async def _wait_for(
        self,
        what: str,
        cond: Callable[[], bool],
        timeout_s: float | None,
        progress: Callable[[], str] | None = None,
        poll_s: float = 0.05,
    ) -> None:
        """Poll ``cond`` until true; raises VehicleTimeout or _Stop. Logs progress every 5 s."""
        t0 = time.monotonic()
        next_log = t0 + 5.0
        while not cond():
            if self.stop_requested.is_set():
                raise _Stop(what)
            now = time.monotonic()
            if timeout_s is not None and now - t0 > timeout_s:
                raise VehicleTimeout(
                    f"{what}: not done after {timeout_s:.0f} s"
                    + (f" ({progress()})" if progress else "")
                )
            if now >= next_log:
                log.info(
                    "still %s (%.0f s)%s", what, now - t0, f": {progress()}" if progress else ""
                )
                next_log = now + 5.0
            await wait_event(self.stop_requested, poll_s)

    # ------------------------------------------------------------------ flight
    async def _fly(
        self, link: VehicleLink, tg: asyncio.TaskGroup, background: list[asyncio.Task[Any]]
    ) -> int:
        cfg = self.cfg
        try:
            self._go(S.CONNECTING, f"connecting to {cfg.vehicle.address}")
            connect = asyncio.create_task(link.connect())
            stop_wait = asyncio.create_task(self.stop_requested.wait())
            await asyncio.wait({connect, stop_wait}, return_when=asyncio.FIRST_COMPLETED)
            stop_wait.cancel()
            if not connect.done():
                connect.cancel()
                raise _Stop("connecting")
            connect.result()
            background.append(tg.create_task(link.run_telemetry(), name="telemetry"))
            self._go(S.WAITING_HEALTH, "autopilot found; waiting for position and home")
            await self._wait_healthy(link)
            await self._await_warmup()
            airborne = await self._airborne(link)
            problems = self._alignment_problems()
            if problems and not airborne:
                raise AlignmentError("refusing to arm: " + " | ".join(problems))
            if problems:
                self._go(S.ENTERING_OFFBOARD, "already airborne")
                self._go(S.PILOT_OVERRIDE, "not taking control: " + " | ".join(problems))
                log.error("not taking control of the airborne vehicle: %s", " | ".join(problems))
            elif airborne:
                mode = link.telemetry.flight_mode
                log.info(
                    "vehicle already airborne (armed, %.1f m above home, mode %s): skipping arm and takeoff",
                    link.telemetry.altitude_above_home_m() or float("nan"),
                    getattr(mode, "name", mode),
                )
                if not self._may_take_control(mode):
                    self._go(S.ENTERING_OFFBOARD, "already airborne")
                    self._go(
                        S.PILOT_OVERRIDE,
                        f"airborne in {getattr(mode, 'name', mode)}: not taking control",
                    )
                else:
                    self._go(S.ENTERING_OFFBOARD, "already airborne: skipping arm and takeoff")
            elif await self._takeoff(link):
                self._go(S.ENTERING_OFFBOARD, "takeoff done")
            await self._flight_loop(link)
        except _Stop as e:
            log.info("stop requested while %s", e)
        except VehicleTimeout as e:
            log.error("%s", e)
            if self.sm.state not in AIRBORNE_STATES:
                self._go(S.FAILED, str(e))
                return EXIT_VEHICLE
        except VehicleError as e:
            log.error("%s", e)
            if self.sm.state not in AIRBORNE_STATES:
                self._go(S.FAILED, str(e))
                return EXIT_VEHICLE
        except WarmupError as e:
            log.error("%s: not arming", e, exc_info=e)
            self._go(S.FAILED, str(e))
            return EXIT_ERROR
        except AlignmentError as e:
            log.error("%s", e)
            self._go(S.FAILED, str(e))
            return EXIT_VEHICLE
        await self._stop(link)
        return EXIT_OK

    async def _wait_healthy(self, link: VehicleLink) -> None:
        t = link.telemetry

        def progress() -> str:
            missing = [] if t.health_ok else [t.health_text]
            if t.home() is None:
                missing.append(
                    "no HOME_POSITION with a local position yet (the geofence is centred on it)"
                )
            return "; ".join(missing) or "waiting for the armed state"

        await self._wait_for(
            "waiting for vehicle health (local/global position, HOME_POSITION)",
            lambda: (
                t.health_ok
                and t.kinematics is not None
                and t.home() is not None
                and t.armed is not None
            ),
            self.cfg.vehicle.health_timeout_s,
            progress,
        )
        await self._align(link)
        self._sync_fence(link)
        await self._check_px4_params(link)

    async def _align(self, link: VehicleLink) -> None:
        """``alignment = "geodetic"``: place the map origin in PX4's local frame through PX4's
        home (its latitude/longitude/altitude and its local position) once, before arming."""
        fc = self.cfg.vehicle.frame
        if fc.alignment != "geodetic":
            return
        from ..comms.map_origin import MapOrigin
        from ..planner.frames import MapFrame, enu_to_ned, geodetic_to_ned_m

        t = link.telemetry
        timeout = self.cfg.vehicle.health_timeout_s
        await self._wait_for(
            "waiting for a HOME_POSITION with latitude, longitude and altitude",
            lambda: (h := t.home()) is not None and h.has_global,
            timeout,
        )
        if fc.map_origin_lat_lon_alt:
            lat, lon, alt = fc.map_origin_lat_lon_alt
            origin, source = (
                MapOrigin(float(lat), float(lon), float(alt), fc.yaw_deg),
                "vehicle.frame.map_origin_lat_lon_alt",
            )
        else:
            sub = self.map_origin_sub
            key = self.cfg.comms.key("map_origin")
            assert sub is not None
            await self._wait_for(
                f"waiting for the map origin on {key}",
                lambda: sub.latest is not None,
                timeout,
                lambda: f"{sub.received} received, {sub.rejected} rejected",
            )
            origin, source = sub.latest, key
        home = t.home()
        assert home is not None
        p_origin_ned = home.p_ned_m + geodetic_to_ned_m(
            home.lat_deg,
            home.lon_deg,
            home.alt_amsl_m,
            origin.lat_deg,
            origin.lon_deg,
            origin.alt_amsl_m,
        )
        offset = enu_to_ned(p_origin_ned)  # the swap is its own inverse: NED -> ENU
        self.frame = MapFrame(offset_enu_m=offset, yaw_rad=math.radians(origin.yaw_deg))
        assert self.streamer is not None
        self.streamer.frame = self.frame
        self.aligned = True
        self.alignment = {
            "mode": "geodetic",
            "aligned": True,
            "source": source,
            "map_origin": [origin.lat_deg, origin.lon_deg, origin.alt_amsl_m, origin.yaw_deg],
            "home": [home.lat_deg, home.lon_deg, home.alt_amsl_m],
            "offset_enu_m": [round(float(x), 3) for x in offset],
        }
        log.info(
            "map aligned through PX4's home (%.7f, %.7f, %.1f m AMSL): map origin (%.7f, %.7f, %.1f m, "
            "yaw %.1f deg, from %s) is at local ENU %s, %.0f m from home",
            home.lat_deg,
            home.lon_deg,
            home.alt_amsl_m,
            origin.lat_deg,
            origin.lon_deg,
            origin.alt_amsl_m,
            origin.yaw_deg,
            source,
            np.round(offset, 2).tolist(),
            float(np.linalg.norm(enu_to_ned(home.p_ned_m) - offset)),
        )

    def _alignment_problems(self) -> list[str]:
        """Why the map, the actor and the vehicle cannot all be inside the geofence (empty: they can)."""
        fence = self.fence
        if fence is None:
            return []
        c, r, s = fence.home_enu_m, fence.radius_m, self.cfg.safety
        how = (
            'check [vehicle.frame] (alignment "geodetic": the map origin\'s latitude/longitude/altitude; '
            '"offset": offset_enu_m = minus the drone\'s start position in the map); deploy/README.md, '
            '"Aligning the map with PX4"'
        )
        out = []
        m = self.store.map_cloud() if self.store is not None else None
        if m is not None:
            if self._map_box is None or self._map_box[0] != m[0]:
                xyz = np.asarray(m[1].xyz)
                self._map_box = (
                    m[0],
                    xyz.min(axis=0).astype(np.float64),
                    xyz.max(axis=0).astype(np.float64),
                )
            _, lo, hi = self._map_box
            gap = np.maximum(np.maximum(lo - c, c - hi), 0.0)
            d = float(np.hypot(gap[0], gap[1]))
            if d > r:
                out.append(
                    f"the map (x {lo[0]:.0f}..{hi[0]:.0f}, y {lo[1]:.0f}..{hi[1]:.0f} m) is {d:.0f} m "
                    f"from the vehicle's home at {np.round(c[:2], 1).tolist()}, outside the "
                    f"{r:.0f} m geofence"
                )
            if lo[2] > c[2] + s.max_altitude_m or hi[2] < c[2] - s.max_altitude_m:
                out.append(
                    f"the map's heights ({lo[2]:.0f}..{hi[2]:.0f} m) are more than the fence's "
                    f"{s.max_altitude_m:.0f} m from home's ({c[2]:.1f} m): the altitudes do not match"
                )
        actor = self._actor_p_enu()
        if actor is not None:
            d = float(np.hypot(*(actor[:2] - c[:2])))
            if d > r:
                out.append(
                    f"the actor at {np.round(actor[:2], 1).tolist()} is {d:.0f} m from the vehicle's "
                    f"home, outside the {r:.0f} m geofence"
                )
        return [f"{p}; {how}" for p in out]

    def _sync_fence(self, link: VehicleLink) -> None:
        """Centre the geofence on PX4's latest HOME_POSITION (PX4 sets home again at arming)."""
        home = link.telemetry.home()
        if home is None or home is self._fence_home:
            return
        first = self._fence_home is None
        self._fence_home = home
        self.home_enu_m = self.frame.point_from_ned(home.p_ned_m)
        s = self.cfg.safety
        self.fence = Geofence(
            self.home_enu_m, s.geofence_radius_m, s.min_altitude_m, s.max_altitude_m
        )
        self.command_fence = self.fence.shrunk(s.geofence_margin_m)
        assert self.streamer is not None
        self.streamer.set_fence(self.command_fence)
        self.fence_updates += 0 if first else 1
        self._set_pose_regions()
        log.info(
            "%s; home at %s (map ENU, from HOME_POSITION, local NED %s); geofence radius %.0f m, "
            "altitude %.1f..%.1f m",
            "vehicle healthy" if first else "PX4 moved home: geofence re-centred",
            np.round(self.home_enu_m, 2).tolist(),
            np.round(home.p_ned_m, 2).tolist(),
            s.geofence_radius_m,
            s.min_altitude_m,
            s.max_altitude_m,
        )

    async def _check_px4_params(self, link: VehicleLink) -> None:
        """Read PX4's failsafe parameters once and say what they make PX4 do without us."""
        try:
            self.px4_params = await link.read_params(INT_PARAMS, FLOAT_PARAMS, timeout_s=2.0)
        except VehicleError as e:
            log.warning("could not read PX4's failsafe parameters: %s", e)
            return
        self.param_findings = check_failsafe_params(self.px4_params)
        for f in self.param_findings:
            {"error": log.error, "warning": log.warning}.get(f.severity, log.info)(
                "PX4 parameters: %s", f.text
            )
        if self.px4_params and not any(f.severity != "info" for f in self.param_findings):
            log.info(
                "PX4 failsafe parameters: %s",
                ", ".join(f"{k}={v:g}" for k, v in self.px4_params.items()),
            )

    def _set_pose_regions(self) -> None:
        """Actor poses are plausible near the geofence (and the map; the store adds that):
        its box, grown by ``comms.limits.pose_reach_m`` in the store."""
        if self.store is None or self.fence is None or self.home_enu_m is None:
            return
        r, top = self.cfg.safety.geofence_radius_m, self.cfg.safety.max_altitude_m
        home = np.asarray(self.home_enu_m, dtype=np.float64)
        self.store.set_pose_regions([(home - np.array([r, r, 0.0]), home + np.array([r, r, top]))])

    async def _airborne(self, link: VehicleLink) -> bool:
        t = link.telemetry
        # EXTENDED_SYS_STATE (in_air) may lag the heartbeat a little.
        with contextlib.suppress(VehicleTimeout):
            await self._wait_for("waiting for the landed state", lambda: t.in_air is not None, 2.0)
        alt = t.altitude_above_home_m()
        high = alt is not None and alt > self.cfg.vehicle.airborne_altitude_m
        return bool(t.armed) and (bool(t.in_air) or high)

    def _may_take_control(self, mode: Any) -> bool:
        return mode is not None and mode.name in self.cfg.offboard.link_resume_modes

    async def _takeoff(self, link: VehicleLink) -> bool:
        """Arm and climb; False if the climb was interrupted (link lost or pilot took over),
        with the state machine already in LINK_LOST / PILOT_OVERRIDE."""
        v = self.cfg.vehicle
        t = link.telemetry
        self._go(S.ARMING, "on the ground: arming")
        await link.set_takeoff_altitude(v.takeoff_altitude_m)
        await link.arm()
        self._go(S.TAKING_OFF, f"armed: taking off to {v.takeoff_altitude_m:.1f} m")
        await link.takeoff()
        commanded = time.monotonic()
        target = v.takeoff_reached_fraction * v.takeoff_altitude_m
        interrupted: list[tuple[FlightState, str]] = []

        def done_or_interrupted() -> bool:
            if not self._link_ok(link):
                interrupted.append(
                    (S.LINK_LOST, f"no telemetry for {t.age_s():.1f} s during the takeoff")
                )
            elif t.flight_mode_stamp_s > commanded + TAKEOFF_MODE_GRACE_S and t.flight_mode not in (
                FlightMode.TAKEOFF,
                FlightMode.HOLD,
                FlightMode.READY,
            ):
                interrupted.append(
                    (
                        S.PILOT_OVERRIDE,
                        f"flight mode changed to "
                        f"{getattr(t.flight_mode, 'name', t.flight_mode)} during the takeoff: not commanding",
                    )
                )
            return bool(interrupted) or (t.altitude_above_home_m() or 0.0) >= target

        await self._wait_for(
            f"climbing to {v.takeoff_altitude_m:.1f} m",
            done_or_interrupted,
            v.takeoff_timeout_s,
            lambda: (
                f"altitude {t.altitude_above_home_m() or float('nan'):.1f} m, mode {getattr(t.flight_mode, 'name', None)}"
            ),
        )
        if interrupted:
            self._go(*interrupted[0])
            return False
        log.info("takeoff done: %.1f m above home", t.altitude_above_home_m() or float("nan"))
        return True

    async def _enter_offboard(self, link: VehicleLink) -> bool:
        """Stream a hold at the current position, then ask for OFFBOARD; True on success."""
        assert self.streamer is not None
        cfg = self.cfg
        vs = self._vehicle_state_enu()
        if vs is None:
            raise VehicleError("no vehicle position to start offboard from")
        p = vs.p_enu_m
        if self.command_fence is not None:
            p, _ = self.command_fence.clip(p)
        streamer = self.streamer
        streamer.start(HoldCommand(p, vs.yaw_rad, self._actor_p_enu), vs.p_enu_m)
        await self._wait_for(
            "streaming setpoints before OFFBOARD", lambda: streamer.stats.sent > 0, 5.0
        )
        await wait_event(self.stop_requested, cfg.offboard.prestream_s)
        if self.stop_requested.is_set():
            raise _Stop("entering offboard")
        for attempt in range(1, 4):
            try:
                await link.start_offboard()
                await self._wait_offboard(link, time.monotonic())
                self.offboard_since_s = time.monotonic()
                if (
                    self.first_setpoint_s is None
                    and self.streamer.stats.first_sent_mono_s is not None
                ):
                    self.first_setpoint_s = (
                        self.streamer.stats.first_sent_mono_s - self.started_mono_s
                    )
                return True
            except (VehicleTimeout, VehicleError) as e:
                log.warning("OFFBOARD attempt %d failed: %s", attempt, e)
        return False

    async def _wait_offboard(self, link: VehicleLink, requested_s: float) -> None:
        t = link.telemetry
        await self._wait_for(
            "waiting for OFFBOARD",
            lambda: t.flight_mode == FlightMode.OFFBOARD and t.flight_mode_stamp_s >= requested_s,
            self.cfg.offboard.mode_confirm_timeout_s,
            lambda: f"mode {getattr(t.flight_mode, 'name', None)}",
        )

    async def _flight_loop(self, link: VehicleLink) -> None:
        """From ENTERING_OFFBOARD (or PILOT_OVERRIDE) until a stop is requested."""
        period = 1.0 / self.cfg.service.supervisor_rate_hz
        while not self.stop_requested.is_set():
            self._sync_fence(link)
            st = self.sm.state
            if st is S.ENTERING_OFFBOARD:
                if await self._enter_offboard(link):
                    self._go(S.CHASING, "OFFBOARD engaged")
                    self._chase_tick(link, force=True)
                else:
                    self._stop_streaming(link)
                    self._go(S.PILOT_OVERRIDE, "vehicle refused OFFBOARD three times; passive")
            elif st in OFFBOARD_STATES:
                self._chase_tick(link)
            elif st is S.LINK_LOST:
                await self._link_lost(link)
            elif st is S.PILOT_OVERRIDE:
                await self._pilot_override(link)
            if self._mission_over():
                self.request_stop(
                    f"mission time {self.cfg.service.mission_duration_s:.0f} s reached"
                )
            await wait_event(self.stop_requested, period)

    def _mission_over(self) -> bool:
        d = self.cfg.service.mission_duration_s
        return (
            d > 0
            and self.offboard_since_s is not None
            and time.monotonic() - self.offboard_since_s >= d
        )

    def _link_ok(self, link: VehicleLink) -> bool:
        t = link.telemetry
        return t.age_s() <= self.cfg.vehicle.link_timeout_s

    def _chase_tick(self, link: VehicleLink, force: bool = False) -> None:
        assert self.streamer is not None and self.planner_thread is not None
        t = link.telemetry
        if not self._link_ok(link):
            self._stop_streaming(link)
            self._go(S.LINK_LOST, f"no telemetry for {t.age_s():.1f} s")
            return
        if (
            t.flight_mode != FlightMode.OFFBOARD
            and self.offboard_since_s is not None
            and t.flight_mode_stamp_s > self.offboard_since_s
        ):
            self._stop_streaming(link)
            self._go(
                S.PILOT_OVERRIDE,
                f"flight mode changed to {getattr(t.flight_mode, 'name', t.flight_mode)}: pilot override, "
                "not commanding (SIGUSR1 to resume)",
            )
            return
        plan = self.planner_thread.plan
        now = time.monotonic()
        pstats = self.planner_thread.stats
        actor, vs = self._actor_p_enu(), self._vehicle_state_enu()
        situation = ChaseSituation(
            now_s=now,
            last_observation_s=self._last_observation_s(),
            plan_valid_until_input_s=None if plan is None else plan.t_end_s,
            now_input_s=self.clock.now(),
            plan_made_input_s=None if plan is None else float(plan.t0_s),
            plan_safety=None if plan is None else str(plan.safety),
            plan_reason="" if plan is None else plan.report.reason,
            plan_notes=() if plan is None else plan.report.notes,
            failed_since_plan=pstats.failed_since_plan,
            last_error=pstats.last_infeasible or pstats.last_error,
            actor_distance_m=None
            if actor is None or vs is None
            else float(np.hypot(*(np.asarray(vs.p_enu_m)[:2] - np.asarray(actor)[:2]))),
        )
        mode, why = chase_mode(situation, self.cfg.safety.target_lost_timeout_s)
        prev = self.sm.state
        if mode is S.CHASING:
            cmd = self.streamer.command
            if (
                force
                or prev is not S.CHASING
                or not (isinstance(cmd, PlanCommand) and cmd.plan is plan)
            ):
                self.streamer.set_command(PlanCommand(plan))
            lam = self.planner_thread.stats.lambda_used
            if lam == 0.0 and not self._no_map_logged:
                self._no_map_logged = True
                log.warning("no map yet: chasing without detectability (lambda = 0)")
                self._status_now.set()
            elif lam and self._no_map_logged:
                self._no_map_logged = False
        elif mode is not prev or force:
            here = self._current_setpoint_p(link)
            if mode is S.TARGET_LOST:
                actor = self._actor_p_enu()
                p = hold_point(here, actor, self.cfg.safety.hold_distance_m)
                if self.command_fence is not None:
                    p, _ = self.command_fence.clip(p)
                planner = self.planner_thread.planner
                p, kept = clear_hold_point(here, p, planner.clearance_field, planner.clearance_m)
                if not kept:
                    log.warning(
                        "target lost: backing off to the hold distance would pass the map "
                        "closer than the clearance; holding here"
                    )
                self.streamer.set_command(HoldCommand(p, self._yaw(), actor))
            else:  # NO_PLAN: hold here, facing the actor as it is observed
                self.streamer.set_command(HoldCommand(here, self._yaw(), self._actor_p_enu))
        if mode is not prev:
            self._go(mode, why)
        elif mode is S.CHASING:
            self.reason = why  # the status says what the drone is doing now (no transition)

    def _stop_streaming(self, link: VehicleLink) -> None:
        """Stop commanding without a mode command: our stream and MAVSDK's own re-sending of
        the last setpoint (which kept a stale setpoint, feed-forward included, reaching PX4
        after a link loss or a pilot's takeover). PX4 then takes its offboard-loss action,
        or stays in the mode the pilot chose."""
        assert self.streamer is not None
        self.streamer.stop()
        link.release_offboard()

    def _current_setpoint_p(self, link: VehicleLink) -> np.ndarray:
        assert self.streamer is not None
        sp = self.streamer.last_setpoint_enu
        return sp.p_enu_m.copy() if sp is not None else self._vehicle_p_enu()

    def _yaw(self) -> float:
        assert self.streamer is not None
        sp = self.streamer.last_setpoint_enu
        if sp is not None:
            return sp.yaw_rad
        vs = self._vehicle_state_enu()
        return 0.0 if vs is None else vs.yaw_rad

    async def _link_lost(self, link: VehicleLink) -> None:
        t = link.telemetry
        lost_at = time.monotonic()
        log.warning(
            "MAVLink link lost; waiting for it to come back (MAVSDK keeps listening on %s)",
            self.cfg.vehicle.address,
        )
        await self._wait_for(
            "waiting for the MAVLink link",
            lambda: self._link_ok(link),
            None,
            lambda: f"no telemetry for {t.age_s():.1f} s",
        )
        back = time.monotonic()
        # The flight mode cached before the loss is stale: wait for a fresh heartbeat.
        try:
            await self._wait_for(
                "waiting for a heartbeat after the link came back",
                lambda: t.flight_mode_stamp_s > back,
                3.0,
            )
        except VehicleTimeout:
            log.warning("link back after %.1f s but no heartbeat yet", back - lost_at)
            return
        mode = t.flight_mode
        log.info(
            "link back after %.1f s: vehicle %s, %s, mode %s",
            back - lost_at,
            "armed" if t.armed else "disarmed",
            "in air" if t.in_air else "on ground",
            getattr(mode, "name", mode),
        )
        if not t.armed or t.in_air is False:
            self.request_stop("vehicle landed or disarmed during the link loss")
            return
        ours = mode == FlightMode.TAKEOFF  # our own takeoff, interrupted by the loss
        if (
            mode is not None
            and self.cfg.offboard.resume_after_link_loss
            and (ours or self._may_take_control(mode))
        ):
            self.offboard_since_s = None
            self._go(
                S.ENTERING_OFFBOARD,
                f"link back, vehicle still in the air ({mode.name}): resuming without re-arming",
            )
        else:
            self._go(
                S.PILOT_OVERRIDE,
                f"link back, vehicle in {getattr(mode, 'name', mode)}: not taking control",
            )

    async def _pilot_override(self, link: VehicleLink) -> None:
        """Passive: nothing is sent until a resume request (SIGUSR1) or a stop."""
        self.resume_requested.clear()
        t = link.telemetry
        resume = asyncio.create_task(self.resume_requested.wait())
        stop = asyncio.create_task(self.stop_requested.wait())
        await asyncio.wait({resume, stop}, return_when=asyncio.FIRST_COMPLETED)
        resume.cancel()
        stop.cancel()
        if self.stop_requested.is_set():
            return
        if not self._link_ok(link):
            self._go(S.LINK_LOST, "resume requested but the link is down")
        elif t.armed and t.in_air:
            self.offboard_since_s = None
            self._go(S.ENTERING_OFFBOARD, "resume requested by the operator")
        else:
            log.warning("resume requested but the vehicle is not flying; staying passive")

    async def _stop(self, link: VehicleLink) -> None:
        """Leave OFFBOARD into hold or land (never when the pilot has control)."""
        state = self.sm.state
        if state in (S.STOPPED, S.FAILED):
            return
        action = self.cfg.safety.stop_action
        timeout = self.cfg.safety.shutdown_timeout_s
        reason = self.stop_reason
        self._go(S.STOPPING, reason)
        commanding = state in OFFBOARD_STATES or state in (S.ENTERING_OFFBOARD, S.TAKING_OFF)
        if not commanding:
            why = {S.PILOT_OVERRIDE: "pilot has control", S.LINK_LOST: "link is down"}.get(
                state, "not flying"
            )
            self._go(S.STOPPED, f"stopped without commanding the vehicle ({why})")
            return
        try:
            if action == "land":
                self._go(S.LANDING, "landing")
                if self.streamer is not None:
                    self.streamer.stop()
                await link.land(timeout_s=timeout)
            else:
                self._go(S.HOLDING, "holding position")
                if self.streamer is not None:
                    self.streamer.stop()
                if state is S.TAKING_OFF:
                    await link.hold(timeout_s=timeout)
                else:
                    await link.stop_offboard(timeout_s=timeout)
            self._go(S.STOPPED, f"{action} commanded")
        except (VehicleError, ServiceError) as e:
            log.error(
                "stop action %s failed: %s (PX4's offboard-loss failsafe takes over)", action, e
            )
            self._go(S.STOPPED, f"{action} not acknowledged: {e}")

    async def _emergency_stop(self, link: VehicleLink) -> None:
        if self.streamer is not None:
            self.streamer.stop()
        if self.sm.state in OFFBOARD_STATES:
            with contextlib.suppress(VehicleError, ServiceError):
                await link.stop_offboard(timeout_s=self.cfg.safety.shutdown_timeout_s)
        self.sm.try_transition(S.FAILED, "internal error")

    # ------------------------------------------------------------------ status
    def status(self) -> dict[str, Any]:
        """The status message (JSON-able) published on the status key."""
        link, st, pt = self.link, self.streamer, self.planner_thread
        out: dict[str, Any] = {
            "state": self.sm.state.value,
            "reason": self.reason,
            "state_age_s": round(time.monotonic() - self.sm.since_s, 3),
            "uptime_s": round(time.monotonic() - self.started_mono_s, 3),
            "transitions": [
                {
                    "from": tr.src.value,
                    "to": tr.dst.value,
                    "reason": tr.reason,
                    "t_s": round(tr.stamp_s - self.started_mono_s, 3),
                }
                for tr in self.sm.history[-10:]
            ],
        }
        if link is not None:
            t = link.telemetry
            vs = self._vehicle_state_enu()
            out["vehicle"] = {
                "connected": t.age_s() <= self.cfg.vehicle.link_timeout_s,
                "flight_mode": getattr(t.flight_mode, "name", None),
                "armed": t.armed,
                "in_air": t.in_air,
                "altitude_m": t.altitude_above_home_m(),
                "p_enu_m": None if vs is None else [round(float(x), 3) for x in vs.p_enu_m],
                "v_enu_m_s": None if vs is None else [round(float(x), 3) for x in vs.v_enu_m_s],
                "telemetry_age_s": None if not math.isfinite(t.age_s()) else round(t.age_s(), 3),
            }
            out["setpoint_errors"] = link.setpoint_errors
        if st is not None:
            s = st.stats
            out["setpoints"] = {
                "streaming": st.active.is_set(),
                "sent": s.sent,
                "overruns": s.overruns,
                "geofence_clips": s.geofence_clips,
                "speed_clamps": s.speed_clamps,
                "jump_limits": s.jump_limits,
                **{k: round(v, 3) for k, v in s.interval_summary().items()},
            }
        if pt is not None:
            out["planner"] = pt.stats.summary()
            out["planner"]["alive"] = pt.is_alive()
            lam = pt.stats.lambda_used
            out["detectability"] = (
                "off (no map: lambda = 0)" if lam == 0.0 else ("on" if lam else "no plan yet")
            )
            actor = pt.last_actor_p_enu_m
            obs = pt.last_observation_mono_s
            out["actor"] = {
                "p_enu_m": None if actor is None else [round(float(x), 3) for x in actor],
                "observation_age_s": None if obs is None else round(time.monotonic() - obs, 3),
            }
        if self.store is not None:
            with contextlib.suppress(Exception):
                out["inputs"] = self.store.counters()
            for kind, name in (("map_cloud", "map"), ("target_cloud", "actor_cloud")):
                e = self.store.cloud_entry(kind)
                if e is not None:  # which cloud is in the store, and how it got there
                    out[name] = {
                        "version": e.version,
                        "stamp_s": e.stamp_s,
                        "points": len(e.cloud),
                        "received_points": e.received_points,
                        "taken": e.taken,
                        "digest": e.digest.hex()[:12],
                    }
            if pt is not None and "map" in out:
                out["map"]["in_use_version"] = pt.stats.map_version
        if self.first_setpoint_s is not None:
            out["time_to_first_setpoint_s"] = round(self.first_setpoint_s, 3)
        out["alignment"] = dict(self.alignment)
        out["px4_params"] = dict(self.px4_params)
        out["px4_param_findings"] = [f"{f.severity}: {f.param}" for f in self.param_findings]
        out["fence_updates"] = self.fence_updates
        w = self.warmup
        out["kernels"] = {
            "warm": w is not None,
            "warmup_s": None if w is None else round(w.seconds, 3),
            "compiled": None if w is None else w.compiled,
            "loaded": None if w is None else w.loaded,
            "events_while_armed": self.kernel_events_armed,
            "lock_s_while_armed": round(self.kernel_lock_s_armed, 3),
        }
        return out

    def _publish_status(self, force: bool = False) -> bool:
        """Publish the status; False if the publisher's rate limit dropped it (or it failed)."""
        if self.publisher is None:
            return False
        try:
            if force and self._status_force_ok:
                return bool(self.publisher.publish_status(self.status(), force=True))
            return bool(self.publisher.publish_status(self.status()))
        except Exception as e:  # a status hiccup must never stop the flight
            self.status_errors += 1
            if self.status_errors in (1, 10, 100):
                log.warning(
                    "status not published (%d so far): %s", self.status_errors, e, exc_info=True
                )
            return False

    async def _publish_final_status(self) -> None:
        """The last status (stopped/failed), retried past the publisher's rate limit (<= 1.1 s)."""
        deadline = time.monotonic() + 1.1
        while (
            not self._publish_status(force=True)
            and time.monotonic() < deadline
            and self.publisher is not None
        ):
            await asyncio.sleep(0.05)

    def _publish_plan(self, plan: Any) -> None:
        if self.publisher is None:
            return
        try:
            traj = plan.trajectory
            t = np.linspace(
                float(traj.t_start), float(traj.t_end), self.cfg.comms.outputs.path_samples
            )
            times = np.asarray(plan.times_s, dtype=np.float64)
            self.publisher.publish_path(
                float(plan.t0_s),
                t,
                np.asarray(traj.position(t)),
                np.asarray(plan.yaw.yaw(t)),
                np.asarray(plan.viewpoints_enu_m),
                times[1:],
            )
        except Exception as e:  # never let publishing break the planner thread
            self.status_errors += 1
            if self.status_errors in (1, 10, 100):
                log.warning(
                    "plan not published (%d so far): %s", self.status_errors, e, exc_info=True
                )

    def _publish_setpoint(self, sp: Any, stamp_s: float) -> None:
        if self.publisher is None:
            return
        try:
            self.publisher.publish_setpoint(sp, stamp_s)
        except Exception as e:  # never let publishing break the stream
            self.status_errors += 1
            if self.status_errors in (1, 10, 100):
                log.warning(
                    "setpoint not published (%d so far): %s", self.status_errors, e, exc_info=True
                )

    def _log_summary(self) -> None:
        st, pt = self.streamer, self.planner_thread
        if st is None or pt is None:
            return
        iv = st.stats.interval_summary()
        ps = pt.stats.summary()
        log.info(
            "%s | setpoints %d sent, %.1f Hz, p99 %.1f ms, %d overruns, %d fence clips | planner %d replans, "
            "median %s ms, %d failures, %d exceptions, lambda %s",
            self.sm.state.value,
            st.stats.sent,
            iv.get("rate_hz", 0.0),
            iv.get("p99_ms", 0.0),
            st.stats.overruns,
            st.stats.geofence_clips,
            ps["replans"],
            "-" if ps["replan_ms_median"] is None else f"{ps['replan_ms_median']:.0f}",
            ps["failures"],
            ps["exceptions"],
            ps["lambda"],
        )

    async def _status_loop(self) -> None:
        period = 1.0 / self.cfg.service.status_rate_hz
        last_text = ""
        next_summary = time.monotonic() + SUMMARY_LOG_INTERVAL_S
        while True:
            if time.monotonic() >= next_summary:
                next_summary += SUMMARY_LOG_INTERVAL_S
                self._log_summary()
            await wait_event(self._status_now, period)
            self._status_now.clear()
            # a state change is retried until the publisher's rate limit lets it through;
            # the status carries the recent transitions, so none is lost when coalesced
            if self._publish_status(self._transition_pending):
                self._transition_pending = False
            elif self._transition_pending:
                self._status_now.set()
                await asyncio.sleep(0.1)
            text = f"{self.sm.state.value}: {self.reason}"
            if text != last_text:
                self.notifier.status(text)
                last_text = text

    def healthy(self) -> tuple[bool, str]:
        """Whether the loop is healthy enough to ping the systemd watchdog, and why not."""
        st, pt = self.streamer, self.planner_thread
        if st is None or pt is None:
            return False, "starting"
        if time.monotonic() - st.heartbeat_mono_s > 1.0:
            return False, "setpoint stream stalled"
        if not pt.healthy(self.cfg.safety.planner_stall_timeout_s):
            return False, "planner thread dead or stalled"
        return True, "ok"

    async def _watchdog_loop(self) -> None:
        interval = self.notifier.watchdog_interval_s
        if interval is None:
            return
        log.info("systemd watchdog every %.2f s", interval / 2)
        withheld = False
        while True:
            ok, why = self.healthy()
            if ok:
                self.notifier.watchdog()
                withheld = False
            elif not withheld:
                log.error("not pinging the systemd watchdog: %s", why)
                withheld = True
            await asyncio.sleep(interval / 2)


async def serve(cfg: DarhpConfig, *, install_signals: bool = True, **kwargs: Any) -> int:
    """Run a FlightService with SIGTERM/SIGINT (stop) and SIGUSR1 (resume) handlers."""
    service = FlightService(cfg, **kwargs)
    loop = asyncio.get_running_loop()
    if install_signals:
        loop.add_signal_handler(signal.SIGTERM, service.request_stop, "SIGTERM")
        loop.add_signal_handler(signal.SIGINT, service.request_stop, "SIGINT")
        loop.add_signal_handler(signal.SIGUSR1, service.request_resume)
    try:
        return await service.run()
    finally:
        if install_signals:
            for sig in (signal.SIGTERM, signal.SIGINT, signal.SIGUSR1):
                loop.remove_signal_handler(sig)
