"""The fibre bundle's fixed optical pattern on the camera: where its cores are, what each transmits, how each glows.

A coherent bundle samples the tissue image at its cores and relays one value per core to the proximal face, where
the camera sees each core as a small Gaussian spot (its guided mode) on dark cladding: the honeycomb. Everything
here is fixed for a given bundle and camera, computed once, so a frame costs only one gather of per-core values.

Camera pixel convention: pixel (row r, column c) has its centre at (c, r); the bundle is centred on the frame at
((camera_px - 1) / 2, (camera_px - 1) / 2). Core offsets are (dc, dr) = (column, row) from that centre.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
import scipy.sparse
from scipy.spatial import cKDTree

from engine.config import ProbeProfile

# A real bundle's packing is hexagonal but not perfect; FujikuraHD1.tif shows cores displaced by a few % of the pitch.
CORE_JITTER_PER_SPACING = 0.06
# The guided mode's spot on the camera, FWHM relative to the core pitch: FujikuraHD1.tif shows about 2.5 px at
# 5.2 px pitch (its mean over the disc is 0.43 of its core peaks; this gives 0.40).
MODE_FWHM_PER_SPACING = 0.5
# Core-to-core differences in coupling and transmission (relative standard deviation), and in autofluorescence.
# The transmission multiplies the tissue's light core by core and stays with the bundle while the tissue moves; the
# darkfield does not remove it (it removes the autofluorescence). Measured on the three evenly lit real bundles in
# shared/data/pyfibrebundle by a least-squares fit of one Gaussian spot per core plus a constant, each core over the
# median of the cores within 5 pitches (robust sigma): FujikuraHD1.tif 0.17, raw_example_calib.tif 0.13,
# tissue_paper_back.tif 0.145. The same fit reads 0.14 on this simulator's flats (mean of 32 frames) for the 0.12 set
# here, so the real bundles' spread is about this one's. After the honeycomb filter the real (widefield) images are
# evener than the simulator's (1.7-4.7 % against 7.9 % at 200 px): they carry light between the cores (the fit's
# constant, 0.3 to 4 times a core's amplitude) that dilutes the pattern; a confocal probe's slit rejects most of it.
TRANSMISSION_SPREAD = 0.12
AUTOFLUORESCENCE_SPREAD = 0.3
# Fraction of a core's light that couples into its neighbours along the bundle.
CROSSTALK = 0.04
# Neighbours are the cores closer than this many pitches (the six nearest, allowing for jitter).
NEIGHBOUR_RADIUS_PER_SPACING = 1.3

# Cores of a bundle image closer to its disc's edge than this fraction of the radius are not used: the edge cuts
# and vignettes them.
PATTERN_USABLE_RADIUS = 0.96

_FWHM_PER_SIGMA = 2.0 * math.sqrt(2.0 * math.log(2.0))
_GATHER_ROW = 256  # per-core values are laid out in rows of this length for cv2.remap (its sources are < 32768 wide)
_SEED_STREAM = 0xB0DE


class BundleOptics:
    """The bundle as the camera sees it; fixed after construction.

    core_offsets_px: (N, 2) float32 (dc, dr) of each core's centre from the bundle centre, camera px.
    coupling: (N, N) light leaving core k per unit of tissue light entering core j: transmission and cross-talk.
    autofluorescence: (N,) float32 each core's own glow relative to the bundle's mean (mean 1).
    core_of_pixel: (camera_px, camera_px) int32 core whose spot covers each pixel, N where only cladding or
        nothing is seen.
    mode_weight: (camera_px, camera_px) float32 that core's mode intensity at the pixel (1 at a core centre that
        falls on a pixel centre), 0 where no core.
    """

    def __init__(
        self,
        camera_px: int,
        core_offsets_px: np.ndarray,
        coupling: scipy.sparse.csr_matrix,
        autofluorescence: np.ndarray,
        core_of_pixel: np.ndarray,
        mode_weight: np.ndarray,
    ) -> None:
        self.camera_px = camera_px
        self.core_offsets_px = core_offsets_px
        self.coupling = coupling
        self.autofluorescence = autofluorescence
        self.core_of_pixel = core_of_pixel
        self.mode_weight = mode_weight
        # The per-frame gather is a nearest-neighbour remap from per-core values laid out in rows.
        column = (core_of_pixel % _GATHER_ROW).astype(np.float32)
        row = (core_of_pixel // _GATHER_ROW).astype(np.float32)
        self._gather_map, _ = cv2.convertMaps(column, row, cv2.CV_16SC2, nninterpolation=True)
        self._gather_source = np.zeros((self.cores // _GATHER_ROW + 1, _GATHER_ROW), dtype=np.float32)

    @property
    def cores(self) -> int:
        return len(self.core_offsets_px)

    @property
    def centre_px(self) -> float:
        return (self.camera_px - 1) / 2.0

    def spread(self, core_values: np.ndarray, out: np.ndarray) -> np.ndarray:
        """Camera image (float32, into out) of cores glowing with core_values (N,): each core's value on its spot."""
        self._gather_source.ravel()[: self.cores] = core_values
        cv2.remap(self._gather_source, self._gather_map, None, cv2.INTER_NEAREST, dst=out)
        return cv2.multiply(out, self.mode_weight, dst=out)


def build_bundle_optics(probe: ProbeProfile, seed: int, core_pattern: np.ndarray | None = None) -> BundleOptics:
    """The bundle of a probe: a jittered hexagonal lattice, or the cores of a real bundle image (core_pattern).

    core_pattern: an image of an evenly lit real bundle (e.g. FujikuraHD1.tif); its cores, their relative brightness
    and their irregular packing are used, rescaled to the probe's core spacing (see cores_from_bundle_image).
    """
    rng = np.random.default_rng([seed, _SEED_STREAM])
    spacing_px = probe.camera_core_spacing_px
    radius_px = probe.bundle_diameter_px / 2.0
    if core_pattern is None:
        offsets = hex_lattice_offsets(radius_px, spacing_px, rng)
        transmission = np.clip(rng.normal(1.0, TRANSMISSION_SPREAD, len(offsets)), 0.5, 1.5)
    else:
        offsets, transmission = cores_from_bundle_image(core_pattern, spacing_px, radius_px)
    offsets, transmission = _row_major(offsets, transmission, spacing_px)
    glow = np.clip(rng.lognormal(0.0, AUTOFLUORESCENCE_SPREAD, len(offsets)), 0.2, 5.0)
    glow /= glow.mean()
    coupling = _coupling_matrix(offsets, transmission, spacing_px)
    core_of_pixel, mode_weight = _camera_spots(offsets, spacing_px, probe.camera_px)
    return BundleOptics(
        camera_px=probe.camera_px,
        core_offsets_px=offsets.astype(np.float32),
        coupling=coupling,
        autofluorescence=glow.astype(np.float32),
        core_of_pixel=core_of_pixel,
        mode_weight=mode_weight,
    )


def hex_lattice_offsets(radius_px: float, spacing_px: float, rng: np.random.Generator) -> np.ndarray:
    """Core centres of a jittered hexagonal lattice (random orientation and phase) filling a disc, (N, 2) px."""
    angle = rng.uniform(0.0, math.pi / 3.0)
    a1 = spacing_px * np.array([math.cos(angle), math.sin(angle)])
    a2 = spacing_px * np.array([math.cos(angle + math.pi / 3.0), math.sin(angle + math.pi / 3.0)])
    reach = int(math.ceil(2.0 * radius_px / spacing_px)) + 2
    i, j = np.meshgrid(np.arange(-reach, reach + 1), np.arange(-reach, reach + 1))
    phase = rng.uniform(0.0, 1.0, 2)
    points = (i.ravel()[:, None] + phase[0]) * a1 + (j.ravel()[:, None] + phase[1]) * a2
    points += rng.normal(0.0, CORE_JITTER_PER_SPACING * spacing_px, points.shape)
    return points[np.hypot(points[:, 0], points[:, 1]) <= radius_px]


def cores_from_bundle_image(image: np.ndarray, spacing_px: float, radius_px: float) -> tuple[np.ndarray, np.ndarray]:
    """Core centres (N, 2) and relative transmissions (N,) of a real bundle image, rescaled to spacing_px.

    The image's own pitch is measured from its spectrum, cores are its local maxima inside the lit disc, and the
    pattern is scaled about the disc's centre. A real bundle usually holds fewer cores than the probe's nominal
    disc at its nominal pitch; the missing outer ring is filled by repeating the pattern's central square, and
    cores that would crowd each other at the repeat's seams are dropped.
    """
    gray = np.asarray(image, dtype=np.float32)
    if gray.ndim != 2 or min(gray.shape) < 64:
        raise ValueError(f"core_pattern: expected a 2-D bundle image at least 64 px a side, got shape {gray.shape}")
    centre, disc_radius = _lit_disc(gray)
    image_spacing = _lattice_spacing(gray, centre, disc_radius)
    window = max(3, 2 * int(round(0.3 * image_spacing)) + 1)
    smooth = cv2.GaussianBlur(gray, (0, 0), max(0.5, 0.15 * image_spacing))
    peaks = (smooth >= cv2.dilate(smooth, np.ones((window, window), np.uint8))) & (smooth > 0)
    rows, cols = np.nonzero(peaks)
    positions = np.stack([cols, rows], axis=1).astype(np.float64) - centre
    brightness = smooth[rows, cols]
    keep = np.hypot(positions[:, 0], positions[:, 1]) < PATTERN_USABLE_RADIUS * disc_radius
    positions, brightness = positions[keep], brightness[keep]
    keep = brightness > 0.3 * np.median(brightness)
    positions, brightness = positions[keep], brightness[keep]
    if len(positions) < 100:
        raise ValueError(f"core_pattern: found only {len(positions)} cores in the image; is it an evenly lit bundle?")
    positions *= spacing_px / image_spacing
    transmission = brightness / np.median(brightness)
    pattern_radius = PATTERN_USABLE_RADIUS * disc_radius * spacing_px / image_spacing
    if pattern_radius < radius_px:
        positions, transmission = _repeat_square(positions, transmission, pattern_radius, radius_px, spacing_px)
    inside = np.hypot(positions[:, 0], positions[:, 1]) <= radius_px
    return positions[inside], np.clip(transmission[inside], 0.3, 2.0)


def _lit_disc(gray: np.ndarray) -> tuple[np.ndarray, float]:
    """Centre (x, y) and radius of the bundle's lit disc: the largest bright region of the smoothed image."""
    smooth = cv2.GaussianBlur(gray, (0, 0), 4.0)
    scaled = cv2.normalize(smooth, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    _, mask = cv2.threshold(scaled, 0, 255, cv2.THRESH_BINARY + cv2.THRESH_OTSU)
    count, labels, stats, centroids = cv2.connectedComponentsWithStats(mask)
    if count < 2:
        raise ValueError("core_pattern: no lit bundle disc found in the image")
    largest = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    return centroids[largest], math.sqrt(stats[largest, cv2.CC_STAT_AREA] / math.pi)


def _lattice_spacing(gray: np.ndarray, centre: np.ndarray, disc_radius: float) -> float:
    """Core pitch (px) from the first ring of the spectrum of the disc's central square: pitch = 2 / (sqrt(3) f)."""
    half = int(disc_radius / math.sqrt(2.0)) // 2 * 2
    cx, cy = int(round(centre[0])), int(round(centre[1]))
    region = gray[cy - half : cy + half, cx - half : cx + half]
    region = (region - region.mean()) * np.outer(np.hanning(region.shape[0]), np.hanning(region.shape[1]))
    magnitude = np.abs(np.fft.fftshift(np.fft.fft2(region)))
    size = region.shape[0]
    y, x = np.indices(magnitude.shape)
    radius = np.rint(np.hypot(x - size // 2, y - size // 2)).astype(np.intp)
    profile = np.bincount(radius.ravel(), magnitude.ravel()) / np.maximum(np.bincount(radius.ravel()), 1)

    def ring_of_pitch(pitch_px: float) -> float:
        return 2.0 * size / (math.sqrt(3.0) * pitch_px)

    # Pitches from a quarter of the square down to 2.4 px (the Nyquist limit); weighting by frequency flattens the
    # 1/f fall of any shading, so the lattice's narrow ring wins.
    low, high = int(ring_of_pitch(size / 4.0)) + 1, int(ring_of_pitch(2.4))
    rings = np.arange(low, high)
    peak = int(rings[np.argmax(profile[low:high] * rings)])
    return 2.0 / (math.sqrt(3.0) * peak / size)


def _repeat_square(
    positions: np.ndarray, transmission: np.ndarray, pattern_radius: float, radius_px: float, spacing_px: float
) -> tuple[np.ndarray, np.ndarray]:
    half = pattern_radius / math.sqrt(2.0)
    in_square = (np.abs(positions[:, 0]) < half) & (np.abs(positions[:, 1]) < half)
    tile_points, tile_transmission = positions[in_square], transmission[in_square]
    period = 2.0 * half
    copies = int(math.ceil(radius_px / period)) + 1
    placed = [positions]
    placed_transmission = [transmission]
    for ky in range(-copies, copies + 1):
        for kx in range(-copies, copies + 1):
            if kx == 0 and ky == 0:
                continue
            shifted = tile_points + np.array([kx, ky]) * period
            outside = np.hypot(shifted[:, 0], shifted[:, 1]) > pattern_radius
            placed.append(shifted[outside])
            placed_transmission.append(tile_transmission[outside])
    all_points = np.vstack(placed)
    all_transmission = np.concatenate(placed_transmission)
    keep = np.ones(len(all_points), dtype=bool)
    for i, j in sorted(cKDTree(all_points).query_pairs(0.6 * spacing_px)):
        if keep[i] and keep[j]:
            keep[j] = False
    return all_points[keep], all_transmission[keep]


def _row_major(offsets: np.ndarray, transmission: np.ndarray, spacing_px: float) -> tuple[np.ndarray, np.ndarray]:
    """Cores ordered by row then column, so neighbours are close in memory for the per-frame sparse products."""
    order = np.lexsort((offsets[:, 0], np.floor(offsets[:, 1] / spacing_px)))
    return offsets[order], transmission[order]


def _coupling_matrix(offsets: np.ndarray, transmission: np.ndarray, spacing_px: float) -> scipy.sparse.csr_matrix:
    n = len(offsets)
    pairs = cKDTree(offsets).query_pairs(NEIGHBOUR_RADIUS_PER_SPACING * spacing_px, output_type="ndarray")
    rows = np.concatenate([pairs[:, 0], pairs[:, 1]])
    cols = np.concatenate([pairs[:, 1], pairs[:, 0]])
    adjacency = scipy.sparse.csr_matrix((np.ones(len(rows)), (rows, cols)), shape=(n, n))
    neighbours = np.maximum(np.asarray(adjacency.sum(axis=1)).ravel(), 1.0)
    mixing = (1.0 - CROSSTALK) * scipy.sparse.identity(n, format="csr") + scipy.sparse.diags(
        CROSSTALK / neighbours
    ) @ adjacency
    return (scipy.sparse.diags(transmission) @ mixing).tocsr().astype(np.float32)


def _camera_spots(offsets: np.ndarray, spacing_px: float, camera_px: int) -> tuple[np.ndarray, np.ndarray]:
    """Nearest core of every pixel and that core's mode intensity there (pixel-integrated Gaussian spot)."""
    centre = (camera_px - 1) / 2.0
    rows, cols = np.indices((camera_px, camera_px))
    pixel_offsets = np.stack([cols.ravel() - centre, rows.ravel() - centre], axis=1)
    distance, nearest = cKDTree(offsets).query(pixel_offsets, distance_upper_bound=spacing_px)
    covered = np.isfinite(distance)
    core_of_pixel = np.where(covered, nearest, len(offsets)).astype(np.int32).reshape(camera_px, camera_px)
    sigma_px = MODE_FWHM_PER_SPACING * spacing_px / _FWHM_PER_SIGMA
    # A pixel integrates the spot over its area: for a Gaussian that adds the pixel's variance (1/12) to the spot's.
    variance = sigma_px**2 + 1.0 / 12.0
    weight = np.where(covered, np.exp(-(np.where(covered, distance, 0.0) ** 2) / (2.0 * variance)), 0.0)
    return core_of_pixel, weight.astype(np.float32).reshape(camera_px, camera_px)
