"""A data disk that fills during a scan: the scan is stopped, what was written stays whole, the operator is told
in plain words, the server stays up, and once there is room again the final files and every held database record
are written; nothing is lost. The data directory is a small tmpfs filled by the test while a real server scans."""

from __future__ import annotations

import json
import subprocess
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np
import pytest

from server_harness import bring_to_ready, command, running_server, server_calibration_dir, state
from waiting import wait_until

__all__ = ["server_calibration_dir"]

DISK_MB = 96
LONG_SPIRAL = {"pattern": "spiral", "diameter_um": 1100.0, "speed_um_s": 1000.0}


@pytest.fixture()
def small_disk(tmp_path: Path) -> Iterator[Path]:
    """A tmpfs of DISK_MB mounted for the test (the machines that run the suite run it as root)."""
    mount_point = tmp_path / "disk"
    mount_point.mkdir()
    subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={DISK_MB}m", "tmpfs", str(mount_point)], check=True)
    try:
        yield mount_point
    finally:
        subprocess.run(["umount", "-l", str(mount_point)], check=False)


def _fill(path: Path) -> int:
    """Write zeros to path until the disk refuses; returns the bytes written."""
    written = 0
    chunk = bytes(1 << 20)
    with open(path, "wb", buffering=0) as file:
        try:
            while True:
                written += file.write(chunk)
        except OSError:
            pass
        try:
            while True:
                written += file.write(bytes(4096))
        except OSError:
            return written


def test_a_disk_that_fills_during_a_scan_stops_it_cleanly_and_loses_nothing(
    tmp_path: Path, small_disk: Path, server_calibration_dir: Path
) -> None:
    data = small_disk / "data"
    with running_server(
        tmp_path, calibration_dir=server_calibration_dir, data_dir=data, snapshot_interval_s=0.3
    ) as server:
        with server.client() as client:
            bring_to_ready(client)
            plan = client.post("/api/plans", json=LONG_SPIRAL).json()
            scan_id = command(client, "/api/scans", {"plan_id": plan["plan_id"]})["scan_id"]
            folder = data / "scans" / f"{scan_id:06d}"

            def snapshot_frames() -> int:
                try:
                    return json.loads((folder / "summary.json").read_text())["frames"]
                except (FileNotFoundError, json.JSONDecodeError):
                    return 0

            # A loaded machine delivers fewer frames and the scan slows for them (engine.scan_pacing): a generous
            # wait, for a snapshot with a mosaic in it.
            wait_until(lambda: snapshot_frames() >= 5, 120.0, "a snapshot with 5 frames", poll_s=0.1)
            filler = small_disk / "filler"
            assert _fill(filler) > 0

            # The scan stops by itself; the server stays up and answers.
            document = wait_until(
                lambda: (doc := state(client))["scan"] and doc["scan"]["status"] == "stopped" and doc,
                20.0,
                "the scan stopped for the full disk",
                poll_s=0.2,
            )
            assert document["storage"]["database_write_failures"] == 0
            # What is on the disk is the last whole snapshot: every file parses, no temporary is left.
            names = sorted(path.name for path in folder.iterdir())
            assert not [name for name in names if ".tmp-" in name], names
            partial = json.loads((folder / "summary.json").read_text())
            assert partial["partial"] is True and partial["frames"] >= 5
            png = cv2.imdecode(np.frombuffer((folder / "mosaic.png").read_bytes(), np.uint8), cv2.IMREAD_GRAYSCALE)
            assert png is not None and png.shape[0] > 100

            # Room again: the final files and the held records are written.
            filler.unlink()
            final = wait_until(
                lambda: (summary := json.loads((folder / "summary.json").read_text()))["partial"] is False and summary,
                30.0,
                "the final files once there is room",
                poll_s=0.2,
            )
            assert final["status"] == "stopped" and final["frames"] >= partial["frames"]
            events = client.get(f"/api/events?scan_id={scan_id}").json()
            codes = [event["code"] for event in events]
            assert codes[0] == "scan.started" and "scan.stopped" in codes and "storage.full" in codes
            full = next(event for event in events if event["code"] == "storage.full")
            assert full["message"].startswith("The data disk is full (")
            assert f"scan {scan_id} was stopped so that nothing more is lost" in full["message"]
            assert "make room on the disk and its final files are written" in full["message"]
            assert state(client)["storage"]["database_write_failures"] == 0
            listed = client.get(f"/api/scans/{scan_id}").json()
            assert listed["status"] == "stopped" and not listed["partial"]
    log = server.log_path.read_text(encoding="utf-8", errors="replace")
    assert "the data disk is full; the scan was stopped" in log and "Traceback" not in log, server.log_tail()
