"""Whether an averaged frame is a darkfield: the probe off the tissue, the bundle showing only its own glow.

A darkfield taken with the probe still on the tissue is subtracted from every later frame: the tissue it saw is then
printed, negated, into the whole mosaic, and registration locks onto it. So a capture is checked before it is
installed, on two signs that the probe saw tissue:

* Structure. With the cores' honeycomb blurred away (a Gaussian of 1.5 core spacings), what remains between that
  scale and ten core spacings is the tissue's structure; a darkfield holds only the cores' random glow there. Its
  standard deviation relative to the mean inside 80 % of the bundle's radius (the edge is left out: its fall-off is
  not structure) measured 0.014-0.035 on darkfields and evenly lit bundles with no object (the simulated probe; three
  real bundles: a Fujikura bundle, PyFibreBundle's calibration frame and tissue paper's background frame) and
  0.063-0.36 on tissue (five simulated textures of different character, two of them scikit-image corpus images at the
  probe's scale, and real lens tissue paper). `darkfield_max_structure` = 0.05 lies between.
* Light. Tissue adds its fluorescence to the bundle's glow: a capture much brighter than this probe's previous
  darkfield (`darkfield_max_brightening`), or filling most of the camera's range (`darkfield_max_fill_fraction`), is
  not a darkfield. A texture too faint to show structure (a fundus photograph's green channel at 2 um/px measured
  0.026) is caught by this only when a previous darkfield of the probe is at hand.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from engine.bundle_calibration import BundleCalibration

_FINE_CORE_SPACINGS = 1.5
_COARSE_CORE_SPACINGS = 10.0
_DISC_FRACTION = 0.8


@dataclass(frozen=True)
class DarkfieldLimits:
    """What a darkfield may show (engine.engine_settings.EngineSettings holds the values in use)."""

    max_structure: float
    max_brightening: float
    max_fill_fraction: float


@dataclass(frozen=True)
class DarkfieldFigures:
    """What a capture showed: structure (relative standard deviation between the two scales), mean level inside
    the disc as a fraction of the camera's full scale, and its ratio to the previous darkfield's (None without)."""

    structure: float
    fill_fraction: float
    brightening: float | None

    def refusal(self, limits: DarkfieldLimits) -> str | None:
        """Why the capture is not a darkfield, in words an operator acts on; None when it is one."""
        advice = "lift the probe clear of the tissue (or cap it) and capture the darkfield again"
        if self.structure > limits.max_structure:
            return (
                f"the frames show tissue structure (contrast {self.structure:.3f}; a darkfield shows at most "
                f"{limits.max_structure:.3f}): the probe is still seeing tissue; {advice}"
            )
        if self.brightening is not None and self.brightening > limits.max_brightening:
            return (
                f"the frames are {self.brightening:.1f} times as bright as this probe's previous darkfield (at most "
                f"{limits.max_brightening:.1f} times): the probe is seeing tissue or light; {advice}"
            )
        if self.fill_fraction > limits.max_fill_fraction:
            return (
                f"the frames fill {100 * self.fill_fraction:.0f} % of the camera's range (a darkfield at most "
                f"{100 * limits.max_fill_fraction:.0f} %): far more light than the bundle's own glow; {advice}"
            )
        return None

    def as_details(self) -> dict[str, float | None]:
        return {
            "structure": round(self.structure, 4),
            "fill_fraction": round(self.fill_fraction, 4),
            "brightening": None if self.brightening is None else round(self.brightening, 3),
        }


def measure_darkfield(
    background: np.ndarray, bundle: BundleCalibration, previous: np.ndarray | None = None
) -> DarkfieldFigures:
    """The figures of an averaged capture, against the probe's previous darkfield when there is one (same shape)."""
    pixels = background.astype(np.float32)
    spacing_px = bundle.core_spacing_px
    fine = cv2.GaussianBlur(pixels, (0, 0), _FINE_CORE_SPACINGS * spacing_px)
    coarse = cv2.GaussianBlur(pixels, (0, 0), _COARSE_CORE_SPACINGS * spacing_px)
    disc = _disc_mask(pixels.shape, bundle)
    mean = float(pixels[disc].mean())
    structure = float((fine - coarse)[disc].std()) / max(mean, 1e-6)
    full_scale = float(np.iinfo(background.dtype).max) if background.dtype.kind in "ui" else 1.0
    brightening = None
    if previous is not None and previous.shape == background.shape:
        brightening = mean / max(float(previous.astype(np.float32)[disc].mean()), 1e-6)
    return DarkfieldFigures(structure, mean / full_scale, brightening)


def _disc_mask(shape: tuple[int, ...], bundle: BundleCalibration) -> np.ndarray:
    rows, columns = np.ogrid[: shape[0], : shape[1]]
    x_px, y_px = bundle.center_px
    return np.hypot(columns - x_px, rows - y_px) < _DISC_FRACTION * bundle.radius_px
