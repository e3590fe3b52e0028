"""The server's rules for commands: who is asking, whether their role and the lease allow it, and the audit
record of every command with who sent it, when, and what became of it.

Every mutating endpoint goes through CommandGuard.run(): authentication (401), role (403), lease (403), then the
action, whose engine Decision becomes 200 or 409 with the engine's reason. Authentication (identify()) takes the
token from the Authorization header only: a ?token= in any URL is refused (400), and ?ticket= (server.tickets) only
on the streams and downloads it is made for; bad credentials are counted per client address (server.auth_limits)
and too many answered 429. Whatever the outcome (accepted, refused,
forbidden, invalid, unauthenticated, error) one audit row is written, so a refused command is as visible as an
accepted one. Errors have one shape: {"detail": {"error": code, "reason": sentence, ...}}.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

from fastapi import Request
from fastapi.responses import JSONResponse
from starlette.requests import HTTPConnection

from engine.instrument_state import Decision
from server.auth import LOCAL_PRINCIPAL, Principal, bearer_token
from server.auth_limits import AuthFailureLimiter
from server.runtime import ServerRuntime
from server.tickets import TicketError, TicketSigner, ticket_path

log = logging.getLogger(__name__)

_OUTCOMES = {
    400: "bad_request",
    401: "unauthenticated",
    403: "forbidden",
    404: "not_found",
    409: "refused",
    422: "invalid",
    429: "rate_limited",
}
TOKEN_IN_URL_REASON = (
    "a token in the URL is refused (URLs are kept in proxy logs and browser history): send it in the "
    "Authorization header (Authorization: Bearer <token>); WebSocket streams and downloads take a short-lived "
    "ticket from POST /api/tickets as ?ticket="
)


class ApiError(Exception):
    """An error response: status, a short code and a sentence saying why (plus any extra fields)."""

    def __init__(
        self, status: int, error: str, reason: str, headers: Mapping[str, str] | None = None, **extra: Any
    ) -> None:
        super().__init__(reason)
        self.status = status
        self.error = error
        self.reason = reason
        self.headers = dict(headers or {})
        self.extra = extra

    def response(self) -> JSONResponse:
        headers = {"WWW-Authenticate": "Bearer", **self.headers} if self.status == 401 else self.headers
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


@dataclass(frozen=True)
class Credentials:
    """What a request (REST or WebSocket) presents: its Authorization header, its query, its path and its peer."""

    authorization: str | None
    query: Mapping[str, str]
    path: str
    address: str

    @classmethod
    def of(cls, connection: HTTPConnection) -> Credentials:
        client = connection.client
        return cls(
            connection.headers.get("authorization"),
            connection.query_params,
            connection.url.path,
            client.host if client is not None else "unknown",
        )


class CommandGuard:
    """Authentication, authorisation and audit for one runtime's endpoints."""

    def __init__(self, runtime: ServerRuntime) -> None:
        self.runtime = runtime
        self.tickets = TicketSigner()
        self.limiter = AuthFailureLimiter(runtime.settings.auth_limits)

    # ------------------------------------------------------------------------------------------ authentication

    def identify(self, credentials: Credentials) -> Principal:
        """The user presenting these credentials; ApiError 400 (a token in the URL, a ticket where none is taken),
        401 (no or bad credentials, counted against the address) or 429 (the address is locked out)."""
        query = credentials.query
        if "token" in query:
            raise ApiError(400, "token_in_url", TOKEN_IN_URL_REASON)
        ticket = query.get("ticket")
        if ticket is not None and not ticket_path(credentials.path):
            raise ApiError(
                400,
                "ticket_not_here",
                "?ticket= is taken only by the WebSocket streams and the result downloads; "
                "send the token in the Authorization header (Authorization: Bearer <token>)",
            )
        tokens = self.runtime.tokens
        if not tokens.configured:
            return LOCAL_PRINCIPAL
        retry_after_s = self.limiter.retry_after_s(credentials.address)
        if retry_after_s is not None:
            raise ApiError(
                429,
                "too_many_failures",
                f"too many failed authentications from this address: try again in {retry_after_s} s",
                headers={"Retry-After": str(retry_after_s)},
                retry_after_s=retry_after_s,
            )
        token = bearer_token(credentials.authorization)
        if token is not None:
            principal = tokens.authenticate(token)
            if principal is None:
                raise self._failure(credentials, "unknown token")
            return principal
        if ticket is not None:
            try:
                principal = self.tickets.verify(ticket, credentials.path)
            except TicketError as error:
                raise self._failure(credentials, f"ticket refused: {error}") from None
            if tokens.principal_named(principal.name) != principal:
                raise self._failure(credentials, f"ticket refused: {principal.name!r} no longer has that token")
            return principal
        raise ApiError(401, "unauthenticated", "a bearer token is required (Authorization: Bearer <token>)")

    def _failure(self, credentials: Credentials, reason: str) -> ApiError:
        """A failed authentication: counted against the address; the lockout it may start is logged and audited."""
        lockout = self.limiter.record_failure(credentials.address)
        if lockout is not None:
            log.warning("authentication: %s", lockout.describe())
            self.audit(None, credentials.path.removeprefix("/api/"), None, 429, lockout.describe())
        return ApiError(401, "unauthenticated", reason)

    def authenticate(self, credentials: Credentials) -> Principal | None:
        """The user, or None; for naming the sender of a request refused for another reason (nothing counted)."""
        tokens = self.runtime.tokens
        if not tokens.configured:
            return LOCAL_PRINCIPAL
        return tokens.authenticate(bearer_token(credentials.authorization))

    def principal(self, request: Request) -> Principal:
        """FastAPI dependency: the request's user, or the refusal (audited when the request would have changed
        something; a locked-out address's requests are not, its lockout is)."""
        try:
            return self.identify(Credentials.of(request))
        except ApiError as error:
            if request.method != "GET" and error.status != 429:
                self.audit(None, command_name(request), None, error.status, error.reason)
            raise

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
