"""Scans through the whole engine where the camera cannot be trusted: the servo on the fused estimate
(engine.position_filter) must never do worse than open loop.

The tissue is a smooth, faint texture generated here (blobs of about 90 um at 3 um/px and finer detail, at a
contrast of about a tenth of the signal: weaker than the bundle's own pattern at the probe's scale), on which the
registration rejects most frames and may accept a few wrongly, while the probe sweeps a 1.1 mm spiral. Servoing on
those registrations would drag the probe off the plan; the divergence monitor leaves them for the kinematics, says so
in events, and the scan's summary says how little of it the camera tracked. phi is calibrated once on the cells
phantom (the probe's rotation does not depend on the tissue; a faint texture cannot calibrate it) and loaded from the
calibration folder.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from endoscan.procedures import open_session, run_scan
from endoscan.scan_outputs import scan_metrics
from engine.events import EventCode
from engine.scan_record import ScanStatus
from engine_sessions import spiral
from sim_recordings import sim_config

DIAMETER_UM = 1100.0


def smooth_texture(path: Path) -> Path:
    rng = np.random.default_rng(7)
    noise = rng.normal(size=(512, 512)).astype(np.float32)
    image = cv2.GaussianBlur(noise, (0, 0), 12) + 0.15 * cv2.GaussianBlur(noise, (0, 0), 4)
    image = (image - image.min()) / (image.max() - image.min())
    cv2.imwrite(str(path), (100 + 30 * image).astype(np.uint8))
    return path


@pytest.fixture(scope="module")
def smooth_scans(tmp_path_factory: pytest.TempPathFactory):
    """The first scan of two sessions of the same world (seed), one open loop and one servoed, so that both start
    alike (from home); and the engine of the servoed one."""
    folder = tmp_path_factory.mktemp("fusion")
    calibration_dir = folder / "calibration"
    open_session(sim_config(phantom="cells", seed=3, deformation=False), calibration_dir=calibration_dir).close()
    config = sim_config(
        phantom=str(smooth_texture(folder / "smooth.png")), seed=3, deformation=False, image_um_per_px=3.0
    )
    scans = {}
    for servo in (False, True):
        session = open_session(config, calibration_dir=calibration_dir)
        try:
            scans[servo] = (*run_scan(session, spiral(DIAMETER_UM, servo=servo)), session.engine)
        finally:
            session.close()
    return scans


def test_on_a_texture_the_camera_cannot_track_the_servo_is_no_worse_than_open_loop(smooth_scans) -> None:
    open_record, open_truth, _ = smooth_scans[False]
    servo_record, servo_truth, engine = smooth_scans[True]
    fov_um = engine.config.active_probe.fov_um
    assert open_record.status is ScanStatus.completed and servo_record.status is ScanStatus.completed
    open_metrics = scan_metrics(open_record, open_truth, fov_um)
    servo_metrics = scan_metrics(servo_record, servo_truth, fov_um)
    # The camera's own estimate is hundreds of um off: servoing on it would have been that far off the plan.
    assert open_metrics["rms_estimate_error_um"] > 100.0, open_metrics
    # Open loop the path errs by the mechanism's error; the servo must not exceed it.
    assert 8.0 < open_metrics["rms_true_minus_planned_um"] < 30.0, open_metrics
    assert servo_metrics["rms_true_minus_planned_um"] <= open_metrics["rms_true_minus_planned_um"], (
        servo_metrics,
        open_metrics,
    )
    assert servo_metrics["max_true_minus_planned_um"] < 40.0, servo_metrics
    summary = servo_record.summary()
    assert summary.tracked_visually_fraction is not None and summary.tracked_visually_fraction < 0.2, summary
    assert summary.tracked_visually_time_fraction is not None and summary.tracked_visually_time_fraction < 0.2
    assert servo_record.position is not None and servo_record.position.source.value == "kinematics"
    diverged = engine.events.events(scan_id=servo_record.scan_id, codes=[EventCode.tracking_diverged])
    assert diverged, "the fallback to the kinematics must be reported"
    assert "scanner's motion alone" in diverged[0].message
