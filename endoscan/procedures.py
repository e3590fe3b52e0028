"""The operator's procedures on the simulated instrument, scripted: what `endoscan scan` and `endoscan ablate` run.

prepare: connect -> power on (homes) -> darkfield background (the operator lifts the probe) -> phi calibration
(specimen stage still); then scan; and for ablation: scan -> aim -> arm -> fire -> re-scan the same area to see the
mark. On a VirtualClock this runs as fast as the CPU allows and is deterministic for a seed; live (realtime) it runs
on the real clock. Only these procedures and endoscan.scan_outputs (tools, like the tests) read the simulator's
ground truth: the operator's hands, and the true_* columns and error metrics of what is written.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from drivers.sim.instrument import SimInstrument
from endoscan.configuration import EndoscanConfig
from endoscan.scan_outputs import write_events, write_scan_outputs, write_summary
from endoscan.session import InstrumentSession, SessionError, build_session
from engine.scan_record import ScanRecord
from engine.trajectory import ScanPlan, parse_plan


def open_session(
    config: EndoscanConfig, realtime: bool = False, calibration_dir: Path | None = None
) -> InstrumentSession:
    """Build the simulated instrument and an engine on it (endoscan.session), prepared: calibrated and ready to scan.

    With calibration_dir, a phi calibration saved there by an earlier session is loaded at start-up and the phi
    scans are skipped; a new calibration is saved there. The darkfield is captured afresh every session.
    """
    session = build_session(config, realtime, calibration_dir)
    try:
        prepare(session)
    except BaseException:  # a failed procedure must not leave the instrument's processes and threads running
        session.close()
        raise
    return session


def _simulated(session: InstrumentSession) -> SimInstrument:
    """The simulated instrument the scripted procedures act on as the operator, and read the ground truth of."""
    if session.sim is None:
        raise SessionError(
            "the scripted procedure needs the simulated instrument's operator (to lift the probe for "
            'the darkfield): configure the devices as "sim" in [devices]'
        )
    return session.sim


def prepare(session: InstrumentSession) -> None:
    """The operator's procedure up to ready: connect, power on and home, darkfield, phi calibration."""
    engine, sim = session.engine, _simulated(session)
    session.require(engine.connect(source="headless"), "connect")
    session.require(engine.power_on(source="headless"), "power on")
    session.wait(session.ready, 10.0, "homing")
    sim.operator.lift_probe()
    session.require(engine.capture_background(source="headless"), "background capture")
    session.wait(session.ready, 5.0, "background capture")
    sim.operator.lower_probe()
    if engine.calibration is None:
        session.require(engine.calibrate_phi(source="headless"), "phi calibration")
        session.wait(session.ready, 30.0, "phi calibration")
    if engine.calibration is None:
        raise SessionError("phi calibration did not produce a calibration")
    sim.operator.start_stage()


def run_scan(session: InstrumentSession, plan: ScanPlan) -> tuple[ScanRecord, np.ndarray]:
    """Scan the plan; returns its record and the true probe-on-tissue position at every control sample."""
    sim = _simulated(session)
    decision, record = session.engine.start_scan(plan, source="headless")
    session.require(decision, "scan")
    if record is None:
        raise SessionError("scan: accepted but no scan record was made")
    truth = _TruthSampler(sim, record)
    duration_s = record.figures.duration_s
    session.wait(lambda: truth.sample() or record.finished, duration_s * 1.5 + 20.0, f"scan {record.scan_id}")
    truth.sample()
    return record, truth.values()


class _TruthSampler:
    """Ground truth at the scan's control samples, read from the simulator's recent history while it is recent."""

    def __init__(self, sim: SimInstrument, record: ScanRecord) -> None:
        self._truth = sim.truth
        self._record = record
        self._values: list[np.ndarray] = []

    def sample(self) -> bool:
        samples = self._record.samples
        for index in range(len(self._values), len(samples)):
            self._values.append(self._truth.probe_on_tissue_at(samples[index][0]))
        return False

    def values(self) -> np.ndarray:
        return np.array(self._values).reshape(-1, 2)


def aim_arm_fire(session: InstrumentSession, target_um: tuple[float, float]) -> None:
    """Aim the laser at a point of the mosaic, wait until the tip has settled there, arm and fire one pulse."""
    engine = session.engine
    session.require(engine.set_target(*target_um, source="headless"), "set target")
    session.require(engine.move_to_target(source="headless"), "move to target")
    session.wait(session.ready, 20.0, "move to target")
    session.wait(lambda: engine.interlock.arm_refusal() is None, 2.0, "settling at the aim point")
    session.require(engine.arm_laser(source="headless"), "arm")
    session.require(engine.fire_laser(source="headless"), "fire")
    session.wait(session.ready, 1.0, "laser pulse")


def ablate(
    config: EndoscanConfig,
    target_um: tuple[float, float],
    diameter_um: float,
    speed_um_s: float,
    out_dir: Path,
    realtime: bool = False,
    calibration_dir: Path | None = None,
) -> dict:
    """The ablation procedure of the paper: scan and mosaic, aim at a mosaic point, arm, fire once, re-scan the same
    area to see the mark. Writes scan1_* and scan2_* outputs, events.jsonl and summary.json into out_dir; returns
    the summary."""
    plan = parse_plan({"pattern": "spiral", "diameter_um": diameter_um, "speed_um_s": speed_um_s})
    session = open_session(config, realtime=realtime, calibration_dir=calibration_dir)
    try:
        sim = _simulated(session)
        first, truth_first = run_scan(session, plan)
        aim_arm_fire(session, target_um)
        shot = sim.truth.laser_shots[-1]
        rescan_plan = parse_plan(
            {
                "pattern": "spiral",
                "diameter_um": diameter_um,
                "speed_um_s": speed_um_s,
                "centre_x_um": first.plan.centre_x_um,
                "centre_y_um": first.plan.centre_y_um,
            }
        )
        second, truth_second = run_scan(session, rescan_plan)
        summary = {
            "scan1": write_scan_outputs(session, first, truth_first, out_dir, prefix="scan1_"),
            "scan2": write_scan_outputs(session, second, truth_second, out_dir, prefix="scan2_"),
            "laser": {
                "target_um": list(target_um),
                "spot_tissue_um": list(shot.spot_tissue_um),
                "pulses": sim.laser.pulses_delivered,
            },
        }
        write_events(session, out_dir)
    finally:
        session.close()
    write_summary(out_dir, summary)
    if summary["laser"]["pulses"] != 1:
        raise SessionError(f"expected exactly one pulse, the laser delivered {summary['laser']['pulses']}")
    return summary
