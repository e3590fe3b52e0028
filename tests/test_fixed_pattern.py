"""The bundle's fixed pattern: estimated from a moving scan's frames, left alone while the probe rests, and a peak
at its zero shift rejected; measured on frames of the simulated bundle camera and on simulated recordings.

The simulator's bundle multiplies the tissue by a per-core transmission (12 % spread) that stays put in the bundle;
its flat field (the bundle looking at uniform tissue) is the ground truth the estimate is compared with. Textures
are generated (band-limited noise, fixed seeds): a low-contrast one like a fundus photograph's green channel
(large structure, almost no detail at the probe's 3 um core scale) and a smooth histology-like one.
"""

from __future__ import annotations

import collections
import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from drivers.sim.camera_render import BundleCameraRenderer
from drivers.sim.phantoms import ImagePhantom
from drivers.sim.tissue import TissueMap
from endoscan.configuration import load_config
from endoscan.offline_replay import replay
from engine.bundle_calibration import calibrate_bundle
from engine.fixed_pattern import FixedPatternEstimator
from engine.imaging import ImagingPipeline
from engine.mosaicker import Mosaicker
from engine.ports import Frame
from engine.registration import Registrar, RejectReason
from sim_recordings import drift_against_truth, read_positions, record_spiral

FPS = 120.0
STEP_UM = 8.0  # a 1 mm/s scan at 120 fps


def band_limited(rng: np.random.Generator, size: int, sigma_px: float) -> np.ndarray:
    """White noise through a Gaussian of sigma_px, zero mean and unit standard deviation."""
    noise = cv2.GaussianBlur(rng.standard_normal((size, size)).astype(np.float32), (0, 0), sigma_px)
    return (noise - noise.mean()) / noise.std()


def texture_png(path: Path, seed: int, layers: tuple[tuple[float, float], ...], mean: float) -> Path:
    """A uint8 texture of band-limited layers (sigma px, standard deviation in grey levels) around mean."""
    rng = np.random.default_rng(seed)
    image = np.full((700, 700), mean, np.float32)
    for sigma_px, std in layers:
        image += std * band_limited(rng, 700, sigma_px)
    cv2.imwrite(str(path), np.clip(image, 0, 255).astype(np.uint8))
    return path


# Like retina_green (2 um/px): 35 grey levels of structure 80 um and larger, 6 of vessel-like 16 um structure and 2
# of 4 um detail, around 64.
LOW_CONTRAST = ((40.0, 35.0), (8.0, 6.0), (2.0, 2.0))
# Like a stained section (ihc_gray at 3 um/px): 30 levels of 75 um structure, 20 of 15 um and 10 of 5 um detail.
SMOOTH_HISTOLOGY = ((25.0, 30.0), (5.0, 20.0), (1.5, 10.0))


@pytest.fixture(scope="module")
def probe():
    return load_config().active_probe


@pytest.fixture(scope="module")
def camera(probe) -> BundleCameraRenderer:
    return BundleCameraRenderer(probe, load_config().simulation, seed=5)


@pytest.fixture(scope="module")
def darkfield(camera: BundleCameraRenderer) -> np.ndarray:
    return np.round(np.mean([camera.render_darkfield() for _ in range(8)], axis=0)).astype(np.uint8)


@pytest.fixture(scope="module")
def pipeline(darkfield: np.ndarray) -> ImagingPipeline:
    return ImagingPipeline(calibrate_bundle(darkfield), background=darkfield)


def tissue_of(path: Path, um_per_px: float) -> TissueMap:
    return TissueMap(ImagePhantom(cv2.imread(str(path), cv2.IMREAD_GRAYSCALE), um_per_px), seed=0)


def spiral_positions(frames: int, step_um: float = STEP_UM, pitch_um: float = 160.0) -> np.ndarray:
    """Probe centres along an Archimedean spiral, step_um apart along the path (approximately)."""
    positions, theta = [], 0.5
    for _ in range(frames):
        radius = pitch_um * theta / (2 * math.pi)
        positions.append((radius * math.cos(theta), radius * math.sin(theta)))
        theta += step_um / math.hypot(radius, pitch_um / (2 * math.pi))
    return np.array(positions)


def render(camera: BundleCameraRenderer, tissue: TissueMap, at_um: tuple[float, float]) -> np.ndarray:
    return camera.render(tissue, at_um, at_um, 0.0)


def fine(image: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Relative core-scale deviation inside the mask: image over its 8 um Gaussian blur, minus 1; 0 outside."""
    filled = np.where(mask, image / image[mask].mean(), 1.0).astype(np.float32)
    return np.where(mask, filled / cv2.GaussianBlur(filled, (0, 0), 3.0) - 1.0, 0.0)


def test_the_estimate_from_a_moving_scan_matches_the_bundles_flat_field(camera, pipeline, tmp_path) -> None:
    tissue = tissue_of(texture_png(tmp_path / "histology.png", 1, SMOOTH_HISTOLOGY, 130.0), 3.0)
    estimator = FixedPatternEstimator(pipeline.mask)
    for xy in spiral_positions(240):
        estimator.update(pipeline.process(render(camera, tissue, tuple(xy))))
    assert estimator.active and estimator.weight > 0.95
    uniform = TissueMap(ImagePhantom(np.full((64, 64), 0.5, np.float32), 10.0), seed=0)
    flat = np.mean([pipeline.process(render(camera, uniform, (0.0, 0.0))) for _ in range(16)], axis=0)
    core = cv2.erode(pipeline.mask.astype(np.uint8), np.ones((11, 11), np.uint8)).astype(bool)
    truth, estimate = fine(flat, core)[core], fine(estimator.pattern, core)[core]
    assert 0.05 < truth.std() < 0.12  # the simulated bundle's pattern after the honeycomb filter
    assert np.corrcoef(truth, estimate)[0, 1] > 0.9
    # Divided out, the estimate leaves under a third of the pattern's core-scale contrast.
    assert np.std((1.0 + truth) / (1.0 + estimate) - 1.0) < truth.std() / 3.0
    assert estimator.pattern_rms == pytest.approx(truth.std(), rel=0.25)


def test_a_resting_probe_keeps_its_tissue_and_is_not_taken_for_the_pattern(camera, pipeline, tmp_path) -> None:
    tissue = tissue_of(texture_png(tmp_path / "histology.png", 2, SMOOTH_HISTOLOGY, 130.0), 3.0)
    mosaicker = Mosaicker(pipeline, load_config().active_probe.um_per_camera_px)
    estimates = [
        mosaicker.add(Frame(seq=k, t_acq_s=k / FPS, pixels=render(camera, tissue, (40.0, -25.0)), um_per_px=0.4))
        for k in range(120)
    ]
    assert mosaicker.fixed_pattern is not None and not mosaicker.fixed_pattern.active
    assert mosaicker.fixed_pattern.views <= 1
    assert all(estimate.accepted for estimate in estimates)
    assert max(math.hypot(*estimate.position_um) for estimate in estimates) < 0.5


def test_a_peak_at_zero_shift_between_frames_of_moved_tissue_is_rejected_as_the_fixed_pattern(
    camera, pipeline, tmp_path
) -> None:
    tissue = tissue_of(texture_png(tmp_path / "retina.png", 3, LOW_CONTRAST, 64.0), 2.0)
    registrar = Registrar(max_ambiguity=0.97)
    first = pipeline.process(render(camera, tissue, (0.0, 0.0)))
    for moved_um in (12.0, 24.0):
        moved = pipeline.process(render(camera, tissue, (moved_um, 0.0)))
        result = registrar.register(first, moved, pipeline.mask, (0.0, 0.0), check_prediction=False)
        assert result.shift_px is not None and math.hypot(*result.shift_px) < 1.0  # what locks the estimate
        assert result.reason is RejectReason.fixed_pattern
    # The probe that did stay put is not rejected.
    again = pipeline.process(render(camera, tissue, (0.0, 0.0)))
    still = registrar.register(first, again, pipeline.mask, (0.0, 0.0), check_prediction=False)
    assert still.accepted and math.hypot(*still.shift_px) < 0.2


def test_a_commanded_move_exposes_a_zero_shift_peak_without_coarse_structure(camera, pipeline) -> None:
    """Tissue of detail only (nothing for the coarse check to register): the command says whether the probe moved."""
    rng = np.random.default_rng(4)
    tissue = TissueMap(ImagePhantom((0.5 + 0.03 * band_limited(rng, 1400, 1.0)).clip(0, 1), 0.5), seed=0)
    registrar = Registrar(max_ambiguity=0.97)
    first = pipeline.process(render(camera, tissue, (0.0, 0.0)))
    moved = pipeline.process(render(camera, tissue, (150.0, 0.0)))
    commanded_px = (150.0 / 1.2, 0.0)
    result = registrar.register(first, moved, pipeline.mask, (0.0, 0.0), check_prediction=False)
    assert result.shift_px is not None and math.hypot(*result.shift_px) < 1.0
    assert result.reason is RejectReason.fixed_pattern
    window = registrar.register(first, moved, pipeline.mask, commanded_px)
    assert window.reason is not None  # nowhere near the command does the frame match


@pytest.fixture(scope="module")
def low_contrast_recording(tmp_path_factory: pytest.TempPathFactory) -> Path:
    folder = tmp_path_factory.mktemp("low_contrast")
    texture = texture_png(folder / "retina.png", 5, LOW_CONTRAST, 64.0)
    return record_spiral(
        folder / "recording", diameter_um=700.0, phantom=str(texture), image_um_per_px=2.0, deformation=False
    )


@pytest.fixture(scope="module")
def histology_recording(tmp_path_factory: pytest.TempPathFactory) -> Path:
    folder = tmp_path_factory.mktemp("histology")
    texture = texture_png(folder / "histology.png", 6, SMOOTH_HISTOLOGY, 130.0)
    return record_spiral(
        folder / "recording", diameter_um=700.0, phantom=str(texture), image_um_per_px=3.0, deformation=False
    )


def replay_of(recording: Path, out: Path) -> dict[str, np.ndarray]:
    probe = load_config().active_probe
    replay(recording / "frames.tif", out, probe, background_path=recording / "background.tif")
    return read_positions(out / "positions.csv")


def test_low_contrast_tissue_is_rejected_for_the_pattern_or_the_lack_of_texture_never_tracked_wrong(
    low_contrast_recording: Path, tmp_path: Path
) -> None:
    """Before the fixed-pattern handling, this replay accepted 224 of its 294 frames, up to 568 um from the truth."""
    positions = replay_of(low_contrast_recording, tmp_path / "replay")
    rejected = collections.Counter(positions["reason"][~positions["accepted"]].tolist())
    assert rejected["fixed_pattern"] + rejected["no_texture"] > 0.8 * rejected.total()
    drift = drift_against_truth(low_contrast_recording, tmp_path / "replay" / "positions.csv")
    assert drift["max_error_um"] < 30.0


def test_smooth_histology_accepts_no_frame_the_pattern_held_back(histology_recording: Path, tmp_path: Path) -> None:
    """Before the fixed-pattern handling, this replay accepted 275 of its 294 frames, up to 442 um from the truth."""
    positions = replay_of(histology_recording, tmp_path / "replay")
    rejected = collections.Counter(positions["reason"][~positions["accepted"]].tolist())
    assert rejected["fixed_pattern"] > 0 and set(rejected) <= {"fixed_pattern", "no_overlap", "no_texture"}
    assert positions["accepted"][:20].sum() >= 15
    drift = drift_against_truth(histology_recording, tmp_path / "replay" / "positions.csv")
    assert drift["max_error_um"] < 20.0


def test_a_flat_field_replaces_the_estimate(pipeline, darkfield, camera) -> None:
    uniform = TissueMap(ImagePhantom(np.full((64, 64), 0.5, np.float32), 10.0), seed=0)
    flat = np.round(np.mean([render(camera, uniform, (0.0, 0.0)) for _ in range(8)], axis=0)).astype(np.uint8)
    flat_fielded = ImagingPipeline(pipeline.calibration, background=darkfield, flat=flat)
    assert flat_fielded.has_flat and not pipeline.has_flat
    assert Mosaicker(flat_fielded, 0.4).fixed_pattern is None
    assert Mosaicker(pipeline, 0.4).fixed_pattern is not None


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"min_views": 1}, "min_views"),
        ({"max_views": 4}, "max_views"),
        ({"view_decorrelation": 1.0}, "view_decorrelation"),
    ],
)
def test_bad_settings_are_named(pipeline, kwargs, message) -> None:
    with pytest.raises(ValueError, match=message):
        FixedPatternEstimator(pipeline.mask, **kwargs)


def test_a_frame_of_the_wrong_shape_is_named(pipeline) -> None:
    estimator = FixedPatternEstimator(pipeline.mask)
    with pytest.raises(ValueError, match="float32 array of shape"):
        estimator.update(np.zeros((10, 10), np.float32))
