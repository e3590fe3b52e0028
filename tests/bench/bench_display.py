"""How far the console's picture lags the instrument, and how often it changes, during a scan at the camera's rate.

Runs a real `endoscan serve` (tests/server_harness.py), opens the console in headless Chromium with ?perf=1 (the page
then leaves a performance mark for every repaint that shows new content, see web/js/display_timing.js), scans a
spiral and reads the marks back with page.evaluate. Figures:

- mosaic delay: page time a tile is on screen minus the engine's acquisition time of the newest frame it shows
  (and, the worst case, of the oldest frame inserted since the previous batch), the two clocks tied by the
  smallest arrival - t_s over the telemetry (loopback: sub-millisecond transport);
- mosaic repaints/s: how often the mosaic on screen changes while the scan runs (the server sends at most
  ServerSettings.tile_hz_max batches of tiles per second);
- live view fps: probe frames shown per second (the server sends at most frame_hz_max);
- page frame rate: requestAnimationFrame callbacks per second (what the page could paint at).

    python tests/bench/bench_display.py [--calibration-dir DIR] [--diameter-um 1500] [--view both|mosaic|probe]

Without --calibration-dir a calibration is made first (about 20 s). Aims (issue 7): display at 30 fps or more,
mosaic delay p95 below 150 ms.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from httpx import Client
from playwright.sync_api import sync_playwright

TESTS = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(TESTS))
sys.path.insert(0, str(TESTS.parent))

from browser_support import TABLET_LANDSCAPE, launch_chromium, open_console, tablet  # noqa: E402
from server_harness import bring_to_ready, calibrate, command, running_server, wait_for  # noqa: E402

RAF_COUNTER = """() => { window.__rafCount = 0;
const step = () => { window.__rafCount += 1; requestAnimationFrame(step); }; requestAnimationFrame(step); }"""


def cpu_seconds(name_part: bytes) -> float:
    """CPU time (user + system, s) of this machine's processes whose command line contains name_part."""
    ticks = 0
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/cmdline", "rb") as cmdline:
                if name_part not in cmdline.read():
                    continue
            with open(f"/proc/{entry}/stat") as stat:
                fields = stat.read().rsplit(")", 1)[1].split()
        except OSError:
            continue
        ticks += int(fields[11]) + int(fields[12])
    return ticks / os.sysconf("SC_CLK_TCK")


def percentile(values: list[float], q: float) -> float:
    return float(np.percentile(values, q)) if values else math.nan


def measure(base_url: str, diameter_um: float, speed_um_s: float, view: str) -> dict:
    with sync_playwright() as playwright:
        browser = launch_chromium(playwright)
        context = tablet(browser, TABLET_LANDSCAPE)
        page = open_console(context, base_url, "/?perf=1")
        page.click(f'#view-switch button[data-view="{view}"]')
        page.evaluate(RAF_COUNTER)
        with Client(base_url=base_url, timeout=30.0) as rest:
            bring_to_ready(rest)
            plan = {"pattern": "spiral", "diameter_um": diameter_um, "speed_um_s": speed_um_s}
            planned = rest.post("/api/plans", json=plan).json()
            page.evaluate("performance.clearMarks()")
            started = command(rest, "/api/scans", {"plan_id": planned["plan_id"]})
            wait_for(rest, lambda s: s["scan"] is not None and s["scan"]["status"] == "running", 20.0, "scan running")
            page.evaluate("performance.clearMarks(); window.__rafCount = 0")
            t0 = time.monotonic()
            chromium_cpu0 = cpu_seconds(b"chromium")
            machine_load = os.getloadavg()[0]
            scan_end_timeout_s = planned["estimate"]["duration_s"] * 3 + 20.0
            document = wait_for(rest, lambda s: s["state"]["current"] != "scanning", scan_end_timeout_s, "scan end")
            elapsed_s = time.monotonic() - t0
            chromium_cpu = (cpu_seconds(b"chromium") - chromium_cpu0) / elapsed_s
            camera_hz = document["timing"].get("frame_rate_hz")
            marks = page.evaluate("""() => ({
                mosaic: performance.getEntriesByName("endoscan:mosaic-shown").map((m) => m.detail),
                frames: performance.getEntriesByName("endoscan:frame-shown").map((m) => m.detail),
                raf: window.__rafCount,
            })""")
            scan = rest.get(f"/api/scans/{started['scan_id']}").json()
        browser.close()
    newest = [m["delay_newest_ms"] for m in marks["mosaic"] if m["delay_newest_ms"] is not None]
    oldest = [m["delay_oldest_ms"] for m in marks["mosaic"] if m["delay_oldest_ms"] is not None]
    frame_delays = [m["delay_ms"] for m in marks["frames"] if m["delay_ms"] is not None]
    return {
        "scan_s": elapsed_s,
        "scan_status": scan["status"],
        "frames_registered": scan.get("frames"),
        "camera_hz": camera_hz,
        "mosaic_repaints": len(marks["mosaic"]),
        "mosaic_repaints_per_s": len(marks["mosaic"]) / elapsed_s,
        "delay_newest_p50_ms": percentile(newest, 50),
        "delay_newest_p95_ms": percentile(newest, 95),
        "delay_newest_max_ms": max(newest, default=math.nan),
        "delay_oldest_p50_ms": percentile(oldest, 50),
        "delay_oldest_p95_ms": percentile(oldest, 95),
        "live_view_fps": len(marks["frames"]) / elapsed_s,
        "frame_delay_p50_ms": percentile(frame_delays, 50),
        "frame_delay_p95_ms": percentile(frame_delays, 95),
        "page_raf_per_s": marks["raf"] / elapsed_s,
        "chromium_cpu_percent": 100.0 * chromium_cpu,
        "load_average": machine_load,
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--calibration-dir", type=Path, help="a calibration made earlier (else one is made)")
    parser.add_argument("--diameter-um", type=float, default=1500.0)
    parser.add_argument("--speed-um-s", type=float, default=1000.0)
    parser.add_argument("--view", default="both", choices=["mosaic", "both", "probe"], help="the console's view")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="bench-display-") as tmp:
        base = Path(tmp)
        calibration_dir = args.calibration_dir
        if calibration_dir is None:
            calibration_dir = base / "calibration"
            with running_server(base / "cal", calibration_dir=calibration_dir) as server, server.client() as client:
                calibrate(client)
        with running_server(base, calibration_dir=calibration_dir) as server:
            figures = measure(server.url, args.diameter_um, args.speed_um_s, args.view)
    print(
        f"spiral {args.diameter_um:g} um at {args.speed_um_s:g} um/s, view {args.view}: {figures['scan_s']:.1f} s "
        f"scanning ({figures['scan_status']}), camera {figures['camera_hz'] or 0:.0f} fps, "
        f"{figures['frames_registered']} frames registered"
    )
    print(
        f"mosaic on screen behind the engine (newest frame shown): p50 {figures['delay_newest_p50_ms']:.0f} ms, "
        f"p95 {figures['delay_newest_p95_ms']:.0f} ms, max {figures['delay_newest_max_ms']:.0f} ms  "
        "(aim: p95 < 150 ms)"
    )
    print(
        "mosaic on screen behind the engine (oldest frame of each batch): "
        f"p50 {figures['delay_oldest_p50_ms']:.0f} ms, p95 {figures['delay_oldest_p95_ms']:.0f} ms"
    )
    print(f"mosaic repaints: {figures['mosaic_repaints_per_s']:.1f} /s ({figures['mosaic_repaints']} in the scan)")
    print(
        f"live probe view: {figures['live_view_fps']:.1f} fps shown (aim: >= 30), delay p50 "
        f"{figures['frame_delay_p50_ms']:.0f} ms, p95 {figures['frame_delay_p95_ms']:.0f} ms"
    )
    print(
        f"page animation frames: {figures['page_raf_per_s']:.1f} /s; Chromium used "
        f"{figures['chromium_cpu_percent']:.0f} % of a core; machine load average {figures['load_average']:.1f} "
        f"on {os.cpu_count()} cores"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
