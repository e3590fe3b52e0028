"""Benchmark: raw frames of the simulated endomicroscope for the default probe, on one core.

Run from the repository root: python tests/bench/bench_render.py [--frames 600] [--phantom cells]

Prints the start-up cost (phantom, renderer, first frame), then renders a probe sweeping a spiral at scan speed
(each frame smeared over its exposure path) three times: on a fresh map whose tiles are made on demand, when a frame
first needs them; on a fresh map that makes tiles ahead of the probe in a background thread, as the live
instrument's does, with frames paced at the probe's frame rate as the camera asks for them; and over tiles already
cached (the steady-state renderer cost). For each: ms per frame of the caller's thread, wall clock (mean, median,
99th percentile, max: what the instrument waits) and CPU time (mean, median: what it costs), and the fraction of one
core a stream at the probe's frame rate takes (from the mean CPU time; the wall clock also counts time the thread
waits for a core the machine's other work holds), and the same for the whole process, the tile thread's work
included. Last, the cost of making one tile of each phantom.
Like the simulated instrument's process, it runs OpenCV on one thread and freezes the start-up objects out of the
garbage collector's reach.
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # before numpy loads: a one-core figure for the tile textures
os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import gc  # noqa: E402
import math  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from drivers.sim.camera_render import BundleCameraRenderer  # noqa: E402
from drivers.sim.tissue import TissueMap, make_phantom  # noqa: E402
from endoscan.configuration import load_config  # noqa: E402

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
    print(
        f"probe {probe.label}: {probe.camera_px} x {probe.camera_px} px, {renderer.optics.cores} cores, "
        f"{probe.fps:g} fps; phantom {args.phantom}"
    )
    print(
        f"start-up: phantom {1e3 * (t1 - t0):.1f} ms, renderer {1e3 * (t2 - t1):.1f} ms, "
        f"first frame {1e3 * (t3 - t2):.1f} ms, total {1e3 * (t3 - t0):.1f} ms"
    )

    gc.freeze()

    def timed_pass(tissue_map: TissueMap, paced: bool) -> tuple[np.ndarray, np.ndarray, float]:
        """Wall-clock and CPU ms of each frame, and the CPU ms per frame of the whole process (the tile thread's
        included); paced: one frame per frame period, as the camera asks for them."""
        wall_ms, cpu_ms = np.empty(args.frames), np.empty(args.frames)
        process_s = time.process_time()
        next_s = time.perf_counter()
        for k, (start, end) in enumerate(path):
            if paced:
                next_s += 1.0 / probe.fps
                time.sleep(max(0.0, next_s - time.perf_counter()))
            t, c = time.perf_counter(), time.thread_time()
            renderer.render(tissue_map, tuple(start), tuple(end), phi_rad)
            cpu_ms[k], wall_ms[k] = 1e3 * (time.thread_time() - c), 1e3 * (time.perf_counter() - t)
        return wall_ms, cpu_ms, 1e3 * (time.process_time() - process_s) / args.frames

    on_demand = timed_pass(tissue, paced=False)
    tiles = tissue.cached_tiles
    ahead = make_phantom(args.phantom, seed=sim.seed)
    ahead.render_in_background()
    # The instrument starts with the tissue under the probe made (its start-up prefetch): so does this pass.
    ahead.patch_px(
        *(np.floor(path[0][0] / ahead.um_per_px).astype(int) - ahead.tile_px // 2), ahead.tile_px, ahead.tile_px
    )
    in_background = timed_pass(ahead, paced=True)
    cached = timed_pass(tissue, paced=False)
    for label, (wall_ms, cpu_ms, process_ms) in (
        ("tiles made on demand", on_demand),
        ("tiles made ahead, paced", in_background),
        ("tiles cached", cached),
    ):
        cpu_mean_ms = float(cpu_ms.mean())
        print(
            f"{label}: {args.frames} frames, wall {wall_ms.mean():.2f} ms/frame (median {np.median(wall_ms):.2f}, "
            f"p99 {np.percentile(wall_ms, 99):.2f}, max {wall_ms.max():.1f}), CPU {cpu_mean_ms:.2f} ms/frame "
            f"(median {np.median(cpu_ms):.2f}); a {probe.fps:g} fps stream uses {cpu_mean_ms * probe.fps / 10:.0f} % "
            f"of one core (wall: {wall_ms.mean() * probe.fps / 10:.0f} %, whole process with any tile thread: "
            f"{process_ms * probe.fps / 10:.0f} %)"
        )
    print(
        f"tiles touched: {tiles} ({tiles * tissue.tile_px**2 / 2**20:.0f} MiB) on demand, {ahead.cached_tiles} "
        f"made ahead; path {np.hypot(*(path[-1][1] - path[0][0])):.0f} um from start"
    )
    for name in ("grid", "fibres", "cells"):
        fresh = make_phantom(name, seed=sim.seed)
        t = time.perf_counter()
        fresh.patch_px(0, 0, 4 * fresh.tile_px, 2 * fresh.tile_px)
        print(f"tile rendering, {name}: {1e3 * (time.perf_counter() - t) / 8:.1f} ms per {fresh.tile_px} px tile")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
