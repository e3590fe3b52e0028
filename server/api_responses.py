"""What the console server sends: the REST API's responses and errors, and the WebSocket messages.

One model per document, field for field as the handlers, the engine and the streaming hub build them (units in the
names, as everywhere), so that the OpenAPI schema shows every field and the web console's types are generated from
it (endoscan.openapi_types writes web/js/api_types.d.ts). A REST response is validated against its model on the way
out: a field a model does not declare is not sent. The WebSocket messages are not validated per message (60 Hz
telemetry to every client); tests validate samples of them against these models instead.
"""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, Field

from engine.events import EventKind
from engine.instrument_state import Command, InstrumentState
from engine.scan_record import ScanStatus
from engine.trajectory import ScanPlan
from server.auth import Role

Pair = tuple[float, float]
"""A point or vector (x, y) in um."""


class Document(BaseModel):
    """A response document. Not strict about extra fields on input: the model decides what is sent."""


# ---------------------------------------------------------------------------------------------- session and lease


class Lease(Document):
    """Who holds the control lease (all None: nobody)."""

    holder: str | None
    role: Role | None
    since_s: float | None = Field(description="Unix time the holder took it")


class User(Document):
    name: str
    role: Role


class SessionDocument(Document):
    """GET /api/session, and the hello of /ws/state."""

    auth: Literal["token", "none"] = Field(
        description="none: no tokens configured, every client is the surgeon 'local' (loopback only)"
    )
    user: User
    lease: Lease
    holds_lease: bool
    can_control: bool
    can_fire: bool
    session_id: int = Field(description="the server session (a new one at every start)")


# -------------------------------------------------------------------------------------------- the instrument state


class MachineState(Document):
    """The state machine's current and desired state and the commands the current state allows."""

    current: InstrumentState
    desired: InstrumentState
    since_s: float = Field(description="engine clock")
    fault_cause: str | None
    valid_commands: list[Command]


class SimState(Document):
    """The simulated operator's actions as last set through /api/sim/*."""

    probe_lifted: bool
    stage_moving: bool


class Devices(Document):
    motors: str = Field(description="the configured backend of each device")
    daq: str
    camera: str
    laser: str
    simulated: bool = Field(description="some device is simulated: /api/sim/* are available")
    sim: SimState
    probe: str = Field(description="key of the probe in use")


class CalibrationStatus(Document):
    background: bool = Field(description="a darkfield background is installed")
    phi: bool = Field(description="the image-to-drive rotation is calibrated")
    phi_deg: float | None


class LoopTiming(Document):
    """The 1 kHz control loop's timing (engine.control_timing.LoopTimingStats.snapshot); percentiles None before
    the first tick."""

    period_us: float
    ticks_run: int
    ticks_missed: int
    window_ticks: int
    lateness_p50_us: float | None
    lateness_p99_us: float | None
    lateness_max_us: float | None
    lateness_max_total_us: float | None
    duration_p50_us: float | None
    duration_p99_us: float | None
    duration_max_us: float | None


class Timing(LoopTiming):
    scheduler: str = Field(description="how the 1 kHz loop is scheduled, and where")
    frames_seen: int
    frame_rate_hz: float | None
    frame_to_correction_p50_ms: float | None
    frame_to_correction_p95_ms: float | None


class LaserStatus(Document):
    """The laser interlock (engine.laser_interlock.LaserInterlock.snapshot); arm_refusal None when arming would
    succeed. Positions in the mosaic frame, um."""

    armed: bool
    remaining_arm_s: float | None
    arm_timeout_s: float
    arm_refusal: str | None
    target_um: Pair | None
    aim_um: Pair | None
    measured_tip_um: Pair | None
    distance_um: float | None
    settle_tolerance_um: float
    settled_for_s: float | None
    settle_time_s: float
    position_age_s: float | None
    hardware_enable_ok: bool
    scanning: bool
    moving: bool
    latched_by: str | None
    pulses_permitted: int


class LaserTargetStatus(Document):
    """The laser target as placed (engine.telemetry.LaserTargetStatus): the console shows it again after a reload."""

    target_um: Pair = Field(description="mosaic frame, um")
    scan_id: int | None = Field(description="the scan whose mosaic the target was placed on")


class Overlap(Document):
    frame_to_frame: float = Field(description="shared area of two consecutive frames' fields of view (fraction)")
    turn_to_turn: float | None = Field(
        description="(FoV - pitch) / FoV between neighbouring turns or lines (negative: a gap); None for a linear scan"
    )


class PlanFigures(Document):
    """What a plan will do, before it runs (engine.trajectory.PlanFigures)."""

    pattern: str
    points: int
    length_um: float
    duration_s: float
    area_mm2: float
    overlap: Overlap
    pitch_um: float | None
    fov_um: float
    speed_um_s: float


class ScanSummary(Document):
    """A scan as the engine keeps it (engine.scan_record.ScanRecord.summary)."""

    scan_id: int
    status: ScanStatus
    plan: ScanPlan
    figures: PlanFigures
    frames: int
    rejected_frames: int
    duration_s: float | None
    mosaic_coverage_mm2: float
    tracked_visually_fraction: float | None = Field(
        description="fraction of the frames whose position estimate came from the camera (not the kinematics alone)"
    )
    tracked_visually_time_fraction: float | None = Field(description="the same as a fraction of the scan's time")
    frame_rate_hz: float | None = Field(None, description="camera frames the scan received per second of its time")
    slowest_speed_factor: float = Field(
        1.0, description="the lowest fraction of its planned speed the scan was slowed to for want of frames"
    )


class Clock(Document):
    now_s: float = Field(description="engine clock")
    epoch_perf_s: float = Field(description="the engine clock's origin on time.perf_counter")
    wall_time: float = Field(description="Unix time")


class Storage(Document):
    data_dir: str
    database_write_failures: int


class StateDocument(Document):
    """GET /api/state, and the state messages of /ws/state."""

    session_id: int
    state: MachineState
    devices: Devices
    calibration: CalibrationStatus
    timing: Timing
    laser: LaserStatus
    laser_target: LaserTargetStatus | None = Field(description="the laser target the engine holds (None: none placed)")
    scan: ScanSummary | None = Field(description="the current or latest scan of this session")
    lease: Lease
    clock: Clock
    storage: Storage


class CommandAccepted(Document):
    """An instrument command the engine accepted, and the state it left the machine in."""

    accepted: Literal[True]
    state: MachineState


class TicketDocument(Document):
    """POST /api/tickets: a ticket for one URL a browser opens without headers (a stream or a download)."""

    ticket: str = Field(description="send as ?ticket= on the path it names")
    path: str
    expires_at: float = Field(description="Unix time; the ticket is refused after it")
    ttl_s: float


class ViewerAddress(Document):
    url: str = Field(description="where the 3D view (display only) is served")


# ------------------------------------------------------------------------------------------------ plans and scans


class PlanDocument(Document):
    """POST /api/plans: the validated plan, its estimate and its outline (drive frame, um)."""

    plan_id: str
    plan: ScanPlan
    estimate: PlanFigures
    outline_um: list[Pair]


class ScanStarted(Document):
    accepted: Literal[True]
    scan_id: int
    plan_id: str
    status: ScanStatus
    estimate: PlanFigures
    state: MachineState


class StoredScanSummary(Document):
    """summary.json of a scan, as the database keeps it: the engine's summary with the session and wall-clock
    times (Unix s), the control loop's timing once final. A scan interrupted before its first snapshot has only
    scan_id, status, partial and ended_at."""

    scan_id: int
    status: ScanStatus
    partial: bool
    ended_at: float | None
    plan: ScanPlan | None = None
    figures: PlanFigures | None = None
    frames: int | None = None
    rejected_frames: int | None = None
    duration_s: float | None = None
    mosaic_coverage_mm2: float | None = None
    tracked_visually_fraction: float | None = None
    tracked_visually_time_fraction: float | None = None
    frame_rate_hz: float | None = None
    slowest_speed_factor: float | None = None
    session_id: int | None = None
    started_at: float | None = None
    control_loop: LoopTiming | None = None


class ScanResults(Document):
    """Download addresses of the scan's result files that exist now."""

    mosaic_png: str | None = Field(None, alias="mosaic.png")
    mosaic_ome_tif: str | None = Field(None, alias="mosaic.ome.tif")
    trajectory_csv: str | None = Field(None, alias="trajectory.csv")
    events_jsonl: str | None = Field(None, alias="events.jsonl")
    summary_json: str | None = Field(None, alias="summary.json")


class ScanDocument(Document):
    """A scan as the API lists it: the database row, refreshed from the engine while it runs in this session.
    Times are Unix s."""

    scan_id: int
    session_id: int
    status: ScanStatus
    created_at: float
    started_at: float | None
    ended_at: float | None
    plan: ScanPlan
    figures: PlanFigures
    frames: int | None
    rejected_frames: int | None
    duration_s: float | None
    coverage_mm2: float | None
    tracked_visually_fraction: float | None = Field(
        None, description="fraction of the frames whose position came from the camera (summary of the scan)"
    )
    tracked_visually_time_fraction: float | None = Field(None, description="the same as a fraction of its time")
    frame_rate_hz: float | None = Field(None, description="camera frames received per second of the scan's time")
    slowest_speed_factor: float | None = Field(
        None, description="the lowest fraction of its planned speed the scan was slowed to for want of frames"
    )
    partial: bool = Field(description="the files are a snapshot (running, or interrupted)")
    results: ScanResults


class ScanDetail(ScanDocument):
    summary: StoredScanSummary | None


# ------------------------------------------------------------------------------------------------------------ logs


class EventDocument(Document):
    """One event of the engine's log (engine.events.Event.as_dict)."""

    seq: int = Field(description="order within the server session")
    t_s: float = Field(description="engine clock")
    kind: EventKind
    code: str = Field(
        description="what happened, for programs (e.g. laser.pulse; empty for an event recorded "
        "before events had codes); message is for people"
    )
    message: str
    details: dict[str, Any]


class StoredEvent(EventDocument):
    """GET /api/events: an event with its session, wall-clock time (Unix s) and scan."""

    session_id: int
    wall_time: float
    scan_id: int | None


class AuditRow(Document):
    """One command sent to the server and what became of it."""

    id: int = Field(description="the row's place in the audit chain")
    hash: str | None = Field(description="SHA-256 chaining the row to the one before (endoscan audit verify)")
    time: float = Field(description="Unix time")
    session_id: int
    user: str | None = Field(description="None: no valid token")
    role: Role | None
    command: str = Field(description="the path under /api: instrument/power_on, scans, laser/fire, estop, ...")
    body: Any = Field(description="the request body as received (JSON), if any")
    outcome: Literal[
        "accepted",
        "refused",
        "forbidden",
        "invalid",
        "unauthenticated",
        "not_found",
        "error",
        "bad_request",
        "rate_limited",
    ] = Field(description="rate_limited: a lockout after too many failed authentications from one address")
    reason: str | None
    status: int = Field(description="the HTTP status answered")
    scan_id: int | None


# ---------------------------------------------------------------------------------------------------------- errors


class ErrorDetail(Document):
    """Why a request was refused: a short code for programs, a sentence for people, and what it depends on."""

    error: str = Field(
        description="e.g. unauthenticated, token_in_url, ticket_not_here, too_many_failures, forbidden_role, "
        "forbidden_fire, no_lease, lease_held, refused, invalid_plan, unknown_plan, unknown_scan, no_result, "
        "not_simulated, not_a_ticket_path"
    )
    reason: str
    lease: Lease | None = Field(None, description="lease refusals: the lease as it is")
    state: InstrumentState | None = Field(
        None, description="engine refusals (409 refused): the state it was refused in"
    )
    field: str | None = Field(None, description="422 invalid_plan: the plan field at fault")
    retry_after_s: int | None = Field(None, description="429 too_many_failures: as the Retry-After header")


class ErrorResponse(Document):
    detail: ErrorDetail


class ValidationIssue(Document):
    """One problem with a request's body or parameters (FastAPI's validation error)."""

    type: str
    loc: list[str | int] = Field(description="where: body, query or path, then the field names")
    msg: str
    input: Any = None
    ctx: dict[str, Any] | None = None


class InvalidRequest(Document):
    """422: a body or parameter of the wrong type or form (a list of issues), or a plan beyond the instrument's
    limits (invalid_plan, naming the field)."""

    detail: ErrorDetail | list[ValidationIssue]


RouteResponses = dict[int | str, dict[str, Any]]
"""FastAPI's responses= of a route: status -> the model and description of its body."""


def _error(description: str, model: type[BaseModel] = ErrorResponse) -> dict[str, Any]:
    return {"model": model, "description": description}


UNAUTHENTICATED: RouteResponses = {
    400: _error("a token in the URL (token_in_url), or a ticket where none is taken (ticket_not_here)"),
    401: _error("no valid bearer token (unauthenticated)"),
    429: _error("too many failed authentications from this address (too_many_failures; Retry-After)"),
}
NOT_FOUND: RouteResponses = {404: _error("no such plan, scan, result file or 3D view")}
INVALID_PARAMETERS: RouteResponses = {
    422: _error("a path or query parameter of the wrong type or out of range", InvalidRequest)
}
INVALID_BODY: RouteResponses = {422: _error("the body is invalid", InvalidRequest)}
INTERNAL_ERROR: RouteResponses = {500: _error("the command failed inside the server (internal_error)")}
LEASE_HELD: RouteResponses = {409: _error("the control lease is held by someone else (lease_held)")}
COMMAND_ERRORS: RouteResponses = {
    **UNAUTHENTICATED,
    403: _error("the role may not do this (forbidden_role, forbidden_fire), or the lease is not held (no_lease)"),
    409: _error(
        "refused: by the engine in its current state (refused, with the state), the lease held by "
        "someone else (lease_held), or not possible here (not_simulated, not_latest_scan)"
    ),
    **INVALID_BODY,
    **INTERNAL_ERROR,
}
"""The refusals an instrument command can meet (FastAPI's responses=)."""
