"""The DAQ drivers: channel configuration, the setpoint clamp and the missing-driver error (the simulated DAQ's
laser trigger is tested in tests/test_laser_trigger.py, on the simulated hardware's process)."""

from __future__ import annotations

import importlib.util
import math

import pytest
from pydantic import ValidationError

from drivers.daq.config import DaqConfig
from drivers.daq.nidaq import (
    DRIVER_MISSING_MESSAGE,
    PACKAGE_MISSING_MESSAGE,
    DaqUnavailableError,
    NiAnalogOut,
    NiDigitalIn,
)
from drivers.daq.nidaq_laser import NiPulseTrigger
from drivers.daq.setpoint_limits import limit_setpoints_v, output_limit_v
from engine.config import ActuatorConfig

# This machine has no NI driver: with the nidaqmx package absent the package is missing, with it present the driver.
EXPECTED_UNAVAILABLE = (
    DRIVER_MISSING_MESSAGE if importlib.util.find_spec("nidaqmx") is not None else PACKAGE_MISSING_MESSAGE
)


def _field_error(**fields: object) -> str:
    with pytest.raises(ValidationError) as excinfo:
        DaqConfig(**fields)
    return str(excinfo.value)


def test_default_channels_are_the_wired_pcie_6321() -> None:
    config = DaqConfig()
    assert (config.motor1_ao, config.motor2_ao) == ("Dev1/ao0", "Dev1/ao1")
    # The laser's pulse is timed by counter 0, whose output terminal (PFI12) is wired to the laser's trigger.
    assert (config.laser_counter, config.laser_trigger_terminal) == ("Dev1/ctr0", "/Dev1/PFI12")
    assert config.laser_enable_line == "Dev1/port0/line1"


@pytest.mark.parametrize(
    ("field", "bad_value"),
    [
        ("motor1_ao", "Dev1/ai0"),
        ("motor2_ao", "ao1"),
        ("laser_counter", "Dev1/port0/line0"),
        ("laser_trigger_terminal", "Dev1/PFI12"),
        ("laser_enable_line", "Dev1/line1"),
    ],
)
def test_malformed_channel_names_the_field(field: str, bad_value: str) -> None:
    message = _field_error(**{field: bad_value})
    assert field in message
    assert bad_value in message


def test_one_channel_for_both_motors_is_refused_naming_both() -> None:
    message = _field_error(motor1_ao="Dev1/ao0", motor2_ao="Dev1/ao0")
    assert "motor1_ao and motor2_ao" in message


def test_unknown_key_and_bad_timeout_name_the_key() -> None:
    assert "motor3_ao" in _field_error(motor3_ao="Dev1/ao2")
    assert "io_timeout_s" in _field_error(io_timeout_s=0.0)


def test_output_limit_is_the_clamp_within_the_controller_span() -> None:
    assert output_limit_v(ActuatorConfig()) == 10.0
    assert output_limit_v(ActuatorConfig(v_limit_v=4.5)) == 4.5
    assert output_limit_v(ActuatorConfig(voltage_range_v=10.0, v_limit_v=8.0)) == 5.0


def test_setpoints_are_clamped_per_channel() -> None:
    assert limit_setpoints_v(12.0, -3.25, 10.0) == (10.0, -3.25)
    assert limit_setpoints_v(-0.5, -11.0, 10.0) == (-0.5, -10.0)


@pytest.mark.parametrize("bad_v", [math.nan, math.inf, -math.inf])
def test_non_finite_setpoint_is_refused(bad_v: float) -> None:
    with pytest.raises(ValueError, match="non-finite voltage"):
        limit_setpoints_v(1.0, bad_v, 10.0)


@pytest.mark.parametrize(
    "open_device",
    [
        lambda: NiAnalogOut(DaqConfig(), ActuatorConfig()),
        lambda: NiDigitalIn("Dev1/port0/line1", True, 0.01),
        lambda: NiPulseTrigger(DaqConfig(), pulse_s=0.04, watchdog_s=0.1),
    ],
    ids=["analog_out", "digital_in", "laser_trigger"],
)
def test_missing_ni_daqmx_is_one_clear_line(open_device) -> None:
    with pytest.raises(DaqUnavailableError) as excinfo:
        open_device()
    message = str(excinfo.value)
    assert message == EXPECTED_UNAVAILABLE
    assert "\n" not in message
