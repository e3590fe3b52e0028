"""Where the fibre bundle sits in the camera frame, and how far apart its cores are.

A fibre-bundle probe images the tissue through tens of thousands of cores packed in a hexagonal lattice; the camera
sees a bright disc (the bundle) overlaid with the lattice (the honeycomb). Everything the imaging pipeline does per
frame (crop, mask, honeycomb filter) follows from three numbers measured once, from a flat or background frame:
the disc's centre and radius and the core spacing. They are measured rather than configured because they change
every time a probe is plugged in or the camera is refocused.

Coordinates: x is the image column and y the image row, both in camera pixels with the centre of pixel (row 0,
column 0) at (0, 0); `center_px` is (x, y) and `image_shape` is (rows, columns) as numpy reports it.

Core spacing is the centre-to-centre distance d of neighbouring cores. The hexagonal lattice's first spectral peak
lies at the spatial frequency f = 2 / (sqrt(3) d) (cycles per pixel): the lattice's rows of cores are
sqrt(3)/2 d apart, and f is the reciprocal of that row spacing. So d = 2 / (sqrt(3) f). (Taking 1 / f as the
spacing, as some tools do, underestimates d by 13 %.)

Calibration files are JSON (see `save_calibration`), never pickle, so they can be read, diffed and checked.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Final, Literal

import cv2
import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from engine.config import validation_error_line
from engine.json_files import read_json_document

CALIBRATION_FORMAT: Final = "endoscan.bundle_calibration"
CALIBRATION_FORMAT_VERSION: Final = 1

# Plausible core spacings (centre to centre, camera px). Below 2.31 px the lattice frequency exceeds the camera's
# Nyquist limit and the cores cannot be resolved at all; above 40 px the "bundle" would hold only a few hundred cores
# across a typical sensor.
MIN_CORE_SPACING_PX = 2.4
MAX_CORE_SPACING_PX = 40.0

_HEX_SPACING_PER_PERIOD = 2.0 / math.sqrt(3.0)
_MIN_IMAGE_SIDE_PX = 32
_COARSE_SIDE_PX = 256
_CLOSING_PX = 15
_EDGE_RAYS = 720
_RAY_STEP_PX = 0.5
_EDGE_FALL_FRACTION = 0.1
_MIN_EDGE_POINTS = 20
_EDGE_FIT_PASSES = 3
_EDGE_STEP_SYMMETRY = 0.8
_EDGE_STEP_FRACTION = 0.3
_MAX_EDGE_RMS_SPACINGS = 2.0


class BundleCalibrationError(ValueError):
    """An image in which no bundle can be measured, or a calibration file that cannot be used."""


@dataclass(frozen=True, slots=True)
class BundleCalibration:
    """Geometry of the bundle in the camera frame.

    center_px: (x, y) = (column, row) of the bundle's centre, camera px.
    radius_px: radius of the lit disc, camera px, to the outer boundary of the outermost cores (where the intensity,
        smoothed over one core spacing, falls most steeply).
    core_spacing_px: centre-to-centre distance of neighbouring cores, camera px.
    image_shape: (rows, columns) of the frames this calibration applies to.
    edge_fit_rms_px: RMS distance of the accepted edge points from the fitted circle: under 0.5 px on a clean flat;
        calibrate_bundle refuses a fit worse than 2 core spacings (damaged bundle, edge mostly off the sensor).
    """

    center_px: tuple[float, float]
    radius_px: float
    core_spacing_px: float
    image_shape: tuple[int, int]
    edge_fit_rms_px: float = 0.0

    def __post_init__(self) -> None:
        if len(self.center_px) != 2 or not all(math.isfinite(v) for v in self.center_px):
            raise BundleCalibrationError(f"center_px must be two finite numbers (x, y), got {self.center_px!r}")
        if not (math.isfinite(self.radius_px) and self.radius_px > 0):
            raise BundleCalibrationError(f"radius_px must be positive, got {self.radius_px!r}")
        if not (MIN_CORE_SPACING_PX <= self.core_spacing_px <= MAX_CORE_SPACING_PX):
            raise BundleCalibrationError(
                f"core_spacing_px must be within {MIN_CORE_SPACING_PX}..{MAX_CORE_SPACING_PX}, "
                f"got {self.core_spacing_px!r}"
            )
        if len(self.image_shape) != 2 or not all(int(n) == n and n > 0 for n in self.image_shape):
            raise BundleCalibrationError(
                f"image_shape must be two positive integers (rows, columns), got {self.image_shape!r}"
            )
        if not (math.isfinite(self.edge_fit_rms_px) and self.edge_fit_rms_px >= 0):
            raise BundleCalibrationError(f"edge_fit_rms_px must be >= 0, got {self.edge_fit_rms_px!r}")

    @property
    def diameter_px(self) -> float:
        return 2.0 * self.radius_px


def calibrate_bundle(image: np.ndarray) -> BundleCalibration:
    """Measure the bundle's centre, radius and core spacing in a flat or background frame.

    Three stages, each feeding the next: a coarse disc from a heavily smoothed, Otsu-thresholded copy (its only job is
    to tell the later stages where to look); the core spacing from the spectrum of a square well inside that disc;
    then the edge, located along 720 rays in the image smoothed just enough (one core spacing) to remove the
    honeycomb, and a circle fitted to those edge points by least squares with outliers (dust, tissue, clipping by the
    sensor's border) rejected. The edge search is repeated from each fit's centre (three passes), so a poor coarse
    disc only costs the first pass. Raises BundleCalibrationError if the edge points do not lie on a circle.
    """
    pixels = _validated_image(image)
    rough_center_px, rough_radius_px = _rough_disc(pixels)
    spacing_px = _core_spacing_in_disc(pixels, rough_center_px, rough_radius_px)
    smooth = cv2.GaussianBlur(pixels, (0, 0), spacing_px)
    center_px, radius_px = rough_center_px, rough_radius_px
    for _ in range(_EDGE_FIT_PASSES):
        center_px, radius_px, rms_px = _fit_edge(smooth, center_px, radius_px, spacing_px)
    if rms_px > _MAX_EDGE_RMS_SPACINGS * spacing_px:
        raise BundleCalibrationError(
            f"bundle edge is not a circle: edge points scatter {rms_px:.1f} px RMS about the best circle "
            "(is most of the edge off the sensor, or is this a tissue frame rather than a flat or background?)"
        )
    return BundleCalibration(
        center_px=(float(center_px[0]), float(center_px[1])),
        radius_px=float(radius_px),
        core_spacing_px=float(spacing_px),
        image_shape=(int(pixels.shape[0]), int(pixels.shape[1])),
        edge_fit_rms_px=float(rms_px),
    )


def measure_core_spacing(region: np.ndarray) -> float:
    """Core spacing (centre to centre, px) of a region filled with the honeycomb, from its hexagonal spectral peak.

    The radially averaged FFT magnitude of the (mean-removed, Hann-windowed) region is searched for the strongest
    local peak relative to its neighbourhood (the ratio to the profile at 0.7 and 1.4 times the frequency), which
    picks the lattice's narrow peak over the broad 1/f fall of tissue or shading. The peak frequency is refined by a
    parabola through the three bins around it.
    """
    pixels = _validated_image(region)
    rows, cols = pixels.shape
    side = min(rows, cols) // 2 * 2
    r0, c0 = (rows - side) // 2, (cols - side) // 2
    square = pixels[r0 : r0 + side, c0 : c0 + side]
    square = square - float(square.mean())
    window = np.outer(np.hanning(side), np.hanning(side)).astype(np.float32)
    magnitude = np.abs(np.fft.fftshift(np.fft.fft2(square * window)))
    profile = _radial_mean(magnitude)
    lo_bin = max(3, int(math.floor(_HEX_SPACING_PER_PERIOD / MAX_CORE_SPACING_PX * side)))
    hi_bin = min(side // 2 - 1, int(math.ceil(_HEX_SPACING_PER_PERIOD / MIN_CORE_SPACING_PX * side)))
    if hi_bin - lo_bin < 4:
        raise BundleCalibrationError(f"region of {side} px is too small to measure the core spacing")
    smooth = np.convolve(profile, np.ones(3) / 3.0, mode="same")
    bins = np.arange(lo_bin, hi_bin + 1)
    below = np.interp(0.7 * bins, np.arange(profile.size), smooth)
    above = np.interp(np.minimum(1.4 * bins, profile.size - 1), np.arange(profile.size), smooth)
    prominence = smooth[bins] / np.sqrt(below * above + 1e-12)
    peak = int(bins[np.argmax(prominence)])
    left, centre, right = np.log(profile[peak - 1 : peak + 2] + 1e-12)
    curvature = left - 2.0 * centre + right
    offset = 0.5 * (left - right) / curvature if curvature < 0 else 0.0
    peak_freq = (peak + float(np.clip(offset, -0.5, 0.5))) / side  # cycles per pixel
    spacing_px = _HEX_SPACING_PER_PERIOD / peak_freq
    if not (MIN_CORE_SPACING_PX <= spacing_px <= MAX_CORE_SPACING_PX):
        raise BundleCalibrationError(f"core spacing {spacing_px:.2f} px is outside the plausible range")
    return spacing_px


def save_calibration(calibration: BundleCalibration, path: Path | str) -> None:
    """Write the calibration as JSON.

    Format (version 1), one object; every length is in camera pixels, x = column, y = row:
        {"format": "endoscan.bundle_calibration", "format_version": 1,
         "center_x_px": float, "center_y_px": float, "radius_px": float, "core_spacing_px": float,
         "image_rows": int, "image_cols": int, "edge_fit_rms_px": float}
    """
    document = _CalibrationFile(
        format=CALIBRATION_FORMAT,
        format_version=CALIBRATION_FORMAT_VERSION,
        center_x_px=calibration.center_px[0],
        center_y_px=calibration.center_px[1],
        radius_px=calibration.radius_px,
        core_spacing_px=calibration.core_spacing_px,
        image_rows=calibration.image_shape[0],
        image_cols=calibration.image_shape[1],
        edge_fit_rms_px=calibration.edge_fit_rms_px,
    )
    Path(path).write_text(json.dumps(document.model_dump(), indent=2) + "\n", encoding="utf-8")


def load_calibration(path: Path | str) -> BundleCalibration:
    """Read a file written by `save_calibration`; any problem raises BundleCalibrationError naming file and key."""
    source = Path(path)
    _, data = read_json_document(source, BundleCalibrationError)
    if not isinstance(data, dict):
        raise BundleCalibrationError(f"{source}: expected a JSON object, got {type(data).__name__}")
    if data.get("format") != CALIBRATION_FORMAT:
        raise BundleCalibrationError(f"{source}: format: expected {CALIBRATION_FORMAT!r}, got {data.get('format')!r}")
    if data.get("format_version") != CALIBRATION_FORMAT_VERSION:
        raise BundleCalibrationError(
            f"{source}: format_version: expected {CALIBRATION_FORMAT_VERSION}, got {data.get('format_version')!r}"
        )
    try:
        document = _CalibrationFile.model_validate(data)
    except ValidationError as error:
        raise BundleCalibrationError(f"{source}: {validation_error_line(error)}") from None
    try:
        return BundleCalibration(
            center_px=(document.center_x_px, document.center_y_px),
            radius_px=document.radius_px,
            core_spacing_px=document.core_spacing_px,
            image_shape=(document.image_rows, document.image_cols),
            edge_fit_rms_px=document.edge_fit_rms_px,
        )
    except BundleCalibrationError as error:
        raise BundleCalibrationError(f"{source}: {error}") from None


class _CalibrationFile(BaseModel):
    """The JSON document, checked strictly: a misspelt or missing key is an error, not a silent default."""

    model_config = ConfigDict(extra="forbid", strict=True)

    format: Literal["endoscan.bundle_calibration"]
    format_version: Literal[1]
    center_x_px: float = Field(allow_inf_nan=False)
    center_y_px: float = Field(allow_inf_nan=False)
    radius_px: float = Field(gt=0, allow_inf_nan=False)
    core_spacing_px: float = Field(ge=MIN_CORE_SPACING_PX, le=MAX_CORE_SPACING_PX)
    image_rows: int = Field(gt=0)
    image_cols: int = Field(gt=0)
    edge_fit_rms_px: float = Field(ge=0, allow_inf_nan=False)


def _validated_image(image: np.ndarray) -> np.ndarray:
    """A 2-D float32 copy of a camera image, or a clear error about why it is not one."""
    if not isinstance(image, np.ndarray):
        raise BundleCalibrationError(f"expected a numpy array, got {type(image).__name__}")
    if image.ndim != 2:
        raise BundleCalibrationError(f"expected a 2-D (rows, columns) grey image, got shape {image.shape}")
    if min(image.shape) < _MIN_IMAGE_SIDE_PX:
        raise BundleCalibrationError(
            f"image of shape {image.shape} is too small (need >= {_MIN_IMAGE_SIDE_PX} px a side)"
        )
    if not (np.issubdtype(image.dtype, np.integer) or np.issubdtype(image.dtype, np.floating)):
        raise BundleCalibrationError(f"expected an integer or float image, got dtype {image.dtype}")
    pixels = image.astype(np.float32)
    if not np.isfinite(pixels).all():
        raise BundleCalibrationError("image contains NaN or infinite values")
    return pixels


def _rough_disc(pixels: np.ndarray) -> tuple[np.ndarray, float]:
    """Centre (x, y) and radius of the largest bright region: a starting point for the edge search."""
    factor = max(1, min(pixels.shape) // _COARSE_SIDE_PX)
    coarse = cv2.resize(pixels, (pixels.shape[1] // factor, pixels.shape[0] // factor), interpolation=cv2.INTER_AREA)
    coarse = cv2.GaussianBlur(coarse, (0, 0), 2.0)
    low, high = np.percentile(coarse, [1.0, 99.0])
    if high - low <= 1e-6 * max(1.0, abs(high)):
        raise BundleCalibrationError("image is uniform: no bundle to find")
    scaled = np.clip((coarse - low) / (high - low) * 255.0, 0, 255).astype(np.uint8)
    _, binary = cv2.threshold(scaled, 0, 1, cv2.THRESH_BINARY + cv2.THRESH_OTSU)
    # Closing bridges dark structure (tissue, dust) that would otherwise cut the disc into pieces.
    closing = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (_CLOSING_PX, _CLOSING_PX))
    binary = cv2.morphologyEx(binary, cv2.MORPH_CLOSE, closing)
    count, _, stats, _ = cv2.connectedComponentsWithStats(binary, connectivity=8)
    if count < 2:
        raise BundleCalibrationError("no bright region found")
    largest = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    # The bounding box, not the area, sets the radius: dark structure inside the disc leaves holes in the region.
    box_w = stats[largest, cv2.CC_STAT_WIDTH]
    box_h = stats[largest, cv2.CC_STAT_HEIGHT]
    radius = 0.25 * (box_w + box_h) * factor
    x0 = stats[largest, cv2.CC_STAT_LEFT]
    y0 = stats[largest, cv2.CC_STAT_TOP]
    center = (np.array([x0 + 0.5 * box_w, y0 + 0.5 * box_h]) - 0.5) * factor + 0.5 * (factor - 1)
    if radius < 8:
        raise BundleCalibrationError("bright region too small to be a bundle")
    return center, float(radius)


def _core_spacing_in_disc(pixels: np.ndarray, center_px: np.ndarray, radius_px: float) -> float:
    """Core spacing from the largest square (at most 512 px) well inside the rough disc."""
    side = int(min(512, 1.2 * radius_px)) // 2 * 2
    cx, cy = int(round(center_px[0])), int(round(center_px[1]))
    r0 = int(np.clip(cy - side // 2, 0, pixels.shape[0] - side))
    c0 = int(np.clip(cx - side // 2, 0, pixels.shape[1] - side))
    return measure_core_spacing(pixels[r0 : r0 + side, c0 : c0 + side])


def _fit_edge(
    smooth: np.ndarray, center_px: np.ndarray, radius_px: float, spacing_px: float
) -> tuple[np.ndarray, float, float]:
    """Fit a circle to the bundle-edge points found along rays from center_px; returns centre, radius, RMS residual.

    On each ray the edge is the outermost strong fall of the smoothed intensity ("strong": steeper than a tenth of
    the median over rays of each ray's steepest fall). Tissue and dust inside the disc make falls of their own, but
    beyond the edge lie only the dark cladding and background; a tissue fibre lying across the edge dims the disc
    there but still leaves a fall to the background at the edge itself.
    """
    angles = np.linspace(0.0, 2.0 * np.pi, _EDGE_RAYS, endpoint=False)
    radii = np.arange(0.5 * radius_px, 1.5 * radius_px, _RAY_STEP_PX)
    cos_a, sin_a = np.cos(angles), np.sin(angles)
    map_x = (center_px[0] + radii[None, :] * cos_a[:, None]).astype(np.float32)
    map_y = (center_px[1] + radii[None, :] * sin_a[:, None]).astype(np.float32)
    profiles = cv2.remap(smooth, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=np.nan)
    slope = np.gradient(profiles, axis=1)
    # A ray that leaves the sensor is searched only up to the sensor's border.
    slope[np.isnan(profiles).cumsum(axis=1) > 0] = np.nan
    slope = np.nan_to_num(slope, nan=0.0)
    level = _EDGE_FALL_FRACTION * float(np.median(-slope.min(axis=1)))
    if level <= 0:
        raise BundleCalibrationError("bundle edge not found: the image does not darken outwards from the bundle")
    inner = slope[:, 1:-1]
    falls = (inner < -level) & (inner <= slope[:, :-2]) & (inner <= slope[:, 2:])
    ray = np.flatnonzero(falls.any(axis=1))
    k = radii.size - 2 - np.argmax(falls[ray, ::-1], axis=1)
    # Where the bundle runs off the sensor, the last fall before the border is not the edge (it may be the start of
    # the roll-off of an edge that lies beyond the border). A fall is accepted only if the ray stays on the sensor for
    # two core spacings beyond it, never brightens again past the fall's midpoint, and gets as far below that midpoint
    # as the level two core spacings inside lies above it (within 20 %): a complete, roughly symmetric step.
    clearance = max(2, int(math.ceil(2.0 * spacing_px / _RAY_STEP_PX)))
    mid = profiles[ray, k]
    inside = profiles[ray, np.maximum(k - clearance, 0)]
    past = np.arange(radii.size)[None, :] > k[:, None]
    beyond = np.where(past, profiles[ray], np.nan)
    on_sensor = np.isfinite(beyond).sum(axis=1) >= clearance
    finite_beyond = np.isfinite(beyond)
    brightest = np.max(np.where(finite_beyond, beyond, -np.inf), axis=1)
    darkest = np.min(np.where(finite_beyond, beyond, np.inf), axis=1)
    accepted = on_sensor & (brightest < mid) & (darkest <= mid - _EDGE_STEP_SYMMETRY * (inside - mid))
    # A gentle slope (shading, the start of a roll-off) can pass those tests; the bundle's edge is a step of about the
    # same height all round.
    step = inside - darkest
    if accepted.any():
        accepted &= step >= _EDGE_STEP_FRACTION * float(np.median(step[accepted]))
    ray, k = ray[accepted], k[accepted]
    if ray.size < _MIN_EDGE_POINTS:
        raise BundleCalibrationError(f"bundle edge not found: fewer than {_MIN_EDGE_POINTS} rays crossed a clear edge")
    left, centre, right = slope[ray, k - 1], slope[ray, k], slope[ray, k + 1]
    curvature = left - 2.0 * centre + right
    offset = np.where(curvature > 0, 0.5 * (left - right) / np.where(curvature > 0, curvature, 1.0), 0.0)
    edge_r = radii[k] + np.clip(offset, -0.5, 0.5) * _RAY_STEP_PX
    return _robust_circle_fit(center_px[0] + edge_r * cos_a[ray], center_px[1] + edge_r * sin_a[ray])


def _robust_circle_fit(xs: np.ndarray, ys: np.ndarray) -> tuple[np.ndarray, float, float]:
    """Least-squares (Kasa) circle through the points, refitted after dropping points beyond 3 robust sigmas."""
    keep = np.ones(xs.size, dtype=bool)
    for _ in range(4):
        a = np.column_stack([xs[keep], ys[keep], np.ones(int(keep.sum()))])
        b = xs[keep] ** 2 + ys[keep] ** 2
        (p, q, s), *_ = np.linalg.lstsq(a, b, rcond=None)
        center = np.array([0.5 * p, 0.5 * q])
        radius = math.sqrt(max(s + center @ center, 0.0))
        residual = np.hypot(xs - center[0], ys - center[1]) - radius
        sigma = 1.4826 * float(np.median(np.abs(residual[keep])))
        new_keep = np.abs(residual) <= max(3.0 * sigma, 0.5)
        if new_keep.sum() < _MIN_EDGE_POINTS:
            break
        if np.array_equal(new_keep, keep):
            break
        keep = new_keep
    rms = float(np.sqrt(np.mean(residual[keep] ** 2)))
    return center, radius, rms


def _radial_mean(magnitude: np.ndarray) -> np.ndarray:
    """Mean of a centred (fftshifted) square spectrum over rings of integer radius, out to the half side."""
    side = magnitude.shape[0]
    yy, xx = np.indices(magnitude.shape)
    ring = np.rint(np.hypot(xx - side // 2, yy - side // 2)).astype(np.int64).ravel()
    sums = np.bincount(ring, weights=magnitude.ravel())
    counts = np.bincount(ring)
    return (sums / np.maximum(counts, 1))[: side // 2 + 1]
