"""Which NI-DAQmx physical channel is wired to what: the [daq] section of the configuration file."""

from __future__ import annotations

from pydantic import Field, model_validator

from engine.config import Strict

# NI-DAQmx physical-channel syntax, checked here so that a typo stops start-up with the key named instead of
# surfacing as a driver error when the first device opens.
_NI_DEVICE = r"[A-Za-z][A-Za-z0-9_-]*"
_NI_AO_CHANNEL = rf"^{_NI_DEVICE}/ao[0-9]+$"
_NI_DIGITAL_LINE = rf"^{_NI_DEVICE}/port[0-9]+/line[0-9]+$"
_NI_COUNTER = rf"^{_NI_DEVICE}/ctr[0-9]+$"
_NI_PFI_TERMINAL = rf"^/{_NI_DEVICE}/PFI[0-9]+$"


class DaqConfig(Strict):
    """The DAQ's channel wiring (defaults: the instrument's PCIe-6321 as Dev1)."""

    motor1_ao: str = Field("Dev1/ao0", pattern=_NI_AO_CHANNEL, description="analog set value of motor controller 1")
    motor2_ao: str = Field("Dev1/ao1", pattern=_NI_AO_CHANNEL, description="analog set value of motor controller 2")
    laser_counter: str = Field(
        "Dev1/ctr0", pattern=_NI_COUNTER, description="the counter that times the laser's pulse in hardware"
    )
    laser_trigger_terminal: str = Field(
        "/Dev1/PFI12",
        pattern=_NI_PFI_TERMINAL,
        description="the counter's output terminal, wired to the laser's trigger input (high = emit)",
    )
    laser_enable_line: str = Field(
        "Dev1/port0/line1",
        pattern=_NI_DIGITAL_LINE,
        description="digital input from the laser's hardware enable (interlock)",
    )
    laser_enable_active_high: bool = Field(True, description="False when the enable input is wired active-low")
    io_timeout_s: float = Field(
        0.01, gt=0, le=10, description="longest an on-demand write or read may block before it is an error"
    )

    @model_validator(mode="after")
    def _distinct_channels(self) -> DaqConfig:
        if self.motor1_ao == self.motor2_ao:
            raise ValueError(f"motor1_ao and motor2_ao are both {self.motor1_ao!r}: each motor needs its own channel")
        return self
