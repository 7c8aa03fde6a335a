"""service.px4_params: which PX4 failsafe settings leave the drone without a pilot."""

from __future__ import annotations

import pytest

from darhp.service.px4_params import check_failsafe_params

# PX4 SITL's defaults, read from a real PX4 (main of 2025-08) with MAVSDK
SITL_DEFAULTS = {
    "COM_OBL_RC_ACT": 0,
    "NAV_DLL_ACT": 0,
    "COM_RC_IN_MODE": 1,
    "NAV_RCL_ACT": 2,
    "COM_OF_LOSS_T": 1.0,
}


def test_px4_defaults_warn_that_an_offboard_loss_needs_a_pilot() -> None:
    found = {f.param: f for f in check_failsafe_params(SITL_DEFAULTS)}
    assert found["COM_OBL_RC_ACT"].severity == "warning"
    assert "Position" in found["COM_OBL_RC_ACT"].text and "5 (Hold)" in found["COM_OBL_RC_ACT"].text
    assert found["NAV_DLL_ACT"].severity == "info"
    assert "COM_OF_LOSS_T" not in found


@pytest.mark.parametrize("action", [0, 1, 2])
def test_no_stick_input_at_all_is_an_error(action: int) -> None:
    found = {
        f.param: f
        for f in check_failsafe_params(
            {**SITL_DEFAULTS, "COM_OBL_RC_ACT": action, "COM_RC_IN_MODE": 4}
        )
    }
    assert found["COM_OBL_RC_ACT"].severity == "error"


def test_recommended_companion_values_give_no_warning() -> None:
    ok = {**SITL_DEFAULTS, "COM_OBL_RC_ACT": 5, "NAV_DLL_ACT": 1}
    assert [f for f in check_failsafe_params(ok) if f.severity != "info"] == []
    assert check_failsafe_params({**ok, "COM_OBL_RC_ACT": 4}) == []


def test_terminate_and_long_loss_timeouts_warn_and_missing_params_are_skipped() -> None:
    found = {f.param for f in check_failsafe_params({"COM_OBL_RC_ACT": 6, "COM_OF_LOSS_T": 5.0})}
    assert found == {"COM_OBL_RC_ACT", "COM_OF_LOSS_T"}
    assert check_failsafe_params({}) == []
