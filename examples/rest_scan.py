"""A test harness that automates a whole scan over the console server's REST API (standard library only).

Start the server (`endoscan serve`), then:

    python examples/rest_scan.py [--url http://127.0.0.1:8000] [--token TOKEN] [--diameter-um 1100] [--out DIR]

It takes the control lease, brings the instrument to ready (connect, power on and home), calibrates if the
probe has no calibration yet (darkfield with the simulated probe lifted, then phi), plans a spiral and prints the
estimate, starts the scan, follows it to its end, downloads its results (mosaic PNG and OME-TIFF, trajectory,
events, summary) into DIR and releases the lease. Exit status 0 when the scan completed, 1 when it ended otherwise
(stopped, aborted, faulted), 2 when the server refused a step (the reason is printed). A token is needed when the
server has tokens configured (`endoscan token add NAME --role automation`); ENDOSCAN_TOKEN is read too.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
import urllib.error
import urllib.request
from pathlib import Path

RESULTS = ("mosaic.png", "mosaic.ome.tif", "trajectory.csv", "events.jsonl", "summary.json")


class Refused(Exception):
    """The server said no; the message is its status and reason."""


class Console:
    """The few calls a harness needs: JSON in, JSON (or bytes) out, the bearer token on every request."""

    def __init__(self, url: str, token: str | None) -> None:
        self.url = url.rstrip("/")
        self.headers = {"Authorization": f"Bearer {token}"} if token else {}

    def request(self, method: str, path: str, body: dict | None = None, raw: bool = False):
        data = None if body is None else json.dumps(body).encode()
        headers = {**self.headers, **({"Content-Type": "application/json"} if data else {})}
        request = urllib.request.Request(self.url + path, data=data, method=method, headers=headers)
        try:
            with urllib.request.urlopen(request, timeout=30) as response:
                content = response.read()
        except urllib.error.HTTPError as error:
            detail = json.loads(error.read() or b"{}").get("detail")
            reason = detail.get("reason") if isinstance(detail, dict) else detail
            raise Refused(f"{method} {path}: {error.code} {reason}") from None
        return content if raw else json.loads(content)

    def get(self, path: str):
        return self.request("GET", path)

    def post(self, path: str, body: dict | None = None):
        return self.request("POST", path, body)

    def state(self) -> str:
        return self.get("/api/state")["state"]["current"]

    def wait_while(self, states: tuple[str, ...], timeout_s: float) -> str:
        deadline = time.monotonic() + timeout_s
        while (current := self.state()) in states:
            if time.monotonic() > deadline:
                raise Refused(f"still {current} after {timeout_s:g} s")
            time.sleep(0.2)
        return current


def bring_to_ready(console: Console) -> None:
    current = console.state()
    if current in ("fault", "estop"):
        console.post("/api/instrument/reset")
        current = "idle"
    if current == "disconnected":
        console.post("/api/instrument/connect")
        current = "idle"
    if current == "idle":
        console.post("/api/instrument/power_on")
    if console.wait_while(("homing",), 30.0) != "ready":
        raise Refused(f"the instrument is {console.state()}, not ready")


def calibrate_if_needed(console: Console) -> None:
    calibration = console.get("/api/state")["calibration"]
    if not calibration["background"]:
        print("darkfield background (probe lifted) ...")
        console.post("/api/sim/probe", {"lifted": True})
        try:
            console.post("/api/calibration/background")
            console.wait_while(("calibrating",), 30.0)
        finally:
            console.post("/api/sim/probe", {"lifted": False})
    if not console.get("/api/state")["calibration"]["phi"]:
        print("phi calibration (the specimen stage kept still) ...")
        console.post("/api/sim/stage", {"moving": False})
        console.post("/api/calibration/phi")
        console.wait_while(("calibrating",), 60.0)
    calibration = console.get("/api/state")["calibration"]
    if not calibration["phi"]:
        raise Refused("phi calibration did not succeed; see GET /api/events")
    print(f"calibrated: phi {calibration['phi_deg']:.2f} deg")


def scan(console: Console, plan: dict, out: Path) -> str:
    planned = console.post("/api/plans", plan)
    estimate = planned["estimate"]
    print(
        f"plan {planned['plan_id']}: {estimate['duration_s']:.1f} s, {estimate['area_mm2']:.2f} mm^2, "
        f"frame-to-frame overlap {estimate['overlap']['frame_to_frame']:.2f}"
    )
    scan_id = console.post("/api/scans", {"plan_id": planned["plan_id"]})["scan_id"]
    while (document := console.get(f"/api/scans/{scan_id}"))["status"] in ("approaching", "running", "paused"):
        print(f"\rscan {scan_id}: {document['status']}, {document['frames'] or 0} frames", end="", flush=True)
        time.sleep(0.5)
    print(
        f"\rscan {scan_id}: {document['status']}, {document['frames']} frames, "
        f"{document['coverage_mm2']:.2f} mm^2 of mosaic"
    )
    out.mkdir(parents=True, exist_ok=True)
    for name in RESULTS:
        if name in document["results"]:
            (out / name).write_bytes(console.request("GET", document["results"][name], raw=True))
    print(f"results in {out}/: {', '.join(sorted(document['results']))}")
    return document["status"]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--url", default="http://127.0.0.1:8000")
    parser.add_argument("--token", default=os.environ.get("ENDOSCAN_TOKEN"))
    parser.add_argument("--diameter-um", type=float, default=1100.0)
    parser.add_argument("--speed-um-s", type=float, default=1000.0)
    parser.add_argument("--out", type=Path, default=Path("scan-results"))
    args = parser.parse_args()
    console = Console(args.url, args.token)
    try:
        session = console.get("/api/session")
        print(f"{session['user']['name']} ({session['user']['role']}), authentication: {session['auth']}")
        console.post("/api/lease/take")
        try:
            bring_to_ready(console)
            calibrate_if_needed(console)
            status = scan(
                console, {"pattern": "spiral", "diameter_um": args.diameter_um, "speed_um_s": args.speed_um_s}, args.out
            )
        finally:
            console.post("/api/lease/release")
    except (Refused, urllib.error.URLError) as error:
        print(f"\nrest_scan: {error}", file=sys.stderr)
        return 2
    return 0 if status == "completed" else 1


if __name__ == "__main__":
    sys.exit(main())
