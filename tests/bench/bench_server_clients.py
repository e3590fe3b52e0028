"""The console server under load: a live scan with one controlling client and 10 observers on WebSockets.

Starts `endoscan serve` (a subprocess, as in production; tests/server_harness.py) on a calibration made first,
then runs the same spiral twice: once with no client connected, once with 11 clients, each on /ws/state,
/ws/telemetry and /ws/images (live frames at the default 15 Hz and every mosaic tile). Prints, for each run, the
control loop's lateness p50/p99 and missed ticks over its statistics window (the last 10 s, inside the scan: the
spiral lasts longer), and for the run with clients each client's telemetry rate, frame rate and tile rate, and the
delay from a frame's acquisition (middle of its exposure) to the tile showing it arriving at the client, p50/p95
over all clients: from the newest frame a tile shows, and from the oldest frame inserted since the previous batch
(the worst case). The clients run in this process on the same 2 cores as the server.

    python tests/bench/bench_server_clients.py [--diameter-um 1500] [--observers 10] [--calibration-dir DIR]
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import statistics
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from websockets.asyncio.client import connect

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from server.messages import unpack  # noqa: E402
from server_harness import (  # noqa: E402
    ENGINE_FAILURES,
    _alive,
    _group_members,
    bring_to_ready,
    calibrate_until_done,
    running_server,
    scan_completed,
    state,
)


@dataclass
class ClientFigures:
    """What one client received while the scan ran."""

    name: str
    telemetry: int = 0
    frames: int = 0
    tiles: int = 0
    dropped: int = 0
    tile_delay_s: list[float] = field(default_factory=list)
    tile_worst_delay_s: list[float] = field(default_factory=list)
    engine_part_s: list[float] = field(default_factory=list)
    server_part_s: list[float] = field(default_factory=list)


async def _telemetry(url: str, figures: ClientFigures, stop: asyncio.Event) -> None:
    async with connect(url) as websocket:
        while not stop.is_set():
            try:
                message = await asyncio.wait_for(websocket.recv(), 0.5)
            except TimeoutError:
                continue
            if '"telemetry"' in message[:40]:
                figures.telemetry += 1


async def _images(url: str, figures: ClientFigures, epoch_perf_s: float, stop: asyncio.Event) -> None:
    async with connect(url, max_size=None) as websocket:
        while not stop.is_set():
            try:
                message = await asyncio.wait_for(websocket.recv(), 0.5)
            except TimeoutError:
                continue
            now = time.perf_counter()
            if isinstance(message, str):
                figures.dropped += json.loads(message).get("count", 0)
                continue
            header, _ = unpack(message)
            if header["kind"] == "frame":
                figures.frames += 1
            elif header["kind"] == "tile":
                figures.tiles += 1
                if header["t_acq_s"] is not None:
                    figures.tile_delay_s.append(now - (epoch_perf_s + header["t_acq_s"]))
                if header["t_acq_s"] is not None and header["t_server_s"] is not None:
                    figures.engine_part_s.append(header["t_server_s"] - header["t_acq_s"])
                    figures.server_part_s.append(now - (epoch_perf_s + header["t_server_s"]))
                if header["t_acq_first_s"] is not None:
                    figures.tile_worst_delay_s.append(now - (epoch_perf_s + header["t_acq_first_s"]))


async def _state(url: str, stop: asyncio.Event) -> None:
    async with connect(url, max_size=None) as websocket:
        while not stop.is_set():
            try:
                await asyncio.wait_for(websocket.recv(), 0.5)
            except TimeoutError:
                continue


async def _scan_with_clients(server, plan: dict, observers: int, epoch_perf_s: float) -> tuple[dict, list, float]:
    names = ["alice"] + [f"observer{index}" for index in range(observers)]
    figures = {name: ClientFigures(name) for name in names}
    stop = asyncio.Event()
    tasks = []
    for name in names:
        tasks += [
            asyncio.create_task(_state(server.ws_url("state", name), stop)),
            asyncio.create_task(_telemetry(server.ws_url("telemetry", name), figures[name], stop)),
            asyncio.create_task(_images(server.ws_url("images", name), figures[name], epoch_perf_s, stop)),
        ]
    await asyncio.sleep(2.0)
    for each in figures.values():
        each.telemetry = each.frames = each.tiles = each.dropped = 0
    started = time.monotonic()
    with server.client("alice") as alice:
        scan = await asyncio.to_thread(scan_completed, alice, plan, 3, 120.0)
        elapsed_s = time.monotonic() - started
        timing = state(alice)["timing"]
    stop.set()
    await asyncio.gather(*tasks, return_exceptions=True)
    return {"scan": scan, "timing": timing}, list(figures.values()), elapsed_s


def _cpu_s(pid: int) -> float:
    """CPU time (user + system) a process has used so far, all its threads."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


class CpuMeter:
    """CPU used over a phase by the server's process, the rest of its process group (the simulated instrument's
    process, the image pipeline's worker) and this process (the clients), as a percentage of one core."""

    def __init__(self, server_pid: int) -> None:
        self._server_pid = server_pid
        self._start = self._sample()

    def _sample(self) -> tuple[float, float, float, float]:
        group = [pid for pid in _group_members(self._server_pid) if pid != self._server_pid]
        return (
            time.monotonic(),
            _cpu_s(self._server_pid),
            sum(_cpu_s(pid) for pid in group if _alive(pid)),
            _cpu_s(os.getpid()),
        )

    def report(self) -> str:
        end = self._sample()
        elapsed_s = end[0] - self._start[0]
        server, children, clients = ((end[i] - self._start[i]) / elapsed_s * 100.0 for i in (1, 2, 3))
        return (
            f"CPU: server process {server:.0f} %, its simulator and image worker {children:.0f} %, "
            f"clients {clients:.0f} % of a core"
        )


def _percentiles_ms(values: list[float]) -> str:
    if not values:
        return "none"
    data = np.array(values) * 1e3
    return f"p50 {np.percentile(data, 50):.1f} ms, p95 {np.percentile(data, 95):.1f} ms (n={len(data)})"


def _timing_line(label: str, timing: dict) -> str:
    return (
        f"{label}: lateness p50 {timing['lateness_p50_us']:.0f} us, p99 {timing['lateness_p99_us']:.0f} us, "
        f"max {timing['lateness_max_us']:.0f} us; missed {timing['ticks_missed']} of {timing['ticks_run']} "
        f"ticks so far; {timing['scheduler']}"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--diameter-um", type=float, default=1500.0, help="spiral diameter (1500 um: 11 s)")
    parser.add_argument("--speed-um-s", type=float, default=1000.0)
    parser.add_argument("--observers", type=int, default=10)
    parser.add_argument("--calibration-dir", type=Path, help="an existing calibration (default: make one)")
    args = parser.parse_args()
    plan = {"pattern": "spiral", "diameter_um": args.diameter_um, "speed_um_s": args.speed_um_s}
    users = {"alice": "surgeon", **{f"observer{index}": "observer" for index in range(args.observers)}}
    with tempfile.TemporaryDirectory(prefix="bench-server-") as scratch:
        base = Path(scratch)
        calibration_dir = args.calibration_dir or base / "calibration"
        with running_server(base, tokens=users, calibration_dir=calibration_dir, snapshot_interval_s=3.0) as server:
            with server.client("alice") as alice:
                if not state(alice)["calibration"]["phi"]:
                    calibrate_until_done(alice)
                bring_to_ready(alice)
                epoch_perf_s = state(alice)["clock"]["epoch_perf_s"]
                meter = CpuMeter(server.process.pid)
                alone = scan_completed(alice, plan, 3, 120.0)
                alone_timing = state(alice)["timing"]
                alone_cpu = meter.report()
            meter = CpuMeter(server.process.pid)
            with_clients, figures, elapsed_s = asyncio.run(
                _scan_with_clients(server, plan, args.observers, epoch_perf_s)
            )
            clients_cpu = meter.report()
    duration_s = with_clients["scan"]["duration_s"] or elapsed_s
    print(
        f"scan: {plan['diameter_um']:.0f} um spiral at {plan['speed_um_s']:.0f} um/s, {duration_s:.1f} s; "
        f"frames {alone['frames']} without clients, {with_clients['scan']['frames']} with"
    )
    print(_timing_line("control loop, no client", alone_timing))
    print(f"  {alone_cpu}")
    print(_timing_line(f"control loop, 1 + {args.observers} clients", with_clients["timing"]))
    print(f"  {clients_cpu}")
    print(f"per client over {elapsed_s:.1f} s (scan command to its end):")
    for each in figures:
        print(
            f"  {each.name:<11} telemetry {each.telemetry / elapsed_s:5.1f} Hz, frames {each.frames / elapsed_s:5.1f}"
            f" Hz, tiles {each.tiles / elapsed_s:6.1f} /s, dropped {each.dropped}"
        )
    newest = [delay for each in figures for delay in each.tile_delay_s]
    worst = [delay for each in figures for delay in each.tile_worst_delay_s]
    print(f"frame acquisition to tile at the client, newest frame shown: {_percentiles_ms(newest)}")
    print(f"frame acquisition to tile at the client, oldest frame since the previous batch: {_percentiles_ms(worst)}")
    print(
        "  of which acquisition to the mosaic update reaching the server (engine): "
        f"{_percentiles_ms([d for each in figures for d in each.engine_part_s])}"
    )
    print(
        "  and from there to the tile at the client (server, encoding, network): "
        f"{_percentiles_ms([d for each in figures for d in each.server_part_s])}"
    )
    for label, timing in (("no client", alone_timing), ("with clients", with_clients["timing"])):
        print(
            f"engine frame to servo correction, {label}: p50 {timing['frame_to_correction_p50_ms']:.1f} ms, "
            f"p95 {timing['frame_to_correction_p95_ms']:.1f} ms"
        )
    rates = [each.telemetry / elapsed_s for each in figures]
    print(f"telemetry rate over clients: min {min(rates):.1f} Hz, median {statistics.median(rates):.1f} Hz")
    if ENGINE_FAILURES:
        print("engine failures retried:", *ENGINE_FAILURES, sep="\n  ")


if __name__ == "__main__":
    main()
