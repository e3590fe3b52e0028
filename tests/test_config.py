"""The instrument configuration: the shipped default is the paper's instrument, and a bad file stops start-up with
one line naming the file and the key."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from endoscan.configuration import DEFAULT_CONFIG_PATH, EndoscanConfig, load_config
from engine.config import ConfigError, second_moment_of_area_mm4

REPO = Path(__file__).resolve().parents[1]


def test_the_shipped_file_is_the_paper_instrument_and_equals_the_model_defaults():
    config = load_config()
    assert config == EndoscanConfig()
    assert config.actuator.deg_per_v == pytest.approx(2.34375)
    assert config.workspace.tip_um_per_v == 664.0
    assert (config.workspace.half_width_x_um, config.workspace.half_width_y_um) == (1850.0, 1850.0)
    assert (config.rates.daq_hz, config.rates.can_status_hz) == (1000.0, 200.0)
    probe = config.active_probe
    assert (probe.fov_um, probe.cores, probe.core_spacing_um, probe.fps) == (240.0, 30000, 3.0, 120.0)
    assert config.probes["dual_wavelength"].fps == 60.0
    assert (config.probes["endocytoscope"].fps, config.probes["endocytoscope"].fov_um) == (15.0, 600.0)
    assert (config.laser.power_w, config.laser.pulse_ms, config.laser.mode) == (3.0, 40.0, "super_pulse")
    assert config.devices.camera.value == "sim"
    # I = pi/64 (OD^4 - ID^4) for the 3.3 / 2.7 mm tube.
    assert second_moment_of_area_mm4(config.tube) == pytest.approx(3.2127, rel=1e-4)


# (replace this, by that, then the line must contain these)
BAD_VALUES = [
    ("[rates]", "[lazer]\npower_w = 3.0\n\n[rates]", ("lazer", "unknown key")),
    ("daq_hz = 1000.0", "daq_hz = 10.0", ("rates.daq_hz", "greater than or equal to 100")),
    ("fps = 120.0", 'fps = "fast"', ("probes.gastroflex_uhd.fps", "valid number")),
    ("inner_diameter_mm = 2.7", "inner_diameter_mm = 3.5", ("tube", "inner_diameter_mm must be smaller")),
]


@pytest.mark.parametrize(("old", "new", "expected"), BAD_VALUES, ids=[case[2][0] for case in BAD_VALUES])
def test_a_bad_value_names_the_file_and_the_key(tmp_path: Path, old: str, new: str, expected: tuple[str, str]):
    path = tmp_path / "instrument.toml"
    text = DEFAULT_CONFIG_PATH.read_text()
    assert old in text
    path.write_text(text.replace(old, new, 1))
    with pytest.raises(ConfigError) as error:
        load_config(path)
    line = str(error.value)
    assert "\n" not in line
    assert line.startswith(f"{path}: ")
    for part in expected:
        assert part in line


def test_a_missing_file_and_broken_toml_are_one_line(tmp_path: Path):
    with pytest.raises(ConfigError, match="file not found"):
        load_config(tmp_path / "absent.toml")
    broken = tmp_path / "broken.toml"
    broken.write_text("[tube\nlength_mm = 58\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(broken)


def test_an_unknown_probe_is_refused_naming_the_configured_ones(tmp_path: Path):
    path = tmp_path / "instrument.toml"
    path.write_text(DEFAULT_CONFIG_PATH.read_text().replace('probe = "gastroflex_uhd"', 'probe = "gastroflex"'))
    with pytest.raises(ConfigError, match="gastroflex_uhd"):
        load_config(path)


def test_start_up_with_a_bad_file_prints_one_line_and_no_traceback(tmp_path: Path):
    path = tmp_path / "instrument.toml"
    path.write_text(DEFAULT_CONFIG_PATH.read_text().replace("fps = 120.0", "fps = -1", 1))
    result = subprocess.run(
        [sys.executable, "-m", "endoscan.cli", "plan", "spiral", "--diameter-um", "500", "--config", str(path)],
        capture_output=True,
        text=True,
        cwd=REPO,
        timeout=60,
    )
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in result.stderr
    assert "probes.gastroflex_uhd.fps" in lines[0] and str(path) in lines[0]
