"""Bounds of the numbers a request's query and path carry, so that no value reaches SQLite or the engine that they
cannot hold: an id beyond SQLite's 64-bit integers raised OverflowError (a 500) before these; a time that is not
finite matches nothing sensible. Out of bounds is a 422 naming the parameter and its limit."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import Path, Query

MAX_ROW_ID = 2**63 - 1
"""SQLite's largest integer: every id and seq is a row number."""
MAX_UNIX_TIME_S = 4_102_444_800.0
"""2100-01-01T00:00:00Z: no record of this instrument is later."""

ScanIdPath = Annotated[int, Path(ge=1, le=MAX_ROW_ID, description="the scan's id")]


def row_id_query(description: str) -> Any:
    """An optional id (scan, session) or seq in the query."""
    return Query(None, ge=0, le=MAX_ROW_ID, description=description)


def unix_time_query(description: str) -> Any:
    """An optional Unix time in the query: finite, 1970 to 2100."""
    return Query(None, ge=0.0, le=MAX_UNIX_TIME_S, allow_inf_nan=False, description=description)
