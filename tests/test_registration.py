"""Registration of working frames: sub-pixel accuracy on known shifts, the sign convention, every rejection reason.

Frames are 200 px patches (0 outside a 200 px circular bundle mask) of periodic textures, shifted exactly by a phase
ramp in the Fourier domain. Interpolating the shift instead (cv2.warpAffine, bicubic) filters the patch differently
for every fractional offset and biases the shift by about 0.03 px, which would hide the estimator's own error.
"""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import pytest
import tifffile

from engine.masked_correlation import MaskedCorrelator
from engine.registration import Registrar, RegistrationResult, RejectReason

WORKING_PX = 200
# shared/ sits beside the repository checkout.
TISSUE_PAPER = Path(__file__).resolve().parents[2] / "shared" / "data" / "pyfibrebundle" / "tissue_paper.tif"
# Texture intensities: mean 0.5, standard deviation 0.15 (of full scale); noise 0.02 gives an SNR of 7.5.
NOISE = 0.02


def bundle_mask(size: int = WORKING_PX, diameter: float = WORKING_PX) -> np.ndarray:
    centre = (size - 1) / 2.0
    rows, cols = np.mgrid[:size, :size]
    return (cols - centre) ** 2 + (rows - centre) ** 2 <= (diameter / 2.0) ** 2


MASK = bundle_mask()


def random_texture(rng: np.random.Generator, feature_sigma_px: float, size: int = 256) -> np.ndarray:
    """Periodic band-limited noise: white noise through a Gaussian filter applied in the Fourier domain."""
    ky = np.fft.fftfreq(size)[:, None]
    kx = np.fft.rfftfreq(size)[None, :]
    spectrum = np.fft.rfft2(rng.standard_normal((size, size)))
    spectrum *= np.exp(-2.0 * (np.pi * feature_sigma_px) ** 2 * (kx**2 + ky**2))
    texture = np.fft.irfft2(spectrum, s=(size, size))
    return 0.5 + 0.15 * (texture - texture.mean()) / texture.std()


def tissue_paper_texture() -> np.ndarray:
    """Lens tissue seen through a real bundle, honeycomb smoothed away, at about working scale, made periodic."""
    raw = tifffile.imread(TISSUE_PAPER).astype(np.float64) / 255.0
    smooth = cv2.GaussianBlur(raw, (0, 0), 3.0)[180:780, 220:820]
    patch = cv2.resize(smooth, (256, 256), interpolation=cv2.INTER_AREA)
    patch = 0.5 + 0.15 * (patch - patch.mean()) / patch.std()
    # Mirroring makes it periodic without a jump at the seams, so a Fourier shift is exact.
    return np.block([[patch, patch[:, ::-1]], [patch[::-1, :], patch[::-1, ::-1]]])


class ShiftableTexture:
    """Working frames of a periodic texture seen by a probe at any sub-pixel position."""

    def __init__(self, texture: np.ndarray, corner_px: int | None = None) -> None:
        self._spectrum = np.fft.rfft2(texture)
        self._shape = texture.shape
        self._ky = np.fft.fftfreq(texture.shape[0])[:, None]
        self._kx = np.fft.rfftfreq(texture.shape[1])[None, :]
        self._corner = (texture.shape[0] - WORKING_PX) // 2 if corner_px is None else corner_px

    def frame(self, probe_px: tuple[float, float], rng: np.random.Generator, noise: float = NOISE) -> np.ndarray:
        """The frame with the probe displaced by probe_px (x, y): frame pixel p shows texture point p + probe_px."""
        x, y = probe_px
        ramp = np.exp(2j * np.pi * (self._kx * x + self._ky * y))
        view = np.fft.irfft2(self._spectrum * ramp, s=self._shape)
        c = self._corner
        patch = view[c : c + WORKING_PX, c : c + WORKING_PX] + rng.normal(0.0, noise, (WORKING_PX, WORKING_PX))
        return np.where(MASK, patch, 0.0).astype(np.float32)


def masked(image: np.ndarray) -> np.ndarray:
    return np.where(MASK, image, 0.0).astype(np.float32)


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(20240611)


@pytest.fixture
def registrar() -> Registrar:
    cv2.setNumThreads(1)
    return Registrar()


def shift_errors(
    registrar: Registrar, texture: ShiftableTexture, rng: np.random.Generator, pairs: int, predicted: bool
) -> np.ndarray:
    errors = []
    for _ in range(pairs):
        shift = tuple(rng.uniform(-15.0, 15.0, 2))
        previous = texture.frame((0.0, 0.0), rng)
        current = texture.frame(shift, rng)
        prediction = (shift[0] + rng.normal(0, 2), shift[1] + rng.normal(0, 2)) if predicted else None
        result = registrar.register(previous, current, MASK, prediction)
        assert result.accepted, result
        errors.append((result.shift_px[0] - shift[0], result.shift_px[1] - shift[1]))
    return np.asarray(errors)


def test_random_subpixel_shifts_in_noise_are_measured_to_a_few_hundredths_of_a_pixel(registrar, rng):
    """200 shifts up to +-15 px at SNR 7.5: measured 0.006 px RMS (bias 0.003 px), whole frame or window alike."""
    texture = ShiftableTexture(random_texture(rng, feature_sigma_px=1.2))
    full = shift_errors(registrar, texture, rng, pairs=200, predicted=False)
    windowed = shift_errors(registrar, texture, rng, pairs=100, predicted=True)
    assert math.sqrt(np.mean(full**2)) < 0.05
    assert math.sqrt(np.mean(windowed**2)) < 0.05
    # No systematic bias either: that is what would integrate into drift over a scan.
    assert np.all(np.abs(full.mean(axis=0)) < 0.01)


def test_shifts_on_real_lens_tissue_texture_are_accurate(registrar, rng):
    """Lens tissue (anisotropic fibres): measured 0.016 px RMS at SNR 7.5 over 100 pairs."""
    texture = ShiftableTexture(tissue_paper_texture(), corner_px=28)
    errors = shift_errors(registrar, texture, rng, pairs=100, predicted=False)
    assert math.sqrt(np.mean(errors**2)) < 0.1


def test_sign_is_the_probe_displacement_in_image_axes(registrar, rng):
    """Probe moves right by 3 px and down by 5 px: it then sees content that was 3 px right and 5 px lower."""
    texture = random_texture(rng, feature_sigma_px=1.5)
    previous = masked(texture[20:220, 20:220])
    current = masked(texture[25:225, 23:223])
    result = registrar.register(previous, current, MASK)
    assert result.accepted
    assert result.shift_px == pytest.approx((3.0, 5.0), abs=0.02)
    back = registrar.register(current, previous, MASK, predicted_shift_px=(-3.0, -5.0))
    assert back.shift_px == pytest.approx((-3.0, -5.0), abs=0.02)
    assert back.searched_window and not result.searched_window


def test_clean_scan_sequence_is_never_rejected(registrar, rng):
    """A curved scan at 2-6 px per frame with command errors of about 1 px: every pair is accepted."""
    texture = ShiftableTexture(random_texture(rng, feature_sigma_px=1.5))
    steps = [4.0 * np.array([math.cos(0.08 * k), math.sin(0.08 * k)]) + rng.normal(0, 0.5, 2) for k in range(80)]
    positions = np.cumsum([np.zeros(2)] + steps, axis=0)
    frames = [texture.frame(tuple(p), rng) for p in positions]
    rejected = []
    errors = []
    for k, step in enumerate(steps):
        for prediction in (None, tuple(step + rng.normal(0, 1.0, 2))):
            result = registrar.register(frames[k], frames[k + 1], MASK, prediction)
            if not result.accepted:
                rejected.append(result)
            else:
                errors.append(np.subtract(result.shift_px, step))
            assert result.ambiguity < 0.5 and result.quality > 0.8
    assert rejected == []
    assert math.sqrt(np.mean(np.square(errors))) < 0.05


def test_registers_against_the_last_accepted_frame_across_a_gap(registrar, rng):
    """Four frames dropped at 6 px per frame: 24 px from the last accepted frame, found with the summed command."""
    texture = ShiftableTexture(random_texture(rng, feature_sigma_px=1.5))
    true_shift = (24.3, -8.6)
    result = registrar.register(
        texture.frame((0.0, 0.0), rng), texture.frame(true_shift, rng), MASK, predicted_shift_px=(23.0, -8.0)
    )
    assert result.accepted
    assert result.shift_px == pytest.approx(true_shift, abs=0.05)


@pytest.mark.parametrize(
    ("make_current", "reason"),
    [
        (lambda frame: frame * np.float32(0.02), RejectReason.dark),
        (lambda frame: np.minimum(frame * np.float32(4.0), np.float32(1.0)), RejectReason.saturated),
        (
            lambda frame: masked(np.full(frame.shape, 0.5) + np.random.default_rng(3).normal(0, 0.004, frame.shape)),
            RejectReason.featureless,
        ),
    ],
    ids=["dark", "saturated", "featureless"],
)
def test_unusable_current_frames_are_rejected_before_correlation(rng, make_current, reason):
    """Frames in fractions of full scale here: dark below 5 %, saturated at 99 %."""
    registrar = Registrar(dark_level=0.05, saturation_level=0.99)
    texture = ShiftableTexture(random_texture(rng, feature_sigma_px=1.5))
    previous = texture.frame((0.0, 0.0), rng)
    current = make_current(texture.frame((2.0, 1.0), rng))
    for prediction in (None, (2.0, 1.0)):
        result = registrar.register(previous, current, MASK, prediction)
        assert result.reason is reason and not result.accepted
        assert result.shift_px is None and result.quality is None
    assert registrar.check_frame(current, MASK) is reason
    assert registrar.check_frame(previous, MASK) is None


def test_absolute_intensity_checks_are_off_unless_levels_are_given(registrar, rng):
    """Without levels a dim frame is still registered (its units are unknown); with a per-pixel level map, the
    saturation test follows it pixel by pixel."""
    texture = ShiftableTexture(random_texture(rng, feature_sigma_px=1.5))
    previous = texture.frame((0.0, 0.0), rng, noise=0.002)
    dim = texture.frame((2.0, 1.0), rng, noise=0.002) * np.float32(0.01)
    result = registrar.register(previous, dim, MASK)
    assert result.accepted and result.frame.saturated_fraction == 0.0
    assert result.shift_px == pytest.approx((2.0, 1.0), abs=0.05)
    # Saturation 0.9 in the left half of the frame, out of reach (10) in the right half.
    level_map = np.full(MASK.shape, 10.0, np.float32)
    level_map[:, :100] = 0.9
    clipped = np.minimum(texture.frame((2.0, 1.0), rng) * np.float32(2.0), np.float32(0.9))
    mapped = Registrar(saturation_level=level_map)
    assert mapped.check_frame(clipped, MASK) is RejectReason.saturated
    assert mapped.check_frame(np.where(level_map > 1, clipped, 0.5).astype(np.float32), MASK) is None


def test_unrelated_texture_gives_a_weak_or_ambiguous_peak(registrar, rng):
    reasons = set()
    for _ in range(10):
        previous = ShiftableTexture(random_texture(rng, 1.5)).frame((0.0, 0.0), rng)
        current = ShiftableTexture(random_texture(rng, 1.5)).frame((0.0, 0.0), rng)
        for prediction in (None, (3.0, -2.0)):
            result = registrar.register(previous, current, MASK, prediction)
            assert result.quality < 0.4
            reasons.add(result.reason)
    assert reasons <= {RejectReason.weak_peak, RejectReason.ambiguous_peak, RejectReason.peak_at_search_edge}
    assert RejectReason.weak_peak in reasons


def test_periodic_texture_is_ambiguous_unless_the_prediction_excludes_the_rivals(registrar, rng):
    """A pattern repeating every 30 px (15 px along diagonals): rivals as high as the true peak."""
    cols, rows = np.meshgrid(np.arange(256.0), np.arange(256.0))
    pattern = 0.5 + 0.15 * np.sin(2 * np.pi * cols / 32) * np.sin(2 * np.pi * rows / 32)
    texture = ShiftableTexture(pattern)
    previous, current = texture.frame((0.0, 0.0), rng), texture.frame((3.4, -2.7), rng)
    full = registrar.register(previous, current, MASK)
    assert full.reason is RejectReason.ambiguous_peak
    assert full.ambiguity > 0.95
    windowed = registrar.register(previous, current, MASK, predicted_shift_px=(3.0, -3.0))
    assert windowed.accepted
    assert windowed.shift_px == pytest.approx((3.4, -2.7), abs=0.05)


def test_a_single_straight_line_gives_an_elongated_peak(registrar, rng):
    """A grid-phantom line crossing the field: the shift along the line is not determined."""
    cols, rows = np.meshgrid(np.arange(256.0) - 128, np.arange(256.0) - 128)
    across = cols * math.cos(math.radians(30)) + rows * math.sin(math.radians(30))
    line = cv2.GaussianBlur(np.where(np.abs(across) < 12, 0.8, 0.3), (0, 0), 1.5)
    texture = ShiftableTexture(line)
    result = registrar.register(texture.frame((0.0, 0.0), rng), texture.frame((2.5, 1.5), rng), MASK)
    assert result.reason is RejectReason.elongated_peak
    assert result.peak_roundness < 0.02


def test_a_line_across_the_centre_is_registered_by_a_corner_off_it(registrar, rng):
    """The same line with a blob 47 px to its side, outside the central template: an off-centre template that holds
    both fixes the shift along the line too (a brick's mortar line and the joint beside it)."""
    cols, rows = np.meshgrid(np.arange(256.0) - 128, np.arange(256.0) - 128)
    across = cols * math.cos(math.radians(30)) + rows * math.sin(math.radians(30))
    line = np.where(np.abs(across) < 12, 0.8, 0.3) + 0.5 * np.exp(-((cols - 47) ** 2 + rows**2) / (2 * 5.0**2))
    texture = ShiftableTexture(cv2.GaussianBlur(line, (0, 0), 1.5))
    first, moved = texture.frame((0.0, 0.0), rng), texture.frame((2.5, 1.5), rng)
    assert registrar.register(first, moved, MASK).reason is RejectReason.elongated_peak  # the whole frame: rivals
    # Around a prediction, as the mosaicker registers (and with its ambiguity limit), the corner settles it.
    windowed = Registrar(max_ambiguity=0.97).register(first, moved, MASK, (2.0, 1.0))
    assert windowed.accepted
    assert windowed.shift_px == pytest.approx((2.5, 1.5), abs=0.15)


def brick_wall(joint_row_px: float) -> ShiftableTexture:
    """Bright mortar lines 64 px apart down a periodic 256 px texture, and one joint across the middle brick at
    joint_row_px (texture rows; the frames' centre is row 128): a brick wall seen where its bricks are tall."""
    cols, rows = np.meshgrid(np.arange(256.0), np.arange(256.0))
    lines = np.abs((cols - 32.0) % 64.0 - 32.0) > 29.0
    joint = (np.abs(rows - joint_row_px) < 3.0) & (cols > 96.0) & (cols < 160.0)
    return ShiftableTexture(cv2.GaussianBlur(np.where(lines | joint, 0.8, 0.3), (0, 0), 1.5))


def test_a_brick_joint_near_the_bundle_edge_fixes_the_shift_along_the_mortar_lines(rng):
    """The joint 85 px below the centre is outside every square template that fits in the bundle (the central one
    and the four off-centre ones see parallel lines only: before the whole-frame retry, this frame pair was rejected
    as elongated_peak); correlating the whole frames over their overlap sees it, and the shift along the lines with
    it. Without the joint the same pair stays a ridge. Around a prediction, with the mosaicker's ambiguity limit (the
    lines' own bumps along the ridge reach 0.87 of the peak)."""
    registrar = Registrar(max_ambiguity=0.97)
    shift = (4.3, 11.6)
    wall = brick_wall(joint_row_px=128.0 + 85.0)
    result = registrar.register(wall.frame((0.0, 0.0), rng), wall.frame(shift, rng), MASK, (4.0, 10.0))
    assert result.accepted, result
    assert result.shift_px == pytest.approx(shift, abs=0.2)
    lines_only = brick_wall(joint_row_px=-100.0)
    ridge = registrar.register(lines_only.frame((0.0, 0.0), rng), lines_only.frame(shift, rng), MASK, (4.0, 10.0))
    assert ridge.reason is RejectReason.elongated_peak


def test_the_whole_frame_correlation_peaks_at_the_shift_over_the_overlap_only(rng):
    """previous(x + d) = current(x) at d = (17, -9) px; a window of shifts that leaves it out peaks elsewhere, lower;
    beyond the overlap's 30 % of the bundle the scores are -1; ranges beyond max_shift_px are named."""
    texture = ShiftableTexture(random_texture(rng, 2.0))
    correlator = MaskedCorrelator(MASK, max_shift_px=96)
    scores = correlator.scores(texture.frame((0.0, 0.0), rng), texture.frame((17.0, -9.0), rng))
    row, col = np.unravel_index(int(np.argmax(scores)), scores.shape)
    assert (col - 96, row - 96) == (17, -9)
    assert scores[row, col] > 0.9
    window = correlator.scores(texture.frame((0.0, 0.0), rng), texture.frame((17.0, -9.0), rng), (20, 30), (-5, 5))
    assert window.shape == (11, 11) and window.max() < 0.5
    assert scores[0, 0] == -1.0  # (-96, -96): 136 px apart, the two bundles share 15 % of their area
    assert scores[96, 0] > -1.0  # (-96, 0): they share 40 %
    with pytest.raises(ValueError, match="shift ranges must lie within -96..96"):
        correlator.scores(texture.frame((0.0, 0.0), rng), texture.frame((0.0, 0.0), rng), (-100, 0), None)


def test_reasons_are_described_in_plain_words():
    assert all(reason.description and "_" not in reason.description for reason in RejectReason)
    assert "pattern" in RejectReason.fixed_pattern.description
    assert "detail" in RejectReason.no_texture.description


def test_motion_beyond_the_search_window_puts_the_peak_on_its_edge(registrar, rng):
    texture = ShiftableTexture(random_texture(rng, feature_sigma_px=2.0))
    previous, current = texture.frame((0.0, 0.0), rng), texture.frame((13.0, 0.0), rng)
    result = registrar.register(previous, current, MASK, predicted_shift_px=(0.0, 0.0))
    assert result.reason is RejectReason.peak_at_search_edge
    assert result.shift_px == (12.0, 0.0)  # the window's edge, search_radius_px from the prediction


def test_shift_far_from_the_command_is_rejected(registrar, rng):
    texture = ShiftableTexture(random_texture(rng, feature_sigma_px=1.5))
    previous, current = texture.frame((0.0, 0.0), rng), texture.frame((10.0, 0.0), rng)
    result = registrar.register(previous, current, MASK, predicted_shift_px=(0.0, 0.0))
    assert result.reason is RejectReason.disagrees_with_command
    assert result.shift_px == pytest.approx((10.0, 0.0), abs=0.05)  # measured correctly, just not trusted
    assert registrar.register(previous, current, MASK, predicted_shift_px=(4.0, 0.0)).accepted
    # A prediction extrapolated from past motion only centres the search.
    extrapolated = registrar.register(previous, current, MASK, predicted_shift_px=(0.0, 0.0), check_prediction=False)
    assert extrapolated.accepted and extrapolated.searched_window


def test_prediction_beyond_the_bundle_leaves_no_overlap(registrar, rng):
    frame = ShiftableTexture(random_texture(rng, 1.5)).frame((0.0, 0.0), rng)
    result = registrar.register(frame, frame, MASK, predicted_shift_px=(150.0, 0.0))
    assert result.reason is RejectReason.no_overlap and result.shift_px is None


def test_result_reports_accepted_from_its_reason(registrar, rng):
    texture = ShiftableTexture(random_texture(rng, 1.5))
    result = registrar.register(texture.frame((0.0, 0.0), rng), texture.frame((1.0, 1.0), rng), MASK)
    assert isinstance(result, RegistrationResult)
    assert result.accepted and result.reason is None
    assert 0.0 <= result.ambiguity <= 1.0 and 0.0 < result.peak_roundness <= 1.0
    assert result.frame.mean_level == pytest.approx(0.5, abs=0.05)


@pytest.mark.parametrize(
    ("kwargs", "named"),
    [
        ({"template_px": 4}, "template_px"),
        ({"template_px": 197}, "template_px"),
        ({"working_px": 8}, "working_px"),
        ({"search_radius_px": 1}, "search_radius_px"),
        ({"command_tolerance_px": 20.0}, "command_tolerance_px"),
        ({"min_quality": 1.5}, "min_quality"),
        ({"max_ambiguity": 0.0}, "max_ambiguity"),
        ({"min_peak_roundness": 1.0}, "min_peak_roundness"),
        ({"exclusion_radius_px": 0.5}, "exclusion_radius_px"),
        ({"dark_level": -0.1}, "dark_level"),
        ({"dark_level": 0.5, "saturation_level": 0.4}, "saturation_level"),
        ({"saturation_level": np.ones((100, 100), np.float32)}, "saturation_level"),
        ({"max_saturated_fraction": 0.0}, "max_saturated_fraction"),
        ({"min_contrast": -1.0}, "min_contrast"),
    ],
)
def test_bad_parameters_are_refused_by_name(kwargs, named):
    with pytest.raises(ValueError, match=named):
        Registrar(**kwargs)


def test_bad_inputs_are_refused_with_a_clear_error(registrar, rng):
    frame = ShiftableTexture(random_texture(rng, 1.5)).frame((0.0, 0.0), rng)
    with pytest.raises(ValueError, match="previous must be a float32"):
        registrar.register(frame.astype(np.float64), frame, MASK)
    with pytest.raises(ValueError, match=r"current must be 200 x 200"):
        registrar.register(frame, frame[:100], MASK)
    with pytest.raises(ValueError, match="mask must be a bool"):
        registrar.register(frame, frame, MASK.astype(np.uint8))
    with pytest.raises(ValueError, match="does not fit inside the bundle mask"):
        registrar.register(frame, frame, bundle_mask(diameter=90))
    with pytest.raises(ValueError, match="predicted_shift_px must be finite"):
        registrar.register(frame, frame, MASK, predicted_shift_px=(math.nan, 0.0))


def test_a_smaller_bundle_mask_limits_the_search_to_windows_inside_it(rng):
    """A 150 px bundle leaves the 75 px template 27 px of travel along an axis; beyond that: no_overlap, not a guess."""
    registrar = Registrar()
    small = bundle_mask(diameter=150)
    texture = ShiftableTexture(random_texture(rng, 1.5))
    previous = np.where(small, texture.frame((0.0, 0.0), rng), 0).astype(np.float32)
    current = np.where(small, texture.frame((8.0, 0.0), rng), 0).astype(np.float32)
    assert registrar.register(previous, current, small).shift_px == pytest.approx((8.0, 0.0), abs=0.05)
    assert registrar.register(previous, current, small, (40.0, 0.0)).reason is RejectReason.no_overlap
