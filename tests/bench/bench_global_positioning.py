"""Benchmark: the global (pose-graph) refinement against the keyframe chain alone, per texture, on one core.

Run from the repository root:
    python tests/bench/bench_global_positioning.py [--recordings DIR] [--textures grid,cells,...] [--runs N]
        [--side-by-side PNG]

Each texture is a simulated 1.1 mm spiral at 1 mm/s (120 fps; the built-in phantoms with tissue deformation on, the
corpus images in /tmp/corpus without, as the issue measured them), recorded into DIR/<texture> once and reused.
For each, the whole replay pipeline runs with and without global positioning and prints:

* accuracy against the simulator's truth: max and median error (um) and max error / path length, for the chain
  alone, for the live estimate with the incremental (windowed) solve, and for the refined positions (full solve);
* the seam metric (engine.mosaic_seams) over the keyframes' turn-to-turn overlaps, placed at the chain's own
  positions (its measurements integrated, no overlap constraint), at the live and at the refined positions, and the
  floor it sits on: the same metric over consecutive keyframes (noise, the bundle's fixed pattern and deformation,
  which no placement removes);
* speed: frames/s of the whole replay loop (imaging, registration, graph, live mosaic insertion and the final solve;
  fastest of --runs), and the live per-frame cost of registration plus the graph update (Mosaicker.add with the
  insertion deferred, as the live engine runs it), p50 / p95 / max in ms.

--side-by-side writes the keyframe mosaics of the first texture at the chain's and at the refined positions next to each
other (the README's picture).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

for _variable in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_variable, "1")

import cv2  # noqa: E402
import numpy as np  # noqa: E402
import tifffile  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # tests/: the recording helpers

from engine.bundle_calibration import calibrate_bundle  # noqa: E402
from engine.global_positioning import GlobalPositioningConfig, KeyframePositions  # noqa: E402
from engine.imaging import ImagingPipeline  # noqa: E402
from engine.mosaic_seams import overlapping_pairs, seam_figures  # noqa: E402
from engine.mosaicker import Mosaicker, MosaickerConfig  # noqa: E402
from engine.ports import Frame  # noqa: E402
from sim_recordings import drift_of_estimates, record_spiral  # noqa: E402

CORPUS = Path("/tmp/corpus")
TEXTURES = {  # name: (phantom, image um/px or None for a built-in, deformation)
    "grid": ("grid", None, True),
    "cells": ("cells", None, True),
    "fibres": ("fibres", None, True),
    "grass": (str(CORPUS / "grass.png"), 2.0, False),
    "gravel": (str(CORPUS / "gravel.png"), 2.0, False),
    "brick": (str(CORPUS / "brick.png"), 2.0, False),
    "ihc": (str(CORPUS / "ihc_gray.png"), 3.0, False),
    "retina": (str(CORPUS / "retina_green.png"), 2.0, False),
}


@dataclass
class Run:
    fps: float
    add_ms: np.ndarray
    mosaicker: Mosaicker
    accepted: np.ndarray
    live_um: np.ndarray


def record(folder: Path, name: str) -> Path:
    if (folder / "meta.json").is_file():
        return folder
    phantom, image_um_per_px, deformation = TEXTURES[name]
    tissue = {} if image_um_per_px is None else {"image_um_per_px": image_um_per_px}
    print(f"recording {name} into {folder} ...", flush=True)
    return record_spiral(folder, phantom=phantom, deformation=deformation, **tissue)


def replay_once(frames: list[np.ndarray], background: np.ndarray, meta: dict, refine: bool) -> Run:
    pipeline = ImagingPipeline(calibrate_bundle(background), background=background)
    config = MosaickerConfig(global_positioning=GlobalPositioningConfig(enabled=refine))
    mosaicker = Mosaicker(pipeline, float(meta["um_per_px"]), config)
    add_ms = np.empty(len(frames))
    accepted, live = [], []
    total_s = 0.0
    for seq, pixels in enumerate(frames):
        frame = Frame(seq=seq, t_acq_s=seq / float(meta["fps"]), pixels=pixels, um_per_px=float(meta["um_per_px"]))
        started = time.perf_counter()
        estimate = mosaicker.add(frame, defer_insert=True)
        registered = time.perf_counter()
        mosaicker.finish_insert()
        finished = time.perf_counter()
        add_ms[seq] = 1000.0 * (registered - started)
        total_s += finished - started
        if estimate.accepted:
            accepted.append(seq)
            live.append(estimate.position_um)
    started = time.perf_counter()
    mosaicker.refine()
    total_s += time.perf_counter() - started
    return Run(len(frames) / total_s, add_ms, mosaicker, np.array(accepted), np.array(live))


def figures(name: str, folder: Path, runs: int, side_by_side: Path | None) -> None:
    frames = list(tifffile.imread(folder / "frames.tif"))
    background = tifffile.imread(folder / "background.tif")
    meta = json.loads((folder / "meta.json").read_text())
    chain = max((replay_once(frames, background, meta, False) for _ in range(runs)), key=lambda r: r.fps)
    graph = max((replay_once(frames, background, meta, True) for _ in range(runs)), key=lambda r: r.fps)
    refined_by_seq = graph.mosaicker.refined_positions_um()
    refined = np.array([refined_by_seq[int(s)] for s in graph.accepted])
    rows = [
        ("chain", drift_of_estimates(folder, chain.accepted, chain.live_um), chain),
        ("live+window", drift_of_estimates(folder, graph.accepted, graph.live_um), graph),
        ("refined", drift_of_estimates(folder, graph.accepted, refined), graph),
    ]
    positioning = graph.mosaicker.global_positioning
    assert positioning is not None
    images = positioning.keyframe_images()
    mask = positioning.mask
    um_per_px = graph.mosaicker.um_per_px
    refined_keys = positioning.keyframe_positions_um(KeyframePositions.refined)
    live_keys = positioning.keyframe_positions_um(KeyframePositions.live)
    chain_keys = positioning.keyframe_positions_um(KeyframePositions.chain)
    pairs = overlapping_pairs(
        refined_keys, um_per_px, float(mask.shape[0]), positioning.config.chain_exclusion_keyframes
    )
    seams = {}
    if pairs:
        # The floor: consecutive keyframes, placed by one registration each, differ only by noise, the bundle's
        # fixed pattern and deformation; what the turn-to-turn pairs show above it is placement.
        neighbours = [(k, k + 1) for k in range(len(images) - 1)]
        seams = {
            "floor": seam_figures(images, mask, chain_keys, um_per_px, neighbours),
            "chain": seam_figures(images, mask, chain_keys, um_per_px, pairs),
            "live": seam_figures(images, mask, live_keys, um_per_px, pairs),
            "refined": seam_figures(images, mask, refined_keys, um_per_px, pairs),
        }
    print(
        f"\n{name}: {len(frames)} frames, {len(frames) - len(graph.accepted)} rejected, {len(images)} keyframes, "
        f"{positioning.overlap_constraints} overlap constraints"
    )
    for label, drift, run in rows:
        print(
            f"  {label:<12} max err {drift['max_error_um']:8.2f} um  median {drift['median_error_um']:7.2f} um  "
            f"drift {100 * drift['max_drift_fraction']:7.3f} %  replay {run.fps:6.0f} frames/s"
        )
    for label, run in (("chain", chain), ("graph", graph)):
        p50, p95 = np.percentile(run.add_ms, [50, 95])
        print(f"  live per-frame cost ({label}): p50 {p50:.3f} ms  p95 {p95:.3f} ms  max {run.add_ms.max():.2f} ms")
    for label, seam in seams.items():
        excess = seam.mean_abs_difference - seams["floor"].mean_abs_difference
        print(
            f"  seams ({label:<7}): mean |difference| {seam.mean_abs_difference:.4f} "
            f"({100 * seam.relative_difference:.2f} % of the level; {excess:+.4f} over the neighbours' floor) "
            f"over {seam.pairs} pairs, {seam.pixels} px"
        )
    if side_by_side is not None:
        write_side_by_side(side_by_side, graph.mosaicker, name)


def write_side_by_side(path: Path, mosaicker: Mosaicker, name: str) -> None:
    chain = mosaicker.keyframe_mosaic(KeyframePositions.chain)
    refined = mosaicker.keyframe_mosaic(KeyframePositions.refined)
    assert chain is not None and refined is not None
    bounds = [chain.bounds_um(), refined.bounds_um()]
    region = (
        min(b[0] for b in bounds if b),
        min(b[1] for b in bounds if b),
        max(b[2] for b in bounds if b),
        max(b[3] for b in bounds if b),
    )
    panels = [m.render(region, as_uint8=True)[0] for m in (chain, refined)]
    gap = np.full((panels[0].shape[0], 16), 255, np.uint8)
    image = np.hstack([panels[0], gap, panels[1]])
    for x, label in ((10, f"{name}: keyframe chain"), (panels[0].shape[1] + 26, f"{name}: pose graph")):
        cv2.putText(image, label, (x, 30), cv2.FONT_HERSHEY_SIMPLEX, 0.8, 255, 2, cv2.LINE_AA)
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), image)
    print(f"  side by side: {path}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--recordings", type=Path, help="folder of recordings (one sub-folder per texture)")
    parser.add_argument("--textures", default="grid,cells,fibres,grass,gravel,brick,ihc")
    parser.add_argument("--runs", type=int, default=1, help="replays of each kind; the fastest counts")
    parser.add_argument("--side-by-side", type=Path, help="PNG: live and refined mosaics of the first texture")
    args = parser.parse_args()
    cv2.setNumThreads(1)
    names = [n.strip() for n in args.textures.split(",") if n.strip()]
    unknown = [n for n in names if n not in TEXTURES]
    if unknown:
        parser.error(f"unknown textures {unknown}; known: {', '.join(TEXTURES)}")
    with tempfile.TemporaryDirectory() as scratch:
        root = args.recordings or Path(scratch)
        for index, name in enumerate(names):
            folder = record(root / name, name)
            figures(name, folder, args.runs, args.side_by_side if index == 0 else None)


if __name__ == "__main__":
    main()
