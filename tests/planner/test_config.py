"""PlannerConfig: paper defaults, loading the [planner] TOML table, errors."""

from __future__ import annotations

import dataclasses
import math
import sys

import pytest

from darhp.planner.config import PlannerConfig
from darhp.planner.errors import InputError
from darhp.planner.prediction import PredictionParams
from darhp.util.config import ConfigError, from_mapping

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib


def test_defaults_fly_the_paper_setup():
    c = PlannerConfig()
    # lambda is metres of travel per step for the worst-to-best view (the range cost, issue 11),
    # not the paper's 20 on 1 / (1 + R)
    assert (c.horizon_s, c.n_steps, c.lambda_detect) == (4.0, 4, 4.0)
    assert c.detectability.cost == "range"
    assert c.dt_s == 1.0
    assert c.view_sphere.size == 8 and c.view_sphere.r_d_m == 5.0
    assert c.smoothing.order == 5
    assert c.render.hfov_deg == 120.0
    assert isinstance(c.prediction, PredictionParams)


def test_r_max_admits_one_azimuth_step_with_the_actor_walking_but_not_two():
    # the justification written in PlannerConfig's docstring, checked on the real defaults
    c = PlannerConfig()
    vs = c.view_sphere
    ring_m = vs.r_d_m * math.cos(math.radians(vs.elevations_deg[0]))
    step = 2 * math.pi / vs.n_azimuth
    one = 2 * ring_m * math.sin(step / 2)
    two = 2 * ring_m * math.sin(step)
    actor_step_m = 1.3 * c.dt_s
    assert one + actor_step_m <= c.r_max_m
    assert two - actor_step_m > c.r_max_m


def test_every_float_threshold_name_carries_a_unit():
    units = ("_s", "_m", "_m_s", "_m_s2", "_deg", "_deg_s", "_px", "_fraction", "_factor")
    unitless_ok = {
        "lambda_detect",
        "epsilon",
        "w_max",
        "rho",
        "splat_scale",
        "lod_factor",
        "outlier_mad_factor",
        "qp_eps_abs",
        "samples_per_s",
        "variance_floor",
        "slack_weight",  # weights and solver tolerances are dimensionless here
        "consistency_weight",  # metres of cost per metre of offset
        "size_exponent",  # an exponent
        "max_limit_excess",
    }  # compared with speed (m/s) and acceleration (m/s^2) excesses alike
    top = PlannerConfig()
    for block in [
        top,
        *(
            getattr(top, f.name)
            for f in dataclasses.fields(top)
            if dataclasses.is_dataclass(getattr(top, f.name))
        ),
    ]:
        for f in dataclasses.fields(block):
            if f.type in ("float", "float | None") and f.name not in unitless_ok:
                assert f.name.endswith(units), f"{type(block).__name__}.{f.name} has no unit suffix"


TOML = """
[planner]
horizon_s = 6
n_steps = 6
lambda_detect = 0.0
r_max_m = 4.5
replan_error_threshold_m = 1.5

[planner.prediction]
window_s = 0.8
fit_vertical = false

[planner.view_sphere]
n_azimuth = 12
elevations_deg = [15, 35]

[planner.smoothing]
rho = 500.0
v_max_m_s = 5.0

[planner.render]
width_px = 80
height_px = 60

[planner.yaw]
yaw_rate_max_deg_s = 60
"""


def test_load_from_toml():
    data = tomllib.loads(TOML)
    c = from_mapping(PlannerConfig, data["planner"], where="planner")
    assert (c.horizon_s, c.n_steps, c.dt_s) == (6.0, 6, 1.0)
    assert isinstance(c.horizon_s, float)  # TOML integer accepted for a float field
    assert c.lambda_detect == 0.0 and c.r_max_m == 4.5 and c.replan_error_threshold_m == 1.5
    assert c.prediction.window_s == 0.8 and c.prediction.fit_vertical is False
    assert c.view_sphere.elevations_deg == (15.0, 35.0) and c.view_sphere.size == 24
    assert c.smoothing.rho == 500.0 and c.smoothing.v_max_m_s == 5.0
    assert c.smoothing.order == 5  # untouched keys keep their defaults
    assert (c.render.width_px, c.render.height_px) == (80, 60)
    assert c.yaw.yaw_rate_max_deg_s == 60.0
    assert from_mapping(PlannerConfig, {}) == PlannerConfig()


def test_unknown_key_is_an_error_naming_it():
    with pytest.raises(ConfigError, match=r"unknown key\(s\) \['horizon'\] in \[planner\]"):
        from_mapping(
            PlannerConfig, tomllib.loads("[planner]\nhorizon = 4")["planner"], where="planner"
        )
    with pytest.raises(ConfigError, match=r"\['windows_s'\] in \[planner.prediction\]"):
        from_mapping(PlannerConfig, {"prediction": {"windows_s": 1.0}}, where="planner")


def test_wrong_types_and_values():
    with pytest.raises(ConfigError, match="n_steps must be an integer"):
        from_mapping(PlannerConfig, {"n_steps": 4.5})
    with pytest.raises(ConfigError, match="must be a table"):
        from_mapping(PlannerConfig, {"smoothing": 3})
    with pytest.raises(ConfigError, match=r"\[PlannerConfig\] .*horizon_s"):
        from_mapping(PlannerConfig, {"horizon_s": -4.0})
    with pytest.raises(InputError, match="lambda_detect"):
        PlannerConfig(lambda_detect=-1.0)
    with pytest.raises(InputError, match="r_max_relax_factor"):
        PlannerConfig(r_max_relax_factor=0.5)


def test_config_is_frozen():
    c = PlannerConfig()
    with pytest.raises(dataclasses.FrozenInstanceError):
        c.horizon_s = 3.0  # type: ignore[misc]


def test_one_altitude_floor_sets_every_stage_and_is_the_only_key():
    c = PlannerConfig()
    assert c.min_altitude_m == c.view_sphere.min_altitude_m == c.smoothing.z_min_m == 1.5
    c = from_mapping(PlannerConfig, {"min_altitude_m": 2.5}, where="planner")
    assert c.view_sphere.min_altitude_m == c.smoothing.z_min_m == 2.5
    # a floor given to a stage loses to the planner's (one source), so stage and plan agree
    from darhp.planner.smoothing import SmoothingParams

    c = PlannerConfig(smoothing=SmoothingParams(z_min_m=0.0), min_altitude_m=2.0)
    assert c.smoothing.z_min_m == 2.0
    for table, key in (("view_sphere", "min_altitude_m"), ("smoothing", "z_min_m")):
        with pytest.raises(ConfigError, match=f"{key} is set from planner.min_altitude_m"):
            from_mapping(PlannerConfig, {table: {key: 1.0}}, where="planner")
    with pytest.raises(InputError, match="min_altitude_m"):
        PlannerConfig(min_altitude_m=math.inf)
