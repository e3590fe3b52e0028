"""What survives the console server: after a SIGKILL during a scan and a restart, every finished scan is intact
and the killed one is marked interrupted with its partial results; scan ids continue; a graceful stop archives a
running scan as aborted; one server per data directory. Against real `endoscan serve` processes on loopback
(tests/server_harness.py)."""

from __future__ import annotations

import json
import signal

import cv2
import numpy as np

from endoscan.cli import main
from server_harness import (
    ENGINE_FAILURES,
    bring_to_ready,
    command,
    running_server,
    scan_completed,
    server_calibration_dir,
)
from waiting import wait_until

__all__ = ["server_calibration_dir"]

LONG_SPIRAL = {"pattern": "spiral", "diameter_um": 1100.0, "speed_um_s": 1000.0}
SMALL_SPIRAL = {"pattern": "spiral", "diameter_um": 300.0, "speed_um_s": 1000.0}


def _cli(capsys, *args: str) -> tuple[int, str, str]:
    """Run the endoscan command line in this process (what the console script runs): exit code, stdout, stderr."""
    capsys.readouterr()
    code = main(list(args))
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def test_a_restart_keeps_finished_scans_and_marks_a_killed_scan_interrupted(tmp_path, server_calibration_dir, capsys):
    """Also: a second server on the same data directory is refused, and a graceful stop aborts a running scan."""
    with running_server(tmp_path, calibration_dir=server_calibration_dir, snapshot_interval_s=0.5) as server:
        with server.client() as client:
            finished = scan_completed(client, SMALL_SPIRAL)
            finished_png = client.get(f"/api/scans/{finished['scan_id']}/mosaic.png").content
            # Read again after the download, which waited for the final results: a frame still in the image
            # pipeline when the scan ended can be counted after it.
            finished = client.get(f"/api/scans/{finished['scan_id']}").json()

            code, _, error = _cli(capsys, "serve", "--no-viewer", "--data-dir", str(server.data_dir), "--port", "0")
            assert code == 2 and "in use by another endoscan server" in error

            bring_to_ready(client)
            planned = client.post("/api/plans", json=LONG_SPIRAL).json()
            killed_id = command(client, "/api/scans", {"plan_id": planned["plan_id"]})["scan_id"]
            folder = server.data_dir / "scans" / f"{killed_id:06d}"

            def snapshot() -> tuple[int, int]:
                """The frames in the scan's newest snapshot on disk and when it was written (ns): its summary is
                written last, whole."""
                summary = folder / "summary.json"
                if not summary.is_file():
                    return 0, 0
                return json.loads(summary.read_text())["frames"], summary.stat().st_mtime_ns

            written_ns = wait_until(
                lambda: (newest := snapshot())[0] >= 100 and newest[1],
                30.0,
                "a snapshot of the running scan with 100 frames",
                poll_s=0.05,
            )
            # One snapshot more: the one before it is then in the database too, whenever the kill comes.
            wait_until(lambda: snapshot()[1] > written_ns, 10.0, "the next snapshot", poll_s=0.05)
        server.kill()
        partial_png = (folder / "mosaic.png").read_bytes()
        assert json.loads((folder / "summary.json").read_text())["partial"] is True

        server.restart()
        with server.client() as client:
            scans = {scan["scan_id"]: scan for scan in client.get("/api/scans").json()}
            kept = scans[finished["scan_id"]]
            assert kept["status"] == "completed" and not kept["partial"] and kept["frames"] == finished["frames"]
            assert client.get(f"/api/scans/{finished['scan_id']}/mosaic.png").content == finished_png

            interrupted = scans[killed_id]
            assert interrupted["status"] == "interrupted" and interrupted["partial"]
            assert interrupted["ended_at"] is not None and interrupted["frames"] >= 100
            assert set(interrupted["results"]) == {
                "mosaic.png",
                "mosaic.ome.tif",
                "trajectory.csv",
                "events.jsonl",
                "summary.json",
            }
            partial = client.get(f"/api/scans/{killed_id}/mosaic.png")
            assert partial.status_code == 200 and partial.content == partial_png
            mosaic = cv2.imdecode(np.frombuffer(partial.content, np.uint8), cv2.IMREAD_GRAYSCALE)
            assert mosaic.shape[0] > 300 and (mosaic > 0).mean() > 0.3
            summary = client.get(f"/api/scans/{killed_id}/summary.json").json()
            assert summary["status"] == "interrupted" and summary["partial"] is True
            events = client.get(f"/api/events?scan_id={killed_id}").json()
            assert events[0]["code"] == "scan.started" and events[0]["details"]["scan_id"] == killed_id
            assert any(event["code"] == "scan.interrupted" and event["scan_id"] == killed_id for event in events)

            # Scan ids go on from the last one recorded: an id names one scan for good.
            bring_to_ready(client)
            planned = client.post("/api/plans", json=LONG_SPIRAL).json()
            next_id = command(client, "/api/scans", {"plan_id": planned["plan_id"]})["scan_id"]
            assert next_id == killed_id + 1
            wait_until(
                lambda: client.get(f"/api/scans/{next_id}").json()["frames"] >= 50,
                20.0,
                f"scan {next_id} recording 50 frames",
                poll_s=0.2,
            )

        # A service stop (SIGTERM, as systemd sends it; Ctrl-C is how every other test stops its server) is graceful:
        # the running scan ends as aborted, with final results.
        assert server.stop(signal_number=signal.SIGTERM) == 0
        folder = server.data_dir / "scans" / f"{next_id:06d}"
        summary = json.loads((folder / "summary.json").read_text())
        assert summary["status"] == "aborted" and summary["partial"] is False
        assert (folder / "mosaic.ome.tif").is_file()
    print("engine failures retried:", ENGINE_FAILURES)


def test_listening_beyond_loopback_needs_tokens(tmp_path, capsys):
    code, _, error = _cli(capsys, "serve", "--data-dir", str(tmp_path / "data"), "--host", "0.0.0.0", "--port", "0")
    assert code == 2
    assert "refusing to listen on 0.0.0.0" in error and "endoscan token add" in error


def test_token_commands_add_list_and_remove_users(tmp_path, capsys):
    def token(*args: str) -> tuple[int, str, str]:
        return _cli(capsys, "token", *args, "--data-dir", str(tmp_path))

    code, out, _ = token("add", "ci", "--role", "automation", "--may-fire")
    assert code == 0
    secret = out.splitlines()[-1]
    assert len(secret) >= 40 and secret not in (tmp_path / "tokens.json").read_text()
    _, listed, _ = token("list")
    assert "ci" in listed and "automation" in listed and "may fire" in listed
    code, _, error = token("add", "ci", "--role", "observer")
    assert code == 2 and "already has a token" in error
    assert token("remove", "ci")[0] == 0
    assert "ci" not in token("list")[1]
