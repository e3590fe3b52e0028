"""The control lease: at most one user controls the instrument at a time.

Taken and released explicitly, and visible to every client (the lease is part of the session document and its
changes are broadcast on /ws/state). A user holding it may send instrument commands; everyone else is refused with
the holder's name. A surgeon may take the lease over from another holder (force), for when the holder has gone
(a crashed harness, a tablet out of battery); the take-over is audited like every command.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

from server.auth import Principal, Role


@dataclass(frozen=True)
class LeaseState:
    holder: str | None
    role: Role | None
    since_s: float | None  # Unix time the holder took it

    def as_dict(self) -> dict:
        return {"holder": self.holder, "role": None if self.role is None else self.role.value, "since_s": self.since_s}

    def describe(self) -> str:
        if self.holder is None:
            return "nobody holds the control lease"
        held = time.strftime("%H:%M:%S", time.localtime(self.since_s or 0.0))
        return f"the control lease is held by {self.holder} ({self.role.value if self.role else '?'}) since {held}"


class LeaseRefused(Exception):
    """A lease operation not allowed; status is the HTTP status (403 role, 409 held by someone else)."""

    def __init__(self, status: int, error: str, reason: str) -> None:
        super().__init__(reason)
        self.status = status
        self.error = error
        self.reason = reason


class ControlLease:
    """Thread-safe; listeners are called (outside the lock) with the new state after every change."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._state = LeaseState(None, None, None)
        self._listeners: list[Callable[[LeaseState], None]] = []

    @property
    def state(self) -> LeaseState:
        return self._state

    def held_by(self, principal: Principal) -> bool:
        return self._state.holder == principal.name

    def on_change(self, listener: Callable[[LeaseState], None]) -> None:
        self._listeners.append(listener)

    def take(self, principal: Principal, force: bool = False) -> LeaseState:
        if not principal.may_control:
            raise LeaseRefused(
                403,
                "forbidden_role",
                f"{principal.role.value} {principal.name!r} is read-only and cannot take the control lease",
            )
        with self._lock:
            current = self._state
            if current.holder == principal.name:
                return current
            if current.holder is not None and not force:
                raise LeaseRefused(
                    409,
                    "lease_held",
                    f"{current.describe()}; they must release it first"
                    + (" (or take it over with force)" if principal.role is Role.surgeon else ""),
                )
            if current.holder is not None and principal.role is not Role.surgeon:
                raise LeaseRefused(
                    403, "forbidden_role", f"only a surgeon may take over the lease; {current.describe()}"
                )
            self._state = LeaseState(principal.name, principal.role, time.time())
            new = self._state
        self._notify(new)
        return new

    def release(self, principal: Principal) -> LeaseState:
        with self._lock:
            current = self._state
            if current.holder is None:
                return current
            if current.holder != principal.name:
                raise LeaseRefused(409, "lease_held", f"{current.describe()}: only the holder can release it")
            self._state = LeaseState(None, None, None)
            new = self._state
        self._notify(new)
        return new

    def _notify(self, state: LeaseState) -> None:
        for listener in self._listeners:
            listener(state)
