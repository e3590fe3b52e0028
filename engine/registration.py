"""Rigid registration of consecutive working frames: the inter-frame shift the mosaic and the visual servo use.

The method is the paper's (after Vercauteren): a central template of the previous frame is located in the current
frame by normalised cross-correlation and the correlation peak is the shift. What is added, because the servo steers
by the integrated shifts and one bad shift corrupts every position after it:

* Sub-pixel peak: a 2-D Gaussian (a quadratic fitted by least squares to the logarithm of the 3 x 3 correlation
  values around the integer peak). On exactly shifted textures (Fourier-shifted band-limited noise with features of
  sigma 0.7 to 4 px, and lens tissue; SNR 7.5; shifts up to +-15 px; 150 pairs each) it gave 0.004-0.025 px RMS,
  against 0.010-0.028 px for a 2-D quadratic on the raw values and 0.010-0.067 px for the separable parabola. It is
  the only one of the three that stays unbiased on sharp peaks (features near one pixel), where the quadratics lock
  onto the pixel grid by 0.03-0.05 px; refining further by re-correlating with a resampled template gained nothing
  measurable. A bias that
  depends on the fractional shift matters more than its size suggests: a scan at constant speed repeats the same
  fraction frame after frame, so the bias integrates linearly into position drift.
* A search window around the predicted (commanded) shift when one is known: about three times faster than the full
  frame, and a spurious peak far from where the probe was sent cannot win.
* Rejection with a reason: a current frame that is featureless, or dark or saturated (when the Registrar is given
  levels in the working frame's units), is not correlated at all; a correlation whose peak is weak, has a rival
  nearly as high, is elongated (a single straight edge or line: the shift along it is not determined), lies on the
  edge of the searched area, or disagrees with the prediction is reported as measured but not accepted. Without a
  prediction (a whole-frame search) a rival above max_ambiguity_unwindowed (0.85) is not tolerated: nothing else
  tells a repetitive texture's look-alike (the next brick) from the frame's own tissue. Composing registrations over
  a sequence (bridging rejected frames, registering against the last accepted frame) belongs to the mosaicker.
* The bundle's fixed pattern: it multiplies every frame and stays put in the bundle, so it always correlates best at
  zero shift. A peak within fixed_pattern_radius_px of zero is checked against the frames' coarse content (6 x 6 px
  averages, where the core-scale pattern is weak): if that registers at least fixed_pattern_motion_px away, or does
  not register at all and no command kept the probe still, the peak is the pattern. The best peak away from zero,
  near the coarse shift, is taken instead if it passes every check; otherwise the frame is rejected as
  fixed_pattern, as is an ambiguous peak whose rival sits at zero. The pattern itself is estimated and divided out
  by engine/fixed_pattern.py; this check covers the frames before that estimate is ready.
* A ridge (elongated peak) with the central template is retried with four off-centre templates (a quarter of the
  free margin out along each axis): a straight mortar line or fibre across the centre may meet a corner or a
  crossing line elsewhere in the frame. If none of them resolves it, the whole frames are correlated over their
  overlap (engine/masked_correlation.py, the same checks): a joint or crossing near the bundle's edge, which no
  square template inside the circular bundle reaches, fixes the shift along the lines (on the brick texture at
  2 um/px, joints 85-100 px from the centre). Only frames with a ridge pay for it (about 3 ms).

Sign convention: RegistrationResult.shift_px is the displacement of the probe between the two frames, in image axes
(x = column, to the right; y = row, downwards), which is minus the displacement of the image content. A probe moving
to the right sees the tissue move to the left in the image, and reports a positive x shift.

Speed: with a predicted shift and the default search radius, one registration of 200 px frames takes about 0.2 ms on
one core, 0.6 ms without a prediction (tests/bench/bench_registration.py, cv2.setNumThreads(1): at these sizes
OpenCV's worker threads add synchronisation and take cores from the rest of the pipeline).

Over 400 lines because every rejection rule is part of one decision (is this shift trustworthy?) and reads the same
correlation surface; split apart they would each recompute it or pass it around.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from enum import Enum

import cv2
import numpy as np

from engine.masked_correlation import MaskedCorrelator

# Least-squares fit of z = a0 + a1 x + a2 y + a3 x^2 + a4 x y + a5 y^2 to the 3 x 3 neighbourhood (row-major,
# x = column offset, y = row offset); the pseudo-inverse turns the fit into one 6 x 9 matrix product.
_OFFSETS_X, _OFFSETS_Y = np.meshgrid([-1.0, 0.0, 1.0], [-1.0, 0.0, 1.0])
_QUADRATIC_FIT = np.linalg.pinv(
    np.stack(
        [
            np.ones(9),
            _OFFSETS_X.ravel(),
            _OFFSETS_Y.ravel(),
            _OFFSETS_X.ravel() ** 2,
            (_OFFSETS_X * _OFFSETS_Y).ravel(),
            _OFFSETS_Y.ravel() ** 2,
        ],
        axis=1,
    )
)
# Correlation values below this fraction of the peak are clamped before the logarithm of the Gaussian fit.
_LOG_FLOOR_FRACTION = 1e-3
# Working pixels per coarse pixel (each side) of the fixed-pattern check's coarse registration: above the core scale,
# where the bundle's pattern is weak and the tissue's larger structure carries the motion.
_COARSE_FACTOR = 6
# The 3 x 3 neighbourhood in which a correlation score must be the highest to be a local maximum.
_PEAK_NEIGHBOURHOOD = np.ones((3, 3), np.uint8)


class RejectReason(str, Enum):
    """Why a frame pair gave no usable shift; `description` says it in words for the console."""

    dark = "dark"
    saturated = "saturated"
    featureless = "featureless"
    no_overlap = "no_overlap"
    peak_at_search_edge = "peak_at_search_edge"
    weak_peak = "weak_peak"
    elongated_peak = "elongated_peak"
    ambiguous_peak = "ambiguous_peak"
    disagrees_with_command = "disagrees_with_command"
    fixed_pattern = "fixed_pattern"
    no_texture = "no_texture"

    @property
    def description(self) -> str:
        """What the reason means, in words for the console's users."""
        return _REASON_TEXT[self]


_REASON_TEXT = {
    RejectReason.dark: "too dark to see the tissue",
    RejectReason.saturated: "too bright: the camera is saturated",
    RejectReason.featureless: "nothing visible to track (blank image)",
    RejectReason.no_overlap: "no overlap with the previous image",
    RejectReason.peak_at_search_edge: "the image moved further than expected",
    RejectReason.weak_peak: "the image does not match the previous one",
    RejectReason.elongated_peak: "only a straight edge or line to track: the motion along it is unknown",
    RejectReason.ambiguous_peak: "the image matches the previous one in more than one place",
    RejectReason.disagrees_with_command: "the measured motion disagrees with the commanded motion",
    RejectReason.fixed_pattern: "the probe's own fibre pattern hides the tissue's motion",
    RejectReason.no_texture: "the tissue has too little fine detail to track",
}


@dataclass(frozen=True, slots=True)
class FrameStatistics:
    """Cheap statistics of the part of a frame that registration relies on (inside the bundle mask).

    Intensities are in the working frame's units; contrast is std / mean, 0 when the mean is not above 0 (nothing
    above the background); saturated_fraction is 0 when the Registrar has no saturation level.
    """

    mean_level: float
    contrast: float
    saturated_fraction: float


@dataclass(frozen=True, slots=True)
class RegistrationResult:
    """One frame pair's registration.

    shift_px: probe displacement from the previous to the current frame, (x right, y down) in working pixels; minus
        the displacement of the image content. None when the frame was rejected before correlating.
    quality: the normalised cross-correlation peak, 0..1 (None when not correlated).
    ambiguity: height of the highest rival peak (a local maximum outside the main peak's exclusion zone) over the
        main peak, 0..1; 0 when there is no rival.
    peak_roundness: smaller over larger curvature of the fitted peak, 0..1; near 0 for a ridge (a straight edge or
        line in the image) along which the shift is undetermined. None when no peak was fitted (not correlated, or
        the peak lies on the edge of the searched area, where the shift is reported to the whole pixel).
    reason: why the shift must not be used; None when accepted.
    searched_window: True when only a window around the predicted shift was searched.
    frame: the current frame's statistics over the searched region.
    """

    shift_px: tuple[float, float] | None
    quality: float | None
    ambiguity: float | None
    peak_roundness: float | None
    reason: RejectReason | None
    searched_window: bool
    frame: FrameStatistics

    @property
    def accepted(self) -> bool:
        return self.reason is None


@dataclass(frozen=True, slots=True)
class _MaskGeometry:
    """Everything registration derives from one bundle mask, computed once and reused for every frame."""

    mask: np.ndarray  # bool, a private copy: the cache key
    mask_u8: np.ndarray  # the same as 0 / 1 uint8 for OpenCV
    invalid: np.ndarray  # bool over template positions: the template window would leave the mask
    template_origin: tuple[int, int]  # (x, y) of the template's top-left pixel in the previous frame
    alternative_origins: tuple[tuple[int, int], ...]  # off-centre templates inside the mask, tried on a ridge
    valid_x: tuple[int, int]  # inclusive range of template x positions with at least one valid window
    valid_y: tuple[int, int]
    coarse_invalid: np.ndarray  # the same over coarse template positions (coarse frames: _COARSE_FACTOR smaller)
    coarse_template: tuple[int, int, int]  # (x, y, side) of the coarse template in the coarse previous frame
    correlator: MaskedCorrelator  # whole-frame NCC over the overlap, the last retry on a ridge


def _require(condition: bool, message: str) -> None:
    if not condition:
        raise ValueError(message)


class Registrar:
    """Measures the shift between two working frames of the same bundle; see the module docstring.

    Distances are in working pixels. The absolute intensity checks are off unless given, because the working frame's
    units are the imaging pipeline's (camera counts above the background, or a fraction of the flat field):
    dark_level: a current frame whose mean inside the mask is below this is dark.
    saturation_level: working-frame value of a saturated camera pixel, one number or a working-size map (with
        background subtraction and flat-field division the level differs from pixel to pixel); a frame with more
        than max_saturated_fraction of its bundle at or above it is saturated.
    min_contrast: standard deviation over mean inside the mask, below which a frame is featureless; it does not
        depend on the units.
    """

    def __init__(
        self,
        template_px: int = 75,
        working_px: int = 200,
        *,
        search_radius_px: int = 12,
        command_tolerance_px: float = 8.0,
        min_quality: float = 0.5,
        max_ambiguity: float = 0.85,
        max_ambiguity_unwindowed: float = 0.85,
        min_peak_roundness: float = 0.05,
        exclusion_radius_px: float = 4.0,
        dark_level: float | None = None,
        saturation_level: float | np.ndarray | None = None,
        max_saturated_fraction: float = 0.05,
        min_contrast: float = 0.03,
        fixed_pattern_radius_px: float = 1.0,
        fixed_pattern_motion_px: float = 3.0,
        uncommanded_zero_is_pattern: bool = True,
    ) -> None:
        _require(
            isinstance(working_px, int) and working_px >= 16, f"working_px must be an int >= 16, got {working_px!r}"
        )
        _require(
            isinstance(template_px, int) and 8 <= template_px <= working_px - 6,
            f"template_px must be an int from 8 to working_px - 6 = {working_px - 6}, got {template_px!r}",
        )
        _require(
            isinstance(search_radius_px, int) and search_radius_px >= 2,
            f"search_radius_px must be an int >= 2, got {search_radius_px!r}",
        )
        _require(
            0 < command_tolerance_px < search_radius_px,
            f"command_tolerance_px must be > 0 and < search_radius_px = {search_radius_px}, "
            f"got {command_tolerance_px!r}",
        )
        _require(0 < min_quality < 1, f"min_quality must be in (0, 1), got {min_quality!r}")
        _require(0 < max_ambiguity <= 1, f"max_ambiguity must be in (0, 1], got {max_ambiguity!r}")
        _require(
            0 < max_ambiguity_unwindowed <= 1,
            f"max_ambiguity_unwindowed must be in (0, 1], got {max_ambiguity_unwindowed!r}",
        )
        _require(0 <= min_peak_roundness < 1, f"min_peak_roundness must be in [0, 1), got {min_peak_roundness!r}")
        _require(
            1 <= exclusion_radius_px < search_radius_px,
            f"exclusion_radius_px must be >= 1 and < search_radius_px = {search_radius_px}, "
            f"got {exclusion_radius_px!r}",
        )
        _require(dark_level is None or dark_level >= 0, f"dark_level must be None or >= 0, got {dark_level!r}")
        if isinstance(saturation_level, np.ndarray):
            _require(
                saturation_level.shape == (working_px, working_px),
                f"saturation_level as a map must be {working_px} x {working_px}, got shape {saturation_level.shape}",
            )
            saturation_level = saturation_level.astype(np.float32)
        elif saturation_level is not None:
            _require(
                saturation_level > (dark_level or 0.0),
                f"saturation_level must be above dark_level and 0, got {saturation_level!r}",
            )
            saturation_level = float(saturation_level)
        _require(
            0 < max_saturated_fraction < 1, f"max_saturated_fraction must be in (0, 1), got {max_saturated_fraction!r}"
        )
        _require(min_contrast >= 0, f"min_contrast must be >= 0, got {min_contrast!r}")
        _require(
            0 <= fixed_pattern_radius_px < fixed_pattern_motion_px,
            f"fixed_pattern_radius_px must be >= 0 and below fixed_pattern_motion_px = {fixed_pattern_motion_px!r}, "
            f"got {fixed_pattern_radius_px!r}",
        )
        self.template_px = template_px
        self.working_px = working_px
        self.search_radius_px = search_radius_px
        self.command_tolerance_px = float(command_tolerance_px)
        self.min_quality = float(min_quality)
        self.max_ambiguity = float(max_ambiguity)
        self.max_ambiguity_unwindowed = float(max_ambiguity_unwindowed)
        self.min_peak_roundness = float(min_peak_roundness)
        self.exclusion_radius_px = float(exclusion_radius_px)
        self.dark_level = dark_level
        self.saturation_level = saturation_level
        self.max_saturated_fraction = float(max_saturated_fraction)
        self.min_contrast = float(min_contrast)
        self.fixed_pattern_radius_px = float(fixed_pattern_radius_px)
        self.fixed_pattern_motion_px = float(fixed_pattern_motion_px)
        self.uncommanded_zero_is_pattern = bool(uncommanded_zero_is_pattern)
        self._geometry: _MaskGeometry | None = None

    # ----------------------------------------------------------------------------------------------------- public

    def register(
        self,
        previous: np.ndarray,
        current: np.ndarray,
        mask: np.ndarray,
        predicted_shift_px: tuple[float, float] | None = None,
        *,
        check_prediction: bool = True,
    ) -> RegistrationResult:
        """Shift of the probe from `previous` to `current` (see the module docstring for the sign).

        previous is normally the last accepted frame, so a gap of rejected frames in between is fine as long as the
        prediction covers the whole gap. predicted_shift_px (x, y), when given, restricts the search to
        search_radius_px around it; a shift more than command_tolerance_px from it is rejected unless
        check_prediction is False (a prediction extrapolated from past motion rather than commanded: it only centres
        the search).
        """
        self._check_image("previous", previous)
        self._check_image("current", current)
        geometry = self._geometry_for(mask)
        result = self._register_template(
            previous, current, geometry, geometry.template_origin, predicted_shift_px, check_prediction
        )
        if result.reason is not RejectReason.elongated_peak:
            return result
        # The central template holds only a straight edge or line (a brick's mortar, a fibre): the shift along it is
        # undetermined there, but another part of the previous frame may hold a corner or a crossing line.
        retries = (
            self._register_template(previous, current, geometry, origin, predicted_shift_px, check_prediction)
            for origin in geometry.alternative_origins
        )
        accepted = [retry for retry in retries if retry.accepted]
        if accepted:
            return max(accepted, key=lambda retry: retry.quality or 0.0)
        # No square template inside the bundle holds detail across the lines: the whole frames, over their overlap,
        # may (a joint or crossing near the bundle's edge).
        overlap = self._register_overlap(previous, current, geometry, predicted_shift_px, check_prediction)
        return overlap if overlap.accepted else result

    def _register_overlap(
        self,
        previous: np.ndarray,
        current: np.ndarray,
        geometry: _MaskGeometry,
        predicted_shift_px: tuple[float, float] | None,
        check_prediction: bool,
    ) -> RegistrationResult:
        """register() by the whole frames' masked NCC (engine/masked_correlation.py), with the same checks."""
        everything = (slice(None), slice(None))
        stats = self._statistics(current, geometry.mask_u8, everything)
        windowed = predicted_shift_px is not None
        r = geometry.correlator.max_shift_px
        x_range: tuple[int, int] | None = (-r, r)
        y_range: tuple[int, int] | None = (-r, r)
        if predicted_shift_px is not None:
            px, py = round(predicted_shift_px[0]), round(predicted_shift_px[1])
            s = self.search_radius_px
            x_range, y_range = _clip_range(px - s, px + s, (-r, r)), _clip_range(py - s, py + s, (-r, r))
        if x_range is None or y_range is None:
            return RegistrationResult(None, None, None, None, RejectReason.no_overlap, windowed, stats)
        # Flipped so that, as for a template, the shift is origin - (corner + index): origin (0, 0), corner at minus
        # the largest shift searched.
        window = geometry.correlator.scores(previous, current, x_range, y_range)[::-1, ::-1]
        window = np.ascontiguousarray(window)
        invalid = window <= -1.0
        commanded = predicted_shift_px if check_prediction else None
        result = self._evaluate_peak(window, invalid, (-x_range[1], -y_range[1]), (0, 0), windowed, stats, commanded)
        if result.shift_px is None or math.hypot(*result.shift_px) > self.fixed_pattern_radius_px:
            return result
        is_pattern, _ = self._fixed_pattern_peak(previous, current, geometry, commanded)
        return replace(result, reason=RejectReason.fixed_pattern) if is_pattern else result

    def _register_template(
        self,
        previous: np.ndarray,
        current: np.ndarray,
        geometry: _MaskGeometry,
        origin: tuple[int, int],
        predicted_shift_px: tuple[float, float] | None,
        check_prediction: bool,
    ) -> RegistrationResult:
        """register() with the template taken at origin (x, y) of the previous frame."""
        x_range, y_range = self._search_ranges(geometry, origin, predicted_shift_px)
        windowed = predicted_shift_px is not None
        if x_range is None or y_range is None:
            stats = self._statistics(current, geometry.mask_u8, (slice(None), slice(None)))
            return RegistrationResult(None, None, None, None, RejectReason.no_overlap, windowed, stats)
        (x0, x1), (y0, y1) = x_range, y_range
        t = self.template_px
        searched = (slice(y0, y1 + t), slice(x0, x1 + t))
        region = current[searched]
        stats = self._statistics(current, geometry.mask_u8, searched)
        frame_reason = self._frame_reason(stats)
        if frame_reason is not None:
            return RegistrationResult(None, None, None, None, frame_reason, windowed, stats)

        tx, ty = origin
        template = previous[ty : ty + t, tx : tx + t]
        scores = cv2.matchTemplate(region, template, cv2.TM_CCOEFF_NORMED)
        invalid = geometry.invalid[y0 : y1 + 1, x0 : x1 + 1]
        scores[invalid] = -1.0
        commanded = predicted_shift_px if check_prediction else None
        result = self._evaluate_peak(scores, invalid, (x0, y0), origin, windowed, stats, commanded)
        if result.shift_px is None or math.hypot(*result.shift_px) > self.fixed_pattern_radius_px:
            return result
        is_pattern, coarse_shift = self._fixed_pattern_peak(previous, current, geometry, commanded)
        if not is_pattern:
            return result
        # The peak is the bundle's own pattern. The tissue's motion is the best peak away from zero shift, near the
        # coarse content's shift when that registered, if one there passes every check.
        rows, cols = np.ogrid[: scores.shape[0], : scores.shape[1]]
        excluded = (cols - (tx - x0)) ** 2 + (rows - (ty - y0)) ** 2 <= (self.fixed_pattern_radius_px + 2.0) ** 2
        if coarse_shift is not None:
            centre_x, centre_y = tx - x0 - coarse_shift[0], ty - y0 - coarse_shift[1]
            reach_px = 1.5 * self.working_px / _coarse_side(self)  # the coarse shift's uncertainty, with margin
            excluded |= (cols - centre_x) ** 2 + (rows - centre_y) ** 2 > reach_px**2
        scores[excluded] = -1.0
        beyond = self._evaluate_peak(scores, invalid | excluded, (x0, y0), origin, windowed, stats, commanded)
        return beyond if beyond.accepted else replace(result, reason=RejectReason.fixed_pattern)

    def _evaluate_peak(
        self,
        scores: np.ndarray,
        invalid: np.ndarray,
        corner: tuple[int, int],
        origin: tuple[int, int],
        windowed: bool,
        stats: FrameStatistics,
        commanded: tuple[float, float] | None,
    ) -> RegistrationResult:
        """The shift at the highest score and whether it can be trusted (every check but the fixed pattern's)."""
        (x0, y0), (tx, ty) = corner, origin
        _, peak, _, (px, py) = cv2.minMaxLoc(scores)
        quality = max(0.0, float(peak))
        ambiguity, rival = self._ambiguity(scores, px, py, quality)
        rows, cols = scores.shape
        if not (0 < px < cols - 1 and 0 < py < rows - 1) or invalid[py - 1 : py + 2, px - 1 : px + 2].any():
            shift = (float(tx - (x0 + px)), float(ty - (y0 + py)))
            return RegistrationResult(
                shift, quality, ambiguity, None, RejectReason.peak_at_search_edge, windowed, stats
            )
        (fx, fy), roundness = _gaussian_peak(scores[py - 1 : py + 2, px - 1 : px + 2])
        shift = (float(tx - (x0 + px + fx)), float(ty - (y0 + py + fy)))
        reason = self._peak_reason(quality, roundness, ambiguity, shift, commanded)
        if reason is None and not windowed and ambiguity > self.max_ambiguity_unwindowed:
            reason = RejectReason.ambiguous_peak
        if reason is RejectReason.ambiguous_peak and rival is not None:
            # The rival that makes the peak ambiguous sits at zero shift: the bundle's pattern competing with the
            # tissue's motion.
            if math.hypot(tx - (x0 + rival[0]), ty - (y0 + rival[1])) <= self.fixed_pattern_radius_px:
                reason = RejectReason.fixed_pattern
        return RegistrationResult(shift, quality, ambiguity, roundness, reason, windowed, stats)

    def check_frame(self, image: np.ndarray, mask: np.ndarray) -> RejectReason | None:
        """Whether a frame is worth registering at all (dark, saturated, featureless), e.g. the first of a scan."""
        self._check_image("image", image)
        everything = (slice(None), slice(None))
        return self._frame_reason(self._statistics(image, self._geometry_for(mask).mask_u8, everything))

    # ---------------------------------------------------------------------------------------------------- helpers

    def _check_image(self, name: str, image: np.ndarray) -> None:
        if not isinstance(image, np.ndarray) or image.dtype != np.float32:
            kind = image.dtype if isinstance(image, np.ndarray) else type(image).__name__
            raise ValueError(f"{name} must be a float32 numpy array, got {kind}")
        if image.shape != (self.working_px, self.working_px):
            raise ValueError(
                f"{name} must be {self.working_px} x {self.working_px} (working_px), got shape {image.shape}"
            )

    def _geometry_for(self, mask: np.ndarray) -> _MaskGeometry:
        """The cached geometry of this mask; recomputed only when the mask's contents change."""
        cached = self._geometry
        if cached is not None and mask.shape == cached.mask.shape and np.array_equal(mask, cached.mask):
            return cached
        if not isinstance(mask, np.ndarray) or mask.dtype != np.bool_:
            raise ValueError("mask must be a bool numpy array")
        if mask.shape != (self.working_px, self.working_px):
            raise ValueError(f"mask must be {self.working_px} x {self.working_px} (working_px), got shape {mask.shape}")
        t = self.template_px
        outside = cv2.integral((~mask).astype(np.uint8))
        outside_in_window = outside[t:, t:] - outside[:-t, t:] - outside[t:, :-t] + outside[:-t, :-t]
        invalid = outside_in_window > 0
        origin = ((self.working_px - t) // 2, (self.working_px - t) // 2)
        # The template must sit inside the bundle with one pixel to spare on each side so that the peak of an
        # unmoved frame has the full 3 x 3 neighbourhood the sub-pixel fit needs.
        if invalid[origin[1] - 1 : origin[1] + 2, origin[0] - 1 : origin[0] + 2].any():
            raise ValueError(
                f"template_px = {t} does not fit inside the bundle mask: the mask must cover the central "
                f"{t + 2} x {t + 2} pixels"
            )
        step = (self.working_px - t) // 4
        alternative_origins = tuple(
            (origin[0] + dx, origin[1] + dy)
            for dx, dy in ((step, 0), (-step, 0), (0, step), (0, -step))
            if not invalid[origin[1] + dy - 1 : origin[1] + dy + 2, origin[0] + dx - 1 : origin[0] + dx + 2].any()
        )
        valid_rows = np.flatnonzero(~invalid.all(axis=1))
        valid_cols = np.flatnonzero(~invalid.all(axis=0))
        coarse_side = self.working_px // _COARSE_FACTOR
        coarse_cover = cv2.resize(mask.astype(np.float32), (coarse_side, coarse_side), interpolation=cv2.INTER_AREA)
        coarse_t = max(4, t // _COARSE_FACTOR)
        coarse_outside = cv2.integral((coarse_cover < 1.0).astype(np.uint8))
        coarse_invalid = (
            coarse_outside[coarse_t:, coarse_t:]
            - coarse_outside[:-coarse_t, coarse_t:]
            - coarse_outside[coarse_t:, :-coarse_t]
            + coarse_outside[:-coarse_t, :-coarse_t]
        ) > 0
        coarse_origin = (coarse_side - coarse_t) // 2
        self._geometry = _MaskGeometry(
            mask=mask.copy(),
            mask_u8=mask.astype(np.uint8),
            invalid=invalid,
            template_origin=origin,
            alternative_origins=alternative_origins,
            valid_x=(int(valid_cols[0]), int(valid_cols[-1])),
            valid_y=(int(valid_rows[0]), int(valid_rows[-1])),
            coarse_invalid=coarse_invalid,
            coarse_template=(coarse_origin, coarse_origin, coarse_t),
            correlator=MaskedCorrelator(mask, max_shift_px=self.working_px // 2 - 4),
        )
        return self._geometry

    def _search_ranges(
        self, geometry: _MaskGeometry, origin: tuple[int, int], predicted_shift_px: tuple[float, float] | None
    ) -> tuple[tuple[int, int] | None, tuple[int, int] | None]:
        """Inclusive ranges of template positions (x, y) to try; None for an axis with none left."""
        if predicted_shift_px is None:
            return geometry.valid_x, geometry.valid_y
        px, py = predicted_shift_px
        if not (math.isfinite(px) and math.isfinite(py)):
            raise ValueError(f"predicted_shift_px must be finite, got {predicted_shift_px!r}")
        tx, ty = origin
        r = self.search_radius_px
        # The content moves opposite to the probe, so the template is expected at origin - predicted shift.
        centre_x, centre_y = round(tx - px), round(ty - py)
        return (
            _clip_range(centre_x - r, centre_x + r, geometry.valid_x),
            _clip_range(centre_y - r, centre_y + r, geometry.valid_y),
        )

    def _statistics(self, image: np.ndarray, mask_u8: np.ndarray, window: tuple[slice, slice]) -> FrameStatistics:
        """Statistics of image[window] inside the mask; the saturated fraction is 0 when no level is set."""
        region, inside_u8 = image[window], mask_u8[window]
        mean, std = cv2.meanStdDev(region, mask=inside_u8)
        mean_level, std_level = float(mean[0, 0]), float(std[0, 0])
        contrast = std_level / mean_level if mean_level > 0 else 0.0
        saturated_fraction = 0.0
        if self.saturation_level is not None:
            level = self.saturation_level
            # OpenCV compares with a scalar as well as with an array; its stubs declare only the array.
            at_level = cv2.compare(
                region,
                level if isinstance(level, float) else level[window],  # type: ignore[arg-type]
                cv2.CMP_GE,
            )
            inside = cv2.countNonZero(inside_u8)
            saturated_fraction = cv2.countNonZero(at_level & inside_u8) / inside if inside else 0.0
        return FrameStatistics(mean_level, contrast, saturated_fraction)

    def _frame_reason(self, stats: FrameStatistics) -> RejectReason | None:
        if self.dark_level is not None and stats.mean_level < self.dark_level:
            return RejectReason.dark
        if stats.saturated_fraction > self.max_saturated_fraction:
            return RejectReason.saturated
        if stats.contrast < self.min_contrast:
            return RejectReason.featureless
        return None

    def _fixed_pattern_peak(
        self,
        previous: np.ndarray,
        current: np.ndarray,
        geometry: _MaskGeometry,
        commanded_px: tuple[float, float] | None,
    ) -> tuple[bool, tuple[float, float] | None]:
        """Whether a peak at zero shift is the bundle's own pattern rather than a probe that stayed put, and the
        coarse content's shift when it registered.

        The pattern is fixed in the bundle, so it always correlates best at zero shift, whether or not the frames
        share any tissue. The frames' coarse content (6 x 6 px averages, where the core-scale pattern is weak) says
        whether the probe moved: when it registers, the peak is the pattern if the coarse shift is at least
        fixed_pattern_motion_px. When it does not (the frames share no coarse structure: most often they no longer
        overlap), only a command that kept the probe within that distance confirms the zero shift; with no command at
        all, the zero shift stands only where the caller says frames without one may come from a probe at rest
        (uncommanded_zero_is_pattern False: the engine before phi is calibrated).
        """
        coarse_shift = self._coarse_shift(previous, current, geometry)
        if coarse_shift is not None:
            return math.hypot(*coarse_shift) >= self.fixed_pattern_motion_px, coarse_shift
        if commanded_px is None:
            return self.uncommanded_zero_is_pattern, None
        return math.hypot(*commanded_px) >= self.fixed_pattern_motion_px, None

    def _coarse_shift(
        self, previous: np.ndarray, current: np.ndarray, geometry: _MaskGeometry
    ) -> tuple[float, float] | None:
        """The probe's shift (working px) measured on 6 x 6 px averages of the frames; None without a clear peak."""
        side = _coarse_side(self)
        coarse_previous = cv2.resize(previous, (side, side), interpolation=cv2.INTER_AREA)
        coarse_current = cv2.resize(current, (side, side), interpolation=cv2.INTER_AREA)
        tx, ty, t = geometry.coarse_template
        template = coarse_previous[ty : ty + t, tx : tx + t]
        if float(template.std()) <= 0.0:
            return None
        scores = cv2.matchTemplate(coarse_current, template, cv2.TM_CCOEFF_NORMED)
        invalid = geometry.coarse_invalid
        scores[invalid] = -1.0
        _, peak, _, (px, py) = cv2.minMaxLoc(scores)
        rows, cols = scores.shape
        if peak < self.min_quality or not (0 < px < cols - 1 and 0 < py < rows - 1):
            return None
        if invalid[py - 1 : py + 2, px - 1 : px + 2].any():
            return None
        (fx, fy), roundness = _gaussian_peak(scores[py - 1 : py + 2, px - 1 : px + 2])
        if roundness < self.min_peak_roundness:
            return None
        scale = self.working_px / side
        return (scale * (tx - (px + fx)), scale * (ty - (py + fy)))

    def _ambiguity(self, scores: np.ndarray, px: int, py: int, quality: float) -> tuple[float, tuple[int, int] | None]:
        """Highest local maximum outside the exclusion radius around (px, py), relative to the main peak, and where
        it lies (column, row of scores; None when there is none)."""
        if quality <= 0:
            return 1.0, None
        local_max = scores >= cv2.dilate(scores, _PEAK_NEIGHBOURHOOD)
        ys, xs = np.nonzero(local_max)
        far = (xs - px) ** 2 + (ys - py) ** 2 > self.exclusion_radius_px**2
        if not far.any():
            return 0.0, None
        best = int(np.argmax(scores[ys[far], xs[far]]))
        rival = float(scores[ys[far][best], xs[far][best]])
        return min(1.0, max(0.0, rival) / quality), (int(xs[far][best]), int(ys[far][best]))

    def _peak_reason(
        self,
        quality: float,
        roundness: float,
        ambiguity: float,
        shift: tuple[float, float],
        predicted_shift_px: tuple[float, float] | None,
    ) -> RejectReason | None:
        if quality < self.min_quality:
            return RejectReason.weak_peak
        if roundness < self.min_peak_roundness:
            return RejectReason.elongated_peak
        if ambiguity > self.max_ambiguity:
            return RejectReason.ambiguous_peak
        if predicted_shift_px is not None:
            error = math.hypot(shift[0] - predicted_shift_px[0], shift[1] - predicted_shift_px[1])
            if error > self.command_tolerance_px:
                return RejectReason.disagrees_with_command
        return None


def _coarse_side(registrar: Registrar) -> int:
    """Side of the coarse frames of the fixed-pattern check."""
    return registrar.working_px // _COARSE_FACTOR


def _clip_range(low: int, high: int, limits: tuple[int, int]) -> tuple[int, int] | None:
    low, high = max(low, limits[0]), min(high, limits[1])
    return (low, high) if low <= high else None


def _gaussian_peak(neighbourhood: np.ndarray) -> tuple[tuple[float, float], float]:
    """Sub-pixel offset (x, y) of the peak of a 3 x 3 correlation neighbourhood, and the peak's roundness.

    The logarithm of a Gaussian is a quadratic, so fitting a quadratic to the log-values locates a Gaussian-shaped
    peak without the pixel-locking bias of a parabola. A fit that is not a maximum (a saddle or a flat ridge) has
    roundness 0 and no offset.
    """
    values = neighbourhood.astype(np.float64)
    floor = max(float(values[1, 1]), 1e-6) * _LOG_FLOOR_FRACTION
    a = _QUADRATIC_FIT @ np.log(np.maximum(values, floor)).ravel()
    hxx, hxy, hyy = 2.0 * a[3], a[4], 2.0 * a[5]
    det = hxx * hyy - hxy * hxy
    if hxx >= 0 or det <= 0:
        return (0.0, 0.0), 0.0
    fx = (hxy * a[2] - hyy * a[1]) / det
    fy = (hxy * a[1] - hxx * a[2]) / det
    # Eigenvalues of the (negative definite) Hessian: their ratio is the roundness.
    half_trace, root = 0.5 * (hxx + hyy), math.sqrt(max(0.0, 0.25 * (hxx - hyy) ** 2 + hxy * hxy))
    weak, strong = half_trace + root, half_trace - root
    return (min(1.0, max(-1.0, float(fx))), min(1.0, max(-1.0, float(fy)))), float(weak / strong)


def locate_template(template: np.ndarray, region: np.ndarray) -> tuple[tuple[float, float], float] | None:
    """Where a template's top-left corner lies in a larger region (x, y, sub-pixel) and the NCC there, or None when
    the peak lies on the region's border (the true position may be outside it)."""
    scores = cv2.matchTemplate(region, template, cv2.TM_CCOEFF_NORMED)
    _, peak, _, (px, py) = cv2.minMaxLoc(scores)
    rows, cols = scores.shape
    if not (0 < px < cols - 1 and 0 < py < rows - 1):
        return None
    (fx, fy), _ = _gaussian_peak(scores[py - 1 : py + 2, px - 1 : px + 2])
    return (px + fx, py + fy), max(0.0, float(peak))
