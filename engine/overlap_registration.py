"""Registration of a keyframe against earlier keyframes that overlap it but are not its chain neighbours.

A spiral's turn overlaps the turn before it by about a third of the field of view; a raster's line overlaps the line
before it. Those pairs are far apart in the keyframe chain, so their shift measured directly is what ties the scan
together globally (engine.pose_graph). Their frames are one pitch apart (133 px of a 200 px frame on the default
spiral), far beyond the reach of the keyframe registration's central template: here the template is cut from the
newer frame where the two frames overlap (the lens between the two bundle circles, as large a rectangle as fits with
the search margin inside both bundles) and looked for in the older frame within search_radius_px of where the
current estimates put it. A static fixed pattern of the bundle cannot produce such a peak: it would sit a whole
pitch away, outside the window.

Uncertainty: the covariance of a shift measured by correlating a template T with noise is about
sigma_n^2 * inverse(sum over T of grad T grad T^T) (the structure tensor is the curvature of the correlation peak:
the peak's sharpness in each direction, and a ridge along a straight edge comes out uncertain along it), with the
noise-to-signal ratio from the NCC peak q: sigma_n^2 / var(T) = 1 / q^2 - 1. A floor (floor_px, in quadrature)
stands for what the model leaves out (interpolation, the sub-pixel fit's bias, deformation).

Candidates come from a spatial index (a uniform grid of cells over the keyframes' current estimated positions) so a
query costs the same however long the scan.
"""

from __future__ import annotations

import math
from collections import defaultdict
from dataclasses import dataclass

import cv2
import numpy as np

from engine.registration import locate_template

_MAX_QUALITY = 0.999
"""NCC peaks are clamped to this before the noise-to-signal ratio (a perfect peak would mean no noise at all)."""


def shift_covariance_px2(template: np.ndarray, quality: float, floor_px: float) -> np.ndarray:
    """2 x 2 covariance (px^2) of a shift measured with `template` at NCC peak `quality`; see the module docstring."""
    values = np.ascontiguousarray(template, dtype=np.float32)
    # Central differences (the Sobel filter's smoothing across is harmless: the tensor is a sum over the template).
    gx = cv2.Sobel(values, cv2.CV_32F, 1, 0, ksize=3, scale=0.125).ravel()
    gy = cv2.Sobel(values, cv2.CV_32F, 0, 1, ksize=3, scale=0.125).ravel()
    sxx, sxy, syy = float(np.dot(gx, gx)), float(np.dot(gx, gy)), float(np.dot(gy, gy))
    _, std = cv2.meanStdDev(values)
    q = min(max(quality, 1e-3), _MAX_QUALITY)
    noise_variance = float(std[0, 0]) ** 2 * (1.0 / (q * q) - 1.0)
    # A tensor that is (nearly) singular, a featureless direction, is regularised to a millionth of its trace.
    epsilon = max(sxx + syy, 1e-12) * 1e-6
    sxx, syy = sxx + epsilon, syy + epsilon
    det = sxx * syy - sxy * sxy
    inverse = np.array([[syy, -sxy], [-sxy, sxx]]) / det
    return noise_variance * inverse + np.eye(2) * floor_px**2


@dataclass(frozen=True, slots=True)
class OverlapMeasurement:
    """Measured displacement (px, probe from older to newer frame), its covariance (px^2), NCC and template area."""

    offset_px: tuple[float, float]
    covariance_px2: np.ndarray
    quality: float
    template_area_px: int


class KeyframeIndex:
    """Keyframe nodes bucketed by their estimated position in square cells of cell_um (a uniform grid)."""

    def __init__(self, cell_um: float) -> None:
        if not (math.isfinite(cell_um) and cell_um > 0):
            raise ValueError(f"cell_um must be a positive number, got {cell_um!r}")
        self.cell_um = float(cell_um)
        self._cells: dict[tuple[int, int], set[int]] = defaultdict(set)
        self._cell_of: dict[int, tuple[int, int]] = {}

    def _cell(self, position_um: np.ndarray) -> tuple[int, int]:
        return math.floor(position_um[0] / self.cell_um), math.floor(position_um[1] / self.cell_um)

    def place(self, node: int, position_um: np.ndarray) -> None:
        """Put (or move) node at position_um."""
        cell = self._cell(position_um)
        old = self._cell_of.get(node)
        if old == cell:
            return
        if old is not None:
            self._cells[old].discard(node)
        self._cells[cell].add(node)
        self._cell_of[node] = cell

    def near(self, position_um: np.ndarray, radius_um: float) -> list[int]:
        """Nodes in the cells that a disc of radius_um around position_um touches (a superset of those within it)."""
        reach = math.ceil(radius_um / self.cell_um)
        cx, cy = self._cell(position_um)
        found: list[int] = []
        for dy in range(-reach, reach + 1):
            for dx in range(-reach, reach + 1):
                found.extend(self._cells.get((cx + dx, cy + dy), ()))
        return found


class OverlapRegistrar:
    """Shifts between two working frames far apart (see the module docstring); one per bundle mask."""

    def __init__(
        self,
        mask: np.ndarray,
        search_radius_px: int,
        min_template_px: int,
        max_template_px: int,
        min_quality: float,
        min_contrast: float,
        floor_px: float,
    ) -> None:
        if not (isinstance(mask, np.ndarray) and mask.dtype == np.bool_ and mask.ndim == 2 and mask.any()):
            raise ValueError("mask must be a non-empty 2-D bool array")
        if not (isinstance(search_radius_px, int) and search_radius_px >= 2):
            raise ValueError(f"search_radius_px must be an int >= 2, got {search_radius_px!r}")
        if not (isinstance(min_template_px, int) and 4 <= min_template_px <= max_template_px):
            raise ValueError(
                f"min_template_px must be an int from 4 to max_template_px = {max_template_px}, got {min_template_px!r}"
            )
        rows, cols = mask.shape
        self._centre = np.array([(cols - 1) / 2.0, (rows - 1) / 2.0])
        ys, xs = np.nonzero(~mask)
        # Radius (px from the frame's centre) within which every pixel is inside the bundle, with a pixel to spare.
        outside = np.hypot(xs - self._centre[0], ys - self._centre[1])
        self.inside_radius_px = (float(outside.min()) if outside.size else min(rows, cols) / 2.0) - 1.0
        self.shape = (rows, cols)
        self.search_radius_px = search_radius_px
        self.min_template_px = min_template_px
        self.max_template_px = max_template_px
        self.min_quality = float(min_quality)
        self.min_contrast = float(min_contrast)
        self.floor_px = float(floor_px)

    def reach_px(self) -> float:
        """The largest separation of two frames (along an image axis) whose overlap can hold the smallest template."""
        margin = self.min_template_px // 2 + self.search_radius_px + 1
        return 2.0 * (math.sqrt(max(self.inside_radius_px**2 - margin**2, 0.0)) - margin)

    def template_half_sizes(self, offset_px: np.ndarray) -> tuple[int, int] | None:
        """Half width and half height of the largest template (with the search margin) inside both bundles.

        The template is centred on the lens centre, offset / 2 from each frame's centre; its farthest corner from a
        frame's centre (the one on the side away from the other frame) must stay within inside_radius_px, with a
        pixel for the rounding of the template's corner.
        """
        ux, uy = abs(offset_px[0]) / 2.0, abs(offset_px[1]) / 2.0
        margin = self.search_radius_px + 1
        low, high = self.min_template_px // 2, self.max_template_px // 2
        half_w = np.arange(low, high + 1)
        room = self.inside_radius_px**2 - (ux + half_w + margin) ** 2
        half_h = np.minimum(high, np.floor(np.sqrt(np.maximum(room, 0.0)) - uy - margin))
        half_h[room <= 0] = -1
        area = np.where(half_h >= low, half_w * half_h, -1)
        best = int(np.argmax(area))
        if area[best] < 0:
            return None
        return int(half_w[best]), int(half_h[best])

    def register(
        self, older: np.ndarray, newer: np.ndarray, predicted_offset_px: np.ndarray
    ) -> OverlapMeasurement | None:
        """Probe displacement from `older` to `newer` (px) near predicted_offset_px, or None when not measurable."""
        offset = np.asarray(predicted_offset_px, dtype=float)
        halves = self.template_half_sizes(offset)
        if halves is None:
            return None
        half_w, half_h = halves
        # In the newer frame the overlap's centre is at centre - offset / 2, in the older at centre + offset / 2.
        corner_new = np.round(self._centre - offset / 2.0 - np.array([half_w, half_h])).astype(int)
        x0, y0 = int(corner_new[0]), int(corner_new[1])
        template = np.ascontiguousarray(newer[y0 : y0 + 2 * half_h + 1, x0 : x0 + 2 * half_w + 1], dtype=np.float32)
        mean, std = cv2.meanStdDev(template)
        if mean[0, 0] <= 0 or std[0, 0] / mean[0, 0] < self.min_contrast:
            return None
        r = self.search_radius_px
        expected = corner_new + offset
        rx0, ry0 = int(round(expected[0])) - r, int(round(expected[1])) - r
        rows, cols = self.shape
        if rx0 < 0 or ry0 < 0 or rx0 + template.shape[1] + 2 * r > cols or ry0 + template.shape[0] + 2 * r > rows:
            return None
        region = np.ascontiguousarray(
            older[ry0 : ry0 + template.shape[0] + 2 * r, rx0 : rx0 + template.shape[1] + 2 * r], dtype=np.float32
        )
        located = locate_template(template, region)
        if located is None or located[1] < self.min_quality:
            return None
        (fx, fy), quality = located
        measured = (rx0 + fx - x0, ry0 + fy - y0)
        covariance = shift_covariance_px2(template, quality, self.floor_px)
        return OverlapMeasurement((float(measured[0]), float(measured[1])), covariance, quality, template.size)
