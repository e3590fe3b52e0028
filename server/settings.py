"""Where the server keeps its data and the choices it is started with."""

from __future__ import annotations

import ipaddress
from dataclasses import dataclass, field
from pathlib import Path

from server.auth_limits import AuthLimits

DATABASE_NAME = "endoscan.sqlite3"
TOKENS_NAME = "tokens.json"
LOCK_NAME = "server.lock"


@dataclass(frozen=True)
class DataDir:
    """The layout of a data directory: the database, the tokens, calibrations and one folder per scan."""

    root: Path

    @property
    def database(self) -> Path:
        return self.root / DATABASE_NAME

    @property
    def tokens(self) -> Path:
        return self.root / TOKENS_NAME

    @property
    def lock(self) -> Path:
        return self.root / LOCK_NAME

    @property
    def default_calibration(self) -> Path:
        return self.root / "calibration"

    def scan_dir(self, scan_id: int) -> Path:
        return self.root / "scans" / f"{scan_id:06d}"


@dataclass(frozen=True)
class TlsFiles:
    """The server's certificate (PEM, its chain after it) and private key (PEM), for https and wss."""

    certificate: Path
    key: Path


@dataclass(frozen=True)
class ServerSettings:
    """How one server runs. snapshot_interval_s bounds what a crash can lose of a running scan's results;
    frame_hz_max and tile_hz_max bound the image streams' encoding work whatever the clients ask for. tls: None
    serves plain http, which `endoscan serve` allows beyond loopback only when told it is on purpose."""

    data_dir: Path
    host: str = "127.0.0.1"
    port: int = 8000
    calibration_dir: Path | None = None
    viewer_port: int | None = 8080
    snapshot_interval_s: float = 3.0
    frame_hz_max: float = 30.0
    tile_hz_max: float = 25.0
    jpeg_quality: int = 80
    tls: TlsFiles | None = None
    auth_limits: AuthLimits = field(default_factory=AuthLimits)

    @property
    def paths(self) -> DataDir:
        return DataDir(self.data_dir)

    @property
    def viewer_host(self) -> str:
        """Where the 3D view binds: with the console's address, except that a console beyond loopback on TLS keeps
        the view on loopback (viser serves plain http and has no authentication of its own)."""
        return "127.0.0.1" if self.tls is not None and not is_loopback(self.host) else self.host

    @property
    def effective_calibration_dir(self) -> Path:
        return self.calibration_dir if self.calibration_dir is not None else self.paths.default_calibration


def is_loopback(host: str) -> bool:
    """True for addresses only this machine can reach (127.0.0.0/8, ::1 with or without brackets, localhost)."""
    if host.strip().lower() == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip().strip("[]")).is_loopback
    except ValueError:
        return False


def bind_refusal(host: str, tokens_configured: bool, tls: bool, insecure_no_tls: bool) -> str | None:
    """Why the server may not listen on host, or None. Loopback is always allowed (only this machine reaches it).
    Beyond it, clients must authenticate (no tokens: every client would be the surgeon) and their tokens and
    commands must not cross the network in clear (TLS), unless plain http is explicitly meant."""
    if is_loopback(host):
        return None
    if not tokens_configured:
        return (
            f"refusing to listen on {host}: without authentication only loopback addresses (127.0.0.1, ::1, "
            f"localhost) are allowed; add a token first: endoscan token add NAME --role surgeon"
        )
    if not tls and not insecure_no_tls:
        return (
            f"refusing to listen on {host} without TLS: tokens and commands would cross the network in clear; "
            f"give --tls-cert FILE --tls-key FILE (endoscan cert make --out DIR makes a pair for a test bench), "
            f"or --insecure-no-tls if plain http is really meant"
        )
    return None
