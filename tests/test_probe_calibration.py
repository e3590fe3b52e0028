"""Probe calibration: fitting phi and L from repeated linear scans, and the calibration files."""

from __future__ import annotations

import json
import math
from datetime import UTC, datetime, timedelta, timezone
from pathlib import Path

import numpy as np
import pytest

from engine.bundle_calibration import BundleCalibration
from engine.probe_calibration import (
    ProbeCalibration,
    ProbeCalibrationError,
    find_probe_calibration,
    fit_image_to_drive,
    load_probe_calibration,
    save_probe_calibration,
)
from engine.servo import ImageToDrive

PHI_DEG = 12.0
SCALE = 1.02
T0 = datetime(2024, 5, 6, 9, 30, 0, tzinfo=UTC)


def repeated_scans(
    repeats: int = 5,
    points: int = 120,
    length_um: float = 800.0,
    noise_um: float = 1.0,
    phi_wobble_deg: float = 0.1,
    along_y: bool = False,
    seed: int = 4,
):
    """Linear scans as displacements from their start, as the mosaic would measure them: each repeat's probe sits a
    little differently (phi_wobble_deg), and the noise of the first frame offsets the whole repeat."""
    rng = np.random.default_rng(seed)
    drive, image, label = [], [], []
    for r in range(repeats):
        s_um = np.linspace(0.0, length_um, points)
        d = np.stack([s_um, np.zeros(points)] if not along_y else [np.zeros(points), s_um], axis=1)
        mapping = ImageToDrive(SCALE, math.radians(PHI_DEG + rng.normal(0.0, phi_wobble_deg)))
        seen_um = mapping.to_image(d) + rng.normal(0.0, noise_um, (points, 2))
        image.append(seen_um - seen_um[0])
        drive.append(d)
        label.append(np.full(points, r))
    return np.concatenate(drive), np.concatenate(image), np.concatenate(label)


# --- fitting -----------------------------------------------------------------------------------------------------


def test_fit_recovers_phi_and_scale_from_noisy_repeats():
    drive, image, repeat = repeated_scans()
    fit = fit_image_to_drive(drive, image, repeat)
    assert abs(fit.phi_deg - PHI_DEG) < 0.2
    assert fit.scale == pytest.approx(SCALE, abs=0.002)
    assert fit.samples == 600 and fit.repeats == 5
    # 1 um of noise per axis is 1.4 um of 2-D distance; the wobble between repeats adds a little.
    assert 1.3 < fit.residual_um < 1.8
    assert 0.02 < fit.repeat_spread_deg < 0.2
    # The spread is the confidence figure: a probe that sits differently in every repeat shows in it.
    loose = fit_image_to_drive(*repeated_scans(phi_wobble_deg=1.0))
    assert 0.3 < loose.repeat_spread_deg < 2.0 and abs(loose.phi_deg - PHI_DEG) < 1.0
    mapped = fit.image_to_drive().to_drive(image[repeat == 0] - image[repeat == 0][0])
    np.testing.assert_allclose(mapped, drive[repeat == 0], atol=8.0)


def test_fit_takes_x_and_y_scans_together_and_any_rotation():
    x_drive, x_image, x_repeat = repeated_scans(repeats=3, phi_wobble_deg=0.0)
    y_drive, y_image, y_repeat = repeated_scans(repeats=3, phi_wobble_deg=0.0, along_y=True, seed=5)
    fit = fit_image_to_drive(
        np.concatenate([x_drive, y_drive]), np.concatenate([x_image, y_image]), np.concatenate([x_repeat, y_repeat + 3])
    )
    assert abs(fit.phi_deg - PHI_DEG) < 0.05 and fit.scale == pytest.approx(SCALE, abs=0.001)
    upside_down = ImageToDrive(0.8, math.radians(-170.0))
    drive = np.random.default_rng(1).uniform(-300.0, 300.0, (50, 2))
    fit = fit_image_to_drive(drive, upside_down.to_image(drive))
    assert fit.phi_deg == pytest.approx(-170.0) and fit.scale == pytest.approx(0.8)
    assert fit.residual_um < 1e-9 and fit.repeat_spread_deg is None and fit.repeats == 1


def test_fit_takes_leg_end_points_through_the_origin():
    # One pair per leg of out-and-back scans, each from its own start: nothing to centre, the origin is exact.
    rng = np.random.default_rng(8)
    legs = np.array([[600.0, 0.0], [-600.0, 0.0]] * 4)
    seen = ImageToDrive(SCALE, math.radians(PHI_DEG)).to_image(legs) + rng.normal(0.0, 1.0, legs.shape)
    fit = fit_image_to_drive(legs, seen)
    assert abs(fit.phi_deg - PHI_DEG) < 0.2 and fit.scale == pytest.approx(SCALE, abs=0.003)
    outward_only = fit_image_to_drive(legs[::2], seen[::2])
    assert abs(outward_only.phi_deg - PHI_DEG) < 0.2


def test_fit_refuses_data_it_cannot_use():
    drive, image, repeat = repeated_scans(repeats=2, points=10)
    with pytest.raises(ProbeCalibrationError, match=r"drive_um must have shape \(N, 2\), got \(20,\)"):
        fit_image_to_drive(drive[:, 0], image)
    with pytest.raises(ProbeCalibrationError, match="must pair up"):
        fit_image_to_drive(drive, image[:-1])
    with pytest.raises(ProbeCalibrationError, match="image_um contains NaN"):
        fit_image_to_drive(drive, np.where(image > 0, np.nan, image))
    with pytest.raises(ProbeCalibrationError, match="repeat must label each of the 20 pairs"):
        fit_image_to_drive(drive, image, repeat[:-1])
    with pytest.raises(ProbeCalibrationError, match="repeat 9 has 1 pair; a repeat needs at least 2"):
        fit_image_to_drive(drive, image, np.where(np.arange(20) == 0, 9, repeat))
    with pytest.raises(ProbeCalibrationError, match="all pairs: the commanded drive displacements do not move"):
        fit_image_to_drive(np.zeros((10, 2)), image[:10])
    standing = drive.copy()
    standing[repeat == 1] = 0.0
    with pytest.raises(ProbeCalibrationError, match="repeat 1: the commanded drive displacements do not move"):
        fit_image_to_drive(standing, image, repeat)
    with pytest.raises(ProbeCalibrationError, match="the mosaic did not follow the scan"):
        fit_image_to_drive(drive, np.full_like(image, 0.5))


# --- files -------------------------------------------------------------------------------------------------------


def calibration(probe: str = "gastroflex_uhd", created_utc: datetime = T0) -> ProbeCalibration:
    drive, image, repeat = repeated_scans()
    bundle = BundleCalibration(
        center_px=(321.5, 318.25), radius_px=300.5, core_spacing_px=7.4, image_shape=(640, 640), edge_fit_rms_px=0.3
    )
    return ProbeCalibration.from_fit(
        probe,
        fit_image_to_drive(drive, image, repeat),
        created_utc=created_utc,
        background_file="background_20240506.tif",
        bundle=bundle,
    )


def test_calibration_round_trips_through_json(tmp_path: Path):
    original = calibration()
    written = save_probe_calibration(original, tmp_path)
    assert written == tmp_path / "gastroflex_uhd_20240506T093000Z.json"
    assert json.loads(written.read_text())["created_utc"] == "2024-05-06T09:30:00Z"
    assert load_probe_calibration(written) == original
    bare = ProbeCalibration(probe="endocytoscope", created_utc=T0, phi_deg=-3.5, scale=1.0)
    assert load_probe_calibration(save_probe_calibration(bare, tmp_path / "bare.json")) == bare
    np.testing.assert_allclose(
        original.image_to_drive().to_drive([1.0, 0.0]), original.fit.image_to_drive().to_drive([1.0, 0.0])
    )


def test_calibration_times_are_kept_in_utc():
    local = datetime(2024, 5, 6, 11, 30, 0, tzinfo=timezone(timedelta(hours=2)))
    assert ProbeCalibration(probe="p", created_utc=local, phi_deg=0.0, scale=1.0).created_utc == T0
    with pytest.raises(ProbeCalibrationError, match="time zone"):
        ProbeCalibration(probe="p", created_utc=datetime(2024, 5, 6), phi_deg=0.0, scale=1.0)
    with pytest.raises(ProbeCalibrationError, match="probe must be a name"):
        ProbeCalibration(probe="../etc", created_utc=T0, phi_deg=0.0, scale=1.0)
    with pytest.raises(ProbeCalibrationError, match="scale"):
        ProbeCalibration(probe="p", created_utc=T0, phi_deg=0.0, scale=0.0)


@pytest.mark.parametrize(
    "edit, message",
    [
        (lambda d: d.update(format="endoscan.bundle_calibration"), "format: expected 'endoscan.probe_calibration'"),
        (lambda d: d.update(format_version=2), "format_version: expected 1, got 2"),
        (lambda d: d.update(phi_deg_typo=1.0), "phi_deg_typo: unknown key"),
        (lambda d: d.pop("scale"), "scale: Field required"),
        (lambda d: d.update(scale=-1.0), "scale: Input should be greater than 0"),
        (lambda d: d.update(phi_deg="12"), "phi_deg: Input should be a valid number"),
        (lambda d: d.update(created_utc="2024-05-06T09:30:00"), "created_utc: Input should have timezone info"),
        (lambda d: d["bundle"].update(radius_px=0.0), "bundle.radius_px: Input should be greater than 0"),
        (lambda d: d["bundle"].update(core_spacing_px=1.0), "bundle: core_spacing_px must be within"),
        (lambda d: d["fit"].pop("repeats"), "fit.repeats: Field required"),
    ],
)
def test_malformed_files_name_the_problem(tmp_path: Path, edit, message):
    path = save_probe_calibration(calibration(), tmp_path / "c.json")
    document = json.loads(path.read_text())
    edit(document)
    path.write_text(json.dumps(document))
    with pytest.raises(ProbeCalibrationError, match=f"^{path}: {message}"):
        load_probe_calibration(path)


def test_unreadable_files_name_the_problem(tmp_path: Path):
    with pytest.raises(ProbeCalibrationError, match="file not found"):
        load_probe_calibration(tmp_path / "missing.json")
    (tmp_path / "broken.json").write_text('{"format": ')
    with pytest.raises(ProbeCalibrationError, match="broken.json: not valid JSON"):
        load_probe_calibration(tmp_path / "broken.json")
    (tmp_path / "list.json").write_text("[1, 2]")
    with pytest.raises(ProbeCalibrationError, match="list.json: expected a JSON object, got list"):
        load_probe_calibration(tmp_path / "list.json")


def test_start_up_picks_the_newest_calibration_of_the_probe(tmp_path: Path):
    for days, probe in [(0, "gastroflex_uhd"), (3, "gastroflex_uhd"), (1, "gastroflex_uhd"), (9, "endocytoscope")]:
        save_probe_calibration(calibration(probe, T0 + timedelta(days=days)), tmp_path)
    (tmp_path / "bundle.json").write_text(json.dumps({"format": "endoscan.bundle_calibration"}))
    (tmp_path / "notes.txt").write_text("not a calibration")
    assert find_probe_calibration(tmp_path, "gastroflex_uhd").created_utc == T0 + timedelta(days=3)
    assert find_probe_calibration(tmp_path, "endocytoscope").created_utc == T0 + timedelta(days=9)
    with pytest.raises(ProbeCalibrationError, match="no calibration for probe 'dual_wavelength'"):
        find_probe_calibration(tmp_path, "dual_wavelength")
    with pytest.raises(ProbeCalibrationError, match="calibration directory not found"):
        find_probe_calibration(tmp_path / "nowhere", "gastroflex_uhd")
    broken = tmp_path / "gastroflex_uhd_20240601T000000Z.json"
    broken.write_text(json.dumps({"format": "endoscan.probe_calibration", "format_version": 1}))
    with pytest.raises(ProbeCalibrationError, match=f"{broken}: probe: Field required"):
        find_probe_calibration(tmp_path, "gastroflex_uhd")
