"""Benchmark of the per-frame hot path: registration of a frame pair and insertion of a frame into the mosaic.

Run from the repository root: python tests/bench/bench_registration.py [--frames N]

Single-threaded (cv2.setNumThreads(1)), as the engine runs it. Frames are 200 px working frames cut along an
Archimedean spiral (5 px between frames) from lens tissue seen through a real bundle (the honeycomb smoothed away),
with noise, so timings include realistic peak searches and cache behaviour over a growing mosaic.
"""

from __future__ import annotations

import argparse
import math
import statistics
import time
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
import tifffile

from engine.mosaic import InsertMode, Mosaic
from engine.registration import Registrar

# shared/ sits beside the repository checkout.
TISSUE_PAPER = Path(__file__).resolve().parents[3] / "shared" / "data" / "pyfibrebundle" / "tissue_paper.tif"
WORKING_PX = 200
UM_PER_PX = 1.2


def tissue_scene() -> np.ndarray:
    """Lens tissue at about working scale, mirrored into a seamless 1200 x 1200 px scene."""
    raw = tifffile.imread(TISSUE_PAPER).astype(np.float32) / 255.0
    smooth = cv2.GaussianBlur(raw, (0, 0), 3.0)[180:780, 220:820]
    patch = cv2.resize(smooth, (300, 300), interpolation=cv2.INTER_AREA)
    block = np.block([[patch, patch[:, ::-1]], [patch[::-1, :], patch[::-1, ::-1]]])
    return np.tile(block, (2, 2))


def spiral_positions(frames: int, step_px: float, pitch_px: float) -> np.ndarray:
    """Integer probe positions (x, y) along an Archimedean spiral r = pitch * theta / 2pi, step_px apart."""
    positions, theta = [], 0.0
    for _ in range(frames):
        radius = pitch_px * theta / (2 * math.pi)
        positions.append((round(radius * math.cos(theta)), round(radius * math.sin(theta))))
        theta += step_px / max(radius, step_px)
    return np.asarray(positions)


def scan_frames(scene: np.ndarray, positions: np.ndarray, mask: np.ndarray, rng: np.random.Generator) -> list:
    centre = scene.shape[0] // 2 - WORKING_PX // 2
    frames = []
    for x, y in positions:
        patch = scene[centre + y : centre + y + WORKING_PX, centre + x : centre + x + WORKING_PX]
        noisy = patch + rng.normal(0.0, 0.02, patch.shape).astype(np.float32)
        frames.append(np.where(mask, noisy, 0.0).astype(np.float32))
    return frames


def timed(calls: list[Callable[[], object]]) -> list[float]:
    durations = []
    for call in calls:
        start = time.perf_counter()
        call()
        durations.append((time.perf_counter() - start) * 1e3)
    return durations


def report(label: str, durations_ms: list[float]) -> None:
    ordered = sorted(durations_ms)
    p99 = ordered[min(len(ordered) - 1, int(0.99 * len(ordered)))]
    print(
        f"{label:<46} median {statistics.median(ordered):6.3f}  mean {statistics.fmean(ordered):6.3f}"
        f"  p99 {p99:6.3f} ms   ({len(ordered)} calls)"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=1500, help="frames along the spiral (default 1500)")
    args = parser.parse_args()
    cv2.setNumThreads(1)
    rng = np.random.default_rng(1)
    centre = (WORKING_PX - 1) / 2.0
    rows, cols = np.mgrid[:WORKING_PX, :WORKING_PX]
    mask = (cols - centre) ** 2 + (rows - centre) ** 2 <= (WORKING_PX / 2.0) ** 2
    positions = spiral_positions(args.frames, step_px=5.0, pitch_px=60.0)
    frames = scan_frames(tissue_scene(), positions, mask, rng)
    steps = np.diff(positions, axis=0).astype(float)
    predictions = [tuple(step + rng.normal(0.0, 1.0, 2)) for step in steps]
    pairs = list(zip(frames[:-1], frames[1:]))
    registrar = Registrar()
    registrar.register(*pairs[0], mask)  # the mask geometry is computed once, outside the timings

    print(f"{len(frames)} frames of {WORKING_PX} px, spiral to r = {np.abs(positions).max()} px, single-threaded")
    results = []
    with_prediction = timed(
        [lambda p=p, q=q: results.append(registrar.register(p[0], p[1], mask, q)) for p, q in zip(pairs, predictions)]
    )
    report("register, predicted shift (window +-12 px)", with_prediction)
    without_prediction = timed([lambda p=p: registrar.register(p[0], p[1], mask) for p in pairs])
    report("register, no prediction (whole frame)", without_prediction)
    report("check_frame (first frame of a scan)", timed([lambda f=f: registrar.check_frame(f, mask) for f in frames]))
    errors = [np.subtract(result.shift_px, step) for result, step in zip(results, steps) if result.accepted]
    print(
        f"  accepted {sum(r.accepted for r in results)}/{len(results)}; "
        f"shift error RMS {math.sqrt(np.mean(np.square(errors))):.3f} px (integer truth)"
    )
    for mode in InsertMode:
        for subpixel in (True, False):
            mosaic = Mosaic(UM_PER_PX, mode=mode, subpixel=subpixel)
            # A sub-pixel offset on every frame, as integrated positions have.
            centres = [((x + 0.37) * UM_PER_PX, (y - 0.21) * UM_PER_PX) for x, y in positions]
            durations = timed(
                [lambda f=f, c=c, mosaic=mosaic: mosaic.insert(f, mask, c) for f, c in zip(frames, centres)]
            )
            label = f"insert {mode.value}, {'sub-pixel' if subpixel else 'nearest pixel'}"
            report(label, durations)
            mib = mosaic.memory_bytes() / 2**20
            print(f"  {len(mosaic.tile_keys)} tiles, {mib:.1f} MiB, {mosaic.coverage_mm2:.2f} mm^2")
    mosaic = Mosaic(UM_PER_PX)
    position = np.zeros(2)

    def frame_step(previous: np.ndarray, current: np.ndarray, prediction: tuple[float, float]) -> None:
        nonlocal position
        result = registrar.register(previous, current, mask, prediction)
        if result.accepted:
            position = position + np.asarray(result.shift_px) * UM_PER_PX
        mosaic.insert(current, mask, tuple(position))

    combined = timed([lambda p=p, q=q: frame_step(p[0], p[1], q) for p, q in zip(pairs, predictions)])
    report("register (predicted) + insert dead_leaf", combined)
    print(f"  -> {1e3 / statistics.fmean(combined):.0f} frames/s for registration and mosaic alone")


if __name__ == "__main__":
    main()
