"""The simulated endomicroscope camera: geometry, orientation, honeycomb, background, noise and motion blur,
each measured from rendered frames."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
import tifffile
from scipy.optimize import curve_fit
from scipy.special import ndtr

from drivers.sim.camera_render import NOISE_BANK_SLOTS, BundleCameraRenderer, _NoiseBank
from drivers.sim.config import SimulationConfig
from drivers.sim.phantoms import ImagePhantom
from drivers.sim.tissue import TissueMap, make_phantom
from endoscan.configuration import load_config
from engine.config import ProbeProfile
from waiting import wait_until

MAP_UM_PER_PX = 0.5


@pytest.fixture(scope="module")
def probe() -> ProbeProfile:
    return load_config().active_probe


@pytest.fixture(scope="module")
def sim() -> SimulationConfig:
    return load_config().simulation


@pytest.fixture(scope="module")
def renderer(probe: ProbeProfile, sim: SimulationConfig) -> BundleCameraRenderer:
    return BundleCameraRenderer(probe, sim, seed=7)


def image_tissue(image: np.ndarray) -> TissueMap:
    """A tissue map of an in-memory image at MAP_UM_PER_PX, centred on the material origin."""
    return TissueMap(ImagePhantom(image, MAP_UM_PER_PX), seed=0)


def dot_tissue(x_um: float, y_um: float) -> TissueMap:
    """Dark tissue with one bright dot (3 um across) at (x_um, y_um)."""
    half = 600
    coords_um = (np.arange(2 * half + 1) - half) * MAP_UM_PER_PX
    dot = np.exp(-((coords_um[None, :] - x_um) ** 2 + (coords_um[:, None] - y_um) ** 2) / (2 * 1.5**2))
    return image_tissue(dot.astype(np.float32))


def disc_tissue(radius_um: float) -> TissueMap:
    half = 800
    coords_um = (np.arange(2 * half + 1) - half) * MAP_UM_PER_PX
    inside = np.hypot(coords_um[None, :], coords_um[:, None]) <= radius_um
    return image_tissue(np.where(inside, 0.8, 0.0).astype(np.float32))


def without_honeycomb(frame: np.ndarray, darkfield: np.ndarray) -> np.ndarray:
    """Darkfield-subtracted and smoothed as the imaging pipeline does (Gaussian sigma 1.4 px)."""
    return cv2.GaussianBlur(frame.astype(np.float32) - darkfield.astype(np.float32), (0, 0), 1.4)


def mean_darkfield(renderer: BundleCameraRenderer, frames: int = 8) -> np.ndarray:
    return np.mean([renderer.render_darkfield().astype(np.float32) for _ in range(frames)], axis=0)


def bright_spot_px(image: np.ndarray) -> np.ndarray:
    """(column, row) centroid of the brightest blob."""
    smooth = cv2.GaussianBlur(image, (0, 0), 3.0)
    row, col = np.unravel_index(np.argmax(smooth), smooth.shape)
    window = smooth[row - 15 : row + 16, col - 15 : col + 16]
    weights = np.clip(window - 0.3 * window.max(), 0.0, None)
    rows, cols = np.indices(window.shape)
    total = weights.sum()
    return np.array([col - 15 + (weights * cols).sum() / total, row - 15 + (weights * rows).sum() / total])


def expected_camera_px(probe: ProbeProfile, point_um: np.ndarray, probe_um: np.ndarray, phi_rad: float) -> np.ndarray:
    """Inverse of tissue = probe + s R(phi) [dc, dr]: R is orthonormal, so [dc, dr] = R^T (tissue - probe) / s."""
    rotation = np.array([[math.cos(phi_rad), math.sin(phi_rad)], [-math.sin(phi_rad), math.cos(phi_rad)]])
    offset_px = rotation.T @ (point_um - probe_um) / probe.um_per_camera_px
    return offset_px + (probe.camera_px - 1) / 2.0


def radial_spectrum(region: np.ndarray) -> np.ndarray:
    size = region.shape[0]
    windowed = (region - region.mean()) * np.outer(np.hanning(size), np.hanning(size))
    magnitude = np.abs(np.fft.fftshift(np.fft.fft2(windowed)))
    rows, cols = np.indices(magnitude.shape)
    radius = np.rint(np.hypot(cols - size // 2, rows - size // 2)).astype(int)
    return np.bincount(radius.ravel(), magnitude.ravel()) / np.bincount(radius.ravel())


def measured_core_spacing_px(frame: np.ndarray, centre_px: float, half_px: int = 192) -> float:
    """Hexagonal lattice pitch from the first spectral ring: pitch = 2 / (sqrt(3) f), f in cycles/px."""
    c = int(round(centre_px))
    region = frame[c - half_px : c + half_px, c - half_px : c + half_px].astype(np.float64)
    profile = radial_spectrum(region)
    size = 2 * half_px
    low = int(0.25 * size)  # above 0.25 cycles/px the optical blur has removed the tissue's own texture
    ring = low + int(np.argmax(profile[low : size // 2]))
    return 2.0 / (math.sqrt(3.0) * ring / size)


def lit_diameter_px(frame: np.ndarray) -> float:
    smooth = cv2.GaussianBlur(frame.astype(np.float32), (0, 0), 3.0)
    centre = frame.shape[0] // 2
    inside = np.median(smooth[centre - 100 : centre + 100, centre - 100 : centre + 100])
    outside = np.median(smooth[:10, :10])
    area = np.count_nonzero(smooth > (inside + outside) / 2.0)
    return 2.0 * math.sqrt(area / math.pi)


def test_frames_are_camera_sized_and_use_most_of_the_range(renderer, probe, sim):
    frame = renderer.render(make_phantom("cells", seed=3), (0.0, 0.0), (0.0, 0.0), 0.0)
    assert frame.shape == (probe.camera_px, probe.camera_px)
    assert frame.dtype == np.uint8
    inside = frame[170:470, 170:470]
    assert np.percentile(inside, 99.5) > 0.6 * 255  # bright cores reach well up the range
    assert np.mean(frame == 255) < 0.002  # with hardly any saturation
    # Outside the bundle: black level and read noise only.
    corner = frame[:12, :12].astype(np.float64)
    assert corner.mean() == pytest.approx(sim.dark_offset * 255, abs=0.5)
    assert corner.std() == pytest.approx(sim.read_noise * 255, rel=0.25)


def test_core_spacing_measured_from_the_spectrum(renderer, probe):
    frame = renderer.render(make_phantom("cells", seed=3), (30.0, -40.0), (30.0, -40.0), 0.3)
    spacing = measured_core_spacing_px(frame, renderer.optics.centre_px)
    assert spacing == pytest.approx(probe.camera_core_spacing_px, rel=0.05)


def test_bundle_diameter_and_field_of_view(renderer, probe):
    uniform = image_tissue(np.full((1201, 1201), 0.8, dtype=np.float32))
    frame = renderer.render(uniform, (0.0, 0.0), (0.0, 0.0), 0.0)
    assert lit_diameter_px(frame) == pytest.approx(probe.bundle_diameter_px, rel=0.02)
    # A 200 um disc on the tissue spans 200 / um_per_camera_px pixels: the FoV scale, whatever phi is.
    disc = renderer.render(disc_tissue(100.0), (0.0, 0.0), (0.0, 0.0), 0.7)
    assert lit_diameter_px(disc) == pytest.approx(200.0 / probe.um_per_camera_px, rel=0.02)


@pytest.mark.parametrize("phi_deg", [0.0, 30.0])
def test_orientation_of_a_bright_dot(renderer, probe, phi_deg):
    phi = math.radians(phi_deg)
    dot_um = np.array([40.0, -20.0])
    tissue = dot_tissue(*dot_um)
    dark = mean_darkfield(renderer)
    for probe_um in (np.array([0.0, 0.0]), np.array([20.0, 10.0])):
        frame = renderer.render(tissue, tuple(probe_um), tuple(probe_um), phi)
        found = bright_spot_px(without_honeycomb(frame, dark))
        expected = expected_camera_px(probe, dot_um, probe_um, phi)
        assert np.hypot(*(found - expected)) < 1.5, (found, expected)
        # The opposite rotation would put the dot far away: the sign of phi is pinned down.
        wrong = expected_camera_px(probe, dot_um, probe_um, -phi)
        assert phi_deg == 0.0 or np.hypot(*(found - wrong)) > 30.0


def test_moving_the_probe_right_moves_the_image_left(renderer):
    tissue = dot_tissue(0.0, 0.0)
    dark = mean_darkfield(renderer)
    before = bright_spot_px(without_honeycomb(renderer.render(tissue, (0.0, 0.0), (0.0, 0.0), 0.0), dark))
    after = bright_spot_px(without_honeycomb(renderer.render(tissue, (40.0, 0.0), (40.0, 0.0), 0.0), dark))
    assert after[0] - before[0] == pytest.approx(-40.0 / 0.4, abs=1.5)
    assert after[1] - before[1] == pytest.approx(0.0, abs=1.5)


def test_same_seed_same_frames_and_different_seed_different(probe, sim):
    tissue = make_phantom("fibres", seed=2)

    def sequence(seed: int) -> list[np.ndarray]:
        camera = BundleCameraRenderer(probe, sim, seed=seed)
        return [
            camera.render(tissue, (10.0, 5.0), (13.0, 6.0), 0.2),
            camera.render_darkfield(),
            camera.render(tissue, (13.0, 6.0), (16.0, 7.0), 0.2),
        ]

    first, again, other = sequence(11), sequence(11), sequence(12)
    for a, b in zip(first, again):
        assert np.array_equal(a, b)
    for a, c in zip(first, other):
        assert np.mean(a != c) > 0.5
    # Successive frames of one renderer carry fresh noise even when nothing moves.
    camera = BundleCameraRenderer(probe, sim, seed=11)
    f1, f2 = camera.render_darkfield(), camera.render_darkfield()
    assert np.mean(f1 != f2) > 0.3
    assert camera.frames_rendered == 2


def test_darkfield_subtraction_removes_the_fixed_background(renderer):
    inside = np.hypot(*np.indices((640, 640)) - 319.5) < 280
    mean_frame = mean_darkfield(renderer, frames=32)[inside]
    pattern = mean_frame - mean_frame.mean()
    frame = renderer.render_darkfield().astype(np.float64)[inside]
    darkfield = renderer.render_darkfield().astype(np.float64)[inside]

    def pattern_fraction(image: np.ndarray) -> float:
        """Share of the fixed pattern left in an image (its regression coefficient on the pattern)."""
        return float(np.dot(image - image.mean(), pattern) / np.dot(pattern, pattern))

    assert pattern_fraction(frame) > 0.9  # each darkfield frame is the fixed pattern plus noise
    assert abs(pattern_fraction(frame - darkfield)) < 0.05  # and subtracting one removes it
    # What remains is noise only: sqrt(2) times one frame's noise (the mean of 32 frames adds 1/32 of its own).
    noise_rms = np.std(frame - mean_frame) / math.sqrt(1.0 + 1.0 / 32.0)
    assert np.std(frame - darkfield) == pytest.approx(math.sqrt(2.0) * noise_rms, rel=0.05)
    assert np.std(pattern) > 1.5 * noise_rms  # the pattern, left in, would dominate the noise


def test_noise_is_shot_plus_read_noise(renderer, sim):
    uniform = image_tissue(np.full((1201, 1201), 0.7, dtype=np.float32))
    f1 = renderer.render(uniform, (0.0, 0.0), (0.0, 0.0), 0.0).astype(np.float64)
    f2 = renderer.render(uniform, (0.0, 0.0), (0.0, 0.0), 0.0).astype(np.float64)
    signal = (f1 + f2) / 2.0 - sim.dark_offset * 255
    variance = (f1 - f2) ** 2 / 2.0
    usable = (signal > 5) & (signal < 200)
    bins = np.linspace(5, 200, 14)
    which = np.digitize(signal[usable], bins)
    centres = np.array([signal[usable][which == b].mean() for b in range(1, len(bins))])
    variances = np.array([variance[usable][which == b].mean() for b in range(1, len(bins))])
    slope, intercept = np.polyfit(centres, variances, 1)
    assert slope == pytest.approx(255 / sim.photons_full_scale, rel=0.15)
    # Intercept: read noise plus the ADC's rounding (1/12 DN^2).
    assert intercept == pytest.approx((sim.read_noise * 255) ** 2 + 1 / 12, abs=2.0)


def gradient_energy(image: np.ndarray, axis: int, inside: np.ndarray) -> float:
    gradient = np.diff(image, axis=axis)
    cut = inside[:, :-1] if axis == 1 else inside[:-1, :]
    return float(np.mean(gradient[cut] ** 2))


def test_motion_blur_lowers_gradient_energy_along_the_motion(renderer):
    tissue = make_phantom("fibres", seed=4)
    dark = mean_darkfield(renderer)
    inside = np.hypot(*np.indices((640, 640)) - 319.5) < 260

    def energies(start_um: tuple[float, float], end_um: tuple[float, float]) -> tuple[float, float]:
        frame = renderer.render(tissue, start_um, end_um, 0.0)
        # Smoothed beyond the honeycomb filter so camera noise does not set a floor under the gradients.
        image = cv2.GaussianBlur(frame.astype(np.float32) - dark, (0, 0), 3.0)
        return gradient_energy(image, 1, inside), gradient_energy(image, 0, inside)

    still_x, still_y = energies((0.0, 0.0), (0.0, 0.0))
    along = [energies((-length / 2.0, 0.0), (length / 2.0, 0.0)) for length in (4.0, 8.0, 16.0)]
    ratios_x = [e[0] / still_x for e in along]
    ratios_y = [e[1] / still_y for e in along]
    assert ratios_x[0] < 0.92 and ratios_x[1] < 0.8 * ratios_x[0] and ratios_x[2] < 0.6 * ratios_x[1]
    # Gradients across the motion fall far less (only those of features oblique to it).
    assert all(ry > rx + 0.08 for rx, ry in zip(ratios_x, ratios_y))
    moved_y = energies((0.0, -8.0), (0.0, 8.0))
    assert moved_y[1] / still_y < 0.6 < moved_y[0] / still_x


def edge_tissue() -> TissueMap:
    """Bright (0.8) for x < 0 and dim (0.1) beyond: a straight edge along y through the origin."""
    half = 800
    x_um = (np.arange(2 * half + 1) - half) * MAP_UM_PER_PX
    rows = np.where(x_um < 0.0, 0.8, 0.1).astype(np.float32)
    return image_tissue(np.tile(rows, (2 * half + 1, 1)))


def fitted_edge_px(profile: np.ndarray) -> tuple[float, float]:
    """(smear length, equivalent width) of an edge profile: a Gaussian edge convolved with a box of the smear length.

    The equivalent width is the standard deviation of the edge's blur, sqrt(sigma^2 + length^2 / 12).
    """

    def smeared_edge(x, amplitude, centre, length, sigma, base):
        length = max(length, 1e-3)

        def integral(z):
            return z * ndtr(z) + np.exp(-0.5 * z * z) / math.sqrt(2.0 * math.pi)

        return base + amplitude * sigma / length * (
            integral((centre - x + length / 2.0) / sigma) - integral((centre - x - length / 2.0) / sigma)
        )

    x = np.arange(len(profile), dtype=float)[180:460]
    y = profile[180:460]
    (_, _, length, sigma, _), _ = curve_fit(
        smeared_edge,
        x,
        y,
        p0=[y.max() - y.min(), 319.5, 5.0, 3.0, y.min()],
        bounds=([0, 250, 0, 0.5, -np.inf], [np.inf, 390, 120, 20, np.inf]),
    )
    return length, math.sqrt(sigma**2 + length**2 / 12.0)


def test_motion_blur_smears_an_edge_by_the_exposure_path(renderer, probe):
    tissue = edge_tissue()
    dark = mean_darkfield(renderer)

    def profile_across_edge(start_um, end_um, phi_rad: float) -> np.ndarray:
        image = without_honeycomb(renderer.render(tissue, start_um, end_um, phi_rad), dark)
        return image[200:440].mean(axis=0) if phi_rad == 0.0 else image[:, 200:440].mean(axis=1)

    _, sharp_px = fitted_edge_px(profile_across_edge((0.0, 0.0), (0.0, 0.0), 0.0))
    assert sharp_px < 4.0  # the optics alone: 2 um resolution is 2.1 px sigma
    for length_um in (8.0, 16.0):
        length_px, _ = fitted_edge_px(profile_across_edge((-length_um / 2.0, 0.0), (length_um / 2.0, 0.0), 0.0))
        assert length_px == pytest.approx(length_um / probe.um_per_camera_px, rel=0.05)
    # Motion along the edge leaves it sharp; with the probe turned 90 degrees the smear runs along the image rows.
    _, along_edge_px = fitted_edge_px(profile_across_edge((0.0, -8.0), (0.0, 8.0), 0.0))
    assert along_edge_px < 4.0
    turned_px, _ = fitted_edge_px(profile_across_edge((-8.0, 0.0), (8.0, 0.0), math.pi / 2.0))
    assert turned_px == pytest.approx(16.0 / probe.um_per_camera_px, rel=0.05)


def test_bit_depth_above_8_gives_uint16_within_range(probe, sim):
    deep = sim.model_copy(update={"bit_depth": 12})
    camera = BundleCameraRenderer(probe, deep, seed=3)
    frame = camera.render(make_phantom("cells", seed=3), (0.0, 0.0), (0.0, 0.0), 0.0)
    assert frame.dtype == np.uint16
    assert frame.max() <= 4095
    assert np.percentile(frame[170:470, 170:470], 99.5) > 0.6 * 4095


def test_real_bundle_image_supplies_the_core_pattern(probe, sim, bundle_data_dir):
    pattern = tifffile.imread(bundle_data_dir / "FujikuraHD1.tif")
    camera = BundleCameraRenderer(probe, sim, seed=5, core_pattern=pattern)
    uniform = image_tissue(np.full((1201, 1201), 0.8, dtype=np.float32))
    frame = camera.render(uniform, (0.0, 0.0), (0.0, 0.0), 0.0)
    assert measured_core_spacing_px(frame, camera.optics.centre_px) == pytest.approx(
        probe.camera_core_spacing_px, rel=0.05
    )
    assert lit_diameter_px(frame) == pytest.approx(probe.bundle_diameter_px, rel=0.02)


def test_bad_inputs_are_refused_with_the_reason(renderer, probe, sim):
    tissue = make_phantom("grid", seed=1)
    with pytest.raises(ValueError, match="start_um"):
        renderer.render(tissue, (float("nan"), 0.0), (0.0, 0.0), 0.0)
    with pytest.raises(ValueError, match="phi_rad"):
        renderer.render(tissue, (0.0, 0.0), (0.0, 0.0), float("inf"))
    with pytest.raises(ValueError, match="exceeds"):
        renderer.render(tissue, (0.0, 0.0), (500.0, 0.0), 0.0)
    with pytest.raises(ValueError, match="core_pattern"):
        BundleCameraRenderer(probe, sim, seed=1, core_pattern=np.zeros((10, 10)))


def test_noise_bank_is_standard_normal_and_a_function_of_seed_and_frame():
    shape = (640, 640)
    bank = _NoiseBank(seed=21, shape=shape)
    noise = np.stack([bank.standard_normal(n) for n in range(4)]).astype(np.float64)
    assert noise.shape == (4, *shape)
    assert abs(noise.mean()) < 0.005
    assert noise.std() == pytest.approx(1.0, abs=0.005)
    beyond_3_sigma = np.mean(np.abs(noise) > 3.0)
    assert beyond_3_sigma == pytest.approx(2.0 * ndtr(-3.0), rel=0.1)
    assert np.abs(noise).max() > 4.5  # Gaussian tails, not a truncated table
    # Frame n's noise depends on (seed, n) only, not on which frames were asked for before.
    again = _NoiseBank(seed=21, shape=shape)
    assert np.array_equal(again.standard_normal(11), bank.standard_normal(11))
    assert np.array_equal(again.standard_normal(2), noise[2])
    other = _NoiseBank(seed=22, shape=shape).standard_normal(2)
    assert abs(np.corrcoef(other.ravel(), noise[2].ravel())[0, 1]) < 0.01


def test_frames_closer_than_the_bank_slots_share_no_noise():
    bank = _NoiseBank(seed=3, shape=(64, 64))
    windows = [bank.standard_normal(n) for n in range(20, 20 + NOISE_BANK_SLOTS)]
    for i, a in enumerate(windows):
        for b in windows[i + 1 :]:
            assert not np.shares_memory(a, b)


def test_averaged_darkfields_lose_their_noise_as_one_over_the_frame_count(probe, sim):
    """Frame-to-frame independence over many more frames than the bank's slots: two means of 24 darkfields each
    differ by sqrt(2 / 24) of one frame's noise."""
    camera = BundleCameraRenderer(probe, sim, seed=5)
    frames = np.stack([camera.render_darkfield() for _ in range(50)]).astype(np.float64)
    inside = np.hypot(*np.indices((640, 640)) - 319.5) < 280
    frame_variance = np.var((frames[48] - frames[49])[inside]) / 2.0
    means_variance = np.var((frames[:24].mean(axis=0) - frames[24:48].mean(axis=0))[inside])
    assert means_variance == pytest.approx(2.0 * frame_variance / 24.0, rel=0.1)


def test_frames_do_not_depend_on_tiles_being_made_in_the_background(probe, sim):
    """The renderer asks a map that makes tiles in the background for the tissue around a moving probe; the frames
    are the same as from a map that makes every tile when a frame needs it."""
    path_um = [((float(x), 20.0), (float(x) + 3.0, 21.0)) for x in range(0, 200, 40)]
    background = make_phantom("cells", seed=6)
    background.render_in_background()
    on_demand = make_phantom("cells", seed=6)
    first, second = BundleCameraRenderer(probe, sim, seed=4), BundleCameraRenderer(probe, sim, seed=4)
    for start, end in path_um:
        assert np.array_equal(first.render(background, start, end, 0.3), second.render(on_demand, start, end, 0.3))
    wait_until(lambda: background.tiles_wanted == 0, 20.0, "the background thread making the tiles asked for")
    # Made ahead: the tiles within RENDER_AHEAD_S of travel (at 2 mm/s, 300 um) beyond what the frames needed.
    assert background.cached_tiles > on_demand.cached_tiles
