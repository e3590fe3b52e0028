"""From raw fibre-bundle camera frames to clean working-size images for registration and mosaicking.

Per frame: crop to the bundle, remove the honeycomb with a low-pass filter whose width follows the core spacing,
resize so the bundle spans `working_px`, subtract the darkfield background, optionally divide by the flat field, and
zero everything outside a circular mask just inside the bundle edge. The pipeline is calibrated once (a
BundleCalibration, and optional background and flat frames) and then processes each frame cheaply: crop box, mask,
filter plan, background and flat are precomputed, and the per-frame work is a handful of OpenCV calls on the integer
image plus two array operations at working size.

Order of operations. Filtering and resizing are linear, so subtracting the background after them gives exactly the
same result as subtracting it first, provided the background went through the same chain: it is processed once, at
construction, through the identical crop/filter/resize steps (in float32, so it carries no rounding), and the frame
is processed in its own integer type, which is what makes the chain fast. The flat field is treated the same way.

Honeycomb filter. A Gaussian of sigma = d / 3 (d = core spacing, camera px) attenuates the lattice's first
spectral peak f_c = 2 / (sqrt(3) d) by about 25 dB in power while keeping tissue detail: a Gaussian costs
228.6 (sigma/d)^2 x^2 dB at x f_c, so d / 3 costs 1.6 dB at f_c / 4 and 6.2 dB at f_c / 2, the bundle's own
sampling limit. (The paper's
1.4 px at ~3 px spacing is 0.47 d: 50 dB at f_c, but 12 dB lost at f_c / 2.) The Gaussian is realised cheaply
where the working size allows: each level of OpenCV's image pyramid (pyrDown: 5-tap binomial kernel, variance
1 px^2, then decimation by 2, both in one pass) supplies part of the blur at a quarter of the pixels; a residual
Gaussian at the reduced level tops the variance up to sigma^2 (skipped when the pyramid is already within 15 % of
sigma); INTER_AREA averaging then brings the image to working size. Every stage runs before the decimation that
follows it, so the honeycomb is suppressed before it could alias into a moire pattern (which, being fixed to the
camera, would pull the registration towards zero shift).

Geometry. x = column, y = row. Working pixel (u, v) is centred on camera point
(x, y) = working_origin_px + (u, v) * camera_px_per_working_px, so um_per_working_px follows from the camera's
scale. The crop is the bundle's bounding square, to the nearest pixel of the reduced level (padded with zeros where
it leaves the sensor).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from engine.bundle_calibration import BundleCalibration

CORE_SIGMA_PER_SPACING = 1.0 / 3.0
"""Default honeycomb-filter sigma as a fraction of the core spacing (see the module docstring)."""

MASK_MARGIN_PER_SPACING = 2.0
"""Default mask margin inside the bundle edge, in core spacings: the outermost ring of cores is partial, and the
low-pass filter mixes the dark cladding into the ring inside it."""

FRAME_DTYPES = (np.dtype(np.uint8), np.dtype(np.uint16))

_PYRAMID_LEVEL_VARIANCE_PX2 = 1.0  # variance of pyrDown's [1 4 6 4 1] / 16 kernel, in pixels of its input level
_PYRAMID_SIGMA_TOLERANCE = 0.15
_MIN_FLAT_FRACTION = 0.05
_MIN_WORKING_PX = 16
_MAX_WORKING_PX = 4096


class ImagingError(ValueError):
    """A frame, background or setting the pipeline cannot use; the message says which and why."""


@dataclass(frozen=True, slots=True)
class _FilterChain:
    """The crop / honeycomb filter / resize steps, fixed once so every image goes through exactly the same ones."""

    crop_x0: int
    crop_y0: int
    crop_side: int
    image_shape: tuple[int, int]
    pyramid_levels: int
    residual_sigma_level_px: float
    working_px: int

    def apply(self, pixels: np.ndarray) -> np.ndarray:
        """Crop, filter and resize one image in its own dtype (uint8, uint16 or float32)."""
        rows, cols = self.image_shape
        x0, y0, side = self.crop_x0, self.crop_y0, self.crop_side
        cx0, cy0 = max(x0, 0), max(y0, 0)
        cx1, cy1 = min(x0 + side, cols), min(y0 + side, rows)
        image = pixels[cy0:cy1, cx0:cx1]
        if (cx1 - cx0, cy1 - cy0) != (side, side):
            image = cv2.copyMakeBorder(
                image, cy0 - y0, y0 + side - cy1, cx0 - x0, x0 + side - cx1, cv2.BORDER_CONSTANT, value=0
            )
        for _ in range(self.pyramid_levels):
            image = cv2.pyrDown(image)
        if self.residual_sigma_level_px > 0:
            ksize = 2 * math.ceil(3.0 * self.residual_sigma_level_px) + 1
            image = cv2.GaussianBlur(image, (ksize, ksize), self.residual_sigma_level_px)
        if image.shape[0] != self.working_px:
            shrink = image.shape[0] > self.working_px
            image = cv2.resize(
                image,
                (self.working_px, self.working_px),
                interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR,
            )
        return image


class ImagingPipeline:
    """Turns raw frames of one calibrated bundle into float32 working-size images, 0 outside the mask.

    calibration: where the bundle is and its core spacing; frames must have its image_shape.
    background: darkfield frame (bundle autofluorescence, camera offset), in camera counts; None: nothing subtracted.
    flat: evenly lit frame in camera counts (background not yet subtracted); None: no flat-field normalisation.
    working_px: side of the output image; the bundle's diameter spans it.
    core_sigma_px: honeycomb-filter Gaussian sigma in camera px; None: core spacing / 3.
    mask_margin_px: how far inside the bundle edge the mask ends, camera px; None: 2 core spacings.

    Output values: without a flat, camera counts above background (a uint16 frame gives the same image as the uint8
    frame it was scaled from, times the same factor); with a flat, (frame - background) / (flat - background), 1 where
    the frame matches the flat. Pixels where the flat is darker than 5 % of its median are left out of the mask.
    """

    def __init__(
        self,
        calibration: BundleCalibration,
        background: np.ndarray | None = None,
        flat: np.ndarray | None = None,
        *,
        working_px: int = 200,
        core_sigma_px: float | None = None,
        mask_margin_px: float | None = None,
    ) -> None:
        if not isinstance(calibration, BundleCalibration):
            raise ImagingError(f"calibration must be a BundleCalibration, got {type(calibration).__name__}")
        if isinstance(working_px, bool) or not isinstance(working_px, (int, np.integer)):
            raise ImagingError(f"working_px must be an integer, got {working_px!r}")
        if not _MIN_WORKING_PX <= working_px <= _MAX_WORKING_PX:
            raise ImagingError(f"working_px must be within {_MIN_WORKING_PX}..{_MAX_WORKING_PX}, got {working_px}")
        spacing = calibration.core_spacing_px
        sigma = CORE_SIGMA_PER_SPACING * spacing if core_sigma_px is None else float(core_sigma_px)
        if not (math.isfinite(sigma) and sigma > 0):
            raise ImagingError(f"core_sigma_px must be positive, got {core_sigma_px!r}")
        margin = MASK_MARGIN_PER_SPACING * spacing if mask_margin_px is None else float(mask_margin_px)
        if not (math.isfinite(margin) and 0 <= margin < calibration.radius_px):
            raise ImagingError(
                f"mask_margin_px must be within 0..{calibration.radius_px:.1f} (the bundle radius), "
                f"got {mask_margin_px!r}"
            )
        self._calibration = calibration
        self._core_sigma_px = sigma
        self._mask_margin_px = margin
        self._chain = _plan_chain(calibration, int(working_px), sigma)
        levels_scale = 2**self._chain.pyramid_levels
        self._camera_px_per_working_px = self._chain.crop_side / self._chain.working_px
        # Working pixel 0 averages camera pixels whose centre is half a working pixel in from the crop edge, less the
        # pyramid's offset: pyrDown centres output pixel i on input pixel 2 i, not between 2 i and 2 i + 1.
        offset = 0.5 * self._camera_px_per_working_px - 0.5 * levels_scale
        self._working_origin_px = (self._chain.crop_x0 + offset, self._chain.crop_y0 + offset)

        background_w = self._prepare_reference(background, "background")
        flat_w = self._prepare_reference(flat, "flat")
        self._reference_dtype = self._integer_reference_dtype(background, flat)
        mask = self._geometric_mask()
        self._background_w = np.zeros(mask.shape, np.float32) if background_w is None else background_w
        if flat_w is None:
            gain = mask.astype(np.float32)
        else:
            signal = flat_w - self._background_w
            median = float(np.median(signal[mask])) if mask.any() else 0.0
            if median <= 0:
                raise ImagingError("flat is not brighter than the background inside the bundle")
            mask &= signal > _MIN_FLAT_FRACTION * median
            gain = np.zeros_like(signal)
            np.divide(1.0, signal, out=gain, where=mask)
        self._mask = mask
        self._mask.setflags(write=False)
        self._gain_w = gain
        self._has_flat = flat_w is not None

    @property
    def calibration(self) -> BundleCalibration:
        return self._calibration

    @property
    def has_flat(self) -> bool:
        """Whether frames are divided by a flat field (which also removes the bundle's fixed pattern)."""
        return self._has_flat

    @property
    def working_px(self) -> int:
        return self._chain.working_px

    @property
    def mask(self) -> np.ndarray:
        """Bool (working_px, working_px): True where the output carries image; read-only."""
        return self._mask

    @property
    def core_sigma_px(self) -> float:
        """Honeycomb-filter sigma in camera px (the effective one the pyramid delivers may differ by up to 15 %)."""
        return self._core_sigma_px

    @property
    def mask_margin_px(self) -> float:
        return self._mask_margin_px

    @property
    def camera_px_per_working_px(self) -> float:
        return self._camera_px_per_working_px

    @property
    def working_origin_px(self) -> tuple[float, float]:
        """Camera (x, y) of the centre of working pixel (row 0, column 0)."""
        return self._working_origin_px

    @property
    def crop_box_px(self) -> tuple[int, int, int, int]:
        """(x0, y0, width, height) of the camera region that is resized to working size; may extend off the sensor."""
        chain = self._chain
        return chain.crop_x0, chain.crop_y0, chain.crop_side, chain.crop_side

    def um_per_working_px(self, um_per_camera_px: float) -> float:
        """Size on the tissue of one working pixel, given that of a camera pixel."""
        return um_per_camera_px * self._camera_px_per_working_px

    def process(self, pixels: np.ndarray) -> np.ndarray:
        """One raw frame (uint8 or uint16, the calibration's shape) -> float32 (working_px, working_px)."""
        self._check_frame(pixels)
        out = self._chain.apply(pixels).astype(np.float32)
        np.subtract(out, self._background_w, out=out)
        np.multiply(out, self._gain_w, out=out)
        return out

    def _check_frame(self, pixels: np.ndarray) -> None:
        if not isinstance(pixels, np.ndarray):
            raise ImagingError(f"frame must be a numpy array, got {type(pixels).__name__}")
        if pixels.shape != self._calibration.image_shape:
            raise ImagingError(
                f"frame shape {pixels.shape} does not match the calibration's image_shape "
                f"{self._calibration.image_shape}"
            )
        if pixels.dtype not in FRAME_DTYPES:
            raise ImagingError(f"frame dtype must be uint8 or uint16, got {pixels.dtype}")
        if self._reference_dtype is not None and pixels.dtype != self._reference_dtype:
            raise ImagingError(
                f"frame dtype {pixels.dtype} differs from the background/flat dtype {self._reference_dtype}: "
                "they must be in the same camera counts"
            )

    def _prepare_reference(self, image: np.ndarray | None, name: str) -> np.ndarray | None:
        """A background or flat frame taken through the chain once, in float32."""
        if image is None:
            return None
        if not isinstance(image, np.ndarray):
            raise ImagingError(f"{name} must be a numpy array, got {type(image).__name__}")
        if image.shape != self._calibration.image_shape:
            raise ImagingError(
                f"{name} shape {image.shape} does not match the calibration's image_shape "
                f"{self._calibration.image_shape}"
            )
        if not (np.issubdtype(image.dtype, np.integer) or np.issubdtype(image.dtype, np.floating)):
            raise ImagingError(f"{name} must be an integer or float image, got dtype {image.dtype}")
        reference = image.astype(np.float32)
        if not np.isfinite(reference).all():
            raise ImagingError(f"{name} contains NaN or infinite values")
        return self._chain.apply(reference)

    def _geometric_mask(self) -> np.ndarray:
        """The circle radius - margin around the bundle centre, in working pixels."""
        scale = self._camera_px_per_working_px
        cx, cy = self._calibration.center_px
        u_c = (cx - self._working_origin_px[0]) / scale
        v_c = (cy - self._working_origin_px[1]) / scale
        radius = (self._calibration.radius_px - self._mask_margin_px) / scale
        v, u = np.ogrid[: self.working_px, : self.working_px]
        return (u - u_c) ** 2 + (v - v_c) ** 2 <= radius**2

    @staticmethod
    def _integer_reference_dtype(background: np.ndarray | None, flat: np.ndarray | None) -> np.dtype | None:
        """The camera dtype the integer references were recorded in; frames must match it to share their counts."""
        dtypes = {image.dtype for image in (background, flat) if image is not None and image.dtype.kind in "ui"}
        if len(dtypes) > 1:
            raise ImagingError(f"background and flat have different integer dtypes {sorted(map(str, dtypes))}")
        return dtypes.pop() if dtypes else None


def _plan_chain(calibration: BundleCalibration, working_px: int, sigma_px: float) -> _FilterChain:
    """Choose pyramid levels, residual Gaussian and crop for a bundle of this size and a filter of this sigma.

    A pyramid level is taken while it does not shrink the image below working size and the accumulated binomial
    blur stays within the tolerance above sigma; a residual Gaussian makes up the rest unless the pyramid is already
    within the tolerance below sigma.
    """
    diameter = 2.0 * calibration.radius_px
    target_variance = sigma_px**2
    ceiling = target_variance * (1.0 + _PYRAMID_SIGMA_TOLERANCE) ** 2
    levels = 0
    while 2 ** (levels + 1) <= diameter / working_px and _pyramid_variance_px2(levels + 1) <= ceiling:
        levels += 1
    scale = 2**levels
    residual_variance = target_variance - _pyramid_variance_px2(levels)
    floor = target_variance * (1.0 - (1.0 - _PYRAMID_SIGMA_TOLERANCE) ** 2)
    residual_sigma = math.sqrt(residual_variance) / scale if residual_variance > floor else 0.0
    # The nearest whole number of level pixels to the diameter (a fraction of a pixel of the edge may be cut, well
    # outside the mask): a bundle calibrated at 600.04 px then takes the same 3:2 INTER_AREA path as one at 599.98,
    # half again faster than a ratio like 301:200.
    side = scale * max(1, round(diameter / scale))
    cx, cy = calibration.center_px
    # Centre the bundle: working pixel u is centred on camera x = crop_x0 + (u + 0.5) side / working_px - scale / 2.
    x0 = int(round(cx - 0.5 * side + 0.5 * scale))
    y0 = int(round(cy - 0.5 * side + 0.5 * scale))
    return _FilterChain(
        crop_x0=x0,
        crop_y0=y0,
        crop_side=side,
        image_shape=calibration.image_shape,
        pyramid_levels=levels,
        residual_sigma_level_px=residual_sigma,
        working_px=working_px,
    )


def _pyramid_variance_px2(levels: int) -> float:
    """Blur variance (camera px^2) of `levels` pyrDown steps: level k adds the kernel's variance at scale 2^k."""
    return _PYRAMID_LEVEL_VARIANCE_PX2 * (4**levels - 1) / 3.0


def core_frequency_cycles_per_px(core_spacing_px: float) -> float:
    """First spectral peak of a hexagonal lattice with centre-to-centre spacing d: 2 / (sqrt(3) d)."""
    return 2.0 / (math.sqrt(3.0) * core_spacing_px)


def band_power_db(image: np.ndarray, low_cycles_per_px: float, high_cycles_per_px: float) -> float:
    """Power of the image's content between two spatial frequencies, dB re 1 (unit of the image)^2.

    Computed on the largest centred square, mean removed and Hann-windowed, as the sum of |FFT|^2 over the annulus
    normalised by N^2 times the window's energy: the variance that band contributes. It depends only on the content,
    not on the pixel count, so images of the same scene at different scales can be compared if the frequencies are
    converted to each image's pixels.
    """
    pixels = np.asarray(image, dtype=np.float64)
    if pixels.ndim != 2 or min(pixels.shape) < 8:
        raise ImagingError(f"expected a 2-D image at least 8 px a side, got shape {pixels.shape}")
    if not 0 <= low_cycles_per_px < high_cycles_per_px:
        raise ImagingError(f"need 0 <= low < high, got {low_cycles_per_px}, {high_cycles_per_px}")
    side = min(pixels.shape)
    r0, c0 = (pixels.shape[0] - side) // 2, (pixels.shape[1] - side) // 2
    square = pixels[r0 : r0 + side, c0 : c0 + side]
    window = np.outer(np.hanning(side), np.hanning(side))
    spectrum = np.abs(np.fft.fft2((square - square.mean()) * window)) ** 2
    freq = np.fft.fftfreq(side)
    radius = np.hypot(freq[:, None], freq[None, :])
    band = (radius >= low_cycles_per_px) & (radius < high_cycles_per_px)
    if not band.any():
        raise ImagingError(f"no frequency of a {side} px image lies in {low_cycles_per_px}..{high_cycles_per_px}")
    power = spectrum[band].sum() / (side**2 * float((window**2).sum()))
    return 10.0 * math.log10(max(power, 1e-300))


def core_peak_db(image: np.ndarray, core_spacing_px: float, relative_width: float = 0.1) -> float:
    """Power of the honeycomb's first spectral peak (f_c +- relative_width f_c), dB; see band_power_db.

    core_spacing_px is in the pixels of `image`. The difference between a raw and a processed image of the same
    region (scales matched) is the honeycomb suppression.
    """
    f_c = core_frequency_cycles_per_px(core_spacing_px)
    return band_power_db(image, (1.0 - relative_width) * f_c, (1.0 + relative_width) * f_c)
