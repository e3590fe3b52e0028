"""The event log and the audit log, queryable by time (Unix seconds), scan and session."""

from __future__ import annotations

from fastapi import APIRouter, Depends, Query

from server.api_responses import INVALID_PARAMETERS, UNAUTHENTICATED, AuditRow, StoredEvent
from server.auth import Principal
from server.guard import CommandGuard
from server.query_params import row_id_query, unix_time_query

_MAX_ROWS = 10_000


def build_router(guard: CommandGuard) -> APIRouter:
    runtime = guard.runtime
    router = APIRouter(prefix="/api", tags=["logs"], responses={**UNAUTHENTICATED, **INVALID_PARAMETERS})
    authenticated = Depends(guard.principal)

    @router.get("/events", response_model=list[StoredEvent], response_model_exclude_unset=True)
    def events(
        principal: Principal = authenticated,
        since_seq: int | None = row_id_query("only events after this seq (of the session)"),
        scan_id: int | None = row_id_query("the events during this scan (any session)"),
        session_id: int | None = row_id_query("default: this session, unless scan_id is given"),
        since_s: float | None = unix_time_query("Unix time, inclusive"),
        until_s: float | None = unix_time_query("Unix time, inclusive"),
        limit: int = Query(1000, ge=1, le=_MAX_ROWS),
    ) -> list[dict]:
        """Events in order: state changes, commands (accepted or refused, with who sent them), faults, laser,
        scans, calibration."""
        if session_id is None and scan_id is None:
            session_id = runtime.session_id
        return runtime.store.events(
            session_id=session_id, since_seq=since_seq, scan_id=scan_id, since_s=since_s, until_s=until_s, limit=limit
        )

    @router.get("/audit", response_model=list[AuditRow])
    def audit(
        principal: Principal = authenticated,
        since_s: float | None = unix_time_query("Unix time, inclusive"),
        until_s: float | None = unix_time_query("Unix time, inclusive"),
        scan_id: int | None = row_id_query("the commands sent during this scan"),
        user: str | None = Query(None, max_length=64, description="the commands of this user"),
        limit: int = Query(1000, ge=1, le=_MAX_ROWS),
    ) -> list[dict]:
        """Every command sent to the server, with who, when, what body, and its outcome (accepted, refused,
        forbidden, invalid, unauthenticated, error) and reason."""
        return runtime.store.audit(since_s=since_s, until_s=until_s, scan_id=scan_id, user=user, limit=limit)

    return router
