"""Headless sessions on the simulated instrument: the operator's whole procedure, scripted.

connect -> power on (homes) -> darkfield background (the operator lifts the probe) -> phi calibration (specimen
stage still) -> scan, and
for ablation: scan -> aim -> arm -> fire -> re-scan. On a VirtualClock this runs as fast as the CPU allows and is
deterministic for a seed; with realtime=True it runs live. Only this module (a tool, like the tests) reads the
simulator's ground truth, to add true_* columns and error metrics to what it writes.
"""

from __future__ import annotations

import json
import logging
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from drivers.sim.instrument import SimInstrument
from endoscan.configuration import EndoscanConfig
from endoscan.devices import DeviceUnavailable, InstrumentDevices, open_devices
from engine.clock import Clock, RealClock, VirtualClock
from engine.engine import Engine
from engine.instrument_state import Decision, InstrumentState
from engine.mosaic_export import write_ome_tiff, write_png
from engine.process_setup import use_one_opencv_thread
from engine.scan_record import ScanRecord, write_trajectory_csv
from engine.trajectory import ScanPlan

log = logging.getLogger(__name__)

S = InstrumentState


class SessionError(RuntimeError):
    """A step of the scripted procedure did not happen; the message says which and why."""


@dataclass
class SimSession:
    """An engine on the simulated instrument, with the ground-truth sampler the tools use."""

    engine: Engine
    sim: SimInstrument | None
    """The simulated instrument when [devices] names any "sim" device (its operator and ground truth)."""
    clock: Clock
    realtime: bool
    devices: InstrumentDevices | None = None
    """What opened the engine's devices (endoscan.devices), closed with the session; without it the session closes
    the simulated instrument it was given."""

    def wait(self, condition: Callable[[], bool], timeout_s: float, what: str) -> None:
        """Let the instrument run until condition() holds; SessionError naming `what` after timeout_s."""
        if self.realtime:
            deadline = time.monotonic() + timeout_s
            while time.monotonic() < deadline:
                if condition():
                    return
                self._check_not_faulted(what)
                time.sleep(0.01)
        elif self.engine.run_until(lambda: condition() or self._stopped(), timeout_s, step_s=0.1) and condition():
            return
        self._check_not_faulted(what)
        if not condition():
            raise SessionError(f"{what}: not done after {timeout_s:g} s (state {self.engine.state.current.value})")

    def _stopped(self) -> bool:
        return self.engine.state.current in (S.fault, S.estop)

    def _check_not_faulted(self, what: str) -> None:
        if self._stopped():
            cause = self.engine.state.state_snapshot().get("fault_cause")
            raise SessionError(f"{what}: instrument in {self.engine.state.current.value} ({cause})")

    def require(self, decision: Decision, what: str) -> None:
        if not decision.accepted:
            raise SessionError(f"{what} refused: {decision.reason}")

    def ready(self) -> bool:
        return self.engine.state.current is S.ready

    def close(self) -> None:
        if self.realtime:
            self.engine.stop()
        if self.devices is not None:
            self.devices.close()
        elif self.sim is not None:
            self.sim.close()


def build_session(config: EndoscanConfig, realtime: bool = False,
                  calibration_dir: Path | None = None) -> SimSession:
    """The instrument [devices] names (endoscan.devices: the simulated one by default, its motors behind the CANopen
    driver) and an engine on it, nothing commanded yet; live (realtime) the engine is started.

    The specimen stage is stopped: phi fitted while the tissue moves would be tilted by the motion (and the servo
    would then steer a rotated path), so the stage is started for the experiment once the probe is calibrated.
    The console server (`endoscan serve`) runs this live and leaves the procedure to its clients.
    """
    clock: Clock = RealClock() if realtime else VirtualClock()
    try:
        devices = open_devices(config, clock)
    except DeviceUnavailable as error:
        raise SessionError(f"opening the instrument: {error}") from None
    try:
        use_one_opencv_thread()
        engine = Engine(config, devices, clock, calibration_dir=calibration_dir)
    except BaseException:
        devices.close()
        raise
    if devices.sim is not None:
        devices.sim.operator.stop_stage()
    if realtime:
        engine.start()
    return SimSession(engine, devices.sim, clock, realtime, devices)


def open_session(config: EndoscanConfig, realtime: bool = False, calibration_dir: Path | None = None) -> SimSession:
    """Build the simulated instrument and an engine on it, calibrated and ready to scan.

    With calibration_dir, a phi calibration saved there by an earlier session is loaded at start-up and the phi
    scans are skipped; a new calibration is saved there. The darkfield is captured afresh every session.
    """
    session = build_session(config, realtime, calibration_dir)
    try:
        _prepare(session)
    except BaseException:  # a failed procedure must not leave the instrument's processes and threads running
        session.close()
        raise
    return session


def _prepare(session: SimSession) -> None:
    """The operator's procedure up to ready: connect, power on and home, darkfield, phi calibration."""
    engine, sim = session.engine, session.sim
    if sim is None:
        raise SessionError("the scripted procedure needs the simulated instrument's operator (to lift the probe for "
                           "the darkfield): configure the devices as \"sim\" in [devices]")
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


def run_scan(session: SimSession, plan: ScanPlan) -> tuple[ScanRecord, np.ndarray]:
    """Scan the plan; returns its record and the true probe-on-tissue position at every control sample."""
    decision, record = session.engine.start_scan(plan, source="headless")
    session.require(decision, "scan")
    if record is None:
        raise SessionError("scan: accepted but no scan record was made")
    truth = _TruthSampler(session.sim, record)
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


def scan_metrics(record: ScanRecord, truth_um: np.ndarray, fov_um: float) -> dict:
    """Simulation error metrics of one scan: how the probe's true path over the tissue compares with the plan."""
    data = record.sample_array()
    if data.shape[0] == 0 or truth_um.shape[0] == 0:
        return {}
    n = min(data.shape[0], truth_um.shape[0])
    planned = data[:n, 1:3] - data[0, 1:3]
    true = truth_um[:n] - truth_um[0]
    error = np.linalg.norm(true - planned, axis=1)
    estimated = data[:n, 5:7]
    finite = np.isfinite(estimated).all(axis=1)
    est_error = None
    if finite.any():
        first = int(np.flatnonzero(finite)[0])
        est_rel = estimated[finite] - estimated[first]
        est_error = float(np.sqrt(np.mean(np.sum((est_rel - (true[finite] - true[first])) ** 2, axis=1))))
    bounds = record.mosaic.bounds_um() if record.mosaic is not None else None
    return {
        "rms_true_minus_planned_um": float(np.sqrt(np.mean(error**2))),
        "max_true_minus_planned_um": float(error.max()),
        "planned_diameter_um": float(2.0 * np.max(np.linalg.norm(planned, axis=1))),
        "true_diameter_um": float(2.0 * np.max(np.linalg.norm(true, axis=1))),
        "rms_estimate_error_um": est_error,
        "mosaic_extent_um": None if bounds is None else [bounds[2] - bounds[0], bounds[3] - bounds[1]],
        "fov_um": fov_um,
    }


def write_scan_outputs(session: SimSession, record: ScanRecord, truth_um: np.ndarray, out_dir: Path,
                       prefix: str = "") -> dict:
    """mosaic.ome.tif, mosaic.png, trajectory.csv (with true_*), and the scan's summary dict."""
    out_dir.mkdir(parents=True, exist_ok=True)
    if record.mosaic is not None and record.mosaic.bounds_um() is not None:
        write_ome_tiff(out_dir / f"{prefix}mosaic.ome.tif", record.mosaic)
        write_png(out_dir / f"{prefix}mosaic.png", record.mosaic)
    samples = record.sample_array()
    if samples.shape[0] == 0:
        return record.summary()
    n = samples.shape[0]
    truth = truth_um[:n]
    if truth.shape[0] < n:
        truth = np.vstack([truth, np.full((n - truth.shape[0], 2), math.nan)])
    relative_truth = truth - truth[0]
    write_trajectory_csv(out_dir / f"{prefix}trajectory.csv", record,
                         extra={"true_x_um": relative_truth[:, 0], "true_y_um": relative_truth[:, 1]})
    summary = record.summary()
    summary["control_loop"] = session.engine.loop_stats.snapshot()
    summary["simulation"] = scan_metrics(record, truth_um, session.engine.config.active_probe.fov_um)
    return summary


def write_events(session: SimSession, out_dir: Path) -> None:
    session.engine.events.to_jsonl(out_dir / "events.jsonl")


def write_summary(out_dir: Path, summary: dict) -> None:
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=2, default=_json_default) + "\n")


def _json_default(value: object) -> object:
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    raise TypeError(f"not JSON serialisable: {type(value).__name__}")
