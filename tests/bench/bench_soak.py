"""Soak: scans back to back for a long time while clients connect and drop at random; does anything grow or get lost?

Starts `endoscan serve` (a subprocess, as in production) with a surgeon and N observers. The surgeon runs 1.1 mm
spirals one after the other over REST; each observer opens the state, telemetry and image streams for a random 5-60 s,
then drops them (half the time without a closing handshake, as a tablet that leaves the network does) and comes
back after 0-5 s. Every --sample-s the bench prints the server's resident memory (its process and its process
group: the simulated instrument and the image worker), its open file descriptors and threads, the scans completed
and faulted so far, fault events, and the frames the last scan received against its duration at the probe's rate.
At the end: first against last sample, and the growth per hour.

    python tests/bench/bench_soak.py [--minutes 30] [--observers 10] [--sample-s 30] [--calibration-dir DIR]
"""

from __future__ import annotations

import argparse
import asyncio
import random
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from websockets.asyncio.client import connect

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from server_harness import (  # noqa: E402
    ENGINE_FAILURES,
    _alive,
    _group_members,
    bring_to_ready,
    calibrate_until_done,
    running_server,
    state,
)

PLAN = {"pattern": "spiral", "diameter_um": 1100.0, "speed_um_s": 1000.0}
PROBE_FPS = 120.0


@dataclass
class Scans:
    """What the surgeon's thread did; read by the sampler."""

    completed: int = 0
    ended_otherwise: list[str] = field(default_factory=list)
    last_frames: int | None = None
    last_duration_s: float | None = None
    frames_fraction: list[float] = field(default_factory=list)


@dataclass
class Sample:
    t_s: float
    rss_server_mb: float
    rss_group_mb: float
    fds: int
    threads: int
    completed: int
    faulted: int
    fault_events: int
    connections: int


def _status_field(pid: int, name: str) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith(name + ":"):
            return int(line.split()[1])
    return 0


def _measure(server_pid: int) -> tuple[float, float, int, int]:
    group = [pid for pid in _group_members(server_pid) if _alive(pid)]
    rss_server_mb = _status_field(server_pid, "VmRSS") / 1024
    rss_group_mb = sum(_status_field(pid, "VmRSS") for pid in group) / 1024
    fds = len(list(Path(f"/proc/{server_pid}/fd").iterdir()))
    threads = _status_field(server_pid, "Threads")
    return rss_server_mb, rss_group_mb, fds, threads


def _run_scans(server, scans: Scans, stop: threading.Event) -> None:
    """The surgeon: spirals back to back; a scan that does not complete is counted and the instrument recovered."""
    with server.client("alice", timeout_s=60.0) as alice:
        while not stop.is_set():
            try:
                bring_to_ready(alice)
                plan = alice.post("/api/plans", json=PLAN).json()
                started = alice.post("/api/scans", json={"plan_id": plan["plan_id"]})
                if started.status_code != 200:
                    scans.ended_otherwise.append(f"start refused: {started.text[:120]}")
                    time.sleep(1.0)
                    continue
                scan_id = started.json()["scan_id"]
                deadline = time.monotonic() + 180.0
                while time.monotonic() < deadline and not stop.is_set():
                    scan = alice.get(f"/api/scans/{scan_id}").json()
                    if scan["status"] not in ("approaching", "running", "paused"):
                        break
                    time.sleep(0.5)
                if scan["status"] == "completed":
                    scans.completed += 1
                    scans.last_frames, scans.last_duration_s = scan["frames"], scan["duration_s"]
                    if scan["duration_s"]:
                        scans.frames_fraction.append(scan["frames"] / (scan["duration_s"] * PROBE_FPS))
                elif not stop.is_set():
                    scans.ended_otherwise.append(f"scan {scan_id}: {scan['status']}")
            except Exception as error:  # the soak goes on; what went wrong is counted and printed
                scans.ended_otherwise.append(f"{type(error).__name__}: {error}"[:160])
                time.sleep(1.0)


async def _observer(server, name: str, rng: random.Random, stop: asyncio.Event, counts: dict[str, int]) -> None:
    """Connect to every stream for a while, drop, come back; forever until stop."""
    while not stop.is_set():
        urls = [await asyncio.to_thread(server.ws_url, channel, name) for channel in ("state", "telemetry", "images")]
        sockets = []
        try:
            for url in urls:
                sockets.append(await connect(url, max_size=None))
            counts["connections"] += 1
            until = time.monotonic() + rng.uniform(5.0, 60.0)
            while time.monotonic() < until and not stop.is_set():
                for websocket in sockets:
                    try:
                        await asyncio.wait_for(websocket.recv(), 0.05)
                        counts["messages"] += 1
                    except TimeoutError:
                        pass
        except Exception:
            counts["connect_failures"] += 1
        finally:
            abrupt = rng.random() < 0.5
            for websocket in sockets:
                if abrupt:
                    websocket.transport.abort()  # gone without a closing handshake
                else:
                    await websocket.close()
        await asyncio.sleep(rng.uniform(0.0, 5.0))


async def _observers(server, names: list[str], stop: asyncio.Event, counts: dict[str, int]) -> None:
    tasks = [
        asyncio.create_task(_observer(server, name, random.Random(index), stop, counts))
        for index, name in enumerate(names)
    ]
    await asyncio.gather(*tasks, return_exceptions=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--minutes", type=float, default=30.0)
    parser.add_argument("--observers", type=int, default=10)
    parser.add_argument("--sample-s", type=float, default=30.0)
    parser.add_argument("--calibration-dir", type=Path, help="an existing calibration (default: make one)")
    args = parser.parse_args()
    names = [f"observer{index}" for index in range(args.observers)]
    users = {"alice": "surgeon", **{name: "observer" for name in names}}
    with tempfile.TemporaryDirectory(prefix="bench-soak-") as scratch:
        base = Path(scratch)
        calibration_dir = args.calibration_dir or base / "calibration"
        with running_server(base, tokens=users, calibration_dir=calibration_dir, snapshot_interval_s=3.0) as server:
            with server.client("alice") as alice:
                if not state(alice)["calibration"]["phi"]:
                    calibrate_until_done(alice)
            scans = Scans()
            stop_scans = threading.Event()
            counts = {"connections": 0, "messages": 0, "connect_failures": 0}
            stop_clients = asyncio.Event()
            loop = asyncio.new_event_loop()
            clients = threading.Thread(
                target=loop.run_until_complete, args=(_observers(server, names, stop_clients, counts),), daemon=True
            )
            surgeon = threading.Thread(target=_run_scans, args=(server, scans, stop_scans), daemon=True)
            clients.start()
            surgeon.start()
            samples: list[Sample] = []
            started = time.monotonic()
            print(
                "   t_s  rss_server_MB  rss_group_MB  fds  threads  scans_ok  scans_not_ok  fault_events  "
                "connections  last_scan_frames/expected"
            )
            with server.client("alice") as reader:
                while time.monotonic() - started < args.minutes * 60.0:
                    time.sleep(args.sample_s)
                    rss_server, rss_group, fds, threads = _measure(server.process.pid)
                    faults = reader.get("/api/events?limit=10000").json()
                    fault_events = sum(1 for event in faults if event["kind"] == "fault")
                    sample = Sample(
                        time.monotonic() - started,
                        rss_server,
                        rss_group,
                        fds,
                        threads,
                        scans.completed,
                        len(scans.ended_otherwise),
                        fault_events,
                        counts["connections"],
                    )
                    samples.append(sample)
                    expected = (scans.last_duration_s or 0.0) * PROBE_FPS
                    frames = "-" if scans.last_frames is None else f"{scans.last_frames}/{expected:.0f}"
                    print(
                        f"{sample.t_s:6.0f}  {rss_server:13.1f}  {rss_group:12.1f}  {fds:3d}  {threads:7d}  "
                        f"{sample.completed:8d}  {sample.faulted:12d}  {fault_events:12d}  {sample.connections:11d}  "
                        f"{frames}",
                        flush=True,
                    )
            stop_scans.set()
            loop.call_soon_threadsafe(stop_clients.set)
            surgeon.join(timeout=200.0)
            clients.join(timeout=120.0)
    if len(samples) >= 2:
        first, last = samples[0], samples[-1]
        hours = (last.t_s - first.t_s) / 3600.0
        print(
            f"over {last.t_s / 60:.1f} min: server RSS {first.rss_server_mb:.0f} -> {last.rss_server_mb:.0f} MB "
            f"({(last.rss_server_mb - first.rss_server_mb) / hours:+.0f} MB/h), group RSS {first.rss_group_mb:.0f} -> "
            f"{last.rss_group_mb:.0f} MB, fds {first.fds} -> {last.fds}, threads {first.threads} -> {last.threads}"
        )
    fractions = sorted(scans.frames_fraction)
    if fractions:
        print(
            f"scans completed {scans.completed}; frames received per scan / duration x {PROBE_FPS:.0f} fps: "
            f"min {fractions[0]:.2f}, median {fractions[len(fractions) // 2]:.2f}"
        )
    print(
        f"client connections {counts['connections']} (failed {counts['connect_failures']}), messages "
        f"{counts['messages']}; scans that did not complete: {len(scans.ended_otherwise)}"
    )
    for line in scans.ended_otherwise:
        print("  ", line)
    if ENGINE_FAILURES:
        print("engine failures retried:", *ENGINE_FAILURES, sep="\n  ")


if __name__ == "__main__":
    main()
