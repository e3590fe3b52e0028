"""Benchmark: ImagingPipeline.process() on one core, against the straightforward ways of doing the same job.

Run from the repository root: python tests/bench/bench_imaging.py [--frames 3000]

Frames: a 640 x 640 uint8 frame with a 600 px bundle (FujikuraHD1.tif resized so: about 3.4 px core spacing, the
simulated camera's geometry) and the real 1280 x 960 tissue_paper.tif with its background. For each, prints the
pipeline's ms/frame (median of 5 runs) and, for comparison, a full-resolution uint8 Gaussian + INTER_AREA resize
(the same filter without the pyramid) and PyFibreBundle's crop_filter_mask (float64 Gaussian on the whole frame).
The instrument's budget is 1 ms per frame for imaging, registration and mosaic together.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
import tifffile

REPO_ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO_ROOT))

from engine.bundle_calibration import BundleCalibration, calibrate_bundle  # noqa: E402
from engine.imaging import ImagingPipeline  # noqa: E402

DATA = REPO_ROOT.parent / "shared" / "data" / "pyfibrebundle"
SIM_CAMERA_PX = 640
SIM_BUNDLE_PX = 600
WORKING_PX = 200


def ms_per_call(call: Callable[[], object], frames: int) -> float:
    call()
    runs = []
    for _ in range(5):
        start = time.perf_counter()
        for _ in range(frames):
            call()
        runs.append((time.perf_counter() - start) / frames * 1e3)
    return statistics.median(runs)


def sim_geometry_frame() -> np.ndarray:
    """FujikuraHD1 scaled so its bundle spans 600 px, centred in a 640 x 640 frame."""
    flat = tifffile.imread(DATA / "FujikuraHD1.tif")
    calibration = calibrate_bundle(flat)
    scale = SIM_BUNDLE_PX / calibration.diameter_px
    cx, cy = calibration.center_px
    half = SIM_CAMERA_PX / 2.0
    warp = np.array([[scale, 0.0, half - 0.5 - scale * cx], [0.0, scale, half - 0.5 - scale * cy]])
    return cv2.warpAffine(flat, warp, (SIM_CAMERA_PX, SIM_CAMERA_PX), flags=cv2.INTER_AREA)


def full_resolution_gaussian(calibration: BundleCalibration, sigma_px: float) -> Callable[[np.ndarray], np.ndarray]:
    """The same honeycomb filter applied to every camera pixel of the crop, then INTER_AREA to working size."""
    radius = int(np.ceil(calibration.radius_px))
    x, y = (int(round(v)) for v in calibration.center_px)
    ksize = 2 * int(np.ceil(3 * sigma_px)) + 1

    def process(frame: np.ndarray) -> np.ndarray:
        crop = frame[max(y - radius, 0) : y + radius, max(x - radius, 0) : x + radius]
        blurred = cv2.GaussianBlur(crop, (ksize, ksize), sigma_px)
        return cv2.resize(blurred, (WORKING_PX, WORKING_PX), interpolation=cv2.INTER_AREA).astype(np.float32)

    return process


def pybundle_crop_filter_mask(calibration: BundleCalibration, sigma_px: float) -> Callable[[np.ndarray], np.ndarray]:
    import pybundle

    location = (round(calibration.center_px[0]), round(calibration.center_px[1]), round(calibration.radius_px))
    mask = pybundle.get_mask(np.zeros(calibration.image_shape), location)
    return lambda frame: pybundle.crop_filter_mask(frame, location, mask, sigma_px, resize=WORKING_PX)


def report(name: str, frame: np.ndarray, background: np.ndarray | None, frames: int) -> None:
    calibration = calibrate_bundle(background if background is not None else frame)
    pipeline = ImagingPipeline(calibration, background=background, working_px=WORKING_PX)
    print(
        f"{name}: {frame.shape[1]} x {frame.shape[0]} {frame.dtype}, bundle {calibration.diameter_px:.0f} px, "
        f"core spacing {calibration.core_spacing_px:.2f} px, sigma {pipeline.core_sigma_px:.2f} px, "
        f"{pipeline.camera_px_per_working_px:.2f} camera px per working px"
    )
    ours = ms_per_call(lambda: pipeline.process(frame), frames)
    print(f"  ImagingPipeline.process          {ours:7.3f} ms/frame  ({1e3 / ours:6.0f} frames/s)")
    plain = full_resolution_gaussian(calibration, pipeline.core_sigma_px)
    print(f"  full-res uint8 Gaussian + resize {ms_per_call(lambda: plain(frame), frames):7.3f} ms/frame")
    try:
        reference = pybundle_crop_filter_mask(calibration, pipeline.core_sigma_px)
    except ImportError:
        print("  pybundle.crop_filter_mask        (pyfibrebundle not installed)")
    else:
        theirs = ms_per_call(lambda: reference(frame), max(frames // 20, 10))
        print(f"  pybundle.crop_filter_mask        {theirs:7.3f} ms/frame")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=3000, help="frames per timing run (default 3000)")
    args = parser.parse_args()
    cv2.setNumThreads(1)
    print(f"OpenCV {cv2.__version__}, {cv2.getNumThreads()} thread")
    report("simulated-camera geometry", sim_geometry_frame(), None, args.frames)
    tissue = tifffile.imread(DATA / "tissue_paper.tif")
    report("real frame", tissue, tifffile.imread(DATA / "tissue_paper_back.tif"), max(args.frames // 4, 10))


if __name__ == "__main__":
    main()
