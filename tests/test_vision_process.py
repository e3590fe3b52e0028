"""The image pipeline in its own process gives the same estimates and mosaic as in the engine's process."""

from __future__ import annotations

import numpy as np
import pytest
import tifffile

from engine.bundle_calibration import calibrate_bundle
from engine.imaging import ImagingPipeline
from engine.mosaicker import Mosaicker
from engine.ports import Frame
from engine.vision_process import ProcessMosaicker
from sim_recordings import record_spiral


@pytest.fixture(scope="module")
def recording(tmp_path_factory: pytest.TempPathFactory):
    out = record_spiral(tmp_path_factory.mktemp("vision"), diameter_um=300.0, phantom="fibres", seed=6)
    return tifffile.imread(out / "frames.tif"), tifffile.imread(out / "background.tif")


def test_the_worker_process_matches_the_in_process_mosaicker(recording):
    frames, background = recording
    pipeline = ImagingPipeline(calibrate_bundle(background), background=background)
    inline = Mosaicker(pipeline, 0.4)
    worker = ProcessMosaicker(pipeline, background, 0.4)
    try:
        for seq, pixels in enumerate(frames):
            frame = Frame(seq, seq / 120.0, pixels, 0.4)
            a = inline.add(frame, None, insert=True)
            b = worker.add(frame, None, insert=True)
            assert (a.accepted, a.reason) == (b.accepted, b.reason)
            assert b.position_um == pytest.approx(a.position_um, abs=1e-9)
        image_a, origin_a, _ = inline.mosaic.render()
        image_b, origin_b, _ = worker.mosaic.render()
        assert origin_a == origin_b and np.allclose(np.nan_to_num(image_a), np.nan_to_num(image_b))
        fresh = worker.new_mosaic()
        assert fresh.bounds_um() is None
    finally:
        worker.close()
