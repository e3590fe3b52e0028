"""Benchmark: endoscan's whole mosaicking pipeline against PyFibreBundle's, on the same recorded frames, one core.

Run from the repository root: python tests/bench/bench_mosaicking.py [--recording DIR] [--warmup N] [--runs N]

The frames are a simulated open-loop scan (the paper's 1.1 mm spiral at 1000 um/s, 120 fps, cells phantom, tissue
deformation on), recorded once into a temporary folder, or into DIR and reused from there on later runs. Both
pipelines get the frames from memory and run on one thread, so on one core: cv2.setNumThreads(1), and one thread
for numpy's BLAS (set before numpy loads). Timed per frame, warm (the first N frames left out), is everything a frame
costs from raw pixels to mosaic. Each pipeline runs the whole scan several times, alternating with the other, and
the fastest run counts (as timeit does: other processes on a shared machine only ever slow a run down). A run is:

* endoscan: Mosaicker.add(Frame): ImagingPipeline (background, honeycomb filter, resize to 200 px, mask), keyframe
  registration with sub-pixel peak and rejection checks, each new keyframe's registration against the earlier turn
  it overlaps and the windowed pose-graph update, and dead-leaf insertion into the tiled mosaic; then the full
  pose-graph solve at the end (its time charged to the last frame). The positions compared are the refined ones.
* PyFibreBundle (the paper's method): PyBundle.process (background subtraction, Gaussian core removal with the
  paper's sigma, 1.4 px at 3 px core spacing, scaled to this bundle's spacing, which comes from endoscan's bundle
  calibration because pybundle.find_core_spacing fails under numpy 2; bundle located, masked and cropped from the
  darkfield) then Mosaic.add (resize to 200 px, template matching against the previous frame, integer shift
  summed into the position, dead-leaf insertion, EXPAND at the border). Note Mosaic's templateSize is a half-width:
  templateSize=75 correlates a 150 px template against the previous frame's central 200 px.

Both position tracks are compared with the simulator's ground truth (max error in um, and as a fraction of the path
length). PyFibreBundle's position is Mosaic.currentX / currentY, integer pixels of the resized frames, with x and y
swapped (currentX counts rows); the mapping and its signs are measured, not assumed, by a synthetic check that moves
a texture by known amounts along each axis (pybundle_axes).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tempfile
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

for _variable in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_variable, "1")

import cv2  # noqa: E402
import numpy as np  # noqa: E402
import pybundle  # noqa: E402
import tifffile  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # tests/: the recording helpers

from engine.bundle_calibration import calibrate_bundle  # noqa: E402
from engine.imaging import ImagingPipeline  # noqa: E402
from engine.mosaicker import Mosaicker  # noqa: E402
from engine.ports import Frame  # noqa: E402
from sim_recordings import drift_of_estimates, record_spiral  # noqa: E402

SPIRAL_DIAMETER_UM = 1100.0
SPEED_UM_S = 1000.0
PYBUNDLE_RESIZE_PX = 200
PYBUNDLE_TEMPLATE_HALF_PX = 75
PAPER_SIGMA_PER_SPACING = 1.4 / 3.0  # the paper's Gaussian, 1.4 px at about 3 px between cores


@dataclass(frozen=True)
class Track:
    """One pipeline's run: per-frame seconds, the frames it positioned and their positions (mosaic frame, um), the
    size of its mosaic's pixels, and the frames it rejected by reason (a pipeline that always positions: none)."""

    name: str
    um_per_px: float
    seconds: np.ndarray
    seqs: np.ndarray
    xy_um: np.ndarray
    rejected: dict[str, int] = field(default_factory=dict)

    def warm_fps(self, warmup: int) -> float:
        return (len(self.seconds) - warmup) / float(self.seconds[warmup:].sum())


def use_one_core() -> None:
    """OpenCV on one thread (numpy's BLAS is pinned to one by the environment, set when this module loads)."""
    cv2.setNumThreads(1)


def load_recording(folder: Path) -> tuple[list[np.ndarray], np.ndarray, dict]:
    frames = list(tifffile.imread(folder / "frames.tif"))
    return frames, tifffile.imread(folder / "background.tif"), json.loads((folder / "meta.json").read_text())


def run_endoscan(frames: list[np.ndarray], background: np.ndarray, um_per_camera_px: float, fps: float) -> Track:
    pipeline = ImagingPipeline(calibrate_bundle(background), background=background)
    mosaicker = Mosaicker(pipeline, um_per_camera_px)
    seconds = np.empty(len(frames))
    estimates = []
    for seq, pixels in enumerate(frames):
        frame = Frame(seq=seq, t_acq_s=seq / fps, pixels=pixels, um_per_px=um_per_camera_px)
        started = time.perf_counter()
        estimates.append(mosaicker.add(frame))
        seconds[seq] = time.perf_counter() - started
    # The full pose-graph solve at the end of the scan is part of the cost: it is charged to the last frame.
    started = time.perf_counter()
    mosaicker.refine()
    seconds[-1] += time.perf_counter() - started
    refined = mosaicker.refined_positions_um()
    accepted = [e for e in estimates if e.accepted]
    return Track(
        "endoscan",
        mosaicker.um_per_px,
        seconds,
        np.array([e.seq for e in accepted]),
        np.array([refined.get(e.seq, e.position_um) for e in accepted]),
        dict(Counter(str(e.reason.value) for e in estimates if not e.accepted and e.reason is not None)),
    )


def new_pybundle_mosaic(size_px: int) -> pybundle.Mosaic:
    return pybundle.Mosaic(
        size_px,
        resize=PYBUNDLE_RESIZE_PX,
        templateSize=PYBUNDLE_TEMPLATE_HALF_PX,
        blend=False,
        boundaryMethod=pybundle.Mosaic.EXPAND,
    )


def pybundle_axes() -> np.ndarray:
    """The 2 x 2 matrix taking a change of (currentX, currentY) to the probe's shift (x, y), in resized-frame px.

    A blurred random texture is shown as two 200 px frames, the second with the content moved by a known amount
    along x (columns), then along y (rows); the probe moves the opposite way. Mosaic's response to each gives one
    column of the inverse map.
    """
    rng = np.random.default_rng(0)
    side = PYBUNDLE_RESIZE_PX
    texture = cv2.GaussianBlur(rng.random((2 * side, 2 * side)).astype(np.float32), (0, 0), 2.0)
    content_moves = np.array([[7.0, 0.0], [0.0, 5.0]])  # (dx, dy) per column; unequal, so a swap shows
    responses = np.empty((2, 2))
    for column, (dx, dy) in enumerate(content_moves.T.astype(int)):
        mosaic = new_pybundle_mosaic(4 * side)
        first = texture[side // 2 : side // 2 + side, side // 2 : side // 2 + side]
        # Content at (column c, row r) of the first frame is at (c + dx, r + dy) in the second.
        second = texture[side // 2 - dy : side // 2 - dy + side, side // 2 - dx : side // 2 - dx + side]
        mosaic.add(first)
        before = (mosaic.currentX, mosaic.currentY)
        mosaic.add(second)
        responses[:, column] = (mosaic.currentX - before[0], mosaic.currentY - before[1])
    to_content = content_moves @ np.linalg.inv(responses)
    to_probe = -to_content
    if not np.allclose(np.abs(to_probe).sum(axis=0), 1.0) or not np.allclose(to_probe, np.round(to_probe)):
        raise RuntimeError(f"PyFibreBundle's position does not move one axis per axis: {to_probe.tolist()}")
    return np.round(to_probe) + 0.0  # + 0.0: no negative zeros in the printout


def run_pybundle(
    frames: list[np.ndarray],
    background: np.ndarray,
    core_spacing_px: float,
    um_per_camera_px: float,
    mosaic_um: float,
    to_probe: np.ndarray,
) -> Track:
    """PyFibreBundle's run; to_probe from pybundle_axes."""
    bundle = pybundle.PyBundle(
        coreMethod=pybundle.PyBundle.FILTER,
        filterSize=PAPER_SIGMA_PER_SPACING * core_spacing_px,
        backgroundImage=background,
        calibImage=background,
        autoLoc=True,
        crop=True,
        applyMask=True,
        outputType="float32",
    )
    bundle.calibrate()
    crop_px = bundle.process(frames[0]).shape[1]
    um_per_px = crop_px * um_per_camera_px / PYBUNDLE_RESIZE_PX
    mosaic = new_pybundle_mosaic(math.ceil(mosaic_um / um_per_px))
    seconds = np.empty(len(frames))
    current = np.empty((len(frames), 2))
    expanded = np.zeros(2)  # EXPAND at the top or left moves every position by the rows or columns added
    for seq, pixels in enumerate(frames):
        before = None if seq == 0 else np.array([mosaic.currentX, mosaic.currentY], dtype=float)
        started = time.perf_counter()
        mosaic.add(bundle.process(pixels))
        seconds[seq] = time.perf_counter() - started
        now = np.array([mosaic.currentX, mosaic.currentY], dtype=float)
        if before is not None:
            expanded += now - before - (mosaic.lastShift[1], mosaic.lastShift[0])
        current[seq] = now - expanded
    xy_um = (current - current[0]) @ to_probe.T * um_per_px
    return Track("PyFibreBundle", um_per_px, seconds, np.arange(len(frames)), xy_um)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--recording", type=Path, help="recording folder: reused if it holds one, else recorded into")
    parser.add_argument("--warmup", type=int, default=20, help="frames left out of the timing")
    parser.add_argument("--runs", type=int, default=3, help="runs of each pipeline; the fastest counts")
    args = parser.parse_args()

    use_one_core()
    with tempfile.TemporaryDirectory() as scratch:
        folder = args.recording or Path(scratch) / "recording"
        if not (folder / "meta.json").is_file():
            print(f"recording a {SPIRAL_DIAMETER_UM:.0f} um spiral at {SPEED_UM_S:.0f} um/s into {folder} ...")
            record_spiral(folder, diameter_um=SPIRAL_DIAMETER_UM, speed_um_s=SPEED_UM_S, phantom="cells")
        frames, background, meta = load_recording(folder)
        um_per_camera_px = float(meta["um_per_px"])
        spacing_px = calibrate_bundle(background).core_spacing_px
        to_probe = pybundle_axes()
        runs: tuple[list[Track], list[Track]] = ([], [])
        for _ in range(args.runs):
            runs[0].append(run_endoscan(frames, background, um_per_camera_px, float(meta["fps"])))
            runs[1].append(
                run_pybundle(
                    frames, background, spacing_px, um_per_camera_px, 2.0 * SPIRAL_DIAMETER_UM + 600.0, to_probe
                )
            )
        tracks = [max(pipeline_runs, key=lambda track: track.warm_fps(args.warmup)) for pipeline_runs in runs]
        drifts = [drift_of_estimates(folder, t.seqs, t.xy_um) for t in tracks]

    print(
        f"\n{len(frames)} frames of {frames[0].shape[1]} x {frames[0].shape[0]} px, {meta['phantom']} phantom, "
        f"{meta['pattern']} at {meta['speed_um_s']:.0f} um/s; one thread (cv2 threads "
        f"{cv2.getNumThreads()}); timing warm from frame {args.warmup}, fastest of {args.runs} runs"
    )
    print(f"PyFibreBundle: filterSize {PAPER_SIGMA_PER_SPACING * spacing_px:.2f} px (core spacing {spacing_px:.2f} px)")
    print(
        f"PyFibreBundle position, measured on a shifted texture: probe (x, y) = {to_probe.tolist()} "
        "(dcurrentX, dcurrentY)\n"
    )
    header = (
        f"{'pipeline':<15}{'frames/s':>10}{'ms/frame':>10}{'positioned':>12}{'um/px':>8}{'median err':>12}"
        f"{'max err':>9}{'max err':>9}{'% of path':>11}{'end err':>9}"
    )
    units = f"{'':<15}{'':>10}{'':>10}{'':>12}{'':>8}{'um (px)':>12}{'um':>9}{'px':>9}{'':>11}{'um':>9}"
    print(header)
    print(units)
    print("-" * len(header))
    for track, drift in zip(tracks, drifts):
        fps = track.warm_fps(args.warmup)
        median = f"{drift['median_error_um']:.2f} ({drift['median_error_um'] / track.um_per_px:.2f})"
        print(
            f"{track.name:<15}{fps:>10.0f}{1000.0 / fps:>10.3f}{len(track.seqs):>12d}{track.um_per_px:>8.3f}"
            f"{median:>12}{drift['max_error_um']:>9.2f}{drift['max_error_um'] / track.um_per_px:>9.2f}"
            f"{100.0 * drift['max_drift_fraction']:>11.3f}{drift['end_error_um']:>9.2f}"
        )
    ratio = tracks[0].warm_fps(args.warmup) / tracks[1].warm_fps(args.warmup)
    print(f"\nendoscan / PyFibreBundle: {ratio:.2f}x frames/s; true path {drifts[0]['path_length_um']:.0f} um")
    print("aims: endoscan >= 2x PyFibreBundle, >= 1000 frames/s whole pipeline on one core, sub-pixel accuracy")


if __name__ == "__main__":
    main()
