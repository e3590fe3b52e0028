"""The console server's security against a real `endoscan serve` (tests/server_harness.py): tokens only in the
Authorization header, short-lived tickets for the streams and downloads, and the laser's pulse naming who fired."""

from __future__ import annotations

import json
import sqlite3
import subprocess
import sys
import time

import httpx
import pytest
from websockets.exceptions import ConnectionClosedError
from websockets.sync.client import connect

from endoscan.openapi_types import openapi_schema
from server.auth import Principal, Role, TokenStore
from server.settings import DataDir
from server.tickets import TicketError, TicketSigner
from server_harness import (
    ENGINE_FAILURES,
    REPO_ROOT,
    SMALL_SPIRAL,
    bring_to_ready,
    command,
    scan_completed,
    server_calibration_dir,
    state,
    token_server,
    wait_for,
)

__all__ = ["server_calibration_dir", "token_server"]

PATH_PARAMETERS = {"scan_id": "1"}


def _get_routes() -> list[str]:
    """Every GET path of the REST API, its parameters filled in."""
    paths = []
    for path, operations in openapi_schema()["paths"].items():
        if path.startswith("/api/") and "get" in operations:
            for name, value in PATH_PARAMETERS.items():
                path = path.replace("{" + name + "}", value)
            paths.append(path)
    return paths


def _stored_bytes(data_dir) -> bytes:
    """The database as it is on disk, its write-ahead log included."""
    return b"".join(path.read_bytes() for path in data_dir.glob("endoscan.sqlite3*"))


def test_a_token_in_a_rest_url_is_refused_saying_to_use_the_header_and_is_never_written(token_server):
    token = token_server.tokens["alice"]
    routes = _get_routes()
    assert len(routes) >= 10 and "/api/scans/1/mosaic.png" in routes
    with httpx.Client(base_url=token_server.url, timeout=30) as plain, token_server.client("alice") as alice:
        for path in routes:
            response = plain.get(path, params={"token": token})
            assert response.status_code == 400, (path, response.text)
            detail = response.json()["detail"]
            assert detail["error"] == "token_in_url" and "Authorization header" in detail["reason"], detail
        # Refused even beside a good header, and before the command: the lease is not taken.
        taken = alice.post("/api/lease/take", params={"token": token})
        assert taken.status_code == 400
        assert alice.get("/api/session").json()["lease"]["holder"] is None
        audit = alice.get("/api/audit").json()
    refused = [row for row in audit if row["command"] == "lease/take" and row["outcome"] == "bad_request"]
    assert refused and "Authorization header" in refused[-1]["reason"]
    time.sleep(0.5)  # the database writer commits within milliseconds
    assert token.encode() not in _stored_bytes(token_server.data_dir)
    assert token not in token_server.log_path.read_text(encoding="utf-8", errors="replace")


def test_a_ticket_opens_only_its_own_download_and_only_where_tickets_are_taken(token_server):
    with token_server.client("eve") as eve, token_server.client("alice") as alice:
        scan_id = scan_completed(alice, SMALL_SPIRAL)["scan_id"]
        alice.post("/api/lease/release")
        path = f"/api/scans/{scan_id}/summary.json"
        issued = eve.post("/api/tickets", json={"path": path}).json()
        assert issued["path"] == path and issued["ttl_s"] == 60
        assert 55 < issued["expires_at"] - time.time() <= 60
        ticket = issued["ticket"]
        assert token_server.tokens["eve"] not in ticket
        not_a_ticket_path = eve.post("/api/tickets", json={"path": "/api/state"})
        assert not_a_ticket_path.status_code == 422 and not_a_ticket_path.json()["detail"]["field"] == "path"
    with httpx.Client(base_url=token_server.url, timeout=30) as browser:
        downloaded = browser.get(path, params={"ticket": ticket})
        assert downloaded.status_code == 200 and downloaded.json()["scan_id"] == scan_id
        other_file = browser.get(f"/api/scans/{scan_id}/events.jsonl", params={"ticket": ticket})
        assert other_file.status_code == 401 and f"the ticket is for {path}" in other_file.json()["detail"]["reason"]
        rest = browser.get("/api/state", params={"ticket": ticket})
        assert rest.status_code == 400 and rest.json()["detail"]["error"] == "ticket_not_here"
        forged = browser.get(path, params={"ticket": ticket[:-4] + "AAAA"})
        assert forged.status_code == 401 and "not a ticket of this server" in forged.json()["detail"]["reason"]


def test_a_stream_ticket_opens_its_stream_only(token_server):
    ticket = token_server.ticket("/ws/state", "eve")
    base = f"ws://127.0.0.1:{token_server.port}"
    with connect(f"{base}/ws/state?ticket={ticket}") as websocket:
        assert json.loads(websocket.recv(timeout=10))["type"] == "hello"
    with connect(f"{base}/ws/state", additional_headers=token_server.headers("eve")) as websocket:
        assert json.loads(websocket.recv(timeout=10))["type"] == "hello"  # a client that can set headers
    with connect(f"{base}/ws/images?ticket={ticket}") as websocket:
        refusal = json.loads(websocket.recv(timeout=10))
        assert refusal["error"] == "unauthenticated" and "/ws/state" in refusal["reason"]
        with pytest.raises(ConnectionClosedError):
            websocket.recv(timeout=10)
        assert websocket.close_code == 4401


def test_a_ticket_dies_with_its_users_token(token_server):
    tokens = TokenStore(DataDir(token_server.data_dir).tokens)
    token = tokens.add("temp", "observer")
    try:
        with httpx.Client(base_url=token_server.url, headers={"Authorization": f"Bearer {token}"}) as temp:
            ticket = temp.post("/api/tickets", json={"path": "/ws/telemetry"}).json()["ticket"]
    finally:
        tokens.remove("temp")
    with connect(f"ws://127.0.0.1:{token_server.port}/ws/telemetry?ticket={ticket}") as websocket:
        refusal = json.loads(websocket.recv(timeout=10))
        assert "'temp' no longer has that token" in refusal["reason"]


def test_tickets_expire_and_name_their_user():
    now = [1000.0]
    signer = TicketSigner(ttl_s=60.0, clock=lambda: now[0])
    alice = Principal("alice", Role.surgeon, False)
    issued = signer.issue(alice, "/ws/state")
    assert issued.expires_at == 1060.0
    now[0] = 1059.9
    assert signer.verify(issued.ticket, "/ws/state") == alice
    now[0] = 1060.1
    with pytest.raises(TicketError, match="expired"):
        signer.verify(issued.ticket, "/ws/state")
    with pytest.raises(TicketError, match="not a ticket of this server"):
        TicketSigner(clock=lambda: 1000.0).verify(issued.ticket, "/ws/state")  # another process's secret
    with pytest.raises(TicketError, match="a ticket names"):
        signer.issue(alice, "/api/state")


def _aim_arm_and_fire(client: httpx.Client) -> bool:
    """Scan, aim at the mosaic's origin, arm once the aim has settled, fire; False when the live engine faulted or
    its interlock ended the arming on the way (recorded in ENGINE_FAILURES; a loaded machine does that)."""
    scan_id = scan_completed(client, SMALL_SPIRAL)["scan_id"]
    command(client, "/api/laser/target", {"x_um": 0.0, "y_um": 0.0, "scan_id": scan_id})
    if client.post("/api/laser/move").status_code != 200:
        return False
    wait_for(client, lambda s: s["state"]["current"] != "moving_to_target", 30.0, "move to target")
    deadline = time.monotonic() + 20.0
    while client.post("/api/laser/arm").status_code != 200:  # the interlock waits for the aim to settle
        laser = state(client)["laser"]
        if time.monotonic() > deadline or "fault" in (laser.get("arm_refusal") or ""):
            ENGINE_FAILURES.append(f"arming: {laser.get('arm_refusal')}")
            return False
        time.sleep(0.2)
    if client.post("/api/laser/fire").status_code != 200:
        ENGINE_FAILURES.append(f"fire refused: {state(client)['state']}")
        return False
    wait_for(client, lambda s: s["state"]["current"] != "firing", 10.0, "the pulse")
    return True


def test_the_laser_pulse_and_the_fire_commands_audit_row_name_who_fired(token_server):
    with token_server.client("robo") as robo:
        started_at = time.time()
        fired = any(_aim_arm_and_fire(robo) for _ in range(4))
        pulses = [e for e in robo.get("/api/events").json() if e["code"] == "laser.pulse"]
        audit = robo.get("/api/audit", params={"user": "robo", "since_s": started_at}).json()
        bring_to_ready(robo)
        robo.post("/api/lease/release")
    assert fired, ENGINE_FAILURES[-4:]
    assert pulses and pulses[-1]["details"]["fired_by"] == "robo (automation)"
    fire = [row for row in audit if row["command"] == "laser/fire" and row["outcome"] == "accepted"]
    assert fire and fire[-1]["user"] == "robo" and fire[-1]["role"] == "automation"


def _audit_verify(data_dir) -> subprocess.CompletedProcess:
    command_line = [sys.executable, "-m", "endoscan.cli", "audit", "verify", "--data-dir", str(data_dir)]
    return subprocess.run(command_line, cwd=REPO_ROOT, capture_output=True, text=True, timeout=60)


def test_a_row_edited_in_the_running_servers_database_is_named_by_audit_verify(token_server):
    with token_server.client("alice") as alice:
        command(alice, "/api/lease/take")
        command(alice, "/api/lease/release")
    time.sleep(0.5)  # committed within milliseconds
    intact = _audit_verify(token_server.data_dir)
    assert intact.returncode == 0 and "audit chain intact" in intact.stdout, intact.stdout + intact.stderr
    database = DataDir(token_server.data_dir).database
    connection = sqlite3.connect(database)
    try:
        row_id, outcome, user = connection.execute(
            "SELECT id, outcome, user FROM audit ORDER BY id LIMIT 1 OFFSET 1"
        ).fetchone()
        connection.execute("UPDATE audit SET outcome='accepted', user='mallory' WHERE id=?", (row_id,))
        connection.commit()
        broken = _audit_verify(token_server.data_dir)
        assert broken.returncode == 1, broken.stdout + broken.stderr
        assert f"row {row_id} was edited" in broken.stdout, broken.stdout
    finally:
        connection.execute("UPDATE audit SET outcome=?, user=? WHERE id=?", (outcome, user, row_id))
        connection.commit()
        connection.close()
    assert _audit_verify(token_server.data_dir).returncode == 0  # restored, the chain holds again
