"""A darkfield knows it is one: a capture with the probe on the tissue is refused with the reason, and the darkfield
in use stays as it was. The structure limit is checked on real bundle frames (PyFibreBundle's, with and without an
object) and the engine's refusal on simulated tissue of three different characters."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from endoscan.session import build_session
from engine.bundle_calibration import calibrate_bundle
from engine.darkfield_check import measure_darkfield
from engine.engine_settings import EngineSettings
from engine.events import EventCode
from sim_recordings import sim_config
from texture_corpus import corpus_texture

REAL = Path(__file__).resolve().parents[2] / "shared" / "data" / "pyfibrebundle"
LIMITS = EngineSettings().darkfield_limits


@pytest.mark.parametrize("name", ["FujikuraHD1.tif", "raw_example_calib.tif", "tissue_paper_back.tif"])
def test_real_bundles_with_no_object_show_no_structure(name: str) -> None:
    image = cv2.imread(str(REAL / name), cv2.IMREAD_GRAYSCALE)
    figures = measure_darkfield(image, calibrate_bundle(image))
    print(f"{name}: structure {figures.structure:.4f}")
    assert figures.structure < 0.6 * LIMITS.max_structure


def test_real_tissue_paper_through_a_bundle_is_refused_for_its_structure() -> None:
    image = cv2.imread(str(REAL / "tissue_paper.tif"), cv2.IMREAD_GRAYSCALE)
    background = cv2.imread(str(REAL / "tissue_paper_back.tif"), cv2.IMREAD_GRAYSCALE)
    figures = measure_darkfield(image, calibrate_bundle(background))
    assert figures.structure > 5 * LIMITS.max_structure
    refusal = figures.refusal(LIMITS)
    assert refusal is not None and refusal.startswith("the frames show tissue structure")
    assert "lift the probe clear of the tissue" in refusal


def _capture(session, lifted: bool):
    """One darkfield capture with the probe lifted or on the tissue; returns the event that ended it."""
    engine, operator = session.engine, session.sim.operator
    (operator.lift_probe if lifted else operator.lower_probe)()
    seq = engine.events.last_seq
    session.require(engine.capture_background(source="test"), "background capture")
    session.wait(session.ready, 5.0, "background capture")
    codes = {EventCode.background_captured, EventCode.background_failed}
    return next(event for event in engine.events.events() if event.seq > seq and event.code in codes)


@pytest.mark.parametrize(
    ("phantom", "um_per_px", "refused_for"),
    [
        ("cells", None, "the frames show tissue structure"),
        ("grass", 2.0, "the frames show tissue structure"),
        # Too faint to show structure: its light gives it away against the darkfield captured before.
        ("retina_green", 2.0, "times as bright as this probe's previous darkfield"),
    ],
)
def test_a_darkfield_taken_on_tissue_is_refused_and_the_darkfield_in_use_is_kept(
    tmp_path: Path, phantom: str, um_per_px: float | None, refused_for: str
) -> None:
    if um_per_px is None:
        config = sim_config(phantom=phantom, deformation=False)
    else:
        image = corpus_texture(phantom).phantom_file(tmp_path)
        config = sim_config(phantom=str(image), deformation=False, image_um_per_px=um_per_px)
    session = build_session(config, realtime=False, calibration_dir=None)
    try:
        engine = session.engine
        session.require(engine.connect(source="test"), "connect")
        session.require(engine.power_on(source="test"), "power on")
        session.wait(session.ready, 10.0, "homing")
        captured = _capture(session, lifted=True)
        assert captured.code is EventCode.background_captured, captured.message
        assert captured.details["structure"] < LIMITS.max_structure
        darkfield = engine.background.copy()
        bundle = engine.bundle_calibration

        refused = _capture(session, lifted=False)
        print(f"{phantom}: {refused.message}")
        assert refused.code is EventCode.background_failed
        assert refused.message.startswith("darkfield refused: ") and refused_for in refused.message
        assert "capture the darkfield again" in refused.message
        assert session.ready()
        np.testing.assert_array_equal(engine.background, darkfield)
        assert engine.bundle_calibration is bundle
    finally:
        session.close()
