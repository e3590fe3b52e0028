"""Procedural fluorescence phantoms, rendered block by block on an unbounded map.

A phantom is a tile source: it renders any rectangular block of map pixels on request. Every random choice is a
function of the seed and of global coordinates only (hashes of lattice indices, or generators seeded by the index
of the feature cell that owns a structure), never of the block being rendered, so a pixel has the same value
whichever block asks for it and in whatever order blocks are asked for. Structures that straddle blocks (a fibre, a
cell, a lumen) belong to one feature cell and are drawn by every block they reach.

Map pixel convention: pixel (ix, iy), integers of either sign, has its centre at material point
(ix * um_per_px, iy * um_per_px); x right, y down; (0, 0) is the material origin. Values are uint8, 255 = unit
fluorescence.

Over 400 lines because each phantom is a short tile source and they share the seeding and lattice helpers that make
blocks agree; one module keeps that shared rule in one place.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from pathlib import Path
from typing import Protocol

import cv2
import numpy as np
import tifffile

MAP_UM_PER_PX = 0.5  # fine enough for a 2 um-resolution probe (four map pixels per resolution element)

# Distinct hash streams, so textures that share a seed are still independent of each other.
_STREAM_GRID_EDGE_X = 11
_STREAM_GRID_EDGE_Y = 12
_STREAM_GRID_MARKER = 13
_STREAM_GRID_PAPER = 14
_STREAM_GRID_TONER = 15
_STREAM_FIBRES = 21
_STREAM_FIBRE_STAIN = 22
_STREAM_FIBRE_BACKGROUND = 23
_STREAM_CELL_SITES = 31
_STREAM_CELL_TEXTURE = 32
_STREAM_CELL_STAIN = 33
_STREAM_LUMENS = 34
_STREAM_COLLAGEN = 35

_CELL_INDEX_OFFSET = 2**31  # seed sequences take non-negative integers; feature cells have indices of either sign


class TileSource(Protocol):
    """Renders blocks of an unbounded fluorescence map, deterministically from global pixel indices."""

    @property
    def um_per_px(self) -> float: ...

    def render_block(self, ix0: int, iy0: int, w_px: int, h_px: int) -> np.ndarray:
        """The (h_px, w_px) uint8 block whose top-left pixel is map pixel (ix0, iy0)."""
        ...


# ---------------------------------------------------------------------------------------------------------------
# Coordinate-hashed noise: the texture primitive every phantom (and the ablation char) is built from.


def lattice_uniform(ix: np.ndarray, iy: np.ndarray, key: int) -> np.ndarray:
    """Uniform [0, 1) values that are a pure function of integer lattice coordinates and a key (splitmix64 hash)."""
    with np.errstate(over="ignore"):
        hx = np.asarray(ix, dtype=np.int64).astype(np.uint64) * np.uint64(0x9E3779B97F4A7C15)
        hy = np.asarray(iy, dtype=np.int64).astype(np.uint64) * np.uint64(0xC2B2AE3D27D4EB4F)
        h = hx ^ hy ^ np.uint64((key * 0x165667B19E3779F9) & 0xFFFFFFFFFFFFFFFF)
        h ^= h >> np.uint64(30)
        h *= np.uint64(0xBF58476D1CE4E5B9)
        h ^= h >> np.uint64(27)
        h *= np.uint64(0x94D049BB133111EB)
        h ^= h >> np.uint64(31)
    return (h >> np.uint64(40)).astype(np.float32) * np.float32(1.0 / 2**24)


def value_noise(ix0: int, iy0: int, w_px: int, h_px: int, cell_x_px: float, cell_y_px: float, key: int) -> np.ndarray:
    """Smooth noise in [0, 1]: hashed values on a (cell_x_px, cell_y_px) lattice anchored at map pixel (0, 0),
    interpolated bilinearly.

    The lattice values are hashes of lattice indices and the interpolation position is an affine function of a
    pixel's global index, so blocks tile seamlessly and agree wherever they overlap. Unequal cell sizes give
    streaky, anisotropic texture.
    """
    mx0 = math.floor(ix0 / cell_x_px) - 1
    my0 = math.floor(iy0 / cell_y_px) - 1
    nx = math.floor((ix0 + w_px - 1) / cell_x_px) - mx0 + 3
    ny = math.floor((iy0 + h_px - 1) / cell_y_px) - my0 + 3
    lattice = lattice_uniform((mx0 + np.arange(nx))[None, :], (my0 + np.arange(ny))[:, None], key)
    block_to_lattice = np.array(
        [[1.0 / cell_x_px, 0.0, ix0 / cell_x_px - mx0], [0.0, 1.0 / cell_y_px, iy0 / cell_y_px - my0]]
    )
    return cv2.warpAffine(
        lattice,
        block_to_lattice,
        (w_px, h_px),
        flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
        borderMode=cv2.BORDER_REPLICATE,
    )


def fractal_noise(ix0: int, iy0: int, w_px: int, h_px: int, cells_px: tuple[float, ...], key: int) -> np.ndarray:
    """Zero-mean multi-scale noise in [-0.5, 0.5]: octaves at the given lattice sizes, coarser ones stronger
    (amplitude as the square root of the size, a gently red spectrum like stained tissue's)."""
    total = np.zeros((h_px, w_px), dtype=np.float32)
    weight_sum = 0.0
    for octave, cell_px in enumerate(cells_px):
        weight = float(cell_px) ** 0.5
        total += np.float32(weight) * (value_noise(ix0, iy0, w_px, h_px, cell_px, cell_px, key * 31 + octave) - 0.5)
        weight_sum += weight
    total *= np.float32(1.0 / weight_sum)
    return total


def feature_cell_rng(seed: int, stream: int, cx: int, cy: int) -> np.random.Generator:
    """The generator owned by one feature cell: the same structures whichever block asks for them."""
    return np.random.default_rng([seed, stream, cx + _CELL_INDEX_OFFSET, cy + _CELL_INDEX_OFFSET])


def _to_uint8(values: np.ndarray) -> np.ndarray:
    return np.clip(values * 255.0 + 0.5, 0.0, 255.0).astype(np.uint8)


def _soften(values: np.ndarray, sigma_um: float, um_per_px: float) -> np.ndarray:
    sigma_px = sigma_um / um_per_px
    return cv2.GaussianBlur(values, (0, 0), sigma_px, borderType=cv2.BORDER_REFLECT)


def _blur_pad_px(sigma_um: float, um_per_px: float) -> int:
    return int(math.ceil(4.0 * sigma_um / um_per_px)) + 1


# ---------------------------------------------------------------------------------------------------------------
# Grid: the printed fluorescent grid phantom of the paper's servo experiments.


class GridPhantom:
    """A laser-printed grid coated with fluorescent marker: bright squares between dark toner lines.

    Geometry (material frame, um): squares SQUARE_UM wide between lines LINE_UM thick, period PERIOD_UM. The origin
    is the centre of a square, so line centres lie at x = PERIOD_UM / 2 + k * PERIOD_UM (and the same in y) for every
    integer k; a line covers |x - centre| < LINE_UM / 2. Edges are ragged by toner (about 1 um, zero mean) and softened
    by the print (EDGE_SOFTNESS_UM), so widths measured at half height are the nominal ones. The marker coating is
    streaky and soaks into the paper, whose fibres (the lens-tissue texture, PAPER_FIBRE_DEPTH deep) are what a
    correlation can lock on inside a square: without them a square is nearly flat at 2 um resolution and the bundle's
    own fixed pattern would win. Toner adds fine grain.
    """

    SQUARE_UM = 237.0
    LINE_UM = 73.0
    PERIOD_UM = SQUARE_UM + LINE_UM
    EDGE_SOFTNESS_UM = 1.5
    EDGE_RAGGEDNESS_UM = 1.0
    MARKER_LEVEL = 0.8
    TONER_RESIDUAL = 0.07
    PAPER_FIBRE_DEPTH = 0.5
    _FIBRE_MEAN_SAMPLE_PX = 1024

    def __init__(self, seed: int, um_per_px: float = MAP_UM_PER_PX) -> None:
        self._seed = seed
        self._um_per_px = um_per_px
        self._paper = FibrePhantom(seed, um_per_px)
        # One fixed normalisation for every tile (a per-tile mean would leave seams).
        sample = self._paper.render_block(0, 0, self._FIBRE_MEAN_SAMPLE_PX, self._FIBRE_MEAN_SAMPLE_PX)
        self._paper_mean = float(sample.mean())

    @property
    def um_per_px(self) -> float:
        return self._um_per_px

    def _px(self, um: float) -> float:
        return um / self._um_per_px

    def render_block(self, ix0: int, iy0: int, w_px: int, h_px: int) -> np.ndarray:
        pad = _blur_pad_px(self.EDGE_SOFTNESS_UM, self._um_per_px)
        bx0, by0, bw, bh = ix0 - pad, iy0 - pad, w_px + 2 * pad, h_px + 2 * pad
        x_um = (bx0 + np.arange(bw)) * self._um_per_px
        y_um = (by0 + np.arange(bh)) * self._um_per_px
        half_period = self.PERIOD_UM / 2.0
        # Distance to the nearest line centre (line centres at half_period + k * PERIOD_UM).
        dist_x = np.abs(np.mod(x_um, self.PERIOD_UM) - half_period).astype(np.float32)
        dist_y = np.abs(np.mod(y_um, self.PERIOD_UM) - half_period).astype(np.float32)
        ragged_cell = self._px(6.0)
        key = self._seed * 1000
        ragged_x = value_noise(bx0, by0, bw, bh, ragged_cell, ragged_cell, key + _STREAM_GRID_EDGE_X) - 0.5
        ragged_y = value_noise(bx0, by0, bw, bh, ragged_cell, ragged_cell, key + _STREAM_GRID_EDGE_Y) - 0.5
        half_line_px = self._px(self.LINE_UM / 2.0)
        ragged_px = self._px(2.0 * self.EDGE_RAGGEDNESS_UM)
        # Coverage ramps over one pixel across the (ragged) edge: anti-aliased before the print softening.
        cover_v = np.clip(half_line_px + ragged_px * ragged_x - dist_x[None, :] / self._um_per_px + 0.5, 0.0, 1.0)
        cover_h = np.clip(half_line_px + ragged_px * ragged_y - dist_y[:, None] / self._um_per_px + 0.5, 0.0, 1.0)
        toner = cover_v + cover_h - cover_v * cover_h
        streaks = value_noise(bx0, by0, bw, bh, self._px(180.0), self._px(25.0), key + _STREAM_GRID_MARKER) - 0.5
        paper_cells = (self._px(2.0), self._px(5.0), self._px(12.0))
        paper = fractal_noise(bx0, by0, bw, bh, paper_cells, key + _STREAM_GRID_PAPER)
        grain = fractal_noise(bx0, by0, bw, bh, (self._px(1.5), self._px(4.0)), key + _STREAM_GRID_TONER)
        fibres = self._paper.render_block(bx0, by0, bw, bh).astype(np.float32) / self._paper_mean
        soak = 1.0 - self.PAPER_FIBRE_DEPTH + self.PAPER_FIBRE_DEPTH * fibres
        marker = self.MARKER_LEVEL * (1.0 + 0.18 * streaks + 0.22 * paper) * soak
        residual = self.TONER_RESIDUAL * (1.0 + 1.2 * grain)
        values = marker * (1.0 - toner * (1.0 - residual))
        values = _soften(values.astype(np.float32), self.EDGE_SOFTNESS_UM, self._um_per_px)
        return _to_uint8(values[pad : pad + h_px, pad : pad + w_px])


# ---------------------------------------------------------------------------------------------------------------
# Fibres: lens tissue paper stained with acriflavine.


def _curved_path_um(
    rng: np.random.Generator,
    centre_um: np.ndarray,
    length_um: float,
    step_um: float,
    turn_rad_per_step: float,
    curvature_per_um: float,
) -> np.ndarray:
    """A smooth random curve of the given length centred on centre_um: a heading random walk plus a steady bend."""
    steps = max(2, int(math.ceil(length_um / step_um)))
    heading = rng.uniform(0.0, 2.0 * math.pi)
    turns = rng.normal(0.0, turn_rad_per_step, steps) + curvature_per_um * step_um
    headings = heading + np.cumsum(turns)
    moves = step_um * np.stack([np.cos(headings), np.sin(headings)], axis=1)
    points = np.vstack([np.zeros((1, 2)), np.cumsum(moves, axis=0)])
    return points - points[steps // 2] + centre_um


@functools.lru_cache(maxsize=256)
def _fibre_cell(
    seed: int,
    stream: int,
    cx: int,
    cy: int,
    cell_um: float,
    mean_count: float,
    length_range_um: tuple[float, float],
    width_range_um: tuple[float, float],
    brightness_range: tuple[float, float],
) -> tuple[tuple[np.ndarray, float, float], ...]:
    """The fibres owned by one feature cell: (path um, width um, brightness) each. Cached: neighbouring blocks share."""
    rng = feature_cell_rng(seed, stream, cx, cy)
    fibres = []
    for _ in range(rng.poisson(mean_count)):
        centre = (np.array([cx, cy]) + rng.uniform(0.0, 1.0, 2)) * cell_um
        length = rng.uniform(*length_range_um)
        # Widths skew thin (log-uniform): in lens tissue fine fibrils outnumber thick fibres.
        width = math.exp(rng.uniform(math.log(width_range_um[0]), math.log(width_range_um[1])))
        brightness = rng.uniform(*brightness_range)
        path = _curved_path_um(
            rng, centre, length, step_um=6.0, turn_rad_per_step=0.05, curvature_per_um=rng.normal(0.0, 1.0 / 400.0)
        )
        path = path.astype(np.float32)
        path.setflags(write=False)
        fibres.append((path, width, brightness))
    return tuple(fibres)


class _FibreLayer:
    """Draws fibres of one feature-cell family into a padded block, additively across a few overwrite layers.

    Fluorescence from overlapping fibres adds up; drawing each fibre on its own canvas would be costly, so fibres are
    spread over LAYERS canvases (overwrite within one, sum across them). Each fibre is a wide dim stroke with a
    narrow bright core, the look of a stained cylinder seen from above. Strokes are drawn aliased (five times
    faster than anti-aliased) at sub-pixel positions; the phantom's edge softening smooths them.
    """

    LAYERS = 4
    _SUBPIXEL_BITS = 4

    def __init__(
        self,
        seed: int,
        stream: int,
        cell_um: float,
        mean_count: float,
        length_range_um: tuple[float, float],
        width_range_um: tuple[float, float],
        brightness_range: tuple[float, float],
    ) -> None:
        self._args = (seed, stream)
        self._cell_args = (cell_um, mean_count, length_range_um, width_range_um, brightness_range)
        self._cell_um = cell_um
        self._reach_um = length_range_um[1] / 2.0 + width_range_um[1]

    def draw(self, bx0: int, by0: int, bw: int, bh: int, um_per_px: float) -> np.ndarray:
        """Summed fibre fluorescence (float32, unit = one fibre of brightness 1) over the block."""
        x0_um, y0_um = bx0 * um_per_px, by0 * um_per_px
        x1_um, y1_um = (bx0 + bw) * um_per_px, (by0 + bh) * um_per_px
        cx_range = range(
            math.floor((x0_um - self._reach_um) / self._cell_um),
            math.floor((x1_um + self._reach_um) / self._cell_um) + 1,
        )
        cy_range = range(
            math.floor((y0_um - self._reach_um) / self._cell_um),
            math.floor((y1_um + self._reach_um) / self._cell_um) + 1,
        )
        layers = np.zeros((self.LAYERS, bh, bw), dtype=np.uint8)
        scale = (1 << self._SUBPIXEL_BITS) / um_per_px
        origin = np.array([x0_um, y0_um])
        for cy in cy_range:
            for cx in cx_range:
                for index, (path, width, brightness) in enumerate(_fibre_cell(*self._args, cx, cy, *self._cell_args)):
                    lo, hi = path.min(axis=0) - width, path.max(axis=0) + width
                    if hi[0] < x0_um or lo[0] > x1_um or hi[1] < y0_um or lo[1] > y1_um:
                        continue
                    points = np.round((path - origin) * scale).astype(np.int32)
                    # The layer is a property of the fibre, not of the block, so overlaps resolve alike everywhere.
                    layer = layers[(index + 3 * cx + 5 * cy) % self.LAYERS]
                    outer_px = max(1, round(width / um_per_px))
                    inner_px = max(1, round(0.45 * width / um_per_px))
                    cv2.polylines(
                        layer, [points], False, round(150 * brightness), outer_px, cv2.LINE_8, self._SUBPIXEL_BITS
                    )
                    cv2.polylines(
                        layer, [points], False, round(255 * brightness), inner_px, cv2.LINE_8, self._SUBPIXEL_BITS
                    )
        return layers.sum(axis=0, dtype=np.float32) * np.float32(1.0 / 255.0)


class FibrePhantom:
    """Lens tissue paper: many long, thin, curved, overlapping fibres of varying brightness on a dim background.

    Fibres (3-15 um wide, 80-420 um long) lie at every orientation and bend gently, so the texture has structure at
    all orientations and scales, which registration needs; the stain is uneven along them.
    """

    CELL_UM = 200.0
    FIBRES_PER_CELL = 22.0
    BACKGROUND = 0.07
    EDGE_SOFTNESS_UM = 0.5

    def __init__(self, seed: int, um_per_px: float = MAP_UM_PER_PX) -> None:
        self._seed = seed
        self._um_per_px = um_per_px
        self._fibres = _FibreLayer(
            seed,
            _STREAM_FIBRES,
            self.CELL_UM,
            self.FIBRES_PER_CELL,
            length_range_um=(80.0, 420.0),
            width_range_um=(3.0, 15.0),
            brightness_range=(0.2, 0.6),
        )

    @property
    def um_per_px(self) -> float:
        return self._um_per_px

    def render_block(self, ix0: int, iy0: int, w_px: int, h_px: int) -> np.ndarray:
        s = self._um_per_px
        pad = _blur_pad_px(self.EDGE_SOFTNESS_UM, s)
        bx0, by0, bw, bh = ix0 - pad, iy0 - pad, w_px + 2 * pad, h_px + 2 * pad
        key = self._seed * 1000
        fibres = self._fibres.draw(bx0, by0, bw, bh, s)
        stain = fractal_noise(bx0, by0, bw, bh, (8.0 / s, 30.0 / s, 90.0 / s), key + _STREAM_FIBRE_STAIN)
        background = self.BACKGROUND * (
            1.0 + 1.5 * fractal_noise(bx0, by0, bw, bh, (3.0 / s, 20.0 / s), key + _STREAM_FIBRE_BACKGROUND)
        )
        values = background + fibres * (1.0 + 0.6 * stain)
        values = _soften(values, self.EDGE_SOFTNESS_UM, s)
        return _to_uint8(values[pad : pad + h_px, pad : pad + w_px])


# ---------------------------------------------------------------------------------------------------------------
# Cells: acriflavine-stained soft tissue.


class CellPhantom:
    """Cell-like tissue: packed cells with stained cytoplasm and membranes, bright nuclei, ducts and collagen.

    Cells (about CELL_SPACING_UM across, 8-20 um) are the Voronoi regions of jittered lattice sites; each has its own
    cytoplasm stain, a membrane line at its boundary and a lumpy nucleus (2.2-4 um radius) around its site. Larger
    structures: dark lumens (ducts, 50-180 um) lined by a brighter epithelial rim, and sparse collagen strands.
    Stain intensity drifts over hundreds of um.
    """

    CELL_SPACING_UM = 13.0
    SITE_JITTER = 0.38  # of the spacing, so neighbouring sites never coincide
    LUMEN_CELL_UM = 400.0
    LUMEN_PROBABILITY = 0.6
    LUMEN_SEMI_AXES_UM = (25.0, 90.0)
    RIM_UM = 9.0
    EDGE_SOFTNESS_UM = 0.5

    def __init__(self, seed: int, um_per_px: float = MAP_UM_PER_PX) -> None:
        self._seed = seed
        self._um_per_px = um_per_px
        self._collagen = _FibreLayer(
            seed,
            _STREAM_COLLAGEN,
            300.0,
            6.0,
            length_range_um=(100.0, 400.0),
            width_range_um=(2.0, 6.0),
            brightness_range=(0.2, 0.45),
        )

    @property
    def um_per_px(self) -> float:
        return self._um_per_px

    def render_block(self, ix0: int, iy0: int, w_px: int, h_px: int) -> np.ndarray:
        s = self._um_per_px
        # A pixel's nearest site is at most (0.5 + SITE_JITTER) * sqrt(2) spacings away: sites that far outside the
        # block decide the Voronoi cells near its edge.
        pad = (
            int(math.ceil((0.5 + self.SITE_JITTER) * math.sqrt(2.0) * self.CELL_SPACING_UM / s))
            + 2
            + _blur_pad_px(self.EDGE_SOFTNESS_UM, s)
        )
        bx0, by0, bw, bh = ix0 - pad, iy0 - pad, w_px + 2 * pad, h_px + 2 * pad
        key = self._seed * 1000
        values = self._cells(bx0, by0, bw, bh, key)
        stain = fractal_noise(bx0, by0, bw, bh, (60.0 / s, 200.0 / s), key + _STREAM_CELL_STAIN)
        values *= 1.0 + 0.5 * stain
        self._apply_lumens(values, bx0, by0, bw, bh)
        values += self._collagen.draw(bx0, by0, bw, bh, s)
        values = _soften(values, self.EDGE_SOFTNESS_UM, s)
        return _to_uint8(values[pad : pad + h_px, pad : pad + w_px])

    def _cells(self, bx0: int, by0: int, bw: int, bh: int, key: int) -> np.ndarray:
        s = self._um_per_px
        spacing = self.CELL_SPACING_UM
        i = np.arange(math.floor(bx0 * s / spacing) - 1, math.floor((bx0 + bw) * s / spacing) + 2)
        j = np.arange(math.floor(by0 * s / spacing) - 1, math.floor((by0 + bh) * s / spacing) + 2)
        ii, jj = np.meshgrid(i, j)
        site_key = key + _STREAM_CELL_SITES
        jitter = self.SITE_JITTER * 2.0
        site_x_px = ((ii + 0.5 + jitter * (lattice_uniform(ii, jj, site_key) - 0.5)) * spacing / s - bx0).ravel()
        site_y_px = ((jj + 0.5 + jitter * (lattice_uniform(ii, jj, site_key + 1) - 0.5)) * spacing / s - by0).ravel()
        cyto = 0.22 + 0.22 * lattice_uniform(ii, jj, site_key + 2).ravel()
        membrane = 0.35 + 0.25 * lattice_uniform(ii, jj, site_key + 3).ravel()
        nucleus_radius_um = 2.2 + 1.8 * lattice_uniform(ii, jj, site_key + 4).ravel()
        nucleus_level = 0.65 + 0.35 * lattice_uniform(ii, jj, site_key + 5).ravel()
        col = np.round(site_x_px).astype(np.intp)
        row = np.round(site_y_px).astype(np.intp)
        inside = (col >= 0) & (col < bw) & (row >= 0) & (row < bh)
        col, row = col[inside], row[inside]
        cyto, membrane = cyto[inside], membrane[inside]
        nucleus_radius_um, nucleus_level = nucleus_radius_um[inside], nucleus_level[inside]
        not_site = np.ones((bh, bw), dtype=np.uint8)
        not_site[row, col] = 0
        dist_px, labels = cv2.distanceTransformWithLabels(
            not_site, cv2.DIST_L2, cv2.DIST_MASK_PRECISE, labelType=cv2.DIST_LABEL_PIXEL
        )
        # Every site pixel has its own label; per-cell attributes are re-indexed by label, then looked up per pixel.
        cell_of_label = np.zeros(labels.max() + 1, dtype=np.intp)
        cell_of_label[labels[row, col]] = np.arange(len(col))
        texture = fractal_noise(bx0, by0, bw, bh, (1.2 / s, 3.0 / s), key + _STREAM_CELL_TEXTURE)
        values = cyto[cell_of_label][labels]
        values *= 1.0 + 0.8 * texture
        boundary = np.zeros((bh, bw), dtype=bool)
        differs_x = labels[:, 1:] != labels[:, :-1]
        differs_y = labels[1:, :] != labels[:-1, :]
        boundary[:, 1:] |= differs_x
        boundary[:, :-1] |= differs_x
        boundary[1:, :] |= differs_y
        boundary[:-1, :] |= differs_y
        values[boundary] = membrane[cell_of_label][labels[boundary]]
        radius_px = (nucleus_radius_um / s)[cell_of_label][labels]
        radius_px *= 1.0 + 0.5 * texture
        nucleus = np.clip(radius_px - dist_px + 0.5, 0.0, 1.0)
        chromatin = nucleus_level[cell_of_label][labels]
        chromatin *= 1.0 + 0.9 * texture
        return (values + (chromatin - values) * nucleus).astype(np.float32)

    def _apply_lumens(self, values: np.ndarray, bx0: int, by0: int, bw: int, bh: int) -> None:
        """Ducts: dark inside, a brighter epithelial rim around, drawn where they reach the block."""
        s = self._um_per_px
        cell_um = self.LUMEN_CELL_UM
        reach_um = self.LUMEN_SEMI_AXES_UM[1] + self.RIM_UM
        x0_um, y0_um, x1_um, y1_um = bx0 * s, by0 * s, (bx0 + bw) * s, (by0 + bh) * s
        for cy in range(math.floor((y0_um - reach_um) / cell_um), math.floor((y1_um + reach_um) / cell_um) + 1):
            for cx in range(math.floor((x0_um - reach_um) / cell_um), math.floor((x1_um + reach_um) / cell_um) + 1):
                rng = feature_cell_rng(self._seed, _STREAM_LUMENS, cx, cy)
                if rng.uniform() > self.LUMEN_PROBABILITY:
                    continue
                centre = (np.array([cx, cy]) + rng.uniform(0.15, 0.85, 2)) * cell_um
                semi_a, semi_b = np.sort(rng.uniform(*self.LUMEN_SEMI_AXES_UM, 2))[::-1]
                angle = rng.uniform(0.0, math.pi)
                c0 = max(0, math.floor((centre[0] - reach_um) / s) - bx0)
                c1 = min(bw, math.ceil((centre[0] + reach_um) / s) - bx0 + 1)
                r0 = max(0, math.floor((centre[1] - reach_um) / s) - by0)
                r1 = min(bh, math.ceil((centre[1] + reach_um) / s) - by0 + 1)
                if c0 >= c1 or r0 >= r1:
                    continue
                dx = ((bx0 + np.arange(c0, c1)) * s - centre[0])[None, :]
                dy = ((by0 + np.arange(r0, r1)) * s - centre[1])[:, None]
                along = dx * math.cos(angle) + dy * math.sin(angle)
                across = -dx * math.sin(angle) + dy * math.cos(angle)
                radius = np.sqrt((along / semi_a) ** 2 + (across / semi_b) ** 2)
                # Distance outside the lumen edge, approximately in um (exact on the axes).
                outside_um = (radius - 1.0) * semi_b
                region = values[r0:r1, c0:c1]
                lumen = np.clip(0.5 - outside_um / s, 0.0, 1.0)
                rim = np.clip(1.0 - np.abs(outside_um - self.RIM_UM / 2.0) / (self.RIM_UM / 2.0), 0.0, 1.0)
                region *= (1.0 - lumen) * (1.0 + 0.8 * rim)
                region += 0.03 * lumen


# ---------------------------------------------------------------------------------------------------------------
# Image: a user-supplied picture of tissue at a known scale.


class ImagePhantom:
    """A grayscale image placed with its centre on the material origin; beyond it, a dim constant.

    The map keeps the image's own scale unless that is finer than MAP_UM_PER_PX, in which case the image is
    area-averaged once down to the map scale (a 2 um probe cannot see finer detail, and the renderer's cost grows
    with the square of the map's resolution).
    """

    OUTSIDE_LEVEL = 0.05

    def __init__(self, image: np.ndarray, image_um_per_px: float) -> None:
        if not (math.isfinite(image_um_per_px) and image_um_per_px > 0):
            raise ValueError(f"image phantom: image_um_per_px must be a positive number, got {image_um_per_px!r}")
        gray = _normalised_gray(image)
        if image_um_per_px < MAP_UM_PER_PX:
            factor = image_um_per_px / MAP_UM_PER_PX
            size = (max(1, round(gray.shape[1] * factor)), max(1, round(gray.shape[0] * factor)))
            scale_x, scale_y = gray.shape[1] / size[0], gray.shape[0] / size[1]
            gray = cv2.resize(gray, size, interpolation=cv2.INTER_AREA)
            # Rounding the size changes the scale slightly; keep it exact per axis by tracking the true scale.
            self._um_per_px = MAP_UM_PER_PX
            self._image_um_per_px = (image_um_per_px * scale_x, image_um_per_px * scale_y)
        else:
            self._um_per_px = image_um_per_px
            self._image_um_per_px = (image_um_per_px, image_um_per_px)
        self._image = _to_uint8(gray)

    @classmethod
    def from_file(cls, path: Path, image_um_per_px: float | None) -> ImagePhantom:
        if image_um_per_px is None:
            raise ValueError(f"image phantom {path}: image_um_per_px is required (the image's scale, um per pixel)")
        return cls(_read_image(path), image_um_per_px)

    @property
    def um_per_px(self) -> float:
        return self._um_per_px

    def render_block(self, ix0: int, iy0: int, w_px: int, h_px: int) -> np.ndarray:
        rows, cols = self._image.shape
        sx, sy = self._image_um_per_px
        # Map pixel (ix, iy) -> material (ix s, iy s) -> image pixel (ix s / sx + (cols-1)/2, ...).
        kx, ky = self._um_per_px / sx, self._um_per_px / sy
        to_image = np.array([[kx, 0.0, ix0 * kx + (cols - 1) / 2.0], [0.0, ky, iy0 * ky + (rows - 1) / 2.0]])
        return cv2.warpAffine(
            self._image,
            to_image,
            (w_px, h_px),
            flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
            borderMode=cv2.BORDER_CONSTANT,
            borderValue=round(255 * self.OUTSIDE_LEVEL),
        )


def _read_image(path: Path) -> np.ndarray:
    if not path.is_file():
        raise ValueError(f"image phantom {path}: file not found")
    if path.suffix.lower() in (".tif", ".tiff"):
        return tifffile.imread(path)
    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED | cv2.IMREAD_ANYDEPTH)
    if image is None:
        raise ValueError(f"image phantom {path}: not an image OpenCV can read")
    return image


def _normalised_gray(image: np.ndarray) -> np.ndarray:
    """Float32 in [0, 1]: integer images by their type's range; float images as they are if already within [0, 1],
    else scaled by their maximum (arbitrary units); colour averaged."""
    array = np.asarray(image)
    if array.ndim == 3 and array.shape[2] in (3, 4):
        full_scale = _full_scale(array)
        array = array[:, :, :3].astype(np.float32).mean(axis=2)
    elif array.ndim == 2 and min(array.shape) >= 2:
        full_scale = _full_scale(array)
    else:
        raise ValueError(f"image phantom: expected a 2-D grayscale or colour image, got shape {array.shape}")
    return np.nan_to_num(array.astype(np.float32) / np.float32(full_scale)).clip(0.0, 1.0)


def _full_scale(array: np.ndarray) -> float:
    if array.dtype.kind in "ui":
        return float(np.iinfo(array.dtype).max)
    if array.dtype.kind == "f":
        peak = float(np.nanmax(array))
        if not math.isfinite(peak) or peak <= 0:
            raise ValueError("image phantom: a float image needs a finite positive maximum")
        return max(peak, 1.0) if float(np.nanmin(array)) >= 0.0 else peak
    raise ValueError(f"image phantom: unsupported pixel type {array.dtype}")


PROCEDURAL_PHANTOMS: dict[str, Callable[[int], TileSource]] = {
    "grid": GridPhantom,
    "fibres": FibrePhantom,
    "cells": CellPhantom,
}
