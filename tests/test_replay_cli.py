"""`endoscan replay`, run as a user runs it: a short simulated recording as a TIFF stack, a folder of PNGs, a video."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import tifffile

from sim_recordings import drift_against_truth, read_ome_mosaic, read_positions, record_spiral

REPO_ROOT = Path(__file__).resolve().parents[1]
OUTPUTS = ("mosaic.ome.tif", "mosaic.png", "positions.csv", "summary.json")
SUMMARY_FIELDS = {
    "frames",
    "rejected",
    "elapsed_s",
    "fps",
    "um_per_px",
    "mosaic_size_um",
    "refined",
    "overlap_constraints",
    "max_refinement_um",
}
SPIRAL_DIAMETER_UM = 300.0
# The working frame spans the 240 um bundle with 200 px; the simulated camera has 0.4 um pixels.
WORKING_UM_PER_PX = 1.2


def run_replay(*args: str | Path) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "endoscan.cli", "replay", *map(str, args)],
        cwd=REPO_ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )


@pytest.fixture(scope="module")
def recording(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return record_spiral(tmp_path_factory.mktemp("small"), diameter_um=SPIRAL_DIAMETER_UM)


@pytest.fixture(scope="module")
def tiff_replay(recording: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, subprocess.CompletedProcess]:
    out = tmp_path_factory.mktemp("tiff_replay")
    result = run_replay(recording / "frames.tif", "--background", recording / "background.tif", "--out", out)
    return out, result


def test_tiff_replay_writes_the_four_outputs(recording: Path, tiff_replay) -> None:
    out, result = tiff_replay
    assert result.returncode == 0, result.stderr
    assert all((out / name).is_file() for name in OUTPUTS)
    summary = json.loads((out / "summary.json").read_text())
    assert json.loads(result.stdout) == summary
    assert set(summary) == SUMMARY_FIELDS

    frames = json.loads((recording / "meta.json").read_text())["frames"]
    with open(out / "positions.csv", newline="") as file:
        assert next(csv.reader(file)) == [
            "seq",
            "x_um",
            "y_um",
            "quality",
            "accepted",
            "reason",
            "live_x_um",
            "live_y_um",
        ]
    positions = read_positions(out / "positions.csv")
    assert summary["frames"] == frames == len(positions["seq"])
    assert positions["seq"].tolist() == list(range(frames))
    assert summary["rejected"] == int(np.count_nonzero(~positions["accepted"]))
    assert summary["um_per_px"] == pytest.approx(WORKING_UM_PER_PX)
    assert summary["fps"] == pytest.approx(frames / summary["elapsed_s"], rel=0.01)
    # The mosaic spans the spiral's sweep plus a field of view (minus the mask margin), in both axes.
    for size_um in summary["mosaic_size_um"]:
        assert 240.0 < size_um < SPIRAL_DIAMETER_UM + 240.0

    image, um_per_px = read_ome_mosaic(out / "mosaic.ome.tif")
    assert um_per_px == pytest.approx(summary["um_per_px"])
    assert (image.shape[1] - 1) * um_per_px == pytest.approx(summary["mosaic_size_um"][0], abs=0.1)
    png = cv2.imread(str(out / "mosaic.png"), cv2.IMREAD_UNCHANGED)
    assert png.dtype == np.uint8 and png.shape == image.shape
    assert drift_against_truth(recording, out / "positions.csv")["max_drift_fraction"] < 0.01


def test_folder_of_pngs_replays_to_the_same_positions(recording: Path, tiff_replay, tmp_path: Path) -> None:
    folder = tmp_path / "frames"
    folder.mkdir()
    for seq, pixels in enumerate(tifffile.imread(recording / "frames.tif")):
        cv2.imwrite(str(folder / f"frame_{seq:05d}.png"), pixels)
    result = run_replay(
        folder, "--background", recording / "background.tif", "--um-per-px", "0.4", "--out", tmp_path / "out"
    )
    assert result.returncode == 0, result.stderr
    assert (tmp_path / "out" / "positions.csv").read_text() == (tiff_replay[0] / "positions.csv").read_text()


def test_mjpg_video_replays_with_the_scale_from_the_field_of_view(recording: Path, tmp_path: Path) -> None:
    frames = tifffile.imread(recording / "frames.tif")
    video = tmp_path / "scan.avi"
    rows, cols = frames.shape[1:]
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 120.0, (cols, rows), isColor=False)
    for pixels in frames:
        writer.write(pixels)
    writer.release()
    result = run_replay(video, "--background", recording / "background.tif", "--out", tmp_path / "out")
    assert result.returncode == 0, result.stderr
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert summary["frames"] == len(frames)
    # No meta.json beside the video: the scale is the probe's 240 um field over the bundle found in the background.
    assert summary["um_per_px"] == pytest.approx(WORKING_UM_PER_PX, rel=0.005)
    assert drift_against_truth(recording, tmp_path / "out" / "positions.csv")["max_drift_fraction"] < 0.01


@pytest.mark.parametrize("missing", ["frames", "background"])
def test_a_missing_path_is_one_line_and_exit_code_2(recording: Path, tmp_path: Path, missing: str) -> None:
    absent = tmp_path / "absent.tif"
    frames = absent if missing == "frames" else recording / "frames.tif"
    background = absent if missing == "background" else recording / "background.tif"
    result = run_replay(frames, "--background", background, "--out", tmp_path / "out")
    assert result.returncode == 2
    assert "Traceback" not in result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("endoscan replay: ") and str(absent) in lines[0]
    assert not (tmp_path / "out").exists()


def test_no_refine_writes_the_live_positions_and_says_so(recording: Path, tiff_replay, tmp_path: Path) -> None:
    result = run_replay(
        recording / "frames.tif", "--background", recording / "background.tif", "--no-refine", "--out", tmp_path
    )
    assert result.returncode == 0, result.stderr
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["refined"] is False and summary["overlap_constraints"] == 0
    with open(tmp_path / "positions.csv", newline="") as file:
        rows = list(csv.DictReader(file))
    assert all(row["x_um"] == row["live_x_um"] and row["y_um"] == row["live_y_um"] for row in rows)
    # With the refinement the two columns differ (the full solve moves every keyframe a little).
    with open(tiff_replay[0] / "positions.csv", newline="") as file:
        refined_rows = list(csv.DictReader(file))
    assert any(row["x_um"] != row["live_x_um"] for row in refined_rows)
