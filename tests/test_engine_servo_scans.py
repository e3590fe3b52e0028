"""Scans through the whole engine on the simulated instrument: what "the visual servo works" means.

Each session is the operator's procedure (endoscan.procedures: home, darkfield, phi calibration) on a VirtualClock
with fixed seeds, then the paper's 1.1 mm spiral at 1000 um/s. The tissue is dragged by the probe (deformation on,
the default): open loop the probe's true path over the tissue shrinks; the visual servo restores it.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from drivers.sim.phantoms import GridPhantom
from endoscan.procedures import open_session, run_scan
from endoscan.scan_outputs import scan_metrics, write_scan_outputs
from endoscan.session import InstrumentSession
from engine.mosaic_export import write_ome_tiff
from engine.mosaicker import MosaickerConfig
from engine.scan_record import ScanRecord, ScanStatus
from engine_sessions import covered_diameter_um, spiral
from sim_recordings import grid_widths, read_ome_mosaic, sim_config

PAPER_DIAMETER_UM = 1100.0
WIDTH_TOLERANCE = 0.05


@pytest.fixture(scope="module")
def grid_session() -> InstrumentSession:
    session = open_session(sim_config(phantom="grid", seed=3))
    yield session
    session.close()


@pytest.fixture(scope="module")
def grid_scan(grid_session: InstrumentSession) -> ScanRecord:
    record, _ = run_scan(grid_session, spiral(PAPER_DIAMETER_UM, servo=True))
    return record


@pytest.fixture(scope="module")
def cells_session() -> InstrumentSession:
    session = open_session(sim_config(phantom="cells", seed=3))
    yield session
    session.close()


@pytest.fixture(scope="module")
def open_loop_scan(cells_session: InstrumentSession) -> tuple[ScanRecord, np.ndarray]:
    return run_scan(cells_session, spiral(PAPER_DIAMETER_UM, servo=False))


@pytest.fixture(scope="module")
def servo_scan(cells_session: InstrumentSession, open_loop_scan) -> tuple[ScanRecord, np.ndarray]:
    return run_scan(cells_session, spiral(PAPER_DIAMETER_UM, servo=True))


def test_servoed_grid_mosaic_measures_the_printed_widths(
    grid_session: InstrumentSession, grid_scan: ScanRecord, tmp_path: Path
) -> None:
    assert grid_scan.status is ScanStatus.completed
    path = write_ome_tiff(tmp_path / "grid.ome.tif", grid_scan.mosaic)
    image, um_per_px = read_ome_mosaic(path)
    # The grid lies on the tissue (drive) axes; the mosaic is rotated from them by the calibrated phi.
    widths = grid_widths(image, um_per_px, grid_session.engine.calibration.phi_deg)
    assert len(widths.lines_um) >= 10 and len(widths.squares_um) >= 10, widths
    assert widths.line_um == pytest.approx(GridPhantom.LINE_UM, rel=WIDTH_TOLERANCE), widths.line_um
    assert widths.square_um == pytest.approx(GridPhantom.SQUARE_UM, rel=WIDTH_TOLERANCE), widths.square_um


def test_the_scan_export_is_composed_from_the_refined_keyframes_of_that_scan(
    grid_session: InstrumentSession, grid_scan: ScanRecord, tmp_path: Path
) -> None:
    refined = grid_session.engine.refined_mosaic(grid_scan)
    assert refined is not None and grid_scan.mosaic is not None
    # Only this scan's keyframes (not the calibration's or the approach's): the same extent as the live mosaic,
    # to a keyframe step.
    live_bounds, refined_bounds = grid_scan.mosaic.bounds_um(), refined.bounds_um()
    assert live_bounds is not None and refined_bounds is not None
    assert refined_bounds == pytest.approx(live_bounds, abs=MosaickerConfig().keyframe_shift_px * refined.um_per_px)
    image, um_per_px = read_ome_mosaic(write_ome_tiff(tmp_path / "refined.ome.tif", refined))
    widths = grid_widths(image, um_per_px, grid_session.engine.calibration.phi_deg)
    assert widths.line_um == pytest.approx(GridPhantom.LINE_UM, rel=WIDTH_TOLERANCE), widths.line_um
    assert widths.square_um == pytest.approx(GridPhantom.SQUARE_UM, rel=WIDTH_TOLERANCE), widths.square_um
    write_scan_outputs(grid_session, grid_scan, np.zeros((0, 2)), tmp_path / "out")
    exported, um_per_px = read_ome_mosaic(tmp_path / "out" / "mosaic.ome.tif")
    width_um = (exported.shape[1] - 1) * um_per_px
    assert width_um == pytest.approx(refined_bounds[2] - refined_bounds[0], abs=0.01)


def test_open_loop_scan_on_deforming_tissue_covers_at_least_ten_percent_less(open_loop_scan) -> None:
    record, truth = open_loop_scan
    assert record.status is ScanStatus.completed
    planned = covered_diameter_um(record.sample_array()[:, 1:3])
    true = covered_diameter_um(truth)
    assert planned == pytest.approx(PAPER_DIAMETER_UM, rel=0.02)
    assert true < 0.90 * planned, (true, planned)


def test_servoed_scan_on_deforming_tissue_covers_the_plan_within_three_percent(servo_scan, cells_session) -> None:
    record, truth = servo_scan
    assert record.status is ScanStatus.completed
    planned = covered_diameter_um(record.sample_array()[:, 1:3])
    true = covered_diameter_um(truth)
    assert true == pytest.approx(planned, rel=0.03), (true, planned)
    metrics = scan_metrics(record, truth, cells_session.engine.config.active_probe.fov_um)
    assert metrics["true_diameter_um"] == pytest.approx(true)
    # Without the servo the true path also strays from the plan by tens of um; with it the error is a few um.
    assert metrics["rms_true_minus_planned_um"] < 15.0, metrics


@pytest.fixture(scope="module")
def stage_session() -> InstrumentSession:
    """The specimen on a stage moving at random within +-100 um at 1.25 mm/s (still during the phi calibration)."""
    session = open_session(
        sim_config(phantom="cells", seed=3, disturbance_speed_um_s=1250.0, disturbance_range_um=100.0)
    )
    yield session
    session.close()


def test_servo_follows_the_plan_on_a_randomly_moving_stage(stage_session: InstrumentSession) -> None:
    fov_um = stage_session.engine.config.active_probe.fov_um
    open_record, open_truth = run_scan(stage_session, spiral(PAPER_DIAMETER_UM, servo=False))
    servo_record, servo_truth = run_scan(stage_session, spiral(PAPER_DIAMETER_UM, servo=True))
    open_rms_um = scan_metrics(open_record, open_truth, fov_um)["rms_true_minus_planned_um"]
    servo_rms_um = scan_metrics(servo_record, servo_truth, fov_um)["rms_true_minus_planned_um"]
    assert servo_rms_um < 30.0, (servo_rms_um, open_rms_um)
    assert open_rms_um > 3.0 * servo_rms_um, (servo_rms_um, open_rms_um)
