"""The bundle's fixed pattern estimated from the scan itself, and removed from each working frame before registration.

Each core of a fibre bundle transmits its own fraction of the light, so every frame is the tissue multiplied by a
per-core transmission pattern that stays put in the bundle while the tissue moves. Darkfield subtraction removes
what the cores emit by themselves, not this gain. After the honeycomb filter the pattern is a fine mottle at the
core scale (about 8 % rms on the simulated bundle's working frames); on smooth or low-contrast tissue it carries as
much fine detail as the tissue does, and since it is the same in every frame it pulls the correlation peak towards
zero shift. A flat field from a uniform target removes it exactly (ImagingPipeline's flat); without one, it is what
all frames share while the tissue moves under the probe.

Estimate. The frames of a scan are grouped into views: a view ends when the frame's coarse content (the image
averaged over 4 x 4 working pixels, where the pattern is weak and the tissue's larger structure dominates) no longer
correlates with the view's first frame (NCC below view_decorrelation, 0.8: some 30-100 um of travel on the corpus
textures, over which the tissue's core-scale detail has long decorrelated), i.e. the probe has moved on to other
tissue. Each view's mean frame, normalised by its own mean inside the mask, is one sample of the pattern times that
view's tissue; the pattern is the core-scale part (above the view's 4 x 4 px average) of the mean over views. Views
rather than frames: a probe resting on one spot for a second adds one view, not 120 frames of the same tissue that
would then be taken for the pattern. The last max_views views count (an exponential average beyond): the estimate
follows a slow change of the bundle's transmission. Only the core-scale part is removed: a smooth shading (the
bundle's vignetting) barely moves a correlation peak, and removing it would need far more views to keep the
tissue's own large structure out of the estimate.

Not removing tissue. The mean over n views of different tissue still holds 1/sqrt(n) of the tissue's core-scale
contrast, and over the first view it holds all of it: dividing a frame by the mean of the views it belongs to would
flatten the tissue. So nothing is removed until min_views views of different tissue have been averaged (the tissue
left in the estimate is then at most 1/sqrt(min_views) of its own contrast and, being the average of other tissue,
not the current frame's), and the estimate is shrunk towards no correction by w = p / (p + t / n), the weight that
minimises the error of the corrected frame: p is the pattern's variance (the covariance between the normalised means
of views four apart: their tissue differs, their pattern does not), t the variance of the tissue in one view (each
view's own variance less p). A probe that never moves never completes a second view: no correction, and its frames
are left as they are, which is right (the registration of a static probe should find zero shift). Before the
estimate is applied, registration itself rejects a peak at the pattern's zero shift (engine/registration.py).

Cost (tests/test_fixed_pattern.py's frames, one core, a loaded 2-core machine): 44-50 us per frame on average; the
view test and the accumulation run on every fourth frame only (4 x 4 reduction, 50 x 50 correlation, one
accumulation), the division on every frame (one multiplication at working size, about 9 us), the rest once per view.
The registration references are brought to a new correction when it changes (each time a quarter more views have
been averaged).
"""

from __future__ import annotations

import math

import cv2
import numpy as np

_COARSE_FACTOR = 4
_STATISTICS_EVERY_VIEWS = 4
_SAMPLE_EVERY_FRAMES = 4
"""Working pixels per coarse pixel (each side) for the view test: 4.8 um on the default probe, above the core scale."""


class FixedPatternEstimator:
    """Running estimate of the multiplicative fixed pattern of one bundle's working frames; see the module docstring.

    mask: bool (working_px, working_px), where the working frames carry image (ImagingPipeline.mask).
    min_views: views of different tissue averaged before any correction is applied.
    max_views: views over which the estimate averages (exponentially beyond).
    view_decorrelation: coarse-content NCC with the view's first frame below which a new view starts.
    """

    def __init__(
        self,
        mask: np.ndarray,
        *,
        min_views: int = 8,
        max_views: int = 200,
        view_decorrelation: float = 0.8,
    ) -> None:
        if not isinstance(mask, np.ndarray) or mask.dtype != np.bool_ or mask.ndim != 2:
            raise ValueError("mask must be a 2-D bool numpy array")
        side = mask.shape[0]
        if mask.shape != (side, side) or side < 4 * _COARSE_FACTOR:
            raise ValueError(f"mask must be square, at least {4 * _COARSE_FACTOR} px a side, got shape {mask.shape}")
        if not isinstance(min_views, int) or min_views < 2:
            raise ValueError(f"min_views must be an int >= 2, got {min_views!r}")
        if not isinstance(max_views, int) or max_views < min_views:
            raise ValueError(f"max_views must be an int >= min_views = {min_views}, got {max_views!r}")
        if not 0 < view_decorrelation < 1:
            raise ValueError(f"view_decorrelation must be in (0, 1), got {view_decorrelation!r}")
        self._mask = mask.copy()
        self._mask_f = mask.astype(np.float32)
        self._outside_f = np.float32(1.0) - self._mask_f
        self._inside = int(mask.sum())
        if self._inside == 0:
            raise ValueError("mask is empty")
        coarse_side = side // _COARSE_FACTOR
        # Coarse pixels wholly inside the mask: the view test must not see the bundle's edge, which never moves.
        coarse_cover = cv2.resize(mask.astype(np.float32), (coarse_side, coarse_side), interpolation=cv2.INTER_AREA)
        self._coarse_inside = coarse_cover >= 1.0
        if self._coarse_inside.sum() < 16:
            raise ValueError("mask is too small for the fixed-pattern estimate")
        self.min_views = min_views
        self.max_views = max_views
        self.view_decorrelation = float(view_decorrelation)
        self._view_sum = np.zeros(mask.shape, np.float32)
        self._view_frames = 0
        self._view_anchor: np.ndarray | None = None  # the coarse content of the view's first frame, zero-mean
        self._pattern_sum = np.zeros(mask.shape, np.float32)  # the sum of the views' normalised means (0 outside)
        self._pattern_weight = 0.0
        self._previous_view: np.ndarray | None = None  # the last view's normalised deviation from 1, inside the mask
        self._shared_sum = 0.0  # sums of the covariance of consecutive views and of each view's variance
        self._own_sum = 0.0
        self._pairs = 0
        self.views = 0
        self.frames = 0
        self._applied_views = 0
        self._gain: np.ndarray = mask.astype(np.float32)
        self._weight = 0.0

    @property
    def active(self) -> bool:
        """Whether a correction is applied (min_views views of different tissue have been averaged)."""
        return self._weight > 0.0

    @property
    def weight(self) -> float:
        """How much of the estimated pattern is removed, 0 (nothing yet) to 1."""
        return self._weight

    @property
    def pattern_rms(self) -> float:
        """The pattern's estimated rms relative deviation from its mean (0 until two views are complete)."""
        return math.sqrt(max(self._shared_sum / self._pairs, 0.0)) if self._pairs else 0.0

    @property
    def pattern(self) -> np.ndarray:
        """The pattern divided out of the frames, relative to 1 (1 outside the mask and before anything is applied)."""
        pattern = np.ones(self._mask.shape, np.float32)
        np.divide(1.0, self._gain, out=pattern, where=self._gain > 0)
        return pattern

    @property
    def gain(self) -> np.ndarray:
        """What a working frame is multiplied by: 1 / the applied pattern inside the mask, 0 outside; read-only."""
        view = self._gain.view()
        view.setflags(write=False)
        return view

    def update(self, image: np.ndarray) -> np.ndarray | None:
        """Add one working frame (float32, the mask's shape, 0 outside the mask, before correction) to the estimate.

        Returns, when this frame changed the applied correction, what frames corrected before must be multiplied by
        to be corrected as from now on (new gain over old gain inside the mask, 0 outside): a frame kept as a
        registration reference must carry the same correction as the frames registered against it, or the part of
        the pattern removed from one and not the other would still pull the peak to zero shift. None otherwise.
        """
        if not isinstance(image, np.ndarray) or image.dtype != np.float32 or image.shape != self._mask.shape:
            raise ValueError(f"image must be a float32 array of shape {self._mask.shape}")
        self.frames += 1
        regain = None
        # Every fourth frame only: consecutive frames hold nearly the same tissue (8 um apart at 1 mm/s), so a
        # view's mean over a quarter of its frames is as good, for a quarter of the cost (a view may end three
        # frames late).
        if self._view_anchor is not None and self.frames % _SAMPLE_EVERY_FRAMES:
            return None
        coarse = cv2.resize(image, self._coarse_inside.shape[::-1], interpolation=cv2.INTER_AREA)
        content = coarse[self._coarse_inside]
        content -= content.mean()
        if self._view_anchor is None:
            self._view_anchor = content
        elif self._view_frames > 0 and _ncc(content, self._view_anchor) < self.view_decorrelation:
            previous_gain = self._gain
            self._close_view()
            self._view_anchor = content
            if self._gain is not previous_gain:
                regain = np.zeros_like(self._gain)
                np.divide(self._gain, previous_gain, out=regain, where=previous_gain > 0)
        cv2.accumulate(image, self._view_sum)
        self._view_frames += 1
        return regain

    def correct(self, image: np.ndarray) -> np.ndarray:
        """The frame with the applied pattern divided out, in place (the frame is returned)."""
        if self.active:
            cv2.multiply(image, self._gain, dst=image)
        return image

    def _close_view(self) -> None:
        frames, self._view_frames = self._view_frames, 0
        level = float(np.vdot(self._view_sum, self._mask_f)) / (self._inside * frames)
        if not (math.isfinite(level) and level > 0.0):
            self._view_sum[:] = 0.0
            return  # a dark view (off the tissue) says nothing about the pattern
        # The view's mean normalised to 1 inside the mask (the frames are 0 outside it) goes into the sum of views.
        scale = 1.0 / (level * frames)
        if self._pattern_weight >= self.max_views:
            # Beyond max_views an exponential mean, with the same weight per view.
            decay = 1.0 - 1.0 / self.max_views
            self._pattern_sum *= np.float32(decay)
            self._pattern_weight *= decay
        cv2.scaleAdd(self._view_sum, scale, self._pattern_sum, dst=self._pattern_sum)
        self._pattern_weight += 1.0
        self.views += 1
        if self.views % _STATISTICS_EVERY_VIEWS == 0:
            # The pattern's and the tissue's variances from every few views only: that is plenty for the weight,
            # keeps the cost off most views, and views further apart share even less tissue.
            normalised = self._view_sum * np.float32(scale)
            normalised += self._outside_f
            deviation = self._fine_deviation(normalised)
            if self._previous_view is not None:
                self._shared_sum += float(np.vdot(deviation, self._previous_view)) / self._inside
                self._own_sum += float(np.vdot(deviation, deviation)) / self._inside
                self._pairs += 1
            self._previous_view = deviation
        self._view_sum[:] = 0.0
        # The correction is recomputed as the estimate improves: at min_views, then each time a quarter more views
        # have been averaged (every max_views / 4 views beyond max_views), so that its cost, and that of bringing
        # the registration references to it, stays off most frames.
        due = max(1, min(self._applied_views, self.max_views) // 4)
        if self.views >= self.min_views and self._pairs > 0 and self.views - self._applied_views >= due:
            self._apply()

    def _fine_deviation(self, normalised: np.ndarray) -> np.ndarray:
        """The core-scale part of a normalised image (1 outside the mask) as a deviation from 1, 0 outside the mask.

        The smooth part is the image averaged over 4 x 4 px and interpolated back (much cheaper than a Gaussian of
        similar width); what stands above it is the core-scale pattern plus whatever fine tissue was not averaged.
        """
        side = self._coarse_inside.shape[0]
        coarse = cv2.resize(normalised, (side, side), interpolation=cv2.INTER_AREA)
        smooth = cv2.resize(coarse, normalised.shape[::-1], interpolation=cv2.INTER_LINEAR)
        fine = normalised / np.maximum(smooth, np.float32(0.05))
        fine -= np.float32(1.0)
        fine *= self._mask_f
        return fine

    def _apply(self) -> None:
        self._applied_views = self.views
        pattern_var = max(self._shared_sum / self._pairs, 0.0)
        tissue_var = max(self._own_sum / self._pairs - pattern_var, 0.0)
        views = min(self._pattern_weight, float(self.max_views))
        weight = pattern_var / (pattern_var + tissue_var / views) if pattern_var > 0.0 else 0.0
        mean = self._pattern_sum * np.float32(1.0 / self._pattern_weight)
        mean += self._outside_f
        deviation = self._fine_deviation(mean)
        applied = deviation * np.float32(weight) + np.float32(1.0)
        self._gain = cv2.divide(self._mask_f, np.maximum(applied, np.float32(0.05)))
        self._weight = weight


def _ncc(a: np.ndarray, b: np.ndarray) -> float:
    """Normalised correlation of two zero-mean vectors; 1 when either is constant (nothing says they differ)."""
    norm = float(np.dot(a, a)) * float(np.dot(b, b))
    return float(np.dot(a, b)) / math.sqrt(norm) if norm > 0.0 else 1.0
