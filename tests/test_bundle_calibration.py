"""Bundle calibration on real fibre-bundle images, its file format, and the `endoscan bundle inspect` command.

Ground truth for the bundle geometry is measured here by a separate, deliberately simple method: along the row and
the column through the centre (averaged over 21 lines, smoothed over 5 px), the bundle's edges are where the
profile rises and falls most steeply; the chord midpoints give the centre and the half-chords the radius, iterated
so that both chords pass through the centre. The core spacing is checked against the density of cores counted as
local maxima: a hexagonal lattice of centre-to-centre spacing d has one core per sqrt(3)/2 d^2.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest
import tifffile

from endoscan.cli import CommandError, main
from endoscan.commands import bundle as bundle_command
from engine.bundle_calibration import (
    BundleCalibration,
    BundleCalibrationError,
    calibrate_bundle,
    load_calibration,
    save_calibration,
)

CALIBRATION_IMAGES = ("FujikuraHD1", "raw_example_calib", "tissue_paper_back")


@pytest.fixture(scope="module")
def images(bundle_data_dir: Path) -> dict[str, np.ndarray]:
    names = CALIBRATION_IMAGES + ("tissue_paper",)
    return {name: tifffile.imread(bundle_data_dir / f"{name}.tif") for name in names}


def _steepest_rise_and_fall(profile: np.ndarray, box_px: int = 5) -> tuple[float, float]:
    smooth = np.convolve(profile, np.ones(box_px) / box_px, mode="same")
    slope = np.diff(smooth)[box_px:-box_px]
    return box_px + int(np.argmax(slope)) + 0.5, box_px + int(np.argmin(slope)) + 0.5


def _chord_geometry(image: np.ndarray, half_band_px: int = 10) -> tuple[float, float, float]:
    """(x, y, radius) from the steepest edges along the central row and column."""
    pixels = image.astype(np.float64)
    row, col = pixels.shape[0] // 2, pixels.shape[1] // 2
    for _ in range(3):
        left, right = _steepest_rise_and_fall(pixels[row - half_band_px : row + half_band_px + 1].mean(axis=0))
        col = int(round(0.5 * (left + right)))
        top, bottom = _steepest_rise_and_fall(pixels[:, col - half_band_px : col + half_band_px + 1].mean(axis=1))
        row = int(round(0.5 * (top + bottom)))
    return 0.5 * (left + right), 0.5 * (top + bottom), 0.25 * (right - left + bottom - top)


@pytest.mark.parametrize("name", CALIBRATION_IMAGES)
def test_centre_and_radius_match_the_edges_seen_along_the_central_chords(images, name):
    calibration = calibrate_bundle(images[name])
    x, y, radius = _chord_geometry(images[name])
    assert calibration.center_px == pytest.approx((x, y), abs=2.5)
    assert calibration.radius_px == pytest.approx(radius, abs=2.5)
    assert calibration.image_shape == images[name].shape
    assert calibration.edge_fit_rms_px < 1.0


def test_tissue_across_the_field_does_not_move_the_fitted_edge(images):
    on_tissue = calibrate_bundle(images["tissue_paper"])
    on_background = calibrate_bundle(images["tissue_paper_back"])
    assert on_tissue.center_px == pytest.approx(on_background.center_px, abs=1.0)
    assert on_tissue.radius_px == pytest.approx(on_background.radius_px, abs=1.0)


def test_bundle_running_off_three_sides_of_the_sensor_is_still_located(images):
    whole = calibrate_bundle(images["FujikuraHD1"])
    top, left = 100, 150
    clipped = calibrate_bundle(images["FujikuraHD1"][top:900, left:1100])
    assert clipped.center_px == pytest.approx((whole.center_px[0] - left, whole.center_px[1] - top), abs=1.0)
    assert clipped.radius_px == pytest.approx(whole.radius_px, abs=1.0)


def _spacing_from_core_density(image: np.ndarray, center_px: tuple[float, float], side_px: int = 300) -> float:
    x, y = int(round(center_px[0])), int(round(center_px[1]))
    region = image[y - side_px // 2 : y + side_px // 2, x - side_px // 2 : x + side_px // 2].astype(np.float32)
    smooth = cv2.GaussianBlur(region, (0, 0), 1.0)
    local_max = smooth == cv2.dilate(smooth, np.ones((3, 3), np.uint8))
    cores = int(np.count_nonzero(local_max & (smooth > cv2.GaussianBlur(region, (0, 0), 6.0))))
    return math.sqrt(2.0 * side_px**2 / (math.sqrt(3.0) * cores))


def test_core_spacing_is_the_centre_to_centre_distance(images):
    for name in ("FujikuraHD1", "raw_example_calib"):
        calibration = calibrate_bundle(images[name])
        by_density = _spacing_from_core_density(images[name], calibration.center_px)
        assert calibration.core_spacing_px == pytest.approx(by_density, rel=0.04), name


def test_core_spacing_is_plausible_and_the_same_for_bundles_of_one_type(images):
    fujikura = calibrate_bundle(images["FujikuraHD1"]).core_spacing_px
    tissue = calibrate_bundle(images["tissue_paper"]).core_spacing_px
    assert 3.0 < fujikura < 8.0
    assert tissue == pytest.approx(fujikura, rel=0.02)


def test_image_without_a_bundle_is_refused():
    with pytest.raises(BundleCalibrationError, match="uniform"):
        calibrate_bundle(np.full((200, 200), 40, np.uint8))
    with pytest.raises(BundleCalibrationError, match="2-D"):
        calibrate_bundle(np.zeros((64, 64, 3), np.uint8))


def test_calibration_file_round_trip(tmp_path, images):
    calibration = calibrate_bundle(images["raw_example_calib"])
    path = tmp_path / "bundle.json"
    save_calibration(calibration, path)
    assert load_calibration(path) == calibration
    document = json.loads(path.read_text())
    assert document["format"] == "endoscan.bundle_calibration"
    assert document["format_version"] == 1
    assert document["center_x_px"] == calibration.center_px[0]
    assert document["image_rows"] == calibration.image_shape[0]


def _sample_document() -> dict:
    return {
        "format": "endoscan.bundle_calibration",
        "format_version": 1,
        "center_x_px": 320.0,
        "center_y_px": 310.0,
        "radius_px": 300.0,
        "core_spacing_px": 3.0,
        "image_rows": 640,
        "image_cols": 640,
        "edge_fit_rms_px": 0.4,
    }


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"radius": 300.0}, "radius: unknown key"),
        ({"radius_px": None}, "radius_px"),
        ({"radius_px": -5.0}, "radius_px"),
        ({"core_spacing_px": "3"}, "core_spacing_px"),
        ({"format_version": 2}, "format_version: expected 1, got 2"),
        ({"format": "pybundle"}, "format: expected"),
    ],
)
def test_malformed_calibration_file_names_the_problem(tmp_path, change, message):
    document = _sample_document()
    document.update(change)
    document = {key: value for key, value in document.items() if value is not None}
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(document))
    with pytest.raises(BundleCalibrationError, match=message) as raised:
        load_calibration(path)
    assert str(path) in str(raised.value)


def test_calibration_file_that_is_not_json_is_refused(tmp_path):
    path = tmp_path / "bundle.json"
    path.write_bytes(b"\x80\x04\x95pickle")
    with pytest.raises(BundleCalibrationError, match="cannot read|not valid JSON"):
        load_calibration(path)
    with pytest.raises(BundleCalibrationError, match="file not found"):
        load_calibration(tmp_path / "missing.json")


def test_calibration_values_are_checked_on_construction():
    with pytest.raises(BundleCalibrationError, match="core_spacing_px"):
        BundleCalibration(center_px=(1.0, 2.0), radius_px=10.0, core_spacing_px=1.0, image_shape=(64, 64))
    with pytest.raises(BundleCalibrationError, match="center_px"):
        BundleCalibration(center_px=(math.nan, 2.0), radius_px=10.0, core_spacing_px=3.0, image_shape=(64, 64))


def _run_inspect(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="endoscan")
    bundle_command.register(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(["bundle", "inspect", *argv])
    return args.handler(args)


def test_inspect_prints_json_and_writes_png_and_calibration(tmp_path, bundle_data_dir, capsys):
    out = tmp_path / "processed.png"
    saved = tmp_path / "bundle.json"
    argv = [
        str(bundle_data_dir / "tissue_paper.tif"),
        "--background",
        str(bundle_data_dir / "tissue_paper_back.tif"),
        "--out",
        str(out),
        "--save-calibration",
        str(saved),
        "--working-px",
        "160",
        "--json",
    ]
    assert _run_inspect(argv) == 0
    figures = json.loads(capsys.readouterr().out)
    expected = calibrate_bundle(tifffile.imread(bundle_data_dir / "tissue_paper_back.tif"))
    assert figures["center_px"] == pytest.approx(list(expected.center_px), abs=1e-3)
    assert figures["radius_px"] == pytest.approx(expected.radius_px, abs=1e-3)
    assert figures["core_spacing_px"] == pytest.approx(expected.core_spacing_px, abs=1e-3)
    png = cv2.imread(str(out), cv2.IMREAD_UNCHANGED)
    assert png.dtype == np.uint8 and png.shape == (160, 160)
    assert png[0, 0] == 0 and png[80, 80 - 40 : 80 + 40].std() > 20
    assert load_calibration(saved).center_px == pytest.approx(expected.center_px, abs=1e-9)


def test_inspect_without_background_calibrates_on_the_image_and_prints_a_table(bundle_data_dir, capsys):
    assert _run_inspect([str(bundle_data_dir / "FujikuraHD1.tif")]) == 0
    text = capsys.readouterr().out
    assert "core spacing" in text and "centre (x, y)" in text


def test_inspect_of_a_missing_or_unreadable_file_is_a_one_line_error(tmp_path):
    with pytest.raises(CommandError, match="file not found"):
        _run_inspect([str(tmp_path / "nothing.tif")])
    garbage = tmp_path / "garbage.tif"
    garbage.write_text("not an image")
    with pytest.raises(CommandError, match="cannot read image") as raised:
        _run_inspect([str(garbage)])
    assert "\n" not in str(raised.value)


def test_endoscan_main_reports_a_missing_image_in_one_line_and_exits_2(tmp_path, capsys):
    assert main(["bundle", "inspect", str(tmp_path / "nothing.tif")]) == 2
    error_lines = capsys.readouterr().err.strip().splitlines()
    assert error_lines == [f"endoscan bundle: {tmp_path / 'nothing.tif'}: file not found"]
