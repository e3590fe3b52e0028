"""POST /api/tickets: a short-lived ticket for one URL a browser opens without headers (server.tickets says why).

Not audited: a ticket changes nothing, and every stream's reconnection asks for one; the stream or download it
then opens is where the user shows up."""

from __future__ import annotations

from fastapi import APIRouter, Depends

from server.api_models import TicketRequest
from server.api_responses import INTERNAL_ERROR, INVALID_BODY, UNAUTHENTICATED, TicketDocument
from server.auth import Principal
from server.guard import ApiError, CommandGuard
from server.tickets import TicketError


def build_router(guard: CommandGuard) -> APIRouter:
    router = APIRouter(prefix="/api", tags=["session"], responses={**UNAUTHENTICATED, **INVALID_BODY, **INTERNAL_ERROR})
    authenticated = Depends(guard.principal)

    @router.post("/tickets", response_model=TicketDocument)
    def issue_ticket(body: TicketRequest, principal: Principal = authenticated) -> dict:
        """A ticket for one WebSocket stream or result file, good for a minute, to send as ?ticket= on that path
        (the long-lived token stays in the Authorization header and out of URLs)."""
        try:
            issued = guard.tickets.issue(principal, body.path)
        except TicketError as error:
            raise ApiError(422, "not_a_ticket_path", str(error), field="path") from None
        return {
            "ticket": issued.ticket,
            "path": issued.path,
            "expires_at": issued.expires_at,
            "ttl_s": guard.tickets.ttl_s,
        }

    return router
