"""Measurement: the fibre bundle's fixed pattern on real evenly lit bundles, and on the simulator's, by one estimator.

Run from the repository root: python tests/bench/bench_fixed_pattern.py [--data DIR]   (minutes: sparse fits)

The figures behind drivers/sim/bundle_optics.py's TRANSMISSION_SPREAD. Two measures, on every image:

* per-core transmission: the image is fitted (linear least squares, sparse) as one Gaussian spot per core, of one
  width chosen by the lowest residual, plus a constant (the light between the cores); each core's amplitude over the
  median amplitude of the cores within 5 pitches (illumination and vignetting); robust sigma (1.4826 MAD) inside
  0.78 of the bundle's radius. Cores are the local maxima, refined by a 3 x 3 centroid.
* the pattern as registration sees it: the image through the engine's imaging pipeline (honeycomb filter, 200 px),
  over its local mean (Gaussian of 10 px), standard deviation inside the bundle away from its edge.

The real images (PyFibreBundle's, MIT: FujikuraHD1.tif, raw_example_calib.tif, tissue_paper_back.tif) are single
frames, so their figures include the camera's noise; the simulator's flat is a mean of 32 frames, darkfield
subtracted (the pattern alone).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import cv2
import numpy as np
import scipy.sparse
import tifffile
from scipy.sparse.linalg import lsqr
from scipy.spatial import cKDTree

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))  # the repository root

from drivers.sim.bundle_optics import TRANSMISSION_SPREAD  # noqa: E402
from drivers.sim.camera_render import BundleCameraRenderer  # noqa: E402
from drivers.sim.phantoms import ImagePhantom  # noqa: E402
from drivers.sim.tissue import TissueMap  # noqa: E402
from endoscan.configuration import load_config  # noqa: E402
from engine.bundle_calibration import BundleCalibration, calibrate_bundle  # noqa: E402
from engine.imaging import ImagingPipeline  # noqa: E402

REAL_IMAGES = ("FujikuraHD1.tif", "raw_example_calib.tif", "tissue_paper_back.tif")
DEFAULT_DATA = Path("/work/shared/data/pyfibrebundle")
FIT_RADIUS = 0.85  # of the bundle's radius: cores fitted
MEASURE_RADIUS = 0.78  # cores measured (every neighbour of theirs is in the fit)
TREND_PITCHES = 5.0
SPOT_SIGMAS_PER_PITCH = (0.14, 0.18, 0.22, 0.26, 0.30)


def core_centres(image: np.ndarray, calibration: BundleCalibration) -> np.ndarray:
    pitch = calibration.core_spacing_px
    smooth = cv2.GaussianBlur(image, (0, 0), max(0.5, 0.15 * pitch))
    window = max(3, 2 * int(round(0.3 * pitch)) + 1)
    peaks = smooth >= cv2.dilate(smooth, np.ones((window, window), np.uint8))
    peaks &= smooth > 0.2 * np.percentile(smooth, 99)
    peaks[:3, :] = peaks[-3:, :] = peaks[:, :3] = peaks[:, -3:] = False
    rows, cols = np.nonzero(peaks)
    offsets = [(dr, dc) for dr in (-1, 0, 1) for dc in (-1, 0, 1)]
    weights = np.stack([smooth[rows + dr, cols + dc] for dr, dc in offsets], axis=1)
    weights = np.clip(weights - weights.min(axis=1, keepdims=True), 0.0, None) + 1e-6
    d_row = np.array([dr for dr, _ in offsets]) @ weights.T / weights.sum(axis=1)
    d_col = np.array([dc for _, dc in offsets]) @ weights.T / weights.sum(axis=1)
    return np.stack([cols + d_col, rows + d_row], axis=1)


def fit_spots(
    image: np.ndarray, centres: np.ndarray, calibration: BundleCalibration, sigma_px: float
) -> tuple[np.ndarray, np.ndarray, float, float]:
    """(centres used, amplitudes, constant, residual RMS) of image = sum_k a_k G(x - x_k) + b."""
    cx, cy = calibration.center_px
    radius = calibration.radius_px
    used = centres[np.hypot(centres[:, 0] - cx, centres[:, 1] - cy) < FIT_RADIUS * radius]
    reach = int(np.ceil(3.0 * sigma_px))
    grid_r, grid_c = np.mgrid[-reach : reach + 1, -reach : reach + 1]
    rows0 = np.rint(used[:, 1]).astype(int)[:, None] + grid_r.ravel()
    cols0 = np.rint(used[:, 0]).astype(int)[:, None] + grid_c.ravel()
    values = np.exp(-((cols0 - used[:, :1]) ** 2 + (rows0 - used[:, 1:]) ** 2) / (2.0 * sigma_px**2))
    pixel = rows0 * image.shape[1] + cols0
    rows, cols = np.indices(image.shape)
    fitted = (np.hypot(cols - cx, rows - cy) < (FIT_RADIUS - 0.03) * radius).ravel()
    index = np.full(image.size, -1)
    index[fitted] = np.arange(fitted.sum())
    keep = index[pixel.ravel()] >= 0
    core = np.repeat(np.arange(len(used)), pixel.shape[1])
    spots = scipy.sparse.csr_matrix(
        (values.ravel()[keep], (index[pixel.ravel()][keep], core[keep])), shape=(int(fitted.sum()), len(used))
    )
    design = scipy.sparse.hstack([spots, np.ones((spots.shape[0], 1))]).tocsr()
    observed = image.ravel()[fitted]
    solution = lsqr(design, observed, atol=1e-8, btol=1e-8, iter_lim=3000)[0]
    residual = float(np.sqrt(np.mean((observed - design @ solution) ** 2)))
    return used, solution[:-1], float(solution[-1]), residual


def transmission_spread(image: np.ndarray, calibration: BundleCalibration) -> dict[str, float]:
    """Per-core transmission spread (see the module docstring) and the fit's figures."""
    centres = core_centres(image.astype(np.float32), calibration)
    fits = [fit_spots(image, centres, calibration, f * calibration.core_spacing_px) for f in SPOT_SIGMAS_PER_PITCH]
    used, amplitudes, constant, residual = min(fits, key=lambda fit: fit[3])
    cx, cy = calibration.center_px
    measured = np.hypot(used[:, 0] - cx, used[:, 1] - cy) < MEASURE_RADIUS * calibration.radius_px
    neighbours = cKDTree(used).query_ball_point(used[measured], TREND_PITCHES * calibration.core_spacing_px)
    relative = amplitudes[measured] / np.array([np.median(amplitudes[n]) for n in neighbours])
    return {
        "cores": float(measured.sum()),
        "spread": float(1.4826 * np.median(np.abs(relative - np.median(relative)))),
        "between_cores_per_amplitude": constant / float(np.median(amplitudes)),
        "fit_rms_per_amplitude": residual / float(np.median(amplitudes)),
    }


def filtered_pattern(image: np.ndarray, background: np.ndarray, calibration: BundleCalibration) -> float:
    """The pattern after the engine's imaging pipeline, relative to the local mean (see the module docstring)."""
    pipeline = ImagingPipeline(calibration, background=background)
    processed = pipeline.process(image).astype(np.float32)
    inside = pipeline.mask.astype(np.float32)
    local_mean = cv2.GaussianBlur(processed * inside, (0, 0), 10.0) / np.maximum(
        cv2.GaussianBlur(inside, (0, 0), 10.0), 1e-6
    )
    core = cv2.erode(inside.astype(np.uint8), np.ones((41, 41), np.uint8)).astype(bool)
    return float((processed[core] / local_mean[core]).std())


def simulated_flat() -> tuple[np.ndarray, np.ndarray]:
    """The simulator's evenly lit bundle and darkfield, means of 32 frames in 16-bit counts (x64)."""
    config = load_config()
    camera = BundleCameraRenderer(config.active_probe, config.simulation, seed=config.simulation.seed)
    flat = TissueMap(ImagePhantom(np.full((1201, 1201), 0.8, np.float32), 0.5), seed=0)
    darkfield = np.mean([camera.render_darkfield() for _ in range(32)], axis=0)
    lit = np.mean([camera.render(flat, (0.0, 0.0), (0.0, 0.0), 0.0) for _ in range(32)], axis=0)
    return np.round(lit * 64.0).astype(np.uint16), np.round(darkfield * 64.0).astype(np.uint16)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=DEFAULT_DATA, help="folder of the real bundle images")
    args = parser.parse_args()
    images = []
    for name in REAL_IMAGES:
        image = tifffile.imread(args.data / name)
        calibration = calibrate_bundle(image)
        rows, cols = np.indices(image.shape)
        outside = np.hypot(cols - calibration.center_px[0], rows - calibration.center_px[1])
        black = np.full_like(image, int(np.median(image[outside > 1.05 * calibration.radius_px])))
        images.append((name, image, black, calibration))
    lit, darkfield = simulated_flat()
    images.append((f"simulator (set {TRANSMISSION_SPREAD})", lit, darkfield, calibrate_bundle(darkfield)))
    header = f"{'image':<26}{'pitch px':>9}{'cores':>7}{'per-core spread':>17}{'between/core':>14}{'fit rms':>9}"
    print(f"{header}{'after filter':>14}")
    for name, image, black, calibration in images:
        figures = transmission_spread(image.astype(np.float64) - black, calibration)
        after = filtered_pattern(image, black, calibration)
        print(
            f"{name:<26}{calibration.core_spacing_px:>9.2f}{figures['cores']:>7.0f}{figures['spread']:>17.3f}"
            f"{figures['between_cores_per_amplitude']:>14.2f}{figures['fit_rms_per_amplitude']:>9.3f}{after:>14.3f}"
        )


if __name__ == "__main__":
    main()
