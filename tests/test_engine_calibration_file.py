"""Calibration results persist: saved with the probe and the date, and loaded when the next engine starts."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from endoscan.procedures import open_session
from engine.engine_settings import EngineSettings
from engine.events import EventCode, EventKind
from engine.instrument_state import InstrumentState
from engine.probe_calibration import load_probe_calibration
from sim_recordings import sim_config

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def saved(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, float]:
    directory = tmp_path_factory.mktemp("calibration")
    session = open_session(sim_config("cells", seed=4), calibration_dir=directory)
    phi_deg = session.engine.calibration.phi_deg
    session.close()
    return directory, phi_deg


def test_the_phi_calibration_is_saved_with_probe_date_bundle_and_background(saved: tuple[Path, float]):
    directory, phi_deg = saved
    files = sorted(directory.glob("gastroflex_uhd_*.json"))
    assert len(files) == 1
    calibration = load_probe_calibration(files[0])
    assert calibration.probe == "gastroflex_uhd"
    assert calibration.phi_deg == pytest.approx(phi_deg)
    assert abs(calibration.phi_deg - 12.0) < 0.5  # the simulated probe sits at 12 deg
    assert calibration.created_utc.year >= 2024
    assert calibration.bundle is not None and calibration.bundle.radius_px == pytest.approx(300.0, abs=2.0)
    assert calibration.background_file is not None and (directory / calibration.background_file).is_file()
    document = json.loads(files[0].read_text())
    assert (
        document["format"] == "endoscan.probe_calibration"
        and document["fit"]["residual_um"] < EngineSettings().calibration_max_residual_um
    )


def test_the_next_engine_loads_it_at_start_up_and_skips_the_phi_scans(saved: tuple[Path, float]):
    directory, phi_deg = saved
    session = open_session(sim_config("cells", seed=4), calibration_dir=directory)
    try:
        engine = session.engine
        assert engine.calibration is not None and engine.calibration.phi_deg == pytest.approx(phi_deg)
        loaded = engine.events.events(codes=[EventCode.calibration_loaded])
        assert len(loaded) == 1 and loaded[0].details["phi_deg"] == pytest.approx(phi_deg)
        phi_runs = [e for e in engine.events.events(kinds=[EventKind.command]) if e.details.get("routine") == "phi"]
        assert phi_runs == []
        assert engine.state.current is InstrumentState.ready
    finally:
        session.close()


def test_a_malformed_calibration_file_stops_a_scan_with_one_line(tmp_path: Path):
    (tmp_path / "gastroflex_uhd_20260101T000000Z.json").write_text(
        '{"format": "endoscan.probe_calibration", "format_version": 1, "probe": 7}'
    )
    result = subprocess.run(
        [
            sys.executable,
            "-m",
            "endoscan.cli",
            "scan",
            "--diameter-um",
            "300",
            "--calibration-dir",
            str(tmp_path),
            "--out",
            str(tmp_path / "out"),
        ],
        capture_output=True,
        text=True,
        cwd=REPO,
        timeout=120,
    )
    assert result.returncode == 2
    assert "Traceback" not in result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and "gastroflex_uhd_20260101T000000Z.json" in lines[0]
