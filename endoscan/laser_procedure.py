"""The ablation procedure of the paper, scripted: scan and mosaic, aim at a mosaic point, arm, fire once, re-scan the
same area to see the mark."""

from __future__ import annotations

from pathlib import Path

from endoscan.configuration import EndoscanConfig
from endoscan.headless import (SessionError, SimSession, open_session, run_scan, write_events,
                               write_scan_outputs, write_summary)
from engine.instrument_state import InstrumentState
from engine.trajectory import parse_plan

S = InstrumentState


def aim_arm_fire(session: SimSession, target_um: tuple[float, float]) -> None:
    engine = session.engine
    session.require(engine.set_target(*target_um, source="headless"), "set target")
    session.require(engine.move_to_target(source="headless"), "move to target")
    session.wait(session.ready, 20.0, "move to target")
    session.wait(lambda: engine.interlock.arm_refusal() is None, 2.0, "settling at the aim point")
    session.require(engine.arm_laser(source="headless"), "arm")
    session.require(engine.fire_laser(source="headless"), "fire")
    session.wait(session.ready, 1.0, "laser pulse")


def ablate(config: EndoscanConfig, target_um: tuple[float, float], diameter_um: float, speed_um_s: float,
           out_dir: Path, realtime: bool = False, calibration_dir: Path | None = None) -> dict:
    """Writes scan1_* and scan2_* outputs, events.jsonl and summary.json into out_dir; returns the summary."""
    plan = parse_plan({"pattern": "spiral", "diameter_um": diameter_um, "speed_um_s": speed_um_s})
    session = open_session(config, realtime=realtime, calibration_dir=calibration_dir)
    try:
        first, truth_first = run_scan(session, plan)
        aim_arm_fire(session, target_um)
        shot = session.sim.truth.laser_shots[-1]
        rescan_plan = parse_plan({"pattern": "spiral", "diameter_um": diameter_um, "speed_um_s": speed_um_s,
                                  "centre_x_um": first.plan.centre_x_um, "centre_y_um": first.plan.centre_y_um})
        second, truth_second = run_scan(session, rescan_plan)
        summary = {
            "scan1": write_scan_outputs(session, first, truth_first, out_dir, prefix="scan1_"),
            "scan2": write_scan_outputs(session, second, truth_second, out_dir, prefix="scan2_"),
            "laser": {"target_um": list(target_um), "spot_tissue_um": list(shot.spot_tissue_um),
                      "pulses": session.sim.laser.pulses_delivered},
        }
        write_events(session, out_dir)
    finally:
        session.close()
    write_summary(out_dir, summary)
    if summary["laser"]["pulses"] != 1:
        raise SessionError(f"expected exactly one pulse, the laser delivered {summary['laser']['pulses']}")
    return summary
