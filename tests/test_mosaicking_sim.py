"""Mosaicking of simulated open-loop scans, against the simulator's ground truth: what "mosaicking works" means.

Every scan is the paper's: a 1.1 mm spiral at 1000 um/s, 120 fps, tissue deformation on, fixed seeds. Each recording
is made once per module and replayed through endoscan's offline replay, which runs the live pipeline. The grid is
the simulator's printed grid phantom (marker soaked into paper, whose fibres are the texture inside the squares).
"""

from __future__ import annotations

import csv
import gc
import json
import weakref
from pathlib import Path

import cv2
import numpy as np
import pytest
import tifffile

from drivers.sim.phantoms import GridPhantom
from endoscan.configuration import load_config
from endoscan.offline_replay import ReplaySummary, replay
from endoscan.sim_recording import read_truth
from engine.bundle_calibration import calibrate_bundle
from engine.global_positioning import KeyframePositions
from engine.imaging import ImagingPipeline
from engine.mosaic_seams import overlapping_pairs, seam_figures
from engine.mosaicker import Mosaicker, MosaickerConfig
from engine.ports import Frame
from sim_recordings import (
    drift_against_truth,
    drift_of_estimates,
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


def _replay(recording: Path, out_dir: Path, refine: bool = True) -> ReplaySummary:
    probe = load_config().active_probe
    return replay(recording / "frames.tif", out_dir, probe, background_path=recording / "background.tif", refine=refine)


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
def grid_replays(paper_grid: Path, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """The grid replayed with the global refinement (the default) and with the keyframe chain alone."""
    outs = {"refined": tmp_path_factory.mktemp("grid_replay"), "chain": tmp_path_factory.mktemp("grid_chain")}
    _replay(paper_grid, outs["refined"])
    _replay(paper_grid, outs["chain"], refine=False)
    return outs


@pytest.fixture(scope="module")
def grid_mosaic(grid_replays: dict[str, Path], paper_grid: Path) -> tuple[np.ndarray, float, float]:
    image, um_per_px = read_ome_mosaic(grid_replays["refined"] / "mosaic.ome.tif")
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
    # No reset: the mosaic spans the same area as the clean replay's. It is composed of the keyframes, and the
    # rejected frames shift which frames become keyframes, so its edge may move by up to a keyframe step.
    keyframe_step_um = MosaickerConfig().keyframe_shift_px * summary.um_per_px
    assert summary.mosaic_size_um == pytest.approx(clean.mosaic_size_um, abs=keyframe_step_um)
    clean_image, _ = read_ome_mosaic(clean_out / "mosaic.ome.tif")
    image, _ = read_ome_mosaic(tmp_path / "replay" / "mosaic.ome.tif")
    assert np.count_nonzero(image) == pytest.approx(np.count_nonzero(clean_image), rel=0.01)


def _live_drift(recording: Path, positions_csv: Path) -> dict[str, float]:
    """Drift of the live estimates (with the incremental solve) a refined replay also writes."""
    with open(positions_csv, newline="") as file:
        rows = [row for row in csv.DictReader(file) if row["accepted"] == "1"]
    seqs = np.array([int(row["seq"]) for row in rows])
    return drift_of_estimates(
        recording, seqs, np.array([[float(row["live_x_um"]), float(row["live_y_um"])] for row in rows])
    )


def test_global_refinement_lowers_the_grids_max_error_and_drift(paper_grid: Path, grid_replays) -> None:
    chain = drift_against_truth(paper_grid, grid_replays["chain"] / "positions.csv")
    refined = drift_against_truth(paper_grid, grid_replays["refined"] / "positions.csv")
    live = _live_drift(paper_grid, grid_replays["refined"] / "positions.csv")
    summary = json.loads((grid_replays["refined"] / "summary.json").read_text())
    # The chain alone: about 1.4 um at worst on this recording (the fixed pattern divided out); tied turn to turn:
    # under 1 um, and the median halved.
    assert summary["refined"] and summary["overlap_constraints"] > 100  # one per second keyframe, after a turn
    assert refined["max_error_um"] < 0.8 * chain["max_error_um"], (refined, chain)
    assert refined["median_error_um"] < 0.7 * chain["median_error_um"], (refined, chain)
    assert refined["max_error_um"] < 1.5
    assert live["max_error_um"] < 0.8 * chain["max_error_um"], (live, chain)


def test_refined_mosaic_has_no_gap_between_spiral_turns(grid_mosaic) -> None:
    image, um_per_px, _ = grid_mosaic
    rows, cols = image.shape
    yy, xx = np.mgrid[:rows, :cols]
    centre_y, centre_x = (rows - 1) / 2.0, (cols - 1) / 2.0
    # Inside the scanned disc (the spiral's sweep, shrunk by the drag, plus the field of view), every pixel has data.
    radius_px = 0.8 * min(rows, cols) / 2.0
    inside = (xx - centre_x) ** 2 + (yy - centre_y) ** 2 < radius_px**2
    assert np.count_nonzero(image[inside] == 0.0) == 0


def test_seams_between_turns_are_smaller_at_the_refined_positions(cells: Path) -> None:
    frames = tifffile.imread(cells / "frames.tif")
    background = tifffile.imread(cells / "background.tif")
    meta = json.loads((cells / "meta.json").read_text())
    mosaicker = Mosaicker(ImagingPipeline(calibrate_bundle(background), background=background), meta["um_per_px"])
    for seq, pixels in enumerate(frames):
        mosaicker.add(Frame(seq=seq, t_acq_s=seq / meta["fps"], pixels=pixels, um_per_px=meta["um_per_px"]))
    mosaicker.refine()
    positioning = mosaicker.global_positioning
    assert positioning is not None
    refined_um = positioning.keyframe_positions_um(KeyframePositions.refined)
    chain_um = positioning.keyframe_positions_um(KeyframePositions.chain)
    pairs = overlapping_pairs(
        refined_um, mosaicker.um_per_px, positioning.mask.shape[0], positioning.config.chain_exclusion_keyframes
    )
    images = positioning.keyframe_images()
    chain = seam_figures(images, positioning.mask, chain_um, mosaicker.um_per_px, pairs)
    refined = seam_figures(images, positioning.mask, refined_um, mosaicker.um_per_px, pairs)
    assert chain.pairs > 1000
    assert refined.mean_abs_difference < chain.mean_abs_difference, (refined, chain)


def brick_wall_png(path: Path, seed: int = 7) -> Path:
    """A 512 px brick wall (uint8) for 2 um/px: bricks 70 um wide and 200 um tall in columns offset at random,
    bright 8 um mortar, grainy faces, turned 7 degrees; like scikit-image's brick photograph, the bundle often sees
    only parallel mortar lines near its centre, with the joints that fix the motion along them towards its edge."""
    rng = np.random.default_rng(seed)
    side, width_px, height_px, mortar_px = 1024, 35, 100, 4
    rows, cols = np.mgrid[:side, :side].astype(np.float32)
    column = (cols // width_px).astype(int)
    offsets = rng.uniform(0.0, height_px, side // width_px + 1)[column]
    mortar = (cols % width_px < mortar_px) | ((rows + offsets) % height_px < mortar_px)
    wall = cv2.GaussianBlur(
        (np.where(mortar, 200.0, 70.0) + rng.normal(0.0, 6.0, (side, side))).astype(np.float32), (0, 0), 0.8
    )
    turned = cv2.warpAffine(wall, cv2.getRotationMatrix2D((side / 2, side / 2), 7.0, 1.0), (side, side))
    cv2.imwrite(str(path), np.clip(turned[256:768, 256:768], 0, 255).astype(np.uint8))
    return path


def test_a_brick_wall_is_tracked_through_the_ridges_of_its_mortar_lines(tmp_path: Path) -> None:
    """A 700 um spiral over a brick wall, no command (a replay): before the ridge retries (the whole frames over
    their overlap, and against the last accepted frame) 278 of its 294 frames were rejected, the track lost after
    16 frames and a run of parallel mortar lines, never found again; now 1 is, and the whole spiral is tracked to
    0.9 um."""
    wall = brick_wall_png(tmp_path / "brick.png")
    recording = record_spiral(
        tmp_path / "recording", diameter_um=700.0, phantom=str(wall), image_um_per_px=2.0, deformation=False
    )
    _replay(recording, tmp_path / "replay")
    positions = read_positions(tmp_path / "replay" / "positions.csv")
    assert positions["accepted"].mean() > 0.95
    drift = drift_against_truth(recording, tmp_path / "replay" / "positions.csv")
    truth_seq, truth_um = read_truth(recording / "truth.csv")
    whole_path_um = float(np.sum(np.linalg.norm(np.diff(truth_um, axis=0), axis=1)))
    assert drift["path_length_um"] > 0.95 * whole_path_um
    assert drift["max_error_um"] < 5.0
    assert drift["max_drift_fraction"] < 0.002


def test_each_scan_starts_a_pose_graph_of_its_own_and_a_mosaic_let_go_is_freed(cells: Path) -> None:
    # A session scanning for hours kept every scan's keyframes and mosaics in the vision worker (some 10 MB a scan).
    frames = tifffile.imread(cells / "frames.tif")
    background = tifffile.imread(cells / "background.tif")
    calibration = calibrate_bundle(background)
    scale = load_config().active_probe.fov_um / calibration.diameter_px
    mosaicker = Mosaicker(ImagingPipeline(calibration, background=background), scale)
    half = len(frames) // 2

    def scan(start: int, stop: int) -> None:
        for seq in range(start, stop):
            mosaicker.add(Frame(seq=seq, t_acq_s=seq / 120.0, pixels=frames[seq], um_per_px=scale))

    scan(0, half)
    first = weakref.ref(mosaicker.mosaic)
    graph = mosaicker.global_positioning
    assert graph is not None and graph.graph.nodes > 20
    second = mosaicker.new_mosaic()
    graph = mosaicker.global_positioning
    assert graph is not None and graph.graph.nodes == 1  # the keyframe the track stands on, as its anchor
    gc.collect()
    assert first() is None
    scan(half, len(frames))
    assert graph.graph.nodes > 20
    composed = mosaicker.keyframe_mosaic(of=second)
    assert composed is not None and composed.coverage_mm2 > 0.1
