"""A scan's folder has one writer at a time and every file in it is whole: downloads hammering a scan from its first
moment to a graceful stop mid-scan leave no failed write, no temporary file and no half file; what a writer killed
mid-write leaves behind is removed when the scan is next looked at. Against a real `endoscan serve` process."""

from __future__ import annotations

import json
import signal
import threading
from pathlib import Path

import httpx
import tifffile

from server.results import mark_interrupted
from server_harness import bring_to_ready, command, running_server, server_calibration_dir
from waiting import wait_until

__all__ = ["server_calibration_dir"]

SPIRAL = {"pattern": "spiral", "diameter_um": 1100.0, "speed_um_s": 1000.0}
DOWNLOADS = ("mosaic.png", "events.jsonl", "summary.json", "trajectory.csv", "mosaic.ome.tif")


def _download_until(client: httpx.Client, scan_id: int, stop: threading.Event, statuses: list[int]) -> None:
    """Ask for every result file of the scan in turn until told to stop (the server may go away under it)."""
    while not stop.is_set():
        for name in DOWNLOADS:
            try:
                statuses.append(client.get(f"/api/scans/{scan_id}/{name}").status_code)
            except httpx.TransportError:
                return


def test_downloads_from_a_scans_first_moment_to_a_stop_mid_scan_leave_whole_files(tmp_path, server_calibration_dir):
    with running_server(tmp_path, calibration_dir=server_calibration_dir, snapshot_interval_s=0.2) as server:
        with server.client() as client:
            bring_to_ready(client)
            plan = client.post("/api/plans", json=SPIRAL).json()
            stop = threading.Event()
            statuses: list[int] = []
            clients = [server.client() for _ in range(3)]
            scan_id = command(client, "/api/scans", {"plan_id": plan["plan_id"]})["scan_id"]
            # Downloads start the moment the scan exists: the request that started it and the archiver woken by its
            # start event register it at the same time.
            threads = [
                threading.Thread(target=_download_until, args=(each, scan_id, stop, statuses)) for each in clients
            ]
            for thread in threads:
                thread.start()
            wait_until(
                lambda: client.get(f"/api/scans/{scan_id}").json()["frames"] >= 150,
                40.0,
                f"scan {scan_id} recording 150 frames",
                poll_s=0.2,
            )
            # A graceful stop while the downloads go on: the running scan is aborted and archived, final.
            assert server.stop(signal_number=signal.SIGTERM) == 0
            stop.set()
            for thread in threads:
                thread.join(timeout=30.0)
            for each in clients:
                each.close()

    log = server.log_path.read_text(encoding="utf-8", errors="replace")
    assert "scan archiving failed" not in log and "Traceback" not in log, server.log_tail()
    assert len(statuses) > 20 and set(statuses) <= {200, 404}, sorted(set(statuses))
    assert statuses.count(200) > 20
    folder = server.data_dir / "scans" / f"{scan_id:06d}"
    assert sorted(path.name for path in folder.iterdir()) == sorted(DOWNLOADS)
    summary = json.loads((folder / "summary.json").read_text())
    assert summary["status"] == "aborted" and summary["partial"] is False and summary["frames"] >= 150
    events = [json.loads(line) for line in (folder / "events.jsonl").read_text().splitlines()]
    assert events[0]["code"] == "scan.started" and events[-1]["code"] == "scan.aborted"
    rows = (folder / "trajectory.csv").read_text().splitlines()
    assert len(rows) > 100 and all(row.count(",") == rows[0].count(",") for row in rows)
    with tifffile.TiffFile(folder / "mosaic.ome.tif") as tiff:
        assert tiff.is_ome and tiff.pages[0].shape[0] > 300


def test_a_scan_interrupted_mid_write_loses_its_temporaries_and_keeps_its_results(tmp_path: Path):
    """What a server killed while writing leaves: its temporaries go when the scan is marked interrupted, the last
    whole files stay."""
    folder = tmp_path / "scans" / "000007"
    folder.mkdir(parents=True)
    (folder / "mosaic.png").write_bytes(b"whole")
    (folder / "summary.json").write_text(json.dumps({"scan_id": 7, "frames": 300, "status": "running"}))
    (folder / ".events.tmp-4242-17.jsonl").write_text('{"half": ')
    (folder / ".mosaic.tmp-4242-18.png").write_bytes(b"half")
    mark_interrupted(
        [{"id": 7, "results_dir": str(folder), "snapshot_at": 1000.0, "started_at": 990.0, "created_at": 989.0}]
    )
    assert sorted(path.name for path in folder.iterdir()) == ["mosaic.png", "summary.json"]
    assert (folder / "mosaic.png").read_bytes() == b"whole"
    summary = json.loads((folder / "summary.json").read_text())
    assert summary == {"scan_id": 7, "frames": 300, "status": "interrupted", "partial": True, "ended_at": 1000.0}
