"""Planner parameters: the ``[planner]`` tree of frozen dataclasses.

Defaults fly the paper's setup: H = 4 s, N = 4, 8 viewpoints, K = 5, r_d = 5 m, lambda = 4 m on the range cost (the paper: 20 on 1/(1+R)).
Tables load with ``darhp.util.config.from_mapping`` (re-exported here with ``ConfigError``).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

from ..util.config import ConfigError, from_mapping
from .detectability import DetectabilityParams
from .errors import InputError
from .prediction import PredictionParams
from .render import RenderParams
from .safety import SafetyParams
from .smoothing import SmoothingParams
from .viewsphere import ViewSphereParams
from .yaw import YawParams

__all__ = ["ConfigError", "PlannerConfig", "from_mapping"]


@dataclass(frozen=True, slots=True)
class PlannerConfig:
    """DA-RHP settings, the ``[planner]`` TOML table (sub-tables ``[planner.render]`` ...).

    Load with ``from_mapping(PlannerConfig, toml_data["planner"])``. The defaults fly the
    paper's setup: H = 4 s, N = 4, 8 viewpoints at r_d = 5 m, K = 5, lambda = 4 m on the range cost.

    Attributes
    ----------
    horizon_s : planning horizon H, seconds.
    n_steps : prediction steps N over the horizon (dt = H / N).
    lambda_detect : detectability weight lambda, metres (0 = plain chase, the paper's
        baseline). With the default ``detectability.cost = "range"`` a replan's best view costs
        0 and its worst visible one 1, so lambda is the extra travel per time step worth
        moving from the worst view to the best, the same in every scene; 4 m is a little more
        than one azimuth step of the default sphere (3.47 m). The paper's 20 was on its
        1 / (1 + R), whose spread changes with the scene (planner/README.md, "Cost and lambda").
    r_max_m : largest step between consecutive viewpoints, metres. 5 m with dt = 1 s: the
        paper bounds the step by r_d / dt (r_d = 5 m); it admits moving one azimuth on the
        default 8-azimuth ring at 25 degrees (chord 2 r_d cos 25 sin 22.5 = 3.47 m) while the
        actor walks 1.3 m (4.77 m in all), but not two azimuths (chord 6.41 m, at least 5.11 m
        even when the actor walks towards the new view), which would be a > 5 m/s dash.
    r_max_relax_factor : when no path exists within r_max, one retry with r_max times this.
    replan_error_threshold_m : the paper's epsilon: replan when the accumulated prediction
        error (a sum of distances over the observations since the last replan, metres; see
        ``planner.prediction``) exceeds it. 2 m is ~1.2 s of 0.1 m noise at 10 Hz, or a 0.5 m/s
        change of the actor's velocity after about 0.9 s.
    max_plan_age_fraction : replan when the plan is older than this fraction of H (the plan is
        about to run out), dimensionless.
    tracking_tolerance_m : the vehicle is "tracking the plan" within this distance of the
        plan's position at now; then the next plan starts from the plan's state, else from
        the vehicle's.
    clearance_m : obstacle clearance, metres, against the map's clearance field
        (``planner.clearance``: exact distance to the map's points and the filled inside of
        its columns): candidate viewpoints closer than this, and DAG edges whose straight step
        passes closer, are removed before the search; the smoothed trajectory is checked and
        repaired to keep it (``planner.safety``). 0 disables every check. Without a map there
        is nothing to check. 1.0 m keeps viewpoints at ``min_altitude_m`` (1.5 m) clear of
        flat ground at z = 0.
    min_altitude_m : the planner's one altitude floor, ENU map z, metres: no candidate
        viewpoint below it (``view_sphere.below_min_altitude`` lifts or drops them), the
        smoothing QP keeps its samples above it (soft, with ``smoothing.soft_limits``), and
        the catch-up corridor stays above it. The stages' own floors
        (``view_sphere.min_altitude_m``, ``smoothing.z_min_m``) are set from it, and are not
        keys. The vehicle's floor is another, in another frame: ``[safety] min_altitude_m``,
        height above home, which the service's geofence clips every setpoint to. The two
        frames' vertical offset is known only in flight (PX4's home, the map alignment), so
        neither is derived from the other at load.
    clearance_voxel_m : cell edge of the clearance field's grid, metres. Speed and memory
        only: the answers are exact at any voxel (the field grows it by itself for maps whose
        padded bounds would need more than 16 million cells).
    line_of_sight_radius_m : the line from a chosen viewpoint to the predicted actor centre
        counts as blocked when it passes closer than this to the map (about the spacing of a
        surface's points, so that a ray cannot slip between the points of a wall).
    safety : the trajectory check and repair (``planner.safety.SafetyParams``).
    score_all_viewpoints : also render and score the candidates the DAG cannot reach within
        r_max (they cannot be chosen; for logging and plots only, costs render time).
    catch_up_speed_m_s : when the drone is farther from every view than the relaxed r_max
        allows (after a stall, a restart, a late start), the catch-up plan flies towards the
        nearest clear view of the last step at up to this speed, m/s (ramping up from the
        current speed at half ``smoothing.a_max_m_s2``); keep it below ``smoothing.v_max_m_s``
        and the service's ``safety.max_speed_m_s``.
    catch_up_half_width_m : the catch-up path is searched in a corridor this far to each side
        of the straight line to that view (and up to r_max above it), metres: obstacles
        narrower than this are flown around.
    consistency_weight : hysteresis of the viewing side, dimensionless (metres of cost per metre),
        used only when lambda > 0: a candidate's offset from the predicted actor centre is
        compared with the previous plan's offset at the same time (its last one beyond its
        end) and the distance between the two, times this weight, is added to the node's
        cost. A switch to another side of the actor must then win more detectability than it
        costs in steadiness at every step, so noise between replans no longer swings the drone
        from side to side and back. 0 disables (the paper's DA-RHP). 0.5, chosen on training
        scenes of the evaluation (``darhp evaluate``): where DA-RHP swung, it halved the mean
        acceleration; larger weights changed nothing more.
    prediction, render, detectability, view_sphere, smoothing, yaw : the stages' settings.
    """

    horizon_s: float = 4.0
    n_steps: int = 4
    lambda_detect: float = 4.0
    r_max_m: float = 5.0
    r_max_relax_factor: float = 1.5
    replan_error_threshold_m: float = 2.0
    max_plan_age_fraction: float = 0.5
    tracking_tolerance_m: float = 1.0
    clearance_m: float = 1.0
    min_altitude_m: float = 1.5
    clearance_voxel_m: float = 0.25
    line_of_sight_radius_m: float = 0.2
    score_all_viewpoints: bool = False
    catch_up_speed_m_s: float = 4.0
    catch_up_half_width_m: float = 15.0
    consistency_weight: float = 0.5
    prediction: PredictionParams = field(default_factory=PredictionParams)
    render: RenderParams = field(default_factory=RenderParams)
    detectability: DetectabilityParams = field(default_factory=DetectabilityParams)
    view_sphere: ViewSphereParams = field(default_factory=ViewSphereParams)
    smoothing: SmoothingParams = field(default_factory=SmoothingParams)
    safety: SafetyParams = field(default_factory=SafetyParams)
    yaw: YawParams = field(default_factory=YawParams)

    def __post_init__(self) -> None:
        positive = {
            "horizon_s": self.horizon_s,
            "r_max_m": self.r_max_m,
            "replan_error_threshold_m": self.replan_error_threshold_m,
            "max_plan_age_fraction": self.max_plan_age_fraction,
            "clearance_voxel_m": self.clearance_voxel_m,
            "line_of_sight_radius_m": self.line_of_sight_radius_m,
            "catch_up_speed_m_s": self.catch_up_speed_m_s,
            "catch_up_half_width_m": self.catch_up_half_width_m,
        }
        for name, value in positive.items():
            if not (math.isfinite(value) and value > 0):
                raise InputError(f"planner {name} = {value}; expected a positive finite value")
        if self.n_steps < 1:
            raise InputError(f"planner n_steps = {self.n_steps}; expected >= 1")
        if not (math.isfinite(self.lambda_detect) and self.lambda_detect >= 0):
            raise InputError(f"planner lambda_detect = {self.lambda_detect}; expected >= 0")
        if not (math.isfinite(self.r_max_relax_factor) and self.r_max_relax_factor >= 1):
            raise InputError(
                f"planner r_max_relax_factor = {self.r_max_relax_factor}; expected >= 1"
            )
        if not (math.isfinite(self.clearance_m) and self.clearance_m >= 0):
            raise InputError(
                f"planner clearance_m = {self.clearance_m}; expected >= 0 (0 disables)"
            )
        if not (math.isfinite(self.consistency_weight) and self.consistency_weight >= 0):
            raise InputError(
                f"planner consistency_weight = {self.consistency_weight}; expected >= 0 (0 disables)"
            )
        if not (math.isfinite(self.tracking_tolerance_m) and self.tracking_tolerance_m >= 0):
            raise InputError(
                f"planner tracking_tolerance_m = {self.tracking_tolerance_m}; expected >= 0"
            )
        if not math.isfinite(self.min_altitude_m):
            raise InputError(f"planner min_altitude_m = {self.min_altitude_m}; expected finite")
        # one floor: the stages that need it take it from here
        if self.view_sphere.min_altitude_m != self.min_altitude_m:
            object.__setattr__(
                self,
                "view_sphere",
                dataclasses.replace(self.view_sphere, min_altitude_m=self.min_altitude_m),
            )
        if self.smoothing.z_min_m != self.min_altitude_m:
            object.__setattr__(
                self, "smoothing", dataclasses.replace(self.smoothing, z_min_m=self.min_altitude_m)
            )

    @property
    def dt_s(self) -> float:
        """Step between knots, H / N seconds."""
        return self.horizon_s / self.n_steps
