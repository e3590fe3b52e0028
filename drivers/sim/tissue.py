"""The simulated tissue: a large fluorescence map in the tissue's own (material) frame, generated lazily in tiles.

Material frame: um, x right, y down, origin at the point under the workspace centre at rest. Map pixel (ix, iy)
(integers of either sign) has its centre at (ix * um_per_px, iy * um_per_px). Values are uint8, 255 = unit
fluorescence.

The map is unbounded: a tile (TILE_PX square) is rendered by the phantom the first time anything touches it, so
creating a map costs nothing and memory holds only the tiles a scan has touched (up to max_cached_tiles, least
recently used dropped first; a dropped tile is rendered again identically when needed). Laser marks are kept as a
list and applied, in order, both to tiles already rendered and to every tile rendered later, so a tile's pixels do
not depend on whether it was rendered before or after a mark.

A tile takes tens of ms to make, several frame periods of a live camera. A live instrument therefore has the map
make tiles ahead of the probe in a background thread (render_in_background, then render_ahead with the region the
probe is heading for); the thread's tiles are the same as those made on demand, so frames do not depend on when a
tile was made. Laser marks are made only by the caller's thread; the lock guards the cache and the mark list.
"""

from __future__ import annotations

import logging
import math
import threading
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from drivers.sim.phantoms import PROCEDURAL_PHANTOMS, ImagePhantom, TileSource, value_noise

log = logging.getLogger(__name__)

TILE_PX = 512
DEFAULT_MAX_CACHED_TILES = 1024  # 256 MiB of uint8 tiles: more than a whole 3.7 mm scan with drag and stage motion

# Ablation appearance: the spot keeps only charred residue; the thermal ring loses part of its fluorescence, most
# at the spot's edge and none at its outer edge.
CHAR_RESIDUAL_RANGE = (0.03, 0.18)
RING_RESIDUAL_AT_SPOT_EDGE = 0.45
SPOT_EDGE_SOFTNESS_UM = 1.0
CHAR_TEXTURE_UM = 4.0


@dataclass(frozen=True, slots=True)
class AblationMark:
    """One CO2 laser mark, material frame."""

    x_um: float
    y_um: float
    diameter_um: float
    thermal_spread_um: float

    @property
    def outer_radius_um(self) -> float:
        return self.diameter_um / 2.0 + self.thermal_spread_um


class TissueMap:
    """Lazily tiled fluorescence map with laser marks. See the module docstring for the frame and pixel convention."""

    def __init__(
        self, source: TileSource, seed: int, tile_px: int = TILE_PX, max_cached_tiles: int = DEFAULT_MAX_CACHED_TILES
    ) -> None:
        if tile_px < 16:
            raise ValueError(f"tile_px must be at least 16, got {tile_px}")
        if max_cached_tiles < 4:
            raise ValueError(f"max_cached_tiles must be at least 4, got {max_cached_tiles}")
        self._source = source
        self._seed = seed
        self._tile_px = tile_px
        self._max_cached_tiles = max_cached_tiles
        self._tiles: OrderedDict[tuple[int, int], np.ndarray] = OrderedDict()
        self._marks: list[AblationMark] = []
        # Background rendering: tiles asked for ahead of the probe, in order, and the one the thread is making.
        self._lock = threading.Condition()
        self._in_background = False
        self._wanted: OrderedDict[tuple[int, int], None] = OrderedDict()
        self._making: tuple[int, int] | None = None
        self._worker: threading.Thread | None = None

    @property
    def um_per_px(self) -> float:
        return self._source.um_per_px

    @property
    def tile_px(self) -> int:
        return self._tile_px

    @property
    def cached_tiles(self) -> int:
        """Tiles held in memory now."""
        return len(self._tiles)

    @property
    def ablation_marks(self) -> tuple[AblationMark, ...]:
        return tuple(self._marks)

    @property
    def tiles_wanted(self) -> int:
        """Tiles asked for by render_ahead and not made yet (the one being made included)."""
        with self._lock:
            return len(self._wanted) + (self._making is not None)

    def patch_px(self, ix0: int, iy0: int, w_px: int, h_px: int) -> np.ndarray:
        """The (h_px, w_px) uint8 block of map pixels whose top-left pixel is (ix0, iy0)."""
        if w_px <= 0 or h_px <= 0:
            raise ValueError(f"patch size must be positive, got {w_px} x {h_px} px")
        t = self._tile_px
        out = np.empty((h_px, w_px), dtype=np.uint8)
        for ty in range(math.floor(iy0 / t), math.floor((iy0 + h_px - 1) / t) + 1):
            r0, r1 = max(iy0, ty * t), min(iy0 + h_px, (ty + 1) * t)
            for tx in range(math.floor(ix0 / t), math.floor((ix0 + w_px - 1) / t) + 1):
                c0, c1 = max(ix0, tx * t), min(ix0 + w_px, (tx + 1) * t)
                tile = self._tile(tx, ty)
                out[r0 - iy0 : r1 - iy0, c0 - ix0 : c1 - ix0] = tile[
                    r0 - ty * t : r1 - ty * t, c0 - tx * t : c1 - tx * t
                ]
        return out

    def patch(self, x0_um: float, y0_um: float, w_px: int, h_px: int, um_per_px: float | None = None) -> np.ndarray:
        """Fluorescence (float32, 0..1) resampled on a grid whose pixel (0, 0) is centred on (x0_um, y0_um).

        um_per_px defaults to the map's; coarser grids are low-passed first (Gaussian, sigma half the scale ratio
        in map pixels), so the view is what an ideal imager at that scale would record, for comparing with mosaics.
        """
        out_um_per_px = self.um_per_px if um_per_px is None else um_per_px
        if not (math.isfinite(out_um_per_px) and out_um_per_px > 0):
            raise ValueError(f"um_per_px must be a positive number, got {um_per_px!r}")
        ratio = out_um_per_px / self.um_per_px
        margin = int(math.ceil(2.0 * max(ratio, 1.0))) + 2
        fx0, fy0 = x0_um / self.um_per_px, y0_um / self.um_per_px
        ix0 = math.floor(fx0) - margin
        iy0 = math.floor(fy0) - margin
        w_src = int(math.ceil((w_px - 1) * ratio)) + 2 * margin + 2
        h_src = int(math.ceil((h_px - 1) * ratio)) + 2 * margin + 2
        source: np.ndarray = self.patch_px(ix0, iy0, w_src, h_src).astype(np.float32) * np.float32(1.0 / 255.0)
        if ratio > 1.0:
            source = cv2.GaussianBlur(source, (0, 0), 0.5 * ratio)
        to_source = np.array([[ratio, 0.0, fx0 - ix0], [0.0, ratio, fy0 - iy0]])
        return cv2.warpAffine(
            source,
            to_source,
            (w_px, h_px),
            flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
            borderMode=cv2.BORDER_REPLICATE,
        )

    def mark_ablation(self, x_um: float, y_um: float, diameter_um: float, thermal_spread_um: float) -> None:
        """Burn a laser mark centred on (x_um, y_um): a charred spot and a partially bleached thermal ring."""
        for name, value in (
            ("x_um", x_um),
            ("y_um", y_um),
            ("diameter_um", diameter_um),
            ("thermal_spread_um", thermal_spread_um),
        ):
            if not math.isfinite(value):
                raise ValueError(f"mark_ablation: {name} must be finite, got {value!r}")
        if diameter_um <= 0:
            raise ValueError(f"mark_ablation: diameter_um must be positive, got {diameter_um}")
        if thermal_spread_um < 0:
            raise ValueError(f"mark_ablation: thermal_spread_um must not be negative, got {thermal_spread_um}")
        mark = AblationMark(float(x_um), float(y_um), float(diameter_um), float(thermal_spread_um))
        with self._lock:
            index = len(self._marks)
            self._marks.append(mark)
            for (tx, ty), tile in self._tiles.items():
                self._burn(tile, tx, ty, mark, index)

    def prefetch(self, half_width_um: float) -> int:
        """Make every tile within +-half_width_um of the origin now, so a live camera never waits for one (a tile
        takes 10-20 ms to make); returns how many tiles that is."""
        t_um = self._tile_px * self.um_per_px
        last = math.ceil(half_width_um / t_um)
        keys = [(tx, ty) for ty in range(-last, last) for tx in range(-last, last)]
        if len(keys) > self._max_cached_tiles:
            raise ValueError(
                f"prefetching +-{half_width_um} um needs {len(keys)} tiles, more than the cache holds "
                f"({self._max_cached_tiles})"
            )
        for tx, ty in keys:
            self._tile(tx, ty)
        return len(keys)

    def render_in_background(self) -> None:
        """From now on, make the tiles render_ahead asks for in a background thread (started when there is work,
        ended when there is none or when the program's main thread has ended)."""
        self._in_background = True

    def render_ahead(self, x_um: float, y_um: float, reach_um: float) -> None:
        """Ask for the tiles within reach_um (a square) of (x_um, y_um) to be made soon, nearest first; this replaces
        what was asked for before, so tiles the probe has moved away from are not made. Tiles already made are
        skipped. Does nothing unless render_in_background was called."""
        if not self._in_background:
            return
        t_um = self._tile_px * self.um_per_px
        keys = [
            (tx, ty)
            for ty in range(math.floor((y_um - reach_um) / t_um), math.floor((y_um + reach_um) / t_um) + 1)
            for tx in range(math.floor((x_um - reach_um) / t_um), math.floor((x_um + reach_um) / t_um) + 1)
        ]
        keys.sort(key=lambda key: math.hypot((key[0] + 0.5) * t_um - x_um, (key[1] + 0.5) * t_um - y_um))
        with self._lock:
            self._wanted.clear()
            for key in keys:
                if key not in self._tiles and key != self._making:
                    self._wanted[key] = None
            if self._wanted and self._worker is None:
                # Not a daemon: the interpreter must not stop it in the middle of OpenCV (that aborts the process).
                self._worker = threading.Thread(target=self._make_wanted_tiles, name="tissue-tiles")
                self._worker.start()

    def _make_wanted_tiles(self) -> None:
        main_thread = threading.main_thread()
        while True:
            with self._lock:
                if not main_thread.is_alive():  # the program is ending: it needs no more tissue
                    self._wanted.clear()
                if not self._wanted:
                    self._worker = None
                    return
                key, _ = self._wanted.popitem(last=False)
                if key in self._tiles:
                    continue
                self._making = key
            try:
                block = self._render(*key)
            except Exception:
                log.exception("tissue tile %s could not be made in the background; it is made when needed", key)
                block = None
            with self._lock:
                if block is not None and key not in self._tiles:
                    self._insert(key, block)
                self._making = None
                self._lock.notify_all()

    def _tile(self, tx: int, ty: int) -> np.ndarray:
        key = (tx, ty)
        with self._lock:
            while self._making == key:  # the background thread is making it: wait rather than make it twice
                self._lock.wait()
            tile = self._tiles.get(key)
            if tile is not None:
                self._tiles.move_to_end(key)
                return tile
            self._wanted.pop(key, None)
        block = self._render(tx, ty)
        with self._lock:
            tile = self._tiles.get(key)
            return tile if tile is not None else self._insert(key, block)

    def _render(self, tx: int, ty: int) -> np.ndarray:
        """The phantom's pixels of tile (tx, ty), before any laser mark."""
        t = self._tile_px
        return np.ascontiguousarray(self._source.render_block(tx * t, ty * t, t, t), dtype=np.uint8)

    def _insert(self, key: tuple[int, int], tile: np.ndarray) -> np.ndarray:
        """Burn every mark into a freshly made tile and cache it (with the lock held)."""
        for index, mark in enumerate(self._marks):
            self._burn(tile, key[0], key[1], mark, index)
        self._tiles[key] = tile
        if len(self._tiles) > self._max_cached_tiles:
            self._tiles.popitem(last=False)
        return tile

    def _burn(self, tile: np.ndarray, tx: int, ty: int, mark: AblationMark, index: int) -> None:
        """Multiply the part of the tile the mark reaches by the mark's residual fluorescence."""
        s = self.um_per_px
        t = self._tile_px
        reach_um = mark.outer_radius_um + SPOT_EDGE_SOFTNESS_UM
        c0 = max(tx * t, math.floor((mark.x_um - reach_um) / s))
        c1 = min((tx + 1) * t, math.ceil((mark.x_um + reach_um) / s) + 1)
        r0 = max(ty * t, math.floor((mark.y_um - reach_um) / s))
        r1 = min((ty + 1) * t, math.ceil((mark.y_um + reach_um) / s) + 1)
        if c0 >= c1 or r0 >= r1:
            return
        residual = _ablation_residual(mark, c0, r0, c1 - c0, r1 - r0, s, self._char_key(index))
        region = tile[r0 - ty * t : r1 - ty * t, c0 - tx * t : c1 - tx * t]
        region[...] = np.clip(region * residual + 0.5, 0.0, 255.0).astype(np.uint8)

    def _char_key(self, index: int) -> int:
        return self._seed * 7919 + 104729 * (index + 1)


def _ablation_residual(
    mark: AblationMark, ix0: int, iy0: int, w_px: int, h_px: int, um_per_px: float, char_key: int
) -> np.ndarray:
    """Fraction of fluorescence left at each map pixel of a block: radially symmetric about the mark's centre.

    Inside the spot only char remains (CHAR_RESIDUAL_RANGE, textured in material coordinates so it does not depend
    on the tile); from the spot's edge the ring's loss falls from 1 - RING_RESIDUAL_AT_SPOT_EDGE to none at
    thermal_spread_um beyond it. The spot's edge is a short smooth step, so the dark disc is exactly centred.
    """
    x = (ix0 + np.arange(w_px)) * um_per_px - mark.x_um
    y = (iy0 + np.arange(h_px)) * um_per_px - mark.y_um
    radius = np.hypot(x[None, :], y[:, None]).astype(np.float32)
    spot_radius = mark.diameter_um / 2.0
    char_cell_px = CHAR_TEXTURE_UM / um_per_px
    char = CHAR_RESIDUAL_RANGE[0] + (CHAR_RESIDUAL_RANGE[1] - CHAR_RESIDUAL_RANGE[0]) * value_noise(
        ix0, iy0, w_px, h_px, char_cell_px, char_cell_px, char_key
    )
    if mark.thermal_spread_um > 0:
        into_ring = np.clip((radius - spot_radius) / mark.thermal_spread_um, 0.0, 1.0)
        ring = RING_RESIDUAL_AT_SPOT_EDGE + (1.0 - RING_RESIDUAL_AT_SPOT_EDGE) * into_ring**1.5
    else:
        ring = np.ones_like(radius)
    step = np.clip((radius - spot_radius) / SPOT_EDGE_SOFTNESS_UM + 0.5, 0.0, 1.0)
    step = step * step * (3.0 - 2.0 * step)
    return (char * (1.0 - step) + ring * step).astype(np.float32)


class PhantomError(ValueError):
    """A tissue phantom that cannot be made; the message names the phantom and the problem."""


def make_phantom(name_or_path: str | Path, seed: int, image_um_per_px: float | None = None) -> TissueMap:
    """The tissue named by the configuration: "grid", "fibres", "cells", or a path to an image file.

    An image needs its scale (image_um_per_px); the named phantoms carry their own and refuse one.
    """
    name = str(name_or_path)
    if name in PROCEDURAL_PHANTOMS:
        if image_um_per_px is not None:
            raise PhantomError(f"phantom {name!r}: image_um_per_px applies only to image phantoms")
        return TissueMap(PROCEDURAL_PHANTOMS[name](seed), seed)
    path = Path(name).expanduser()
    if not path.is_file():
        raise PhantomError(
            f"phantom {name!r} is neither one of {sorted(PROCEDURAL_PHANTOMS)} nor an existing image file"
        )
    try:
        return TissueMap(ImagePhantom.from_file(path, image_um_per_px), seed)
    except ValueError as error:
        raise PhantomError(f"phantom {name!r}: {error}") from None
