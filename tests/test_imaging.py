"""The imaging pipeline on real fibre-bundle frames (and on a synthetic lattice at the simulator's geometry).

Honeycomb criterion, measured on tissue_paper.tif with its background, raw (background subtracted, unfiltered) vs
processed over the same 512-camera-px square at the bundle centre, frequencies converted to each image's pixels:
- the core peak (f_c +- 10 %, f_c = 2 / (sqrt(3) d)) loses at least 20 dB;
- tissue detail keeps its power: the band 0.05..0.5 f_c loses under 1 dB, the band around f_c / 4 (features four
  core spacings across, twice the probe's resolution) under 3 dB, and the band around f_c / 2 (the bundle's own
  sampling limit) under 10 dB, which rejects blurs as heavy as the paper's sigma = 0.47 d (12 dB there).
"""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import pytest
import tifffile

from engine.bundle_calibration import BundleCalibration, calibrate_bundle
from engine.imaging import (
    ImagingError,
    ImagingPipeline,
    band_power_db,
    core_frequency_cycles_per_px,
    core_peak_db,
)

REGION_CAMERA_PX = 512


@pytest.fixture(scope="module")
def tissue(bundle_data_dir: Path) -> np.ndarray:
    return tifffile.imread(bundle_data_dir / "tissue_paper.tif")


@pytest.fixture(scope="module")
def background(bundle_data_dir: Path) -> np.ndarray:
    return tifffile.imread(bundle_data_dir / "tissue_paper_back.tif")


@pytest.fixture(scope="module")
def calibration(background: np.ndarray) -> BundleCalibration:
    return calibrate_bundle(background)


def _square(image: np.ndarray, center_xy: tuple[float, float], side: int) -> np.ndarray:
    x0, y0 = int(round(center_xy[0] - side / 2)), int(round(center_xy[1] - side / 2))
    return image[y0 : y0 + side, x0 : x0 + side]


def _bundle_centre_in_working_px(pipeline: ImagingPipeline) -> tuple[float, float]:
    scale = pipeline.camera_px_per_working_px
    cx, cy = pipeline.calibration.center_px
    return (cx - pipeline.working_origin_px[0]) / scale, (cy - pipeline.working_origin_px[1]) / scale


def _spectral_losses_db(pipeline: ImagingPipeline, tissue: np.ndarray, background: np.ndarray) -> dict[str, float]:
    """Processed minus raw band power (dB) for the bands of the module docstring."""
    calibration = pipeline.calibration
    raw = _square(tissue.astype(np.float32) - background.astype(np.float32), calibration.center_px, REGION_CAMERA_PX)
    scale = pipeline.camera_px_per_working_px
    centre, side = _bundle_centre_in_working_px(pipeline), int(round(REGION_CAMERA_PX / scale))
    processed = _square(pipeline.process(tissue), centre, side)
    assert _square(pipeline.mask, centre, side).all()
    f_c = core_frequency_cycles_per_px(calibration.core_spacing_px)
    losses = {
        "core": core_peak_db(processed, calibration.core_spacing_px / scale)
        - core_peak_db(raw, calibration.core_spacing_px)
    }
    for name, (low, high) in {"tissue": (0.05, 0.5), "quarter": (0.2, 0.3), "half": (0.45, 0.55)}.items():
        losses[name] = band_power_db(processed, low * f_c * scale, high * f_c * scale) - band_power_db(
            raw, low * f_c, high * f_c
        )
    return losses


def _assert_honeycomb_removed_and_detail_kept(losses: dict[str, float]) -> None:
    assert losses["core"] <= -20.0, losses
    assert losses["tissue"] > -1.0, losses
    assert losses["quarter"] > -3.0, losses
    assert losses["half"] > -10.0, losses


def test_honeycomb_removed_and_detail_kept_at_camera_scale(tissue, background, calibration):
    pipeline = ImagingPipeline(calibration, background=background, working_px=round(calibration.diameter_px))
    assert pipeline.camera_px_per_working_px == 1.0
    _assert_honeycomb_removed_and_detail_kept(_spectral_losses_db(pipeline, tissue, background))


def test_honeycomb_removed_and_detail_kept_through_one_pyramid_level(tissue, background, calibration):
    pipeline = ImagingPipeline(calibration, background=background, working_px=math.floor(calibration.radius_px))
    assert pipeline.camera_px_per_working_px == pytest.approx(2.0, abs=0.01)
    _assert_honeycomb_removed_and_detail_kept(_spectral_losses_db(pipeline, tissue, background))


def test_explicit_core_sigma_is_honoured(tissue, background, calibration):
    heavy = ImagingPipeline(
        calibration,
        background=background,
        working_px=round(calibration.diameter_px),
        core_sigma_px=0.47 * calibration.core_spacing_px,
    )
    losses = _spectral_losses_db(heavy, tissue, background)
    assert losses["core"] < -40.0
    assert losses["half"] < -10.0


def _hexagonal_bundle_frame(spacing_px: float, angle_deg: float, shape=(640, 640), radius_px=300.0) -> np.ndarray:
    """An evenly lit synthetic bundle: Gaussian cores (sigma 0.22 pitch) on a perfect hexagonal lattice."""
    center = np.array([(shape[1] - 1) / 2.0, (shape[0] - 1) / 2.0])
    angle = math.radians(angle_deg)
    e1 = spacing_px * np.array([math.cos(angle), math.sin(angle)])
    e2 = spacing_px * np.array([math.cos(angle + math.pi / 3), math.sin(angle + math.pi / 3)])
    n = int(radius_px / spacing_px * 1.3)
    i, j = np.meshgrid(np.arange(-n, n + 1), np.arange(-n, n + 1))
    cores = center + i.reshape(-1, 1) * e1 + j.reshape(-1, 1) * e2
    cores = cores[np.hypot(*(cores - center).T) < radius_px]
    impulses = np.zeros(shape, np.float64)
    x0, y0 = np.floor(cores[:, 0]).astype(int), np.floor(cores[:, 1]).astype(int)
    fx, fy = cores[:, 0] - x0, cores[:, 1] - y0
    for dx, dy, weight in ((0, 0, (1 - fx) * (1 - fy)), (1, 0, fx * (1 - fy)), (0, 1, (1 - fx) * fy), (1, 1, fx * fy)):
        np.add.at(impulses, (y0 + dy, x0 + dx), weight)
    sigma = 0.22 * spacing_px
    spots = cv2.GaussianBlur(impulses, (0, 0), sigma) * (2 * math.pi * sigma**2)
    return np.clip(10 + 200 * spots, 0, 255).astype(np.uint8)


@pytest.mark.parametrize("spacing_px", [2.7, 3.0, 3.4])
def test_no_moire_at_the_simulators_geometry(spacing_px):
    """640 px frames, 600 px bundle, ~3 px cores, 200 px working size: the decimation must not alias the lattice.

    The lattice's modulation must end up 27 dB below the raw one; INTER_AREA decimation without the honeycomb filter
    reaches only 20-23 dB here, and plain bilinear resizing none at all.
    """
    frame = _hexagonal_bundle_frame(spacing_px, angle_deg=7.0)
    pipeline = ImagingPipeline(calibrate_bundle(frame))
    processed = pipeline.process(frame)[pipeline.mask]
    raw = _square(frame, (319.5, 319.5), 240).astype(np.float64)
    raw_contrast = raw.std() / raw.mean()
    residual_contrast = processed.std() / processed.mean()
    assert 20 * math.log10(raw_contrast / residual_contrast) >= 27.0


def test_background_subtracted_from_itself_leaves_zero(background, calibration):
    pipeline = ImagingPipeline(calibration, background=background)
    processed = pipeline.process(background)
    inside = processed[pipeline.mask]
    # The frame runs through the integer chain, the background through float32: they differ only by rounding.
    assert abs(float(inside.mean())) < 0.05
    assert float(np.abs(inside).max()) < 1.5
    assert float(np.median(background[background > 20])) > 50
    assert not processed[~pipeline.mask].any()


def test_flat_divided_by_itself_is_one(background, calibration):
    pipeline = ImagingPipeline(calibration, flat=background)
    inside = pipeline.process(background)[pipeline.mask]
    assert float(np.abs(inside - 1.0).max()) < 0.02


def test_flat_field_normalisation_evens_out_shading(tissue, background, calibration):
    dark = np.full_like(background, int(np.percentile(background, 1)))
    pipeline = ImagingPipeline(calibration, background=dark, flat=background)
    processed = pipeline.process(tissue)[pipeline.mask]
    # Lens tissue transmits at most what the bare bundle does: the clear gaps between fibres come out near 1.
    assert 0.85 < float(np.percentile(processed, 99)) < 1.1
    assert float(np.percentile(processed, 1)) < 0.3


def test_uint16_frame_gives_the_scaled_uint8_result(tissue, background, calibration):
    from_8_bit = ImagingPipeline(calibration, background=background).process(tissue)
    wide = ImagingPipeline(calibration, background=background.astype(np.uint16) * 257)
    from_16_bit = wide.process(tissue.astype(np.uint16) * 257)
    difference = np.abs(from_16_bit / 257.0 - from_8_bit)
    assert float(difference.max()) < 1.0
    assert float(difference.mean()) < 0.25


def test_output_is_float32_working_size_and_zero_outside_the_mask(tissue, calibration):
    pipeline = ImagingPipeline(calibration, working_px=128)
    processed = pipeline.process(tissue)
    assert processed.dtype == np.float32 and processed.shape == (128, 128)
    assert pipeline.mask.dtype == bool and pipeline.mask.shape == (128, 128)
    assert not processed[~pipeline.mask].any()
    assert float(processed[pipeline.mask].min()) > 0
    with pytest.raises(ValueError):
        pipeline.mask[0, 0] = True


def test_geometry_maps_working_pixels_back_onto_the_bundle(bundle_data_dir):
    flat = tifffile.imread(bundle_data_dir / "FujikuraHD1.tif")
    calibration = calibrate_bundle(flat)
    pipeline = ImagingPipeline(calibration, mask_margin_px=0.0)
    processed = pipeline.process(flat)
    lit = processed > 0.5 * float(np.median(processed[pipeline.mask]))
    v, u = np.nonzero(lit)
    scale = pipeline.camera_px_per_working_px
    centre_x = pipeline.working_origin_px[0] + u.mean() * scale
    centre_y = pipeline.working_origin_px[1] + v.mean() * scale
    assert (centre_x, centre_y) == pytest.approx(calibration.center_px, abs=1.0)
    assert math.sqrt(lit.sum() / math.pi) * scale == pytest.approx(calibration.radius_px, rel=0.01)
    x0, y0, width, height = pipeline.crop_box_px
    assert width == height and width / pipeline.working_px == scale
    assert width >= calibration.diameter_px


def test_mask_sits_the_margin_inside_the_bundle_edge(calibration):
    pipeline = ImagingPipeline(calibration, mask_margin_px=20.0)
    radius_working_px = (calibration.radius_px - 20.0) / pipeline.camera_px_per_working_px
    assert pipeline.mask.sum() == pytest.approx(math.pi * radius_working_px**2, rel=0.01)
    v, u = np.nonzero(pipeline.mask)
    assert (u.mean(), v.mean()) == pytest.approx(_bundle_centre_in_working_px(pipeline), abs=0.1)
    assert ImagingPipeline(calibration).mask_margin_px == pytest.approx(2.0 * calibration.core_spacing_px)


def test_scale_of_a_working_pixel(calibration):
    pipeline = ImagingPipeline(calibration, working_px=200)
    x0, y0, side, _ = pipeline.crop_box_px
    assert pipeline.um_per_working_px(0.4) == pytest.approx(0.4 * side / 200)
    assert pipeline.core_sigma_px == pytest.approx(calibration.core_spacing_px / 3.0)


def test_frame_of_the_wrong_shape_or_type_is_refused(tissue, background, calibration):
    pipeline = ImagingPipeline(calibration, background=background)
    with pytest.raises(ImagingError, match=r"frame shape \(640, 640\) does not match .* \(960, 1280\)"):
        pipeline.process(np.zeros((640, 640), np.uint8))
    with pytest.raises(ImagingError, match="dtype must be uint8 or uint16, got float32"):
        pipeline.process(tissue.astype(np.float32))
    with pytest.raises(ImagingError, match="differs from the background/flat dtype uint8"):
        pipeline.process(tissue.astype(np.uint16))
    with pytest.raises(ImagingError, match="background shape"):
        ImagingPipeline(calibration, background=background[:100])
    with pytest.raises(ImagingError, match="different integer dtypes"):
        ImagingPipeline(calibration, background=background, flat=background.astype(np.uint16))


@pytest.mark.parametrize(
    ("settings", "message"),
    [
        ({"working_px": 8}, "working_px must be within"),
        ({"working_px": 200.0}, "working_px must be an integer"),
        ({"core_sigma_px": -1.0}, "core_sigma_px must be positive"),
        ({"mask_margin_px": 1e4}, "mask_margin_px must be within"),
    ],
)
def test_impossible_settings_are_refused(calibration, settings, message):
    with pytest.raises(ImagingError, match=message):
        ImagingPipeline(calibration, **settings)
