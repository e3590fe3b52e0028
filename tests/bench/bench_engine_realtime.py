"""Live (real-clock) scan on the simulated instrument at 120 fps: control-loop timing and frame-to-correction delay.

The simulated instrument runs as separate hardware in its own process (drivers.sim.hardware_process), as the real
camera, DAQ and controllers do outside the console. Prints the control loop's lateness p50/p99/max and missed ticks,
the delay from a frame's acquisition (middle of its exposure) to the servo correction that uses it (p50/p95, plus one
control period until the next tick applies it) and the console's share of it (from the camera delivering the frame),
frames received vs expected, and the scan's error figures.

    python tests/bench/bench_engine_realtime.py [--diameter-um 1100] [--speed-um-s 1000]
"""

from __future__ import annotations

import argparse
import json

import numpy as np

from endoscan.configuration import load_config
from endoscan.procedures import open_session, run_scan
from endoscan.scan_outputs import scan_metrics
from engine.trajectory import parse_plan


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--diameter-um", type=float, default=1100.0)
    parser.add_argument("--speed-um-s", type=float, default=1000.0)
    args = parser.parse_args()
    config = load_config()
    session = open_session(config, realtime=True)
    try:
        engine = session.engine
        before = engine.loop_stats.snapshot()
        record, truth = run_scan(
            session, parse_plan({"pattern": "spiral", "diameter_um": args.diameter_um, "speed_um_s": args.speed_um_s})
        )
        timing = engine.loop_stats.snapshot()
        delays_ms = np.array(engine.acquisition_delays_s) * 1e3
        pipeline_ms = np.array(engine.pipeline_delays_s) * 1e3
        metrics = scan_metrics(record, truth, config.active_probe.fov_um)
    finally:
        session.close()
    duration_s = (record.t_ended_s or 0.0) - (record.t_started_s or 0.0)
    expected = duration_s * config.active_probe.fps
    period_ms = 1e3 / config.rates.daq_hz
    print(
        f"scan: {record.status.value}, {duration_s:.2f} s, frames {len(record.estimates)} of {expected:.0f} "
        f"expected, rejected {sum(not e.accepted for e in record.estimates)}"
    )
    print(
        f"control loop: lateness p50 {timing.lateness_p50_us:.0f} us, p99 {timing.lateness_p99_us:.0f} us, "
        f"max {timing.lateness_max_us:.0f} us; missed ticks {timing.ticks_missed - before.ticks_missed} "
        f"of {timing.ticks_run - before.ticks_run}; tick duration p50 {timing.duration_p50_us:.0f} us, "
        f"p99 {timing.duration_p99_us:.0f} us; scheduler {engine.loop_scheduler}"
    )
    if delays_ms.size:
        print(
            f"frame to servo correction: p50 {np.percentile(delays_ms, 50):.1f} ms, "
            f"p95 {np.percentile(delays_ms, 95):.1f} ms (+ up to {period_ms:.0f} ms to the next tick); "
            f"frame period {1e3 / config.active_probe.fps:.1f} ms"
        )
        print(
            f"  of which the console's share (camera delivering the frame to the correction): "
            f"p50 {np.percentile(pipeline_ms, 50):.1f} ms, p95 {np.percentile(pipeline_ms, 95):.1f} ms; the rest is "
            f"the simulated camera's delivery (rendering, its process's loop, waiting for a core)"
        )
    print("scan figures:", json.dumps({k: (round(v, 1) if isinstance(v, float) else v) for k, v in metrics.items()}))


if __name__ == "__main__":
    main()
