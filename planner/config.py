"""Planner parameters (frozen dataclasses) and a pure mapping -> dataclass loader.

Defaults fly the paper's setup: H = 4 s, N = 4, 8 viewpoints, K = 5, r_d = 5 m, lambda = 4 m on the range cost (the paper: 20 on 1/(1+R)).
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from collections.abc import Mapping
from typing import Any, TypeVar

T = TypeVar("T")


class ConfigError(ValueError):
    """A configuration table has an unknown key or a value of the wrong type."""


def from_mapping(cls: type[T], data: Mapping[str, Any], *, where: str = "") -> T:
    """Build the frozen dataclass ``cls`` from a (TOML) mapping, recursively.

    Unknown keys raise ``ConfigError`` naming the key; missing keys take defaults; lists
    become tuples; ints are accepted for float fields.
    """
    if not dataclasses.is_dataclass(cls):
        raise TypeError(f"{cls} is not a dataclass")
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(set(data) - names)
    if unknown:
        raise ConfigError(f"unknown key(s) {unknown} in [{where or cls.__name__}]; known: {sorted(names)}")
    kwargs: dict[str, Any] = {}
    for name, value in data.items():
        kwargs[name] = _coerce(hints[name], value, f"{where}.{name}" if where else name)
    try:
        return cls(**kwargs)
    except ConfigError:
        raise
    except ValueError as exc:  # a dataclass's own range check (e.g. an InputError): name the table
        raise ConfigError(f"[{where or cls.__name__}] {exc}") from exc


def _coerce(tp: Any, value: Any, where: str) -> Any:
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if value is None:
            return None
        return _coerce(args[0], value, where)
    if isinstance(tp, type) and dataclasses.is_dataclass(tp):
        if not isinstance(value, Mapping):
            raise ConfigError(f"[{where}] must be a table")
        return from_mapping(tp, value, where=where)
    if origin is tuple:
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{where} must be a list, got {value!r}")
        targs = typing.get_args(tp)
        inner = targs[0] if targs else Any
        return tuple(_coerce(inner, v, where) for v in value)
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{where} must be a number, got {value!r}")
        return float(value)
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where} must be an integer, got {value!r}")
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where} must be true or false, got {value!r}")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where} must be a string, got {value!r}")
        return value
    return value


# ---------------------------------------------------------------------------------------
# The planner's configuration tree ([planner] in the TOML file). Imported here, after the
# loader, so that the modules defining the parameter blocks never import this one.
# ---------------------------------------------------------------------------------------
from dataclasses import dataclass, field  # noqa: E402

from .detectability import DetectabilityParams  # noqa: E402
from .errors import InputError  # noqa: E402
from .prediction import PredictionParams  # noqa: E402
from .render import RenderParams  # noqa: E402
from .safety import SafetyParams  # noqa: E402
from .smoothing import SmoothingParams  # noqa: E402
from .viewsphere import ViewSphereParams  # noqa: E402
from .yaw import YawParams  # noqa: E402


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
        is nothing to check. 1.0 m keeps viewpoints at ``view_sphere.min_altitude_m`` (1.5 m)
        clear of flat ground at z = 0.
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
    clearance_voxel_m: float = 0.25
    line_of_sight_radius_m: float = 0.2
    score_all_viewpoints: bool = False
    catch_up_speed_m_s: float = 4.0
    catch_up_half_width_m: float = 15.0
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
            raise InputError(f"planner r_max_relax_factor = {self.r_max_relax_factor}; expected >= 1")
        if not (math.isfinite(self.clearance_m) and self.clearance_m >= 0):
            raise InputError(f"planner clearance_m = {self.clearance_m}; expected >= 0 (0 disables)")
        if not (math.isfinite(self.tracking_tolerance_m) and self.tracking_tolerance_m >= 0):
            raise InputError(f"planner tracking_tolerance_m = {self.tracking_tolerance_m}; expected >= 0")

    @property
    def dt_s(self) -> float:
        """Step between knots, H / N seconds."""
        return self.horizon_s / self.n_steps
