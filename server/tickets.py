"""Short-lived signed tickets for the URLs a browser opens without setting headers: the WebSocket streams and the
scans' result downloads.

A browser cannot put an Authorization header on a WebSocket handshake or on a plain link, so those requests used to
carry the long-lived token in the URL, where proxy logs and the browser's history keep it. Instead a client asks
POST /api/tickets (authenticated by its header) for a ticket naming one path; the ticket goes in that one URL as
?ticket= and is good for TICKET_TTL_S. A leaked ticket opens one stream or one file for a minute, not the console.

A ticket is `<payload>.<signature>`, both base64url: the payload is JSON naming the user, role, may_fire, the path
and the expiry (Unix seconds); the signature is HMAC-SHA-256 over the payload with a secret made at random when the
process starts. Nothing is stored: the signature proves the server issued it, and a restart (a new secret) voids
every ticket, which costs a client one more POST when it reconnects.
"""

from __future__ import annotations

import base64
import binascii
import hashlib
import hmac
import json
import re
import secrets
import time
from collections.abc import Callable
from dataclasses import dataclass

from server.auth import Principal, Role
from server.results import RESULT_FILES

TICKET_TTL_S = 60.0
"""How long a ticket is good for: long enough to open the URL it names, short enough that a leaked one is stale."""

WEBSOCKET_PATH = re.compile(r"^/ws/(state|telemetry|images)$")
DOWNLOAD_PATH = re.compile(r"^/api/scans/\d+/(" + "|".join(re.escape(name) for name in RESULT_FILES) + r")$")


def ticket_path(path: str) -> bool:
    """Whether a ticket may name (and be used on) this path: a WebSocket stream or a scan's result file."""
    return bool(WEBSOCKET_PATH.match(path) or DOWNLOAD_PATH.match(path))


class TicketError(ValueError):
    """A ticket that is not good for this request; the message says why (expired, another path, not ours)."""


@dataclass(frozen=True)
class IssuedTicket:
    ticket: str
    path: str
    expires_at: float


def _encode(data: bytes) -> str:
    return base64.urlsafe_b64encode(data).rstrip(b"=").decode("ascii")


def _decode(text: str) -> bytes:
    return base64.urlsafe_b64decode(text + "=" * (-len(text) % 4))


class TicketSigner:
    """Issues and checks tickets with this process's secret. clock: Unix seconds (replaceable in tests)."""

    def __init__(self, ttl_s: float = TICKET_TTL_S, clock: Callable[[], float] = time.time) -> None:
        self.ttl_s = ttl_s
        self._clock = clock
        self._secret = secrets.token_bytes(32)

    def _sign(self, payload: bytes) -> bytes:
        return hmac.new(self._secret, payload, hashlib.sha256).digest()

    def issue(self, principal: Principal, path: str) -> IssuedTicket:
        if not ticket_path(path):
            raise TicketError(
                f"{path!r}: a ticket names a WebSocket stream (/ws/state, /ws/telemetry, /ws/images) or a scan's "
                f"result file (/api/scans/ID/{{{','.join(RESULT_FILES)}}})"
            )
        expires_at = self._clock() + self.ttl_s
        claims = {"u": principal.name, "r": principal.role.value, "f": principal.may_fire, "p": path, "e": expires_at}
        payload = json.dumps(claims, separators=(",", ":"), sort_keys=True).encode("utf-8")
        return IssuedTicket(f"{_encode(payload)}.{_encode(self._sign(payload))}", path, expires_at)

    def verify(self, ticket: str, path: str) -> Principal:
        """The user a ticket was issued to, if it is ours, unexpired and names this path; TicketError otherwise."""
        encoded_payload, dot, encoded_signature = ticket.partition(".")
        try:
            payload, signature = _decode(encoded_payload), _decode(encoded_signature)
        except (binascii.Error, ValueError):
            raise TicketError("not a ticket of this server") from None
        if not dot or not hmac.compare_digest(signature, self._sign(payload)):
            raise TicketError("not a ticket of this server (or of an earlier run of it)")
        claims = json.loads(payload)
        if self._clock() > claims["e"]:
            raise TicketError(f"the ticket expired (they are good for {self.ttl_s:g} s): ask POST /api/tickets again")
        if claims["p"] != path:
            raise TicketError(f"the ticket is for {claims['p']}, not {path}")
        return Principal(claims["u"], Role(claims["r"]), bool(claims["f"]))
