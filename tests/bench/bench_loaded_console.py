"""The console on a busy machine: does it start, calibrate phi and complete scans with no spurious fault?

A stress process loads every core (Debian's `stress-ng --cpu N`, or N busy Python processes when stress-ng is not
installed) for the whole run. Each try starts `endoscan serve` afresh, as in the theatre, on the shipped instrument
configuration (its CAN timing, not the tests' tolerant one), with a new data directory, then does the operator's
procedure over REST once, with no retry: connect and power on (homing), the darkfield with the probe lifted, phi,
then --scans 1.1 mm spirals at 1 mm/s. A try is clean when every step succeeded the first time and the event log
holds no fault. Per try it prints the start time, the phi result, each scan's outcome with the frames it received
(against its duration at the probe's rate) and its coverage, and the warnings the engine gave (`control.late`,
`laser.watchdog_late`, `scan.slowed`, ...): a busy host must degrade with a warning, not fault.

    python tests/bench/bench_loaded_console.py [--tries 10] [--scans 3] [--stress-cores 2] [--no-stress]
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import httpx

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from endoscan.configuration import DEFAULT_CONFIG_PATH  # noqa: E402
from server_harness import ENGINE_FAILURES, command, current_state, running_server, state, wait_for  # noqa: E402

PLAN = {"pattern": "spiral", "diameter_um": 1100.0, "speed_um_s": 1000.0}
PROBE_FPS = 120.0
STEP_TIMEOUT_S = 120.0
WARNING_CODES = {
    "control.late",
    "camera.late",
    "deadline.late",
    "laser.watchdog_late",
    "scan.slowed",
    "storage.full",
}
"""The engine's warnings: a busy host slows or delays it, and it goes on."""


@dataclass
class Try:
    """What one try did; `failures` is empty for a clean try."""

    start_s: float | None = None
    phi: str = "-"
    scans: list[str] = field(default_factory=list)
    failures: list[str] = field(default_factory=list)
    warnings: Counter[str] = field(default_factory=Counter)
    faults: list[str] = field(default_factory=list)


def start_stress(cores: int) -> list[subprocess.Popen[bytes]]:
    """Load `cores` cores until stopped: stress-ng if installed, else busy Python loops."""
    if shutil.which("stress-ng"):
        return [subprocess.Popen(["stress-ng", "--cpu", str(cores), "--quiet"])]
    burn = [sys.executable, "-c", "while True: pass"]
    return [subprocess.Popen(burn) for _ in range(cores)]


def stop_stress(processes: list[subprocess.Popen[bytes]]) -> None:
    for process in processes:
        process.terminate()
    for process in processes:
        process.wait(10.0)


def _step(outcome: Try, what: str, client: httpx.Client, path: str, until: str, body: dict | None = None) -> bool:
    """POST a command and wait for the instrument to leave `until`; a refusal or a fault is this try's failure."""
    response = client.post(path, json=body)
    if response.status_code != 200:
        outcome.failures.append(f"{what}: {response.status_code} {response.text[:160]}")
        return False
    document = wait_for(client, lambda s: current_state(s) != until, STEP_TIMEOUT_S, what)
    if current_state(document) == "fault":
        outcome.failures.append(f"{what}: fault: {document['state']['fault_cause']}")
        return False
    return True


def _procedure(outcome: Try, client: httpx.Client, scans: int) -> None:
    """The operator's procedure once, stopping at the first thing that fails."""
    command(client, "/api/lease/take")
    if not _step(outcome, "connect", client, "/api/instrument/connect", "disconnected"):
        return
    if not _step(outcome, "power on and home", client, "/api/instrument/power_on", "homing"):
        return
    command(client, "/api/sim/probe", {"lifted": True})
    try:
        if not _step(outcome, "darkfield", client, "/api/calibration/background", "calibrating"):
            return
    finally:
        command(client, "/api/sim/probe", {"lifted": False})
    if not _step(outcome, "phi calibration", client, "/api/calibration/phi", "calibrating"):
        return
    if not state(client)["calibration"]["phi"]:
        failed = client.get("/api/events?limit=10000").json()
        reasons = [event["message"] for event in failed if event["code"] == "calibration.phi_failed"]
        outcome.phi = "refused"
        outcome.failures.append(f"phi calibration: {reasons[-1] if reasons else 'refused'}"[:240])
        return
    outcome.phi = "ok"
    for _ in range(scans):
        planned = client.post("/api/plans", json=PLAN)
        started = client.post("/api/scans", json={"plan_id": planned.json()["plan_id"]})
        if started.status_code != 200:
            outcome.failures.append(f"scan start: {started.status_code} {started.text[:160]}")
            return
        scan_id = started.json()["scan_id"]
        deadline = time.monotonic() + STEP_TIMEOUT_S
        while True:
            scan = client.get(f"/api/scans/{scan_id}").json()
            if scan["status"] not in ("approaching", "running", "paused") or time.monotonic() > deadline:
                break
            time.sleep(0.25)
        expected = (scan["duration_s"] or 0.0) * PROBE_FPS
        outcome.scans.append(
            f"{scan['status']} {scan['frames']}/{expected:.0f} frames {scan['coverage_mm2'] or 0.0:.2f} mm2"
        )
        if scan["status"] != "completed":
            outcome.failures.append(f"scan {scan_id}: {scan['status']}: {state(client)['state'].get('fault_cause')}")
            return
        wait_for(client, lambda s: current_state(s) == "ready", STEP_TIMEOUT_S, "ready after the scan")


def _read_events(outcome: Try, client: httpx.Client) -> None:
    for event in client.get("/api/events?limit=10000").json():
        if event["kind"] == "fault":
            outcome.faults.append(event["message"][:160])
        elif event["code"] in WARNING_CODES:
            outcome.warnings[event["code"]] += 1


def run_try(scratch: Path, scans: int) -> Try:
    outcome = Try()
    restarts_before = len(ENGINE_FAILURES)
    started = time.monotonic()
    try:
        with running_server(scratch, config=DEFAULT_CONFIG_PATH) as server:
            outcome.start_s = time.monotonic() - started
            with server.client(timeout_s=60.0) as client:
                try:
                    _procedure(outcome, client, scans)
                except AssertionError as error:  # a step that did not end in time
                    outcome.failures.append(str(error)[:200])
                _read_events(outcome, client)
    except Exception as error:  # the server did not start (or died): the try failed, the bench goes on
        outcome.failures.append(f"{type(error).__name__}: {error}"[:200])
    # running_server starts the server again when the simulated instrument did not come up in time: a failure here
    outcome.failures += ENGINE_FAILURES[restarts_before:]
    if outcome.faults and not any(f.startswith("fault") for f in outcome.failures):
        outcome.failures.append(f"fault events: {outcome.faults}")
    return outcome


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tries", type=int, default=10)
    parser.add_argument("--scans", type=int, default=3)
    parser.add_argument("--stress-cores", type=int, default=os.cpu_count() or 2)
    parser.add_argument("--no-stress", action="store_true", help="the same procedure on the machine as it is")
    args = parser.parse_args()
    stress = [] if args.no_stress else start_stress(args.stress_cores)
    tool = "none" if args.no_stress else ("stress-ng" if shutil.which("stress-ng") else "busy Python loops")
    print(f"load: {tool} on {0 if args.no_stress else args.stress_cores} of {os.cpu_count()} cores")
    outcomes = []
    try:
        for index in range(args.tries):
            with tempfile.TemporaryDirectory(prefix="bench-loaded-") as scratch:
                outcome = run_try(Path(scratch), args.scans)
            outcomes.append(outcome)
            load = os.getloadavg()[0]
            start = "-" if outcome.start_s is None else f"{outcome.start_s:.1f} s"
            warnings = ", ".join(f"{code} x{count}" for code, count in sorted(outcome.warnings.items())) or "none"
            verdict = "clean" if not outcome.failures else "FAILED"
            print(
                f"try {index + 1}: {verdict}; start {start}, phi {outcome.phi}, scans [{'; '.join(outcome.scans)}], "
                f"load {load:.1f}, warnings: {warnings}",
                flush=True,
            )
            for failure in outcome.failures:
                print("    ", failure, flush=True)
    finally:
        stop_stress(stress)
    clean = sum(1 for outcome in outcomes if not outcome.failures)
    starts = sorted(outcome.start_s for outcome in outcomes if outcome.start_s is not None)
    print(f"clean tries: {clean} of {len(outcomes)}")
    if starts:
        print(f"console start: median {starts[len(starts) // 2]:.1f} s, max {starts[-1]:.1f} s")


if __name__ == "__main__":
    main()
