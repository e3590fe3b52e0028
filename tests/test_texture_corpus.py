"""Issue 12's accuracy claims, per texture of a corpus the project did not make (tests/texture_corpus.py).

Every recording is the paper's scan: a 1.1 mm spiral at 1000 um/s, 120 fps, open loop, no tissue deformation, over a
scikit-image texture at its scale, recorded once per texture (module-scoped) and replayed through endoscan's offline
replay (the live pipeline), then compared with the simulator's ground truth:

* a texture with texture at the probe's scale: the replay's position drifts less than 0.2 % of the path and is never
  more than 20 um from the truth;
* a texture too weak to register (weaker than the bundle's own fixed pattern): no accepted frame more than 30 um from
  the truth, and the frames it rejects say why: the fixed pattern, or no texture.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from drivers.sim.camera_render import BundleCameraRenderer
from drivers.sim.phantoms import ImagePhantom
from drivers.sim.tissue import TissueMap
from endoscan.configuration import load_config
from endoscan.offline_replay import ReplaySummary, replay
from engine.bundle_calibration import calibrate_bundle
from engine.imaging import ImagingPipeline
from sim_recordings import drift_against_truth, read_positions
from texture_corpus import Texture, corpus, corpus_texture, user_texture

MAX_DRIFT_FRACTION = 0.002
MAX_ERROR_UM = 20.0
WEAK_MAX_ACCEPTED_ERROR_UM = 30.0
# Rejections that say the frame showed nothing but the bundle: its fixed pattern, or no texture of the tissue's own.
SAYS_FIXED_PATTERN_OR_NO_TEXTURE = ("fixed_pattern", "featureless", "no_texture", "textureless")
REGISTERING = [t.name for t in corpus() if t.registers]
WEAK = [t.name for t in corpus() if not t.registers]


def _replay(recording: Path, out_dir: Path) -> ReplaySummary:
    probe = load_config().active_probe
    return replay(recording / "frames.tif", out_dir, probe, background_path=recording / "background.tif")


def _recorded_and_replayed(name: str, tmp_path_factory: pytest.TempPathFactory) -> tuple[Texture, Path, Path]:
    texture = corpus_texture(name)
    recording = texture.record(tmp_path_factory.mktemp(f"{texture.name}_recording"))
    out = tmp_path_factory.mktemp(f"{texture.name}_replay")
    _replay(recording, out)
    return texture, recording, out


@pytest.fixture(scope="module", params=REGISTERING)
def registering(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory) -> tuple[Texture, Path, Path]:
    """(texture, recording, replay folder) of a texture with texture at the probe's scale, once per module."""
    return _recorded_and_replayed(request.param, tmp_path_factory)


@pytest.fixture(scope="module", params=WEAK)
def weak(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory) -> tuple[Texture, Path, Path]:
    """(texture, recording, replay folder) of a texture too weak to register, once per module."""
    return _recorded_and_replayed(request.param, tmp_path_factory)


def test_replay_holds_on_every_texture_with_texture_at_the_probes_scale(registering) -> None:
    texture, recording, out = registering
    drift = drift_against_truth(recording, out / "positions.csv")
    assert drift["path_length_um"] > 5500.0  # the whole 1.1 mm spiral (no drag)
    assert drift["max_error_um"] < MAX_ERROR_UM, f"{texture.name}: {drift}"
    assert drift["max_drift_fraction"] < MAX_DRIFT_FRACTION, f"{texture.name}: {drift}"


def test_a_texture_too_weak_to_register_is_rejected_for_that_reason_not_mispositioned(weak) -> None:
    texture, recording, out = weak
    drift = drift_against_truth(recording, out / "positions.csv")
    assert drift["max_error_um"] < WEAK_MAX_ACCEPTED_ERROR_UM, f"{texture.name}: accepted frames off by {drift}"
    positions = read_positions(out / "positions.csv")
    reasons = positions["reason"][~positions["accepted"]]
    assert len(reasons) > len(positions["seq"]) // 2, f"{texture.name}: only {len(reasons)} frames rejected"
    named = [r for r in reasons if any(word in r for word in SAYS_FIXED_PATTERN_OR_NO_TEXTURE)]
    assert len(named) >= 0.9 * len(reasons), f"{texture.name}: reasons {sorted(set(reasons.tolist()))}"


def test_the_corpus_holds_textures_of_each_character_and_one_too_weak() -> None:
    textures = corpus()
    assert len(REGISTERING) >= 4 and len(WEAK) >= 1
    assert len({t.path for t in textures}) == len(textures)  # different images, not one image at several scales
    for texture in textures:
        image = texture.image()
        assert image.ndim == 2 and min(image.shape) >= 512, texture.name
        # Large enough to hold a 1.1 mm spiral's field of view (1.34 mm) within about a FoV of its edge.
        assert min(image.shape) * texture.um_per_px >= 1000.0, texture.name


def _mean_frame(frames: list[np.ndarray]) -> np.ndarray:
    return np.round(np.mean(frames, axis=0) * 64.0).astype(np.uint16)


def _fixed_pattern_contrast() -> float:
    """The simulated bundle's fixed pattern as registration sees it: the relative standard deviation of evenly lit
    frames (darkfield subtracted, honeycomb filtered and resized by the imaging pipeline), about their local mean."""
    config = load_config()
    camera = BundleCameraRenderer(config.active_probe, config.simulation, seed=config.simulation.seed)
    flat = TissueMap(ImagePhantom(np.full((1201, 1201), 0.5, np.float32), 0.5), seed=0)
    # Means of 8 frames (the noise averaged down, the pattern kept), in 16-bit counts so they keep their fractions.
    darkfield = _mean_frame([camera.render_darkfield() for _ in range(8)])
    frames = _mean_frame([camera.render(flat, (0.0, 0.0), (0.0, 0.0), 0.0) for _ in range(8)])
    pipeline = ImagingPipeline(calibrate_bundle(darkfield), background=darkfield)
    image = pipeline.process(frames).astype(np.float32)
    inside = pipeline.mask.astype(np.float32)
    local_mean = cv2.GaussianBlur(image * inside, (0, 0), 10.0) / np.maximum(
        cv2.GaussianBlur(inside, (0, 0), 10.0), 1e-6
    )
    core = cv2.erode(inside.astype(np.uint8), np.ones((41, 41), np.uint8)).astype(bool)
    return float((image[core] / local_mean[core]).std())


def test_which_textures_register_follows_from_their_contrast_against_the_fixed_pattern() -> None:
    """A texture counts as too weak when its own contrast at the probe's scale is below the bundle's fixed pattern's,
    and as registrable when it is at least 1.5 times that: the classification is measured, not chosen."""
    pattern = _fixed_pattern_contrast()
    assert 0.03 < pattern < 0.15  # the simulated bundle has a fixed pattern, of the order real bundles show
    for texture in corpus():
        contrast = texture.relative_contrast()
        if texture.registers:
            assert contrast > 1.5 * pattern, f"{texture.name}: {contrast:.3f} vs the pattern's {pattern:.3f}"
        else:
            assert contrast < pattern, f"{texture.name}: {contrast:.3f} vs the pattern's {pattern:.3f}"


def test_any_image_a_user_passes_becomes_a_phantom(tmp_path: Path) -> None:
    rng = np.random.default_rng(5)
    picture = cv2.GaussianBlur(rng.random((600, 600)).astype(np.float32), (0, 0), 3.0)
    colour = np.dstack([picture * 0.2, picture, picture * 0.6])
    path = tmp_path / "mine.png"
    cv2.imwrite(str(path), np.clip(colour / colour.max() * 255.0, 0, 255).astype(np.uint8))
    texture = user_texture(path, um_per_px=2.5)
    phantom = ImagePhantom.from_file(texture.phantom_file(tmp_path / "phantom"), texture.um_per_px)
    block = phantom.render_block(-100, -100, 200, 200)
    assert block.std() > 5.0  # the picture's texture, not the dim constant beyond it
    with pytest.raises(ValueError, match="um_per_px"):
        user_texture(path, um_per_px=0.0)
