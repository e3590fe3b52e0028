"""The CANopen bus to the motor controllers: the [can] section of the configuration file.

The master (drivers.canopen.faulhaber_master) is configured by it; the simulated bus (drivers.sim.canopen.sim_bus)
takes the same node ids and timing so that the simulated instrument runs the real master as configured.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

from pydantic import Field, field_validator, model_validator

from drivers.canopen.object_dictionary import load_object_dictionary
from engine.config import Strict


class CanConfig(Strict):
    """The CANopen bus to the two Faulhaber motor controllers (initialisation, power, status; setpoints are analog).

    node_ids[0] drives analog channel 1 (x), node_ids[1] channel 2 (y). The status readback rate is rates.can_status_hz.
    Node guarding: a controller is lost after life_time_factor consecutive guard requests without an answer, and a
    controller not guarded for guard_time_ms x life_time_factor stops itself (life guarding): 100 ms x 6 = 600 ms by
    default. A console thread scheduled late on a loaded machine sent guard requests 188 ms apart (issue 13) and,
    with four busy threads in the master's process, up to 351 ms apart (tests/bench/bench_canopen.py): 600 ms keeps
    the controllers' own life guarding clear of that, while a silent controller is caught far sooner by its stale
    readback (stale_periods x 5 ms).
    """

    interface: str = Field("virtual", min_length=1, description="python-can interface: virtual, socketcan, pcan, ...")
    channel: str = Field("endoscan", min_length=1)
    bitrate: int = Field(1_000_000, ge=10_000, le=1_000_000)
    node_ids: tuple[Annotated[int, Field(ge=1, le=127)], Annotated[int, Field(ge=1, le=127)]] = (1, 2)
    guard_time_ms: int = Field(100, ge=1, le=65_535, description="node-guarding period (object 0x100C)")
    life_time_factor: int = Field(6, ge=2, le=255, description="missed guards before loss (object 0x100D)")
    response_timeout_s: float = Field(0.5, gt=0, le=30, description="SDO, FAULHABER command and CiA 402 state change")
    bootup_timeout_s: float = Field(3.0, gt=0, le=60, description="boot-up message after NMT reset communication")
    stale_periods: int = Field(10, ge=2, le=10_000, description="missed status periods before the readback is stale")
    log_file: Path | None = Field(None, description="CAN traffic log, .asc or .blf")
    eds_file: Path | None = Field(
        None, description="the controllers' EDS (e.g. the vendor's); the EDS shipped with endoscan if not given"
    )

    @field_validator("eds_file")
    @classmethod
    def _readable_eds(cls, path: Path | None) -> Path | None:
        """Parsed here, so that a missing or broken EDS stops start-up naming the file, not bring-up later."""
        if path is not None:
            load_object_dictionary(1, path)
        return path

    @model_validator(mode="after")
    def _distinct_nodes(self) -> CanConfig:
        if self.node_ids[0] == self.node_ids[1]:
            raise ValueError("node_ids must be two different node ids")
        return self
