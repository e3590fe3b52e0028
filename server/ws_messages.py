"""The WebSocket messages, both ways, as models: what /ws/state, /ws/telemetry and /ws/images carry (built in
server.ws and server.streams, binary headers in server.messages) and what a client may send.

They are added to the OpenAPI schema's components (server.app), so that the web console's generated types cover
the streams as well as the REST API. Outgoing messages are built as dicts on the hot path and not validated one by
one; the stream tests validate what arrives against these models.
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

from engine.instrument_state import InstrumentState
from server.api_responses import EventDocument, LaserStatus, Lease, Pair, SessionDocument, StateDocument


class ClientMessage(BaseModel):
    model_config = ConfigDict(extra="forbid")


class SubscribeMessage(ClientMessage):
    """Sets the client's own decimation (any subset of the fields); answered with SubscribedMessage."""

    type: Literal["subscribe"]
    frame_hz: float | None = Field(None, ge=0, le=120, description="live frames per second (0: none)")
    tiles: bool | None = Field(None, description="mosaic tiles on /ws/images")
    telemetry_hz: float | None = Field(None, gt=0, le=1000, description="telemetry samples per second")


class PingMessage(ClientMessage):
    """Answered with PongMessage."""

    type: Literal["ping"]


# ---------------------------------------------------------------------------------------------- server -> client


class HelloMessage(BaseModel):
    """The first message of /ws/state."""

    type: Literal["hello"]
    session: SessionDocument
    state: StateDocument
    lease: Lease


class StateMessage(BaseModel):
    """/ws/state: the state document, after events and at least once a second."""

    type: Literal["state"]
    state: StateDocument


class LeaseMessage(BaseModel):
    """/ws/state: the control lease changed."""

    type: Literal["lease"]
    lease: Lease


class StreamedEvent(EventDocument):
    wall_time: float = Field(description="Unix time")


class EventMessage(BaseModel):
    """/ws/state: one event of the engine's log, as it happens."""

    type: Literal["event"]
    event: StreamedEvent


class DroppedMessage(BaseModel):
    """What this client was not sent since the last message (it was too slow); lost messages on /ws/state mean
    events to fetch from GET /api/events."""

    type: Literal["dropped"]
    count: int
    messages: int
    frames: int | None = Field(None, description="live frames replaced by newer ones (images)")
    tiles: int | None = Field(None, description="mosaic tiles replaced by newer versions (images)")


class LoopCounters(BaseModel):
    ticks_run: int
    ticks_missed: int


class TelemetryMessage(BaseModel):
    """/ws/telemetry: one sample of the engine's telemetry (60 Hz, or the client's telemetry_hz). Positions in the
    drive frame, um; estimated_um is the registration's estimate of the tip mapped into the drive frame."""

    type: Literal["telemetry"]
    t_s: float = Field(description="engine clock")
    state: InstrumentState
    desired: InstrumentState
    planned_um: Pair
    commanded_um: Pair
    measured_um: Pair
    estimated_um: Pair | None
    servo_error_um: Pair
    servo_correction_um: Pair
    registration_quality: float | None
    registration_accepted: bool | None
    position_um: Pair | None = Field(
        description="the fused estimate of the probe on the tissue (kinematics and camera), None outside a scan"
    )
    position_source: Literal["vision", "fused", "kinematics"] | None = Field(
        description="what the estimate rests on: the camera, both, or the kinematics alone (fallback)"
    )
    position_sigma_um: float | None = Field(description="the estimate's 1-sigma per axis")
    frame_rate_hz: float
    loop: LoopCounters
    scan_id: int | None
    laser: LaserStatus


class SubscribedMessage(BaseModel):
    """The answer to a subscribe: the decimation now in force."""

    type: Literal["subscribed"]
    frame_hz: float
    tiles: bool
    telemetry_hz: float | None = Field(description="None: every sample")


class PongMessage(BaseModel):
    type: Literal["pong"]


class ErrorMessage(BaseModel):
    """A message the server did not understand (the stream goes on), or a refused connection (then closed: 4401 no
    valid credentials, 4400 a token in the URL, 4429 locked out)."""

    type: Literal["error"]
    reason: str
    error: str | None = Field(
        None, description="before the close: unauthenticated, token_in_url, ticket_not_here or too_many_failures"
    )


# --------------------------------------------------------------------- binary messages' JSON headers (/ws/images)


class FrameHeader(BaseModel):
    """A live probe frame (JPEG after the header). Times on the engine's clock."""

    kind: Literal["frame"]
    seq: int
    t_acq_s: float
    t_server_s: float = Field(description="when the server took the frame")
    width: int
    height: int


class TileHeader(BaseModel):
    """A changed mosaic tile (JPEG after the header). Times on the engine's clock."""

    kind: Literal["tile"]
    scan_id: int
    tx: int
    ty: int
    tile_px: int
    um_per_px: float
    origin_um: Pair = Field(description="the mosaic's origin (tile 0, 0), mosaic frame")
    tile_origin_um: Pair
    t_acq_s: float | None = Field(description="acquisition of the newest frame the tile shows")
    t_acq_first_s: float | None = Field(description="of the oldest frame inserted since the previous batch")
    t_server_s: float | None = Field(description="when the server took the newest frame's mosaic update")


class MosaicResetHeader(BaseModel):
    """A new scan's mosaic: tiles of the previous one are obsolete."""

    kind: Literal["mosaic_reset"]
    scan_id: int
    tile_px: int
    um_per_px: float


STREAM_MESSAGES: tuple[type[BaseModel], ...] = (
    SubscribeMessage,
    PingMessage,
    HelloMessage,
    StateMessage,
    LeaseMessage,
    EventMessage,
    DroppedMessage,
    TelemetryMessage,
    SubscribedMessage,
    PongMessage,
    ErrorMessage,
    FrameHeader,
    TileHeader,
    MosaicResetHeader,
)
"""Every WebSocket message model, for the OpenAPI schema's components."""
