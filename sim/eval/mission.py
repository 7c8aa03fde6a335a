"""The in-process lockstep closed loop used by ``darhp evaluate``: planner + simulated
vehicle dynamics + world, all in sim time (faster than real time, no UDP).

One mission, in order:

1. The vehicle (``sim.vehicle.SimVehicle``) is armed and taken off at home, the ground
   point below the start position, then flown (OFFBOARD, position setpoints) to the start
   point: ``start_distance_m`` (default the view-sphere radius r_d) behind the actor's
   initial pose and ``start_height_m`` above it, facing the actor. It hovers there
   until mission time 0. This phase is not logged.
2. Mission time t = 0 .. duration: the actor walks its track; every ``1 /
   observation_rate_hz`` the planner's history gets an observation (``truth``: the actor's
   exact pose, as the paper fed it; ``noisy``: ``sim.world.actor.ObservationModel``); every
   ``1 / planner_rate_hz`` ``RecedingHorizonPlanner.step`` is called (it decides itself
   whether to replan); every ``1 / setpoint_rate_hz`` the current plan is sampled and fed
   to the vehicle's offboard setpoint input (ENU -> NED through ``planner.frames.MapFrame``);
   the vehicle integrates its own dynamics at ``vehicle_rate_hz``.
3. The vehicle truth is logged at ``log_rate_hz``, and the footage camera pose at
   ``footage_fps``.

Sim time does not advance while the planner computes: a replan is applied at the step it
was requested (its wall-clock time is measured and reported, not simulated as latency).

Footage camera: fixed to the body (the paper's "firmly attached" camera), pitched by
``camera_pitch_deg`` (negative looks down) about the body's lateral axis; with
``camera_attitude = "body"`` it tilts with the vehicle's roll and pitch, with ``"level"``
only the vehicle's yaw is used (a gimbal). Frames: ENU map; the vehicle's local NED has
its origin at home; ``MapFrame(offset_enu_m=-home_enu_m)`` relates them.
"""

from __future__ import annotations

import logging
import math
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from ...planner.camera import CameraPose
from ...planner.config import PlannerConfig
from ...planner.frames import MapFrame
from ...planner.geometry import StampedPose, VehicleState, quat_to_rot, rot_to_quat
from ...planner.rhp import Plan, RecedingHorizonPlanner, Setpoint

log = logging.getLogger(__name__)

# ENU <-> NED axis swap and FLU <-> FRD body axes, as matrices (for attitude conversion)
_SWAP = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
_FLU_FRD = np.diag([1.0, -1.0, -1.0])


def _triple(v: np.ndarray) -> tuple[float, float, float]:
    """A (3,) vector as a tuple of three floats (what the sim vehicle's setpoint holds)."""
    return (float(v[0]), float(v[1]), float(v[2]))


class MissionError(RuntimeError):
    """The closed loop could not be set up or flown (e.g. takeoff never completed)."""


@dataclass(frozen=True, slots=True)
class MissionConfig:
    """Settings of one lockstep mission (evaluation defaults follow the paper).

    Attributes
    ----------
    duration_s : mission length in sim seconds (the actor track is sampled on [0, duration]).
    setpoint_rate_hz : rate the plan is sampled into the vehicle's offboard input.
    vehicle_rate_hz : integration rate of the vehicle dynamics.
    planner_rate_hz : rate of ``RecedingHorizonPlanner.step`` calls.
    observation_rate_hz : rate of actor observations in ``truth`` mode.
    observations : ``"truth"`` (exact current pose, as in the paper) or ``"noisy"``.
    noise_pos_m, dropout_prob : ObservationModel settings in ``noisy`` mode.
    history_s : observations older than this are dropped from the planner's history.
    footage_fps : footage frame rate.
    camera_pitch_deg : camera mount pitch about the body lateral axis (negative = down);
        None: down by the view sphere's lowest elevation (see ``camera_pitch_rad``).
    camera_attitude : ``"body"`` (camera tilts with the vehicle) or ``"level"`` (yaw only).
    start_distance_m : horizontal distance behind the actor at start (None: view-sphere r_d).
    start_height_m : start height above the actor's pose origin (None: on the planner's
        sphere, target_height_m + r_d * sin(lowest elevation)).
    log_rate_hz : vehicle truth logging rate.
    seed : seed of the observation noise.
    """

    duration_s: float = 60.0
    setpoint_rate_hz: float = 50.0
    vehicle_rate_hz: float = 250.0
    planner_rate_hz: float = 10.0
    observation_rate_hz: float = 30.0
    observations: str = "truth"
    noise_pos_m: float = 0.1
    dropout_prob: float = 0.0
    history_s: float = 2.0
    footage_fps: float = 10.0
    camera_pitch_deg: float | None = None
    camera_attitude: str = "body"
    start_distance_m: float | None = None
    start_height_m: float | None = None
    log_rate_hz: float = 50.0
    seed: int = 0

    def __post_init__(self) -> None:
        if self.observations not in ("truth", "noisy"):
            raise ValueError(f"observations must be 'truth' or 'noisy', got {self.observations!r}")
        if self.camera_attitude not in ("body", "level"):
            raise ValueError(
                f"camera_attitude must be 'body' or 'level', got {self.camera_attitude!r}"
            )
        for name in (
            "duration_s",
            "setpoint_rate_hz",
            "vehicle_rate_hz",
            "planner_rate_hz",
            "observation_rate_hz",
            "footage_fps",
            "log_rate_hz",
        ):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be > 0, got {v}")


@dataclass(slots=True)
class ReplanRecord:
    """One replan: sim time, wall-clock time of the whole ``step`` call, the planner's
    stage timings, its reason and the lambda it used."""

    t_s: float
    wall_ms: float
    timings_ms: dict[str, float]
    reason: str
    lambda_detect: float


@dataclass(slots=True)
class MissionLog:
    """What a mission recorded (ENU map frame, sim seconds from mission start).

    Attributes
    ----------
    t_s : (M,) log times.
    p_enu_m, v_enu_m_s, a_enu_m_s2 : (M, 3) vehicle truth.
    yaw_rad : (M,) vehicle heading (ENU).
    q_wxyz : (M, 4) vehicle attitude, body FLU -> ENU.
    actor_p_enu_m : (M, 3) actor pose origin at the log times.
    setpoint_p_enu_m : (M, 3) last setpoint sent at each log time.
    frame_t_s : (F,) footage frame times; cam_poses : their camera poses.
    replans : one record per replan.
    planner_counters : the planner's own counters at the end.
    step_errors : planner step errors (messages) by count.
    lambda_detect : the configured lambda; config : the mission config.
    wall_s : wall-clock duration of the loop.
    """

    t_s: np.ndarray
    p_enu_m: np.ndarray
    v_enu_m_s: np.ndarray
    a_enu_m_s2: np.ndarray
    yaw_rad: np.ndarray
    q_wxyz: np.ndarray
    actor_p_enu_m: np.ndarray
    setpoint_p_enu_m: np.ndarray
    frame_t_s: np.ndarray
    cam_poses: list[CameraPose]
    replans: list[ReplanRecord]
    planner_counters: dict[str, int]
    step_errors: dict[str, int]
    lambda_detect: float
    config: MissionConfig
    planner_config: PlannerConfig
    wall_s: float = 0.0
    plans: list[Plan] = field(default_factory=list)


# ----------------------------------------------------------------------------- camera


def body_rotation_enu(q_ned_frd_wxyz: np.ndarray) -> np.ndarray:
    """(3, 3) rotation body FLU -> ENU of a PX4 attitude quaternion (body FRD -> NED)."""
    return _SWAP @ quat_to_rot(np.asarray(q_ned_frd_wxyz, dtype=np.float64)) @ _FLU_FRD


def camera_pose_from_body(
    p_enu_m: np.ndarray, R_enu_body: np.ndarray, pitch_rad: float
) -> CameraPose:
    """Camera pose of a camera fixed to the body (FLU) with its optical axis pitched by
    ``pitch_rad`` (negative down) about the body y (left) axis, no roll relative to the body.

    Camera axes in the body frame: z = (cos p, 0, sin p), x = (0, -1, 0) (right),
    y = z x x = (sin p, 0, -cos p) (down at zero pitch).
    """
    c, s = math.cos(pitch_rad), math.sin(pitch_rad)
    R_body_cam = np.array([[0.0, s, c], [-1.0, 0.0, 0.0], [0.0, -c, s]])
    return CameraPose(np.asarray(R_enu_body) @ R_body_cam, np.asarray(p_enu_m, dtype=np.float64))


def yaw_rotation(yaw_rad: float) -> np.ndarray:
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


# ----------------------------------------------------------------------------- vehicle


class LockstepVehicle:
    """Thin adapter over ``sim.vehicle.SimVehicle`` giving ENU map-frame access.

    Parameters
    ----------
    home_enu_m : (3,) home (the local NED origin) in the ENU map.
    vehicle_kwargs : passed to ``SimVehicle`` (e.g. ``params``).
    """

    def __init__(self, home_enu_m: np.ndarray, **vehicle_kwargs: Any) -> None:
        from ..vehicle.px4 import SimVehicle

        self.home_enu_m = np.asarray(home_enu_m, dtype=np.float64)
        self.frame = MapFrame(offset_enu_m=-self.home_enu_m)
        self.vehicle = SimVehicle(**vehicle_kwargs)
        self.invalid_setpoints = 0

    @property
    def time_s(self) -> float:
        return float(self.vehicle.time_s)

    def step(self, dt_s: float) -> None:
        self.vehicle.step(dt_s)

    def state_enu(self) -> tuple[VehicleState, np.ndarray]:
        """(VehicleState in ENU, rotation body FLU -> ENU (3, 3))."""
        s = self.vehicle.state
        p = self.frame.point_from_ned(np.asarray(s.position_ned_m))
        v = self.frame.vector_from_ned(np.asarray(s.velocity_ned_m_s))
        a = self.frame.vector_from_ned(np.asarray(s.acceleration_ned_m_s2))
        R = body_rotation_enu(np.asarray(s.q_wxyz))
        yaw = math.atan2(R[1, 0], R[0, 0])
        return VehicleState(p, v, a, yaw), R

    def send_setpoint(self, sp: Setpoint) -> None:
        from ..vehicle.px4 import OffboardSetpoint

        f = self.frame
        ok = self.vehicle.set_offboard_setpoint(
            OffboardSetpoint(
                p_ned_m=_triple(f.point_to_ned(sp.p_enu_m)),
                v_ned_m_s=_triple(f.vector_to_ned(sp.v_enu_m_s)),
                a_ned_m_s2=_triple(f.vector_to_ned(sp.a_enu_m_s2)),
                yaw_rad=f.yaw_to_ned(sp.yaw_rad),
                yaw_rate_rad_s=-float(sp.yaw_rate_rad_s),
            )
        )
        if not ok:
            self.invalid_setpoints += 1

    @staticmethod
    def hold_setpoint(p_enu_m: np.ndarray, yaw_rad: float) -> Setpoint:
        return Setpoint(
            np.asarray(p_enu_m, dtype=np.float64), np.zeros(3), np.zeros(3), float(yaw_rad), 0.0
        )

    def take_off_to(
        self,
        p_enu_m: np.ndarray,
        yaw_rad: float,
        setpoint_rate_hz: float,
        timeout_s: float = 90.0,
        tol_m: float = 0.15,
    ) -> None:
        """As the service does with PX4: wait for the GPS fix, arm, take off (NAV_TAKEOFF) to
        the start height, stream setpoints, switch to OFFBOARD, fly to ``p_enu_m`` and settle
        there (within ``tol_m`` and 0.1 m/s for 1 s)."""
        from ..vehicle.px4 import MainMode

        v = self.vehicle
        dt = 1.0 / setpoint_rate_hz
        if not v.run_until(lambda s: s.gps_fix, timeout_s=30.0):
            raise MissionError("simulated vehicle got no GPS fix within 30 s")
        out = v.command_arm()
        if not out.ok:
            raise MissionError(f"arming refused: {out.result.name} {out.text or ''}")
        home_alt = v.home.alt_amsl_m if v.home is not None else v.origin_lat_lon_alt[2]
        out = v.command_takeoff(home_alt + max(float(p_enu_m[2] - self.home_enu_m[2]), 1.0))
        if not out.ok:
            raise MissionError(f"takeoff refused: {out.result.name} {out.text or ''}")
        target_up = 0.9 * float(p_enu_m[2] - self.home_enu_m[2])
        if not v.run_until(lambda s: -s.state.position_ned_m[2] >= target_up, timeout_s=30.0):
            raise MissionError("takeoff did not reach the start height within 30 s")
        sp = self.hold_setpoint(p_enu_m, yaw_rad)
        for _ in range(
            int(0.5 * setpoint_rate_hz)
        ):  # > 2 Hz stream before the switch, as PX4 wants
            self.send_setpoint(sp)
            v.step(dt)
        out = v.request_mode(MainMode.OFFBOARD)
        if not out.ok:
            raise MissionError(f"OFFBOARD refused: {out.result.name} {out.text or ''}")
        settled = 0.0
        t_end = self.time_s + timeout_s
        while self.time_s < t_end:
            self.send_setpoint(sp)
            v.step(dt)
            st, _ = self.state_enu()
            close = (
                float(np.linalg.norm(st.p_enu_m - sp.p_enu_m)) < tol_m
                and float(np.linalg.norm(st.v_enu_m_s)) < 0.1
            )
            settled = settled + dt if close else 0.0
            if settled >= 1.0:
                return
        st, _ = self.state_enu()
        raise MissionError(
            f"vehicle did not reach the start point {np.round(p_enu_m, 2)} within {timeout_s:g} s "
            f"(at {np.round(st.p_enu_m, 2)}, mode {v.mode})"
        )


# ----------------------------------------------------------------------------- mission


def _lowest_elevation_rad(planner_config: PlannerConfig) -> float:
    elevs = tuple(planner_config.view_sphere.elevations_deg)
    return math.radians(min(elevs)) if elevs else 0.0


def camera_pitch_rad(planner_config: PlannerConfig, cfg: MissionConfig) -> float:
    """The footage camera's mount pitch: ``cfg.camera_pitch_deg`` if set, else looking down
    by the view sphere's lowest elevation, so that a drone on its sphere (yawed at the
    actor, as the planner's yaw profile does) has the actor's centre on the optical axis."""
    if cfg.camera_pitch_deg is not None:
        return math.radians(cfg.camera_pitch_deg)
    return -_lowest_elevation_rad(planner_config)


def start_pose(
    world: Any, planner_config: PlannerConfig, cfg: MissionConfig
) -> tuple[np.ndarray, float]:
    """Start position (ENU) behind the actor's initial pose, facing it, and that yaw.

    Default: on the planner's view sphere around the actor's centre (``target_height_m``
    above its feet) at the lowest ring's elevation, directly behind the walking direction;
    when that point or its take-off column is within the planner's ``clearance_m`` of the
    map, the nearest clear bearing around the actor (15 degree steps).
    """
    vs = planner_config.view_sphere
    r_d = float(vs.r_d_m)
    elev = _lowest_elevation_rad(planner_config)
    dist = r_d * math.cos(elev) if cfg.start_distance_m is None else float(cfg.start_distance_m)
    height = (
        float(vs.target_height_m) + r_d * math.sin(elev)
        if cfg.start_height_m is None
        else float(cfg.start_height_m)
    )
    pose0 = world.track.pose_at(0.0)
    heading = pose0.yaw_rad
    v0 = np.asarray(world.track.velocity_at(0.0), dtype=np.float64)
    if float(np.linalg.norm(v0[:2])) > 1e-3:
        heading = math.atan2(v0[1], v0[0])
    base = pose0.p_enu_m + np.array([0.0, 0.0, 0.0])
    clearance = float(getattr(planner_config, "clearance_m", 0.0))
    field = (
        map_field(np.asarray(world.background.xyz))
        if clearance > 0 and len(world.background) > 0
        else None
    )
    # directly behind, else the nearest bearing (15 degree steps, alternating sides) whose
    # start point and vertical take-off column (from clearance above the ground up) keep
    # the planner's clearance from the map: a pilot does not take off under a tree
    p = _start_at(base, heading + math.pi, dist, height, float(vs.min_altitude_m))
    for k in range(25):
        delta = math.radians(15.0) * ((k + 1) // 2) * (1 if k % 2 else -1)
        q = _start_at(base, heading + math.pi + delta, dist, height, float(vs.min_altitude_m))
        if field is None or _clear_start(field, q, clearance):
            p = q
            break
    yaw = math.atan2(base[1] - p[1], base[0] - p[0])
    return p, yaw


_FIELD_CACHE: list[tuple[np.ndarray, Any]] = []  # (the map's xyz array, its field): the last one


def map_field(xyz_enu_m: np.ndarray) -> Any:
    """The ``planner.clearance`` field of a map, built once per map array: a mission's start
    pose and its flown-path metrics ask for the same world's field (0.1-0.5 s each build)."""
    from ...planner.clearance import build_clearance_field

    if _FIELD_CACHE and _FIELD_CACHE[0][0] is xyz_enu_m:
        return _FIELD_CACHE[0][1]
    field = build_clearance_field(xyz_enu_m)
    if (
        not xyz_enu_m.flags.writeable
    ):  # only a read-only array (an RgbCloud's) cannot change under the cache
        _FIELD_CACHE[:] = [(xyz_enu_m, field)]
    return field


def _start_at(
    actor_p: np.ndarray, bearing_rad: float, dist_m: float, height_m: float, min_altitude_m: float
) -> np.ndarray:
    p = actor_p + np.array(
        [dist_m * math.cos(bearing_rad), dist_m * math.sin(bearing_rad), height_m]
    )
    p[2] = max(p[2], min_altitude_m)
    return p


def _clear_start(field: Any, p: np.ndarray, clearance_m: float) -> bool:
    from ...planner.clearance import pairs_clear

    low = np.array([p[0], p[1], min(p[2], clearance_m + 0.05)])
    return bool(pairs_clear(field, low[None, :], p[None, :], clearance_m)[0])


def _observer(
    world: Any, cfg: MissionConfig
) -> tuple[Callable[[float], StampedPose | None], float]:
    """(observe(t) -> StampedPose | None, rate_hz) for the chosen observation mode."""
    if cfg.observations == "truth":
        return (lambda t: StampedPose(t, world.track.pose_at(t))), cfg.observation_rate_hz
    from ..world.actor import ObservationModel

    model = ObservationModel(
        noise_pos_m=cfg.noise_pos_m,
        rate_hz=cfg.observation_rate_hz,
        dropout_prob=cfg.dropout_prob,
        seed=cfg.seed,
    )
    return (lambda t: model.observe(world.track, t)), cfg.observation_rate_hz


def run_mission(
    world: Any,
    planner_config: PlannerConfig,
    cfg: MissionConfig,
    *,
    lambda_detect: float | None = None,
    timer: Callable[[], float] = time.perf_counter,
    progress: Callable[[float], None] | None = None,
    keep_plans: bool = False,
) -> MissionLog:
    """Fly one mission in lockstep and return its log.

    Parameters
    ----------
    world : ``sim.world.World`` (background P_b, actor_body P_a, track).
    planner_config : the planner's config; ``lambda_detect`` (if given) replaces its lambda.
    cfg : mission settings.
    timer : wall clock for the planner's stage timings and the replan wall time.
    progress : called with the mission time (s) about once per sim second.
    keep_plans : keep every plan in the log (for plots; memory grows with replans).
    """
    pcfg = (
        planner_config
        if lambda_detect is None
        else replace(planner_config, lambda_detect=float(lambda_detect))
    )
    planner = RecedingHorizonPlanner(pcfg, timer=timer)
    planner.set_map(world.background)
    planner.set_actor_cloud(world.actor_body)

    p_start, yaw_start = start_pose(world, pcfg, cfg)
    home = np.array([p_start[0], p_start[1], 0.0])
    veh = LockstepVehicle(home)
    veh.take_off_to(p_start, yaw_start, cfg.setpoint_rate_hz)

    observe, obs_rate = _observer(world, cfg)
    dt = 1.0 / cfg.vehicle_rate_hz
    n_steps = int(round(cfg.duration_s * cfg.vehicle_rate_hz))

    def every(rate_hz: float) -> int:
        return max(1, int(round(cfg.vehicle_rate_hz / rate_hz)))

    k_sp, k_plan, k_obs = every(cfg.setpoint_rate_hz), every(cfg.planner_rate_hz), every(obs_rate)
    k_log, k_frame = every(cfg.log_rate_hz), every(cfg.footage_fps)
    pitch = camera_pitch_rad(pcfg, cfg)

    history: deque[StampedPose] = deque()
    plan: Plan | None = None
    hold = veh.hold_setpoint(p_start, yaw_start)
    last_sp = hold
    rows: dict[str, list[Any]] = {k: [] for k in ("t", "p", "v", "a", "yaw", "q", "actor", "sp")}
    frame_t: list[float] = []
    cam_poses: list[CameraPose] = []
    replans: list[ReplanRecord] = []
    plans: list[Plan] = []
    errors: dict[str, int] = {}
    wall0 = time.perf_counter()
    for k in range(n_steps + 1):
        t = k * dt
        if k % k_obs == 0:
            obs = observe(t)
            if obs is not None and (not history or obs.stamp_s > history[-1].stamp_s):
                history.append(obs)
            while history and history[0].stamp_s < t - cfg.history_s:
                history.popleft()
        state, R = veh.state_enu()
        if k % k_plan == 0:
            t0 = timer()
            res = planner.step(list(history), t, state)
            wall_ms = 1e3 * (timer() - t0)
            if res.error:
                errors[res.error] = errors.get(res.error, 0) + 1
            if res.replanned and res.plan is not None:
                replans.append(
                    ReplanRecord(
                        t,
                        wall_ms,
                        dict(res.plan.report.timings_ms),
                        res.plan.report.reason,
                        res.plan.report.lambda_detect,
                    )
                )
                if keep_plans:
                    plans.append(res.plan)
            if res.plan is not None:
                plan = res.plan
        if k % k_sp == 0:
            last_sp = plan.sample(t) if plan is not None else hold
            veh.send_setpoint(last_sp)
        if k % k_log == 0:
            rows["t"].append(t)
            rows["p"].append(state.p_enu_m)
            rows["v"].append(state.v_enu_m_s)
            rows["a"].append(state.a_enu_m_s2)
            rows["yaw"].append(state.yaw_rad)
            rows["q"].append(rot_to_quat(R))
            rows["actor"].append(world.track.pose_at(t).p_enu_m)
            rows["sp"].append(last_sp.p_enu_m)
        if k % k_frame == 0:
            R_cam_body = R if cfg.camera_attitude == "body" else yaw_rotation(state.yaw_rad)
            frame_t.append(t)
            cam_poses.append(camera_pose_from_body(state.p_enu_m, R_cam_body, pitch))
        if progress is not None and k % int(cfg.vehicle_rate_hz) == 0:
            progress(t)
        if k < n_steps:
            veh.step(dt)
    return MissionLog(
        t_s=np.asarray(rows["t"]),
        p_enu_m=np.asarray(rows["p"]),
        v_enu_m_s=np.asarray(rows["v"]),
        a_enu_m_s2=np.asarray(rows["a"]),
        yaw_rad=np.asarray(rows["yaw"]),
        q_wxyz=np.asarray(rows["q"]),
        actor_p_enu_m=np.asarray(rows["actor"]),
        setpoint_p_enu_m=np.asarray(rows["sp"]),
        frame_t_s=np.asarray(frame_t),
        cam_poses=cam_poses,
        replans=replans,
        planner_counters=dict(planner.counters),
        step_errors=errors,
        lambda_detect=float(pcfg.lambda_detect),
        config=cfg,
        planner_config=pcfg,
        wall_s=time.perf_counter() - wall0,
        plans=plans,
    )


# ----------------------------------------------------------------------------- metrics


def flight_metrics(
    t_s: np.ndarray,
    p_enu_m: np.ndarray,
    v_enu_m_s: np.ndarray,
    a_enu_m_s2: np.ndarray,
    actor_p_enu_m: np.ndarray | None = None,
) -> dict[str, float]:
    """Travel distance (sum of logged position steps, m), mean/max speed (m/s) and
    acceleration norm (m/s^2), and the mean horizontal-and-vertical distance to the actor."""
    p = np.asarray(p_enu_m, dtype=np.float64)
    speed = np.linalg.norm(np.asarray(v_enu_m_s), axis=1) if len(p) else np.zeros(0)
    acc = np.linalg.norm(np.asarray(a_enu_m_s2), axis=1) if len(p) else np.zeros(0)
    out = {
        "travel_distance_m": float(np.sum(np.linalg.norm(np.diff(p, axis=0), axis=1)))
        if len(p) > 1
        else 0.0,
        "speed_mean_m_s": float(speed.mean()) if speed.size else 0.0,
        "speed_max_m_s": float(speed.max()) if speed.size else 0.0,
        "accel_mean_m_s2": float(acc.mean()) if acc.size else 0.0,
        "accel_max_m_s2": float(acc.max()) if acc.size else 0.0,
        "duration_s": float(t_s[-1] - t_s[0]) if len(t_s) > 1 else 0.0,
    }
    if actor_p_enu_m is not None and len(actor_p_enu_m) == len(p) and len(p):
        out["mean_distance_to_actor_m"] = float(
            np.mean(np.linalg.norm(p - np.asarray(actor_p_enu_m), axis=1))
        )
    return out


def map_clearance_metrics(
    p_enu_m: np.ndarray, background_xyz_enu_m: np.ndarray, clearance_m: float
) -> dict[str, float]:
    """How close a flown path came to the map: the smallest exact distance from the logged
    positions (M, 3) to the map's obstacles (its points and the filled inside of its columns,
    ``planner.clearance``, the planner's own definition) and the share of samples closer than
    ``clearance_m``. Distances beyond ``clearance_m + 5 m`` are not resolved (reported as that)."""
    from ...planner.clearance import nearest_obstacle

    p = np.asarray(p_enu_m, dtype=np.float64).reshape(-1, 3)
    reach = float(clearance_m) + 5.0
    if len(p) == 0:
        return {"min_distance_to_map_m": reach, "frac_within_clearance": 0.0}
    field = map_field(np.asarray(background_xyz_enu_m))
    d, _ = nearest_obstacle(field, p, reach)
    d = np.minimum(d, reach)
    return {
        "min_distance_to_map_m": float(d.min()),
        "frac_within_clearance": float(np.mean(d < clearance_m)) if clearance_m > 0 else 0.0,
    }
