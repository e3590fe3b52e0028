"""How well a mosaic's frames agree where they overlap: the seam metric.

Where two frames placed in a mosaic overlap, both show the same tissue; if they were placed where they were really
taken the two images agree there up to noise, and every placement error shows as a difference (a seam, a doubled
edge). The metric is the mean absolute intensity difference between the overlapping frames, over the pixels both
cover, taken over pairs that are not chain neighbours (a spiral's turn against the turn before: where the keyframe
chain's accumulated error shows; consecutive keyframes agree whatever the chain's drift). The same pairs are
compared under two sets of positions (refined and live), so the figures differ only by the placement.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True, slots=True)
class SeamFigures:
    """Mean absolute difference in the overlaps (working-image units), as a fraction of the mean intensity there,
    and the number of pairs and overlap pixels it was taken over."""

    mean_abs_difference: float
    relative_difference: float
    pairs: int
    pixels: int


def overlapping_pairs(
    positions_um: np.ndarray, um_per_px: float, diameter_px: float, min_gap: int, min_overlap_fraction: float = 0.1
) -> list[tuple[int, int]]:
    """Pairs (i, j), j >= i + min_gap, whose frames (discs of diameter_px) overlap by at least min_overlap_fraction
    of a frame's width along the line between them."""
    positions = np.asarray(positions_um, dtype=float) / um_per_px
    limit = diameter_px * (1.0 - min_overlap_fraction)
    pairs: list[tuple[int, int]] = []
    for j in range(len(positions)):
        if j < min_gap:
            continue
        distances = np.linalg.norm(positions[: j - min_gap + 1] - positions[j], axis=1)
        pairs.extend((int(i), j) for i in np.flatnonzero(distances < limit))
    return pairs


def seam_figures(
    images: list[np.ndarray],
    mask: np.ndarray,
    positions_um: np.ndarray,
    um_per_px: float,
    pairs: list[tuple[int, int]],
    erode_px: int = 3,
) -> SeamFigures:
    """The seam metric of frames `images` (working frames, one bundle mask) placed at positions_um, over `pairs`.

    The later frame of each pair is resampled (bilinear) onto the earlier one's pixel grid at the placed offset;
    erode_px trims the bundle's rim, where vignetting and resampling differ from the interior.
    """
    if len(images) != len(positions_um):
        raise ValueError(f"{len(images)} images but {len(positions_um)} positions")
    if not pairs:
        raise ValueError("no overlapping pairs to measure seams on")
    kernel = np.ones((2 * erode_px + 1, 2 * erode_px + 1), np.uint8)
    inside = cv2.erode(mask.astype(np.uint8), kernel)
    rows, cols = mask.shape
    total_difference = total_level = 0.0
    pixels = 0
    positions = np.asarray(positions_um, dtype=float)
    for i, j in pairs:
        dx, dy = (positions[j] - positions[i]) / um_per_px
        # A point at pixel u of frame i is at u - d in frame j: dst(u) = src_j(u - d), a translation by +d.
        move = np.array([[1.0, 0.0, dx], [0.0, 1.0, dy]])
        moved = cv2.warpAffine(images[j], move, (cols, rows), flags=cv2.INTER_LINEAR)
        moved_inside = cv2.warpAffine(inside, move, (cols, rows), flags=cv2.INTER_NEAREST)
        both = cv2.bitwise_and(inside, moved_inside).astype(bool)
        count = int(np.count_nonzero(both))
        if count == 0:
            continue
        total_difference += float(np.abs(images[i][both] - moved[both]).sum())
        total_level += float(images[i][both].sum())
        pixels += count
    if pixels == 0:
        raise ValueError("the pairs given do not overlap at these positions")
    mean_abs = total_difference / pixels
    return SeamFigures(mean_abs, mean_abs / (total_level / pixels), len(pairs), pixels)
