"""Failed authentications counted per client address: too many in a window and that address is locked out.

Tokens are 256 random bits, so guessing one is hopeless at any rate; the limit is there so that a client hammering
the server with bad credentials (a misconfigured harness, a scanner on the ward network) is told to stop, cannot
fill the audit log, and shows up in it once, as a lockout. While an address is locked out every request from it that
needs authentication is answered 429 with Retry-After, without its credentials being checked (so a lockout tells
nothing about a guess). Only failures count: a client with a good token never meets the limit, and no request is
delayed, so good clients are not slowed. The address is the TCP peer (uvicorn runs without proxy headers, so a
client cannot claim another address in X-Forwarded-For).
"""

from __future__ import annotations

import math
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

_ADDRESSES_KEPT = 10_000
"""Past this many addresses with failures on record, those whose failures are all outside the window are forgotten."""


@dataclass(frozen=True)
class AuthLimits:
    """failures_max failed authentications from one address within window_s lock it out for lockout_s."""

    failures_max: int = 10
    window_s: float = 60.0
    lockout_s: float = 60.0

    def __post_init__(self) -> None:
        if self.failures_max < 1 or not (self.window_s > 0 and self.lockout_s > 0):
            raise ValueError("authentication limits: failures_max >= 1, window_s > 0 and lockout_s > 0")


@dataclass(frozen=True)
class Lockout:
    """A lockout that a failure has just started: the audit log and the server log record it."""

    address: str
    failures: int
    window_s: float
    lockout_s: float

    def describe(self) -> str:
        return (
            f"{self.failures} failed authentications from {self.address} within {self.window_s:g} s: "
            f"locked out for {self.lockout_s:g} s"
        )


class AuthFailureLimiter:
    """Thread-safe (the REST handlers run on a thread pool). clock: monotonic seconds (replaceable in tests)."""

    def __init__(self, limits: AuthLimits, clock: Callable[[], float] = time.monotonic) -> None:
        self.limits = limits
        self._clock = clock
        self._lock = threading.Lock()
        self._failures: dict[str, deque[float]] = {}
        self._locked_until: dict[str, float] = {}

    def retry_after_s(self, address: str) -> int | None:
        """Whole seconds until the address may try again (for Retry-After), or None when it is not locked out."""
        with self._lock:
            until = self._locked_until.get(address)
            if until is None:
                return None
            left_s = until - self._clock()
            if left_s <= 0:
                del self._locked_until[address]
                return None
            return max(1, math.ceil(left_s))

    def record_failure(self, address: str) -> Lockout | None:
        """Count one failed authentication; the Lockout when this failure starts one."""
        limits = self.limits
        now = self._clock()
        with self._lock:
            if len(self._failures) >= _ADDRESSES_KEPT:
                self._forget_stale_locked(now)
            failures = self._failures.setdefault(address, deque(maxlen=limits.failures_max))
            failures.append(now)
            if len(failures) < limits.failures_max or now - failures[0] > limits.window_s:
                return None
            self._locked_until[address] = now + limits.lockout_s
            count = len(failures)
            del self._failures[address]
            return Lockout(address, count, limits.window_s, limits.lockout_s)

    def _forget_stale_locked(self, now: float) -> None:
        for address in [a for a, times in self._failures.items() if now - times[-1] > self.limits.window_s]:
            del self._failures[address]
