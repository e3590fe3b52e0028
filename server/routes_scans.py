"""Scan plans (validated and dry-run), scans (start, pause, resume, stop, abort; list, fetch) and their results."""

from __future__ import annotations

import re
from enum import Enum
from pathlib import Path

import numpy as np
from fastapi import APIRouter, Depends, Query, Request
from fastapi.responses import Response

from engine.scan_record import ScanRecord
from engine.trajectory import (
    Pattern,
    PlanError,
    WorkspaceViolation,
    build_trajectory,
    check_workspace,
    parse_plan,
    plan_figures,
)
from server.api_models import PlanRequest, StartScanById
from server.api_responses import (
    COMMAND_ERRORS,
    INTERNAL_ERROR,
    INVALID_BODY,
    INVALID_PARAMETERS,
    NOT_FOUND,
    UNAUTHENTICATED,
    CommandAccepted,
    PlanDocument,
    ScanDetail,
    ScanDocument,
    ScanStarted,
    StoredScanSummary,
)
from server.auth import Principal
from server.guard import ApiError, CommandGuard, refused_unless_accepted, source_of
from server.query_params import ScanIdPath
from server.results import RESULT_FILES
from server.runtime import ServerRuntime, StoredPlan

OUTLINE_POINTS = 400
_MEDIA_TYPES = {
    "mosaic.png": "image/png",
    "mosaic.ome.tif": "image/tiff",
    "trajectory.csv": "text/csv",
    "events.jsonl": "application/x-ndjson",
    "summary.json": "application/json",
}
_FILE_SCHEMA = {"type": "string", "format": "binary"}
_PLAN_FIELD = re.compile(r"^([a-z_]+): ")
# The size field that grows a pattern along each drive axis: what to shrink when a plan leaves the workspace.
_SIZE_FIELDS = {
    Pattern.SPIRAL: ("diameter_um", "diameter_um"),
    Pattern.RASTER: ("width_um", "height_um"),
    Pattern.LINEAR: ("length_um", "length_um"),
}


class ScanAction(str, Enum):
    pause = "pause"
    resume = "resume"
    stop = "stop"
    abort = "abort"


def _plan_field(error: PlanError, pattern: Pattern) -> str:
    if isinstance(error, WorkspaceViolation):
        return _SIZE_FIELDS[pattern][0 if "|x|" in str(error) else 1]
    match = _PLAN_FIELD.match(str(error))
    field = match.group(1) if match else "plan"
    return "centre_um" if field in ("centre_x_um", "centre_y_um") else field


def validate_plan(runtime: ServerRuntime, request: PlanRequest) -> StoredPlan:
    """The plan checked as the engine will check it, with its figures and outline; 422 invalid_plan otherwise."""
    try:
        plan = parse_plan(request.plan_fields())
        trajectory = build_trajectory(plan, runtime.config)
        check_workspace(trajectory, runtime.config.workspace)
    except PlanError as error:
        raise ApiError(422, "invalid_plan", str(error), field=_plan_field(error, request.pattern)) from None
    figures = plan_figures(trajectory, runtime.config.active_probe).to_dict()
    xy = trajectory.xy_um
    indices = np.unique(np.linspace(0, len(xy) - 1, min(len(xy), OUTLINE_POINTS)).round().astype(int))
    outline = [[round(float(x), 2), round(float(y), 2)] for x, y in xy[indices]]
    return runtime.plans.add(plan, figures, outline)


def plan_document(stored: StoredPlan) -> dict:
    return {
        "plan_id": stored.plan_id,
        "plan": stored.plan.model_dump(mode="json"),
        "estimate": stored.figures,
        "outline_um": stored.outline_um,
    }


def scan_document(runtime: ServerRuntime, row: dict, live: ScanRecord | None) -> dict:
    """A scan as the API shows it: the database row, refreshed from the engine while it is in this session."""
    if live is not None:
        summary = runtime.archiver.summary(live, partial=not live.finished)
        status = live.status.value
    else:
        summary = row["summary"] or {}
        status = row["status"]
    directory = Path(row["results_dir"])
    if live is not None:
        available = {"events.jsonl", "summary.json"}
        if live.mosaic is not None and live.mosaic.bounds_um() is not None:
            available |= {"mosaic.png", "mosaic.ome.tif"}
        if live.samples:
            available.add("trajectory.csv")
    else:
        available = {name for name in RESULT_FILES if (directory / name).is_file()}
    base = f"/api/scans/{row['scan_id']}"
    return {
        "scan_id": row["scan_id"],
        "session_id": row["session_id"],
        "status": status,
        "created_at": row["created_at"],
        "started_at": summary.get("started_at") or row["started_at"],
        "ended_at": summary.get("ended_at") or row["ended_at"],
        "plan": row["plan"],
        "figures": row["figures"],
        "frames": summary.get("frames"),
        "rejected_frames": summary.get("rejected_frames"),
        "duration_s": summary.get("duration_s"),
        "coverage_mm2": summary.get("mosaic_coverage_mm2"),
        "tracked_visually_fraction": summary.get("tracked_visually_fraction"),
        "tracked_visually_time_fraction": summary.get("tracked_visually_time_fraction"),
        "frame_rate_hz": summary.get("frame_rate_hz"),
        "slowest_speed_factor": summary.get("slowest_speed_factor"),
        "partial": (not live.finished) if live is not None else not row["final"],
        "results": {name: f"{base}/{name}" for name in RESULT_FILES if name in available},
    }


def build_router(guard: CommandGuard) -> APIRouter:
    runtime = guard.runtime
    router = APIRouter(prefix="/api", tags=["scans"])
    authenticated = Depends(guard.principal)

    @router.post("/plans", response_model=PlanDocument, responses={**UNAUTHENTICATED, **INVALID_BODY, **INTERNAL_ERROR})
    def create_plan(request: Request, body: PlanRequest, principal: Principal = authenticated) -> dict:
        """Validate and dry-run a plan: its estimate (duration, area, overlaps) and outline; nothing moves.
        An invalid plan is 422 invalid_plan naming the field and the limit (leaving the workspace included).
        Any user may plan (observers included): nothing moves."""
        return guard.run(
            request,
            principal,
            body.model_dump(mode="json"),
            lambda: plan_document(validate_plan(runtime, body)),
            needs_control=False,
        )

    @router.post("/scans", response_model=ScanStarted, responses={**COMMAND_ERRORS, **NOT_FOUND})
    def start_scan(request: Request, body: StartScanById | PlanRequest, principal: Principal = authenticated) -> dict:
        """Start a scan from a plan_id, or from a plan given in full; 409 with the engine's reason when the
        instrument's state does not allow it."""

        def act() -> dict:
            if isinstance(body, StartScanById):
                stored = runtime.plans.get(body.plan_id)
                if stored is None:
                    raise ApiError(404, "unknown_plan", f"no plan {body.plan_id!r} (make one with POST /api/plans)")
            else:
                stored = validate_plan(runtime, body)
            decision, record = runtime.engine.start_scan(stored.plan, source=source_of(principal))
            refused_unless_accepted(decision)
            if record is None:  # the engine returns no record only with a refusal
                raise RuntimeError("the engine accepted the scan but returned no record of it")
            runtime.archiver.track(record)
            return {
                "accepted": True,
                "scan_id": record.scan_id,
                "plan_id": stored.plan_id,
                "status": record.status.value,
                "estimate": stored.figures,
                "state": runtime.engine.state.state_snapshot().as_dict(),
            }

        return guard.run(request, principal, body.model_dump(mode="json"), act)

    @router.post("/scans/current/{action}", response_model=CommandAccepted, responses=COMMAND_ERRORS)
    def scan_action(request: Request, action: ScanAction, principal: Principal = authenticated) -> dict:
        """pause, resume, stop (ends it, kept as stopped) or abort (ends it at once, kept as aborted)."""
        engine = runtime.engine
        method = {
            ScanAction.pause: engine.pause,
            ScanAction.resume: engine.resume,
            ScanAction.stop: engine.stop_scan,
            ScanAction.abort: engine.abort_scan,
        }[action]
        return guard.run(request, principal, None, lambda: method(source=source_of(principal)))

    @router.get(
        "/scans",
        response_model=list[ScanDocument],
        response_model_exclude_unset=True,
        responses={**UNAUTHENTICATED, **INVALID_PARAMETERS},
    )
    def list_scans(
        principal: Principal = authenticated, limit: int = Query(200, ge=1, le=10_000, description="newest first")
    ) -> list[dict]:
        """Every scan, newest first, of this session and the earlier ones (ids are kept across restarts)."""
        return [
            scan_document(runtime, row, runtime.archiver.live_record(row["scan_id"]))
            for row in runtime.store.scans(limit=limit)
        ]

    def row_of(scan_id: int) -> dict:
        row = runtime.store.scan(scan_id)
        if row is None:
            raise ApiError(404, "unknown_scan", f"no scan {scan_id}")
        return row

    @router.get(
        "/scans/{scan_id}",
        response_model=ScanDetail,
        response_model_exclude_unset=True,
        responses={**UNAUTHENTICATED, **NOT_FOUND, **INVALID_PARAMETERS},
    )
    def get_scan(scan_id: ScanIdPath, principal: Principal = authenticated) -> dict:
        row = row_of(scan_id)
        document = scan_document(runtime, row, runtime.archiver.live_record(scan_id))
        document["summary"] = row["summary"]
        return document

    def result_file(scan_id: int, name: str) -> Response:
        row = row_of(scan_id)
        directory = runtime.archiver.current_files(scan_id) or Path(row["results_dir"])
        try:
            content = (directory / name).read_bytes()
        except FileNotFoundError:
            what = {
                "mosaic.png": "a mosaic (no frame was inserted)",
                "mosaic.ome.tif": "a mosaic (no frame was inserted)",
                "trajectory.csv": "a trajectory (it never began scanning)",
            }.get(name, name)
            raise ApiError(404, "no_result", f"scan {scan_id} has no {what}") from None
        return Response(
            content,
            media_type=_MEDIA_TYPES[name],
            headers={"Content-Disposition": f'attachment; filename="scan-{scan_id:06d}-{name}"'},
        )

    def add_result_route(name: str) -> None:
        def download(scan_id: ScanIdPath, principal: Principal = authenticated) -> Response:
            return result_file(scan_id, name)

        download.__doc__ = f"The scan's {name} (while it runs: as it is now)."
        media_type = _MEDIA_TYPES[name]
        # summary.json is the scan's StoredScanSummary (in the schema's components through ScanDetail).
        schema = (
            {"$ref": f"#/components/schemas/{StoredScanSummary.__name__}"} if name == "summary.json" else _FILE_SCHEMA
        )
        ok = {"description": f"the file ({media_type})", "content": {media_type: {"schema": schema}}}
        router.add_api_route(
            f"/scans/{{scan_id}}/{name}",
            download,
            methods=["GET"],
            response_class=Response,
            name=f"download_{name.replace('.', '_')}",
            responses={200: ok, **UNAUTHENTICATED, **NOT_FOUND, **INVALID_PARAMETERS},
        )

    for result_name in RESULT_FILES:
        add_result_route(result_name)

    return router
