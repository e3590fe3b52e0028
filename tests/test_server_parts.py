"""The console server's parts on their own: tokens (hashed, re-read when changed), the control lease, a client's
outbox (coalescing and telling what it dropped), binary messages, and the SQLite store (durability across a
"crash", interrupted scans). Real files, a real database; no server process."""

from __future__ import annotations

import asyncio
import json
import sqlite3
import time

import pytest

from server.auth import Principal, Role, TokenError, TokenStore, bearer_token
from server.lease import ControlLease, LeaseRefused
from server.messages import pack, to_json, unpack
from server.store import SCHEMA_VERSION, Store
from server.streams import Outbox

ALICE = Principal("alice", Role.surgeon, may_fire=True)
BOT = Principal("bot", Role.automation, may_fire=False)
EVE = Principal("eve", Role.observer, may_fire=False)


def test_tokens_are_stored_hashed_and_authenticate_their_user(tmp_path):
    store = TokenStore(tmp_path / "tokens.json")
    assert not store.configured
    token = store.add("alice", "surgeon")
    bot_token = store.add("bot", "automation", may_fire=True)
    text = (tmp_path / "tokens.json").read_text()
    assert token not in text and bot_token not in text
    assert store.authenticate(token) == Principal("alice", Role.surgeon, False)
    assert store.authenticate(bot_token).can_fire
    assert store.authenticate("not-a-token") is None and store.authenticate(None) is None
    assert [user["name"] for user in store.users()] == ["alice", "bot"]


def test_a_second_store_on_the_file_sees_added_and_removed_tokens(tmp_path):
    writer, server_side = TokenStore(tmp_path / "tokens.json"), TokenStore(tmp_path / "tokens.json")
    token = writer.add("alice", "surgeon")
    assert server_side.authenticate(token) is not None
    writer.remove("alice")
    assert server_side.authenticate(token) is None and not server_side.configured


@pytest.mark.parametrize(
    ("name", "role", "may_fire", "message"),
    [
        ("al ice", "surgeon", False, "user name"),
        ("alice", "admin", False, "role"),
        ("alice", "observer", True, "automation tokens only"),
    ],
)
def test_bad_token_requests_name_what_is_wrong(tmp_path, name, role, may_fire, message):
    with pytest.raises(TokenError, match=message):
        TokenStore(tmp_path / "tokens.json").add(name, role, may_fire=may_fire)


def test_a_damaged_tokens_file_is_an_error_naming_it(tmp_path):
    path = tmp_path / "tokens.json"
    path.write_text('{"tokens": [{"name": "x"}]}')
    with pytest.raises(TokenError, match=r"tokens\[0\]"):
        _ = TokenStore(path).configured  # the first read parses the file


def test_only_a_bearer_authorization_header_carries_a_token():
    assert bearer_token("Bearer abc") == "abc"
    assert bearer_token(None) is None and bearer_token("Bearer ") is None
    assert bearer_token("Basic abc") is None


def test_one_lease_holder_at_a_time_and_only_a_surgeon_takes_over():
    lease = ControlLease()
    changes = []
    lease.on_change(changes.append)
    with pytest.raises(LeaseRefused) as observer:
        lease.take(EVE)
    assert observer.value.status == 403
    lease.take(BOT)
    with pytest.raises(LeaseRefused) as held:
        lease.take(ALICE)
    assert held.value.status == 409 and "bot (automation)" in held.value.reason
    with pytest.raises(LeaseRefused) as release:
        lease.release(ALICE)
    assert release.value.status == 409
    lease.take(ALICE, force=True)
    assert lease.held_by(ALICE) and not lease.held_by(BOT)
    with pytest.raises(LeaseRefused) as takeover:
        lease.take(BOT, force=True)
    assert takeover.value.status == 403
    lease.release(ALICE)
    assert [change.holder for change in changes] == ["bot", "alice", None]


def test_outbox_keeps_the_newest_frame_and_tile_versions_and_says_what_it_dropped():
    async def scenario() -> list:
        outbox = Outbox(queue_limit=2)
        for index in range(5):
            outbox.put_frame(b"frame%d" % index)
        outbox.put_tiles([((0, 0), b"t00-old"), ((1, 0), b"t10")])
        outbox.put_tiles([((0, 0), b"t00-new")])
        for index in range(3):
            outbox.put(f"m{index}")
        first = await outbox.take()
        outbox.put("after")
        second = await outbox.take()
        return [first, second]

    first, second = asyncio.run(scenario())
    notice = json.loads(first[0])
    assert notice == {"type": "dropped", "count": 6, "frames": 4, "tiles": 1, "messages": 1}
    assert first[1:] == ["m1", "m2", b"frame4", b"t00-new", b"t10"]
    assert second == ["after"]


def test_a_mosaic_reset_discards_pending_tiles_and_goes_first():
    async def scenario() -> list:
        outbox = Outbox(queue_limit=8)
        outbox.put_tiles([((0, 0), b"old-scan-tile")])
        outbox.reset_tiles(b"reset")
        outbox.put_tiles([((0, 0), b"new-scan-tile")])
        return await outbox.take()

    assert asyncio.run(scenario()) == [b"reset", b"new-scan-tile"]


def test_binary_messages_round_trip_and_json_has_no_nan():
    header, payload = unpack(pack({"kind": "frame", "seq": 3}, b"\xff\xd8jpeg"))
    assert header == {"kind": "frame", "seq": 3} and payload == b"\xff\xd8jpeg"
    assert json.loads(to_json({"quality": float("nan"), "xy": (1.0, float("inf"))})) == {
        "quality": None,
        "xy": [1.0, None],
    }


def test_store_commits_promptly_and_a_killed_session_leaves_its_scan_interrupted(tmp_path):
    path = tmp_path / "endoscan.sqlite3"
    store = Store(path)
    session = store.begin_session("127.0.0.1", 8000, 1)
    store.start()
    store.add_scan(7, session, "running", {"pattern": "spiral"}, {"duration_s": 1.0}, time.time(), str(tmp_path))
    store.add_event(
        session,
        {
            "seq": 1,
            "t_s": 0.5,
            "kind": "scan",
            "code": "scan.started",
            "message": "scan 7 started",
            "details": {"scan_id": 7},
        },
        time.time(),
        7,
    )
    store.add_audit(session, "alice", "surgeon", "scans", {"plan_id": "p1"}, "accepted", None, 200, 7)
    store.flush()
    # Another connection sees every write, committed, while the writer is still open: as after a SIGKILL.
    other = sqlite3.connect(path)
    assert other.execute("SELECT status FROM scans WHERE id=7").fetchone() == ("running",)
    assert other.execute("SELECT COUNT(*) FROM events").fetchone() == (1,)
    other.close()
    assert store.audit(scan_id=7)[0]["outcome"] == "accepted"
    store.stop()

    restarted = Store(path)
    interrupted = restarted.close_previous_sessions()
    assert [row["id"] for row in interrupted] == [7]
    restarted.start()
    scan = restarted.scan(7)
    assert scan["status"] == "interrupted" and scan["summary"]["status"] == "interrupted"
    assert restarted.session(session)["end_reason"] == "killed"
    assert restarted.max_scan_id() == 7
    assert [(event["code"], event["message"]) for event in restarted.events(scan_id=7)] == [
        ("scan.started", "scan 7 started")
    ]
    assert restarted.events(session_id=session, since_seq=1) == []
    restarted.stop()


def test_a_database_of_schema_1_is_migrated_to_this_schema_and_keeps_its_events(tmp_path):
    path = tmp_path / "endoscan.sqlite3"
    old = sqlite3.connect(path)
    old.executescript("""
        CREATE TABLE events (id INTEGER PRIMARY KEY, session_id INTEGER NOT NULL, seq INTEGER NOT NULL,
            t_s REAL NOT NULL, wall_time REAL NOT NULL, kind TEXT NOT NULL, message TEXT NOT NULL,
            details_json TEXT NOT NULL, scan_id INTEGER);
        INSERT INTO events (session_id, seq, t_s, wall_time, kind, message, details_json, scan_id)
            VALUES (1, 1, 0.5, 1.0, 'scan', 'scan 3 started', '{"scan_id": 3}', 3);
        PRAGMA user_version=1;""")
    old.close()
    store = Store(path)
    store.add_event(
        1,
        {
            "seq": 2,
            "t_s": 0.6,
            "kind": "scan",
            "code": "scan.completed",
            "message": "scan 3 completed",
            "details": {"scan_id": 3},
        },
        2.0,
        3,
    )
    store.start()
    assert [(event["code"], event["message"]) for event in store.events(scan_id=3)] == [
        ("", "scan 3 started"),
        ("scan.completed", "scan 3 completed"),
    ]
    store.stop()
    assert sqlite3.connect(path).execute("PRAGMA user_version").fetchone() == (SCHEMA_VERSION,)
