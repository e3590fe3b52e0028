"""The audit log is a hash chain: on a real SQLite file, `endoscan audit verify` finds the chain whole, and names the
row that was edited, deleted or inserted afterwards; a database made before the chain is migrated and says so."""

from __future__ import annotations

import json
import logging
import sqlite3
from pathlib import Path

import pytest

from endoscan.cli import main
from server.settings import DataDir
from server.store import Store

ROWS = 6


def _store_with_rows(data_dir: Path, count: int = ROWS) -> Path:
    store = Store(DataDir(data_dir).database)
    store.start()
    for index in range(count):
        store.add_audit(
            1, "alice", "surgeon", "instrument/home", {"n": index, "note": "é"}, "accepted", None, 200, None
        )
    store.flush()
    store.stop()
    return DataDir(data_dir).database


def _verify(capsys: pytest.CaptureFixture[str], data_dir: Path) -> tuple[int, str]:
    code = main(["audit", "verify", "--data-dir", str(data_dir)])
    return code, capsys.readouterr().out


def _change(database: Path, *statements: str) -> None:
    connection = sqlite3.connect(database)
    for statement in statements:
        connection.execute(statement)
    connection.commit()
    connection.close()


def test_an_untouched_chain_is_intact_and_its_head_printed(tmp_path, capsys):
    database = _store_with_rows(tmp_path)
    code, out = _verify(capsys, tmp_path)
    head = sqlite3.connect(database).execute("SELECT id, hash FROM audit ORDER BY id DESC LIMIT 1").fetchone()
    assert code == 0 and f"{ROWS} rows, head row {head[0]} {head[1]}" in out, out
    # A server started again goes on with the same chain.
    _store_with_rows(tmp_path, 2)
    code, out = _verify(capsys, tmp_path)
    assert code == 0 and f"{ROWS + 2} rows" in out, out


@pytest.mark.parametrize(
    ("statements", "named"),
    [
        (["UPDATE audit SET outcome='refused' WHERE id=3"], "row 3 was edited"),
        (["UPDATE audit SET time=time+1 WHERE id=6"], "row 6 was edited"),
        (["DELETE FROM audit WHERE id=4"], "rows were deleted between row 3 and row 5"),
        (["DELETE FROM audit WHERE id=1"], "rows were deleted between the start and row 2"),
        (
            [
                "UPDATE audit SET id=id+1000 WHERE id>3",
                "UPDATE audit SET id=id-999 WHERE id>1000",
                "INSERT INTO audit (id, session_id, time, user, role, command, body_json, outcome, status, prev_hash, "
                "hash) SELECT 4, session_id, time, 'mallory', role, command, body_json, outcome, status, hash, "
                "hash FROM audit WHERE id=3",
            ],
            "row 4 was inserted",
        ),
    ],
)
def test_verify_names_the_row_edited_deleted_or_inserted(tmp_path, capsys, statements, named):
    database = _store_with_rows(tmp_path)
    _change(database, *statements)
    code, out = _verify(capsys, tmp_path)
    assert code == 1 and "audit chain BROKEN" in out and named in out, out


def test_a_database_from_before_the_chain_is_chained_at_migration_and_says_so(tmp_path, capsys, caplog):
    database = DataDir(tmp_path).database
    connection = sqlite3.connect(database)
    connection.executescript(
        """
        CREATE TABLE sessions (id INTEGER PRIMARY KEY, started_at REAL NOT NULL, ended_at REAL, end_reason TEXT,
            host TEXT, port INTEGER, pid INTEGER);
        CREATE TABLE scans (id INTEGER PRIMARY KEY, session_id INTEGER NOT NULL, status TEXT NOT NULL,
            plan_json TEXT NOT NULL, figures_json TEXT NOT NULL, summary_json TEXT, created_at REAL NOT NULL,
            started_at REAL, ended_at REAL, snapshot_at REAL, results_dir TEXT NOT NULL,
            final INTEGER NOT NULL DEFAULT 0);
        CREATE TABLE events (id INTEGER PRIMARY KEY, session_id INTEGER NOT NULL, seq INTEGER NOT NULL,
            t_s REAL NOT NULL, wall_time REAL NOT NULL, kind TEXT NOT NULL, message TEXT NOT NULL,
            details_json TEXT NOT NULL, scan_id INTEGER, code TEXT NOT NULL DEFAULT '');
        CREATE TABLE audit (id INTEGER PRIMARY KEY, session_id INTEGER NOT NULL, time REAL NOT NULL, user TEXT,
            role TEXT, command TEXT NOT NULL, body_json TEXT, outcome TEXT NOT NULL, reason TEXT,
            status INTEGER NOT NULL, scan_id INTEGER);
        PRAGMA user_version=2;
        """
    )
    for index in range(3):
        connection.execute(
            "INSERT INTO audit (session_id, time, user, role, command, body_json, outcome, status) "
            "VALUES (1, ?, 'bob', 'surgeon', 'estop', ?, 'accepted', 200)",
            (1000.0 + index, json.dumps({"n": index})),
        )
    connection.commit()
    connection.close()
    with caplog.at_level(logging.WARNING, logger="server.store"):
        _store_with_rows(tmp_path, 2)
    assert "its 3 existing rows were chained by hash now" in caplog.text
    code, out = _verify(capsys, tmp_path)
    assert code == 0 and "5 rows" in out, out
    assert "rows up to 3 (3 rows) were written before the chain existed" in out
    _change(database, "UPDATE audit SET user='eve' WHERE id=2")
    code, out = _verify(capsys, tmp_path)
    assert code == 1 and "row 2 was edited" in out, out


def test_verify_without_a_database_says_so(tmp_path, capsys):
    assert main(["audit", "verify", "--data-dir", str(tmp_path / "none")]) == 2
    assert "no such database" in capsys.readouterr().err
