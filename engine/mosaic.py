"""The mosaic: a canvas in micrometres, made of square tiles created where the scan goes.

Frames are inserted at the position the mosaicker integrated for them. Nothing is cropped and nothing is sized up
front: the canvas is a sparse set of tiles keyed (tx, ty), so a scan may wander in any direction from its first frame
and memory follows the area actually imaged, not the bounding box of the path.

Coordinates: the mosaic frame is in um, origin at the first frame's centre (the mosaicker's position (0, 0)), x to
the right and y downwards, like every image in endoscan. The canvas is a grid of pixels of um_per_px whose pixel
(gx, gy) is centred on (gx * um_per_px, gy * um_per_px) um; tile (tx, ty) holds pixels gx in [tx * tile_px,
(tx + 1) * tile_px) and likewise in y. A frame's centre is the centre of its pixel grid ((width - 1) / 2,
(height - 1) / 2); frames must already be at the mosaic's scale (the working scale).

Insertion modes: dead_leaf (the paper's): each new frame's bundle pixels overwrite what was there, so the mosaic
shows the most recent view of every point. blend: a weighted average whose weight falls smoothly to zero towards the
bundle edge (where vignetting and the edge of the core pattern are worst), kept as a running sum and weight.

Sub-pixel placement (default): the frame is resampled by its fractional pixel offset (separable Catmull-Rom cubic,
about 0.05 ms at 200 px) before insertion, losing a 2 px rim of the bundle. On band-limited textures of standard
deviation 0.15 with features of sigma 0.7 / 1 / 1.5 px, the RMS intensity error of a frame so placed, against the
exactly shifted truth, was 0.017 / 0.007 / 0.002, against 0.030 / 0.018 / 0.007 for bilinear resampling and
0.053 / 0.042 / 0.024 for snapping to the nearest pixel. Snapping is what subpixel=False does: placement within half
a pixel (0.6 um at the default working scale) and no resampling at all, at half the cost.

Memory: a tile is tile_px^2 float32 values, 256 KiB at the default 256 px (dead_leaf, where NaN marks pixels without
data), or twice that for blend (sum and weight). The whole 3.7 x 3.7 mm linear workspace at the default working scale
(240 um over 200 px = 1.2 um/px) is 3084 px square, 13-14 tiles per side: 169-196 tiles, 42-49 MiB in dead_leaf mode
and 85-98 MiB in blend mode. max_tiles bounds it (default 1024 tiles: 256 MiB dead-leaf, 512 MiB blend), so a
runaway position estimate fails loudly instead of exhausting memory.

Display: tiles are converted to uint8 with one intensity range shared by the whole mosaic, grown from the statistics
of the inserted frames (mean +- 3 standard deviations, widened with a margin so it settles quickly), so tiles streamed
at different times match. When the range changes every tile is marked dirty for every viewer.

The mosaic is shared between the engine (insert) and its consumers (viewers, exporters), possibly on other threads;
every method takes an internal lock, held for well under a millisecond except by render().

Over 400 lines because the tile store, blending, per-viewer dirty tracking and the region read-outs share one lock
and one tile layout; splitting them would expose the layout to every part.
"""

from __future__ import annotations

import math
import numbers
import threading
from dataclasses import dataclass
from enum import Enum

import cv2
import numpy as np

# Frame statistics for the display range are taken on every 4th pixel in each direction: plenty for a range.
_DISPLAY_SAMPLE_STEP = 4
# Spread of one frame's intensities counted into the display range, in standard deviations about the mean.
_DISPLAY_SIGMAS = 3.0
# When the display range must grow, it grows by this fraction of its span beyond what the frame needs, so a
# slowly brightening scan does not re-render every tile for every frame.
_DISPLAY_GROWTH_MARGIN = 0.1


_Tile = np.ndarray | tuple[np.ndarray, np.ndarray]
"""dead_leaf: one float32 array, NaN where there is no data. blend: the (sum, weight) float32 arrays."""


class InsertMode(str, Enum):
    dead_leaf = "dead_leaf"
    blend = "blend"


class MosaicCapacityError(RuntimeError):
    """An insertion would need more tiles than max_tiles allows (usually a runaway position estimate)."""


@dataclass(frozen=True, slots=True)
class PathPoint:
    """Where one frame was inserted: its centre in the mosaic frame (um)."""

    seq: int
    x_um: float
    y_um: float


@dataclass(frozen=True, slots=True)
class _FrameGeometry:
    """What insertion derives from one bundle mask, computed once and reused for every frame."""

    mask: np.ndarray  # bool, a private copy: the cache key
    mask_sample_u8: np.ndarray  # the display-statistics sample of the mask, 0 / 1
    inside_u8: np.ndarray  # pixels written when placed on whole pixels, 0 / 1
    inside_subpixel_u8: np.ndarray  # pixels written after a sub-pixel shift, 0 / 1
    weight: np.ndarray | None  # blend weight, float32, 0 outside the mask; None in dead_leaf mode


class Mosaic:
    """A growing mosaic in um; see the module docstring for coordinates, modes, memory and display."""

    def __init__(
        self,
        um_per_px: float,
        tile_px: int = 256,
        mode: InsertMode = InsertMode.dead_leaf,
        *,
        subpixel: bool = True,
        feather_px: float = 20.0,
        max_tiles: int = 1024,
    ) -> None:
        if not (isinstance(um_per_px, numbers.Real) and math.isfinite(um_per_px) and um_per_px > 0):
            raise ValueError(f"um_per_px must be a positive number, got {um_per_px!r}")
        if not (isinstance(tile_px, int) and 16 <= tile_px <= 4096):
            raise ValueError(f"tile_px must be an int from 16 to 4096, got {tile_px!r}")
        try:
            mode = InsertMode(mode)
        except ValueError:
            raise ValueError(f"mode must be one of {[m.value for m in InsertMode]}, got {mode!r}") from None
        if not (feather_px > 0):
            raise ValueError(f"feather_px must be > 0, got {feather_px!r}")
        if not (isinstance(max_tiles, int) and max_tiles >= 1):
            raise ValueError(f"max_tiles must be an int >= 1, got {max_tiles!r}")
        self.um_per_px: float = float(um_per_px)
        self.tile_px: int = tile_px
        self.mode: InsertMode = mode
        self.subpixel: bool = subpixel
        self.feather_px: float = float(feather_px)
        self.max_tiles: int = max_tiles
        self._lock: threading.Lock = threading.Lock()
        self._tiles: dict[tuple[int, int], _Tile] = {}  # one kind of _Tile, as the mode says
        self._path: list[PathPoint] = []
        self._viewers: dict[int, set[tuple[int, int]]] = {}
        self._next_viewer_id: int = 1
        self._geometry: _FrameGeometry | None = None
        self._bounds_px: list[int] | None = None  # [gx_min, gy_min, gx_max, gy_max] of pixels with data
        self._covered_px: dict[tuple[int, int], int] = {}
        self._coverage_stale: set[tuple[int, int]] = set()
        self._display_range: tuple[float, float] | None = None
        self._display_range_fixed: bool = False

    # -------------------------------------------------------------------------------------------------- insertion

    def insert(
        self, image: np.ndarray, mask: np.ndarray, centre_um: tuple[float, float], seq: int | None = None
    ) -> None:
        """Insert a working frame so that its centre lands at centre_um (x, y) in the mosaic frame.

        image: float32 (rows, columns), at the mosaic's scale; mask: bool of the same shape, True inside the bundle.
        seq: the frame's sequence number for the path (defaults to the number of frames inserted so far).
        """
        if not isinstance(image, np.ndarray) or image.ndim != 2 or image.dtype != np.float32:
            raise ValueError("image must be a 2-D float32 numpy array")
        x_um, y_um = centre_um
        if not (math.isfinite(x_um) and math.isfinite(y_um)):
            raise ValueError(f"centre_um must be finite, got {centre_um!r}")
        with self._lock:
            geometry = self._geometry_for(mask, image.shape)
            rows, cols = image.shape
            left = x_um / self.um_per_px - (cols - 1) / 2.0
            top = y_um / self.um_per_px - (rows - 1) / 2.0
            # dead_leaf writes the image; blend (the mode with a weight) adds the weighted image and the weight.
            if geometry.weight is None:
                layers: tuple[np.ndarray, ...] = (image,)
            else:
                layers = (cv2.multiply(image, geometry.weight), geometry.weight)
            if self.subpixel:
                gx, gy = math.floor(left), math.floor(top)
                kernel_x, kernel_y = _shift_kernel(left - gx), _shift_kernel(top - gy)
                layers = tuple(_shifted(layer, kernel_x, kernel_y) for layer in layers)
                inside = geometry.inside_subpixel_u8
            else:
                gx, gy = round(left), round(top)
                inside = geometry.inside_u8
            pieces = self._pieces(gx, gy, inside)
            self._create_tiles([key for key, _, _ in pieces])
            for key, tile_slices, frame_slices in pieces:
                self._write(key, tile_slices, frame_slices, layers, inside)
                for dirty in self._viewers.values():
                    dirty.add(key)
            self._coverage_stale.update(key for key, _, _ in pieces)
            self._grow_bounds(gx, gy, inside)
            self._path.append(PathPoint(len(self._path) if seq is None else seq, float(x_um), float(y_um)))
            if not self._display_range_fixed:
                self._grow_display_range(image, geometry.mask_sample_u8)

    def _geometry_for(self, mask: np.ndarray, shape: tuple[int, int]) -> _FrameGeometry:
        cached = self._geometry
        if cached is not None and mask.shape == cached.mask.shape == shape and np.array_equal(mask, cached.mask):
            return cached
        if not isinstance(mask, np.ndarray) or mask.dtype != np.bool_ or mask.shape != shape:
            raise ValueError(f"mask must be a bool numpy array of the image's shape {shape}")
        if not mask.any():
            raise ValueError("mask is empty: no bundle pixel to insert")
        inside = mask.astype(np.uint8)
        # A shifted pixel (r, c) mixes source rows r - 2 .. r + 1 and columns c - 2 .. c + 1 (_shift_kernel): it is
        # inside only if all of them are. Eroding by the 5 x 5 square around it is that test with a pixel to spare.
        inside_subpixel = cv2.erode(inside, np.ones((5, 5), np.uint8), borderType=cv2.BORDER_CONSTANT, borderValue=0)
        if self.subpixel and not inside_subpixel.any():
            raise ValueError("mask is too small for sub-pixel placement: it must contain a 5 x 5 square")
        weight = None
        if self.mode is InsertMode.blend:
            padded = cv2.copyMakeBorder(inside, 1, 1, 1, 1, cv2.BORDER_CONSTANT, value=0)
            distance = cv2.distanceTransform(padded, cv2.DIST_L2, 5)[1:-1, 1:-1]
            ramp = np.clip(distance / self.feather_px, 0.0, 1.0)
            weight = (ramp * ramp * (3.0 - 2.0 * ramp)).astype(np.float32)
        step = _DISPLAY_SAMPLE_STEP
        self._geometry = _FrameGeometry(
            mask=mask.copy(),
            mask_sample_u8=np.ascontiguousarray(inside[::step, ::step]),
            inside_u8=inside,
            inside_subpixel_u8=inside_subpixel,
            weight=weight,
        )
        return self._geometry

    def _pieces(
        self, gx: int, gy: int, inside: np.ndarray
    ) -> list[tuple[tuple[int, int], tuple[slice, slice], tuple[slice, slice]]]:
        """The parts of a frame placed with its pixel (0, 0) at canvas pixel (gx, gy), one per tile it writes to."""
        t = self.tile_px
        rows, cols = inside.shape
        pieces = []
        for ty in range(gy // t, (gy + rows - 1) // t + 1):
            y0, y1 = max(gy, ty * t), min(gy + rows, (ty + 1) * t)
            for tx in range(gx // t, (gx + cols - 1) // t + 1):
                x0, x1 = max(gx, tx * t), min(gx + cols, (tx + 1) * t)
                frame_slices = (slice(y0 - gy, y1 - gy), slice(x0 - gx, x1 - gx))
                # A tile that only the corners outside the round bundle reach gets nothing and is not created.
                if cv2.countNonZero(inside[frame_slices]):
                    tile_slices = (slice(y0 - ty * t, y1 - ty * t), slice(x0 - tx * t, x1 - tx * t))
                    pieces.append(((tx, ty), tile_slices, frame_slices))
        return pieces

    def _create_tiles(self, keys: list[tuple[int, int]]) -> None:
        new = [key for key in keys if key not in self._tiles]
        if len(self._tiles) + len(new) > self.max_tiles:
            raise MosaicCapacityError(
                f"inserting at tiles {new} would exceed max_tiles = {self.max_tiles} ({len(self._tiles)} tiles in use)"
            )
        shape = (self.tile_px, self.tile_px)
        for key in new:
            if self.mode is InsertMode.dead_leaf:
                self._tiles[key] = np.full(shape, np.nan, np.float32)
            else:
                self._tiles[key] = (np.zeros(shape, np.float32), np.zeros(shape, np.float32))

    def _write(
        self,
        key: tuple[int, int],
        tile_slices: tuple[slice, slice],
        frame_slices: tuple[slice, slice],
        layers: tuple[np.ndarray, ...],
        inside: np.ndarray,
    ) -> None:
        tile = self._tiles[key]
        if isinstance(tile, np.ndarray):
            cv2.copyTo(layers[0][frame_slices], inside[frame_slices], tile[tile_slices])
        else:
            # Only inside: at the rim a resampled weight can be ~0 or negative while the weighted image is not.
            for accumulator, layer in zip(tile, layers):
                view = accumulator[tile_slices]
                cv2.add(view, layer[frame_slices], dst=view, mask=inside[frame_slices])

    def _grow_bounds(self, gx: int, gy: int, inside: np.ndarray) -> None:
        x, y, w, h = cv2.boundingRect(inside)
        box = [gx + x, gy + y, gx + x + w - 1, gy + y + h - 1]
        if self._bounds_px is None:
            self._bounds_px = box
        else:
            b = self._bounds_px
            self._bounds_px = [min(b[0], box[0]), min(b[1], box[1]), max(b[2], box[2]), max(b[3], box[3])]

    def _grow_display_range(self, image: np.ndarray, mask_sample_u8: np.ndarray) -> None:
        step = _DISPLAY_SAMPLE_STEP
        mean, std = cv2.meanStdDev(np.ascontiguousarray(image[::step, ::step]), mask=mask_sample_u8)
        low = float(mean[0, 0] - _DISPLAY_SIGMAS * std[0, 0])
        high = float(mean[0, 0] + _DISPLAY_SIGMAS * std[0, 0])
        if self._display_range is None:
            self._set_range(low, high if high > low else low + 1.0)
            return
        current_low, current_high = self._display_range
        if low >= current_low and high <= current_high:
            return
        margin = _DISPLAY_GROWTH_MARGIN * (max(high, current_high) - min(low, current_low))
        self._set_range(
            current_low if low >= current_low else low - margin,
            current_high if high <= current_high else high + margin,
        )

    def _set_range(self, low: float, high: float) -> None:
        self._display_range = (low, high)
        for dirty in self._viewers.values():
            dirty.update(self._tiles)

    # ------------------------------------------------------------------------------------------------ read side

    @property
    def path(self) -> tuple[PathPoint, ...]:
        """Every inserted frame's centre (um) and seq, in insertion order."""
        with self._lock:
            return tuple(self._path)

    @property
    def tile_keys(self) -> frozenset[tuple[int, int]]:
        with self._lock:
            return frozenset(self._tiles)

    @property
    def display_range(self) -> tuple[float, float] | None:
        """Intensities shown as 0 and 255 in tile_image / render(as_uint8=True); None before the first frame."""
        with self._lock:
            return self._display_range

    def set_display_range(self, low: float, high: float) -> None:
        """Fix the display range (e.g. the user's contrast setting); it no longer follows the inserted frames."""
        if not (math.isfinite(low) and math.isfinite(high) and high > low):
            raise ValueError(f"display range needs finite low < high, got ({low!r}, {high!r})")
        with self._lock:
            self._display_range_fixed = True
            self._set_range(float(low), float(high))

    def register_viewer(self) -> int:
        """A new viewer id; its first take_dirty() returns every existing tile."""
        with self._lock:
            viewer_id = self._next_viewer_id
            self._next_viewer_id += 1
            self._viewers[viewer_id] = set(self._tiles)
            return viewer_id

    def unregister_viewer(self, viewer_id: int) -> None:
        with self._lock:
            self._viewer(viewer_id)
            del self._viewers[viewer_id]

    def take_dirty(self, viewer_id: int) -> set[tuple[int, int]]:
        """Keys of the tiles changed since this viewer last asked (or all tiles, the first time)."""
        with self._lock:
            dirty = self._viewer(viewer_id)
            self._viewers[viewer_id] = set()
            return dirty

    def _viewer(self, viewer_id: int) -> set[tuple[int, int]]:
        try:
            return self._viewers[viewer_id]
        except KeyError:
            raise KeyError(f"unknown viewer id {viewer_id!r} (register_viewer() first)") from None

    def tile_origin_um(self, key: tuple[int, int]) -> tuple[float, float]:
        """Mosaic-frame position (um) of the centre of the tile's pixel (0, 0)."""
        return (key[0] * self.tile_px * self.um_per_px, key[1] * self.tile_px * self.um_per_px)

    def tile_image(self, key: tuple[int, int]) -> tuple[np.ndarray, tuple[float, float]]:
        """A tile as display-ready uint8 (0 where there is no data) and the position of its pixel (0, 0) in um."""
        with self._lock:
            if key not in self._tiles:
                raise KeyError(f"no tile {key!r} in the mosaic")
            values = self._tile_values(key, (slice(None), slice(None)))
            display_range = self._display_range
        return _to_uint8(values, display_range), self.tile_origin_um(key)

    def _tile_values(self, key: tuple[int, int], slices: tuple[slice, slice]) -> np.ndarray:
        """Part of a tile's intensities as a new float32 array, NaN where there is no data."""
        tile = self._tiles[key]
        if isinstance(tile, np.ndarray):
            return tile[slices].copy()
        total, weight = tile[0][slices], tile[1][slices]
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(weight > 0, total / weight, np.float32(np.nan))

    def bounds_um(self) -> tuple[float, float, float, float] | None:
        """(x_min, y_min, x_max, y_max) of the centres of the pixels that hold data, in um; None when empty."""
        with self._lock:
            if self._bounds_px is None:
                return None
            gx_min, gy_min, gx_max, gy_max = self._bounds_px
            scale = self.um_per_px
            return gx_min * scale, gy_min * scale, gx_max * scale, gy_max * scale

    def holds_data_at(self, x_um: float, y_um: float) -> bool:
        """Whether the pixel nearest (x_um, y_um) holds imaged tissue: where a laser target may be placed (a point
        off the imaged area, or in a hole of it, is one nobody has seen)."""
        gx, gy = round(x_um / self.um_per_px), round(y_um / self.um_per_px)
        t = self.tile_px
        with self._lock:
            tile = self._tiles.get((gx // t, gy // t))
            if tile is None:
                return False
            row, column = gy - (gy // t) * t, gx - (gx // t) * t
            if isinstance(tile, np.ndarray):
                return not math.isnan(float(tile[row, column]))
            return float(tile[1][row, column]) > 0.0

    def render(
        self, region_um: tuple[float, float, float, float] | None = None, *, as_uint8: bool = False
    ) -> tuple[np.ndarray, tuple[float, float], float]:
        """The mosaic (or the region (x_min, y_min, x_max, y_max) in um) as one image.

        Returns (image, origin_um, um_per_px): origin_um is the position of the centre of pixel (0, 0). The image is
        float32 with NaN where there is no data, or uint8 display-scaled with 0 there when as_uint8 is True.
        """
        with self._lock:
            if region_um is None:
                if self._bounds_px is None:
                    raise ValueError("the mosaic is empty: nothing to render")
                gx0, gy0, gx1, gy1 = self._bounds_px
            else:
                x_min, y_min, x_max, y_max = region_um
                if not (x_max >= x_min and y_max >= y_min):
                    raise ValueError(
                        f"region_um must be (x_min, y_min, x_max, y_max) with min <= max, got {region_um!r}"
                    )
                gx0, gy0 = math.ceil(x_min / self.um_per_px), math.ceil(y_min / self.um_per_px)
                gx1, gy1 = math.floor(x_max / self.um_per_px), math.floor(y_max / self.um_per_px)
                if gx1 < gx0 or gy1 < gy0:
                    raise ValueError(f"region_um {region_um!r} contains no pixel centre at {self.um_per_px} um/px")
            image = np.full((gy1 - gy0 + 1, gx1 - gx0 + 1), np.nan, np.float32)
            t = self.tile_px
            for ty in range(gy0 // t, gy1 // t + 1):
                for tx in range(gx0 // t, gx1 // t + 1):
                    if (tx, ty) not in self._tiles:
                        continue
                    y0, y1 = max(gy0, ty * t), min(gy1 + 1, (ty + 1) * t)
                    x0, x1 = max(gx0, tx * t), min(gx1 + 1, (tx + 1) * t)
                    tile_slices = (slice(y0 - ty * t, y1 - ty * t), slice(x0 - tx * t, x1 - tx * t))
                    image[y0 - gy0 : y1 - gy0, x0 - gx0 : x1 - gx0] = self._tile_values((tx, ty), tile_slices)
            display_range = self._display_range
        origin_um = (gx0 * self.um_per_px, gy0 * self.um_per_px)
        if as_uint8:
            return _to_uint8(image, display_range), origin_um, self.um_per_px
        return image, origin_um, self.um_per_px

    @property
    def coverage_mm2(self) -> float:
        """Area of the tissue that holds data, in mm^2 (recounted only in the tiles changed since last asked)."""
        with self._lock:
            for key in self._coverage_stale:
                tile = self._tiles[key]
                if isinstance(tile, np.ndarray):
                    self._covered_px[key] = tile.size - int(np.count_nonzero(np.isnan(tile)))
                else:
                    self._covered_px[key] = cv2.countNonZero(tile[1])
            self._coverage_stale.clear()
            return sum(self._covered_px.values()) * self.um_per_px**2 * 1e-6

    def memory_bytes(self) -> int:
        """Bytes held by the tile arrays (the mosaic's only storage that grows)."""
        with self._lock:
            return sum(_tile_nbytes(tile) for tile in self._tiles.values())


def _tile_nbytes(tile: _Tile) -> int:
    if isinstance(tile, np.ndarray):
        return tile.nbytes
    total, weight = tile
    return total.nbytes + weight.nbytes


def _shift_kernel(fraction: float) -> np.ndarray:
    """Catmull-Rom taps that move an image by `fraction` (0 <= fraction < 1) pixels towards +x (or +y).

    Output pixel c samples the source at c - fraction = (c - 1) + t with t = 1 - fraction in (0, 1], i.e. source
    pixels c - 2 .. c + 1; the 5 taps are for offsets -2 .. +2 (the last one is always 0).
    """
    t = 1.0 - fraction
    t2, t3 = t * t, t * t * t
    return np.array(
        [(-t3 + 2 * t2 - t) / 2, (3 * t3 - 5 * t2 + 2) / 2, (-3 * t3 + 4 * t2 + t) / 2, (t3 - t2) / 2, 0.0],
        np.float32,
    )


def _shifted(source: np.ndarray, kernel_x: np.ndarray, kernel_y: np.ndarray) -> np.ndarray:
    """The source moved by a sub-pixel fraction, same size (what moves past the far edges is outside the bundle)."""
    return cv2.sepFilter2D(source, -1, kernel_x, kernel_y, anchor=(2, 2), borderType=cv2.BORDER_CONSTANT)


def _to_uint8(values: np.ndarray, display_range: tuple[float, float] | None) -> np.ndarray:
    """Display scaling shared by every tile: display_range maps to 0..255, no data (NaN) to 0."""
    if display_range is None:
        return np.zeros(values.shape, np.uint8)
    low, high = display_range
    scaled = (values - np.float32(low)) * np.float32(255.0 / (high - low)) + np.float32(0.5)  # + 0.5: round
    np.clip(scaled, 0.0, 255.0, out=scaled)
    return np.nan_to_num(scaled, nan=0.0).astype(np.uint8)
