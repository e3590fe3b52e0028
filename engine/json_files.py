"""Reading the JSON documents endoscan writes (bundle and probe calibrations), with one-line errors."""

from __future__ import annotations

import json
from pathlib import Path


def read_json_document(source: Path, error: type[Exception]) -> tuple[str, object]:
    """The file's text and parsed JSON; a missing, unreadable or malformed file raises `error` naming the file."""
    try:
        text = source.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise error(f"{source}: file not found") from None
    except (OSError, UnicodeDecodeError) as problem:
        raise error(f"{source}: cannot read: {problem}") from None
    try:
        return text, json.loads(text)
    except json.JSONDecodeError as problem:
        raise error(f"{source}: not valid JSON: {problem}") from None
