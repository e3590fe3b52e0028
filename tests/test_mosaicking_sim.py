"""Mosaicking of simulated open-loop scans, against the simulator's ground truth: what "mosaicking works" means.

Every scan is the paper's: a 1.1 mm spiral at 1000 um/s, 120 fps, tissue deformation on, fixed seeds. Each recording
is made once per module and replayed through endoscan's offline replay, which runs the live pipeline. The grid is
the simulator's printed grid phantom (marker soaked into paper, whose fibres are the texture inside the squares).
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from drivers.sim.phantoms import GridPhantom
from endoscan.configuration import load_config
from endoscan.offline_replay import ReplaySummary, replay
from endoscan.sim_recording import read_truth
from sim_recordings import (
    drift_against_truth,
    grid_widths,
    read_ome_mosaic,
    read_positions,
    record_spiral,
    write_corrupted_copy,
)

MAX_DRIFT_FRACTION = 0.01
WIDTH_TOLERANCE = 0.05

# Bad frames spread over the scan (719 frames); a displaced frame shows tissue from far away on the spiral.
BLANK = (90, 91, 300, 480, 640)
SATURATED = (150, 360, 361, 362, 560)
DISPLACED = {210: 600, 420: 120, 660: 60}
FRAME_CHECK_REASONS = {"blank": {"dark"}, "saturated": {"saturated"}}
PEAK_REASONS = {"weak_peak", "ambiguous_peak", "elongated_peak", "peak_at_search_edge"}


def _replay(recording: Path, out_dir: Path) -> ReplaySummary:
    probe = load_config().active_probe
    return replay(recording / "frames.tif", out_dir, probe, background_path=recording / "background.tif")


@pytest.fixture(scope="module")
def cells(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return record_spiral(tmp_path_factory.mktemp("cells"), phantom="cells")


@pytest.fixture(scope="module")
def fibres(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return record_spiral(tmp_path_factory.mktemp("fibres"), phantom="fibres")


@pytest.fixture(scope="module")
def paper_grid(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return record_spiral(tmp_path_factory.mktemp("grid"), phantom="grid")


@pytest.fixture(scope="module")
def cells_replay(cells: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, ReplaySummary]:
    out = tmp_path_factory.mktemp("cells_replay")
    return out, _replay(cells, out)


@pytest.fixture(scope="module")
def grid_mosaic(paper_grid: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[np.ndarray, float, float]:
    out = tmp_path_factory.mktemp("grid_replay")
    _replay(paper_grid, out)
    image, um_per_px = read_ome_mosaic(out / "mosaic.ome.tif")
    phi_deg = json.loads((paper_grid / "meta.json").read_text())["phi_deg"]
    return image, um_per_px, phi_deg


def test_cells_spiral_drifts_less_than_one_percent_of_its_path(cells: Path, cells_replay) -> None:
    out, summary = cells_replay
    drift = drift_against_truth(cells, out / "positions.csv")
    assert summary.rejected == 0
    assert drift["path_length_um"] > 5000.0  # a 1.1 mm spiral, shrunk by the tissue's drag
    assert drift["max_drift_fraction"] < MAX_DRIFT_FRACTION, drift


def test_lens_tissue_spiral_drifts_less_than_one_percent_of_its_path(fibres: Path, tmp_path: Path) -> None:
    summary = _replay(fibres, tmp_path)
    drift = drift_against_truth(fibres, tmp_path / "positions.csv")
    assert summary.rejected == 0
    assert drift["path_length_um"] > 5000.0
    assert drift["max_drift_fraction"] < MAX_DRIFT_FRACTION, drift


def test_grid_mosaic_measures_the_printed_line_and_square_widths(grid_mosaic) -> None:
    image, um_per_px, phi_deg = grid_mosaic
    widths = grid_widths(image, um_per_px, phi_deg)
    assert len(widths.lines_um) >= 22 and len(widths.squares_um) >= 22
    assert widths.line_um == pytest.approx(GridPhantom.LINE_UM, rel=WIDTH_TOLERANCE)
    assert widths.square_um == pytest.approx(GridPhantom.SQUARE_UM, rel=WIDTH_TOLERANCE)


@pytest.mark.parametrize("scale", [1.1, 0.9])
def test_grid_measurement_fails_on_a_mosaic_scaled_by_ten_percent(grid_mosaic, scale: float) -> None:
    image, um_per_px, phi_deg = grid_mosaic
    rescaled = cv2.resize(image, None, fx=scale, fy=scale, interpolation=cv2.INTER_LINEAR)
    widths = grid_widths(rescaled, um_per_px, phi_deg)
    assert widths.line_um == pytest.approx(scale * GridPhantom.LINE_UM, rel=WIDTH_TOLERANCE / 2)
    assert widths.square_um == pytest.approx(scale * GridPhantom.SQUARE_UM, rel=WIDTH_TOLERANCE / 2)
    assert abs(widths.line_um / GridPhantom.LINE_UM - 1.0) > WIDTH_TOLERANCE
    assert abs(widths.square_um / GridPhantom.SQUARE_UM - 1.0) > WIDTH_TOLERANCE


def test_corrupted_frames_are_rejected_and_bridged_without_a_reset(cells: Path, cells_replay, tmp_path: Path) -> None:
    clean_out, clean = cells_replay
    seqs, true_um = read_truth(cells / "truth.csv")
    assert seqs.tolist() == list(range(len(seqs)))
    fov_um = load_config().active_probe.fov_um
    assert all(np.hypot(*(true_um[seq] - true_um[source])) > fov_um for seq, source in DISPLACED.items())
    corrupted = write_corrupted_copy(
        cells, tmp_path / "recording", blank=BLANK, saturated=SATURATED, displaced=DISPLACED
    )
    summary = _replay(corrupted, tmp_path / "replay")
    positions = read_positions(tmp_path / "replay" / "positions.csv")
    rejected = dict(
        zip(positions["seq"][~positions["accepted"]].tolist(), positions["reason"][~positions["accepted"]].tolist())
    )

    assert set(rejected) == set(BLANK) | set(SATURATED) | set(DISPLACED)
    assert {rejected[seq] for seq in BLANK} <= FRAME_CHECK_REASONS["blank"]
    assert {rejected[seq] for seq in SATURATED} <= FRAME_CHECK_REASONS["saturated"]
    assert {rejected[seq] for seq in DISPLACED} <= PEAK_REASONS
    drift = drift_against_truth(corrupted, tmp_path / "replay" / "positions.csv")
    assert drift["max_drift_fraction"] < MAX_DRIFT_FRACTION, drift
    # No reset: the mosaic spans the same area as the clean replay's (to a working pixel).
    assert summary.mosaic_size_um == pytest.approx(clean.mosaic_size_um, abs=summary.um_per_px * 1.01)
    clean_image, _ = read_ome_mosaic(clean_out / "mosaic.ome.tif")
    image, _ = read_ome_mosaic(tmp_path / "replay" / "mosaic.ome.tif")
    assert np.count_nonzero(image) == pytest.approx(np.count_nonzero(clean_image), rel=0.01)
