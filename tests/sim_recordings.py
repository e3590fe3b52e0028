"""Helpers for tests that mosaic simulated recordings and compare the result with the simulator's ground truth.

Also the measurement of a grid phantom's mosaic (line and square widths, as the paper measured its mosaics) and the
corruption of a recording with the bad frames a real camera delivers.
"""

from __future__ import annotations

import csv
import json
import math
import shutil
import xml.etree.ElementTree as ElementTree
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import tifffile

from endoscan.configuration import EndoscanConfig, load_config, parse_config
from endoscan.sim_recording import read_truth, record_open_loop
from engine.trajectory import build_trajectory, check_workspace, parse_plan


def sim_config(phantom: str = "cells", seed: int = 3, deformation: bool = True, **tissue: float) -> EndoscanConfig:
    data = load_config().model_dump(mode="json")
    data["simulation"]["seed"] = seed
    data["simulation"]["tissue"].update({"phantom": phantom, "deformation": deformation, **tissue})
    return parse_config(data, source="test")


def record_spiral(out_dir: Path, diameter_um: float = 1100.0, speed_um_s: float = 1000.0, **config_kwargs) -> Path:
    config = sim_config(**config_kwargs)
    trajectory = build_trajectory(
        parse_plan({"pattern": "spiral", "diameter_um": diameter_um, "speed_um_s": speed_um_s}), config
    )
    check_workspace(trajectory, config.workspace)
    record_open_loop(config, trajectory, out_dir)
    return out_dir


def read_positions(path: Path) -> dict[str, np.ndarray]:
    with open(path, newline="") as file:
        rows = list(csv.DictReader(file))
    return {
        "seq": np.array([int(r["seq"]) for r in rows]),
        "xy_um": np.array([[float(r["x_um"]), float(r["y_um"])] for r in rows]),
        "accepted": np.array([r["accepted"] == "1" for r in rows]),
        "reason": np.array([r["reason"] for r in rows]),
    }


def image_to_drive(xy_image_um: np.ndarray, phi_deg: float) -> np.ndarray:
    """The paper's image-to-drive rotation R(phi) = [[cos, sin], [-sin, cos]] applied to (N, 2) positions."""
    phi = math.radians(phi_deg)
    rotation = np.array([[math.cos(phi), math.sin(phi)], [-math.sin(phi), math.cos(phi)]])
    return xy_image_um @ rotation.T


def drift_against_truth(recording: Path, positions_csv: Path) -> dict[str, float]:
    """Position error of a replay's accepted estimates (positions.csv) against ground truth; see drift_of_estimates."""
    estimates = read_positions(positions_csv)
    accepted = estimates["accepted"]
    return drift_of_estimates(recording, estimates["seq"][accepted], estimates["xy_um"][accepted])


def drift_of_estimates(recording: Path, seqs: np.ndarray, xy_image_um: np.ndarray) -> dict[str, float]:
    """Position error of estimates (mosaic frame, um) against ground truth (drive frame), both from the first one.

    max_drift_fraction is the largest error over the length of the true path through the same frames.
    """
    meta = json.loads((recording / "meta.json").read_text())
    truth_seq, truth_um = read_truth(recording / "truth.csv")
    truth_by_seq = dict(zip(truth_seq.tolist(), truth_um))
    est_drive = image_to_drive(np.asarray(xy_image_um, dtype=float), meta["phi_deg"])
    true = np.array([truth_by_seq[int(s)] for s in seqs])
    error = (est_drive - est_drive[0]) - (true - true[0])
    path_length_um = float(np.sum(np.linalg.norm(np.diff(true, axis=0), axis=1)))
    error_um = np.linalg.norm(error, axis=1)
    return {
        "path_length_um": path_length_um,
        "max_error_um": float(error_um.max()),
        "median_error_um": float(np.median(error_um)),
        "end_error_um": float(error_um[-1]),
        "max_drift_fraction": float(error_um.max() / path_length_um),
    }


# ---------------------------------------------------------------------------------------------- grid widths


@dataclass(frozen=True)
class GridWidths:
    """Complete dark (line) and bright (square) runs across a grid mosaic, um."""

    lines_um: np.ndarray
    squares_um: np.ndarray

    @property
    def line_um(self) -> float:
        return float(np.median(self.lines_um))

    @property
    def square_um(self) -> float:
        return float(np.median(self.squares_um))


def read_ome_mosaic(path: Path) -> tuple[np.ndarray, float]:
    """An exported mosaic (float32, 0 where empty) and its pixel size in um, from the file's OME metadata."""
    with tifffile.TiffFile(path) as tif:
        image = tif.pages[0].asarray()
        pixels = ElementTree.fromstring(tif.ome_metadata).find(".//{*}Pixels")
    if pixels is None:
        raise ValueError(f"{path}: no OME Pixels element")
    size_x, size_y = float(pixels.get("PhysicalSizeX")), float(pixels.get("PhysicalSizeY"))
    if not math.isclose(size_x, size_y, rel_tol=1e-9):
        raise ValueError(f"{path}: non-square pixels {size_x} x {size_y} um")
    return image.astype(np.float32), size_x


def grid_widths(
    image: np.ndarray,
    um_per_px: float,
    phi_deg: float,
    band_px: int = 16,
    smooth_px: float = 2.0,
    edge_margin_px: int = 4,
) -> GridWidths:
    """Widths of a grid's lines and squares measured on its mosaic, along the tissue's axes.

    The grid is aligned with the tissue (drive) axes and the mosaic is rotated by phi from them, so the mosaic is
    first rotated back (drive = R(phi) image). Profiles across the vertical lines are then taken along rows, and
    across the horizontal lines along columns; only through the squares (rows that cross a horizontal line, or its
    soft edge, see no square), which the perpendicular mean profile finds. Each profile is averaged over a band of
    band_px rows (along the lines, so edges stay sharp and the paper texture averages out) and smoothed by smooth_px
    along its length (symmetric, so a crossing at mid-level does not move). The threshold is the midpoint between
    the dark and bright levels. Every run of dark (a line) or bright (a square) between two crossings, with data all
    along it, is one measurement; edges are located to a fraction of a pixel by linear interpolation.
    """
    tissue, valid = _rotated_to_tissue(image, phi_deg)
    lines: list[float] = []
    squares: list[float] = []
    for values, inside in ((tissue, valid), (tissue.T, valid.T)):
        through_squares = _rows_through_squares(values, inside, edge_margin_px)
        profiles = []
        for start in range(0, values.shape[0] - band_px + 1, band_px):
            if not through_squares[start : start + band_px].all():
                continue
            profile = values[start : start + band_px].mean(axis=0, dtype=np.float32)
            profile = cv2.GaussianBlur(profile[None, :], (0, 0), smooth_px)[0]
            profiles.append((profile, inside[start : start + band_px].all(axis=0)))
        if not profiles:
            continue
        threshold = _midpoint_threshold(np.concatenate([p[ok] for p, ok in profiles]))
        for profile, ok in profiles:
            for bright, length_px in _complete_runs(profile, ok, threshold):
                (squares if bright else lines).append(length_px * um_per_px)
    return GridWidths(np.asarray(lines), np.asarray(squares))


def _rows_through_squares(values: np.ndarray, inside: np.ndarray, margin_px: int, min_px: int = 32) -> np.ndarray:
    """Rows whose mean (over their data) is on the bright side, at least margin_px from a row that is not."""
    counts = inside.sum(axis=1)
    sums = np.where(inside, values, 0.0).sum(axis=1)
    enough = counts >= min_px
    means = np.where(enough, sums / np.maximum(counts, 1), np.nan)
    bright = enough & (means > _midpoint_threshold(means[enough]))
    keep = cv2.erode(
        bright.astype(np.uint8)[:, None],
        np.ones((2 * margin_px + 1, 1), np.uint8),
        borderType=cv2.BORDER_CONSTANT,
        borderValue=0,
    )
    return keep[:, 0].astype(bool)


def _rotated_to_tissue(image: np.ndarray, phi_deg: float) -> tuple[np.ndarray, np.ndarray]:
    """The mosaic resampled on drive-frame axes about its centre, and where it holds data (eroded off the rim)."""
    has_data = np.isfinite(image) & (image != 0)
    phi = math.radians(phi_deg)
    # Output pixel d (drive axes) samples the mosaic at R(phi)^T d, both about the image centre.
    to_image = np.array([[math.cos(phi), -math.sin(phi)], [math.sin(phi), math.cos(phi)]])
    rows, cols = image.shape
    centre = np.array([(cols - 1) / 2.0, (rows - 1) / 2.0])
    warp = np.hstack([to_image, (centre - to_image @ centre)[:, None]])
    flags = cv2.WARP_INVERSE_MAP
    values = cv2.warpAffine(
        np.where(has_data, image, 0).astype(np.float32), warp, (cols, rows), flags=flags | cv2.INTER_LINEAR
    )
    inside = cv2.warpAffine(has_data.astype(np.uint8), warp, (cols, rows), flags=flags | cv2.INTER_NEAREST)
    inside = cv2.erode(inside, np.ones((5, 5), np.uint8), borderType=cv2.BORDER_CONSTANT, borderValue=0)
    return values, inside.astype(bool)


def _midpoint_threshold(values: np.ndarray, tolerance: float = 1e-6) -> float:
    threshold = float(values.mean())
    for _ in range(100):
        dark, bright = values[values <= threshold], values[values > threshold]
        updated = 0.5 * (float(dark.mean()) + float(bright.mean()))
        if abs(updated - threshold) <= tolerance * max(1.0, abs(threshold)):
            return updated
        threshold = updated
    return threshold


def _complete_runs(profile: np.ndarray, ok: np.ndarray, threshold: float) -> Iterable[tuple[bool, float]]:
    """(bright, length_px) of every run that starts and ends at a threshold crossing with data all along it."""
    above = profile > threshold
    crossings = np.flatnonzero(above[1:] != above[:-1])  # between sample i and i + 1
    positions = crossings + (threshold - profile[crossings]) / (profile[crossings + 1] - profile[crossings])
    for k in range(len(crossings) - 1):
        first, last = crossings[k], crossings[k + 1]
        if ok[first : last + 2].all():
            yield bool(above[first + 1]), float(positions[k + 1] - positions[k])


# ------------------------------------------------------------------------------------------ corrupted frames


def write_corrupted_copy(
    recording: Path,
    out_dir: Path,
    blank: Iterable[int] = (),
    saturated: Iterable[int] = (),
    displaced: Mapping[int, int] | None = None,
) -> Path:
    """A copy of a recording with bad frames put in: what a real camera and probe deliver now and then.

    blank: frames replaced by the recording's darkfield (no excitation reaching the tissue: only the bundle glows).
    saturated: frames at the camera's full scale (a reflection, a gain glitch).
    displaced: frame k -> frame j: frame k replaced by the recorded frame j (tissue far from where the probe is).
    The truth, background and meta travel with it unchanged.
    """
    out_dir.mkdir(parents=True, exist_ok=True)
    for name in ("background.tif", "truth.csv", "meta.json"):
        shutil.copyfile(recording / name, out_dir / name)
    frames = tifffile.imread(recording / "frames.tif")
    background = tifffile.imread(recording / "background.tif")
    corrupted = frames.copy()
    for seq in blank:
        corrupted[seq] = background
    for seq in saturated:
        corrupted[seq] = np.iinfo(frames.dtype).max
    for seq, source in (displaced or {}).items():
        corrupted[seq] = frames[source]
    with tifffile.TiffWriter(out_dir / "frames.tif", bigtiff=True) as tif:
        for pixels in corrupted:
            tif.write(pixels, contiguous=True, photometric="minisblack")
    return out_dir
