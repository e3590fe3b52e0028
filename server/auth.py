"""Who is asking: bearer tokens, stored hashed, and the roles they carry.

Tokens live in tokens.json in the data directory, one entry per user: name, role, may_fire, the token's SHA-256 and
when it was made. Only the hash is stored. Tokens are 256-bit random strings made by `endoscan token add`, so a
fast hash is enough: a slow password hash (PBKDF2, scrypt) is there to make guessing a human-chosen password
expensive, and no one can guess 256 random bits. The file is re-read when it changes, so a token added or removed
takes effect without restarting the instrument.

Roles: surgeon (controls the instrument and may fire the laser), automation (controls; fires only if its token was
made with may_fire), observer (reads only). Any authenticated user may press the e-stop. With no tokens at all
the server runs without authentication, which it allows only on a loopback address: every client is then the
surgeon "local".
"""

from __future__ import annotations

import hashlib
import hmac
import json
import os
import re
import secrets
import threading
from dataclasses import dataclass
from datetime import UTC, datetime
from enum import Enum
from pathlib import Path

_NAME = re.compile(r"^[A-Za-z0-9_.@-]{1,64}$")


class Role(str, Enum):
    surgeon = "surgeon"
    automation = "automation"
    observer = "observer"


class TokenError(ValueError):
    """A token file or a token operation that cannot be used; the message names the problem."""


@dataclass(frozen=True)
class Principal:
    """An authenticated user."""

    name: str
    role: Role
    may_fire: bool

    @property
    def may_control(self) -> bool:
        return self.role is not Role.observer

    @property
    def can_fire(self) -> bool:
        return self.role is Role.surgeon or (self.role is Role.automation and self.may_fire)

    def as_dict(self) -> dict[str, str]:
        return {"name": self.name, "role": self.role.value}


LOCAL_PRINCIPAL = Principal("local", Role.surgeon, may_fire=True)
"""Every client when no token is configured (loopback only)."""


def _hash(token: str) -> str:
    return hashlib.sha256(token.encode("utf-8")).hexdigest()


class TokenStore:
    """The tokens file of a data directory; thread-safe, re-read when its modification time changes."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self._lock = threading.Lock()
        self._stamp: tuple[int, int] | None = None
        self._entries: list[dict] = []

    # -- reading

    def _load_locked(self) -> list[dict]:
        try:
            stat = self.path.stat()
        except FileNotFoundError:
            self._stamp, self._entries = None, []
            return self._entries
        stamp = (stat.st_mtime_ns, stat.st_size)
        if stamp != self._stamp:
            self._entries = _parse_tokens(self.path)
            self._stamp = stamp
        return self._entries

    @property
    def configured(self) -> bool:
        """Whether authentication is on (at least one token exists)."""
        with self._lock:
            return bool(self._load_locked())

    def authenticate(self, token: str | None) -> Principal | None:
        """The user a token belongs to, or None for a missing or unknown token."""
        if not token:
            return None
        digest = _hash(token)
        with self._lock:
            entries = self._load_locked()
        for entry in entries:
            if hmac.compare_digest(entry["sha256"], digest):
                return Principal(entry["name"], Role(entry["role"]), bool(entry.get("may_fire", False)))
        return None

    def principal_named(self, name: str) -> Principal | None:
        """The user of that name as the tokens file has it now (None once their token is removed): a ticket, issued
        earlier, is honoured only while its user still has the role it names."""
        with self._lock:
            entries = self._load_locked()
        for entry in entries:
            if entry["name"] == name:
                return Principal(entry["name"], Role(entry["role"]), bool(entry.get("may_fire", False)))
        return None

    def users(self) -> list[dict]:
        """Every token's user (name, role, may_fire, created_utc), never the hash."""
        with self._lock:
            return [
                {key: entry[key] for key in ("name", "role", "may_fire", "created_utc")}
                for entry in self._load_locked()
            ]

    # -- changing

    def add(self, name: str, role: Role | str, may_fire: bool = False) -> str:
        """Make a token for a new user and return it (it is shown this once; only its hash is kept)."""
        if not _NAME.match(name):
            raise TokenError(f"user name {name!r}: 1-64 letters, digits or _ . @ -")
        try:
            role = Role(role)
        except ValueError:
            raise TokenError(f"role {role!r}: one of {', '.join(r.value for r in Role)}") from None
        if may_fire and role is not Role.automation:
            raise TokenError("may_fire applies to automation tokens only (surgeons always may, observers never)")
        token = secrets.token_urlsafe(32)
        with self._lock:
            entries = list(self._load_locked())
            if any(entry["name"] == name for entry in entries):
                raise TokenError(f"user {name!r} already has a token (remove it first)")
            entries.append(
                {
                    "name": name,
                    "role": role.value,
                    "may_fire": may_fire,
                    "sha256": _hash(token),
                    "created_utc": datetime.now(UTC).isoformat(timespec="seconds"),
                }
            )
            self._write_locked(entries)
        return token

    def remove(self, name: str) -> None:
        with self._lock:
            entries = list(self._load_locked())
            kept = [entry for entry in entries if entry["name"] != name]
            if len(kept) == len(entries):
                raise TokenError(f"no token for user {name!r}")
            self._write_locked(kept)

    def _write_locked(self, entries: list[dict]) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        temporary = self.path.with_suffix(".tmp")
        temporary.write_text(json.dumps({"tokens": entries}, indent=2) + "\n", encoding="utf-8")
        os.chmod(temporary, 0o600)
        os.replace(temporary, self.path)
        self._stamp = None


def _parse_tokens(path: Path) -> list[dict]:
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as error:
        raise TokenError(f"{path}: not valid JSON: {error}") from None
    entries = data.get("tokens") if isinstance(data, dict) else None
    if not isinstance(entries, list):
        raise TokenError(f'{path}: expected {{"tokens": [...]}}')
    for index, entry in enumerate(entries):
        if not (
            isinstance(entry, dict)
            and isinstance(entry.get("name"), str)
            and entry.get("role") in {role.value for role in Role}
            and isinstance(entry.get("sha256"), str)
            and len(entry["sha256"]) == 64
        ):
            raise TokenError(f"{path}: tokens[{index}] needs name, role (surgeon, automation, observer) and sha256")
    return entries


def bearer_token(authorization: str | None) -> str | None:
    """The bearer token of an Authorization header. Only the header carries tokens: a URL ends up in proxy logs and
    the browser's history (the streams and downloads that cannot set headers take a ticket, server.tickets)."""
    if authorization:
        scheme, _, value = authorization.partition(" ")
        if scheme.lower() == "bearer" and value.strip():
            return value.strip()
    return None
