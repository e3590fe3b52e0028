"""The laser's aim on a texture the project did not make: scikit-image's grass (CC0), tiled three by three so the
scan, the phi calibration's legs and the aim point 1 mm beside the target all fall on it, on a mechanism (seed 5)
whose phi the paper's repeated x lines put 1.5 deg off (26 um at the fibre)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from endoscan.procedures import aim_arm_fire, open_session, run_scan
from engine_sessions import mosaic_to_tissue, spiral
from sim_recordings import sim_config
from texture_corpus import corpus_texture

TARGET_TOLERANCE_UM = 30.0


@pytest.fixture(scope="module")
def grass_phantom(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, float]:
    texture = corpus_texture("grass")
    image = texture.image()
    rows, cols = image.shape
    tiled = np.pad(image, [(rows, rows), (cols, cols)], mode="wrap")
    path = tmp_path_factory.mktemp("corpus") / "grass_3x3.png"
    assert cv2.imwrite(str(path), tiled)
    return path, texture.um_per_px


def test_the_spot_lands_on_the_target_picked_on_the_grass_mosaic(grass_phantom: tuple[Path, float]) -> None:
    path, um_per_px = grass_phantom
    session = open_session(sim_config(phantom=str(path), seed=5, image_um_per_px=um_per_px))
    try:
        calibration = session.engine.calibration
        true_phi_deg = session.engine.config.simulation.phi_deg
        assert calibration is not None and abs(calibration.phi_deg - true_phi_deg) < 0.5
        first, truth = run_scan(session, spiral(500.0))
        assert sum(e.accepted for e in first.estimates) > 0.95 * len(first.estimates)
        x0, y0, x1, y1 = first.mosaic.bounds_um()
        target = np.array([(x0 + x1) / 2.0 + 80.0, (y0 + y1) / 2.0 - 60.0])
        aim_arm_fire(session, (float(target[0]), float(target[1])))
        shot = session.sim.truth.laser_shots[-1]
        error_um = float(
            np.hypot(*(np.asarray(shot.spot_tissue_um) - mosaic_to_tissue(first, truth, true_phi_deg)(target)))
        )
        print(f"grass: phi {calibration.phi_deg - true_phi_deg:+.2f} deg off, spot {error_um:.1f} um from the target")
        assert error_um < TARGET_TOLERANCE_UM
    finally:
        session.close()
