"""Open-loop recordings of the simulated instrument: raw frames plus the ground truth that goes with them.

These recordings are the reference input of the mosaicking tests and benchmarks: the frames are exactly what a
camera would deliver, and truth.csv says where the probe really was on the tissue when each frame was taken.
"""

from __future__ import annotations

import csv
import json
import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import tifffile

from drivers.sim.instrument import SimInstrument, build_sim_instrument
from endoscan.configuration import EndoscanConfig
from engine.kinematics import Kinematics
from engine.trajectory import Trajectory

log = logging.getLogger(__name__)

SETTLE_S = 0.5


@dataclass(frozen=True)
class RecordingSummary:
    frames: int
    duration_s: float
    out_dir: Path


def record_open_loop(config: EndoscanConfig, trajectory: Trajectory, out_dir: Path) -> RecordingSummary:
    """Drive the simulated instrument along the trajectory open loop and write the recording to out_dir.

    Writes frames.tif (multi-page raw frames), background.tif (darkfield), truth.csv (seq, t_s, x_um, y_um: the probe
    on the tissue, drive frame, origin at the scan start) and meta.json.
    """
    out_dir.mkdir(parents=True, exist_ok=True)
    instrument = build_sim_instrument(config, config.simulation, config.can)
    try:
        instrument.motors.power_on()  # the motor controllers are brought up with their power stages off
        return _record(instrument, config, trajectory, out_dir)
    finally:
        instrument.close()


def _record(
    instrument: SimInstrument, config: EndoscanConfig, trajectory: Trajectory, out_dir: Path
) -> RecordingSummary:
    physics = instrument.physics
    if physics is None:
        raise RuntimeError("an open-loop recording needs the simulated instrument in this process")
    kinematics = Kinematics(config)
    daq_dt_s = 1.0 / config.rates.daq_hz
    start_v = kinematics.tip_um_to_volts(trajectory.xy_um[0])
    instrument.analog_out.write_v(float(start_v[0]), float(start_v[1]), physics.world.t_s)
    instrument.operator.lift_probe()
    background = _grab_one(instrument.camera, physics.world.t_s)
    instrument.operator.lower_probe()
    physics.world.settle(SETTLE_S)
    physics.camera.restart()
    t0_s = physics.world.t_s
    origin_um = instrument.truth.probe_on_tissue_um
    planned_v = kinematics.tip_um_to_volts(trajectory.xy_um)
    n_ticks = len(trajectory.t_s)
    frames = 0
    with (
        tifffile.TiffWriter(out_dir / "frames.tif", bigtiff=True) as frames_tif,
        open(out_dir / "truth.csv", "w", newline="") as truth_file,
    ):
        truth = csv.writer(truth_file)
        truth.writerow(["seq", "t_s", "x_um", "y_um"])
        for tick in range(n_ticks):
            t_s = t0_s + tick * daq_dt_s
            instrument.analog_out.write_v(float(planned_v[tick, 0]), float(planned_v[tick, 1]), t_s)
            frame = instrument.camera.grab(t_s)
            if frame is None:
                continue
            frames_tif.write(frame.pixels, contiguous=True, photometric="minisblack")
            true_um = instrument.truth.probe_on_tissue_at(frame.t_acq_s) - origin_um
            truth.writerow([frame.seq, f"{frame.t_acq_s - t0_s:.6f}", f"{true_um[0]:.4f}", f"{true_um[1]:.4f}"])
            frames += 1
    tifffile.imwrite(out_dir / "background.tif", background, photometric="minisblack")
    probe = config.active_probe
    meta = {
        "probe": config.probe,
        "um_per_px": probe.um_per_camera_px,
        "fps": probe.fps,
        "phi_deg": config.simulation.phi_deg,
        "seed": config.simulation.seed,
        "phantom": config.simulation.tissue.phantom,
        "pattern": trajectory.plan.pattern.value,
        "speed_um_s": trajectory.plan.speed_um_s,
        "duration_s": trajectory.duration_s,
        "frames": frames,
        "deformation": config.simulation.tissue.deformation,
        "disturbance_speed_um_s": config.simulation.tissue.disturbance_speed_um_s,
        "disturbance_range_um": config.simulation.tissue.disturbance_range_um,
    }
    (out_dir / "meta.json").write_text(json.dumps(meta, indent=2) + "\n")
    log.info("recorded %d frames over %.2f s into %s", frames, trajectory.duration_s, out_dir)
    return RecordingSummary(frames=frames, duration_s=trajectory.duration_s, out_dir=out_dir)


def _grab_one(camera, t_s: float) -> np.ndarray:
    """The next frame the camera delivers from t_s on (a virtual clock: just ask at its exposure end)."""
    frame = camera.grab(t_s + 1.0 / camera.fps)
    if frame is None:
        raise RuntimeError("the simulated camera delivered no frame")
    return frame.pixels


def read_truth(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """truth.csv -> (seq (N,), xy_um (N, 2))."""
    data = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)
    return data[:, 0].astype(int), data[:, 2:4]
