"""The server's database: sessions, scans, events and the audit log, in SQLite in the data directory.

Durability: WAL journal, synchronous=NORMAL. Every committed transaction survives the server process being killed
(it is in the WAL file as soon as it is written); only a power failure of the machine can take the last ones. One
writer thread owns the writing connection and commits whenever its queue runs dry, so a write is committed within
milliseconds and the threads that produce them (the engine's event listener, request handlers) never wait for the
disk. Readers open their own connections (WAL lets them read while the writer writes) after flush(), so a client
reads what it has just caused.

Times: *_at and wall_time are Unix seconds; an event's t_s is the engine clock's time of its session.

The audit table is a hash chain (server.audit_chain): the writer thread, its only writer, gives each row the next id
and the hash that follows from the previous row's. A database from before schema 3 has its existing rows chained
when it is migrated, which is logged and noted in the notes table (audit_chained_at_migration): a change made to
those rows before that moment cannot be told.
"""

from __future__ import annotations

import json
import logging
import queue
import sqlite3
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from server.audit_chain import ChainReport, ChainWriter, chain_existing_rows, verify_chain

log = logging.getLogger(__name__)

SCHEMA_VERSION = 3
_SCHEMA = """
CREATE TABLE IF NOT EXISTS sessions (
    id INTEGER PRIMARY KEY, started_at REAL NOT NULL, ended_at REAL, end_reason TEXT,
    host TEXT, port INTEGER, pid INTEGER);
CREATE TABLE IF NOT EXISTS scans (
    id INTEGER PRIMARY KEY, session_id INTEGER NOT NULL REFERENCES sessions(id), status TEXT NOT NULL,
    plan_json TEXT NOT NULL, figures_json TEXT NOT NULL, summary_json TEXT, created_at REAL NOT NULL,
    started_at REAL, ended_at REAL, snapshot_at REAL, results_dir TEXT NOT NULL, final INTEGER NOT NULL DEFAULT 0);
CREATE TABLE IF NOT EXISTS events (
    id INTEGER PRIMARY KEY, session_id INTEGER NOT NULL, seq INTEGER NOT NULL, t_s REAL NOT NULL,
    wall_time REAL NOT NULL, kind TEXT NOT NULL, message TEXT NOT NULL, details_json TEXT NOT NULL, scan_id INTEGER,
    code TEXT NOT NULL DEFAULT '');
CREATE INDEX IF NOT EXISTS events_by_session ON events(session_id, seq);
CREATE INDEX IF NOT EXISTS events_by_scan ON events(scan_id);
CREATE INDEX IF NOT EXISTS events_by_time ON events(wall_time);
CREATE TABLE IF NOT EXISTS audit (
    id INTEGER PRIMARY KEY, session_id INTEGER NOT NULL, time REAL NOT NULL, user TEXT, role TEXT,
    command TEXT NOT NULL, body_json TEXT, outcome TEXT NOT NULL, reason TEXT, status INTEGER NOT NULL,
    scan_id INTEGER, prev_hash TEXT, hash TEXT);
CREATE INDEX IF NOT EXISTS audit_by_time ON audit(time);
CREATE INDEX IF NOT EXISTS audit_by_scan ON audit(scan_id);
CREATE TABLE IF NOT EXISTS notes (key TEXT PRIMARY KEY, value TEXT NOT NULL);
"""
CHAIN_MIGRATION_NOTE = "audit_chained_at_migration"


def _add_event_codes(connection: sqlite3.Connection) -> None:
    """Events recorded before version 2 have no code (an empty string)."""
    connection.execute("ALTER TABLE events ADD COLUMN code TEXT NOT NULL DEFAULT ''")


def _chain_the_audit(connection: sqlite3.Connection) -> None:
    """Version 3: the audit rows chained by hash; those already there are chained now, from the first. A file
    without an audit table (none was written to it) gets the chained table from the schema itself."""
    if connection.execute("SELECT 1 FROM sqlite_master WHERE type='table' AND name='audit'").fetchone() is None:
        return
    connection.execute("ALTER TABLE audit ADD COLUMN prev_hash TEXT")
    connection.execute("ALTER TABLE audit ADD COLUMN hash TEXT")
    connection.execute("CREATE TABLE IF NOT EXISTS notes (key TEXT PRIMARY KEY, value TEXT NOT NULL)")
    chained = chain_existing_rows(connection)
    last_id = connection.execute("SELECT MAX(id) FROM audit").fetchone()[0]
    note = {"time": time.time(), "rows": chained, "through_id": last_id}
    connection.execute("INSERT OR REPLACE INTO notes VALUES (?, ?)", (CHAIN_MIGRATION_NOTE, json.dumps(note)))
    log.warning(
        "audit log: its %d existing rows were chained by hash now, at the migration to schema 3; a change made to "
        "them before now cannot be detected, one made from now on can (endoscan audit verify)",
        chained,
    )


_MIGRATIONS: dict[int, Callable[[sqlite3.Connection], None]] = {1: _add_event_codes, 2: _chain_the_audit}
"""From schema version n to n + 1."""
RUNNING_STATUSES = ("approaching", "running", "paused")
_COMMIT_EVERY = 500
_FULL_RETRY_S = 0.5
"""A batch the full disk refused is tried again this often."""
_FULL_GIVE_UP_S = 2.0
"""Stopping with the disk full, the held writes are tried this long before they are given up (and counted)."""
_STOP = object()


class StoreError(RuntimeError):
    """The database cannot be used (another schema, a locked or damaged file); the message says which."""


def _connect(path: Path, read_only: bool = False) -> sqlite3.Connection:
    if read_only:
        connection = sqlite3.connect(f"file:{path}?mode=ro", uri=True, timeout=5.0, check_same_thread=False)
    else:
        connection = sqlite3.connect(path, timeout=5.0, check_same_thread=False, isolation_level="DEFERRED")
    connection.row_factory = sqlite3.Row
    return connection


class Store:
    """See the module docstring. start() before enqueueing writes; stop() commits what is queued and closes."""

    def __init__(self, path: Path) -> None:
        self.path = path
        path.parent.mkdir(parents=True, exist_ok=True)
        self._writer_connection = _connect(path)
        try:
            self._prepare(self._writer_connection)
        except sqlite3.DatabaseError as error:
            self._writer_connection.close()
            raise StoreError(f"{path}: {error}") from None
        self._chain = ChainWriter(self._writer_connection)
        self._queue: queue.SimpleQueue[Any] = queue.SimpleQueue()
        self._thread: threading.Thread | None = None
        self.write_failures = 0
        self.disk_full = False
        """The last commit found the data disk full (its writes are held and retried)."""

    @staticmethod
    def _prepare(connection: sqlite3.Connection) -> None:
        connection.execute("PRAGMA journal_mode=WAL")
        connection.execute("PRAGMA synchronous=NORMAL")
        version = connection.execute("PRAGMA user_version").fetchone()[0]
        if not 0 <= version <= SCHEMA_VERSION:
            raise sqlite3.DatabaseError(f"schema version {version}, this server knows {SCHEMA_VERSION}")
        for step in range(version, SCHEMA_VERSION) if version else ():  # version 0: a new file, made below
            _MIGRATIONS[step](connection)
        connection.executescript(_SCHEMA)
        connection.execute(f"PRAGMA user_version={SCHEMA_VERSION}")
        connection.commit()

    # ------------------------------------------------------------------------------------------- start-up, direct

    def close_previous_sessions(self) -> list[sqlite3.Row]:
        """Before this session starts: end sessions that never ended (the server was killed) and mark their
        running scans interrupted. Returns the scans so marked. Runs on the caller's thread, before start()."""
        connection = self._writer_connection
        now = time.time()
        interrupted = connection.execute(
            f"SELECT * FROM scans WHERE status IN ({','.join('?' * len(RUNNING_STATUSES))})", RUNNING_STATUSES
        ).fetchall()
        for row in interrupted:
            ended = row["snapshot_at"] or row["started_at"] or row["created_at"]
            summary = json.loads(row["summary_json"]) if row["summary_json"] else {"scan_id": row["id"]}
            summary.update({"status": "interrupted", "partial": True, "ended_at": ended})
            connection.execute(
                "UPDATE scans SET status='interrupted', ended_at=?, summary_json=? WHERE id=?",
                (ended, json.dumps(summary), row["id"]),
            )
        for row in connection.execute("SELECT id FROM sessions WHERE ended_at IS NULL").fetchall():
            last = connection.execute("SELECT MAX(wall_time) FROM events WHERE session_id=?", (row["id"],)).fetchone()
            connection.execute(
                "UPDATE sessions SET ended_at=?, end_reason='killed' WHERE id=?",
                (last[0] if last[0] is not None else now, row["id"]),
            )
        connection.commit()
        return interrupted

    def begin_session(self, host: str, port: int, pid: int) -> int:
        cursor = self._writer_connection.execute(
            "INSERT INTO sessions (started_at, host, port, pid) VALUES (?, ?, ?, ?)", (time.time(), host, port, pid)
        )
        self._writer_connection.commit()
        if cursor.lastrowid is None:  # sqlite3 leaves it unset only when no row was inserted
            raise StoreError(f"{self.path}: the new session was not recorded")
        return cursor.lastrowid

    def max_scan_id(self) -> int:
        return int(self._writer_connection.execute("SELECT COALESCE(MAX(id), 0) FROM scans").fetchone()[0])

    # --------------------------------------------------------------------------------------------------- writing

    def start(self) -> None:
        self._thread = threading.Thread(target=self._writer_main, name="endoscan-db-writer", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        if self._thread is not None:
            self._queue.put(_STOP)
            self._thread.join(timeout=10.0)
            self._thread = None
        self._writer_connection.close()

    def execute(self, sql: str, params: Sequence[Any] = ()) -> None:
        """Queue one write; it is committed within milliseconds. Safe from any thread, never blocks."""
        self._queue.put((sql, tuple(params)))

    def flush(self, timeout_s: float = 5.0) -> None:
        """Wait until every write queued so far is committed."""
        if self._thread is None:
            return
        done = threading.Event()
        self._queue.put(done)
        if not done.wait(timeout_s):
            raise StoreError(f"the database writer did not commit within {timeout_s:g} s")

    def _writer_main(self) -> None:
        while True:
            batch, pending, stop = self._next_batch()
            self._commit(batch, stop)
            for event in pending:
                event.set()
            if stop:
                return

    def _next_batch(self) -> tuple[list[Any], list[threading.Event], bool]:
        """The writes queued now (at most _COMMIT_EVERY, waiting for the first), the flushes among them, and
        whether stop() was asked for."""
        batch: list[Any] = []
        pending: list[threading.Event] = []
        item = self._queue.get()
        while True:
            if item is _STOP:
                return batch, pending, True
            if isinstance(item, threading.Event):
                pending.append(item)
            else:
                batch.append(item)
            if len(batch) >= _COMMIT_EVERY:
                return batch, pending, False
            try:
                item = self._queue.get_nowait()
            except queue.Empty:
                return batch, pending, False

    def _commit(self, batch: list[Any], stopping: bool) -> None:
        """Commit one batch. A full disk keeps the whole batch (SQLite may roll the transaction back) and tries
        again every _FULL_RETRY_S, so a full data disk delays the records instead of losing them; other errors lose
        the one write, counted and logged. Stopping, a full disk is waited for _FULL_GIVE_UP_S at most."""
        connection = self._writer_connection
        waited_s = 0.0
        while True:
            try:
                for item in batch:
                    try:
                        if isinstance(item, dict):
                            self._chain.insert(connection, item)
                        else:
                            connection.execute(*item)
                    except sqlite3.Error as error:
                        if _disk_full(error):
                            raise
                        self.write_failures += 1
                        what = f"audit write failed: {item['command']}" if isinstance(item, dict) else item[0]
                        log.exception("database write failed: %s", what)
                connection.commit()
            except sqlite3.Error as error:
                connection.rollback()
                self._chain.reload(connection)  # the rolled-back rows are not the chain's head
                if not _disk_full(error):
                    self.write_failures += 1
                    log.exception("database commit failed")
                    return
                if not self.disk_full:
                    log.error("database: the data disk is full; %d writes are held until there is room", len(batch))
                self.disk_full = True
                if stopping and waited_s >= _FULL_GIVE_UP_S:
                    self.write_failures += len(batch)
                    log.error("database: the disk is still full at shutdown; %d writes were lost", len(batch))
                    return
                time.sleep(_FULL_RETRY_S)
                waited_s += _FULL_RETRY_S
                continue
            if self.disk_full:
                log.warning("database: there is room on the data disk again; the held writes are committed")
            self.disk_full = False
            return

    # -- writes by kind

    def end_session(self, session_id: int, reason: str) -> None:
        self.execute("UPDATE sessions SET ended_at=?, end_reason=? WHERE id=?", (time.time(), reason, session_id))

    def add_event(self, session_id: int, event: dict, wall_time: float, scan_id: int | None) -> None:
        self.execute(
            "INSERT INTO events (session_id, seq, t_s, wall_time, kind, code, message, details_json, "
            "scan_id) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?)",
            (
                session_id,
                event["seq"],
                event["t_s"],
                wall_time,
                event["kind"],
                event["code"],
                event["message"],
                json.dumps(event["details"]),
                scan_id,
            ),
        )

    def add_audit(
        self,
        session_id: int,
        user: str | None,
        role: str | None,
        command: str,
        body: Any,
        outcome: str,
        reason: str | None,
        status: int,
        scan_id: int | None,
    ) -> None:
        """Queue one audit row: the writer thread chains it (its id and hashes are given there)."""
        self._queue.put(
            {
                "session_id": session_id,
                "time": time.time(),
                "user": user,
                "role": role,
                "command": command,
                "body_json": None if body is None else json.dumps(body),
                "outcome": outcome,
                "reason": reason,
                "status": status,
                "scan_id": scan_id,
            }
        )

    def add_scan(
        self, scan_id: int, session_id: int, status: str, plan: dict, figures: dict, created_at: float, results_dir: str
    ) -> None:
        self.execute(
            "INSERT OR IGNORE INTO scans (id, session_id, status, plan_json, figures_json, created_at, "
            "results_dir) VALUES (?, ?, ?, ?, ?, ?, ?)",
            (scan_id, session_id, status, json.dumps(plan), json.dumps(figures), created_at, results_dir),
        )

    def update_scan(
        self,
        scan_id: int,
        status: str,
        summary: dict,
        started_at: float | None,
        ended_at: float | None,
        snapshot_at: float | None,
        final: bool,
    ) -> None:
        self.execute(
            "UPDATE scans SET status=?, summary_json=?, started_at=?, ended_at=?, "
            "snapshot_at=COALESCE(?, snapshot_at), final=? WHERE id=?",
            (status, json.dumps(summary), started_at, ended_at, snapshot_at, int(final), scan_id),
        )

    # --------------------------------------------------------------------------------------------------- reading

    def _read(self, sql: str, params: Sequence[Any] = ()) -> list[sqlite3.Row]:
        self.flush()
        connection = _connect(self.path, read_only=True)
        try:
            return connection.execute(sql, tuple(params)).fetchall()
        finally:
            connection.close()

    def scans(self, limit: int = 200) -> list[dict]:
        return [_scan_row(row) for row in self._read("SELECT * FROM scans ORDER BY id DESC LIMIT ?", (limit,))]

    def scan(self, scan_id: int) -> dict | None:
        rows = self._read("SELECT * FROM scans WHERE id=?", (scan_id,))
        return _scan_row(rows[0]) if rows else None

    def session(self, session_id: int) -> dict | None:
        rows = self._read("SELECT * FROM sessions WHERE id=?", (session_id,))
        return dict(rows[0]) if rows else None

    def events(
        self,
        session_id: int | None = None,
        since_seq: int | None = None,
        scan_id: int | None = None,
        since_s: float | None = None,
        until_s: float | None = None,
        limit: int = 1000,
    ) -> list[dict]:
        clauses, params = _filters(
            ("session_id", "=", session_id),
            ("seq", ">", since_seq),
            ("scan_id", "=", scan_id),
            ("wall_time", ">=", since_s),
            ("wall_time", "<=", until_s),
        )
        rows = self._read(f"SELECT * FROM events {clauses} ORDER BY session_id, seq LIMIT ?", (*params, limit))
        return [
            {
                "session_id": row["session_id"],
                "seq": row["seq"],
                "t_s": row["t_s"],
                "wall_time": row["wall_time"],
                "kind": row["kind"],
                "code": row["code"],
                "message": row["message"],
                "details": json.loads(row["details_json"]),
                "scan_id": row["scan_id"],
            }
            for row in rows
        ]

    def audit(
        self,
        since_s: float | None = None,
        until_s: float | None = None,
        scan_id: int | None = None,
        user: str | None = None,
        limit: int = 1000,
    ) -> list[dict]:
        clauses, params = _filters(
            ("time", ">=", since_s), ("time", "<=", until_s), ("scan_id", "=", scan_id), ("user", "=", user)
        )
        rows = self._read(f"SELECT * FROM audit {clauses} ORDER BY id LIMIT ?", (*params, limit))
        return [
            {
                "id": row["id"],
                "hash": row["hash"],
                "time": row["time"],
                "session_id": row["session_id"],
                "user": row["user"],
                "role": row["role"],
                "command": row["command"],
                "body": None if row["body_json"] is None else json.loads(row["body_json"]),
                "outcome": row["outcome"],
                "reason": row["reason"],
                "status": row["status"],
                "scan_id": row["scan_id"],
            }
            for row in rows
        ]


def _filters(*conditions: tuple[str, str, Any]) -> tuple[str, list[Any]]:
    used = [(column, operator, value) for column, operator, value in conditions if value is not None]
    if not used:
        return "", []
    return "WHERE " + " AND ".join(f"{column} {operator} ?" for column, operator, _ in used), [
        value for _, _, value in used
    ]


def _scan_row(row: sqlite3.Row) -> dict:
    return {
        "scan_id": row["id"],
        "session_id": row["session_id"],
        "status": row["status"],
        "plan": json.loads(row["plan_json"]),
        "figures": json.loads(row["figures_json"]),
        "summary": None if row["summary_json"] is None else json.loads(row["summary_json"]),
        "created_at": row["created_at"],
        "started_at": row["started_at"],
        "ended_at": row["ended_at"],
        "snapshot_at": row["snapshot_at"],
        "results_dir": row["results_dir"],
        "final": bool(row["final"]),
    }


def _disk_full(error: sqlite3.Error) -> bool:
    """SQLite's "database or disk is full" (SQLITE_FULL), which more room cures, unlike the other errors."""
    return getattr(error, "sqlite_errorname", "") == "SQLITE_FULL"


def verify_audit(path: Path) -> tuple[ChainReport, dict | None]:
    """Check the audit chain of a database file (read only, safe beside a running server); returns the report and
    the migration's note (None for a database made with the chain)."""
    if not path.is_file():
        raise StoreError(f"{path}: no such database")
    try:
        connection = _connect(path, read_only=True)
    except sqlite3.Error as error:
        raise StoreError(f"{path}: {error}") from None
    try:
        version = connection.execute("PRAGMA user_version").fetchone()[0]
        if version < SCHEMA_VERSION:
            raise StoreError(
                f"{path}: schema version {version} has no audit chain yet (a server started on it migrates it)"
            )
        rows = connection.execute("SELECT * FROM audit ORDER BY id").fetchall()
        note = connection.execute("SELECT value FROM notes WHERE key=?", (CHAIN_MIGRATION_NOTE,)).fetchone()
    except sqlite3.Error as error:
        raise StoreError(f"{path}: {error}") from None
    finally:
        connection.close()
    return verify_chain(rows), None if note is None else json.loads(note[0])
