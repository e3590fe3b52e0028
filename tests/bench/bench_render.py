"""Benchmark: raw frames of the simulated endomicroscope for the default probe, on one core.

Run from the repository root: python tests/bench/bench_render.py [--frames 600] [--phantom cells]

Prints the start-up cost (phantom, renderer, first frame), then renders a probe sweeping a spiral at scan speed
(each frame smeared over its exposure path) and reports frames/s, ms per frame (mean, median, 99th percentile,
tile rendering included, as the instrument sees it), the fraction of one core a stream at the probe's frame rate
uses, and the same for frames whose tissue tiles are already cached (the steady-state renderer cost).
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # before numpy loads: a one-core figure for the tile textures
os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import math  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from drivers.sim.camera_render import BundleCameraRenderer  # noqa: E402
from drivers.sim.tissue import make_phantom  # noqa: E402
from engine.config import load_config  # noqa: E402

SPIRAL_PITCH_UM = 150.0
SCAN_SPEED_UM_S = 2000.0


def spiral_positions_um(frames: int, fps: float, exposure_s: float) -> list[tuple[np.ndarray, np.ndarray]]:
    """(start, end) of each frame's exposure along an Archimedean spiral at constant tangential speed."""
    def at(t_s: float) -> np.ndarray:
        # Arc length of r = b theta is about b theta^2 / 2 for theta >> 1; invert for constant speed.
        b = SPIRAL_PITCH_UM / (2.0 * math.pi)
        theta = math.sqrt(2.0 * (SCAN_SPEED_UM_S * t_s + 2000.0) / b)
        return np.array([b * theta * math.cos(theta), b * theta * math.sin(theta)])
    return [(at((k + 1) / fps - exposure_s), at((k + 1) / fps)) for k in range(frames)]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=600)
    parser.add_argument("--phantom", default="cells")
    args = parser.parse_args()
    cv2.setNumThreads(1)
    config = load_config()
    probe, sim = config.active_probe, config.simulation
    phi_rad = math.radians(sim.phi_deg)
    path = spiral_positions_um(args.frames, probe.fps, sim.exposure_s)

    t0 = time.perf_counter()
    tissue = make_phantom(args.phantom, seed=sim.seed)
    t1 = time.perf_counter()
    renderer = BundleCameraRenderer(probe, sim, seed=sim.seed + 1)
    t2 = time.perf_counter()
    renderer.render(tissue, tuple(path[0][0]), tuple(path[0][1]), phi_rad)
    t3 = time.perf_counter()
    print(f"probe {probe.label}: {probe.camera_px} x {probe.camera_px} px, {renderer.optics.cores} cores, "
          f"{probe.fps:g} fps; phantom {args.phantom}")
    print(f"start-up: phantom {1e3 * (t1 - t0):.1f} ms, renderer {1e3 * (t2 - t1):.1f} ms, "
          f"first frame {1e3 * (t3 - t2):.1f} ms, total {1e3 * (t3 - t0):.1f} ms")

    def timed_pass() -> np.ndarray:
        times = np.empty(args.frames)
        for k, (start, end) in enumerate(path):
            t = time.perf_counter()
            renderer.render(tissue, tuple(start), tuple(end), phi_rad)
            times[k] = time.perf_counter() - t
        return times * 1e3

    first = timed_pass()
    tiles = tissue.cached_tiles
    cached = timed_pass()
    for label, times_ms in (("scanning (tiles rendered on demand)", first), ("tiles cached", cached)):
        mean_ms = float(times_ms.mean())
        print(f"{label}: {args.frames} frames, {1e3 / mean_ms:.0f} frames/s, {mean_ms:.2f} ms/frame "
              f"(median {np.median(times_ms):.2f}, p99 {np.percentile(times_ms, 99):.2f}, max {times_ms.max():.1f}); "
              f"a {probe.fps:g} fps stream uses {mean_ms * probe.fps / 10:.0f} % of one core")
    print(f"tiles touched: {tiles} ({tiles * tissue.tile_px**2 / 2**20:.0f} MiB), "
          f"path {np.hypot(*(path[-1][1] - path[0][0])):.0f} um from start")
    for name in ("grid", "fibres", "cells"):
        fresh = make_phantom(name, seed=sim.seed)
        t = time.perf_counter()
        fresh.patch_px(0, 0, 4 * fresh.tile_px, 2 * fresh.tile_px)
        print(f"tile rendering, {name}: {1e3 * (time.perf_counter() - t) / 8:.1f} ms per {fresh.tile_px} px tile")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
