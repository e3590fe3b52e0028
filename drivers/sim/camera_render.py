"""Raw camera frames of the simulated fibre-bundle endomicroscope: what the probe sees of the tissue.

Per frame: the tissue under the probe is blurred to the probe's optical resolution and smeared along the probe's
path during the exposure (one separable filter in a frame aligned with the motion), sampled at each core's point on
the tissue, passed through the bundle (per-core transmission, cross-talk), spread onto the camera as the cores'
spots, joined by the bundle's own autofluorescence, and exposed with shot and read noise.

Orientation: the probe image is rotated by phi relative to the drive axes. A camera pixel at offset (dc, dr) px
(column, row) from the bundle centre sees the tissue point
    tissue_xy = probe_centre_xy + um_per_camera_px * R(phi) @ [dc, dr]
    R(phi) = [[cos phi, sin phi], [-sin phi, cos phi]]
(the paper's image-to-drive mapping). With phi = 0, moving the probe +x moves the image content -x.

State: a renderer's only state is its frame counter, which numbers the frames (tissue or darkfield) it has
exposed. Frame n's noise is a function of (seed, n) alone, so the same seed and the same sequence of calls give
bit-identical frames.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
from scipy.special import ndtr

from drivers.sim.bundle_optics import BundleOptics, build_bundle_optics
from drivers.sim.config import SimulationConfig
from drivers.sim.tissue import TissueMap
from engine.config import ProbeProfile

_FWHM_PER_SIGMA = 2.0 * math.sqrt(2.0 * math.log(2.0))
# Paths shorter than this (map px) are not smeared: the optical blur already spreads a point over several pixels.
_MIN_SMEAR_PX = 0.25
_KERNEL_SIGMAS = 3.5
RENDER_AHEAD_S = 0.15
"""How far ahead of the probe (in time at its present speed) tissue is asked for: a tile takes 10-50 ms to make,
and turning into a new row of tiles can ask for three or four at once."""
_NOISE_STREAM = 0x0015E
_NOISE_SLOT_STREAM = 1
NOISE_BANK_SLOTS = 8
"""Consecutive frames that share no noise values (each slot holds 2 frames' worth: 3.3 MB at 640 x 640 px)."""
_CORE_MAP_ROW = 256


class BundleCameraRenderer:
    """Renders raw frames for one probe and bundle; the bundle's pattern is fixed by the seed (or core_pattern)."""

    def __init__(
        self, probe: ProbeProfile, sim: SimulationConfig, seed: int, core_pattern: np.ndarray | None = None
    ) -> None:
        self._probe = probe
        self._optics: BundleOptics = build_bundle_optics(probe, seed, core_pattern)
        full_scale = float(2**sim.bit_depth - 1)
        self._full_scale = full_scale
        self._frame_depth = cv2.CV_8U if sim.bit_depth == 8 else cv2.CV_16U
        self._clip_to_full_scale = sim.bit_depth not in (8, 16)
        # Tissue samples arrive as 0..255; coupling_dn turns them into camera DN leaving each core.
        self._coupling_dn = (self._optics.coupling * (sim.signal_level * full_scale / 255.0)).astype(np.float32)
        self._glow_dn = (self._optics.autofluorescence * (sim.background_level * full_scale)).astype(np.float32)
        self._dark_dn = sim.dark_offset * full_scale
        self._shot_variance_per_dn = full_scale / sim.photons_full_scale
        self._read_variance_dn2 = (sim.read_noise * full_scale) ** 2
        self._sigma_um = probe.resolution_um / _FWHM_PER_SIGMA
        self._core_reach_px = float(np.hypot(*self._optics.core_offsets_px.T).max())
        # Tissue a frame reads around the probe centre: the cores' reach plus the optical blur's.
        self._view_reach_um = self._core_reach_px * probe.um_per_camera_px + _KERNEL_SIGMAS * self._sigma_um
        self._exposure_s = sim.exposure_s
        shape = (probe.camera_px, probe.camera_px)
        self._noise = _NoiseBank(seed, shape)
        self._signal = np.empty(shape, dtype=np.float32)
        self._sigma = np.empty(shape, dtype=np.float32)
        # Core offsets laid out as a 2-channel image (cv2.remap needs maps narrower than 32768 px), padded with
        # cores at the centre whose samples are dropped.
        rows = self._optics.cores // _CORE_MAP_ROW + 1
        offsets = np.zeros((rows * _CORE_MAP_ROW, 2), dtype=np.float32)
        offsets[: self._optics.cores] = self._optics.core_offsets_px
        self._core_offsets = offsets.reshape(rows, _CORE_MAP_ROW, 2)
        self._core_map = np.empty_like(self._core_offsets)
        self._frame_index = 0

    @property
    def optics(self) -> BundleOptics:
        """The bundle pattern (ground truth of the simulation: for tests and metrics, not for the engine)."""
        return self._optics

    @property
    def frames_rendered(self) -> int:
        return self._frame_index

    def render(
        self, tissue: TissueMap, start_um: tuple[float, float], end_um: tuple[float, float], phi_rad: float
    ) -> np.ndarray:
        """The raw frame of a probe whose centre moved from start_um to end_um (material frame) while exposed."""
        start = _finite_xy("start_um", start_um)
        end = _finite_xy("end_um", end_um)
        if not math.isfinite(phi_rad):
            raise ValueError(f"phi_rad must be finite, got {phi_rad!r}")
        path_um = float(np.hypot(*(end - start)))
        if path_um > self._probe.fov_um:
            raise ValueError(
                f"exposure path of {path_um:.1f} um exceeds the {self._probe.fov_um:g} um field of view: "
                "start_um and end_um must bracket one exposure"
            )
        tissue_at_cores = self._sample_cores(tissue, start, end, phi_rad)
        self._ask_for_tissue_ahead(tissue, start, end, path_um)
        return self._expose(self._coupling_dn @ tissue_at_cores + self._glow_dn)

    def _ask_for_tissue_ahead(self, tissue: TissueMap, start: np.ndarray, end: np.ndarray, path_um: float) -> None:
        """Ask the map for the tissue around the probe that it can reach within RENDER_AHEAD_S at its present speed
        (used when the map makes tiles in the background). Every direction: a spiral scan turns too tightly for a
        straight look ahead."""
        if path_um == 0.0:
            return
        ahead_um = path_um * RENDER_AHEAD_S / self._exposure_s
        tissue.render_ahead(float(end[0]), float(end[1]), self._view_reach_um + ahead_um)

    def render_darkfield(self) -> np.ndarray:
        """A frame with no tissue signal: the bundle's autofluorescence and the camera's noise."""
        return self._expose(self._glow_dn)

    def _sample_cores(self, tissue: TissueMap, start: np.ndarray, end: np.ndarray, phi_rad: float) -> np.ndarray:
        """Tissue fluorescence (0..255) at each core, blurred by the optics and averaged along the exposure path."""
        map_um = tissue.um_per_px
        centre_px = (start + end) / 2.0 / map_um
        path_px = (end - start) / map_um
        smear_px = float(np.hypot(*path_px))
        sigma_px = self._sigma_um / map_um
        # Work in a frame whose u axis runs along the motion: the smear is then a 1-D box, separable from the blur.
        if smear_px >= _MIN_SMEAR_PX:
            along = path_px / smear_px
        else:
            along, smear_px = np.array([1.0, 0.0]), 0.0
        across = np.array([-along[1], along[0]])
        kernel_u = _smeared_gaussian(smear_px, sigma_px)
        kernel_v = _smeared_gaussian(0.0, sigma_px)
        reach_px = self._core_reach_px * self._probe.um_per_camera_px / map_um + 2.0
        half_u = int(math.ceil(reach_px)) + len(kernel_u) // 2
        half_v = int(math.ceil(reach_px)) + len(kernel_v) // 2
        if smear_px == 0.0:
            ix0, iy0 = math.floor(centre_px[0]) - half_u, math.floor(centre_px[1]) - half_v
            work = tissue.patch_px(ix0, iy0, 2 * half_u + 2, 2 * half_v + 2)
            work_centre = centre_px - (ix0, iy0)
        else:
            work, work_centre = self._motion_aligned_patch(tissue, centre_px, along, across, half_u, half_v)
        blurred = cv2.sepFilter2D(work, cv2.CV_32F, kernel_u, kernel_v, borderType=cv2.BORDER_REPLICATE)
        cos_phi, sin_phi = math.cos(phi_rad), math.sin(phi_rad)
        image_to_tissue = np.array([[cos_phi, sin_phi], [-sin_phi, cos_phi]])
        # Camera offset (dc, dr) -> working-frame offset (u, v): onto the motion axes, in map px.
        to_work = (self._probe.um_per_camera_px / map_um) * np.stack([along, across]) @ image_to_tissue
        camera_to_work = np.hstack([to_work, work_centre.reshape(2, 1)])
        cv2.transform(self._core_offsets, camera_to_work, dst=self._core_map)
        sampled = cv2.remap(blurred, self._core_map, None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        return sampled.reshape(-1)[: self._optics.cores]

    @staticmethod
    def _motion_aligned_patch(
        tissue: TissueMap, centre_px: np.ndarray, along: np.ndarray, across: np.ndarray, half_u: int, half_v: int
    ) -> tuple[np.ndarray, np.ndarray]:
        """The map resampled on a grid whose columns run along the motion, centred on centre_px."""
        extent = np.abs(along) * half_u + np.abs(across) * half_v
        ix0, iy0 = math.floor(centre_px[0] - extent[0]) - 1, math.floor(centre_px[1] - extent[1]) - 1
        w_px = int(math.ceil(2.0 * extent[0])) + 4
        h_px = int(math.ceil(2.0 * extent[1])) + 4
        source = tissue.patch_px(ix0, iy0, w_px, h_px)
        work_centre = np.array([half_u, half_v], dtype=np.float64)
        origin = centre_px - (ix0, iy0) - along * half_u - across * half_v
        work_to_source = np.array([[along[0], across[0], origin[0]], [along[1], across[1], origin[1]]])
        work = cv2.warpAffine(
            source,
            work_to_source,
            (2 * half_u + 1, 2 * half_v + 1),
            flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
            borderMode=cv2.BORDER_REPLICATE,
        )
        return work, work_centre

    def _expose(self, core_dn: np.ndarray) -> np.ndarray:
        """Camera frame of cores emitting core_dn (DN above black): spots, shot and read noise, black level, ADC."""
        signal = self._optics.spread(core_dn, self._signal)
        variance = cv2.addWeighted(
            signal, self._shot_variance_per_dn, signal, 0.0, self._read_variance_dn2, dst=self._sigma
        )
        sigma = cv2.sqrt(variance, dst=self._sigma)
        normal = self._noise.standard_normal(self._frame_index)
        noise = cv2.multiply(sigma, normal, dst=self._sigma)
        frame = cv2.addWeighted(signal, 1.0, noise, 1.0, self._dark_dn, dtype=self._frame_depth)
        if self._clip_to_full_scale:
            np.minimum(frame, int(self._full_scale), out=frame)
        self._frame_index += 1
        return frame


class _NoiseBank:
    """Standard-normal noise for each frame, drawn once: a frame takes a window of a precomputed bank.

    Drawing 400 000 fresh normals per frame costs more than the rest of the exposure; here frame n's noise is a
    view, at no cost, into one of NOISE_BANK_SLOTS slots of 2 frames' worth of normals each: slot n mod
    NOISE_BANK_SLOTS, at an offset within it drawn from (seed, n). So frame n's noise is a function of (seed, n)
    alone; every pixel's noise is independent from frame to frame (two frames put the same bank value on the same
    pixel only if their offsets coincide, one chance in a frame's pixel count), and frames fewer than
    NOISE_BANK_SLOTS apart share no bank values at all. Frames a multiple of NOISE_BANK_SLOTS apart (67 ms at
    120 fps) do share part of their noise, shifted by a random number of pixels: a weak correlation at one random
    displacement, far below the tissue's own in the smoothed images registration compares. The slots are drawn
    (numpy's normal generator, seeded by (seed, slot)) when the bank is made, so no frame waits for them.
    """

    def __init__(self, seed: int, shape: tuple[int, int]) -> None:
        self._seed = seed
        self._shape = shape
        self._pixels = shape[0] * shape[1]
        self._slots = [
            np.random.default_rng([seed, _NOISE_STREAM, _NOISE_SLOT_STREAM, index]).standard_normal(
                2 * self._pixels, dtype=np.float32
            )
            for index in range(NOISE_BANK_SLOTS)
        ]
        for slot in self._slots:
            slot.setflags(write=False)

    def standard_normal(self, frame_index: int) -> np.ndarray:
        """Frame frame_index's standard normals, shape as the frame: a read-only view into the bank."""
        slot = self._slots[frame_index % NOISE_BANK_SLOTS]
        offset = int(np.random.SFC64([self._seed, _NOISE_STREAM, frame_index]).random_raw()) % (self._pixels + 1)
        return slot[offset : offset + self._pixels].reshape(self._shape)


def _smeared_gaussian(length_px: float, sigma_px: float) -> np.ndarray:
    """A Gaussian of sigma_px convolved with a centred box of length_px (exact, sampled at pixel offsets), sum 1."""
    half = int(math.ceil(length_px / 2.0 + _KERNEL_SIGMAS * sigma_px))
    x = np.arange(-half, half + 1, dtype=np.float64)
    if length_px > 0.0:
        kernel = ndtr((x + length_px / 2.0) / sigma_px) - ndtr((x - length_px / 2.0) / sigma_px)
    else:
        kernel = np.exp(-0.5 * (x / sigma_px) ** 2)
    return (kernel / kernel.sum()).astype(np.float32).reshape(-1, 1)


def _finite_xy(name: str, value: tuple[float, float]) -> np.ndarray:
    xy = np.asarray(value, dtype=np.float64)
    if xy.shape != (2,) or not np.all(np.isfinite(xy)):
        raise ValueError(f"{name} must be a finite (x, y) pair in um, got {value!r}")
    return xy
