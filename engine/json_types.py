"""The type of the JSON documents the engine hands out and takes in (event details, wire documents, configuration).

One alias for every JSON value instead of `Any` at each boundary: a function typed with JsonValue says that what
crosses there is data a JSON encoder writes and a JSON parser reads back, nothing else (no arrays, no objects).
The containers are the read-only Sequence and Mapping, so a tuple (x, y) or a mapping proxy is accepted where the
encoder writes a list or an object, and what json.loads returns (lists and dicts) is a JsonValue as it is.

Static typing cannot say everything JSON requires: bytes pass as a Sequence of ints and non-finite floats pass as
floats, so the places that must be strict (EventLog.append) still check each value when it arrives.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import TypeAlias

JsonScalar: TypeAlias = str | int | float | bool | None
JsonValue: TypeAlias = JsonScalar | Sequence["JsonValue"] | Mapping[str, "JsonValue"]
JsonDict: TypeAlias = dict[str, JsonValue]
"""A JSON object as a new dict (what as_dict() methods build for the wire)."""
