"""Normalised cross-correlation of two whole bundle frames over their overlap, at every shift, in the Fourier domain.

The registration's template is a 75 px square at the frame's centre: cheap, and enough wherever the tissue has
detail in two directions near the centre. Where it has not (a brick wall's mortar lines, parallel fibres), the peak
is a ridge along the lines, and the detail that fixes the shift along them (a joint, a crossing) is often near the
bundle's edge, where no square template that fits inside the circular bundle reaches. Correlating the whole frames
over the part of the two bundle circles that overlaps at each shift uses all of it.

Method: Padfield, "Masked object registration in the Fourier domain", IEEE TIP 21(5), 2012. With both frames'
masks m, the overlap's pixel count, sums and sums of squares at every shift are correlations of the masked images
and their squares with the masks; the NCC at each shift follows from them. Images are first normalised (mean 0,
unit spread inside the mask) so the differences of large sums the formula takes keep their precision in float32.
Shifts where the overlap is below min_overlap_fraction of the bundle are left at -1 (too little shared tissue for
the score to mean anything). Cost: nine real FFTs of 300 px (shifts up to 96 px) and the formula over the
shifts asked for, 3 ms a call on one core of this loaded 2-core machine (a windowed template registration: 0.2 ms;
the previous frame's four FFTs are kept for the next call against the same frame), so it is a retry for the frames
no template could register, not the first try: 43 of the brick texture's 719 frames at 2 um/px (12 % of its replay
time; per frame p95 4.5 ms, p99 7.3 ms), none on grass, gravel, ihc, the grid or the fibres.
"""

from __future__ import annotations

import cv2
import numpy as np


class MaskedCorrelator:
    """Whole-frame masked NCC for one bundle mask; the mask's own spectra are computed once.

    max_shift_px: largest shift (each axis) that must come out without wrap-around: the FFT size is the frame plus
    this much padding.
    """

    def __init__(self, mask: np.ndarray, max_shift_px: int, min_overlap_fraction: float = 0.3) -> None:
        if not isinstance(mask, np.ndarray) or mask.dtype != np.bool_ or mask.ndim != 2:
            raise ValueError("mask must be a 2-D bool numpy array")
        if not 0 < min_overlap_fraction <= 1:
            raise ValueError(f"min_overlap_fraction must be in (0, 1], got {min_overlap_fraction!r}")
        rows, cols = mask.shape
        if not isinstance(max_shift_px, int) or not 0 < max_shift_px < min(rows, cols):
            raise ValueError(f"max_shift_px must be an int in 1..{min(rows, cols) - 1}, got {max_shift_px!r}")
        self.mask = mask.copy()
        self.max_shift_px = max_shift_px
        self._size = (cv2.getOptimalDFTSize(rows + max_shift_px), cv2.getOptimalDFTSize(cols + max_shift_px))
        self._weights = mask.astype(np.float32)
        self._mask_u8 = mask.astype(np.uint8)
        self._reference: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None = None
        self._mask_spectrum = self._spectrum(self._weights)
        overlap = self._correlate(self._mask_spectrum, self._mask_spectrum)
        self._overlap = np.maximum(np.rint(overlap), 1.0)
        self._too_small = overlap < min_overlap_fraction * float(mask.sum())

    def scores(
        self,
        previous: np.ndarray,
        current: np.ndarray,
        shifts_x: tuple[int, int] | None = None,
        shifts_y: tuple[int, int] | None = None,
    ) -> np.ndarray:
        """NCC of previous(x + d) against current(x) over the overlap, for the probe shifts d = (dx, dy) with dx in
        shifts_x and dy in shifts_y (inclusive ranges; default and at most -max_shift_px..max_shift_px).

        Element [dy - shifts_y[0], dx - shifts_x[0]] is shift (dx, dy); -1 where the overlap is too small or either
        frame is flat over it. Only the FFTs cover every shift; the NCC itself is formed over the ranges asked for.
        """
        r = self.max_shift_px
        (x0, x1), (y0, y1) = shifts_x or (-r, r), shifts_y or (-r, r)
        if not -r <= x0 <= x1 <= r or not -r <= y0 <= y1 <= r:
            raise ValueError(f"shift ranges must lie within -{r}..{r}, got {shifts_x!r}, {shifts_y!r}")
        window = np.ix_(np.arange(y0, y1 + 1) % self._size[0], np.arange(x0, x1 + 1) % self._size[1])
        p_spectrum, p_sum, p_squares = self._reference_terms(previous)
        c = self._normalised(current)
        c_spectrum = self._spectrum(c)
        m = self._mask_spectrum
        sum_p = p_sum[window].astype(np.float64)
        sum_pp = p_squares[window].astype(np.float64)
        sum_c = self._correlate(m, c_spectrum)[window].astype(np.float64)
        sum_cc = self._correlate(m, self._spectrum(c * c))[window].astype(np.float64)
        sum_pc = self._correlate(p_spectrum, c_spectrum)[window].astype(np.float64)
        n = self._overlap[window]
        covariance = sum_pc - sum_p * sum_c / n
        variance = np.maximum(sum_pp - sum_p * sum_p / n, 0.0) * np.maximum(sum_cc - sum_c * sum_c / n, 0.0)
        floor = 1e-6 * n
        ncc = np.where(
            (variance > floor * floor) & ~self._too_small[window],
            covariance / np.sqrt(np.maximum(variance, 1e-30)),
            -1.0,
        )
        return np.clip(ncc, -1.0, 1.0).astype(np.float32)

    def _reference_terms(self, previous: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The previous frame's spectrum and overlap sums (every shift); kept for the next call, since consecutive
        frames on a ridge are mostly registered against the same keyframe (four of the nine FFTs)."""
        cached = self._reference
        if cached is not None and np.array_equal(cached[0], previous):
            return cached[1], cached[2], cached[3]
        p = self._normalised(previous)
        spectrum = self._spectrum(p)
        terms = (
            spectrum,
            self._correlate(spectrum, self._mask_spectrum),
            self._correlate(self._spectrum(p * p), self._mask_spectrum),
        )
        self._reference = (previous.copy(), *terms)
        return terms

    def _normalised(self, image: np.ndarray) -> np.ndarray:
        mean, std = cv2.meanStdDev(image, mask=self._mask_u8)
        spread = float(std[0, 0]) or 1.0
        return ((image.astype(np.float32) - float(mean[0, 0])) / spread) * self._weights

    def _spectrum(self, image: np.ndarray) -> np.ndarray:
        rows, cols = self._size
        padded = np.zeros((rows, cols), np.float32)
        padded[: image.shape[0], : image.shape[1]] = image
        return cv2.dft(padded)

    def _correlate(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """sum_x a(x + d) b(x) at every d (wrapped: index d mod the FFT size), from the two spectra."""
        product = cv2.mulSpectrums(a, b, 0, conjB=True)
        return cv2.idft(product, flags=cv2.DFT_REAL_OUTPUT | cv2.DFT_SCALE)
