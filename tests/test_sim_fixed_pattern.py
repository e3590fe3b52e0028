"""The simulated bundle's fixed pattern: a per-core transmission that multiplies the tissue's image, survives the
darkfield subtraction and the honeycomb filter, and stays put in the bundle's frame while the tissue moves (what
makes registration lock at zero shift on real probes, and what a flat field or the frames' common part removes).

Measured on frames rendered by the simulator and processed by the engine's imaging pipeline, as registration sees
them: each image relative to its local mean (a wide Gaussian), inside the bundle away from its edge.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from drivers.sim.camera_render import BundleCameraRenderer
from drivers.sim.phantoms import ImagePhantom
from drivers.sim.tissue import TissueMap, make_phantom
from endoscan.configuration import load_config
from engine.bundle_calibration import calibrate_bundle
from engine.imaging import ImagingPipeline

FRAMES_AVERAGED = 8
LOCAL_MEAN_SIGMA_PX = 10.0  # working px (the bundle is 200 across): the tissue's own structure is far finer


@pytest.fixture(scope="module")
def camera() -> BundleCameraRenderer:
    config = load_config()
    return BundleCameraRenderer(config.active_probe, config.simulation, seed=config.simulation.seed)


@pytest.fixture(scope="module")
def pipeline(camera: BundleCameraRenderer) -> ImagingPipeline:
    darkfield = _mean([camera.render_darkfield() for _ in range(FRAMES_AVERAGED)])
    return ImagingPipeline(calibrate_bundle(darkfield), background=darkfield)


def _mean(frames: list[np.ndarray]) -> np.ndarray:
    """Mean of 8-bit frames in 16-bit counts (x64), so the mean keeps its fractions."""
    return np.round(np.mean(frames, axis=0) * 64.0).astype(np.uint16)


def _processed(pipeline: ImagingPipeline, frames: list[np.ndarray]) -> np.ndarray:
    return pipeline.process(_mean(frames)).astype(np.float32)


def _flat(level: float) -> TissueMap:
    return TissueMap(ImagePhantom(np.full((1201, 1201), level, np.float32), 0.5), seed=0)


def _relative(pipeline: ImagingPipeline, image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A processed frame over its local mean, and where that is measured (inside the bundle, off its edge)."""
    inside = pipeline.mask.astype(np.float32)
    weight = np.maximum(cv2.GaussianBlur(inside, (0, 0), LOCAL_MEAN_SIGMA_PX), 1e-6)
    local_mean = cv2.GaussianBlur(image * inside, (0, 0), LOCAL_MEAN_SIGMA_PX) / weight
    core = cv2.erode(inside.astype(np.uint8), np.ones((41, 41), np.uint8)).astype(bool)
    return image / np.maximum(local_mean, 1e-6), core


def test_the_pattern_multiplies_the_image_and_the_darkfield_does_not_remove_it(camera, pipeline) -> None:
    at = (0.0, 0.0)
    dim = _processed(pipeline, [camera.render(_flat(0.3), at, at, 0.0) for _ in range(FRAMES_AVERAGED)])
    bright = _processed(pipeline, [camera.render(_flat(0.6), at, at, 0.0) for _ in range(FRAMES_AVERAGED)])
    dim_pattern, core = _relative(pipeline, dim)
    bright_pattern, _ = _relative(pipeline, bright)
    # After darkfield subtraction and the honeycomb filter an evenly lit bundle is still not even ...
    assert 0.04 < dim_pattern[core].std() < 0.12
    # ... and the pattern is the same at twice the light: a factor on the image, not an offset added to it.
    assert np.corrcoef(dim_pattern[core], bright_pattern[core])[0, 1] > 0.95
    ratio = bright[core] / dim[core]
    assert np.median(ratio) == pytest.approx(2.0, rel=0.03)
    assert ratio.std() / np.median(ratio) < 0.05


def test_the_pattern_stays_put_while_the_tissue_moves(camera, pipeline) -> None:
    """Frames of tissue at many places share the bundle's pattern: their mean, relative to its local mean, is the
    evenly lit bundle's pattern, while each frame alone is mostly the tissue's."""
    at = (0.0, 0.0)
    flat_pattern, core = _relative(
        pipeline, _processed(pipeline, [camera.render(_flat(0.5), at, at, 0.0) for _ in range(4)])
    )
    tissue = make_phantom("cells", seed=2)
    rng = np.random.default_rng(4)
    places = [(float(x), float(y)) for x, y in rng.uniform(-600.0, 600.0, (48, 2))]
    processed = [_processed(pipeline, [camera.render(tissue, p, p, 0.0)]) for p in places]
    common, _ = _relative(pipeline, np.mean(processed, axis=0))
    one_frame, _ = _relative(pipeline, processed[0])
    assert np.corrcoef(common[core], flat_pattern[core])[0, 1] > 0.8
    assert abs(np.corrcoef(one_frame[core], flat_pattern[core])[0, 1]) < 0.5
