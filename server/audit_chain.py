"""The audit log's hash chain: each row carries the hash of the row before it and its own hash, SHA-256 over that
previous hash and the row's canonical content, so that a row edited, deleted or inserted afterwards breaks the chain
where it was changed (verify_chain names the row).

What it proves and what not: the chain has no secret, so whoever can rewrite the whole database can also recompute
every hash after their change; and deleting the newest rows leaves a shorter chain that is still whole. Both are
caught by comparing with a head (the last row's id and hash, which verify_chain reports and `endoscan audit verify`
prints) noted somewhere else earlier. Against a row changed in place, by hand or by a tool, it is proof.

The canonical content is the row's stored columns (id included, so renumbering shows) as compact JSON with sorted
keys: the body as the JSON text stored, numbers as SQLite returns them (a REAL reads back the same double).
"""

from __future__ import annotations

import hashlib
import json
import sqlite3
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

GENESIS_HASH = "0" * 64
"""The previous hash of the first row."""

CONTENT_COLUMNS = (
    "id",
    "session_id",
    "time",
    "user",
    "role",
    "command",
    "body_json",
    "outcome",
    "reason",
    "status",
    "scan_id",
)


def row_hash(prev_hash: str, row: Mapping[str, Any]) -> str:
    content = json.dumps({column: row[column] for column in CONTENT_COLUMNS}, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(f"{prev_hash}\n{content}".encode()).hexdigest()


class ChainWriter:
    """Appends audit rows to the chain; owned by the database's one writer thread, which alone inserts them."""

    def __init__(self, connection: sqlite3.Connection) -> None:
        self._last_id = 0
        self._last_hash = GENESIS_HASH
        self.reload(connection)

    def reload(self, connection: sqlite3.Connection) -> None:
        """Take the head from the database (at start, and after a failed commit rolled rows back)."""
        last = connection.execute("SELECT id, hash FROM audit ORDER BY id DESC LIMIT 1").fetchone()
        if last is None:
            self._last_id, self._last_hash = 0, GENESIS_HASH
        else:
            self._last_id, self._last_hash = int(last[0]), str(last[1] or GENESIS_HASH)

    def insert(self, connection: sqlite3.Connection, row: Mapping[str, Any]) -> None:
        """Insert one row (every content column but id) as the chain's next."""
        content = {**row, "id": self._last_id + 1}
        digest = row_hash(self._last_hash, content)
        columns = (*CONTENT_COLUMNS, "prev_hash", "hash")
        connection.execute(
            f"INSERT INTO audit ({', '.join(columns)}) VALUES ({', '.join('?' * len(columns))})",
            (*(content[column] for column in CONTENT_COLUMNS), self._last_hash, digest),
        )
        self._last_id, self._last_hash = content["id"], digest


def chain_existing_rows(connection: sqlite3.Connection) -> int:
    """Chain the rows of a database made before the chain existed, in id order from the first; returns how many."""
    previous = GENESIS_HASH
    rows = connection.execute(f"SELECT {', '.join(CONTENT_COLUMNS)} FROM audit ORDER BY id").fetchall()
    for row in rows:
        digest = row_hash(previous, dict(zip(CONTENT_COLUMNS, row)))
        connection.execute("UPDATE audit SET prev_hash=?, hash=? WHERE id=?", (previous, digest, row[0]))
        previous = digest
    return len(rows)


@dataclass(frozen=True)
class ChainReport:
    """What verify_chain found: the rows checked, the head, and the first break (None: the chain is whole)."""

    rows: int
    head_id: int | None
    head_hash: str | None
    problem: str | None


def verify_chain(rows: Sequence[Mapping[str, Any]]) -> ChainReport:
    """Check rows (in id order, with prev_hash and hash) and name the first one edited, deleted or inserted.

    Each row is checked for being intact (its hash follows from its prev_hash and content) and linked (its prev_hash
    is the previous row's hash). An edited row is not intact but still linked; a deleted row leaves the next one
    intact but linked to a hash no row has; an inserted row sits between two rows that link past it."""
    previous_hash, before_previous_hash = GENESIS_HASH, None
    previous_id: int | None = None
    for index, row in enumerate(rows):
        row_id = row["id"]
        prev_hash, stored = row["prev_hash"], row["hash"]
        intact = prev_hash is not None and stored is not None and row_hash(prev_hash, row) == stored
        linked = prev_hash == previous_hash
        after = "the start" if previous_id is None else f"row {previous_id}"
        problem = None
        if not intact:
            following = rows[index + 1] if index + 1 < len(rows) else None
            if before_previous_hash is not None and prev_hash == before_previous_hash:
                problem = f"row {previous_id} was inserted: row {row_id} (renumbered) follows from the row before it"
            elif following is not None and following["prev_hash"] == previous_hash:
                problem = f"row {row_id} was inserted: the row after it follows from {after}"
            elif linked:
                problem = f"row {row_id} was edited: its content no longer matches its hash"
            else:
                problem = f"row {row_id} was edited or inserted: neither its hash nor its link to {after} holds"
        elif not linked:
            if before_previous_hash is not None and prev_hash == before_previous_hash:
                problem = f"row {previous_id} was inserted: row {row_id} follows from the row before it"
            else:
                problem = f"rows were deleted between {after} and row {row_id}"
        if problem is not None:
            return ChainReport(index, previous_id, previous_hash if previous_id is not None else None, problem)
        before_previous_hash, previous_hash, previous_id = previous_hash, stored, row_id
    return ChainReport(len(rows), previous_id, None if previous_id is None else previous_hash, None)
