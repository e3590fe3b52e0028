"""The server's rules for commands: who is asking, whether their role and the lease allow it, and the audit
record of every command with who sent it, when, and what became of it.

Every mutating endpoint goes through CommandGuard.run(): authentication (401), role (403), lease (403), then the
action, whose engine Decision becomes 200 or 409 with the engine's reason. Whatever the outcome (accepted, refused,
forbidden, invalid, unauthenticated, error) one audit row is written, so a refused command is as visible as an
accepted one. Errors have one shape: {"detail": {"error": code, "reason": sentence, ...}}.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import Any

from fastapi import Request
from fastapi.responses import JSONResponse

from engine.instrument_state import Decision
from server.auth import LOCAL_PRINCIPAL, Principal, bearer_token
from server.runtime import ServerRuntime

log = logging.getLogger(__name__)

_OUTCOMES = {401: "unauthenticated", 403: "forbidden", 404: "not_found", 409: "refused", 422: "invalid"}


class ApiError(Exception):
    """An error response: status, a short code and a sentence saying why (plus any extra fields)."""

    def __init__(self, status: int, error: str, reason: str, **extra: Any) -> None:
        super().__init__(reason)
        self.status = status
        self.error = error
        self.reason = reason
        self.extra = extra

    def response(self) -> JSONResponse:
        headers = {"WWW-Authenticate": "Bearer"} if self.status == 401 else None
        return JSONResponse(
            {"detail": {"error": self.error, "reason": self.reason, **self.extra}},
            status_code=self.status,
            headers=headers,
        )


def refused_unless_accepted(decision: Decision) -> None:
    """An engine refusal as 409 with the engine's reason and the state it was refused in."""
    if not decision.accepted:
        raise ApiError(409, "refused", decision.reason or "refused", state=decision.to_state.value)


def command_name(request: Request) -> str:
    """How the audit log names a command: its path under /api (instrument/power_on, scans, laser/fire, estop)."""
    return request.url.path.removeprefix("/api/")


def source_of(principal: Principal) -> str:
    """How the engine's event log names a command's sender."""
    return f"{principal.name} ({principal.role.value})"


class CommandGuard:
    """Authentication, authorisation and audit for one runtime's endpoints."""

    def __init__(self, runtime: ServerRuntime) -> None:
        self.runtime = runtime

    # ------------------------------------------------------------------------------------------ authentication

    def authenticate(self, authorization: str | None, query_token: str | None) -> Principal | None:
        tokens = self.runtime.tokens
        if not tokens.configured:
            return LOCAL_PRINCIPAL
        return tokens.authenticate(bearer_token(authorization, query_token))

    def principal(self, request: Request) -> Principal:
        """FastAPI dependency: the request's user, or 401 (audited when the request would have changed something)."""
        principal = self.authenticate(request.headers.get("authorization"), request.query_params.get("token"))
        if principal is not None:
            return principal
        has_token = bearer_token(request.headers.get("authorization"), request.query_params.get("token"))
        reason = "unknown token" if has_token else "a bearer token is required (Authorization: Bearer <token>)"
        error = ApiError(401, "unauthenticated", reason)
        if request.method != "GET":
            self.audit(None, command_name(request), None, error.status, reason)
        raise error

    # --------------------------------------------------------------------------------------------------- audit

    def audit(
        self,
        principal: Principal | None,
        command: str,
        body: Any,
        status: int,
        reason: str | None,
        scan_id: int | None = None,
    ) -> None:
        runtime = self.runtime
        outcome = "accepted" if status < 300 else _OUTCOMES.get(status, "error")
        runtime.store.add_audit(
            runtime.session_id,
            None if principal is None else principal.name,
            None if principal is None else principal.role.value,
            command,
            body,
            outcome,
            reason,
            status,
            scan_id if scan_id is not None else runtime.current_scan_id(),
        )

    # ------------------------------------------------------------------------------------------------ commands

    def check(self, principal: Principal, *, needs_lease: bool, needs_fire: bool) -> None:
        if not principal.may_control:
            raise ApiError(403, "forbidden_role", f"{principal.role.value} {principal.name!r} is read-only")
        if needs_fire and not principal.can_fire:
            raise ApiError(
                403,
                "forbidden_fire",
                f"{principal.role.value} {principal.name!r} may not fire the laser"
                " (an automation token needs may_fire: endoscan token add NAME "
                "--role automation --may-fire)",
            )
        lease = self.runtime.lease
        if needs_lease and not lease.held_by(principal):
            state = lease.state
            held = "nobody holds it" if state.holder is None else state.describe()
            raise ApiError(403, "no_lease", f"take the control lease first ({held})", lease=state.as_dict())

    def run(
        self,
        request: Request,
        principal: Principal,
        body: Any,
        action: Callable[[], Decision | dict],
        *,
        needs_lease: bool = True,
        needs_fire: bool = False,
        needs_control: bool = True,
    ) -> dict:
        """Check, act, audit. action returns the engine's Decision (200 or 409) or a response dict."""
        command = command_name(request)
        try:
            if needs_control:
                self.check(principal, needs_lease=needs_lease, needs_fire=needs_fire)
            result = action()
            if isinstance(result, Decision):
                refused_unless_accepted(result)
                result = {"accepted": True, "state": self.runtime.engine.state.state_snapshot().as_dict()}
        except ApiError as error:
            self.audit(principal, command, body, error.status, error.reason)
            raise
        except Exception as error:
            log.exception("command %s failed", command)
            self.audit(principal, command, body, 500, f"{type(error).__name__}: {error}")
            raise ApiError(500, "internal_error", f"{command} failed: {type(error).__name__}: {error}") from None
        self.audit(principal, command, body, 200, None, scan_id=result.get("scan_id"))
        return result
