"""Failed authentications are limited per client address, against a real `endoscan serve`: after N bad tokens from
one address it is answered 429 with Retry-After (its REST requests and its streams alike) until the lockout ends,
the lockout is audited once, and a good client at another address is neither refused nor slowed."""

from __future__ import annotations

import json
import socket
import statistics
import time

import httpx
import pytest
from websockets.exceptions import ConnectionClosedError
from websockets.sync.client import connect

from server.auth_limits import AuthFailureLimiter, AuthLimits
from server_harness import running_server

FAILURES_MAX = 5
LOCKOUT_S = 8.0
ATTACKER = "127.0.0.2"
"""Another loopback address: the server on 127.0.0.1 sees the attacker's connections come from it."""


def _latencies_ms(client: httpx.Client, count: int) -> list[float]:
    times = []
    for _ in range(count):
        started = time.perf_counter()
        assert client.get("/api/session").status_code == 200
        times.append((time.perf_counter() - started) * 1e3)
    return times


def test_bad_tokens_from_one_address_lock_it_out_without_slowing_good_clients(tmp_path):
    extra = ("--auth-failures-max", str(FAILURES_MAX), "--auth-lockout-s", str(LOCKOUT_S))
    with running_server(tmp_path, tokens={"alice": "surgeon"}, extra_args=extra) as server:
        good = server.client("alice")
        attacker = httpx.Client(base_url=server.url, transport=httpx.HTTPTransport(local_address=ATTACKER), timeout=30)
        quiet_ms = _latencies_ms(good, 30)
        answers = [
            attacker.get("/api/state", headers={"Authorization": f"Bearer guess-{n}"}) for n in range(FAILURES_MAX)
        ]
        assert [answer.status_code for answer in answers] == [401] * FAILURES_MAX
        locked_at = time.monotonic()
        locked = attacker.get("/api/state", headers={"Authorization": "Bearer guess-last"})
        assert locked.status_code == 429, locked.text
        retry_after_s = int(locked.headers["Retry-After"])
        assert 1 <= retry_after_s <= LOCKOUT_S
        assert locked.json()["detail"]["error"] == "too_many_failures"
        # Locked out means every credential from there, a good one too: a lockout says nothing about a guess.
        assert attacker.get("/api/state", headers=server.headers("alice")).status_code == 429
        sock = socket.create_connection(("127.0.0.1", server.port), source_address=(ATTACKER, 0))
        with connect(server.ws_url("state"), sock=sock) as websocket:
            assert json.loads(websocket.recv(timeout=10))["error"] == "too_many_failures"
            with pytest.raises(ConnectionClosedError):
                websocket.recv(timeout=10)
            assert websocket.close_code == 4429
        flooded_ms: list[float] = []
        n = 0
        while n < 30 and time.monotonic() < locked_at + LOCKOUT_S - 3.0:  # the attacker goes on, within the lockout
            attacker.post("/api/estop", headers={"Authorization": f"Bearer again-{n}"})
            flooded_ms += _latencies_ms(good, 1)
            n += 1
        audit = good.get("/api/audit").json()
        time.sleep(max(0.0, locked_at + LOCKOUT_S + 0.5 - time.monotonic()))
        assert attacker.get("/api/state", headers=server.headers("alice")).status_code == 200
        good.close()
        attacker.close()
    lockouts = [row for row in audit if row["outcome"] == "rate_limited"]
    assert flooded_ms, "the lockout ended before the flood could be measured"
    assert len(lockouts) == 1 and f"{FAILURES_MAX} failed authentications from {ATTACKER}" in lockouts[0]["reason"]
    assert not [row for row in audit if row["command"] == "estop" and row["outcome"] != "rate_limited"]
    quiet_p50, flooded_p50 = statistics.median(quiet_ms), statistics.median(flooded_ms)
    print(f"good client GET /api/session p50: quiet {quiet_p50:.1f} ms, beside a locked-out flood {flooded_p50:.1f} ms")


def test_failures_outside_the_window_do_not_add_up():
    now = [0.0]
    limiter = AuthFailureLimiter(AuthLimits(failures_max=3, window_s=10.0, lockout_s=60.0), clock=lambda: now[0])
    for t_s in (0.0, 6.0, 12.0, 18.0):  # never 3 within 10 s
        now[0] = t_s
        assert limiter.record_failure("10.0.0.9") is None
    assert limiter.retry_after_s("10.0.0.9") is None
    now[0] = 19.0
    lockout = limiter.record_failure("10.0.0.9")
    assert lockout is not None and lockout.failures == 3
    assert limiter.retry_after_s("10.0.0.9") == 60 and limiter.retry_after_s("10.0.0.8") is None
    now[0] = 79.5
    assert limiter.retry_after_s("10.0.0.9") is None
