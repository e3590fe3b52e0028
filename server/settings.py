"""Where the server keeps its data and the choices it is started with."""

from __future__ import annotations

import ipaddress
from dataclasses import dataclass
from pathlib import Path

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
class ServerSettings:
    """How one server runs. snapshot_interval_s bounds what a crash can lose of a running scan's results;
    frame_hz_max and tile_hz_max bound the image streams' encoding work whatever the clients ask for."""

    data_dir: Path
    host: str = "127.0.0.1"
    port: int = 8000
    calibration_dir: Path | None = None
    viewer_port: int | None = 8080
    snapshot_interval_s: float = 3.0
    frame_hz_max: float = 30.0
    tile_hz_max: float = 25.0
    jpeg_quality: int = 80

    @property
    def paths(self) -> DataDir:
        return DataDir(self.data_dir)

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
